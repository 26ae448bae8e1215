"""End-to-end velocimetry against a known flow (``lftrain evaluate --flows``; docs/piv.md, issue 12
item 4): image pairs rendered by ``lfsim render --flow SPEC --dt S`` -> both frames reconstructed
by every method (the truth volumes, the LF-DNN, MART, PR-MART: :class:`lftrain.methods.registry.Reconstructors`) -> the 3-D correlator (:func:`lftrain.piv.field.piv`) -> the errors of u, v
and w against the analytic flow at the vector positions.

**The truth at a vector.** The correlator's symmetric deformation measures the displacement of
the particles whose *mid-point* lies at the window centre x (docs/piv.md). The truth there is
the centred Lagrangian displacement ``X(+dt/2) - X(-dt/2)`` of the path through x, integrated
with :func:`lfsim.fields.flows.advect` (Dormand-Prince, to 1e-4 voxel) forwards and backwards from x,
in voxels (the flow's mm over the voxel). For a uniform flow it is ``u dt``; on a rotation it is
the chord, not the arc. It is the displacement at the point: the window's own spatial averaging
of a curved field (the cylinder wake) is part of the measured error, and the truth method
(perfect volumes) shows how much of it is the correlator's.

**Per pair and method** (``pairs.csv``), over the vectors whose centre is not inside a solid
body of the flow: per component bias and RMS of the validated field (voxels); ``flagged_pct``
the vectors the normalised median test replaced (or that had no correlation), so
``valid_pct = 100 - flagged_pct``; ``outliers_before_pct`` / ``outliers_after_pct`` the vectors
more than ``outlier_vox`` (Euclidean, default 1 voxel) from the truth before and after the
replacement (a vector without correlation counts as an outlier before); ``eps_pct`` the
paper's Eq. 12 read as a mean (DESIGN.md §8): ``mean_i |v_meas(i) - v_true(i)| / v_ref x 100``
for the streamwise component (the cylinder's ``stream``, the largest component of a uniform
flow, else the component with the largest mean |truth|), ``v_ref`` the free stream ``u_mm_s dt``
of the cylinder (the paper's channel bulk speed), the speed of a uniform flow, else the mean
|truth| of that component, in voxels.

**Groups** (``summary.csv``): every input at every concentration C (noise-free as rendered),
and, with noise levels mu, the ``noise_pairs`` pairs of each input nearest C = ``noise_c`` at
mu = 0 (the same pairs as stored) and at every mu (Gaussian noise N(mu, mu^2) added to both
frames, :func:`lfsim.data.noise.gaussian_noise`, seeded per sample id and mu by
:func:`lfsim.data.noise.rng_for` as ``lftrain evaluate`` does). Bias and RMS pool every vector of the
group's pairs; ``eps_pct`` is the mean of the pairs'; ``eps_mean_pct`` and ``rms_mean_*`` are
those of the **mean field** (the vectors averaged over the group's pairs, as the paper's Fig. 14
averages 240 pairs). The truth volumes do not depend on the image noise: they are evaluated at
mu = 0 only.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import time
from collections import defaultdict
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from lftrain.data.samples import noisy_image
from lftrain.methods.registry import LABELS, METHODS, Reconstructors
from lftrain.piv.core import FLAG_NO_PEAK, FLAG_OUTLIER, PIVSettings

__all__ = [
    "FlowEvalSettings",
    "list_pairs",
    "true_displacement_vox",
    "streamwise",
    "pair_errors",
    "evaluate_flows",
    "PAIR_COLUMNS",
    "SUMMARY_COLUMNS",
]

#: the correlator settings sized for the small camera (25 x 25 x 71 voxels): 8 x 8 x 16 windows,
#: 50 % overlap, 5 x 5 x 7 vectors; longer along z against the reconstructions' elongation,
#: and 1024 voxels, 14 particles at 1 ppm (625 particles per ppm in 44,375 voxels)
SMALL_CAMERA_PIV = PIVSettings(window=(8, 8, 16))

PAIR_COLUMNS = (
    "input", "path", "pair_id", "flow", "dt_s", "renderer", "concentration_ppm", "mu", "method",
    "vectors", "finite", "bias_u_vox", "bias_v_vox", "bias_w_vox", "rms_u_vox", "rms_v_vox",
    "rms_w_vox", "flagged_pct", "valid_pct", "outliers_before_pct", "outliers_after_pct",
    "streamwise", "v_ref_vox", "eps_pct", "seconds_reconstruct", "seconds_piv",
)  # fmt: skip
SUMMARY_COLUMNS = (
    "group", "kind", "input", "flow", "dt_s", "renderer", "concentration_ppm", "mu", "method",
    "pairs", "vectors", "bias_u_vox", "bias_v_vox", "bias_w_vox", "rms_u_vox", "rms_v_vox",
    "rms_w_vox", "flagged_pct", "valid_pct", "outliers_before_pct", "outliers_after_pct",
    "streamwise", "eps_pct", "eps_mean_pct", "rms_mean_u_vox", "rms_mean_v_vox",
    "rms_mean_w_vox", "seconds_reconstruct", "seconds_piv",
)  # fmt: skip


@dataclass(frozen=True)
class FlowEvalSettings:
    """What ``lftrain evaluate --flows`` does (module docstring)."""

    methods: tuple[str, ...] = ("truth", "lf-dnn", "mart", "pr-mart")
    piv: PIVSettings = SMALL_CAMERA_PIV
    noise_levels: tuple[float, ...] = ()
    noise_c: float = 0.5
    noise_pairs: int = 2
    max_pairs: int | None = None  # pairs per input (None: all)
    outlier_vox: float = 1.0
    iterations: int = 5  # MART's (the paper's 5)
    run: str | None = None  # the LF-DNN (a run or model folder)
    weights: str | None = None  # MART's W.npz (loaded, or built and saved there)
    device: str | None = None
    seed: int = 0  # the noise streams
    #: torch's CPU threads for the reconstructions (None: torch's default). 1 by default: MART's
    #: 2 x 321 small sparse products per iteration on the small camera took 1.1 s wall per image
    #: with 1 thread and 4.6-24 s with 2 on this shared 2-core machine (load 6: OpenMP's threads
    #: wait on each other)
    torch_threads: int | None = 1

    def __post_init__(self) -> None:
        from lfsim.common.settings import ConfigError

        bad = [m for m in self.methods if m not in METHODS]
        if bad or not self.methods:
            raise ConfigError(
                None, "methods", f"{','.join(bad) or '(none)'}: give some of {', '.join(METHODS)}"
            )
        if len(set(self.methods)) != len(self.methods):
            raise ConfigError(None, "methods", f"a method given twice: {','.join(self.methods)}")
        for mu in self.noise_levels:
            if not (math.isfinite(mu) and 0 < mu <= 1):
                raise ConfigError(None, "noise_levels", f"must lie in (0, 1] (got {mu})")
        if not (math.isfinite(self.noise_c) and self.noise_c > 0):
            raise ConfigError(None, "noise_c", f"must be > 0 ppm (got {self.noise_c})")
        if self.noise_pairs < 0:
            raise ConfigError(None, "noise_pairs", f"must be >= 0 (got {self.noise_pairs})")
        if self.max_pairs is not None and self.max_pairs < 1:
            raise ConfigError(None, "max_pairs", f"must be >= 1 (got {self.max_pairs})")
        if not (math.isfinite(self.outlier_vox) and self.outlier_vox > 0):
            raise ConfigError(None, "outlier_vox", f"must be > 0 (got {self.outlier_vox})")
        if self.iterations < 0:
            raise ConfigError(None, "iterations", f"must be >= 0 (got {self.iterations})")
        if self.torch_threads is not None and self.torch_threads < 1:
            raise ConfigError(None, "torch_threads", f"must be >= 1 (got {self.torch_threads})")


# ---- inputs ----------------------------------------------------------------------------------


@dataclass
class PairInput:
    """One ``--flows`` input: its pairs ``(shard file, pair id, C)``, flow, dt, camera."""

    index: int
    path: str
    pairs: list[tuple[Path, int, float]]
    flow_text: str
    dt_s: float
    renderer: str
    config_toml: str
    noise: str = "none"  # baked into the images at render time
    extra: dict = field(default_factory=dict)


def list_pairs(path: str | os.PathLike[str], what: str = "--flows") -> PairInput:
    """The pairs of a pair shard or a folder of them (``lfsim render --flow``), in id order.

    BadInput naming ``what`` and the file when there is no such file, a shard holds single
    frames (schema 1) instead of pairs, the shards disagree on flow, dt or camera, or the
    shard's ``dt_s`` is not > 0 and finite."""
    from lfsim.common.errors import BadInput
    from lfsim.data.shards import CorruptShardError, open_shard

    p = Path(path)
    if p.is_dir():
        files = sorted(
            f for f in p.iterdir() if f.name.startswith("shard-") and f.suffix in (".h5", ".exr")
        )
        if not files:
            raise BadInput(f"{what} {p}: no shard-*.h5 or shard-*.exr files")
    elif p.exists():
        files = [p]
    else:
        raise BadInput(f"{what} {p}: no such file or folder")
    pairs: list[tuple[Path, int, float]] = []
    seen: dict[str, object] = {}
    renderer, noise = "", "none"
    for f in files:
        try:
            r = open_shard(f)
        except (OSError, CorruptShardError) as exc:
            raise BadInput(f"{what} {f}: not a readable shard ({exc})") from None
        with r:
            if not r.is_pairs:
                raise BadInput(
                    f"{what} {f}: holds single frames (schema {r.schema_version}), not image "
                    "pairs: render pairs with lfsim render --flow SPEC --dt S"
                )
            dt = r.dt_s
            if not (isinstance(dt, int | float) and math.isfinite(dt) and dt > 0):
                raise BadInput(f"{what} {f}: dt_s: must be > 0 and finite (got {dt!r})")
            for key, value in (("flow", r.flow), ("dt_s", float(dt)), ("config", r.config_toml)):
                if key in seen and seen[key] != value:
                    raise BadInput(
                        f"{what} {f}: {key} differs from the other shards of {p} "
                        f"({value!r} against {seen[key]!r}): one flow, dt and camera per input"
                    )
                seen[key] = value
            for pid in r.pair_ids():
                s = r.read(2 * pid)
                renderer = s.renderer
                noise = str(s.attrs.get("noise_kind", "none"))
                if noise != "none" and "noise_mu" in s.attrs:
                    noise = f"{noise}:{s.attrs['noise_mu']}"
                pairs.append((f, int(pid), float(s.concentration_ppm)))
    if not pairs:
        raise BadInput(f"{what} {p}: holds no image pairs")
    pairs.sort(key=lambda t: t[1])
    return PairInput(
        0, str(p), pairs, str(seen["flow"]), float(seen["dt_s"]), renderer,  # type: ignore[arg-type]
        str(seen["config"]), noise,
    )  # fmt: skip


# ---- the truth -------------------------------------------------------------------------------


def true_displacement_vox(flow, points_mm: np.ndarray, dt_s: float, voxel_mm: float) -> np.ndarray:
    """(N, 3) the centred Lagrangian displacement (u, v, w) in voxels of the path through each
    of ``points_mm`` (N, 3) mm: ``X(+dt/2) - X(-dt/2)``, both halves integrated by
    :func:`lfsim.fields.flows.advect` to 1e-4 voxel (module docstring). Paths that reach a solid body
    stop there (``flow.solid``)."""
    from lfsim.fields.flows import advect

    pts = np.asarray(points_mm, dtype=np.float64)
    tol = 1e-4 * voxel_mm
    fwd, _ = advect(flow.velocity, pts, 0.5 * dt_s, tol, stop=flow.solid)
    bwd, _ = advect(lambda q: -flow.velocity(q), pts, 0.5 * dt_s, tol, stop=flow.solid)
    return (fwd - bwd) / voxel_mm


def streamwise(flow, truth_vox: np.ndarray, dt_s: float, voxel_mm: float) -> tuple[int, float]:
    """(component index 0..2, v_ref in voxels) of the paper's Eq. 12 (module docstring):
    ``truth_vox`` (3, ...) the true displacement at the vectors."""
    t = np.asarray(truth_vox, dtype=np.float64).reshape(3, -1)
    if flow.name == "cylinder":
        k = "xyz".index(flow.stream)
        return k, abs(flow.u_mm_s) * dt_s / voxel_mm
    if flow.name == "uniform":
        vel = np.array([flow.u_mm_s, flow.v_mm_s, flow.w_mm_s])
        k = int(np.argmax(np.abs(vel)))
        return k, abs(vel[k]) * dt_s / voxel_mm
    mean_abs = np.nanmean(np.abs(t), axis=1)
    k = int(np.argmax(mean_abs))
    return k, float(mean_abs[k])


def pair_errors(
    disp_vox: np.ndarray,
    raw_vox: np.ndarray,
    flags: np.ndarray,
    truth_vox: np.ndarray,
    keep: np.ndarray,
    outlier_vox: float,
    axis: int,
    v_ref_vox: float,
) -> dict:
    """The errors of one field (module docstring).

    Args:
        disp_vox: (3, gz, gy, gx) the validated (u, v, w), voxels.
        raw_vox: (3, gz, gy, gx) the same before the outlier replacement (NaN: no correlation).
        flags: (gz, gy, gx) the correlator's flags (FLAG_*).
        truth_vox: (3, gz, gy, gx) the true displacement.
        keep: (gz, gy, gx) bool: the vectors to score (centre outside solid bodies).
        outlier_vox: an error (Euclidean) above this is an outlier.
        axis, v_ref_vox: the streamwise component and the reference of Eq. 12.

    Returns:
        a dict: ``vectors`` (kept), ``finite`` (kept and finite after validation), ``bias``
        and ``rms`` (3,) voxels over the finite, ``flagged``, ``outliers_before``,
        ``outliers_after`` (counts of the kept), ``abs_stream_sum`` (sum of |error| of the
        streamwise component over the finite, voxels), ``sq`` (3,) the sums of squared errors.
    """
    keep = np.asarray(keep, dtype=bool)
    e = (np.asarray(disp_vox) - truth_vox)[:, keep]  # (3, n)
    er = (np.asarray(raw_vox) - truth_vox)[:, keep]
    fin = np.all(np.isfinite(e), axis=0)
    ef = e[:, fin]
    n = int(keep.sum())
    nf = int(fin.sum())
    mag_raw = np.sqrt(np.sum(er**2, axis=0))
    mag = np.sqrt(np.sum(e**2, axis=0))
    with np.errstate(invalid="ignore"):
        before = int(np.count_nonzero(~(mag_raw <= outlier_vox)))  # NaN: an outlier
        after = int(np.count_nonzero(~(mag <= outlier_vox)))
    flagged = int(np.count_nonzero(flags[keep] & (FLAG_OUTLIER | FLAG_NO_PEAK)))
    return {
        "vectors": n,
        "finite": nf,
        "bias": ef.mean(axis=1) if nf else np.full(3, np.nan),
        "rms": np.sqrt((ef**2).mean(axis=1)) if nf else np.full(3, np.nan),
        "sq": (ef**2).sum(axis=1),
        "sum": ef.sum(axis=1),
        "flagged": flagged,
        "outliers_before": before,
        "outliers_after": after,
        "abs_stream_sum": float(np.abs(ef[axis]).sum()),
        "v_ref_vox": float(v_ref_vox),
        "axis": int(axis),
    }


def _pct(a: float, b: float) -> float:
    return 100.0 * a / b if b else float("nan")


def _eps(abs_sum: float, finite: int, v_ref: float) -> float:
    return 100.0 * abs_sum / finite / v_ref if finite and v_ref > 0 else float("nan")


# ---- the evaluation --------------------------------------------------------------------------


def evaluate_flows(
    inputs: list[str | os.PathLike[str]],
    out: str | os.PathLike[str],
    s: FlowEvalSettings,
    *,
    log=print,
) -> dict:
    """Evaluate every pair of ``inputs`` (pair shards or folders) by every method of ``s`` and
    write the report folder ``out`` (whole or not at all: :func:`lftrain.common.outputs.staged_folder`):
    ``report.json``, ``report.md``, ``pairs.csv``, ``summary.csv``, ``mean_fields.h5``,
    ``mean-NN.png`` (slices of every group's mean field, per method beside the truth),
    ``profile-NN.png`` (cylinder groups: the streamwise component across the wake, Fig. 16) and
    ``errors_c.png`` / ``errors_noise.png``. Returns the report dict.

    Everything that can be refused is refused before the first reconstruction (BadInput naming
    the option or the file: inputs, the window against the volume, the run's camera)."""
    from tqdm import tqdm

    from lfsim.camera.grids import VoxelGrid
    from lfsim.common.errors import BadInput
    from lfsim.common.settings import ConfigError
    from lfsim.data.shards import open_shard
    from lfsim.fields.flows import parse_flow
    from lftrain.common.outputs import staged_folder
    from lftrain.data.shards import config_from_toml
    from lftrain.piv.field import Volume, piv

    t_start = time.perf_counter()
    load0 = os.getloadavg()
    if s.torch_threads is not None and (s.device or "cpu") == "cpu":
        import torch

        torch.set_num_threads(int(s.torch_threads))
    ins = []
    for i, p in enumerate(inputs):
        pi = list_pairs(p)
        pi.index = i
        if s.max_pairs is not None:
            pi.pairs = pi.pairs[: s.max_pairs]
        ins.append(pi)
    if not ins:
        raise BadInput("--flows: give at least one pair shard or folder")
    cfg_toml = ins[0].config_toml
    for pi in ins[1:]:
        if pi.config_toml != cfg_toml:
            raise BadInput(
                f"--flows {pi.path}: another camera than --flows {ins[0].path}: one camera per "
                "evaluation"
            )
    cfg = config_from_toml(cfg_toml, f"{ins[0].path}: config_toml")
    grid = VoxelGrid.from_config(cfg)
    try:
        s.piv.schedule(grid.shape)
    except ConfigError as exc:
        flag = {"window": "--window", "first_window": "--first-window"}.get(exc.field, exc.field)
        raise BadInput(f"{flag} {exc.message}") from None
    rec = Reconstructors(
        cfg, grid, ins[0].path, run=s.run, weights=s.weights, device=s.device,
        iterations=s.iterations, log=log,
    )  # fmt: skip
    if "lf-dnn" in s.methods:
        rec.net()  # a missing or foreign run is refused now, before any work
    if "mart" in s.methods or "pr-mart" in s.methods:
        rec.operator()
    voxel = float(grid.voxel)
    spacing = (voxel,) * 3

    # the vector grid, the truth at the vectors and the solid mask, per input
    from lftrain.piv.core import window_grid

    g = window_grid(grid.shape, s.piv.window, s.piv.overlap)
    centres_mm = [grid.origin[i] + voxel * g.centres(2 - i) for i in range(3)]  # x, y, z
    zc, yc, xc = np.meshgrid(centres_mm[2], centres_mm[1], centres_mm[0], indexing="ij")
    pts = np.stack([xc.ravel(), yc.ravel(), zc.ravel()], axis=1)
    truths = {}
    for pi in ins:
        flow = parse_flow(pi.flow_text, f"{pi.path}: flow")
        tv = true_displacement_vox(flow, pts, pi.dt_s, voxel).T.reshape(3, *g.shape)
        keep = ~np.asarray(flow.solid(pts)).reshape(g.shape)
        axis, vref = streamwise(flow, tv[:, keep], pi.dt_s, voxel)
        truths[pi.index] = (flow, tv, keep, axis, vref)

    # the jobs: (input, pair, mu); the noise pairs: nearest noise_c, per input
    jobs: list[tuple[PairInput, Path, int, float, float]] = []
    noise_sets: dict[int, list[int]] = {}
    for pi in ins:
        jobs += [(pi, f, pid, c, 0.0) for f, pid, c in pi.pairs]
        if s.noise_levels and s.noise_pairs:
            cs = sorted({c for _, _, c in pi.pairs})
            c_n = min(cs, key=lambda c: abs(c - s.noise_c))
            chosen = [(f, pid, c) for f, pid, c in pi.pairs if c == c_n][: s.noise_pairs]
            noise_sets[pi.index] = [pid for _, pid, _ in chosen]
            jobs += [(pi, f, pid, c, mu) for mu in s.noise_levels for f, pid, c in chosen]

    rows: list[dict] = []
    per_pair: list[tuple[tuple, str, dict]] = []  # ((input, pair, mu), method, errors)
    sums: dict[tuple, np.ndarray] = {}  # (input, C, method) -> sum of fields (noise-free)
    counts: dict[tuple, np.ndarray] = {}
    stage_s: dict[str, float] = defaultdict(float)
    readers: dict[Path, object] = {}
    bar = tqdm(total=len(jobs) * len(s.methods), desc="evaluate --flows", unit="field",
               disable=None)  # fmt: skip
    try:
        for pi, f, pid, c, mu in jobs:
            flow, tv, keep, axis, vref = truths[pi.index]
            if f not in readers:
                readers[f] = open_shard(f)
            r = readers[f]
            smp = [r.read(2 * pid), r.read(2 * pid + 1)]  # type: ignore[attr-defined]
            for k, sm in enumerate(smp):
                if not np.all(np.isfinite(sm.raw)):
                    raise BadInput(
                        f"--flows {f}: pair {pid} frame {'AB'[k]}: NaN or infinite pixels"
                    )
            raws = [np.asarray(sm.raw, dtype=np.float32) for sm in smp]
            if mu > 0:
                raws = [
                    noisy_image(raw, mu, s.seed, sm.id) for raw, sm in zip(raws, smp, strict=True)
                ]
            for m in s.methods:
                if m == "truth" and mu > 0:
                    bar.update(1)
                    continue  # the truth volumes do not see the images
                t0 = time.perf_counter()
                vols = [rec(m, raw, sm.particles) for raw, sm in zip(raws, smp, strict=True)]
                t1 = time.perf_counter()
                va, vb = (
                    Volume(np.asarray(v, dtype=np.float32), grid.origin, spacing, f"{f} {pid}")
                    for v in vols
                )
                vf = piv(va, vb, s.piv, pi.dt_s)
                t2 = time.perf_counter()
                stage_s[f"reconstruct {m}"] += t1 - t0
                stage_s[f"piv {m}"] += t2 - t1
                raw_field = vf.raw_disp_vox if vf.raw_disp_vox is not None else vf.disp_vox
                err = pair_errors(vf.disp_vox, raw_field, vf.flags, tv, keep, s.outlier_vox,
                                  axis, vref)  # fmt: skip
                per_pair.append(((pi.index, pid, mu), m, err))
                rows.append(_pair_row(pi, f, pid, c, mu, m, err, t1 - t0, t2 - t1))
                if mu == 0:
                    key = (pi.index, c, m)
                    d = np.where(np.isfinite(vf.disp_vox), vf.disp_vox, 0.0)
                    sums[key] = sums.get(key, 0.0) + d
                    counts[key] = counts.get(key, 0) + np.isfinite(vf.disp_vox)
                bar.update(1)
    finally:
        bar.close()
        for rd in readers.values():
            rd.close()  # type: ignore[attr-defined]

    # ---- groups ------------------------------------------------------------------------
    summary: list[dict] = []
    means: list[dict] = []
    err_by = {(key, m): e for key, m, e in per_pair}
    gid = 0
    for pi in ins:
        flow, tv, keep, axis, vref = truths[pi.index]
        for c in sorted({c for _, _, c in pi.pairs}):
            pids = [pid for _, pid, cc in pi.pairs if cc == c]
            entry = {"group": gid, "input": pi.index, "concentration_ppm": c, "methods": {}}
            for m in s.methods:
                errs = [err_by[((pi.index, pid, 0.0), m)] for pid in pids]
                key = (pi.index, c, m)
                with np.errstate(invalid="ignore"):
                    mean = sums[key] / np.where(counts[key] > 0, counts[key], np.nan)
                me = pair_errors(mean, mean, np.zeros(g.shape, np.uint8), tv, keep,
                                 s.outlier_vox, axis, vref)  # fmt: skip
                summary.append(_group_row(gid, "C", pi, c, 0.0, m, errs, me, rows))
                entry["methods"][m] = mean
            means.append(entry)
            gid += 1
        if pi.index in noise_sets:
            pids = noise_sets[pi.index]
            c_n = next(c for _, pid, c in pi.pairs if pid == pids[0])
            for mu in (0.0, *s.noise_levels):
                for m in s.methods:
                    if m == "truth" and mu > 0:
                        continue
                    errs = [err_by[((pi.index, pid, mu), m)] for pid in pids]
                    summary.append(_group_row(gid, "mu", pi, c_n, mu, m, errs, None, rows))
                gid += 1

    report = {
        "command": "lftrain evaluate --flows",
        "inputs": [
            {
                "index": pi.index,
                "path": pi.path,
                "flow": pi.flow_text,
                "dt_s": pi.dt_s,
                "renderer": pi.renderer,
                "noise_baked": pi.noise,
                "pairs": len(pi.pairs),
                "concentrations_ppm": sorted({c for _, _, c in pi.pairs}),
                "streamwise": "uvw"[truths[pi.index][3]],
                "v_ref_vox": truths[pi.index][4],
                "max_true_vox": float(np.max(np.abs(truths[pi.index][1]))),
                "noise_pairs": noise_sets.get(pi.index, []),
            }
            for pi in ins
        ],  # fmt: skip
        "camera": cfg.name,
        "grid_voxels_xyz": list(grid.shape[::-1]),
        "voxel_mm": voxel,
        "vectors_xyz": list(g.shape[::-1]),
        "settings": {
            **{k: v for k, v in asdict(s).items() if k != "piv"},
            "piv": {k: v for k, v in asdict(s.piv).items()},
            "piv_schedule_xyz": [list(w) for w in s.piv.schedule(grid.shape)],
        },
        "setup_s": dict(rec.setup_s),
        "stage_s": dict(stage_s),
        "seconds": time.perf_counter() - t_start,
        "load_before": list(load0),
        "load_after": list(os.getloadavg()),
        "machine": _machine(),
        "summary": summary,
    }
    with staged_folder(Path(out)) as stage:
        _write(stage, report, rows, summary, means, ins, truths, centres_mm, g, s)
    return report


def _machine() -> str:
    from lfsim.common.sysinfo import machine_name

    return machine_name()


def _pair_row(pi, f, pid, c, mu, m, e, t_rec, t_piv) -> dict:
    return {
        "input": pi.index, "path": str(f), "pair_id": pid, "flow": pi.flow_text, "dt_s": pi.dt_s,
        "renderer": pi.renderer, "concentration_ppm": c, "mu": mu, "method": m,
        "vectors": e["vectors"], "finite": e["finite"],
        **{f"bias_{k}_vox": float(e["bias"][i]) for i, k in enumerate("uvw")},
        **{f"rms_{k}_vox": float(e["rms"][i]) for i, k in enumerate("uvw")},
        "flagged_pct": _pct(e["flagged"], e["vectors"]),
        "valid_pct": 100.0 - _pct(e["flagged"], e["vectors"]),
        "outliers_before_pct": _pct(e["outliers_before"], e["vectors"]),
        "outliers_after_pct": _pct(e["outliers_after"], e["vectors"]),
        "streamwise": "uvw"[e["axis"]], "v_ref_vox": e["v_ref_vox"],
        "eps_pct": _eps(e["abs_stream_sum"], e["finite"], e["v_ref_vox"]),
        "seconds_reconstruct": t_rec, "seconds_piv": t_piv,
    }  # fmt: skip


def _group_row(gid, kind, pi, c, mu, m, errs, mean_err, rows) -> dict:
    """Pool the pairs' errors ``errs`` (pair_errors dicts) of one group and method."""
    n = sum(e["vectors"] for e in errs)
    nf = sum(e["finite"] for e in errs)
    sq = np.sum([e["sq"] for e in errs], axis=0)
    sm = np.sum([e["sum"] for e in errs], axis=0)
    eps = [_eps(e["abs_stream_sum"], e["finite"], e["v_ref_vox"]) for e in errs]
    mine = [r for r in rows if r["input"] == pi.index and r["method"] == m and r["mu"] == mu
            and r["concentration_ppm"] == c]  # fmt: skip
    row = {
        "group": gid, "kind": kind, "input": pi.index, "flow": pi.flow_text, "dt_s": pi.dt_s,
        "renderer": pi.renderer, "concentration_ppm": c, "mu": mu, "method": m,
        "pairs": len(errs), "vectors": n,
        **{f"bias_{k}_vox": float(sm[i] / nf) if nf else math.nan for i, k in enumerate("uvw")},
        **{f"rms_{k}_vox": float(math.sqrt(sq[i] / nf)) if nf else math.nan
           for i, k in enumerate("uvw")},
        "flagged_pct": _pct(sum(e["flagged"] for e in errs), n),
        "valid_pct": 100.0 - _pct(sum(e["flagged"] for e in errs), n),
        "outliers_before_pct": _pct(sum(e["outliers_before"] for e in errs), n),
        "outliers_after_pct": _pct(sum(e["outliers_after"] for e in errs), n),
        "streamwise": "uvw"[errs[0]["axis"]],
        "eps_pct": float(np.nanmean(eps)) if errs else math.nan,
        "eps_mean_pct": math.nan,
        "rms_mean_u_vox": math.nan, "rms_mean_v_vox": math.nan, "rms_mean_w_vox": math.nan,
        "seconds_reconstruct": float(np.mean([r["seconds_reconstruct"] for r in mine]))
        if mine else math.nan,
        "seconds_piv": float(np.mean([r["seconds_piv"] for r in mine])) if mine else math.nan,
    }  # fmt: skip
    if mean_err is not None:
        row["eps_mean_pct"] = _eps(
            mean_err["abs_stream_sum"], mean_err["finite"], mean_err["v_ref_vox"]
        )
        for i, k in enumerate("uvw"):
            row[f"rms_mean_{k}_vox"] = float(mean_err["rms"][i])
    return row


# ---- outputs ---------------------------------------------------------------------------------


def _csv_bytes(rows: list[dict], columns) -> bytes:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(columns), extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items()})
    return buf.getvalue().encode("utf-8")




def _write(stage, report, rows, summary, means, ins, truths, centres_mm, g, s) -> None:
    from lfsim.common.io import hdf5_bytes, write_bytes

    def put(name: str, data: bytes) -> None:
        write_bytes(stage / name, data, what="--out")

    put("pairs.csv", _csv_bytes(rows, PAIR_COLUMNS))
    put("summary.csv", _csv_bytes(summary, SUMMARY_COLUMNS))

    def fill(f) -> None:
        f.attrs["layout"] = ("group NN: the mean (u, v, w) voxels per frame of every method over "
                             "the group's pairs, [component, iz, iy, ix] (METHOD_vox), and the analytic truth (analytic_vox)")  # fmt: skip
        for k, name in enumerate("xyz"):
            f.create_dataset(f"{name}_mm", data=np.asarray(centres_mm[k]))
        for e in means:
            grp = f.create_group(f"group-{e['group']:02d}")
            grp.attrs["input"] = e["input"]
            grp.attrs["concentration_ppm"] = e["concentration_ppm"]
            grp.create_dataset("analytic_vox", data=truths[e["input"]][1].astype(np.float32))
            grp.create_dataset("solid", data=~truths[e["input"]][2])
            for m, v in e["methods"].items():
                grp.create_dataset(f"{m}_vox", data=np.asarray(v, dtype=np.float32))

    put("mean_fields.h5", hdf5_bytes(fill))
    figures = []
    for e in means:
        pi = ins[e["input"]]
        flow, tv, keep, axis, vref = truths[e["input"]]
        name = f"mean-{e['group']:02d}.png"
        put(name, _mean_png(e, tv, keep, axis, centres_mm, pi, flow))
        figures.append(name)
        if flow.name == "cylinder":
            name = f"profile-{e['group']:02d}.png"
            put(name, _profile_png(e, tv, keep, axis, centres_mm, pi, flow, report["voxel_mm"]))
            figures.append(name)
    by_c = [r for r in summary if r["kind"] == "C"]
    if len({(r["input"], r["concentration_ppm"]) for r in by_c}) > len(ins):
        put("errors_c.png", _curve_png(by_c, "concentration_ppm", "C (ppm)"))
        figures.append("errors_c.png")
    by_mu = [r for r in summary if r["kind"] == "mu"]
    if by_mu:
        put("errors_noise.png", _curve_png(by_mu, "mu", "noise level µ"))
        figures.append("errors_noise.png")
    report["figures"] = figures
    put("report.json", json.dumps(report, indent=1, default=float).encode("utf-8"))
    put("report.md", markdown(report).encode("utf-8"))


def _mean_png(e, tv, keep, axis, centres_mm, pi, flow) -> bytes:
    """x-y slices (up to 5 depths) of the mean field per method beside the truth: the colour the
    streamwise component (voxels per frame), arrows the in-plane (u, v) (Fig. 14)."""
    from lfsim.common.plots import pyplot

    plt = pyplot()
    fields = {"analytic truth": tv, **{LABELS[m]: v for m, v in e["methods"].items()}}
    x, y, z = centres_mm
    gz = len(z)
    ks = sorted({int(round(v)) for v in np.linspace(0, gz - 1, min(5, gz))})
    # one colour scale for all rows: the 2nd to 98th percentile of every field, at least 0.2
    # voxel wide (a uniform truth is one value)
    vals = np.concatenate([np.asarray(v[axis])[keep].ravel() for v in fields.values()])
    vals = vals[np.isfinite(vals)]
    lo, hi = (float(q) for q in np.percentile(vals, [2, 98])) if vals.size else (0.0, 1.0)
    if hi - lo < 0.2:
        mid = 0.5 * (lo + hi)
        lo, hi = mid - 0.1, mid + 0.1
    fig, axes = plt.subplots(len(fields), len(ks), figsize=(2.3 * len(ks) + 1.4, 2.3 * len(fields)),
                             squeeze=False)  # fmt: skip
    X, Y = np.meshgrid(x, y)

    def half(c: np.ndarray) -> float:  # half the vector spacing (one vector: a quarter mm)
        return 0.5 * float(c[1] - c[0]) if len(c) > 1 else 0.25

    ext = [x[0] - half(x), x[-1] + half(x), y[0] - half(y), y[-1] + half(y)]
    im = None
    for row, (name, v) in enumerate(fields.items()):
        for col, k in enumerate(ks):
            ax = axes[row][col]
            sc = np.where(keep[k], v[axis, k], np.nan)
            im = ax.imshow(sc, origin="lower", extent=ext, vmin=lo,
                           vmax=hi, cmap="viridis", interpolation="bilinear", aspect="equal")  # fmt: skip
            ax.quiver(X, Y, np.where(keep[k], v[0, k], np.nan), np.where(keep[k], v[1, k], np.nan),
                      color="white", pivot="mid", width=0.008)  # fmt: skip
            if row == 0:
                ax.set_title(f"z = {z[k]:.2f} mm", fontsize=8)
            if col == 0:
                ax.set_ylabel(f"{name}\ny (mm)", fontsize=8)
            ax.tick_params(labelsize=6)
    fig.colorbar(im, ax=[a for r in axes for a in r], shrink=0.6,
                 label=f"{'uvw'[axis]} (voxels per frame)")  # fmt: skip
    fig.suptitle(f"mean over {len(e['methods']) and _pairs_in(e, pi)} pairs: {pi.flow_text}, "
                 f"dt {pi.dt_s:g} s, C {e['concentration_ppm']:g} ppm ({pi.renderer})",
                 fontsize=8)  # fmt: skip
    return _png(fig, plt)


def _pairs_in(e, pi) -> int:
    return sum(1 for _, _, c in pi.pairs if c == e["concentration_ppm"])


def _profile_png(e, tv, keep, axis, centres_mm, pi, flow, voxel: float) -> bytes:
    """The streamwise component of the mean field across the stream, at the vector row nearest
    3 diameters downstream of the cylinder's axis and the depth nearest its centre (Fig. 16)."""
    from lfsim.common.plots import pyplot

    plt = pyplot()
    x, y, z = centres_mm
    ia = "xyz".index(flow.axis)
    js = "xyz".index(flow.stream)
    jn = 3 - ia - js
    c0 = np.array([flow.x0_mm, flow.y0_mm, flow.z0_mm])
    target = c0[js] + 3.0 * flow.d_mm
    coords = centres_mm
    idx = [0, 0, 0]  # (x, y, z) index of the line's fixed coordinates
    idx[js] = int(np.argmin(np.abs(coords[js] - target)))
    idx[ia] = int(np.argmin(np.abs(coords[ia] - c0[ia])))
    sl: list = [None, None, None]  # array order z, y, x
    for a in range(3):
        sl[2 - a] = slice(None) if a == jn else idx[a]
    fig, ax = plt.subplots(figsize=(5, 3.4))
    # the analytic truth along the whole line (the centred displacement), and at the vectors
    line = np.linspace(coords[jn][0], coords[jn][-1], 101)
    pts = np.zeros((len(line), 3))
    for a in range(3):
        pts[:, a] = line if a == jn else coords[a][idx[a]]
    dense = true_displacement_vox(flow, pts, pi.dt_s, voxel)[:, axis]
    ax.plot(line, np.where(flow.solid(pts), np.nan, dense), "k-", lw=1, label="analytic")
    ax.plot(coords[jn], tv[axis][tuple(sl)], "ks", ms=4, label="analytic at the vectors")
    for m, v in e["methods"].items():
        ax.plot(coords[jn], v[axis][tuple(sl)], "o-", ms=3, label=LABELS[m])
    ax.set_xlabel(f"{'xyz'[jn]} (mm)")
    ax.set_ylabel(f"{'uvw'[axis]} (voxels per frame)")
    ax.set_title(f"{'xyz'[js]} = {coords[js][idx[js]]:.2f} mm ({(coords[js][idx[js]] - c0[js]) / flow.d_mm:.1f} d), "
                 f"{'xyz'[ia]} = {coords[ia][idx[ia]]:.2f} mm; U = {flow.u_mm_s:g} mm/s", fontsize=8)  # fmt: skip
    ax.legend(fontsize=7)
    fig.tight_layout()
    return _png(fig, plt)


def _curve_png(rows, key: str, label: str) -> bytes:
    """RMS of u, v, w (and the share of valid vectors) against ``key`` per method."""
    from lfsim.common.plots import pyplot

    plt = pyplot()
    fig, axes = plt.subplots(1, 4, figsize=(13, 3.2))
    for m in dict.fromkeys(r["method"] for r in rows):
        for inp in sorted({r["input"] for r in rows}):
            rs = sorted((r for r in rows if r["method"] == m and r["input"] == inp),
                        key=lambda r: r[key])  # fmt: skip
            if not rs:
                continue
            xs = [r[key] for r in rs]
            lab = LABELS[m] + (f" (input {inp})" if len({r["input"] for r in rows}) > 1 else "")
            for k, comp in enumerate("uvw"):
                axes[k].plot(xs, [r[f"rms_{comp}_vox"] for r in rs], "o-", ms=3, label=lab)
            axes[3].plot(xs, [r["valid_pct"] for r in rs], "o-", ms=3, label=lab)
    for k, comp in enumerate("uvw"):
        axes[k].set_ylabel(f"RMS error of {comp} (voxels)")
    axes[3].set_ylabel("valid vectors (%)")
    for ax in axes:
        ax.set_xlabel(label)
        if key == "mu":
            ax.set_xscale("symlog", linthresh=0.002)
    axes[0].legend(fontsize=6)
    fig.tight_layout()
    return _png(fig, plt)


def _png(fig, plt) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    return buf.getvalue()


def markdown(report: dict) -> str:
    """report.md: the inputs, the tables per group and method, the stage times."""
    L = [f"# lftrain evaluate --flows ({report['machine']})", ""]
    L += [f"Camera `{report['camera']}`, {' x '.join(map(str, report['grid_voxels_xyz']))} voxels "
          f"(x y z) of {report['voxel_mm']:g} mm; windows "
          f"{' -> '.join(','.join(map(str, w)) for w in report['settings']['piv_schedule_xyz'])} "
          f"(x,y,z), overlap {report['settings']['piv']['overlap']:g}, "
          f"{' x '.join(map(str, report['vectors_xyz']))} vectors. Errors in voxels per frame "
          "against the analytic flow at the vector positions; outliers: more than "
          f"{report['settings']['outlier_vox']:g} voxel off.", ""]  # fmt: skip
    L += ["| input | flow | dt (s) | renderer | pairs | C (ppm) | streamwise | v_ref (voxels) | max true (voxels) |",
          "|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for i in report["inputs"]:
        L.append(f"| {i['index']}: `{i['path']}` | `{i['flow']}` | {i['dt_s']:g} | {i['renderer']} | "
                 f"{i['pairs']} | {', '.join(f'{c:g}' for c in i['concentrations_ppm'])} | "
                 f"{i['streamwise']} | {i['v_ref_vox']:.3f} | {i['max_true_vox']:.2f} |")  # fmt: skip
    L.append("")
    head = ("| group | C | µ | method | pairs | bias u, v, w | RMS u, v, w | flagged % | "
            "outliers before / after % | ε (%) | ε mean field (%) |")  # fmt: skip
    for kind, title in (("C", "Against C (noise-free)"), ("mu", "Against noise µ")):
        rs = [r for r in report["summary"] if r["kind"] == kind]
        if not rs:
            continue
        L += [f"## {title}", "", head, "|" + "---|" * 11]
        for r in rs:
            L.append(
                f"| {r['group']} (in {r['input']}) | {r['concentration_ppm']:g} | {r['mu']:g} | "
                f"{LABELS[r['method']]} | {r['pairs']} | "
                + ", ".join(f"{r[f'bias_{c}_vox']:+.3f}" for c in "uvw") + " | "
                + ", ".join(f"{r[f'rms_{c}_vox']:.3f}" for c in "uvw")
                + f" | {r['flagged_pct']:.1f} | {r['outliers_before_pct']:.1f} / "
                f"{r['outliers_after_pct']:.1f} | {r['eps_pct']:.2f} | "
                + (f"{r['eps_mean_pct']:.2f} |" if math.isfinite(r["eps_mean_pct"]) else "– |")
            )  # fmt: skip
        L.append("")
    L += ["## Time", "", "| stage | seconds |", "|---|---:|"]
    for k, v in {**{f"setup {k}": v for k, v in report["setup_s"].items()},
                 **report["stage_s"]}.items():  # fmt: skip
        L.append(f"| {k} | {v:.1f} |")
    L += [f"| total | {report['seconds']:.1f} |", "",
          f"Load average {report['load_before'][0]:.2f} before, {report['load_after'][0]:.2f} "
          "after.", "", "Figures: " + ", ".join(f"`{f}`" for f in report.get("figures", [])), ""]  # fmt: skip
    return "\n".join(L)
