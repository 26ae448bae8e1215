"""``lftrain evaluate``'s protocol: what is reconstructed and scored (paper §3.5, Fig. 10-11).

The run record (:class:`lftrain.lfdnn.run.RunRecord`) gives the split, the camera and the target
model. data shards (test split) -> per sample: raw image, particle table -> target volume
(the fixed truths of :data:`lftrain.data.targets.TRUTHS`) -> three reconstructions (LF-DNN,
:mod:`lftrain.methods.mart` MART and PR-MART on W from :mod:`lftrain.methods.weights`) -> metrics
(:mod:`lftrain.evaluate.metrics`) and the reprojection residual (:func:`lftrain.methods.mart.reprojection_residual`,
no ground truth needed) -> rows (:class:`ProtocolResult`) -> :mod:`lftrain.evaluate.report`
(report.json, report.md) and :mod:`lftrain.evaluate.figures`.

Truths (issue 11): every method is scored against the same fixed set of truth volumes,
:data:`lftrain.data.targets.TRUTHS` (Gaussian sigma = 0.75 voxel, the headline ``q``; trilinear;
Gaussian 0.5 and 1.0: ``q_g075``, ``q_trilinear``, ``q_g050``, ``q_g100``), whatever target the
run was trained on. Positions: every detection (:func:`lftrain.evaluate.metrics.detect`) is localised to
sub-voxel precision (:func:`lftrain.evaluate.positions.localize`, ``gauss3`` and ``centroid``) and matched
one to one to the true particles within 2 and 1 voxels (:func:`lftrain.evaluate.positions.match_sample`;
the errors are those of the pairs within 2 voxels);
the rows carry each image's rates and errors, :attr:`ProtocolResult.matches` the matches for
pooling (:func:`lftrain.evaluate.positions.position_errors`).

Samples: the run's test split of the data; for a run trained on fields rendered on the fly
(split rule ``stream``), every sample of the data (none of them was seen in training).

Conditions: every concentration in the samples, noise-free (as stored); Gaussian noise
(:func:`lfsim.data.noise.gaussian_noise`, N(mu, mu^2) added to the normalised image, then clipped;
seeded by :func:`noisy_image`) at each mu on the samples nearest C = ``noise_c``; and, for the
LF-DNN only, the same noise-free samples re-rendered by the other renderer (analytic <->
Mitsuba). Every number is a mean over the samples of its condition (their count is reported).
"""

from __future__ import annotations

import math
import typing
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from tqdm import tqdm

from lfsim.camera.grids import VoxelGrid
from lfsim.camera.optics import Camera
from lfsim.common.finite import nonfinite
from lfsim.common.settings import ConfigError
from lfsim.data.noise import PAPER_MU_LEVELS
from lfsim.data.shards import open_shard
from lfsim.renderers.render import normalise, render_analytic, render_mitsuba
from lfsim.renderers.scene import load_scene
from lftrain.data.dataset import split_of
from lftrain.data.samples import noisy_image
from lftrain.data.shards import InputError, check_finite_raw, config_from_toml, shard_files
from lftrain.data.targets import TRUTHS, TargetSettings
from lftrain.evaluate.metrics import detect, quality, score
from lftrain.evaluate.positions import localize, match_sample, position_errors, true_positions
from lftrain.lfdnn.checkpoint import load_run_checkpoint
from lftrain.lfdnn.reconstruct import LFDNNReconstructor
from lftrain.methods.mart import MartOperator, MartSettings, reprojection_residual
from lftrain.methods.registry import METHODS as ALL_METHODS
from lftrain.methods.registry import WeightCache, camera_match
from lftrain.methods.weights import Basis

#: the methods compared (:data:`lftrain.methods.registry.METHODS` but the truth, which scores them)
METHODS: tuple[str, ...] = tuple(m for m in ALL_METHODS if m != "truth")
METRICS = ("q", "recall", "ghost_rate", "precision", "ghosts_per_true", "elongation_z_mm")
#: the localisers compared (lftrain.evaluate.positions.METHODS); the first gives the rows' errors
LOCALIZERS: tuple[str, ...] = ("gauss3", "centroid")
#: matching radii in voxels (Euclidean): recall and precision at each; the position errors are
#: those of the pairs at the first, 2 voxels (within 1 voxel the RMS could not exceed 1 voxel)
RADII: tuple[float, ...] = (2.0, 1.0)
#: the columns of position metrics per image (the first localiser, lftrain.evaluate.positions)
POSITION_METRICS = (
    "recall_1vox", "recall_2vox", "precision_1vox", "precision_2vox",
    "lateral_bias_vox", "lateral_rms_vox", "axial_bias_vox", "axial_rms_vox",
)  # fmt: skip


def truth_key(spread: str, sigma: float) -> str:
    """The column of Q against one truth: ``q_trilinear``, ``q_g075`` (Gaussian sigma 0.75) ..."""
    return f"q_g{int(round(sigma * 100)):03d}" if spread == "gaussian" else f"q_{spread}"


def truth_label(spread: str, sigma: float) -> str:
    return f"Gaussian sigma {sigma:g}" if spread == "gaussian" else spread


Method = str  # one of METHODS
Split = Literal["train", "val", "test"]


@dataclass
class EvalSettings:
    """Options of :func:`evaluate` (``lftrain evaluate --help``). Checked when built
    (:meth:`validate`: a :class:`lfsim.common.settings.ConfigError` naming the field)."""

    split: Split = "test"
    #: the target model the run must have been trained with ("" = any), e.g. "gaussian-0.75"
    expect_target: str = ""
    #: matching radii (voxels, Euclidean) of the position metrics; errors at the first
    radii: tuple[float, ...] = RADII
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
    #: refuse a weight matrix whose estimate (lftrain.methods.weights.estimate_weights) exceeds the
    #: memory available, before building it (False: build anyway)
    memory_check: bool = True

    def __post_init__(self) -> None:
        self.validate(None)

    def validate(self, source: str | None) -> None:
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
        if not (isinstance(self.noise_c, int | float) and math.isfinite(self.noise_c) and self.noise_c > 0):
            raise bad("noise_c", f"must be a finite concentration > 0 ppm (got {self.noise_c!r})")
        if not (isinstance(self.seed, int) and 0 <= self.seed < 2**32):
            raise bad("seed", f"must be an integer in [0, 2^32) (got {self.seed!r})")
        if not self.radii or not all(np.isfinite(r) and r > 0 for r in self.radii):
            raise bad("radii", f"every matching radius must be > 0 voxels (got {self.radii})")
        self.mart.validate(source, "mart.")
        self.pr_mart.validate(source, "pr_mart.")


def _test_samples(
    data: str | Path, split: str, seed: int
) -> tuple[str, list[tuple[Path, int, float]]]:
    """(config TOML, [(shard, id, C)]) of the split's samples (``"all"``: every sample), in id
    order."""
    out, config_toml = [], ""
    for f in shard_files(data):
        with open_shard(f) as r:
            config_toml = config_toml or r.config_toml
            ids = np.array(r.ids(), dtype=np.int64)
            if ids.size == 0:
                continue
            for i in ids if split == "all" else ids[split_of(ids, seed) == split]:
                out.append((f, int(i), float(r.read(int(i)).concentration_ppm)))
    out.sort(key=lambda t: t[1])
    return config_toml, out


@dataclass
class ProtocolResult:
    """What :func:`run_protocol` measured: ``rows`` (one per image, condition and method),
    ``cross`` (the LF-DNN on the other renderer's images), ``curve`` (quality against time),
    ``example`` ((C, id, target, {method: volume}) of the first noise-free sample), and what the
    report describes: the camera ``cfg``, voxel ``grid``, MART's ``weights`` and ``operator``."""

    rows: list[dict]
    matches: dict  # (condition, value, method, localiser) -> [lftrain.evaluate.positions.SampleMatch]
    cross: list[dict]
    curve: dict
    example: tuple | None
    cfg: Any
    grid: Any
    weights: Any
    operator: MartOperator
    record: Any = None  # the run's lftrain.lfdnn.run.RunRecord


def run_protocol(
    run: str | Path,
    data: str | Path,
    s: EvalSettings,
    *,
    log: Callable[[str], None] = print,
) -> ProtocolResult:
    """Reconstruct and score the samples of every condition (module docstring)."""
    ck = _load_run(run, s)
    record = ck["run"]  # the camera, split and target model the run was trained with
    split = "all" if record.split.rule == "stream" else s.split
    config_toml, samples = _test_samples(data, split, record.split.seed)
    cfg, grid = _data_camera(run, data, record, config_toml)
    if not samples:
        raise ValueError(f"{data}: no {split} samples")
    truth_models = {truth_key(sp, sg): TargetSettings(sp, sg) for sp, sg in TRUTHS}
    headline = next(iter(truth_models.values()))

    W, W_res = _weight_matrices(cfg, grid, s, log)
    op = MartOperator(W, s.device, memory_check=s.memory_check)
    net = LFDNNReconstructor(ck, device=s.device) if "lf-dnn" in s.methods else None

    chosen, noise_set, jobs = _conditions(samples, s)
    reader = _SampleReader()
    scorer = _ImageScorer(s, grid, truth_models, net, op, W_res)
    for kind, value, (f, i, c) in tqdm(jobs, desc="evaluate", unit="image", disable=None):
        scorer.score(kind, value, i, c, reader.read(f, i))

    # ---- LF-DNN across renderers -----------------------------------------------------------
    cross: list[dict] = []
    if s.cross_renderer and "lf-dnn" in s.methods:
        cam = Camera.from_config(cfg)
        cross = _cross_renderer(
            cfg, cam, grid, headline, chosen, reader.read, net, W_res, scorer.stored
        )

    # ---- quality against time: MART as its iterations grow, the LF-DNN's point -------------
    curve = _quality_curve(
        op, s, noise_set or next(iter(chosen.values())), reader.read, grid, headline, scorer.stored
    )
    reader.close()

    return ProtocolResult(
        rows=scorer.rows, matches=dict(scorer.matches), cross=cross, curve=curve,
        example=scorer.examples.get("slices"), cfg=cfg, grid=grid, weights=W, operator=op,
        record=record,
    )  # fmt: skip


def _load_run(run: str | Path, s: EvalSettings) -> dict:
    """The run's checkpoint; a run trained against another target than ``s.expect_target`` is
    refused."""
    ck = load_run_checkpoint(run)
    record = ck["run"]
    if s.expect_target and record.target.name != s.expect_target:
        raise ValueError(
            f"{run}: the run was trained against the target {record.target.name!r}, "
            f"not {s.expect_target!r} as asked"
        )
    return ck


def _data_camera(run, data, record, config_toml: str) -> tuple[Any, VoxelGrid]:
    """(camera config, voxel grid) of the data; a camera that is not the run's is refused."""
    cfg = config_from_toml(config_toml, f"{shard_files(data)[0]}:config_toml")  # the file's
    grid = VoxelGrid.from_config(cfg)
    if camera_match(record.config, cfg) != "same":
        raise ValueError(
            f"{run}: the run was trained on the camera {record.config.name or '?'!r} "
            f"({record.config.sensor.pixels[0]}^2 pixels, volume {record.config.volume.size_mm} mm); "
            f"{data} holds the camera {cfg.name or '?'!r} ({cfg.sensor.pixels[0]}^2 pixels, "
            f"volume {cfg.volume.size_mm} mm)"
        )
    return cfg, grid


def _weight_matrices(cfg, grid, s: EvalSettings, log: Callable[[str], None]) -> tuple[Any, Any]:
    """(W, W_res): MART's weight matrix (maybe supersampled), and the config grid's for the
    reprojection residual of every method (the same matrix unless supersampled)."""
    weights = WeightCache(cfg, grid, s.basis, log, s.memory_check)
    weights.check((s.supersample,) if s.supersample == 1 else (s.supersample, 1), device=s.device)
    wpath = Path(s.weights) if s.weights else None
    W = weights.get(s.supersample, wpath)
    W_res = W if s.supersample == 1 else weights.get(1)
    return W, W_res


def _conditions(
    samples: list[tuple[Path, int, float]], s: EvalSettings
) -> tuple[dict[float, list], list, list[tuple[str, float, tuple]]]:
    """Which samples, which conditions: (``per_c`` samples of every C, the noise samples (those
    of the C nearest ``noise_c``), the jobs ``(condition, value, (shard, id, C))``)."""
    by_c: dict[float, list] = defaultdict(list)
    for f, i, c in samples:
        by_c[round(c, 6)].append((f, i, c))
    chosen = {c: v[: s.per_c] for c, v in sorted(by_c.items())}
    c_noise = min(by_c, key=lambda c: abs(c - s.noise_c))
    noise_set = by_c[c_noise][: s.noise_samples]
    jobs: list[tuple[str, float, tuple]] = [("C", c, smp) for c, v in chosen.items() for smp in v]
    jobs += [("mu", mu, smp) for mu in s.noise_levels for smp in noise_set]
    return chosen, noise_set, jobs


class _SampleReader:
    """Samples read from their shards (each opened once, until :meth:`close`), their raw images
    and particle tables checked finite."""

    def __init__(self) -> None:
        self._readers: dict[Path, Any] = {}

    def read(self, f: Path, i: int):
        if f not in self._readers:
            self._readers[f] = open_shard(f)
        smp = self._readers[f].read(i)
        check_finite_raw(smp.raw, f, f"sample {i}: raw")
        why = nonfinite(smp.particles)
        if why:
            raise InputError(f, f"sample {i}: particles", why)
        return smp

    def close(self) -> None:
        for r in self._readers.values():
            r.close()


@dataclass
class _ImageScorer:
    """Reconstructs one image of a condition by every method and scores it against the truths:
    the rows, the matches, the first noise-free example and the LF-DNN's volumes of the stored
    images are collected here."""

    s: EvalSettings
    grid: Any
    truth_models: dict[str, TargetSettings]
    net: Any
    op: MartOperator
    W_res: Any
    rows: list[dict] = field(default_factory=list)
    matches: dict[tuple, list] = field(default_factory=lambda: defaultdict(list))
    examples: dict[str, Any] = field(default_factory=dict)
    #: the LF-DNN on the stored images (id -> (volume, seconds)), reused by the renderer
    #: comparison and the quality-time point instead of running the network again
    stored: dict[int, tuple[np.ndarray, float]] = field(default_factory=dict)

    def truths(self, parts: np.ndarray) -> dict[str, np.ndarray]:
        """The fixed truths of one particle table (the first is the headline)."""
        return {k: t.voxelize(parts, self.grid).volume for k, t in self.truth_models.items()}

    def score(self, kind: str, value: float, i: int, c: float, smp) -> None:
        """Every method on sample ``i`` (C = ``c``) under the condition ``kind`` = ``value``."""
        raw = smp.raw.astype(np.float32)
        if kind == "mu":
            raw = noisy_image(raw, value, self.s.seed, i)
        parts = smp.particles.astype(np.float64)
        tvols = self.truths(parts)
        tgt = next(iter(tvols.values()))  # the headline truth
        true_pos = true_positions(parts, self.grid.size, self.grid.voxel)
        vols = {}
        for m in self.s.methods:
            vol, sec, extra = self._reconstruct(m, raw, kind, i)
            pos_vol = np.maximum(vol, 0)
            detection = detect(pos_vol)
            peaks, labels, _ = detection
            sc = score(pos_vol, tgt, parts, self.grid.size, self.grid.voxel, detection=detection)
            key = (kind, value, m)
            for loc in LOCALIZERS:
                found = localize(pos_vol, peaks, loc, labels)
                self.matches[(*key, loc)].append(match_sample(found, true_pos, self.s.radii))
            row = {
                "condition": kind, "value": value, "id": i, "concentration_ppm": c,
                "method": m, "seconds": sec, **sc.to_dict(), **extra,
                **{k: quality(pos_vol, t) for k, t in tvols.items()},
                **_image_positions(self.matches[(*key, LOCALIZERS[0])][-1], self.grid),
                "residual": reprojection_residual(self.W_res, pos_vol, raw),
            }  # fmt: skip
            self.rows.append(row)
            vols[m] = vol
        if kind == "C" and "slices" not in self.examples:
            self.examples["slices"] = (c, i, tgt, vols)

    def _reconstruct(
        self, m: Method, raw: np.ndarray, kind: str, i: int
    ) -> tuple[np.ndarray, float, dict]:
        """(volume, seconds, extra columns) of method ``m`` on one image."""
        if m == "lf-dnn":
            r = self.net(raw)
            if kind == "C":
                self.stored[i] = (r.volume, r.seconds)
            return r.volume, r.seconds, {}
        st = self.s.mart if m == "mart" else self.s.pr_mart
        r = self.op.reconstruct(raw, st)
        extra = {f"seconds_{k}": v for k, v in r.seconds.items()}
        extra["kept_voxels"] = r.kept_voxels
        return r.volume, MartOperator.total(r.seconds), extra


def _image_positions(m, grid) -> dict[str, float]:
    """One image's position metrics (:data:`POSITION_METRICS` for the default radii)."""
    e = position_errors([m], grid.voxel, grid.counts[2])
    out = {}
    for r in m.radii:
        out[f"recall_{r:g}vox"] = e.recall[f"{r:g}"]
        out[f"precision_{r:g}vox"] = e.precision[f"{r:g}"]
    for k in ("lateral_bias_vox", "lateral_rms_vox", "axial_bias_vox", "axial_rms_vox"):
        out[k] = getattr(e, k)
    return out


def _cross_renderer(cfg, cam, grid, truth, chosen, read, net, W, stored) -> list[dict]:
    """``truth``: the headline truth model (:class:`lftrain.data.targets.TargetSettings`)."""
    scene = None
    rows = []
    for c, smps in chosen.items():
        for f, i, _ in smps:
            smp = read(f, i)
            parts = smp.particles.astype(np.float64)
            tgt = truth.voxelize(parts, grid).volume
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


def _quality_curve(op, s, smps, read, grid, truth, stored) -> dict:
    f, i, c = smps[0]
    smp = read(f, i)
    tgt = truth.voxelize(smp.particles.astype(np.float64), grid).volume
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
        curve["lf-dnn"] = {"seconds": sec, "q": quality(np.maximum(vol, 0), tgt)}
    return curve
