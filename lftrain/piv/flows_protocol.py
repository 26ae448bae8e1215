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

The protocol (this module: what is reconstructed and scored -> rows) is
:func:`run_flows_protocol`; :mod:`lftrain.piv.flows_report` writes the tables and report.json /
report.md, :mod:`lftrain.piv.flows_figures` the pictures, :func:`lftrain.piv.evaluate.evaluate_flows`
runs the three.
"""

from __future__ import annotations

import math
import os
import sys
import time
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from lfsim.camera.grids import VoxelGrid
from lfsim.common.errors import BadInput
from lfsim.common.finite import nonfinite
from lfsim.common.settings import ConfigError
from lfsim.data.shards import CorruptShardError, open_shard
from lfsim.fields.flows import advect, parse_flow
from lftrain.data.samples import noisy_image
from lftrain.data.shards import config_from_toml
from lftrain.methods.registry import METHODS, Reconstructors
from lftrain.piv.core import FLAG_NO_PEAK, FLAG_OUTLIER, PIVSettings, window_grid
from lftrain.piv.field import MIN_PARTICLES_PER_WINDOW, Volume, piv

__all__ = [
    "FlowEvalSettings",
    "SMALL_CAMERA_PIV",
    "PairInput",
    "FlowResult",
    "list_pairs",
    "true_displacement_vox",
    "true_particles_per_window",
    "density_warnings",
    "streamwise",
    "pair_errors",
    "run_flows_protocol",
]

#: the correlator settings sized for the small camera (25 x 25 x 71 voxels): 8 x 8 x 16 windows,
#: 50 % overlap, 5 x 5 x 7 vectors; longer along z against the reconstructions' elongation,
#: and 1024 voxels, 14 particles at 1 ppm (625 particles per ppm in 44,375 voxels)
SMALL_CAMERA_PIV = PIVSettings(window=(8, 8, 16))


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
    pts = np.asarray(points_mm, dtype=np.float64)
    tol = 1e-4 * voxel_mm
    fwd, _ = advect(flow.velocity, pts, 0.5 * dt_s, tol, stop=flow.solid)
    bwd, _ = advect(lambda q: -flow.velocity(q), pts, 0.5 * dt_s, tol, stop=flow.solid)
    return (fwd - bwd) / voxel_mm


def true_particles_per_window(particles: np.ndarray, grid: VoxelGrid, win) -> np.ndarray:
    """(gz, gy, gx) the particles of the table ``particles`` (P, 5: x, y, z mm, ...) whose
    centre lies in each window of ``win`` (:func:`lftrain.piv.core.window_grid`) on the voxel
    grid ``grid``: the seeding density the correlator works with, known here from the truth."""
    pos = np.asarray(particles, dtype=np.float64)[:, :3]
    idx = (pos - np.asarray(grid.origin)) / float(grid.voxel)  # (x, y, z) voxel indices
    inside = []
    for ax in range(3):  # array axis ax is coordinate 2 - ax
        q = idx[:, 2 - ax][None, :]
        st = np.asarray(win.starts[ax], dtype=np.float64)[:, None]
        inside.append((q >= st - 0.5) & (q < st + win.win_zyx[ax] - 0.5))  # (g_a, P)
    return np.einsum("ip,jp,kp->ijk", *(m.astype(np.float64) for m in inside))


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
    sigma_vox: np.ndarray | None = None,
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
        sigma_vox: (3, gz, gy, gx) the field's uncertainty (NaN where replaced), or None.

    Returns:
        a dict: ``vectors`` (kept), ``finite`` (kept and finite after validation), ``bias``
        and ``rms`` (3,) voxels over the finite, ``flagged``, ``outliers_before``,
        ``outliers_after`` (counts of the kept), ``abs_stream_sum`` (sum of |error| of the
        streamwise component over the finite, voxels), ``sq`` (3,) the sums of squared errors;
        with ``sigma_vox``: ``sigma_n`` (kept vectors with a finite sigma), ``covered`` (3,)
        how many of them have |error| <= sigma per component, ``sigma_sq`` and ``err_sq`` (3,)
        the sums of sigma^2 and of their squared errors.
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
    unc: dict = {"sigma_n": 0, "covered": np.zeros(3), "sigma_sq": np.zeros(3),
                 "err_sq": np.zeros(3)}  # fmt: skip
    if sigma_vox is not None:
        sg = np.asarray(sigma_vox, dtype=np.float64)[:, keep]
        has = np.all(np.isfinite(sg), axis=0) & np.all(np.isfinite(e), axis=0)
        es, ss = e[:, has], sg[:, has]
        unc = {"sigma_n": int(has.sum()), "covered": (np.abs(es) <= ss).sum(axis=1),
               "sigma_sq": (ss**2).sum(axis=1), "err_sq": (es**2).sum(axis=1)}  # fmt: skip
    return {
        **unc,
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


def _uncertainty_cols(n: int, covered, sigma_sq, err_sq) -> dict:
    """The uncertainty columns: coverage (% of vectors with |error| <= sigma) and the RMS of
    sigma and of the error over the vectors that have a sigma, per component."""
    return {
        "sigma_vectors": n,
        **{f"cover_{k}_pct": _pct(float(covered[i]), n) for i, k in enumerate("uvw")},
        **{f"sigma_rms_{k}_vox": math.sqrt(sigma_sq[i] / n) if n else math.nan
           for i, k in enumerate("uvw")},
        **{f"rms_sigma_set_{k}_vox": math.sqrt(err_sq[i] / n) if n else math.nan
           for i, k in enumerate("uvw")},
    }  # fmt: skip


def _pair_row(pi, f, pid, c, mu, m, e, t_rec, t_piv, ppw=math.nan, ppw_true=math.nan) -> dict:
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
        **_uncertainty_cols(e["sigma_n"], e["covered"], e["sigma_sq"], e["err_sq"]),
        "particles_per_window": ppw, "particles_per_window_true": ppw_true,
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
        **_uncertainty_cols(sum(e["sigma_n"] for e in errs),
                            np.sum([e["covered"] for e in errs], axis=0),
                            np.sum([e["sigma_sq"] for e in errs], axis=0),
                            np.sum([e["err_sq"] for e in errs], axis=0)),
        "particles_per_window": float(np.mean([r["particles_per_window"] for r in mine]))
        if mine else math.nan,
        "particles_per_window_true": float(np.mean([r["particles_per_window_true"]
                                                    for r in mine])) if mine else math.nan,
    }  # fmt: skip
    if mean_err is not None:
        row["eps_mean_pct"] = _eps(
            mean_err["abs_stream_sum"], mean_err["finite"], mean_err["v_ref_vox"]
        )
        for i, k in enumerate("uvw"):
            row[f"rms_mean_{k}_vox"] = float(mean_err["rms"][i])
    return row


# ---- the protocol ----------------------------------------------------------------------------

#: one input's truth at the vectors: (flow, tv (3, gz, gy, gx) voxels, keep (gz, gy, gx) bool:
#: centre outside solid bodies, streamwise axis, v_ref voxels)
Truth = tuple


@dataclass
class FlowResult:
    """What :func:`run_flows_protocol` reconstructed and scored."""

    ins: list[PairInput]
    cfg: object  # the camera's config
    grid: VoxelGrid
    rec: Reconstructors
    g: object  # the vector grid (lftrain.piv.core.window_grid)
    centres_mm: list[np.ndarray]  # x, y, z of the vector centres
    truths: dict[int, Truth]  # input index -> its truth at the vectors
    noise_sets: dict[int, list[int]]  # input index -> the pair ids of the noise groups
    rows: list[dict]  # per pair and method (pairs.csv)
    summary: list[dict]  # per group and method (summary.csv)
    means: list[dict]  # per noise-free group: the mean field of every method
    stage_s: dict[str, float]


@dataclass
class _Scores:
    """The pairs' scores as the jobs run."""

    rows: list[dict] = field(default_factory=list)
    #: ((input, pair, mu), method, errors)
    per_pair: list[tuple[tuple, str, dict]] = field(default_factory=list)
    #: (input, C, method) -> sum of fields (noise-free)
    sums: dict[tuple, np.ndarray] = field(default_factory=dict)
    counts: dict[tuple, np.ndarray] = field(default_factory=dict)
    stage_s: dict[str, float] = field(default_factory=lambda: defaultdict(float))


def run_flows_protocol(
    inputs: list[str | os.PathLike[str]], s: FlowEvalSettings, *, log=print
) -> FlowResult:
    """Read ``inputs``, refuse what can be refused (before the first reconstruction), reconstruct
    and correlate every job, score it and pool the groups (module docstring)."""
    _set_torch_threads(s)
    ins = _read_inputs(inputs, s)
    cfg, grid, rec = _camera(ins, s, log)
    g, centres_mm, truths = _vector_truths(ins, grid, s)
    jobs, noise_sets = _jobs(ins, s)
    sc = _run_jobs(jobs, truths, rec, grid, s)
    summary, means = _groups(ins, truths, noise_sets, sc, g, s)
    for w in density_warnings(sc.rows, s):
        print(w, file=sys.stderr)
    return FlowResult(
        ins, cfg, grid, rec, g, centres_mm, truths, noise_sets, sc.rows, summary, means,
        sc.stage_s,
    )  # fmt: skip


def density_warnings(rows: list[dict], s: FlowEvalSettings) -> list[str]:
    """One ``warning:`` line per input and C (noise-free) where most of the pairs' windows hold
    fewer than :data:`lftrain.piv.field.MIN_PARTICLES_PER_WINDOW` particles by the particle
    table, saying what to change."""
    out = []
    seen = set()
    for r in rows:
        key = (r["input"], r["concentration_ppm"])
        if r["mu"] != 0 or key in seen:
            continue
        seen.add(key)
        per = r["particles_per_window_true"]
        if math.isfinite(per) and per < MIN_PARTICLES_PER_WINDOW:
            win = "x".join(str(int(w)) for w in s.piv.window)
            out.append(
                f"warning: --flows {r['path']} at C = {r['concentration_ppm']:g} ppm: "
                f"{per:.1f} particles per {win}-voxel window (fewer than "
                f"{MIN_PARTICLES_PER_WINDOW:g}): its vectors and ε are unreliable; use a larger "
                "--window, more pairs (an ensemble correlation), or a higher C"
            )
    return out


def _set_torch_threads(s: FlowEvalSettings) -> None:
    if s.torch_threads is not None and (s.device or "cpu") == "cpu":
        import torch  # heavy: torch

        torch.set_num_threads(int(s.torch_threads))


def _read_inputs(inputs, s: FlowEvalSettings) -> list[PairInput]:
    """The inputs' pairs (``max_pairs`` of each), one camera for all."""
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
    return ins


def _first_shard(pi: PairInput) -> str:
    """A shard of the input (that of its first pair; the shards of an input agree on camera and
    flow, list_pairs checks): what a message about them names, rather than the input's folder."""
    return str(pi.pairs[0][0]) if pi.pairs else pi.path


def _camera(ins: list[PairInput], s: FlowEvalSettings, log):
    """(config, voxel grid, reconstructors): the window checked against the volume, the run and
    the weight matrix loaded (refused now, before any work)."""
    cfg = config_from_toml(ins[0].config_toml, f"{_first_shard(ins[0])}: config_toml")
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
    return cfg, grid, rec


def _vector_truths(ins: list[PairInput], grid: VoxelGrid, s: FlowEvalSettings):
    """(vector grid, centres x, y, z mm, per input its Truth): the vector grid, the truth at the
    vectors and the solid mask, per input."""
    voxel = float(grid.voxel)
    g = window_grid(grid.shape, s.piv.window, s.piv.overlap)
    centres_mm = [grid.origin[i] + voxel * g.centres(2 - i) for i in range(3)]  # x, y, z
    zc, yc, xc = np.meshgrid(centres_mm[2], centres_mm[1], centres_mm[0], indexing="ij")
    pts = np.stack([xc.ravel(), yc.ravel(), zc.ravel()], axis=1)
    truths = {}
    for pi in ins:
        flow = parse_flow(pi.flow_text, f"{_first_shard(pi)}: flow")
        tv = true_displacement_vox(flow, pts, pi.dt_s, voxel).T.reshape(3, *g.shape)
        keep = ~np.asarray(flow.solid(pts)).reshape(g.shape)
        axis, vref = streamwise(flow, tv[:, keep], pi.dt_s, voxel)
        truths[pi.index] = (flow, tv, keep, axis, vref)
    return g, centres_mm, truths


def _jobs(ins: list[PairInput], s: FlowEvalSettings):
    """The jobs: (input, shard, pair, C, mu); the noise pairs: nearest noise_c, per input."""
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
    return jobs, noise_sets


def _run_jobs(jobs, truths, rec, grid: VoxelGrid, s: FlowEvalSettings) -> _Scores:
    """Every job by every method (the truth at mu = 0 only), scored as it comes."""
    sc = _Scores()
    readers: dict[Path, object] = {}
    bar = tqdm(total=len(jobs) * len(s.methods), desc="evaluate --flows", unit="field",
               disable=None)  # fmt: skip
    try:
        for pi, f, pid, c, mu in jobs:
            if f not in readers:
                readers[f] = open_shard(f)
            smp, raws = _frames(readers[f], f, pid, mu, s)
            for m in s.methods:
                if m == "truth" and mu > 0:
                    bar.update(1)
                    continue  # the truth volumes do not see the images
                _score(sc, rec, m, smp, raws, truths[pi.index], grid, s, pi, f, pid, c, mu)
                bar.update(1)
    finally:
        bar.close()
        for rd in readers.values():
            rd.close()  # type: ignore[attr-defined]
    return sc


def _frames(r, f: Path, pid: int, mu: float, s: FlowEvalSettings):
    """(samples, images) of pair ``pid``'s frames A and B, noise of level ``mu`` added."""
    smp = [r.read(2 * pid), r.read(2 * pid + 1)]  # type: ignore[attr-defined]
    for k, sm in enumerate(smp):
        why = nonfinite(sm.raw, "pixels")
        if why:
            raise BadInput(f"--flows {f}: pair {pid} frame {'AB'[k]}: {why}")
    raws = [np.asarray(sm.raw, dtype=np.float32) for sm in smp]
    if mu > 0:
        raws = [noisy_image(raw, mu, s.seed, sm.id) for raw, sm in zip(raws, smp, strict=True)]
    return smp, raws


def _score(sc: _Scores, rec, m, smp, raws, truth: Truth, grid, s, pi, f, pid, c, mu) -> None:
    """One pair by method ``m``: reconstructed, correlated, scored into ``sc``."""
    flow, tv, keep, axis, vref = truth
    spacing = (float(grid.voxel),) * 3
    t0 = time.perf_counter()
    vols = [rec(m, raw, sm.particles) for raw, sm in zip(raws, smp, strict=True)]
    t1 = time.perf_counter()
    va, vb = (
        Volume(np.asarray(v, dtype=np.float32), grid.origin, spacing, f"{f} {pid}") for v in vols
    )
    vf = piv(va, vb, s.piv, pi.dt_s)
    t2 = time.perf_counter()
    sc.stage_s[f"reconstruct {m}"] += t1 - t0
    sc.stage_s[f"piv {m}"] += t2 - t1
    raw_field = vf.raw_disp_vox if vf.raw_disp_vox is not None else vf.disp_vox
    err = pair_errors(vf.disp_vox, raw_field, vf.flags, tv, keep, s.outlier_vox,
                      axis, vref, vf.sigma_vox)  # fmt: skip
    sc.per_pair.append(((pi.index, pid, mu), m, err))
    ppw = float(np.mean(vf.particles_per_window)) if vf.particles_per_window is not None else math.nan
    win = window_grid(grid.shape, s.piv.window, s.piv.overlap)
    ppw_true = float(np.mean(true_particles_per_window(smp[0].particles, grid, win)))
    sc.rows.append(_pair_row(pi, f, pid, c, mu, m, err, t1 - t0, t2 - t1, ppw, ppw_true))
    if mu == 0:
        key = (pi.index, c, m)
        d = np.where(np.isfinite(vf.disp_vox), vf.disp_vox, 0.0)
        sc.sums[key] = sc.sums.get(key, 0.0) + d
        sc.counts[key] = sc.counts.get(key, 0) + np.isfinite(vf.disp_vox)


def _groups(ins, truths, noise_sets, sc: _Scores, g, s: FlowEvalSettings):
    """(summary rows, mean fields): per input its groups by C (noise-free), then by mu."""
    summary: list[dict] = []
    means: list[dict] = []
    err_by = {(key, m): e for key, m, e in sc.per_pair}
    gid = 0
    for pi in ins:
        gid = _c_groups(pi, truths[pi.index], err_by, sc, g, s, gid, summary, means)
        if pi.index in noise_sets:
            gid = _mu_groups(pi, noise_sets[pi.index], err_by, sc, s, gid, summary)
    return summary, means


def _c_groups(pi, truth: Truth, err_by, sc: _Scores, g, s, gid, summary, means) -> int:
    """Input ``pi``'s groups by C (noise-free, with their mean fields); returns the next id."""
    flow, tv, keep, axis, vref = truth
    for c in sorted({c for _, _, c in pi.pairs}):
        pids = [pid for _, pid, cc in pi.pairs if cc == c]
        entry = {"group": gid, "input": pi.index, "concentration_ppm": c, "methods": {}}
        for m in s.methods:
            errs = [err_by[((pi.index, pid, 0.0), m)] for pid in pids]
            key = (pi.index, c, m)
            with np.errstate(invalid="ignore"):
                mean = sc.sums[key] / np.where(sc.counts[key] > 0, sc.counts[key], np.nan)
            me = pair_errors(mean, mean, np.zeros(g.shape, np.uint8), tv, keep,
                             s.outlier_vox, axis, vref)  # fmt: skip
            summary.append(_group_row(gid, "C", pi, c, 0.0, m, errs, me, sc.rows))
            entry["methods"][m] = mean
        means.append(entry)
        gid += 1
    return gid


def _mu_groups(pi, pids, err_by, sc: _Scores, s, gid, summary) -> int:
    """Input ``pi``'s noise groups (the pairs ``pids`` at mu = 0 and every level); returns the
    next id."""
    c_n = next(c for _, pid, c in pi.pairs if pid == pids[0])
    for mu in (0.0, *s.noise_levels):
        for m in s.methods:
            if m == "truth" and mu > 0:
                continue
            errs = [err_by[((pi.index, pid, mu), m)] for pid in pids]
            summary.append(_group_row(gid, "mu", pi, c_n, mu, m, errs, None, sc.rows))
        gid += 1
    return gid
