"""A torch ``Dataset`` over lfsim shards: decoded views, voxel targets, noise augmentation.

One item (paper section 3.3): the sample's raw image, with the paper's Gaussian noise added
(augmentation), decoded into its sub-aperture stack (:mod:`lftrain.data.decode`, ``orientation =
"object"`` by default so that the views' lateral axes are the target's), and the voxel target of
its particle table (:mod:`lftrain.data.targets`), with metadata.

* **Lazy and worker-safe.** Building the dataset opens every shard for its metadata only
  (:func:`lfsim.data.shards.open_shard`); samples are read in ``__getitem__``. A reader re-opens its file
  in each process, so the dataset can be handed to DataLoader workers (fork or spawn). The decoder
  (taps, weights) is built once per process (:func:`lftrain.data.decode.decoder_for`).
* **Split** (DESIGN.md §4: 70/15/15, deterministic). A sample's subset is a function of its id
  and the split seed only: ``u = splitmix64(seed * 2^32 + id) / 2^64``; train if u < 0.70, val if
  u < 0.85, else test. Adding samples never moves existing ones; the proportions are 70/15/15 in
  expectation (within ~1 % at 20,000 samples). :func:`split_record` writes the assignment down
  (``python -m lftrain split``); a dataset given ``split_file`` checks that the recorded
  assignment still holds.
* **Noise** (paper: Gaussian noise of mean level mu from 0.002 to 0.02): per item, mu is drawn
  with :func:`lfsim.data.noise.sample_mu` (log-uniform in the range) and the noise added with
  :func:`lfsim.data.noise.gaussian_noise` (N(mu, mu^2) per pixel, clipped to [0, 1]), both from the
  generator ``lfsim.data.noise.rng_for(seed, epoch, id)`` (= ``default_rng(SeedSequence(seed,
  spawn_key=(epoch, id)))``, the one seeding rule): the same (seed, epoch,
  id) always gives the same noise, in any worker, and every epoch gives new noise. Noise is
  added to the part of the raw image the decoder reads (:attr:`lftrain.data.decode.Decoder.footprint`)
  before decoding, as on a real sensor. A sample with noise baked in by ``lfsim render --noise``
  gets no more. Call :meth:`ShardDataset.set_epoch` before each epoch (the workers of a
  non-persistent DataLoader pick it up), or index with ``(epoch, index)`` pairs.
* **Corrupt samples** (a truncated shard, a bad checksum, NaN or out-of-range values, a wrong
  shape) raise :class:`lfsim.data.shards.CorruptShardError` naming the file and the sample id
  (``on_corrupt="raise"``, the default), or are reported on the ``lftrain.data.dataset`` logger with the
  same message and skipped (``on_corrupt="skip"``: the item is ``None`` and :func:`collate` drops
  it). A shard that cannot be opened at all is reported when the dataset is built. A corrupt
  sample is never returned.
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
from torch.utils.data import default_collate

from lfsim.camera.grids import sensor_shape
from lfsim.camera.optics import Camera
from lfsim.common.finite import nonfinite
from lfsim.common.io import write_bytes
from lfsim.data.noise import PAPER_MU_RANGE, NoiseSpec, rng_for, seed_sequence
from lfsim.data.shards import CorruptShardError, ShardReader, open_shard
from lftrain.data.decode import (
    Interpolation,
    MlaFrame,
    Orientation,
    SubimageGrid,
    Views,
)
from lftrain.data.samples import Provenance, SampleSource, SplitInfo
from lftrain.data.shards import InputError, config_from_toml, shard_files
from lftrain.data.targets import Spread, TargetSettings

__all__ = [
    "ShardDataset",
    "collate",
    "split_of",
    "split_record",
    "save_split",
    "split_json",
    "check_split",
    "SPLITS",
    "SPLIT_FRACTIONS",
    "PAPER_MU_RANGE",
]

log = logging.getLogger("lftrain.data.dataset")

SPLITS = ("train", "val", "test")
SPLIT_FRACTIONS = (0.70, 0.15, 0.15)
SPLIT_RULE = (
    "u = splitmix64(seed * 2^32 + id) / 2^64; train if u < 0.70, val if u < 0.85, else test"
)

_MASK64 = (1 << 64) - 1


# --------------------------------------------------------------------------------------------
# the split


def _splitmix64(x: np.ndarray) -> np.ndarray:
    """splitmix64's finaliser (Steele et al. 2014), uint64 wrapping arithmetic."""
    with np.errstate(over="ignore"):
        z = x + np.uint64(0x9E3779B97F4A7C15)
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        return z ^ (z >> np.uint64(31))


def split_of(ids: Any, seed: int = 0) -> np.ndarray:
    """The subset of each sample id: an array of ``"train"``, ``"val"``, ``"test"`` (module docs)."""
    ids = np.atleast_1d(np.asarray(ids, dtype=np.int64))
    if ids.size and ids.min() < 0:
        raise ValueError("sample ids must be >= 0")
    if not 0 <= int(seed) < 2**32:
        raise ValueError(f"split seed must be in [0, 2^32) (got {seed})")
    key = (np.uint64(int(seed)) << np.uint64(32)) + ids.astype(np.uint64)
    u = _splitmix64(key).astype(np.float64) / 2.0**64
    bounds = np.cumsum(SPLIT_FRACTIONS)
    return np.asarray(SPLITS)[np.searchsorted(bounds[:-1], u, side="right")]


def split_record(ids: Iterable[int], seed: int = 0) -> dict[str, Any]:
    """The split of a set of ids, written down: ``rule``, ``seed``, ``fractions``, ``counts`` and
    ``ids`` (subset -> ascending ids)."""
    ids = np.unique(np.asarray(list(ids), dtype=np.int64))
    which = split_of(ids, seed) if ids.size else np.array([], dtype=str)
    return {
        "rule": SPLIT_RULE,
        "seed": int(seed),
        "fractions": list(SPLIT_FRACTIONS),
        "counts": {s: int((which == s).sum()) for s in SPLITS},
        "ids": {s: [int(i) for i in ids[which == s]] for s in SPLITS},
    }


def split_json(record: dict[str, Any]) -> str:
    """A split record as the text :func:`save_split` writes."""
    return json.dumps(record) + "\n"


def save_split(path: str | os.PathLike[str], record: dict[str, Any]) -> None:
    """Write a split record as JSON, atomically (:func:`lfsim.common.io.write_bytes`: a full disk is
    an :class:`lfsim.common.errors.EnvironmentFailure` naming the file)."""
    write_bytes(path, split_json(record).encode("utf-8"))


def check_split(path: str | os.PathLike[str], seed: int) -> dict[str, Any]:
    """Read a recorded split and check that the rule still assigns every id the same way."""
    path = Path(path)
    try:
        rec = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:  # ValueError: invalid JSON, or not UTF-8 text
        raise InputError(path, "<file>", f"cannot read the split: {exc}") from None
    if not isinstance(rec, dict) or rec.get("rule") != SPLIT_RULE:
        raise InputError(path, "rule", f"not a split of this rule ({SPLIT_RULE!r})")
    if rec.get("seed") != seed:
        raise InputError(
            path, "seed", f"recorded seed {rec.get('seed')!r}, the dataset uses {seed}"
        )
    lists = rec.get("ids")
    if not isinstance(lists, dict):
        raise InputError(path, "ids", "missing the id lists")
    for s in SPLITS:
        ids = lists.get(s)
        if not isinstance(ids, list):
            raise InputError(path, f"ids.{s}", "missing id list")
        if ids and not np.all(split_of(ids, seed) == s):
            raise InputError(path, f"ids.{s}", "the recorded ids no longer fall in this subset")
    return rec


# --------------------------------------------------------------------------------------------
# the dataset


@dataclass(frozen=True)
class _Entry:
    reader: int  # index into the dataset's readers
    sample_id: int


class ShardDataset(SampleSource):
    """Map-style dataset over shards; ``len`` and ``[i]`` (a ``torch.utils.data.Dataset``).

    Args:
        source: a shard file, a folder of ``shard-*`` files, or a list of either.
        split: ``"train"``, ``"val"``, ``"test"`` or ``"all"``.
        split_seed: the split's seed (module docstring).
        split_file: a recorded split (:func:`split_record`) to check the assignment against.
        noise_mu: range of the Gaussian noise level, or None for no augmentation (default: the
            paper's 0.002 ... 0.02).
        seed: seed of the augmentation noise.
        views, orientation, interpolation: of the decoder (:class:`lftrain.data.decode.Decoder`).
        calibration: a :class:`~lftrain.data.decode.SubimageGrid` (e.g. from
            :func:`lftrain.data.calibrate.load_calibration`) instead of the grid from the optics.
            A grid with a rotation or an offset (a misaligned MLA) decodes the views in the
            MLA's frame, and the targets are voxelised in that frame too
            (:class:`lftrain.data.decode.MlaFrame`, :attr:`mla_frame`).
        spread: the target's intensity model (:func:`lftrain.data.targets.voxelize`).
        target: the whole target model (spread and sigma); overrides ``spread`` when given.
        on_corrupt: ``"raise"`` or ``"skip"`` (module docstring).

    An item is a dict: ``views`` (V, ny, nx) float32 tensor, ``target`` (nz, ny, nx) float32
    tensor, and metadata ``id``, ``epoch``, ``shard`` (path), ``concentration_ppm``,
    ``noise_mu`` (0 when none was added), ``particles`` (count), ``raw_scale``, ``target_scale``.
    """

    def __init__(
        self,
        source: str | os.PathLike[str] | Sequence[str | os.PathLike[str]],
        *,
        split: Literal["train", "val", "test", "all"] = "all",
        split_seed: int = 0,
        split_file: str | os.PathLike[str] | None = None,
        noise_mu: tuple[float, float] | None = PAPER_MU_RANGE,
        seed: int = 0,
        views: Views = "all",
        orientation: Orientation = "object",
        interpolation: Interpolation = "bilinear",
        calibration: SubimageGrid | None = None,
        spread: Spread = "trilinear",
        on_corrupt: Literal["raise", "skip"] = "raise",
        target: TargetSettings | None = None,
        window: int = 0,
    ):
        if split not in (*SPLITS, "all"):
            raise ValueError(f"split must be one of train, val, test, all (got {split!r})")
        if on_corrupt not in ("raise", "skip"):
            raise ValueError(f"on_corrupt must be 'raise' or 'skip' (got {on_corrupt!r})")
        if noise_mu is not None:
            lo, hi = (float(v) for v in noise_mu)
            if not 0 < lo <= hi <= 1:
                raise ValueError(f"noise_mu must satisfy 0 < low <= high <= 1 (got {noise_mu})")
            noise_mu = (lo, hi)
        sources = [source] if isinstance(source, str | os.PathLike) else list(source)
        files = [f for s in sources for f in shard_files(s)]
        self.on_corrupt = on_corrupt
        self.split = split
        self.split_seed = int(split_seed)
        self.seed = int(seed)
        self.skipped_shards: list[str] = []
        self._readers: list[ShardReader] = []
        config_toml = None
        config_file = None
        for f in files:
            try:
                r = open_shard(f)
            except CorruptShardError as exc:
                if on_corrupt == "raise":
                    raise
                log.warning("skipping corrupt shard: %s", exc)
                self.skipped_shards.append(str(f))
                continue
            if r.is_pairs:  # frames A and B of one pair would fall on both sides of the split
                raise InputError(
                    f, "flow", f"a shard of image pairs ({r.flow}, dt {r.dt_s} s): training "
                    "takes single-frame renders (lfsim render without --flow); lftrain piv "
                    "--input reads pairs"
                )
            if config_toml is None:
                config_toml, config_file = r.config_toml, f
            elif r.config_toml != config_toml:
                raise InputError(f, "config_toml", f"differs from the config of {config_file}")
            self._readers.append(r)
        if config_toml is None:
            raise InputError(sources[0], "<shards>", "no readable shard")
        config = config_from_toml(config_toml, f"{config_file}:config_toml")
        camera = Camera.from_config(config)
        grid = calibration or SubimageGrid.from_camera(camera)
        if grid.pixels != tuple(config.sensor.pixels):
            raise InputError(
                config_file,
                "calibration",
                f"the calibration is for a {grid.pixels[1]} x {grid.pixels[0]} sensor, "
                f"the shards' camera has {config.sensor.pixels[1]} x {config.sensor.pixels[0]}",
            )
        self._set_camera(
            config, camera, grid, views, orientation, interpolation, target or TargetSettings(spread)
        )
        self.noise_mu = noise_mu
        # the views of a rotated or shifted MLA are in the MLA's frame (lftrain.data.decode.MlaFrame):
        # the targets are voxelised there too, so that views and targets agree
        self.mla_frame = MlaFrame.from_grid(self.grid, self.camera)
        self.spread = self.target_settings.spread
        self.source = sources[0] if len(sources) == 1 else sources
        self._set_window(window, orientation)
        self._check_decoder()
        seen: dict[int, str] = {}
        entries = []
        for i, r in enumerate(self._readers):
            for sid in r.ids():
                if sid in seen:
                    raise InputError(r.path, "samples", f"sample {sid} is also in {seen[sid]}")
                seen[sid] = str(r.path)
                entries.append(_Entry(i, sid))
        entries.sort(key=lambda e: e.sample_id)
        ids = np.array([e.sample_id for e in entries], dtype=np.int64)
        if split_file is not None:
            check_split(split_file, self.split_seed)
        if split != "all" and ids.size:
            mask = split_of(ids, self.split_seed) == split
            entries = [e for e, m in zip(entries, mask, strict=True) if m]
        self._entries = entries

    # -- bookkeeping --------------------------------------------------------------------------

    def ids(self) -> list[int]:
        """The sample ids of the dataset (its split), ascending."""
        return [e.sample_id for e in self._entries]

    def split_record(self) -> dict[str, Any]:
        """The split of every sample in the shards (all subsets), for :func:`save_split`."""
        return split_record((sid for r in self._readers for sid in r.ids()), seed=self.split_seed)

    def provenance(self) -> Provenance:
        """The shards' camera, decoder, target model and split (:class:`SplitInfo` of
        :data:`SPLIT_RULE`), data: the shards' path."""
        return Provenance(
            self.config, self.decoder_settings, self.target_settings,
            SplitInfo(SPLIT_RULE, self.split_seed, SPLIT_FRACTIONS), str(self.source),
        )  # fmt: skip

    def __len__(self) -> int:
        return len(self._entries)

    # -- items --------------------------------------------------------------------------------

    def _corrupt(self, exc: CorruptShardError) -> None:
        if self.on_corrupt == "raise":
            raise exc
        log.warning("skipping corrupt sample: %s", exc)

    def __getitem__(self, index: int | tuple[int, int]) -> dict[str, Any] | None:
        if isinstance(index, tuple):
            epoch, index = (int(v) for v in index)
        else:
            epoch = self.epoch
        entry = self._entries[index]
        reader = self._readers[entry.reader]
        sid = entry.sample_id
        window = self._window_of(sid, epoch) if self.window else None
        decoder = self.window_decoder(*window) if window else self.decoder()
        try:  # a window's sample reads the rows its lenses cover only (HDF5 shards)
            sample = reader.read(sid, _rows_of(decoder) if window else None)
            raw = sample.raw
            want = sensor_shape(self.grid.pixels)
            if raw.shape != want:
                raise CorruptShardError(reader.path, sid, f"raw is {raw.shape}, the camera {want}")
            why = nonfinite(raw, "pixels")
            if why:
                raise CorruptShardError(reader.path, sid, f"raw: {why}")
            lo, hi = float(raw.min()), float(raw.max())
            if lo < 0.0 or hi > 1.0:
                raise CorruptShardError(reader.path, sid, f"raw outside [0, 1] ({lo}, {hi})")
            why = nonfinite(sample.particles)
            if why:
                raise CorruptShardError(reader.path, sid, f"particles: {why}")
            baked = NoiseSpec.from_attrs(sample.attrs).kind != "none"
        except CorruptShardError as exc:
            self._corrupt(exc)
            return None
        except ValueError as exc:  # unreadable noise attributes
            self._corrupt(CorruptShardError(reader.path, sid, str(exc)))
            return None
        mu = 0.0
        if not baked:
            raw, mu = self.augmented(raw, decoder, rng_for(self.seed, epoch, sid))  # the one seeding rule
        particles = sample.particles
        if not self.mla_frame.is_identity:
            particles = self.mla_frame.particles_to_mla(particles)
        meta = dict(
            id=sid, epoch=epoch, shard=str(reader.path), concentration_ppm=sample.concentration_ppm,
            noise_mu=mu, particles=int(sample.particles.shape[0]),
            raw_scale=float(sample.attrs.get("raw_scale", 1.0)),
        )  # fmt: skip
        if window:
            return {**self.window_item(raw, particles, decoder, *window, **meta), "window": window}
        return self.item(raw, particles, decoder, **meta)

    def _window_of(self, sid: int, epoch: int) -> tuple[int, int]:
        """(j0, i0) of sample ``sid``'s window: drawn anew every epoch in the training split,
        the same in every epoch in the others (a fixed validation set)."""
        e = epoch if self.split == "train" else 0
        rng = np.random.default_rng(seed_sequence(self.seed, e, sid, 2))
        nx, ny, _ = self.voxels.counts
        n = self.window
        return int(rng.integers(0, nx - n + 1)), int(rng.integers(0, ny - n + 1))


def _rows_of(decoder) -> tuple[int, int]:
    """(r0, r1): the raw rows a decoder reads (its footprint's)."""
    rows = decoder.footprint[0]
    if isinstance(rows, slice):
        return int(rows.start or 0), int(rows.stop)
    rows = np.asarray(rows)
    return int(rows.min()), int(rows.max()) + 1


def collate(items: list[dict[str, Any] | None]) -> dict[str, Any] | None:
    """``default_collate`` without the skipped (``None``) items; None when all were skipped."""
    kept = [it for it in items if it is not None]
    return default_collate(kept) if kept else None
