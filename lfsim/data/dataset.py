"""Rendering a dataset: samples -> shards, resumable, parallel and splittable across a cluster.

Sample ``i`` of a run is fully determined by (config, master seed, i, run settings):

* its concentration cycles over ``particles.concentration_ppm`` (``i % len``) unless fixed;
* its particle field and its render seed come from ``SeedSequence(master_seed, spawn_key=(i, k))``
  with k = 0 (particles), 1 (rays), 2 (baked noise), so any sample can be re-rendered alone and
  the bytes of a shard do not depend on workers, batches, shards split or restarts.

A pair run (``flow`` and ``dt_s`` set: ``lfsim render --flow SPEC --dt S``) renders ``count``
image pairs of a known flow (:mod:`lfsim.fields.flows`, :mod:`lfsim.fields.pairs`): pair p is samples 2p (frame
A) and 2p + 1 (frame B). Its concentration is the p-th, its fields come from stream k = 0 (frame
A) and k = 3 (the particles that come in) of key p, and each frame's rays and noise from streams
1 and 2 of its own sample id. Shard s holds pairs ``[s K, (s + 1) K)``, 2K samples, written as
shard schema 2.

Shard ``s`` holds samples ``[s K, (s + 1) K)`` (K = ``samples_per_shard``) in
``OUT/shard-SSSSS.h5`` (or ``.exr``); ``OUT/run.toml`` records the resolved config, the run's
settings and its identity (:func:`run_identity`), and a resumed run must match it. A shard is
written atomically. On resume every file named like a shard must be this run's: verified and
checked against the identity (its own attributes) it is kept, damaged it is rendered again; a
shard of another run, a file that is no shard, a shard beyond ``count`` is refused, naming it,
and never deleted. One render at a time writes into a folder (a lock), memory and disk are
estimated before anything is written (docs/reliability.md).
"""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import hashlib
import itertools
import math
import multiprocessing as mp
import os
import re
import signal
import sys
import tempfile
import tomllib
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
from tqdm import tqdm

from lfsim.camera.config import Config, to_toml
from lfsim.camera.load import parse_config
from lfsim.camera.optics import Camera, particles_per_ppm
from lfsim.common import sysinfo  # its memory and disk probes, looked up per call
from lfsim.common.errors import EnvironmentFailure, environment_failure, raise_if_signalled
from lfsim.common.io import LockHeld, hold_lock, lock_holder, write_bytes
from lfsim.common.settings import ConfigError, build, load_toml, toml_value
from lfsim.common.sysinfo import format_bytes
from lfsim.data import shards
from lfsim.data.noise import NoiseSpec, seed_sequence
from lfsim.fields import flows
from lfsim.fields.pairs import PairSettingsError, check_pair_settings, pair_particles
from lfsim.fields.particles import generate_particles
from lfsim.renderers import diffraction, render
from lfsim.renderers.mitsuba_env import use_variant
from lfsim.renderers.render import (
    DEFAULT_RAYS,
    DEFAULT_SAMPLING,
    RENDERERS,
    SAMPLINGS,
    Renderer,
    Sampling,
    normalise,
)
from lfsim.renderers.scene import load_scene

#: the microlens diffraction wavelengths a run may ask for (nm): 0 (none) up to the near infrared
DIFFRACTION_RANGE_NM = (0.0, 2000.0)

RUN_FILE = "run.toml"
#: the largest seed and count (seeds and sample ids are stored as int64 attributes)
MAX_INT64 = 2**63 - 1
#: the most rays per particle: the ray index is a 32-bit integer, and one particle's rays form
#: one kernel launch at most
MAX_RAYS = 2**30


class RunError(Exception):
    """A run that cannot start or go on; the message names the option, file or folder."""


@dataclass(frozen=True)
class RunSettings:
    """Everything besides the config that decides the bytes of a dataset.

    Read back from ``run.toml``'s ``[run]`` table with :func:`lfsim.common.settings.build`; checks its
    own fields in :meth:`validate` (which :func:`render_dataset` calls too)."""

    count: int
    seed: int = 0
    renderer: Renderer = "mitsuba"
    rays_per_particle: int = DEFAULT_RAYS  # 0 for the analytic renderer (it is exact)
    sampling: Sampling = DEFAULT_SAMPLING  # used by the mitsuba renderer only
    concentration_ppm: float = 0.0  # 0: cycle over the config's list
    samples_per_shard: int = 100
    format: Literal["hdf5", "exr"] = "hdf5"
    noise: str = "none"  # a NoiseSpec text (lfsim.data.noise)
    diffraction_nm: float = 0.0  # microlens diffraction (lfsim.renderers.diffraction); 0: geometric only
    flow: str = "none"  # a flow spec (lfsim.fields.flows): image pairs; "none": single frames
    dt_s: float = 0.0  # the time between the frames of a pair (s); 0 without a flow

    #: fields a single-frame run leaves out of run.toml (so its file and identity are what they
    #: were before pairs existed)
    _PAIR_FIELDS = ("flow", "dt_s")

    @property
    def pairs(self) -> bool:
        """Whether this run renders image pairs."""
        return self.flow != "none"

    @property
    def frames(self) -> int:
        """Samples per item of ``count``: 2 for a pair run (frames A and B), else 1."""
        return 2 if self.pairs else 1

    def validate(self, source: str | None = None) -> None:
        """Raise :class:`ConfigError` naming the first field (``count``, ``rays_per_particle``,
        ...) whose value a run cannot use; the message reads after the field's name."""

        def bad(field: str, message: str) -> ConfigError:
            return ConfigError(source or "<run settings>", field, message)

        if not self.count > 0:
            raise bad("count", f"must be a positive number of samples (got {self.count})")
        if not self.samples_per_shard > 0:
            raise bad("samples_per_shard", f"must be > 0 (got {self.samples_per_shard})")
        if not self.samples_per_shard <= MAX_INT64:
            raise bad(
                "samples_per_shard",
                f"must be at most 2^63 - 1 (it is stored as int64; got {self.samples_per_shard})",
            )
        if self.renderer not in RENDERERS:
            raise bad("renderer", f"must be one of {', '.join(RENDERERS)} (got {self.renderer!r})")
        if self.sampling not in SAMPLINGS:
            raise bad("sampling", f"must be one of {', '.join(SAMPLINGS)} (got {self.sampling!r})")
        if self.format not in ("hdf5", "exr"):
            raise bad("format", f"must be hdf5 or exr (got {self.format!r})")
        if self.renderer == "analytic":
            if self.rays_per_particle != 0:
                raise bad(
                    "rays_per_particle",
                    f"must be 0 for renderer 'analytic' (it is exact; got {self.rays_per_particle})",
                )
        elif not self.rays_per_particle >= 1:
            raise bad("rays_per_particle", f"must be >= 1 (got {self.rays_per_particle})")
        if not self.count <= MAX_INT64:
            raise bad("count", f"must be at most 2^63 - 1 (sample ids are int64; got {self.count})")
        if not self.rays_per_particle <= MAX_RAYS:
            raise bad(
                "rays_per_particle",
                f"must be at most 2^30 = {MAX_RAYS} (got {self.rays_per_particle})",
            )
        if not self.seed >= 0:
            raise bad("seed", f"must be >= 0 (got {self.seed})")
        if not self.seed <= MAX_INT64:
            raise bad("seed", f"must be at most 2^63 - 1 (it is stored as int64; got {self.seed})")
        if not (math.isfinite(self.concentration_ppm) and self.concentration_ppm >= 0):
            raise bad(
                "concentration_ppm",
                f"must be > 0 ppm, or 0 to cycle over the config's list (got {self.concentration_ppm})",
            )
        lo, hi = DIFFRACTION_RANGE_NM
        if not lo <= self.diffraction_nm <= hi:
            raise bad(
                "diffraction_nm", f"must lie in [{lo:g}, {hi:g}] nm (got {self.diffraction_nm})"
            )
        try:
            NoiseSpec.parse(self.noise)
        except ValueError as exc:
            raise bad("noise", f"is not a noise spec: {exc}") from None
        if not math.isfinite(self.dt_s):
            raise bad("dt_s", f"must be finite (got {self.dt_s})")
        if self.pairs:
            try:
                flows.parse_flow(self.flow, source or "<run settings>")
            except ConfigError as exc:
                raise bad("flow", f"{exc.field}: {exc.message}") from None
            if not self.dt_s > 0:
                raise bad("dt_s", f"must be > 0 s with a flow (got {self.dt_s})")
            if not self.count <= MAX_INT64 // 2:
                raise bad("count", f"must be at most 2^62 pairs (got {self.count})")
        elif self.dt_s != 0:
            raise bad("dt_s", f"applies to image pairs only: give a flow too (got {self.dt_s})")

    def resolved(self) -> RunSettings:
        """The same run with its noise and flow specs in canonical text (what ``run.toml``
        records)."""
        flow = flows.flow_to_text(flows.parse_flow(self.flow)) if self.pairs else self.flow
        return dataclasses.replace(self, noise=NoiseSpec.parse(self.noise).to_text(), flow=flow)

    def to_toml(self) -> str:
        lines = ["[run]"]
        for f in dataclasses.fields(self):
            if f.name in self._PAIR_FIELDS and not self.pairs:
                continue
            lines.append(f"{f.name} = {toml_value(getattr(self, f.name))}")
        return "\n".join(lines) + "\n"

    @property
    def num_shards(self) -> int:
        return -(-self.count // self.samples_per_shard)

    def shard_items(self, shard: int) -> range:
        """The items (samples, or pairs in a pair run) of shard ``shard``."""
        k = self.samples_per_shard
        return range(shard * k, min(self.count, (shard + 1) * k))

    def shard_ids(self, shard: int) -> list[int]:
        """The sample ids of shard ``shard`` (a pair run: both frames of each pair)."""
        f = self.frames
        return [f * i + j for i in self.shard_items(shard) for j in range(f)]

    def shard_path(self, out: Path, shard: int) -> Path:
        return out / f"shard-{shard:05d}{'.exr' if self.format == 'exr' else '.h5'}"


def seed_for(master_seed: int, sample_id: int, stream: int) -> np.random.SeedSequence:
    """The seed sequence of one sample's stream (0 particles, 1 rays, 2 noise): the one seeding
    rule (:func:`lfsim.data.noise.seed_sequence`) with key (sample, stream)."""
    return seed_sequence(master_seed, sample_id, stream)


def seed_int(master_seed: int, sample_id: int, stream: int) -> int:
    """A 63-bit integer seed for one sample's stream (fits HDF5's int64 attributes)."""
    words = seed_for(master_seed, sample_id, stream).generate_state(2, np.uint32)
    return (int(words[0]) | (int(words[1]) << 32)) & ((1 << 63) - 1)


def concentration_of(cfg: Config, run: RunSettings, sample_id: int) -> float:
    """The concentration of a sample (in a pair run: of its pair, the same for both frames)."""
    if run.concentration_ppm > 0:
        return run.concentration_ppm
    cs = cfg.particles.concentration_ppm
    item = sample_id // run.frames
    return cs[item % len(cs)]


# --------------------------------------------------------------------------------------------
# one shard


class SampleRenderer:
    """Renders samples of one run alone (``SampleRenderer(cfg, run).sample(i)``); holds what a
    worker needs across samples: the camera, and the Mitsuba scene if any."""

    def __init__(
        self,
        cfg: Config,
        run: RunSettings,
        variant: str | None = None,
        threads: int | None = None,
    ):
        self.cfg, self.run = cfg, run
        self.threads = threads  # CPUs for one image (None: all of them)
        self.cam = Camera.from_config(cfg)
        self.flow = flows.parse_flow(run.flow) if run.pairs else None
        self._pair_cache: tuple[int, tuple[np.ndarray, np.ndarray]] | None = None
        self.scene = None
        if run.renderer in ("mitsuba", "ptracer"):
            use_variant(variant)
            import drjit as dr  # heavy: Mitsuba (after use_variant set the variant)

            if threads:
                dr.set_thread_count(threads)
            self.scene = load_scene(cfg, variant)

    def pair_tables(self, pair_id: int) -> tuple[np.ndarray, np.ndarray]:
        """The particle tables (float64) of frames A and B of pair ``pair_id`` (kept for the
        second frame)."""
        if self._pair_cache is None or self._pair_cache[0] != pair_id:
            cfg, run = self.cfg, self.run
            c = concentration_of(cfg, run, 2 * pair_id)
            a, b, _ = pair_particles(
                cfg,
                self.flow,
                run.dt_s,
                c,
                seed_for(run.seed, pair_id, 0),
                seed_for(run.seed, pair_id, 3),
            )
            self._pair_cache = (pair_id, (a, b))
        return self._pair_cache[1]

    def sample(self, sample_id: int) -> shards.Sample:
        cfg, run = self.cfg, self.run
        c = concentration_of(cfg, run, sample_id)
        if run.pairs:
            pair, frame = divmod(sample_id, 2)
            table = self.pair_tables(pair)[frame]
        else:
            table = generate_particles(cfg, c, seed_for(run.seed, sample_id, 0))
        rseed = seed_int(run.seed, sample_id, 1)
        if run.renderer == "analytic":
            res = render.render_analytic(self.cam, table, self.threads)
        elif run.renderer == "ptracer":
            res = render.render_ptracer(self.scene, table, run.rays_per_particle, rseed)
        else:
            res = render.render_mitsuba(
                self.scene, table, run.rays_per_particle, rseed, run.sampling
            )
        image = diffraction.apply(self.cam, res.image, run.diffraction_nm)
        raw, scale = normalise(image)
        spec = NoiseSpec.parse(run.noise)
        attrs: dict = {
            "raw_scale": scale,
            "flux_total": res.flux_total,
            "flux_on_sensor": res.flux_on_sensor,
            "diffraction_nm": float(run.diffraction_nm),
        }
        if run.pairs:
            attrs.update(pair_id=pair, frame=frame, dt_s=float(run.dt_s))
        if spec.kind != "none":
            raw = spec.apply(raw, np.random.default_rng(seed_for(run.seed, sample_id, 2))).astype(
                np.float32
            )
        attrs.update(spec.to_attrs())
        return shards.Sample(
            id=sample_id,
            raw=raw,
            particles=table.astype(np.float32),
            seed=rseed,
            concentration_ppm=float(c),
            renderer=run.renderer,
            rays_per_particle=0 if run.renderer == "analytic" else run.rays_per_particle,
            attrs=attrs,
        )


_worker_state: dict = {}


def _init_renderer(cfg_toml: str, cfg_source: str, run: RunSettings, variant, threads) -> None:
    cfg = parse_config(tomllib.loads(cfg_toml), cfg_source)
    _worker_state["r"] = SampleRenderer(cfg, run, variant, threads)


def _init_worker_process(
    cfg_toml: str, cfg_source: str, run: RunSettings, variant, threads
) -> None:
    """The initialiser of a pool worker (a spawned process, never the main one): Ctrl-C reaches
    the whole process group, and the parent decides when to stop (it terminates the pool)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    _init_renderer(cfg_toml, cfg_source, run, variant, threads)


def _render_shard(
    shard: int, out: str, on_sample: Callable[[int], None] | None = None
) -> tuple[int, int]:
    r: SampleRenderer = _worker_state["r"]
    run = r.run
    samples = []
    for i in run.shard_ids(shard):
        raise_if_signalled()  # a Ctrl-C or SIGTERM that a finaliser swallowed
        samples.append(r.sample(i))
        if on_sample:
            on_sample(1)
    root = {
        "master_seed": run.seed,
        "shard_index": shard,
        "samples_per_shard": run.samples_per_shard,
        "sampling": run.sampling,
        "noise": run.noise,
    }
    if run.pairs:
        root.update(flow=run.flow, dt_s=float(run.dt_s))
    path = run.shard_path(Path(out), shard)
    try:
        shards.write_shard(
            path, samples, config_toml=to_toml(r.cfg), fmt=run.format, root_attrs=root
        )
    except OSError as exc:  # a full disk, a folder gone read-only: name the shard
        raise environment_failure(exc, path) from None
    return shard, len(samples)


def _render_shard_in_worker(args: tuple[int, str]) -> tuple[int, int]:
    return _render_shard(*args)


# --------------------------------------------------------------------------------------------
# a whole run: identity, the folder's lock, what is kept, estimates


@dataclass
class RunReport:
    rendered: list[int]
    kept: list[int]
    replaced: list[int]  # corrupt or incomplete shards of this run found on resume, rendered again
    samples: int


def run_identity(cfg: Config, run: RunSettings) -> dict:
    """What makes a shard this run's (recorded in ``run.toml``'s ``[identity]`` table and checked
    against every kept shard's own attributes): the shard schema, the config (its SHA-256 of the
    resolved TOML), the master seed, renderer, rays, sampling, noise, diffraction, fixed
    concentration, samples per shard and format, and for a pair run the flow spec and dt (its
    shards are schema 2; a single-frame run's identity is what it was before pairs). ``count``
    is not in it: a run may be extended or cut (sample i depends only on i)."""
    ident = {
        "schema_version": (
            shards.PAIR_SCHEMA_VERSION if run.pairs else shards.SINGLE_SCHEMA_VERSION
        ),
        "config_sha256": hashlib.sha256(to_toml(cfg).encode()).hexdigest(),
        "seed": run.seed,
        "renderer": run.renderer,
        "rays_per_particle": run.rays_per_particle,
        "sampling": run.sampling,
        "noise": run.noise,
        "diffraction_nm": float(run.diffraction_nm),
        "concentration_ppm": float(run.concentration_ppm),
        "samples_per_shard": run.samples_per_shard,
        "format": run.format,
    }
    if run.pairs:
        ident.update(flow=run.flow, dt_s=float(run.dt_s))
    return ident


def run_toml_text(cfg: Config, run: RunSettings) -> str:
    """``OUT/run.toml``: the run's settings, the resolved config, the run identity."""
    ident = run_identity(cfg, run)
    lines = ["", "[identity]", "# what every shard of this run shares (checked on resume)"]
    lines += [f"{k} = {toml_value(v)}" for k, v in ident.items()]
    return (
        f"# lfsim render: resolved config and run settings\n{run.to_toml()}\n{to_toml(cfg)}"
        + "\n".join(lines)
        + "\n"
    )


def _run_tables(data: dict) -> dict:
    """run.toml's parsed tables as {"run": ..., "config": ...} (the identity is derived)."""
    data = {k: (dict(v) if isinstance(v, dict) else v) for k, v in data.items()}
    data.pop("identity", None)
    table = data.pop("run", {})
    if isinstance(table, dict) and "name" in table:  # see load_run
        data["name"] = table.pop("name")
    return {"run": table, "config": data}


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def check_run_file(out: Path, cfg: Config, run: RunSettings) -> bool:
    """Check an existing ``OUT/run.toml`` against this run (only ``count`` may differ); raise
    :class:`RunError` naming what differs. Returns whether run.toml must be (re)written: it is
    missing, or records another count. Writes nothing."""
    path = out / RUN_FILE
    if not path.exists():
        return True
    old = _run_tables(load_toml(path))
    new = _run_tables(tomllib.loads(run_toml_text(cfg, run)))
    # --count may change: sample i depends only on i, so a run can be extended or cut
    old_count = old["run"].pop("count", None)
    new["run"].pop("count")
    if old != new:
        a, b = _flat(old), _flat(new)
        diffs = [
            f"{k}: {a.get(k)!r} -> {b.get(k)!r}"
            for k in sorted(set(a) | set(b))
            if a.get(k) != b.get(k)
        ]
        raise RunError(
            f"{path}: this folder was rendered with other settings ({'; '.join(diffs[:4])}); "
            "use another --out or the same options"
        )
    return old_count != run.count


def _write_run_file(out: Path, cfg: Config, run: RunSettings, *, replace: bool) -> None:
    """Write run.toml (flushed, atomically): replace it (a new count), or create it only when
    absent (a hard link of the finished temporary file: when a split part racing this one
    created it first, the two are compared instead)."""
    path = out / RUN_FILE
    data = run_toml_text(cfg, run).encode()
    if replace:
        write_bytes(path, data, what=RUN_FILE)
        return
    fd, tmp = tempfile.mkstemp(prefix=f".{RUN_FILE}.", suffix=".part", dir=out)
    try:
        try:
            os.fchmod(fd, 0o644)
            os.write(fd, data)
            os.fsync(fd)
        finally:
            os.close(fd)
        try:
            os.link(tmp, path)  # atomic create-if-absent
        except FileExistsError:
            check_run_file(out, cfg, run)  # another part was first: it must agree
        except OSError as exc:
            if exc.errno not in (errno.EPERM, errno.ENOTSUP, errno.EXDEV, errno.EMLINK):
                raise
            os.replace(tmp, path)  # no hard links here (some FUSE file systems)
    except OSError as exc:
        raise environment_failure(exc, path) from None
    finally:
        with contextlib.suppress(OSError):
            os.unlink(tmp)


class _NotThisRun(Exception):
    def __init__(self, field: str, have, want, sample: int | None = None):
        self.field, self.have, self.want, self.sample = field, have, want, sample
        super().__init__(field)


def _config_difference(shard_toml: str, cfg: Config) -> str | None:
    """The first config field in which a shard's config differs from ``cfg`` (None: same)."""
    try:
        have = _flat(tomllib.loads(shard_toml))
    except tomllib.TOMLDecodeError:
        return "config_toml (not TOML)"
    want = _flat(tomllib.loads(to_toml(cfg)))
    for k in sorted(set(have) | set(want)):
        if have.get(k) != want.get(k):
            return f"config {k}: {have.get(k)!r} there, {want.get(k)!r} here"
    return None


def _check_root_identity(reader, cfg: Config, run: RunSettings, shard: int) -> None:
    """Raise :class:`_NotThisRun` when a shard's file-level attributes are not this run's."""
    root = reader.root_attrs
    fmt = "exr" if run.format == "exr" else "hdf5"
    if reader.format != fmt:
        raise _NotThisRun("format", reader.format, fmt)
    diff = _config_difference(reader.config_toml, cfg)
    if diff:
        raise _NotThisRun(diff, None, None)
    for key, want in (
        ("master_seed", run.seed),
        ("shard_index", shard),
        ("samples_per_shard", run.samples_per_shard),
        ("sampling", run.sampling),
        ("noise", run.noise),
        ("flow", run.flow if run.pairs else "<missing>"),
        ("dt_s", float(run.dt_s) if run.pairs else "<missing>"),
    ):
        have = root.get(key, "<missing>")
        if have != want:
            raise _NotThisRun(key, have, want)


def _sample_checker(cfg: Config, run: RunSettings) -> Callable[[shards.Sample], None]:
    """The per-sample part of the identity: what sample i of this run must say about itself."""
    noise_attrs = NoiseSpec.parse(run.noise).to_attrs()
    rays = 0 if run.renderer == "analytic" else run.rays_per_particle

    def check(s: shards.Sample) -> None:
        for key, have, want in (
            ("renderer", s.renderer, run.renderer),
            ("rays_per_particle", s.rays_per_particle, rays),
            ("seed", s.seed, seed_int(run.seed, s.id, 1)),
            ("concentration_ppm", s.concentration_ppm, float(concentration_of(cfg, run, s.id))),
            (
                "diffraction_nm",
                s.attrs.get("diffraction_nm", "<missing>"),
                float(run.diffraction_nm),
            ),
            *((f"{k}", s.attrs.get(k, "<missing>"), v) for k, v in noise_attrs.items()),
            *(
                (k, s.attrs.get(k, "<missing>"), v)
                for k, v in (
                    (("pair_id", s.id // 2), ("frame", s.id % 2), ("dt_s", float(run.dt_s)))
                    if run.pairs
                    else ()
                )
            ),
        ):
            if have != want:
                raise _NotThisRun(key, have, want, s.id)

    return check


_SHARD_NAME = re.compile(r"shard-(\d+)\.(h5|exr)\Z")


def _refuse_foreign(path: Path, why: str) -> RunError:
    return RunError(
        f"{path}: not a shard of this run, or cannot be told to be one ({why}); lfsim render leaves files it did not write "
        "alone: move it away (or delete it), or use another --out"
    )


@dataclass
class _Plan:
    kept: list[int]
    redo: list[int]  # this run's shards found corrupt or incomplete: rendered again
    present: set[int]  # my shards with a file (kept or redo)


def _plan(
    out: Path,
    cfg: Config,
    run: RunSettings,
    shard_index: int,
    num_shards: int,
    log: Callable[[str], None],
) -> _Plan:
    """Look at what ``out`` holds, reading only: every file named like a shard must be one of
    this run's, within its count; this process's shards are verified (kept, or found corrupt
    and marked to render again). Raises :class:`RunError` naming the first file that does not
    belong (nothing is deleted)."""
    mine_files: dict[int, Path] = {}
    beyond: list[Path] = []
    for p in sorted(out.iterdir()) if out.is_dir() else []:
        if not (p.name.startswith("shard-") and p.suffix in (".h5", ".exr")):
            continue  # lftrain reads shard-*.h5 / shard-*.exr: those must all be this run's
        m = _SHARD_NAME.match(p.name)
        if p.is_dir():
            raise _refuse_foreign(p, "a folder")
        if not m or p != run.shard_path(out, int(m.group(1))):
            why = (
                f"a {p.suffix} file in a {run.format} run"
                if m and m.group(2) != ("exr" if run.format == "exr" else "h5")
                else "not a name lfsim render writes"
            )
            raise _refuse_foreign(p, why)
        s = int(m.group(1))
        if s >= run.num_shards:
            beyond.append(p)
        elif s % num_shards == shard_index:
            mine_files[s] = p
    if beyond:
        names = ", ".join(p.name for p in beyond[:3]) + (" ..." if len(beyond) > 3 else "")
        raise RunError(
            f"{out}: {len(beyond)} shard(s) beyond --count {run.count} ({names}, samples from "
            f"{run.num_shards * run.samples_per_shard} on); lftrain reads every shard of a folder: "
            "move them away, or give the --count that rendered them"
        )
    check = _sample_checker(cfg, run)
    kept, redo = [], []
    for s, path in sorted(mine_files.items()):
        want = run.shard_ids(s)
        try:
            with shards.open_shard(path) as reader:
                ids = reader.ids()
                _check_root_identity(reader, cfg, run, s)
        except shards.CorruptShardError as exc:
            raise _refuse_foreign(path, f"cannot be read as one: {exc.reason}") from None
        except shards.MissingFilterError as exc:
            raise RunError(str(exc)) from None
        except _NotThisRun as exc:
            raise _belongs_elsewhere(path, exc) from None
        except OSError as exc:
            raise environment_failure(exc, path) from None
        extra = sorted(set(ids) - set(want))
        if extra:
            if extra[-1] >= run.count * run.frames:
                raise RunError(
                    f"{path}: holds samples {ids[0]}..{ids[-1]}, but --count {run.count} ends at "
                    f"sample {run.count * run.frames - 1}; lftrain reads every sample of a shard: "
                    "move it away, or give the --count that rendered it"
                )
            raise _refuse_foreign(path, f"holds sample {extra[0]}, not one of shard {s}'s")
        try:
            shards.verify_shard(path, check_sample=check)
        except shards.CorruptShardError as exc:
            log(f"lfsim render: {exc}: this run's shard, rendering it again")
            redo.append(s)
            continue
        except _NotThisRun as exc:
            raise _belongs_elsewhere(path, exc) from None
        if len(ids) < len(want):  # the last shard of a shorter run: complete it
            log(
                f"lfsim render: {path}: holds samples {ids[0]}..{ids[-1]} of {want[0]}..{want[-1]} "
                "(a shorter --count): rendering it again with all of them"
            )
            redo.append(s)
            continue
        kept.append(s)
    return _Plan(kept, redo, set(mine_files))


def _belongs_elsewhere(path: Path, exc: _NotThisRun) -> RunError:
    where = f"sample {exc.sample}: " if exc.sample is not None else ""
    what = (
        exc.field
        if exc.have is None
        else f"{exc.field} is {exc.have!r} there, {exc.want!r} in this run"
    )
    return RunError(
        f"{path}: {where}belongs to another run ({what}); it is left as it is: move it away, "
        "use another --out, or render with that shard's settings"
    )


# -- estimates --------------------------------------------------------------------------------

#: bytes a worker needs besides its images: the Python, numpy and (Mitsuba) LLVM runtime, and
#: one batch of rays (BATCH_RAYS = 2^23 rays of ~40 bytes of Dr.Jit temporaries)
_BASE_BYTES = {"mitsuba": 700e6, "ptracer": 700e6, "analytic": 300e6}
#: the shard's bytes on disk per byte of float32 image, at least: noise-free images are mostly
#: dark and compress well (the tiny golden shards: 0.08); baked noise fills every pixel
_DISK_RATIO = {"none": 0.05, "noisy": 0.5}


@dataclass(frozen=True)
class Estimate:
    """The up-front figures of a run (bytes): ``memory_per_worker``, ``disk`` for the shards
    still to render (``disk_per_sample`` each, measured from kept shards when there are some)."""

    memory_per_worker: float
    disk: float
    disk_per_sample: float
    measured: bool  # disk_per_sample measured on kept shards (else the lower bound above)
    held_samples: int  # the samples a worker holds at once (a shard)
    particles: float  # particles per sample at the highest concentration


def estimate(cfg: Config, run: RunSettings, samples_todo: int, kept_files: list[Path]) -> Estimate:
    """Memory per worker and disk for ``samples_todo`` samples of this run.

    Memory: a worker holds a whole shard before writing it (K float32 images of rows x cols and
    their particle tables), builds the file in memory (compressed; as large again when noise is
    baked in), works on ~6 float64/uint64 copies of the image, plus the runtime
    (:data:`_BASE_BYTES`). Disk: the mean size per sample of the shards kept, else a lower
    bound (:data:`_DISK_RATIO` of the float32 image + the particle table).
    """
    cols, rows = cfg.sensor.pixels
    image = 4.0 * rows * cols
    c_max = run.concentration_ppm or max(cfg.particles.concentration_ppm)
    particles = c_max * particles_per_ppm(cfg)
    table = particles * 5 * 4
    k = min(run.samples_per_shard, run.count) * run.frames  # the samples a worker holds at once
    noisy = NoiseSpec.parse(run.noise).kind != "none"
    memory = (
        k * (image + table) * (2.0 if noisy else 1.5)
        + 6 * 2 * image
        + particles * 200  # particle tables in float64 and the per-particle Dr.Jit arrays
        + _BASE_BYTES[run.renderer]
    )
    measured = [p.stat().st_size for p in kept_files if p.exists()]
    if measured:
        per_sample = sum(measured) / (len(measured) * run.samples_per_shard * run.frames)
    else:
        per_sample = _DISK_RATIO["noisy" if noisy else "none"] * image + table + 2e3
    return Estimate(memory, per_sample * samples_todo, per_sample, bool(measured), k, particles)


def _check_estimates(
    est: Estimate,
    out: Path,
    workers: int,
    samples_todo: int,
    *,
    check_space: bool,
    check_memory: bool,
) -> None:
    if check_memory:
        avail = sysinfo.available_memory_bytes()
        need = workers * est.memory_per_worker
        if avail is not None and need > avail:
            raise RunError(
                f"this run needs about {format_bytes(need)} of memory ({workers} worker(s) x "
                f"{format_bytes(est.memory_per_worker)}: a worker holds a whole shard, "
                f"{est.held_samples} image(s), in memory, with up to {est.particles:.3g} "
                f"particles per image), {format_bytes(avail)} are available: lower --workers, "
                "--samples-per-shard or the concentration (or add --no-memory-check)"
            )
    if check_space and samples_todo:
        free = sysinfo.free_disk_bytes(out)
        if est.disk > free:
            how = "measured on the shards kept" if est.measured else "at least"
            raise RunError(
                f"--out {out}: {samples_todo} samples to render need about "
                f"{format_bytes(est.disk)} ({format_bytes(est.disk_per_sample)} per sample, {how}), "
                f"{format_bytes(free)} are free there: lower --count, free space or use another "
                "--out (or add --no-space-check)"
            )


# -- the run ------------------------------------------------------------------------------------

#: the folder's lock: held exclusively by an unsplit run, shared by the parts of a split one
LOCK_FILE = ".lfsim-render.lock"


def _part_lock(out: Path, shard_index: int, num_shards: int) -> Path:
    return out / f".lfsim-render.part-{shard_index}-of-{num_shards}.lock"


def _holders(out: Path) -> str:
    found = []
    for lock in sorted(out.glob(".lfsim-render*.lock")):
        holder = lock_holder(lock)
        if holder and not holder.startswith("a process that did not"):
            found.append(holder)
    return "; ".join(found) or "another lfsim render"


@contextlib.contextmanager
def _locked(out: Path, shard_index: int, num_shards: int):
    """Hold ``out``'s lock for the run: exclusive when unsplit; shared by the parts of a split
    run, each part holding its own part lock exclusively. Refuses at once (:class:`RunError`)."""
    try:
        with contextlib.ExitStack() as stack:
            if num_shards == 1:
                stack.enter_context(hold_lock(out / LOCK_FILE))
            else:
                stack.enter_context(hold_lock(out / LOCK_FILE, shared=True))
                stack.enter_context(hold_lock(_part_lock(out, shard_index, num_shards)))
            yield
    except LockHeld as exc:
        part = "" if num_shards == 1 else f" (part {shard_index} of {num_shards})"
        raise RunError(
            f"--out {out}: another lfsim render is writing into this folder{part}: "
            f"{_holders(out) if num_shards == 1 else exc.holder}; wait for it to finish, or use "
            "another --out"
        ) from None


def _stale_parts(out: Path, mine: Callable[[int], bool]):
    """Temporary files of this process's shards left by a killed run (never counted as done)."""
    for p in out.glob(".shard-*.part"):
        m = re.match(r"\.shard-(\d+)\.", p.name)
        if m and mine(int(m.group(1))):
            yield p


def render_dataset(
    cfg: Config,
    run: RunSettings,
    out: str | Path,
    *,
    workers: int = 1,
    shard_index: int = 0,
    num_shards: int = 1,
    variant: str | None = None,
    progress: bool = True,
    log: Callable[[str], None] = lambda m: print(m, file=sys.stderr),
    check_space: bool = True,
    check_memory: bool = True,
) -> RunReport:
    """Render this process's part of a run into ``out`` (see the module docstring).

    Before anything is written: the settings are validated (:class:`ConfigError` naming the
    field); ``out``'s lock is taken (another render into it: :class:`RunError` naming its pid);
    run.toml and every file named like a shard are checked against this run (one that belongs
    to another run, is no shard, or lies beyond ``count``: :class:`RunError` naming it; nothing
    is deleted); memory and disk are estimated (:func:`estimate`; too much: :class:`RunError`
    with the figures, unless ``check_memory`` / ``check_space`` is False). A full disk while
    rendering raises :class:`lfsim.common.errors.EnvironmentFailure` naming the shard; finished shards
    stay whole. ``KeyboardInterrupt`` / :class:`lfsim.common.errors.Terminated` stop it at once."""
    run.validate()
    if not (isinstance(workers, int) and workers >= 1):
        raise RunError(f"workers must be >= 1 (got {workers!r})")
    if not (isinstance(num_shards, int) and num_shards >= 1 and 0 <= shard_index < num_shards):
        raise RunError(
            f"shard_index must lie in [0, num_shards) with num_shards >= 1 (got {shard_index} of "
            f"{num_shards})"
        )
    if run.pairs:
        try:
            check_pair_settings(cfg, flows.parse_flow(run.flow), run.dt_s)
        except PairSettingsError as exc:
            option = f"--dt {run.dt_s:g}" if exc.what == "dt" else f"--flow {run.flow}"
            raise RunError(f"{option}: {exc}") from None
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise RunError(f"--out {out}: exists and is not a folder")

    def mine(s: int) -> bool:
        return s % num_shards == shard_index

    n_mine = _count_mine(run.num_shards, shard_index, num_shards)
    mine_samples = run.frames * (
        n_mine * run.samples_per_shard
        - (run.num_shards * run.samples_per_shard - run.count if mine(run.num_shards - 1) else 0)
    )
    # a first figure before touching the folder (a huge --count is refused without a scan)
    _check_estimates(
        estimate(cfg, run, mine_samples, []),
        out,
        max(1, min(workers, n_mine)),
        0 if out.exists() else mine_samples,  # an existing folder: after the scan, below
        check_space=check_space,
        check_memory=check_memory,
    )
    created = not out.exists()
    try:
        out.mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError):
        raise RunError(f"--out {out}: cannot write there: part of the path is a file") from None
    except OSError as exc:  # permission denied, a read-only file system: the environment's
        raise environment_failure(exc, out) from None
    if not os.access(out, os.W_OK | os.X_OK):
        raise EnvironmentFailure(out, "cannot write there (permission denied or read-only)")
    wrote = False
    with _locked(out, shard_index, num_shards):
        try:
            rewrite = check_run_file(out, cfg, run)
            plan = _plan(out, cfg, run, shard_index, num_shards, log)
            todo_samples = mine_samples - sum(len(run.shard_ids(s)) for s in plan.kept)
            est = estimate(cfg, run, todo_samples, [run.shard_path(out, s) for s in plan.kept])
            _check_estimates(
                est, out, workers, todo_samples, check_space=check_space, check_memory=False
            )
            wrote = True
            if rewrite:
                _write_run_file(out, cfg, run, replace=(out / RUN_FILE).exists())
        except BaseException:
            if created and not wrote:  # refused in a folder this call made: leave nothing
                for p in out.glob(".lfsim-render*.lock"):  # (still held: nobody else has it)
                    p.unlink(missing_ok=True)
                with contextlib.suppress(OSError):
                    out.rmdir()
            raise
        room = _RoomCheck(out, est.disk_per_sample * run.samples_per_shard * run.frames)
        return _render(
            out, cfg, run, plan, todo_samples, mine, shard_index, num_shards,
            workers=workers, variant=variant, progress=progress, log=log,
            room=room if check_space else None,
        )  # fmt: skip


@dataclass(frozen=True)
class _RoomCheck:
    """The free space, checked again before every shard is started: the up-front estimate
    holds for the disk as it was, and a long render shares it with other writers. Too little
    room for the shards in flight and the next one (``shard_bytes`` each, the estimate's)
    stops the render with :class:`EnvironmentFailure` (exit 1) naming ``out``, before that
    shard is rendered; the finished shards stay, and the same command resumes."""

    out: Path
    shard_bytes: float

    def __call__(self, in_flight: int, shard: int) -> None:
        need = self.shard_bytes * (in_flight + 1)
        free = sysinfo.free_disk_bytes(self.out)
        if free < need:
            raise EnvironmentFailure(
                self.out,
                f"the disk filled during the render: {format_bytes(free)} free, shard {shard} "
                f"and the {in_flight} being rendered need about {format_bytes(need)} "
                f"({format_bytes(self.shard_bytes)} a shard); the finished shards are kept: free "
                "space and run the same command to resume (or add --no-space-check)",
            )


def _count_mine(total: int, shard_index: int, num_shards: int) -> int:
    return len(range(shard_index, total, num_shards))


def _render(
    out, cfg, run, plan, todo_samples, mine, shard_index, num_shards, *, workers, variant,
    progress, log, room=None,
) -> RunReport:  # fmt: skip
    for stale in _stale_parts(out, mine):
        stale.unlink(missing_ok=True)
    kept = set(plan.kept)
    redo = set(plan.redo)
    todo = (
        s for s in range(shard_index, run.num_shards, num_shards) if s not in kept
    )  # lazy: a huge --count (with --no-space-check) never builds a list of every shard
    if plan.kept:
        log(f"lfsim render: {len(plan.kept)} finished shard(s) verified and kept")
    bar = _progress(todo_samples, progress)
    rendered: list[int] = []
    n_todo = _count_mine(run.num_shards, shard_index, num_shards) - len(kept)
    try:
        if n_todo == 0:
            pass
        elif workers <= 1 or n_todo <= 1:
            # in this process: Ctrl-C and SIGTERM interrupt it between two kernel launches
            _init_renderer(to_toml(cfg), cfg.source, run, variant, None)
            for s in todo:
                if room:
                    room(0, s)
                _render_shard(s, str(out), bar.update)
                rendered.append(s)
        else:
            threads = max(1, (os.cpu_count() or 1) // workers)
            # closing: whatever stops the loop ends the workers at once
            with contextlib.closing(
                _render_in_workers(out, cfg, run, variant, todo, workers, threads, room)
            ) as done:
                for s, n in done:
                    rendered.append(s)
                    bar.update(n)
    finally:
        bar.close()
        for stale in _stale_parts(out, mine):
            stale.unlink(missing_ok=True)
    return RunReport(sorted(rendered), sorted(kept), sorted(redo), todo_samples)


def _render_in_workers(out, cfg, run, variant, todo, workers: int, threads: int, room=None):
    """Yield (shard, samples) as ``workers`` spawned processes finish the shards of ``todo``
    (at most two per worker queued, so a huge run is never listed at once).

    A worker that dies (the kernel's OOM killer, kill -9), whether rendering or idle, breaks
    the pool (``BrokenProcessPool``): the render stops with :class:`EnvironmentFailure`, the
    finished shards kept whole. (``multiprocessing.Pool`` replaced a dead worker and waited for
    its shard forever; the checks that noticed it still hung about 1 run in 4 inside pytest.)
    On any error or Ctrl-C the workers are killed at once: a shard being written is a
    temporary file, removed by the caller. ``room`` (:class:`_RoomCheck`) is asked before each
    shard is queued."""
    ex = ProcessPoolExecutor(
        max_workers=workers,
        mp_context=_mp_context(),
        initializer=_init_worker_process,
        initargs=(to_toml(cfg), cfg.source, run, variant, threads),
    )
    todo = iter(todo)
    pending: set = set()

    def submit(n: int) -> None:  # the next n shards of todo, as far as there are any
        for s in itertools.islice(todo, n):
            if room:  # room for it beside the shards queued or being rendered
                room(len(pending), s)
            pending.add(ex.submit(_render_shard_in_worker, (s, str(out))))

    clean = False
    try:
        submit(2 * workers)
        while pending:
            done, pending = wait(pending, return_when=FIRST_COMPLETED)
            for f in done:
                yield f.result()  # a worker's own error is raised here, as it was raised there
                submit(1)
        clean = True
    except BrokenProcessPool:
        raise EnvironmentFailure(
            out,
            "a render worker process died (killed by the system, for memory?); the finished "
            "shards are kept whole: run the same command to resume, with fewer --workers if "
            "memory is short",
        ) from None
    finally:
        if not clean:
            for p in list(getattr(ex, "_processes", {}).values()):
                p.kill()
        ex.shutdown(wait=True, cancel_futures=True)


def _mp_context():
    return mp.get_context("spawn")  # Dr.Jit / LLVM state must not be forked


class _NoBar:
    def update(self, n: int = 1) -> None:
        pass

    def close(self) -> None:
        pass


def _progress(total: int, enabled: bool):
    if not enabled or total == 0:
        return _NoBar()
    return tqdm(total=total, unit="sample", desc="render", dynamic_ncols=True, file=sys.stderr)


def load_run(out: str | Path) -> tuple[Config, RunSettings]:
    """Read back ``OUT/run.toml``; a bad file is a :class:`ConfigError` naming it and the field
    (``run.count``)."""
    path = Path(out) / RUN_FILE
    data = load_toml(path)
    data.pop("identity", None)  # derived from the rest (run_identity)
    table = data.pop("run", {})
    # the config's top-level ``name = ...`` follows the [run] table in the file (see
    # check_run_file), so TOML reads it as a key of [run]: it belongs to the config
    if "name" in table:
        data["name"] = table.pop("name")
    run = build(RunSettings, table, path, "run")
    return parse_config(data, path), run
