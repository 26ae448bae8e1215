"""``lfsim inspect``: summarise and verify shards; picture a sample."""

from __future__ import annotations

import sys
import tomllib
from pathlib import Path

import numpy as np

from lfsim.common.io import check_output
from lfsim.common.plots import pyplot, save_figure
from lfsim.data import shards


def _files(path: Path) -> list[Path]:
    if path.is_dir():
        return sorted(
            p for p in path.iterdir() if p.name.startswith("shard-") and p.suffix in (".h5", ".exr")
        )
    return [path]


def inspect_path(path: str | Path, png: str | Path | None = None, sample: int | None = None) -> int:
    """Print a summary of each shard under ``path``; 0 if all verify, 1 if any is corrupt or the
    folder mixes shards of several runs (another config, master seed, sampling, noise, renderer
    or rays), 2 if there is nothing to inspect. A ``png`` that cannot be written (a folder, one of the shards)
    is a :class:`lfsim.common.errors.BadInput` before anything is read; a full disk while writing it an
    :class:`lfsim.common.errors.EnvironmentFailure` naming it."""
    path = Path(path)
    if not path.exists():
        print(f"lfsim inspect: error: {path}: no such file or folder", file=sys.stderr)
        return 2
    files = _files(path)
    if not files:
        print(f"lfsim inspect: error: {path}: no shard-*.h5 / shard-*.exr files", file=sys.stderr)
        return 2
    if png:
        check_output(png, inputs=files, what="--png")  # a folder, a shard: refused up front
    bad = 0
    pictured = False
    runs: dict[tuple, Path] = {}  # what makes a shard one run's -> the first shard with it
    for f in files:
        try:
            shards.verify_shard(f)
            status = "ok"
        except shards.CorruptShardError as exc:
            status = f"CORRUPT: {exc}"
            bad += 1
        print(f"{f}: {status}")
        if status != "ok":
            continue
        with shards.open_shard(f) as r:
            ids = r.ids()
            cfg = tomllib.loads(r.config_toml)
            concs, counts, renderers, rays = [], [], set(), set()
            for i in ids:
                s = r.read(i)
                concs.append(s.concentration_ppm)
                counts.append(s.particles.shape[0])
                renderers.add(s.renderer)
                rays.add(s.rays_per_particle)
            root = {k: v for k, v in r.root_attrs.items() if k != "shard_index"}
            key = (r.format, r.config_toml, tuple(sorted(root.items())),
                   tuple(sorted(renderers)), tuple(sorted(rays)))  # fmt: skip
            runs.setdefault(key, f)
            shape = r.read(ids[0]).raw.shape if ids else (0, 0)
            print(
                f"  format {r.format}, schema {r.schema_version}, config {cfg.get('name', '?')!r}, "
                f"image {shape[0]} x {shape[1]}"
            )
            print(f"  {len(ids)} samples, ids {ids[0]}..{ids[-1]}" if ids else "  0 samples")
            if r.is_pairs and ids:
                pairs = r.pair_ids()
                print(f"  {len(pairs)} image pairs, ids {pairs[0]}..{pairs[-1]}, dt {r.dt_s:g} s")
                print(f"  flow {r.flow}")
            if ids:
                cs = ", ".join(f"{c:g}" for c in sorted(set(concs)))
                print(f"  concentrations (ppm): {cs}")
                print(
                    f"  particles per sample: min {min(counts)}, mean {np.mean(counts):.1f}, max {max(counts)}"
                )
                print(
                    f"  renderer {', '.join(sorted(renderers))}, rays per particle {', '.join(map(str, sorted(rays)))}"
                )
            if png and not pictured and ids and (sample is None or sample in ids):
                s = r.read(ids[0] if sample is None else sample)
                save_sample_png(png, s, cfg)
                print(f"  picture of sample {s.id} -> {png}")
                pictured = True
    if len(runs) > 1:  # shards of several runs in one folder: lftrain would mix them
        (a, fa), (b, fb) = list(runs.items())[:2]
        print(f"MIXED: {path} holds shards of {len(runs)} runs: {_difference(a, b)} ({fa.name} "
              f"vs {fb.name})", file=sys.stderr)  # fmt: skip
        bad += 1
    if png and not pictured and not bad:
        print(f"lfsim inspect: error: sample {sample} is in none of the shards", file=sys.stderr)
        return 2
    return 1 if bad else 0


def _difference(a: tuple, b: tuple) -> str:
    """The first thing two shard identities (inspect_path's keys) differ in, in words."""
    names = ("format", "config", None, "renderer", "rays per particle")
    for name, x, y in zip(names, a, b, strict=True):
        if x == y:
            continue
        if name is None:  # the root attributes: master_seed, sampling, noise, ...
            dx, dy = dict(x), dict(y)
            k = next(k for k in sorted(set(dx) | set(dy)) if dx.get(k) != dy.get(k))
            return f"{k} {dx.get(k)!r} vs {dy.get(k)!r}"
        if name == "config":
            return "their configs differ"
        return f"{name} {x!r} vs {y!r}"
    return "they differ"  # pragma: no cover


def save_sample_png(path: str | Path, s: shards.Sample, cfg: dict) -> None:
    """The whole raw image beside a zoom on 5 x 5 lenses around its brightest lens."""
    plt = pyplot()
    raw = s.raw
    try:
        sub_px = float(cfg["mla"]["pitch_um"]) / float(cfg["sensor"]["pixel_um"]) * 1.004
    except (KeyError, TypeError, ValueError, ZeroDivisionError):
        sub_px = 20.0  # a shard without a usable config: a fixed zoom
    if not (sub_px > 0 and sub_px < 1e4):
        sub_px = 20.0
    half = max(1, min(int(round(2.5 * sub_px)), min(raw.shape) // 2))
    r0, c0 = np.unravel_index(int(np.argmax(raw)), raw.shape)
    r0 = int(np.clip(r0, half, raw.shape[0] - half))
    c0 = int(np.clip(c0, half, raw.shape[1] - half))
    zoom = raw[r0 - half : r0 + half, c0 - half : c0 + half]
    fig, axes = plt.subplots(1, 2, figsize=(11, 5), dpi=110)
    im = axes[0].imshow(raw, cmap="gray", vmin=0, vmax=max(float(raw.max()), 1e-12) * 0.5)
    axes[0].add_patch(
        plt.Rectangle((c0 - half, r0 - half), 2 * half, 2 * half, fill=False, ec="red")
    )
    axes[0].set_title(
        f"sample {s.id}: C = {s.concentration_ppm:g} ppm, {s.particles.shape[0]} particles",
        fontsize=9,
    )
    axes[0].set_xlabel("column (px)")
    axes[0].set_ylabel("row (px)")
    fig.colorbar(im, ax=axes[0], fraction=0.046, label="raw (normalised; colour scale to 0.5)")
    extent = (c0 - half - 0.5, c0 + half - 0.5, r0 + half - 0.5, r0 - half - 0.5)
    im2 = axes[1].imshow(zoom, cmap="magma", extent=extent, interpolation="nearest")
    axes[1].set_title("zoom: 5 x 5 lenses around the brightest pixel", fontsize=9)
    axes[1].set_xlabel("column (px)")
    fig.colorbar(im2, ax=axes[1], fraction=0.046, label="raw")
    save_figure(fig, path)
