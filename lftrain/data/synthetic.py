"""On-the-fly training data: fresh random particle fields rendered by the exact analytic tracer
(issue 11). A small-camera image renders in tens of milliseconds, so a training run need not be
limited to the few thousand fields a shard folder holds.

Item ``g`` of a stream (a global sample number: epoch e of a run of N samples per epoch holds
``g = e N ... (e + 1) N - 1``) is a pure function of (seed, stream, g):

* its concentration cycles over the camera config's ``particles.concentration_ppm``
  (``g % len``), as in ``lfsim render``;
* its particle field is drawn by :func:`lfsim.fields.particles.generate_particles` from
  ``seed_sequence(seed, stream, g, 0)``, its augmentation noise (the paper's, mu log-uniform in
  :data:`lfsim.data.noise.PAPER_MU_RANGE`) from ``rng_for(seed, stream, g, 1)``
  (:func:`lfsim.data.noise.seed_sequence`, the one seeding rule);
* the image is :func:`lfsim.renderers.analytic.render_image` on one thread (so the bytes do not depend on
  the thread count), normalised to its maximum like a shard's ``raw``.

So any item can be made alone, in any DataLoader worker, and ``--resume`` continues exactly.

**Symmetries** (``symmetries`` K = 1, 2, 4 or 8): the camera is symmetric under x -> -x,
y -> -y and, when square, x <-> y (lenses and pixels centred on the axis, docs/conventions.md),
so the raw image of a mirrored field is the mirrored raw image (columns reversed for x -> -x,
rows for y -> -y, the transpose for x <-> y; exact up to float rounding: tested against a
render of the mirrored field). With K > 1, items ``g = K r ... K r + K - 1`` share render r:
its field under the first K elements of the dihedral group (identity, flip x, flip y, both,
then the same after the transpose), each with its own noise. One render then feeds K training
samples: K times less rendering per sample, at the price of K related samples in a batch.
The worker keeps the last render, so consecutive items of a batch render once.
**Windows** (``window`` n > 0, issue 22): each render is a window of n x n lenses of the whole
camera, drawn uniformly anywhere over the volume's lens crop (its first voxel column and row
from ``seed_sequence(seed, stream, r, 2)``). The field is the whole camera's (the same table
:func:`lfsim.fields.particles.generate_particles` gives), of which only the particles whose
light can reach the window are rendered: those whose chief-ray position (Eq. 1 of
:mod:`lftrain.data.chiefray`) lies within the window widened by the largest defocus blur radius
over the volume's depth plus 2 lenses. So the window's pixels are exactly those of the whole
field's render (tested), with the light from outside its edges, at the cost of the few
particles near it. The views are the window's lenses (V, n, n), the target the voxels under
them (nz, n, n); with a ``chief-ray`` target the network never needs to know where the window
is. Mirroring maps the window with the field.
Streams keep data apart: :data:`TRAIN` for training, :data:`VALIDATION` for the fixed
validation set (its first ``n`` items, the same in every run with the same seed);
``lftrain evaluate`` and the benchmarks use fresh seeds of their own.

Items are dicts with the keys of :class:`lftrain.data.dataset.ShardDataset`'s (``views``, ``target``,
``id``, ``epoch``, ``concentration_ppm``, ``noise_mu``, ``particles``, ``raw_scale``,
``target_scale``, ``shard``) plus ``table`` (the particle table, float64 (P, 5)) when asked for.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
import torch.utils.data

from lfsim.camera.config import Config
from lfsim.camera.optics import Camera
from lfsim.common.settings import ConfigError
from lfsim.data.noise import PAPER_MU_RANGE, rng_for, seed_sequence
from lfsim.fields.particles import generate_particles
from lfsim.renderers.analytic import render_image
from lfsim.renderers.render import normalise
from lftrain.data.chiefray import to_chief_ray
from lftrain.data.samples import Provenance, SampleSource, SplitInfo
from lftrain.data.targets import TargetSettings

__all__ = ["TRAIN", "VALIDATION", "FieldStream", "mirrored", "mirrored_window"]

#: the largest in-memory cache of a fixed set (bytes): the small camera's 256 validation fields
#: take 0.25 GB; at paper scale (31 MB a sample) only the first 32 are kept
CACHE_BYTES = 1 << 30
#: stream keys (the first element of every seeding key after the seed)
TRAIN = 0
VALIDATION = 1


class FieldStream(SampleSource):
    """A map-style dataset of ``length`` fresh fields: index i is global sample ``offset + i``
    of the stream (module docstring). ``set_epoch(e)`` moves the window to
    ``offset = e * length`` (what :func:`lftrain.lfdnn.fit.fit` calls before each epoch), so every epoch
    sees new fields.

    Args:
        config: the camera (and the particle settings: diameters, illumination, concentrations).
        length: samples per epoch (> 0).
        seed: the run's seed. stream: :data:`TRAIN`, :data:`VALIDATION` or another integer.
        noise_mu: the augmentation's range of mu, or None for none (validation).
        views, orientation, interpolation: the decoder settings (:func:`lftrain.data.decode.decoder_for`).
        target: the voxel target model (default: trilinear, :func:`lftrain.data.targets.voxelize`).
        fixed: True: index i is always sample i (a validation or test set); False: the window
            moves with the epoch.
        with_table: add the particle table to each item (evaluation).
        symmetries: K, mirrored copies per render (module docstring).
        window: n > 0: windows of n x n lenses drawn anywhere (module docstring; n odd, one
            voxel per lens, ``orientation="object"``); 0: the whole volume.
    """

    #: the fields are fresh every epoch: the training loop keeps their order (items that share a
    #: render under ``symmetries`` > 1 then render once, in one worker)
    shuffle = False

    def __init__(
        self,
        config: Config,
        length: int,
        *,
        seed: int = 0,
        stream: int = TRAIN,
        noise_mu: tuple[float, float] | None = PAPER_MU_RANGE,
        views: str = "all",
        orientation: str = "object",
        interpolation: str = "bilinear",
        target: TargetSettings | None = None,
        fixed: bool = False,
        with_table: bool = False,
        symmetries: int = 1,
        window: int = 0,
    ):
        if length < 1:
            raise ValueError(f"length must be >= 1 samples (got {length})")
        square = config.sensor.pixels[0] == config.sensor.pixels[1] and (
            config.mla.lenses[0] == config.mla.lenses[1]
        )
        if symmetries not in (1, 2, 4, 8) or (symmetries == 8 and not square):
            raise ValueError(
                f"symmetries must be 1, 2, 4 or 8 (8 only for a square sensor; got {symmetries})"
            )
        self.symmetries = int(symmetries)
        # a fixed set (validation) is kept in memory when it fits in CACHE_BYTES: it is the same
        # every epoch, and rendering it again would cost as much as a tenth of an epoch
        self._cache: dict[int, dict[str, Any]] | None = {} if fixed else None
        self._last: tuple[int, float, np.ndarray, np.ndarray, float] | None = None
        camera = Camera.from_config(config)
        if not camera.mla_aligned:  # mirroring a raw image is no symmetry of a rotated
            # or shifted lattice, and the views would be in the MLA's frame: train on the
            # aligned camera, whose model reconstructs a misaligned one too (docs/decode.md)
            field = "mla.rotation_deg" if camera.mla_rotation else "mla.offset_um"
            raise ConfigError(
                config.name or "the camera config",
                field,
                "on-the-fly training renders the aligned camera: a misaligned MLA is decoded "
                "in its own frame, where a model of the aligned camera applies (train on the "
                "config without rotation_deg/offset_um)",
            )
        self.length = int(length)
        self.seed, self.stream = int(seed), int(stream)
        self.noise_mu = noise_mu
        self.fixed = fixed
        self.with_table = with_table
        self._set_camera(
            config, camera, None, views, orientation, interpolation, target or TargetSettings()
        )
        self._set_window(window, orientation)
        self._check_decoder()

    def window_at(self, r: int) -> tuple[int, int]:
        """(j0, i0): the first voxel column (x) and row (y) of render ``r``'s window (before
        mirroring)."""
        rng = np.random.default_rng(seed_sequence(self.seed, self.stream, r, 2))
        nx, ny, _ = self.voxels.counts
        n = self.window
        return int(rng.integers(0, nx - n + 1)), int(rng.integers(0, ny - n + 1))

    def _window_bounds_mm(self, j0: int, i0: int) -> tuple[float, float, float, float]:
        """(x_lo, x_hi, y_lo, y_hi) of the window's voxels, mm (faces)."""
        h = self.voxels.voxel
        x_lo = -0.5 * self.voxels.size[0] + j0 * h
        y_lo = -0.5 * self.voxels.size[1] + i0 * h
        return x_lo, x_lo + self.window * h, y_lo, y_lo + self.window * h

    def reaching(self, table: np.ndarray, j0: int, i0: int) -> np.ndarray:
        """The rows of ``table`` whose light can reach window (j0, i0) (module docstring)."""
        x_lo, x_hi, y_lo, y_hi = self._window_bounds_mm(j0, i0)
        c = to_chief_ray(table[:, :3], self.camera.object_distance)
        g = self._margin_mm
        keep = (c[:, 0] > x_lo - g) & (c[:, 0] < x_hi + g) & (c[:, 1] > y_lo - g) & (c[:, 1] < y_hi + g)
        return table[keep]

    def provenance(self) -> Provenance:
        """Split rule ``"stream"`` (training stream :data:`TRAIN`, validation
        :data:`VALIDATION`, the seed), data ``analytic:NAME`` (the camera's name; with windows
        ``analytic:NAME:window=N``)."""
        data = f"analytic:{self.config.name or self.config.source}"
        return Provenance(
            self.config, self.decoder_settings, self.target_settings,
            SplitInfo("stream", self.seed, (1.0, 0.0, 0.0)),
            data + (f":window={self.window}" if self.window else ""),
        )  # fmt: skip

    def __len__(self) -> int:
        return self.length

    def sample_id(self, index: int, epoch: int | None = None) -> int:
        """The global sample number of ``index`` in ``epoch`` (default: the current one)."""
        if not 0 <= index < self.length:
            raise IndexError(f"index {index} outside 0 .. {self.length - 1}")
        e = self.epoch if epoch is None else epoch
        return int(index) if self.fixed else int(e) * self.length + int(index)

    def field(self, r: int) -> tuple[float, np.ndarray]:
        """(concentration_ppm, particle table (P, 5) float64) of render ``r`` (= the global
        sample number when ``symmetries`` is 1)."""
        levels = self.config.particles.concentration_ppm
        c = float(levels[r % len(levels)])
        return c, generate_particles(self.config, c, seed_sequence(self.seed, self.stream, r, 0))

    def _render(self, r: int) -> tuple[float, np.ndarray, np.ndarray, float]:
        """(C, table, raw, raw_scale) of render r, kept for the next item of the same render
        (with windows: the particles that reach render r's window only)."""
        if self._last is None or self._last[0] != r:
            c, table = self.field(r)
            if self.window:
                table = self.reaching(table, *self.window_at(r))
            raw, scale = self.raw(table)
            self._last = (r, c, table, raw, scale)
        return self._last[1:]

    def raw(self, table: np.ndarray) -> tuple[np.ndarray, float]:
        """The exact raw image of a particle table, normalised to [0, 1]: (raw float32, scale)."""
        image, _ = render_image(self.camera, table, threads=1)
        return normalise(image)

    def __getitem__(self, index: int | tuple[int, int]) -> dict[str, Any]:
        if isinstance(index, tuple):
            epoch, index = (int(v) for v in index)
        else:
            epoch = self.epoch
        g = self.sample_id(int(index), epoch)
        if self._cache is not None and g in self._cache:
            return {**self._cache[g], "epoch": epoch}
        r, k = divmod(g, self.symmetries)
        c, table, raw, scale = self._render(r)
        raw, table = mirrored(raw, table, k)
        meta = dict(
            id=g, epoch=epoch, shard=f"analytic:{self.seed}:{self.stream}", concentration_ppm=c,
            particles=int(table.shape[0]), raw_scale=float(scale),
        )  # fmt: skip
        if self.window:
            j0, i0 = mirrored_window(self.window_at(r), k, self.voxels.counts, self.window)
            decoder = self.window_decoder(j0, i0)
            raw, mu = self.augmented(raw, decoder, rng_for(self.seed, self.stream, g, 1))
            item = self.window_item(raw, table, decoder, j0, i0, noise_mu=mu, **meta)
            item["window"] = (j0, i0)
        else:
            decoder = self.decoder()
            raw, mu = self.augmented(raw, decoder, rng_for(self.seed, self.stream, g, 1))
            item = self.item(raw, table, decoder, noise_mu=mu, **meta)
        if self.with_table:
            item["table"] = torch.from_numpy(table)  # float64, as generated
        if self._cache is not None:
            per_item = item["views"].numel() * 4 + item["target"].numel() * 4
            if (len(self._cache) + 1) * per_item <= CACHE_BYTES:
                self._cache[g] = item
        return item


def mirrored_window(
    start: tuple[int, int], k: int, counts: tuple[int, ...], n: int
) -> tuple[int, int]:
    """Window ``start`` (j0, i0) under element ``k`` of :func:`mirrored` (flips, then the
    transpose), on a grid of ``counts`` (nx, ny, ...) voxels."""
    j0, i0 = start
    nx, ny = counts[0], counts[1]
    if k & 1:
        j0 = nx - n - j0
    if k & 2:
        i0 = ny - n - i0
    if k & 4:
        j0, i0 = i0, j0
    return j0, i0


def mirrored(raw: np.ndarray, table: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Element ``k`` (0 ... 7) of the dihedral group applied to a raw image (rows = y, cols = x)
    and its particle table (copies): bit 0 flips x, bit 1 flips y, bit 2 swaps x and y (after
    the flips). k = 0 is the identity."""
    raw = np.array(raw, dtype=np.float32, copy=True)
    t = np.array(table, dtype=np.float64, copy=True)
    if k & 1:
        raw, t[:, 0] = raw[:, ::-1], -t[:, 0]
    if k & 2:
        raw, t[:, 1] = raw[::-1, :], -t[:, 1]
    if k & 4:
        raw, t[:, [0, 1]] = raw.T, t[:, [1, 0]]
    return np.ascontiguousarray(raw), t
