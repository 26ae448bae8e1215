"""Rendering a dataset: samples -> shards, resumable, parallel and splittable across a cluster.

Sample ``i`` of a run is fully determined by (config, master seed, i, run settings):

* its concentration cycles over ``particles.concentration_ppm`` (``i % len``) unless fixed;
* its particle field and its render seed come from ``SeedSequence(master_seed, spawn_key=(i, k))``
  with k = 0 (particles), 1 (rays), 2 (baked noise), so any sample can be re-rendered alone and
  the bytes of a shard do not depend on workers, batches, shards split or restarts.

Shard ``s`` holds samples ``[s K, (s + 1) K)`` (K = ``samples_per_shard``) in
``OUT/shard-SSSSS.h5`` (or ``.exr``); ``OUT/run.toml`` records the resolved config and the run's
settings, and a resumed run must match it. A shard is written atomically; on resume every shard
already present is verified and kept, or reported and re-rendered.
"""

from __future__ import annotations

import dataclasses
import math
import os
import signal
import sys
import tomllib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from lfsim import shards
from lfsim.config import Config, parse_config, to_toml
from lfsim.io import atomic_output
from lfsim.noise import NoiseSpec, seed_sequence
from lfsim.particles import generate_particles
from lfsim.render import (
    DEFAULT_RAYS,
    DEFAULT_SAMPLING,
    RENDERERS,
    SAMPLINGS,
    Renderer,
    Sampling,
    normalise,
)
from lfsim.settings import ConfigError, build, load_toml

#: the microlens diffraction wavelengths a run may ask for (nm): 0 (none) up to the near infrared
DIFFRACTION_RANGE_NM = (0.0, 2000.0)

RUN_FILE = "run.toml"


class RunError(Exception):
    """A run that cannot start or go on; the message names the option, file or folder."""


@dataclass(frozen=True)
class RunSettings:
    """Everything besides the config that decides the bytes of a dataset.

    Read back from ``run.toml``'s ``[run]`` table with :func:`lfsim.settings.build`; checks its
    own fields in :meth:`validate` (which :func:`render_dataset` calls too)."""

    count: int
    seed: int = 0
    renderer: Renderer = "mitsuba"
    rays_per_particle: int = DEFAULT_RAYS  # 0 for the analytic renderer (it is exact)
    sampling: Sampling = DEFAULT_SAMPLING  # used by the mitsuba renderer only
    concentration_ppm: float = 0.0  # 0: cycle over the config's list
    samples_per_shard: int = 100
    format: Literal["hdf5", "exr"] = "hdf5"
    noise: str = "none"  # a NoiseSpec text (lfsim.noise)
    diffraction_nm: float = 0.0  # microlens diffraction (lfsim.diffraction); 0: geometric only

    def validate(self, source: str | None = None) -> None:
        """Raise :class:`ConfigError` naming the first field (``count``, ``rays_per_particle``,
        ...) whose value a run cannot use; the message reads after the field's name."""

        def bad(field: str, message: str) -> ConfigError:
            return ConfigError(source or "<run settings>", field, message)

        if not self.count > 0:
            raise bad("count", f"must be a positive number of samples (got {self.count})")
        if not self.samples_per_shard > 0:
            raise bad("samples_per_shard", f"must be > 0 (got {self.samples_per_shard})")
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
        if not self.seed >= 0:
            raise bad("seed", f"must be >= 0 (got {self.seed})")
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

    def resolved(self) -> RunSettings:
        """The same run with its noise spec in canonical text (what ``run.toml`` records)."""
        return dataclasses.replace(self, noise=NoiseSpec.parse(self.noise).to_text())

    def to_toml(self) -> str:
        lines = ["[run]"]
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            lines.append(f"{f.name} = {v!r}" if not isinstance(v, str) else f'{f.name} = "{v}"')
        return "\n".join(lines) + "\n"

    @property
    def num_shards(self) -> int:
        return -(-self.count // self.samples_per_shard)

    def shard_ids(self, shard: int) -> list[int]:
        k = self.samples_per_shard
        return list(range(shard * k, min(self.count, (shard + 1) * k)))

    def shard_path(self, out: Path, shard: int) -> Path:
        return out / f"shard-{shard:05d}{'.exr' if self.format == 'exr' else '.h5'}"


def seed_for(master_seed: int, sample_id: int, stream: int) -> np.random.SeedSequence:
    """The seed sequence of one sample's stream (0 particles, 1 rays, 2 noise): the one seeding
    rule (:func:`lfsim.noise.seed_sequence`) with key (sample, stream)."""
    return seed_sequence(master_seed, sample_id, stream)


def seed_int(master_seed: int, sample_id: int, stream: int) -> int:
    """A 63-bit integer seed for one sample's stream (fits HDF5's int64 attributes)."""
    words = seed_for(master_seed, sample_id, stream).generate_state(2, np.uint32)
    return (int(words[0]) | (int(words[1]) << 32)) & ((1 << 63) - 1)


def concentration_of(cfg: Config, run: RunSettings, sample_id: int) -> float:
    if run.concentration_ppm > 0:
        return run.concentration_ppm
    cs = cfg.particles.concentration_ppm
    return cs[sample_id % len(cs)]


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
        from lfsim.optics import Camera

        self.cfg, self.run = cfg, run
        self.cam = Camera.from_config(cfg)
        self.scene = None
        if run.renderer in ("mitsuba", "ptracer"):
            from lfsim.mitsuba_env import use_variant

            use_variant(variant)
            import drjit as dr

            if threads:
                dr.set_thread_count(threads)
            from lfsim.scene import load_scene

            self.scene = load_scene(cfg, variant)

    def sample(self, sample_id: int) -> shards.Sample:
        from lfsim import render

        cfg, run = self.cfg, self.run
        c = concentration_of(cfg, run, sample_id)
        table = generate_particles(cfg, c, seed_for(run.seed, sample_id, 0))
        rseed = seed_int(run.seed, sample_id, 1)
        if run.renderer == "analytic":
            res = render.render_analytic(self.cam, table)
        elif run.renderer == "ptracer":
            res = render.render_ptracer(self.scene, table, run.rays_per_particle, rseed)
        else:
            res = render.render_mitsuba(
                self.scene, table, run.rays_per_particle, rseed, run.sampling
            )
        from lfsim import diffraction

        image = diffraction.apply(self.cam, res.image, run.diffraction_nm)
        raw, scale = normalise(image)
        spec = NoiseSpec.parse(run.noise)
        attrs: dict = {
            "raw_scale": scale,
            "flux_total": res.flux_total,
            "flux_on_sensor": res.flux_on_sensor,
            "diffraction_nm": float(run.diffraction_nm),
        }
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


def _worker_init(cfg_toml: str, cfg_source: str, run: RunSettings, variant, threads) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides when to stop
    cfg = parse_config(tomllib.loads(cfg_toml), cfg_source)
    _worker_state["r"] = SampleRenderer(cfg, run, variant, threads)


def _render_shard(
    shard: int, out: str, on_sample: Callable[[int], None] | None = None
) -> tuple[int, int]:
    r: SampleRenderer = _worker_state["r"]
    run = r.run
    samples = []
    for i in run.shard_ids(shard):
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
    shards.write_shard(
        run.shard_path(Path(out), shard),
        samples,
        config_toml=to_toml(r.cfg),
        fmt=run.format,
        root_attrs=root,
    )
    return shard, len(samples)


def _render_shard_in_worker(args: tuple[int, str]) -> tuple[int, int]:
    return _render_shard(*args)


# --------------------------------------------------------------------------------------------
# a whole run


@dataclass
class RunReport:
    rendered: list[int]
    kept: list[int]
    replaced: list[int]  # corrupt shards found on resume and rendered again
    samples: int


def check_run_file(out: Path, cfg: Config, run: RunSettings) -> None:
    """Write ``OUT/run.toml``, or check that an existing one matches (resume; only ``count`` may
    differ, and the file then records the new count)."""
    path = out / RUN_FILE
    text = f"# lfsim render: resolved config and run settings\n{run.to_toml()}\n{to_toml(cfg)}"
    if path.exists():
        old = tomllib.loads(path.read_text())
        new = tomllib.loads(text)
        # --count may change: sample i depends only on i, so a run can be extended or cut
        old_count = old.get("run", {}).pop("count", None)
        new["run"].pop("count")
        if old != new:
            diffs = [
                f"{sec}.{k}: {old.get(sec, {}).get(k)!r} -> {new.get(sec, {}).get(k)!r}"
                for sec in sorted(set(old) | set(new))
                if isinstance(new.get(sec, old.get(sec)), dict)
                for k in sorted(set(old.get(sec, {})) | set(new.get(sec, {})))
                if old.get(sec, {}).get(k) != new.get(sec, {}).get(k)
            ]
            raise RunError(
                f"{path}: this folder was rendered with other settings ({'; '.join(diffs[:4])}); "
                "use another --out or the same options"
            )
        if old_count == run.count:
            return
    with atomic_output(path) as tmp:
        tmp.write_text(text)


def _check_writable(out: Path) -> None:
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / f".lfsim-write-test-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise RunError(f"--out {out}: cannot write there ({exc.strerror or exc})") from None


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
) -> RunReport:
    """Render this process's part of a run into ``out`` (see the module docstring).

    Raises :class:`ConfigError` (naming the field) for run settings that cannot be used."""
    run.validate()
    out = Path(out)
    _check_writable(out)
    check_run_file(out, cfg, run)
    for stale in out.glob(".shard-*.part"):
        stale.unlink(missing_ok=True)  # left by a killed run: never counted as done

    mine = [s for s in range(run.num_shards) if s % num_shards == shard_index]
    todo, kept, replaced = [], [], []
    for s in mine:
        path = run.shard_path(out, s)
        if not path.exists():
            todo.append(s)
            continue
        try:
            shards.verify_shard(path, expected_ids=run.shard_ids(s))
            kept.append(s)
        except shards.CorruptShardError as exc:
            log(f"lfsim render: {exc}: rendering it again")
            path.unlink()
            replaced.append(s)
            todo.append(s)
    n_samples = sum(len(run.shard_ids(s)) for s in todo)
    if kept:
        log(f"lfsim render: {len(kept)} finished shard(s) verified and kept")
    bar = _progress(n_samples, progress)
    rendered: list[int] = []
    try:
        if workers <= 1 or len(todo) <= 1:
            _worker_init(to_toml(cfg), cfg.source, run, variant, None)
            for s in todo:
                _render_shard(s, str(out), bar.update)
                rendered.append(s)
        else:
            threads = max(1, (os.cpu_count() or 1) // workers)
            pool = _mp_context().Pool(
                processes=workers,
                initializer=_worker_init,
                initargs=(to_toml(cfg), cfg.source, run, variant, threads),
            )
            try:
                for s, n in pool.imap_unordered(
                    _render_shard_in_worker, [(s, str(out)) for s in todo]
                ):
                    rendered.append(s)
                    bar.update(n)
                pool.close()
            except BaseException:
                pool.terminate()  # a shard being written is a temporary file: removed below
                raise
            finally:
                pool.join()
    finally:
        bar.close()
        for stale in out.glob(".shard-*.part"):
            stale.unlink(missing_ok=True)
    return RunReport(sorted(rendered), kept, replaced, n_samples)


def _mp_context():
    import multiprocessing as mp

    return mp.get_context("spawn")  # Dr.Jit / LLVM state must not be forked


class _NoBar:
    def update(self, n: int = 1) -> None:
        pass

    def close(self) -> None:
        pass


def _progress(total: int, enabled: bool):
    if not enabled or total == 0:
        return _NoBar()
    from tqdm import tqdm

    return tqdm(total=total, unit="sample", desc="render", dynamic_ncols=True, file=sys.stderr)


def load_run(out: str | Path) -> tuple[Config, RunSettings]:
    """Read back ``OUT/run.toml``; a bad file is a :class:`ConfigError` naming it and the field
    (``run.count``)."""
    path = Path(out) / RUN_FILE
    data = load_toml(path)
    table = data.pop("run", {})
    # the config's top-level ``name = ...`` follows the [run] table in the file (see
    # check_run_file), so TOML reads it as a key of [run]: it belongs to the config
    if "name" in table:
        data["name"] = table.pop("name")
    run = build(RunSettings, table, path, "run")
    return parse_config(data, path), run
