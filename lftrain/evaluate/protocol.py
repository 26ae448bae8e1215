"""``lftrain evaluate``: LF-DNN against MART and PR-MART on a run's test split (paper §3.5,
Fig. 10-11, Table 3).

data shards (test split) -> per sample: raw image, particle table -> target volume
(:func:`lftrain.targets.voxelize`, the run's spread) -> three reconstructions (LF-DNN,
:mod:`lftrain.mart` MART and PR-MART on W from :mod:`lftrain.weights`) -> metrics
(:mod:`lftrain.metrics`) and the reprojection residual (:func:`lftrain.mart.reprojection_residual`,
no ground truth needed) -> ``report.json``, ``report.md`` and figures.

Conditions: every concentration in the test split, noise-free (as stored); Gaussian noise
(:func:`lfsim.noise.gaussian_noise`, N(mu, mu^2) added to the normalised image, then clipped;
seeded by sample id and mu) at each mu on the samples nearest C = ``noise_c``; and, for the
LF-DNN only, the same noise-free samples re-rendered by the other renderer (analytic <->
Mitsuba). Every number is a mean over the samples of its condition (their count is reported).
"""

from __future__ import annotations

import csv
import json
import math
import time
import typing
from collections import defaultdict
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from lfsim.noise import PAPER_MU_LEVELS
from lftrain.mart import MartOperator, MartSettings, reprojection_residual
from lftrain.weights import Basis

METHODS: tuple[str, ...] = ("lfdnn", "mart", "pr-mart")
LABELS = {"lfdnn": "LF-DNN", "mart": "MART", "pr-mart": "PR-MART"}
METRICS = ("q", "recall", "ghost_rate", "precision", "ghosts_per_true", "elongation_z_mm")


Method = Literal["lfdnn", "mart", "pr-mart"]
Split = Literal["train", "val", "test"]


@dataclass
class EvalSettings:
    """Options of :func:`evaluate` (``lftrain evaluate --help``). Checked when built
    (:meth:`validate`: a :class:`lfsim.settings.ConfigError` naming the field)."""

    split: Split = "test"
    per_c: int = 2
    noise_levels: tuple[float, ...] = PAPER_MU_LEVELS
    noise_c: float = 0.5
    noise_samples: int = 2
    curve_iterations: int = 10
    cross_renderer: bool = True
    methods: tuple[Method, ...] = METHODS
    mart: MartSettings = field(default_factory=MartSettings)
    pr_mart: MartSettings = field(default_factory=lambda: MartSettings(pre_recognition=True))
    weights: str = ""
    basis: Basis = "point"
    supersample: int = 1
    device: str = "cpu"
    seed: int = 0

    def __post_init__(self) -> None:
        self.validate(None)

    def validate(self, source: str | None) -> None:
        from lfsim.settings import ConfigError

        def bad(name: str, message: str) -> ConfigError:
            return ConfigError(source or "<settings>", name, message)

        if self.split not in typing.get_args(Split):
            raise bad("split", f"must be train, val or test (got {self.split!r})")
        for name in ("per_c", "curve_iterations"):
            if getattr(self, name) < 1:
                raise bad(name, f"must be >= 1 (got {getattr(self, name)})")
        if self.noise_samples < 0:
            raise bad("noise_samples", f"must be >= 0 (got {self.noise_samples})")
        bad_m = [m for m in self.methods if m not in METHODS]
        if bad_m or not self.methods:
            raise bad("methods", f"must be among {', '.join(METHODS)} (got {self.methods})")
        if self.basis not in typing.get_args(Basis):
            raise bad("basis", f"must be point or box (got {self.basis!r})")
        if not (isinstance(self.supersample, int) and self.supersample >= 1):
            raise bad("supersample", f"must be an integer >= 1 (got {self.supersample!r})")
        for mu in self.noise_levels:
            if not 0 < mu <= 1:
                raise bad("noise_levels", f"must lie in (0, 1] (got {mu})")
        self.mart.validate(source, "mart.")
        self.pr_mart.validate(source, "pr_mart.")


def _test_samples(
    data: str | Path, split: str, seed: int
) -> tuple[str, list[tuple[Path, int, float]]]:
    """(config TOML, [(shard, id, C)]) of the split's samples, in id order."""
    from lfsim.shards import open_shard
    from lftrain.dataset import split_of
    from lftrain.shards import shard_files

    out, config_toml = [], ""
    for f in shard_files(data):
        with open_shard(f) as r:
            config_toml = config_toml or r.config_toml
            ids = np.array(r.ids(), dtype=np.int64)
            if ids.size == 0:
                continue
            for i in ids[split_of(ids, seed) == split]:
                out.append((f, int(i), float(r.read(int(i)).concentration_ppm)))
    out.sort(key=lambda t: t[1])
    return config_toml, out


def _mean(rows: list[dict], key: str) -> float:
    vals = [r[key] for r in rows if r.get(key) is not None and math.isfinite(r[key])]
    return float(np.mean(vals)) if vals else float("nan")


def evaluate(
    run: str | Path,
    data: str | Path,
    out: str | Path,
    settings: EvalSettings | None = None,
    *,
    log: Callable[[str], None] = print,
) -> dict:
    """Evaluate a trained run on a data folder; writes ``out/report.json``, ``report.md`` and
    figures, and returns the report (a dict)."""
    from tqdm import tqdm

    from lfsim.noise import gaussian_noise
    from lfsim.optics import Camera
    from lfsim.shards import open_shard
    from lftrain.metrics import score
    from lftrain.reconstruct import LFDNNReconstructor, load_run_checkpoint
    from lftrain.shards import config_from_toml
    from lftrain.targets import VoxelGrid, voxelize
    from lftrain.weights import build_weights, load_weights

    s = settings or EvalSettings()
    out = Path(out)
    t_start = time.perf_counter()
    ck = load_run_checkpoint(run)
    config_toml, samples = _test_samples(
        data, s.split, int(ck.get("data", {}).get("split_seed", 0))
    )
    if not samples:
        raise ValueError(f"{data}: no {s.split} samples")
    cfg = config_from_toml(config_toml, f"{data}:config_toml")
    cam = Camera.from_config(cfg)
    grid = VoxelGrid.from_config(cfg)
    ck_cfg = config_from_toml(ck["camera_toml"], "checkpoint") if ck.get("camera_toml") else cfg
    if Camera.from_config(ck_cfg) != cam or VoxelGrid.from_config(ck_cfg) != grid:
        raise ValueError(f"{run}: the run was trained on another camera or volume than {data}")
    spread = ck.get("data", {}).get("spread", "trilinear")

    # ---- the weight matrices: MART's (maybe supersampled), and the config grid's for the
    # reprojection residual of every method (the same matrix unless supersampled) ----------
    sensor = (cam.pixels[1], cam.pixels[0])

    def get_weights(k: int, path: Path | None):
        if path and path.exists():
            w = load_weights(path)
            want = tuple(n * k for n in grid.shape)
            if (w.sensor, w.grid_shape, w.supersample, w.basis) != (sensor, want, k, s.basis):
                raise ValueError(
                    f"{path}: the weight matrix is for another camera, grid, supersampling or "
                    f"basis (it has {w.grid_shape} voxels, supersample {w.supersample}, "
                    f"basis {w.basis})"
                )
            log(f"weight matrix: loaded {path} ({w.nnz:,} non-zeros)")
            return w
        log(f"weight matrix ({s.basis} basis, supersample {k}): building ...")
        w = build_weights(cfg, basis=s.basis, supersample=k)  # type: ignore[arg-type]
        log(f"weight matrix: {w.nnz:,} non-zeros, {w.nbytes / 1e9:.2f} GB, {w.build_seconds:.1f} s")
        if path:
            w.save(path)
        return w

    wpath = Path(s.weights) if s.weights else None
    W = get_weights(s.supersample, wpath)
    W_res = W if s.supersample == 1 else get_weights(1, None)
    op = MartOperator(W, s.device)
    net = LFDNNReconstructor(ck, device=s.device) if "lfdnn" in s.methods else None

    # ---- which samples, which conditions ---------------------------------------------------
    by_c: dict[float, list] = defaultdict(list)
    for f, i, c in samples:
        by_c[round(c, 6)].append((f, i, c))
    chosen = {c: v[: s.per_c] for c, v in sorted(by_c.items())}
    c_noise = min(by_c, key=lambda c: abs(c - s.noise_c))
    noise_set = by_c[c_noise][: s.noise_samples]
    jobs: list[tuple[str, float, tuple]] = [("C", c, smp) for c, v in chosen.items() for smp in v]
    jobs += [("mu", mu, smp) for mu in s.noise_levels for smp in noise_set]

    readers: dict[Path, Any] = {}

    def read(f: Path, i: int):
        if f not in readers:
            readers[f] = open_shard(f)
        return readers[f].read(i)

    rows: list[dict] = []
    examples: dict[str, Any] = {}
    # the LF-DNN on the stored images (id -> (volume, seconds)), reused by the renderer
    # comparison and the quality-time point instead of running the network again
    stored: dict[int, tuple[np.ndarray, float]] = {}
    for kind, value, (f, i, c) in tqdm(jobs, desc="evaluate", unit="image", disable=None):
        smp = read(f, i)
        raw = smp.raw.astype(np.float32)
        if kind == "mu":
            rng = np.random.default_rng([s.seed, i, int(round(value * 1e6))])
            raw = gaussian_noise(raw, value, rng)
        parts = smp.particles.astype(np.float64)
        tgt = voxelize(parts, grid, spread=spread).volume
        vols = {}
        for m in s.methods:
            if m == "lfdnn":
                r = net(raw)
                vol, sec, extra = r.volume, r.seconds, {}
                if kind == "C":
                    stored[i] = (vol, sec)
            else:
                st = s.mart if m == "mart" else s.pr_mart
                r = op.reconstruct(raw, st)
                vol, sec = r.volume, MartOperator.total(r.seconds)
                extra = {f"seconds_{k}": v for k, v in r.seconds.items()}
                extra["kept_voxels"] = r.kept_voxels
            sc = score(np.maximum(vol, 0), tgt, parts, grid.size, grid.voxel)
            row = {
                "condition": kind, "value": value, "id": i, "concentration_ppm": c,
                "method": m, "seconds": sec, **sc.to_dict(), **extra,
                "residual": reprojection_residual(W_res, np.maximum(vol, 0), raw),
            }  # fmt: skip
            rows.append(row)
            vols[m] = vol
        if kind == "C" and "slices" not in examples:
            examples["slices"] = (c, i, tgt, vols)

    # ---- LF-DNN across renderers -----------------------------------------------------------
    cross: list[dict] = []
    if s.cross_renderer and "lfdnn" in s.methods:
        cross = _cross_renderer(cfg, cam, grid, spread, chosen, read, net, W_res, stored)

    # ---- quality against time: MART as its iterations grow, the LF-DNN's point -------------
    curve = _quality_curve(
        op, s, noise_set or next(iter(chosen.values())), read, grid, spread, stored
    )
    for r in readers.values():
        r.close()

    report = _report(
        s, cfg, W, op, ck, run, data, rows, cross, curve, time.perf_counter() - t_start
    )
    from lfsim.io import atomic_output

    for name, text in (("report.json", json.dumps(report, indent=1, default=float)),
                       ("report.md", _markdown(report))):  # fmt: skip
        with atomic_output(out / name) as tmp:
            Path(tmp).write_text(text)
    _figures(out, report, examples.get("slices"), grid)
    log(f"wrote {out / 'report.json'}, {out / 'report.md'} and figures")
    return report


def _cross_renderer(cfg, cam, grid, spread, chosen, read, net, W, stored) -> list[dict]:
    from lfsim.render import normalise, render_analytic, render_mitsuba
    from lfsim.scene import load_scene
    from lftrain.metrics import quality, score
    from lftrain.targets import voxelize

    scene = None
    rows = []
    for c, smps in chosen.items():
        for f, i, _ in smps:
            smp = read(f, i)
            parts = smp.particles.astype(np.float64)
            tgt = voxelize(parts, grid, spread=spread).volume
            if smp.renderer == "analytic":
                if scene is None:
                    scene = load_scene(cfg)
                rays = 1 << 14
                other = render_mitsuba(scene, parts, rays, seed=smp.seed).image
                other_name = "mitsuba"
            else:
                other = render_analytic(cam, parts).image
                other_name = "analytic"
            other = normalise(other)[0]
            base = np.abs(smp.raw.astype(np.float64)).sum()
            image_l1 = float(np.abs(other - smp.raw).sum() / base) if base > 0 else 0.0
            vols = []
            for name, raw in ((smp.renderer, smp.raw), (other_name, other)):
                vol = stored[i][0] if name == smp.renderer else net(raw.astype(np.float32)).volume
                vols.append(np.maximum(vol, 0))
                sc = score(vols[-1], tgt, parts, grid.size, grid.voxel)
                rows.append(
                    {"renderer": name, "id": i, "concentration_ppm": c, **sc.to_dict(),
                     "residual": reprojection_residual(W, vols[-1], raw)}
                )  # fmt: skip
            # how far the other renderer moves the image and the network's volume
            rows[-1]["image_l1_vs_stored"] = image_l1
            rows[-1]["volume_q_vs_stored"] = quality(vols[1], vols[0])
    return rows


def _quality_curve(op, s, smps, read, grid, spread, stored) -> dict:
    from lftrain.metrics import quality
    from lftrain.targets import voxelize

    f, i, c = smps[0]
    smp = read(f, i)
    tgt = voxelize(smp.particles.astype(np.float64), grid, spread=spread).volume
    curve: dict[str, Any] = {"id": i, "concentration_ppm": c}
    for name, st in (("mart", s.mart), ("pr-mart", s.pr_mart)):
        pts: list[tuple[int, float, float]] = []
        st = MartSettings(**{**st.to_dict(), "iterations": s.curve_iterations})

        def keep(it: int, vol: np.ndarray, sec: float, pts=pts) -> None:
            pts.append((it, sec, quality(vol, tgt)))

        op.reconstruct(smp.raw, st, callback=keep)
        curve[name] = [{"iterations": a, "seconds": b, "q": q} for a, b, q in pts]
    if i in stored:  # the curve's sample is the first of its C: the network has seen it
        vol, sec = stored[i]
        curve["lfdnn"] = {"seconds": sec, "q": quality(np.maximum(vol, 0), tgt)}
    return curve


def _report(s, cfg, W, op, ck, run, data, rows, cross, curve, wall) -> dict:
    from lfsim.sysinfo import machine_name

    groups: dict[tuple, list] = defaultdict(list)
    for r in rows:
        groups[(r["condition"], r["value"], r["method"])].append(r)
    table = []
    for (kind, value, m), rs in sorted(groups.items()):
        entry = {"condition": kind, "value": value, "method": m, "samples": len(rs)}
        for k in (*METRICS, "elongation_ratio", "residual", "seconds"):
            entry[k] = _mean(rs, k)
        table.append(entry)
    cross_table = []
    cg: dict[tuple, list] = defaultdict(list)
    for r in cross:
        cg[(r["renderer"],)].append(r)
    for (name,), rs in sorted(cg.items()):
        cross_table.append(
            {
                "renderer": name,
                "samples": len(rs),
                **{
                    k: _mean(rs, k)
                    for k in (*METRICS, "residual", "image_l1_vs_stored", "volume_q_vs_stored")
                },
            }
        )
    per_image = {m: _mean([r for r in rows if r["method"] == m], "seconds") for m in s.methods}
    pr = _mean([r for r in rows if r["method"] == "pr-mart"], "seconds_pre_recognition")
    iters = {
        m: _mean([r for r in rows if r["method"] == m], "seconds_iterations")
        for m in ("mart", "pr-mart")
    }
    # training time: the run's log.csv has each epoch's seconds
    train_s = 0.0
    log_csv = Path(run) / "log.csv" if Path(run).is_dir() else None
    if log_csv and log_csv.exists():
        with open(log_csv, newline="") as f:
            train_s = float(sum(float(row.get("seconds") or 0) for row in csv.DictReader(f)))
    w_s = W.build_seconds
    timing = {
        "weight_matrix_s": w_s,
        "operator_setup_s": op.setup_seconds,
        "pre_recognition_s": pr,
        "mart_iterations_s": iters,
        "training_s": train_s,
        "seconds_per_image": per_image,
        "total_100_pairs_s": {
            m: (train_s if m == "lfdnn" else w_s + op.setup_seconds) + 200 * per_image[m]
            for m in s.methods
        },
        "training_note": "sum of the epochs' seconds in the run's log.csv (0 without one)",
    }
    return {
        "machine": machine_name(),
        "run": str(run),
        "data": str(data),
        "config": cfg.name,
        "settings": {
            **{k: v for k, v in asdict(s).items() if k not in ("mart", "pr_mart")},
            "mart": s.mart.to_dict(),
            "pr_mart": s.pr_mart.to_dict(),
        },
        "weights": W.stats(),
        "results": table,
        "cross_renderer": cross_table,
        "timing": timing,
        "quality_vs_time": curve,
        "samples": rows,
        "wall_seconds": wall,
    }


def _fmt(v: float, nd: int = 3) -> str:
    return "-" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.{nd}f}"


def _markdown(rep: dict) -> str:
    L = [f"# lftrain evaluate: {rep['config']} ({rep['machine']})", ""]
    L += [f"Run `{rep['run']}`, data `{rep['data']}`; means over the samples of each row.", ""]
    for kind, title in (
        ("C", "Against concentration C (ppm), noise-free"),
        ("mu", "Against noise mu"),
    ):
        L += [f"## {title}", "", "| " + ("C" if kind == "C" else "mu") + " | method | n | Q | recall "
              "| ghost rate | precision | ghosts/true | z extent (mm) | residual | s/image |",
              "|---|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
        for r in rep["results"]:
            if r["condition"] != kind:
                continue
            L.append(
                f"| {r['value']:g} | {LABELS[r['method']]} | {r['samples']} | {_fmt(r['q'])} | "
                f"{_fmt(r['recall'], 2)} | {_fmt(r['ghost_rate'], 2)} | {_fmt(r['precision'], 2)} | "
                f"{_fmt(r['ghosts_per_true'], 2)} | {_fmt(r['elongation_z_mm'], 2)} | "
                f"{_fmt(r['residual'], 3)} | {_fmt(r['seconds'], 2)} |"
            )
        L.append("")
    if rep["cross_renderer"]:
        L += ["## LF-DNN across renderers (noise-free test samples)", "",
              "| renderer | n | Q | recall | ghost rate | precision | residual |",
              "|---|---|---|---|---|---|---|"]  # fmt: skip
        for r in rep["cross_renderer"]:
            L.append(
                f"| {r['renderer']} | {r['samples']} | {_fmt(r['q'])} | {_fmt(r['recall'], 2)} | "
                f"{_fmt(r['ghost_rate'], 2)} | {_fmt(r['precision'], 2)} | {_fmt(r['residual'])} |"
            )
        other = [
            r for r in rep["cross_renderer"] if math.isfinite(r.get("volume_q_vs_stored", math.nan))
        ]
        if other:
            o = other[0]
            L += ["", f"The {o['renderer']} images differ from the stored ones by "
                  f"{100 * o['image_l1_vs_stored']:.1f} % L1 (mean), and the network's volumes "
                  f"from its volumes of the stored images by Q {o['volume_q_vs_stored']:.5f}."]  # fmt: skip
        L.append("")
    t = rep["timing"]
    ms = [m for m in METHODS if m in t["seconds_per_image"]]
    L += ["## Computational cost (Table 3)", "", "| | " + " | ".join(LABELS[m] for m in ms) + " |",
          "|---|" + "---|" * len(ms)]  # fmt: skip

    def row(name: str, vals: list[str]) -> None:
        L.append(f"| {name} | " + " | ".join(vals) + " |")

    row(
        "Weight matrix", [_fmt(t["weight_matrix_s"], 1) + " s" if m != "lfdnn" else "-" for m in ms]
    )
    row(
        "Pre-recognition",
        [_fmt(t["pre_recognition_s"], 2) + " s" if m == "pr-mart" else "-" for m in ms],
    )
    row(
        "MART iterations",
        [_fmt(t["mart_iterations_s"][m], 2) + " s" if m != "lfdnn" else "-" for m in ms],
    )
    row(
        "Model training",
        [_fmt(t["training_s"] / 3600, 2) + " h" if m == "lfdnn" else "-" for m in ms],
    )
    row("Reconstruction / image", [_fmt(t["seconds_per_image"][m], 2) + " s" for m in ms])
    row("Total for 100 image pairs", [_fmt(t["total_100_pairs_s"][m] / 3600, 3) + " h" for m in ms])
    w = rep["weights"]
    L += ["", f"Weight matrix: {w['basis']} basis, supersample {w['supersample']}, "
          f"{w['voxels']:,} voxels, {w['nnz']:,} non-zeros "
          f"({w['nnz_per_voxel']:.0f} per voxel), {w['bytes'] / 1e9:.2f} GB as MART holds it"
          + (f"; loaded from `{w['loaded_from']}` (its build time is the one recorded in the file)."
             if w.get("loaded_from") else "."), ""]  # fmt: skip
    L += ["Figures: `fig11.png` (the panels of paper Fig. 11), `slices.png` (x-z maximum "
          "projections, Fig. 3/10), `quality_time.png`.", ""]  # fmt: skip
    return "\n".join(L)


def _figures(out: Path, rep: dict, example, grid) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import NullFormatter

    res = rep["results"]
    methods = [m for m in METHODS if any(r["method"] == m for r in res)]
    fig, axes = plt.subplots(3, 2, figsize=(9, 10))
    for col, kind in enumerate(("C", "mu")):
        for row_, (key, name) in enumerate(
            (("q", "Q"), ("recall", "Recall"), ("ghost_rate", "Ghost rate"))
        ):
            ax = axes[row_, col]
            for m in methods:
                pts = sorted(
                    (r["value"], r[key]) for r in res if r["condition"] == kind and r["method"] == m
                )
                if pts:
                    ax.plot(*zip(*pts, strict=True), "o-", label=LABELS[m])
            ax.set_xlabel("C (ppm), noise-free" if kind == "C" else "noise mu (C = 0.5 ppm)")
            if kind == "mu":
                ax.set_xscale("log")
            ax.set_ylabel(name)
            ax.set_title(f"({'abcdef'[row_ * 2 + col]})")
            ax.grid(alpha=0.3)
    axes[0, 0].legend()
    fig.tight_layout()
    fig.savefig(out / "fig11.png", dpi=110)
    plt.close(fig)

    if example is not None:
        c, i, tgt, vols = example
        panels = [("ground truth", tgt)] + [(LABELS[m], v) for m, v in vols.items()]
        fig, axes = plt.subplots(1, len(panels), figsize=(2.2 * len(panels), 6), squeeze=False)
        sx, sy, sz = grid.size
        for ax, (name, v) in zip(axes[0], panels, strict=True):
            mip = np.max(np.maximum(v, 0), axis=1)  # (nz, nx): max over y
            ax.imshow(mip / max(float(mip.max()), 1e-30), cmap="magma", origin="lower",
                      extent=(-sx / 2, sx / 2, -sz / 2, sz / 2), aspect="auto")  # fmt: skip
            ax.set_title(name)
            ax.set_xlabel("x (mm)")
        axes[0, 0].set_ylabel("z (mm)")
        fig.suptitle(f"x-z maximum projection over y, sample {i}, C = {c:g} ppm")
        fig.tight_layout()
        fig.savefig(out / "slices.png", dpi=110)
        plt.close(fig)

    curve = rep["quality_vs_time"]
    fig, ax = plt.subplots(figsize=(6, 4))
    for m in ("mart", "pr-mart"):
        pts = curve.get(m) or []
        if pts:
            ax.plot(
                [p["seconds"] for p in pts],
                [p["q"] for p in pts],
                "o-",
                label=f"{LABELS[m]} (1..{len(pts)} it.)",
            )
    if curve.get("lfdnn"):
        ax.plot([curve["lfdnn"]["seconds"]], [curve["lfdnn"]["q"]], "*", ms=14, label="LF-DNN")
    ax.set_xscale("log")
    ax.xaxis.set_minor_formatter(NullFormatter())
    ax.set_xlabel("seconds per image")
    ax.set_ylabel("Q")
    ax.set_title(
        f"quality against time, sample {curve['id']}, C = {curve['concentration_ppm']:g} ppm"
    )
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "quality_time.png", dpi=110)
    plt.close(fig)
