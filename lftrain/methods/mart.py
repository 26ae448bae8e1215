"""MART and PR-MART: the tomographic baselines of the paper (section 2, Fig. 3; ref. [36]).

Given the weight matrix W of paper Eq. 2 (:mod:`lftrain.methods.weights`) and a raw image I, MART
(Elsinga et al. 2006) finds a non-negative volume E with ``W E ~ I`` by multiplicative updates

    E_j <- E_j (I_i / sum_k w_ik E_k)^(mu w_ij),

applied pixel after pixel, with the weights of each pixel scaled so that its largest is 1 (w in
[0, 1], as Elsinga's line-of-sight weights; W itself is in flux units); mu is the relaxation.
Here the pixels are taken a block at a time, one block per sub-aperture view
(:func:`lftrain.methods.weights.pixel_views`): the pixels of one view look along parallel, disjoint lines
of sight, so a voxel meets ~1 pixel of a block, and the block applies the product of its pixels'
updates with the ratios computed once for the block,

    E_j <- E_j exp(mu sum_i w^_ij log r_i),   w^_ij = w_ij / max_k w_ik,
    r_i = max(I_i, f) / max((W E)_i, f).

On the small camera this gives the same Q as the pixel-by-pixel loop to 3 decimals
(``benchmarks.mart``), at the speed of two sparse products per block. One iteration sweeps every
block once. ``f`` = ``floor`` x max(I) keeps a dark pixel
(I_i = 0, common: the geometric images of particles are sharp) from setting a voxel to exactly
0 in one step; without it one dark pixel in a voxel's footprint would zero the voxel for good.

**PR-MART** first runs the line-of-sight pre-recognition: every voxel whose footprint meets a
dark pixel is set to 0 (and stays 0 under the multiplicative update); dark = not above
the threshold after the lit pixels are dilated by ``pr_dilate_px`` pixels (a
particle inside a voxel but off its centre lights pixels next to the voxel's point-basis
footprint, which a strict test would call dark), then MART. The threshold is ``pr_threshold`` x
max(I), or by default (``pr_threshold=None``) estimated from the image: the median plus 3
robust standard deviations (1.4826 MAD) of its pixels, which are mostly background. For a
noise-free image that is 0 (only exactly dark pixels are dark); for the paper's noise
N(mu, mu^2) it is ~4 mu, above ~99.9 % of the background. The same rule needs no knowledge of
the noise, so it works on real images.

**Initialisation**: ``"uniform"`` (every voxel the same, the total projected flux equal to the
image's) or ``"mlos"`` (multiplicative line of sight: the weighted geometric mean of the pixels a
voxel projects to, rescaled the same way).

Runs with torch on any device (``device="cuda"`` when present); the matrix is uploaded once per
:class:`MartOperator` and reused for every image. The volume is returned in the units of E
(image units per unit of W's columns).
"""

from __future__ import annotations

import time
import typing
import warnings
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Literal

import numpy as np
import torch

from lfsim.common.finite import nonfinite
from lfsim.common.settings import ConfigError
from lftrain.methods.weights import (
    MemoryError_,
    WeightMatrix,
    operator_vector_bytes,
    release_freed_memory,
)

__all__ = ["MartSettings", "MartOperator", "MartResult", "INITS"]

Init = Literal["uniform", "mlos"]
INITS: tuple[str, ...] = typing.get_args(Init)


@dataclass(frozen=True)
class MartSettings:
    """Options of :meth:`MartOperator.reconstruct` (module docstring). Checked when built
    (:meth:`validate`: a :class:`lfsim.common.settings.ConfigError`, a ``ValueError``)."""

    iterations: int = 5
    relax: float = 0.1
    floor: float = 0.03
    init: Init = "uniform"
    pre_recognition: bool = False
    pr_threshold: float | None = None
    pr_dilate_px: int = 6

    def __post_init__(self) -> None:
        self.validate(None)

    def validate(self, source: str | None, prefix: str = "") -> None:
        """Check the fields; errors name ``source`` and the field (``prefix`` + name)."""

        def bad(name: str, message: str) -> ConfigError:
            return ConfigError(source or "<settings>", prefix + name, message)

        if not (isinstance(self.iterations, int) and self.iterations >= 0):
            raise bad("iterations", f"must be an integer >= 0 (got {self.iterations!r})")
        if not 0.0 < float(self.relax) <= 2.0:
            raise bad("relax", f"must lie in (0, 2] (got {self.relax})")
        if not 0.0 < float(self.floor) < 1.0:
            raise bad("floor", f"must lie in (0, 1) (got {self.floor})")
        if self.init not in INITS:
            raise bad("init", f"must be one of {', '.join(INITS)} (got {self.init!r})")
        if self.pr_threshold is not None and not 0.0 <= float(self.pr_threshold) < 1.0:
            raise bad("pr_threshold", f"must lie in [0, 1) (got {self.pr_threshold})")
        if not (isinstance(self.pr_dilate_px, int) and self.pr_dilate_px >= 0):
            raise bad("pr_dilate_px", f"must be an integer >= 0 (got {self.pr_dilate_px!r})")

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class MartResult:
    """A reconstruction: ``volume`` (nz, ny, nx) float32; ``seconds`` of each stage
    (``pre_recognition``, ``init``, ``iterations``); the volume is on the config's grid (summed
    from W's finer grid when W is supersampled); ``residual``: relative L1 reprojection
    residual ``|W E - I|_1 / |I|_1`` after each iteration (when tracked); ``kept_voxels``: voxels
    left by the pre-recognition (all without it)."""

    volume: np.ndarray
    seconds: dict[str, float]
    residual: list[float] = field(default_factory=list)
    kept_voxels: int = 0


def _csr(indptr: np.ndarray, indices: np.ndarray, data: np.ndarray, shape, device) -> torch.Tensor:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # "sparse CSR support is in beta"
        t = torch.sparse_csr_tensor(
            torch.from_numpy(np.ascontiguousarray(indptr, dtype=np.int32)),
            torch.from_numpy(np.ascontiguousarray(indices, dtype=np.int32)),
            torch.from_numpy(np.ascontiguousarray(data, dtype=np.float32)),
            size=tuple(int(s) for s in shape),
            check_invariants=False,
        )
    return t.to(device)


def device_free_bytes(device: str | torch.device) -> int | None:
    """Free bytes on a CUDA device (``torch.cuda.mem_get_info``); None for the host's devices,
    whose memory :func:`lftrain.methods.weights.check_memory` checks."""
    dev = torch.device(device)
    if dev.type != "cuda":
        return None
    free, _total = torch.cuda.mem_get_info(dev)
    return int(free)


def check_device_memory(
    need: int, device: str | torch.device, what: str, *, override: str = ""
) -> None:
    """Refuse (:class:`lftrain.methods.weights.MemoryError_`) ``need`` bytes for ``what`` on a
    CUDA ``device`` with less free memory (:func:`device_free_bytes`); the host is not
    checked here. ``override``: the option that skips the check, for the message."""
    free = device_free_bytes(device)
    if free is not None and need > free:
        raise MemoryError_(
            f"{what} needs about {need / 1e9:.3g} GB on {device}, and {free / 1e9:.3g} GB of "
            "it is free: refused before building"
            + (f" ({override} builds it anyway)" if override else "")
        )


class MartOperator:
    """W split into its view blocks, each as CSR and transposed CSR, on ``device``, and each
    pixel's largest weight (Elsinga's normalisation).

    Memory: about :attr:`WeightMatrix.nbytes` on the device (8 bytes per non-zero, twice).
    """

    def __init__(
        self, weights: WeightMatrix, device: str | torch.device = "cpu", memory_check: bool = True
    ):
        import scipy.sparse as sp  # heavy: scipy

        t0 = time.perf_counter()
        self.weights = weights
        self.device = torch.device(device)
        if memory_check:  # a GPU's memory (the host's was checked before W was built)
            check_device_memory(
                weights.nbytes
                + operator_vector_bytes(weights.n_voxels, int(np.prod(weights.sensor))),
                self.device,
                f"MART's operator ({weights.nnz:,} non-zeros)",
            )
        nv = weights.n_voxels
        self.blocks: list[tuple[int, int, torch.Tensor, torch.Tensor]] = []
        bp, ptr = weights.block_ptr, weights.indptr
        colsum = np.zeros(nv, dtype=np.float64)
        for b in range(bp.size - 1):
            r0, r1 = int(bp[b]), int(bp[b + 1])
            p0, p1 = int(ptr[r0]), int(ptr[r1])
            if r1 == r0 or p1 == p0:
                continue
            # the block's rows are contiguous in W: its arrays are views, not copies
            ip = (ptr[r0 : r1 + 1] - p0).astype(np.int32)
            ind, dat = weights.indices[p0:p1], weights.data[p0:p1]
            fwd = _csr(ip, ind, dat, (r1 - r0, nv), self.device)
            t = sp.csr_matrix((dat, ind, ip), shape=(r1 - r0, nv)).T.tocsr()
            t.sort_indices()
            bwd = _csr(t.indptr, t.indices, t.data, (nv, r1 - r0), self.device)
            colsum += np.asarray(t.sum(axis=1), dtype=np.float64).ravel()
            self.blocks.append((r0, r1, fwd, bwd))
            del t
        self.colsum = torch.from_numpy(colsum.astype(np.float32)).to(self.device)
        # Elsinga's weights are w_ij / max_k w_ik (the pixel's largest weight is 1): per pixel,
        # 1 / its largest weight, applied to log r so that W^T serves as it is
        nonempty = np.diff(ptr) > 0
        rowmax = np.zeros(weights.pixel.size, dtype=np.float64)
        if weights.nnz:
            rowmax[nonempty] = np.maximum.reduceat(weights.data, ptr[:-1][nonempty])
        inv = np.where(rowmax > 0, 1.0 / np.where(rowmax > 0, rowmax, 1.0), 0.0)
        self.inv_rowmax = torch.from_numpy(inv.astype(np.float32)).to(self.device)
        release_freed_memory()
        self.setup_seconds = time.perf_counter() - t0

    def _sync(self) -> None:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)

    def project(self, E: torch.Tensor) -> torch.Tensor:
        """(R,) forward projection of a flat volume (nv,) on the kept pixels."""
        out = torch.empty(self.weights.pixel.size, device=self.device)
        for r0, r1, fwd, _ in self.blocks:
            out[r0:r1] = fwd @ E
        return out

    def backproject(self, v: torch.Tensor) -> torch.Tensor:
        """(nv,) ``W^T v`` of a (R,) vector on the kept pixels."""
        out = torch.zeros(self.weights.n_voxels, device=self.device)
        for r0, r1, _, bwd in self.blocks:
            out += bwd @ v[r0:r1]
        return out

    @staticmethod
    def dark_level(image: np.ndarray, threshold: float | None = None) -> float:
        """The level at or below which a pixel is dark (module docstring)."""
        img = np.asarray(image, dtype=np.float64)
        if threshold is not None:
            return float(threshold) * float(img.max())
        med = float(np.median(img))
        return med + 3.0 * 1.4826 * float(np.median(np.abs(img - med)))

    def dark_voxels(
        self, image: np.ndarray, threshold: float | None, dilate_px: int
    ) -> torch.Tensor:
        """(nv,) bool: voxels whose footprint meets a dark pixel (the pre-recognition)."""
        from scipy import ndimage  # heavy: scipy

        img = np.asarray(image, dtype=np.float64)
        lit = img > self.dark_level(img, threshold)
        if dilate_px:
            lit = ndimage.binary_dilation(
                lit, structure=np.ones((3, 3), bool), iterations=dilate_px
            )
        dark = torch.from_numpy((~lit.reshape(-1)[self.weights.pixel]).astype(np.float32))
        return self.backproject(dark.to(self.device)) > 0

    def reconstruct(
        self,
        image: np.ndarray,
        settings: MartSettings = MartSettings(),
        *,
        track_residual: bool = False,
        callback: Callable[[int, np.ndarray, float], None] | None = None,
    ) -> MartResult:
        """Reconstruct a raw image (rows, cols) (normalised or not: the volume scales with it).

        ``callback(iteration, volume, seconds_so_far)`` is called after every iteration (for
        quality-against-time curves; its own time is not counted).
        """
        s = settings
        w = self.weights
        full = np.asarray(image)
        I_np = w.rows_of(full)  # ValueError for another sensor's image
        why = nonfinite(full, "pixels")
        if why:
            raise ValueError(f"the image: {why}: MART needs a finite image")
        if (full < 0).any():
            raise ValueError(f"the image has negative pixels (down to {float(full.min()):g}): MART needs I >= 0")
        seconds = {"pre_recognition": 0.0, "init": 0.0, "iterations": 0.0}
        nz, ny, nx = w.grid_shape
        cz, cy, cx = w.coarse_shape
        img_t = torch.from_numpy(I_np).to(self.device)
        peak = float(I_np.max()) if I_np.size else 0.0
        if peak <= 0:
            return MartResult(np.zeros((cz, cy, cx), np.float32), seconds, [], 0)
        fl = s.floor * peak
        logI = torch.log(torch.clamp(img_t, min=fl))

        t0 = time.perf_counter()
        kill = None
        if s.pre_recognition:
            kill = self.dark_voxels(image, s.pr_threshold, s.pr_dilate_px)
            self._sync()
        seconds["pre_recognition"] = time.perf_counter() - t0

        t0 = time.perf_counter()
        if s.init == "uniform":
            E = torch.ones(w.n_voxels, device=self.device)
        else:
            E = torch.exp(self.backproject(logI) / torch.clamp(self.colsum, min=1e-30))
        if kill is not None:
            E[kill] = 0.0
        flux = float((self.colsum * E).sum())
        if flux > 0:
            E *= float(img_t.sum()) / flux
        self._sync()
        seconds["init"] = time.perf_counter() - t0

        residual: list[float] = []
        norm = float(img_t.sum())
        for it in range(s.iterations):
            t0 = time.perf_counter()
            for r0, r1, fwd, bwd in self.blocks:
                p = fwd @ E
                lr = (logI[r0:r1] - torch.log(torch.clamp(p, min=fl))) * self.inv_rowmax[r0:r1]
                E *= torch.exp(s.relax * (bwd @ lr))
            self._sync()
            seconds["iterations"] += time.perf_counter() - t0
            if track_residual:
                residual.append(float((self.project(E) - img_t).abs().sum()) / norm)
            if callback is not None:
                fine = E.reshape(nz, ny, nx).cpu().numpy()
                callback(it + 1, w.coarsen(fine), self.total(seconds))
        vol = w.coarsen(E.reshape(nz, ny, nx).cpu().numpy()).astype(np.float32)
        kept = int(w.n_voxels - (int(kill.sum()) if kill is not None else 0))
        return MartResult(vol, seconds, residual, kept)

    @staticmethod
    def total(seconds: dict[str, float]) -> float:
        return float(sum(seconds.values()))


def reprojection_residual(weights: WeightMatrix, volume: np.ndarray, image: np.ndarray) -> float:
    """Relative L1 residual ``|a W E - I|_1 / |I|_1`` of any reconstruction E against its raw
    image, with the scale a fitted by least squares (an LF-DNN volume is in target units). It
    needs no ground truth: usable on real images. 1.0 for an empty volume."""
    meas = np.asarray(image, dtype=np.float64).reshape(-1)
    norm = float(np.abs(meas).sum())
    if norm == 0:
        return 0.0
    p = weights.project(volume).reshape(-1)
    pp = float(p @ p)
    a = float(p @ meas) / pp if pp > 0 else 0.0
    return float(np.abs(a * p - meas).sum() / norm)
