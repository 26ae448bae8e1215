"""The tomographic weight matrix w_ij of paper Eq. 2, from the analytic ray tracer.

``I_i = sum_j w_ij E_j``: pixel i of the raw image (flat index ``row * cols + col``) receives
``w_ij`` of voxel j's intensity E_j (voxels flat ``(iz * ny + iy) * nx + ix`` on the grid of
:mod:`lftrain.data.targets`). Column j is the exact image (:func:`lfsim.renderers.analytic.contributions`) of a
unit-intensity source in voxel j, so ``W E`` is what the camera would record of the volume E; a
column sums to the flux of a unit source that reaches the sensor (1 minus vignetting).

**Basis** (what "a voxel" emits), a choice the paper does not state:

* ``"point"`` (default): a tracer particle of the config's diameter at the voxel's centre. A
  volume E is then the trilinear (cloud-in-cell) picture of the particles that
  :func:`lftrain.data.targets.voxelize` gives the LF-DNN; one column has ~300-800 non-zeros.
* ``"box"``: the voxel's integrated emission, a uniform cube of side h (``s^3`` sub-cubes of
  side h/s, each an equal-area square source at its centre depth; s = ``box_samples``, default
  2). Laterally exact; in depth a midpoint rule. Its footprint is 2-4x a 10 um particle's, so
  the sharp geometric images of sparse particles are not in its range: measured in
  ``docs/mart.md``, it fits images worse and costs ~3x the non-zeros and ~25x the build time.

**Layout.** Only pixels some voxel reaches are kept (``pixel``: their flat sensor indices). Rows
are grouped by sub-aperture view: the pixel's offset from its sub-image centre, rounded
(:func:`pixel_views`), so block b holds the pixels of one view in every lens; MART sweeps the
blocks in turn. Inside a block the rows are in sensor order. Per block the matrix is held as CSR
(rows x voxels) and its transpose as CSR (voxels x rows): float32 values, int32 indices, so
8 bytes per non-zero twice (:attr:`WeightMatrix.nbytes`).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import math
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Literal

import numpy as np

from lfsim.camera.grids import VoxelGrid
from lfsim.camera.optics import Camera
from lfsim.common.io import output_file
from lfsim.common.sysinfo import available_memory_bytes, default_threads
from lfsim.common.units import um_to_mm
from lfsim.renderers.analytic import contributions
from lftrain.data.decode import SubimageGrid

if TYPE_CHECKING:  # pragma: no cover
    import scipy.sparse

    from lfsim.camera.config import Config

__all__ = [
    "WeightMatrix",
    "build_weights",
    "pixel_views",
    "load_weights",
    "BASES",
    "WeightEstimate",
    "estimate_weights",
    "operator_vector_bytes",
    "MemoryError_",
    "check_memory",
]

Basis = Literal["point", "box"]
BASES = ("point", "box")
FORMAT_VERSION = 2


def pixel_views(cam: Camera) -> np.ndarray:
    """Sub-aperture view of every pixel: (rows, cols) int64 ``(oy + H) * (2H + 1) + (ox + H)``,
    with (ox, oy) the pixel's offset from the nearest sub-image centre rounded to whole pixels
    and H = ceil(pitch_px / 2). Pixels of one view in different lenses look along parallel
    lines of sight (``docs/decode.md``). For a rotated MLA (``mla.rotation_deg``) the nearest
    lens and the offset are taken along the lattice's rotated axes, as the decoder samples its
    views (``R(-rotation) (pixel - centre)``); the grouping only orders MART's sweeps, the
    weights themselves are the exact images of :func:`lfsim.renderers.analytic.contributions`."""
    grid = SubimageGrid.from_camera(cam)
    half = int(math.ceil(max(grid.pitch_px) / 2))
    if not grid.is_axis_aligned:
        return _pixel_views_rotated(grid, half)
    offs = []
    for axis in (0, 1):
        pos = np.arange(grid.pixels[axis], dtype=np.float64)
        n = grid.lenses[axis]
        k = np.rint((pos - grid.centre_px[axis]) / grid.pitch_px[axis] + (n - 1) / 2)
        k = np.clip(k, 0, n - 1)
        centre = grid.centre_px[axis] + grid.pitch_px[axis] * (k - (n - 1) / 2)
        offs.append(np.clip(np.rint(pos - centre).astype(np.int64), -half, half) + half)
    ox, oy = offs
    return oy[:, None] * (2 * half + 1) + ox[None, :]


def _pixel_views_rotated(grid, half: int) -> np.ndarray:
    """:func:`pixel_views` on a rotated lattice: per pixel, the lens whose lattice cell holds
    it (``R(-t) (p - centre_px) / pitch + (n - 1)/2``, rounded and clipped) and the offset from
    that lens's centre along the lattice axes (``R(-t) (p - c_k)``), rounded."""
    cols, rows = grid.pixels
    nx, ny = grid.lenses
    c, s = grid.rotation_matrix()[:, 0]  # cos t, sin t
    x = np.arange(cols, dtype=np.float64)[None, :] - grid.centre_px[0]
    y = np.arange(rows, dtype=np.float64)[:, None] - grid.centre_px[1]
    u, v = c * x + s * y, -s * x + c * y  # R(-t) (p - centre), (rows, cols)
    kx = np.clip(np.rint(u / grid.pitch_px[0] + (nx - 1) / 2), 0, nx - 1)
    ky = np.clip(np.rint(v / grid.pitch_px[1] + (ny - 1) / 2), 0, ny - 1)
    ox = u - grid.pitch_px[0] * (kx - (nx - 1) / 2)
    oy = v - grid.pitch_px[1] * (ky - (ny - 1) / 2)
    ox = np.clip(np.rint(ox).astype(np.int64), -half, half) + half
    oy = np.clip(np.rint(oy).astype(np.int64), -half, half) + half
    return oy * (2 * half + 1) + ox


@dataclass
class WeightMatrix:
    """w_ij of paper Eq. 2, sparse, grouped by sub-aperture view (module docstring).

    Attributes:
        sensor: (rows, cols) of the raw image.
        grid_shape: (nz, ny, nx) of the voxel grid W is built on (the config's grid refined
            ``supersample`` times per axis).
        basis: ``"point"`` or ``"box"``.
        pixel: (R,) int64 flat sensor index of each kept row, grouped by block.
        block_ptr: (B + 1,) int64: block b is rows ``block_ptr[b]:block_ptr[b + 1]``.
        indptr: (R + 1,) int64, indices (nnz,) int32 voxel, data (nnz,) float32: the CSR rows.
        build_seconds: wall time of :func:`build_weights` (kept in the file when saved).
        supersample: the refinement of the config's voxel grid W is built on.
        loaded_from: the file it was read from ("" when built here).
    """

    sensor: tuple[int, int]
    grid_shape: tuple[int, int, int]
    basis: str
    pixel: np.ndarray
    block_ptr: np.ndarray
    indptr: np.ndarray
    indices: np.ndarray
    data: np.ndarray
    build_seconds: float = 0.0
    supersample: int = 1
    loaded_from: str = ""

    @property
    def coarse_shape(self) -> tuple[int, int, int]:
        """(nz, ny, nx) of the config's voxel grid (volumes are reported on it)."""
        k = self.supersample
        nz, ny, nx = self.grid_shape
        return (nz // k, ny // k, nx // k)

    def coarsen(self, volume: np.ndarray) -> np.ndarray:
        """A volume on W's grid summed onto the config's grid (k^3 fine voxels per voxel)."""
        k = self.supersample
        if k == 1:
            return volume
        nz, ny, nx = self.coarse_shape
        return volume.reshape(nz, k, ny, k, nx, k).sum(axis=(1, 3, 5))

    @property
    def n_voxels(self) -> int:
        nz, ny, nx = self.grid_shape
        return nz * ny * nx

    @property
    def nnz(self) -> int:
        return int(self.data.size)

    @property
    def nbytes(self) -> int:
        """Bytes as :class:`lftrain.methods.mart.MartOperator` holds the matrix: these arrays, each
        block's int32 row offsets, and each block's transpose (values, int32 voxel-major
        offsets and indices)."""
        blocks = int(np.count_nonzero(np.diff(self.block_ptr)))
        own = self.data.nbytes + self.indices.nbytes + self.indptr.nbytes
        return int(
            own
            + 4 * (self.pixel.size + blocks)
            + self.data.nbytes
            + self.indices.nbytes
            + 4 * (self.n_voxels + 1) * blocks
        )

    def csr(self) -> scipy.sparse.csr_matrix:
        """The kept rows as a scipy CSR matrix (R x voxels), no copy of the arrays."""
        import scipy.sparse as sp  # heavy: scipy

        return sp.csr_matrix(
            (self.data, self.indices, self.indptr), shape=(self.pixel.size, self.n_voxels)
        )

    def project(self, volume: np.ndarray) -> np.ndarray:
        """``W E``: the raw image (rows, cols) float64 of a volume (nz, ny, nx) (any units)."""
        v = np.asarray(volume, dtype=np.float32).reshape(-1)
        if v.size != self.n_voxels:
            raise ValueError(f"volume has {v.size} voxels, the matrix {self.n_voxels}")
        img = np.zeros(self.sensor[0] * self.sensor[1])
        img[self.pixel] = self.csr() @ v
        return img.reshape(self.sensor)

    def rows_of(self, image: np.ndarray) -> np.ndarray:
        """The kept pixels of a raw image (rows, cols): (R,) float32."""
        img = np.asarray(image)
        if img.shape != self.sensor:
            raise ValueError(f"image is {img.shape}, the matrix's sensor {self.sensor}")
        return img.reshape(-1)[self.pixel].astype(np.float32)

    def stats(self) -> dict:
        return {
            "basis": self.basis,
            "voxels": self.n_voxels,
            "pixels_kept": int(self.pixel.size),
            "blocks": int(self.block_ptr.size - 1),
            "nnz": self.nnz,
            "nnz_per_voxel": self.nnz / max(1, self.n_voxels),
            "bytes": self.nbytes,
            "build_seconds": self.build_seconds,
            "supersample": self.supersample,
            "loaded_from": self.loaded_from,
        }

    def save(self, path: str | Path) -> None:
        """Write an ``.npz`` (uncompressed, atomically)."""
        with output_file(Path(path), what="--weights") as tmp, open(tmp, "wb") as f:
            np.savez(
                f,
                version=FORMAT_VERSION,
                sensor=np.array(self.sensor),
                grid_shape=np.array(self.grid_shape),
                supersample=self.supersample,
                build_seconds=self.build_seconds,
                basis=np.array(self.basis),
                pixel=self.pixel,
                block_ptr=self.block_ptr,
                indptr=self.indptr,
                indices=self.indices,
                data=self.data,
            )


def load_weights(path: str | Path) -> WeightMatrix:
    """Read a matrix written by :meth:`WeightMatrix.save` (ValueError names the file; the
    arrays are checked: consistent, finite weights >= 0, indices in range)."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            if int(z["version"]) != FORMAT_VERSION:
                raise ValueError(f"format version {int(z['version'])}, expected {FORMAT_VERSION}")
            w = WeightMatrix(
                sensor=tuple(int(v) for v in z["sensor"]),  # type: ignore[arg-type]
                grid_shape=tuple(int(v) for v in z["grid_shape"]),  # type: ignore[arg-type]
                basis=str(z["basis"]),
                pixel=z["pixel"],
                block_ptr=z["block_ptr"],
                indptr=z["indptr"],
                indices=z["indices"],
                data=z["data"],
                supersample=int(z["supersample"]),
                build_seconds=float(z["build_seconds"]) if "build_seconds" in z else 0.0,
                loaded_from=str(path),
            )
    except (OSError, KeyError, ValueError) as exc:
        raise ValueError(f"{path}: not a weight matrix file ({exc})") from exc
    return _checked(w, path)


def _checked(w: WeightMatrix, path: Path) -> WeightMatrix:
    """A loaded matrix whose arrays are consistent and whose weights are finite and >= 0 (MART
    would turn one NaN weight into an all-NaN volume), else ValueError naming the file."""
    n_rows = w.pixel.size
    if (
        w.indptr.size != n_rows + 1
        or int(w.indptr[-1]) != w.data.size
        or w.indices.size != w.data.size
    ):
        raise ValueError(
            f"{path}: not a consistent weight matrix (row offsets, indices and values disagree)"
        )
    if w.data.size and not (np.isfinite(w.data).all() and float(w.data.min()) >= 0):
        raise ValueError(f"{path}: data: the weights must be finite and >= 0 (a damaged file)")
    if w.indices.size and (int(w.indices.min()) < 0 or int(w.indices.max()) >= w.n_voxels):
        raise ValueError(f"{path}: indices: voxel indices outside the {w.n_voxels} voxels")
    if n_rows and (int(w.pixel.min()) < 0 or int(w.pixel.max()) >= w.sensor[0] * w.sensor[1]):
        raise ValueError(f"{path}: pixel: pixel indices outside the sensor")
    return w


class MemoryError_(ValueError):
    """A weight matrix (or what is built with it) that would not fit in the memory available:
    refused before anything is allocated. The message gives the estimate and the memory."""


@dataclass(frozen=True)
class WeightEstimate:
    """What :func:`build_weights` and :class:`lftrain.methods.mart.MartOperator` would need, before
    building: ``voxels``, ``nnz`` (non-zeros, from tracing a sample of voxels), ``bytes`` (the
    peak while building and holding W with its operator), ``device_bytes`` (what the operator
    puts on its device, CUDA's memory when MART runs there: both CSR copies of every view block,
    a few voxel- and pixel-sized vectors)."""

    voxels: int
    nnz: int
    nnz_per_voxel: float
    bytes: int
    device_bytes: int = 0


#: voxels traced to estimate the non-zeros per voxel (spread over depth, where the footprint grows)
_PROBE_VOXELS = 64


def estimate_weights(
    cfg: Config, *, basis: Basis = "point", supersample: int = 1, box_samples: int = 2
) -> WeightEstimate:
    """The size of W before it is built: its non-zeros from tracing :data:`_PROBE_VOXELS`
    voxels spread over the depths (the footprint grows with the defocus) and the lateral
    positions, times the voxel count; its bytes as the build and MART hold them (the build's
    peak, ~24 bytes per non-zero, or :attr:`WeightMatrix.nbytes` with every view block,
    whichever is larger). The non-zeros come within 1 % of the built matrix's on the shipped
    cameras (tested); the paper camera's estimate is 14.3 GB against 11.8-14.3 GB measured
    (docs/mart.md). Milliseconds."""
    cam = Camera.from_config(cfg)
    grid = _fine_grid(cfg, supersample)
    nz, ny, nx = grid.shape
    n_vox = nz * ny * nx
    rng = np.random.default_rng(0)  # fixed probe voxels: the estimate is reproducible
    probe = np.unique(
        (np.linspace(0, nz - 1, _PROBE_VOXELS).round().astype(np.int64) * ny
         + rng.integers(0, ny, _PROBE_VOXELS)) * nx + rng.integers(0, nx, _PROBE_VOXELS)
    )  # fmt: skip
    P = _sources(cfg, grid, probe, basis, box_samples)
    c = contributions(cam, P)
    rows, cols = cam.pixels[1], cam.pixels[0]
    on = c.on((rows, cols))
    n_sub = P.shape[0] // probe.size
    key = probe[c.pid[on] // n_sub] * (rows * cols) + c.row[on] * cols + c.col[on]
    per_voxel = np.unique(key).size / probe.size
    nnz = int(math.ceil(per_voxel * n_vox))
    half = int(math.ceil(cam.subimage_pitch / cam.pixel / 2))
    blocks = (2 * half + 1) ** 2
    # the build's peak (~24 bytes per non-zero: 14.3 GB measured for the paper camera's 590 M,
    # docs/mart.md) or the matrix with its operator (WeightMatrix.nbytes, every view block
    # counted), whichever is larger; plus the sensor-sized index arrays
    held = 16 * nnz + 4 * (n_vox + 1) * blocks
    need = max(24 * nnz, held) + 16 * rows * cols
    on_device = held + operator_vector_bytes(n_vox, rows * cols)
    return WeightEstimate(n_vox, nnz, per_voxel, int(need), int(on_device))


def operator_vector_bytes(voxels: int, pixels: int) -> int:
    """What :class:`lftrain.methods.mart.MartOperator` puts on its device besides W's blocks
    (:attr:`WeightMatrix.nbytes`): a few float32 voxel- and pixel-sized vectors (column sums,
    row maxima, the volume and its updates), 16 bytes each of a voxel and a pixel."""
    return 16 * int(voxels) + 16 * int(pixels)


def check_memory(need: int, what: str, *, available: int | None = None, override: str = "") -> None:
    """Refuse (:class:`MemoryError_`) ``need`` bytes for ``what`` when more than the memory
    available (:func:`lfsim.common.sysinfo.available_memory_bytes`, or ``available``); a machine that
    does not say is not checked. ``override``: the option that skips the check, for the message."""
    avail = available_memory_bytes() if available is None else available
    if avail is not None and need > avail:
        raise MemoryError_(
            f"{what} needs about {need / 1e9:.3g} GB of memory, and {avail / 1e9:.3g} GB is "
            "available: refused before building"
            + (f" ({override} builds it anyway)" if override else "")
        )


def release_freed_memory() -> None:
    """Hand freed heap memory back to the OS (glibc ``malloc_trim``; a no-op elsewhere).

    The build frees thousands of chunk-sized arrays; glibc keeps much of that memory in its heap,
    so the process's resident size would stay GBs above what it holds at paper scale."""
    try:
        ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):  # pragma: no cover - not glibc
        pass


def _sources(cfg: Config, grid: VoxelGrid, voxels: np.ndarray, basis: str, s: int) -> np.ndarray:
    """Particle table (len(voxels) * n_sub, 5) of the basis sources of the given flat voxels."""
    nz, ny, nx = grid.shape
    iz, rem = np.divmod(voxels, ny * nx)
    iy, ix = np.divmod(rem, nx)
    centre = np.stack([grid.centres(0)[ix], grid.centres(1)[iy], grid.centres(2)[iz]], axis=1)
    h = grid.voxel
    if basis == "point":
        offs = np.zeros((1, 3))
        d = um_to_mm(cfg.particles.diameter_um)
    else:
        o = ((np.arange(s) + 0.5) / s - 0.5) * h
        offs = np.stack(np.meshgrid(o, o, o, indexing="ij"), axis=-1).reshape(-1, 3)
        d = 2.0 * (h / s) / math.sqrt(math.pi)  # equal-area square of side h / s
    n_sub = offs.shape[0]
    P = np.empty((voxels.size * n_sub, 5))
    P[:, :3] = (centre[:, None, :] + offs[None, :, :]).reshape(-1, 3)
    P[:, 3] = d
    P[:, 4] = 1.0 / n_sub
    return P


def build_weights(
    cfg: Config,
    *,
    basis: Basis = "point",
    box_samples: int = 2,
    supersample: int = 1,
    chunk: int = 1024,
    threads: int | None = None,
    progress: Callable[[int], None] | None = None,
    memory_check: bool = True,
) -> WeightMatrix:
    """Build W for a config, vectorised over voxels and threaded over chunks.

    Args:
        cfg: the config (camera and voxel grid).
        basis: ``"point"`` or ``"box"`` (module docstring).
        box_samples: sub-cubes per axis of the ``"box"`` basis.
        supersample: build W on the config's voxel grid refined k times per axis (k^3 times
            the voxels and non-zeros); :class:`lftrain.methods.mart.MartOperator` then returns volumes
            summed back onto the config's grid. The sharp images of particles smaller than a
            voxel fit a finer grid far better (``docs/mart.md``).
        chunk: voxels per batch of the tracer (bounds memory: ~1 MB per voxel in flight).
        threads: worker threads (numpy releases the GIL); default: the CPUs (at most 8).
        progress: called with the number of voxels finished after each chunk.
        memory_check: refuse (:class:`MemoryError_`, before allocating anything) a matrix whose
            estimate (:func:`estimate_weights`) exceeds the memory available.

    Returns:
        :class:`WeightMatrix`. The result does not depend on ``chunk`` or ``threads``.
    """
    _check_build_options(basis, supersample, box_samples)
    if memory_check:
        est = estimate_weights(cfg, basis=basis, supersample=supersample, box_samples=box_samples)
        check_memory(
            est.bytes,
            f"the weight matrix ({basis} basis, supersample {supersample}: {est.voxels:,} "
            f"voxels, ~{est.nnz:,} non-zeros)",
        )
    t0 = time.perf_counter()
    cam = Camera.from_config(cfg)
    grid = _fine_grid(cfg, supersample)
    cols, rows = cam.pixels
    view = pixel_views(cam).reshape(-1)
    tracer = _ChunkTracer(cfg, cam, grid, basis, box_samples, chunk)
    columns = _trace_columns(tracer, threads or default_threads(), progress)
    # rows: the pixels any voxel reaches, grouped by view, in sensor order inside a view
    kept = np.nonzero(columns.seen)[0]
    kept = kept[np.argsort(view[kept], kind="stable")]
    indptr, indices, data = _csr_rows(columns, kept)
    n_blocks = int(view.max()) + 1
    block_ptr = np.searchsorted(view[kept], np.arange(n_blocks + 1), side="left").astype(np.int64)
    release_freed_memory()
    return WeightMatrix(
        sensor=(rows, cols),
        grid_shape=grid.shape,
        basis=basis,
        supersample=supersample,
        pixel=kept,
        block_ptr=block_ptr,
        indptr=indptr,
        indices=indices,
        data=data,
        build_seconds=time.perf_counter() - t0,
    )


def _check_build_options(basis: str, supersample: int, box_samples: int) -> None:
    """Refuse (ValueError) an unknown basis, a supersample that is not an integer >= 1 or
    ``box_samples`` under 1."""
    if basis not in BASES:
        raise ValueError(f"basis must be one of {', '.join(BASES)} (got {basis!r})")
    if not (isinstance(supersample, int) and supersample >= 1):
        raise ValueError(f"supersample must be an integer >= 1 (got {supersample!r})")
    if box_samples < 1:
        raise ValueError(f"box_samples must be >= 1 (got {box_samples})")


def _fine_grid(cfg: Config, supersample: int) -> VoxelGrid:
    """The config's voxel grid refined ``supersample`` times per axis (W's grid)."""
    grid = VoxelGrid.from_config(cfg)
    return VoxelGrid(grid.size, grid.voxel / supersample)


@dataclass(frozen=True)
class _ChunkTracer:
    """Traces the columns of W for one chunk of ``chunk`` consecutive voxels (:meth:`trace`)."""

    cfg: Config
    cam: Camera
    grid: VoxelGrid
    basis: str
    box_samples: int
    chunk: int

    @property
    def n_voxels(self) -> int:
        return int(np.prod(self.grid.shape))

    def trace(self, start: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The chunk of voxels from ``start``: its entries' pixels (int32, flat sensor index),
        per voxel of the chunk its entry count, and the entries' values (float32), in voxel
        order and, within a voxel, in pixel order; one entry per (voxel, pixel) with a weight
        > 0."""
        cols, rows = self.cam.pixels
        vox = np.arange(start, min(self.n_voxels, start + self.chunk))
        P = _sources(self.cfg, self.grid, vox, self.basis, self.box_samples)
        c = contributions(self.cam, P)
        on = c.on((rows, cols))
        pix = c.row[on] * cols + c.col[on]
        n_sub = P.shape[0] // vox.size
        v = vox[c.pid[on] // n_sub]
        # one entry per (voxel, pixel): box sub-sources (and a lens edge) can repeat a pixel
        key = v * (rows * cols) + pix
        key, inv = np.unique(key, return_inverse=True)
        val = np.bincount(inv, weights=c.value[on]).astype(np.float32)
        v, pix = np.divmod(key, rows * cols)
        keep = val > 0
        # pixels as int32 (a sensor has < 2^31 of them); per voxel of the chunk, its count
        return (
            pix[keep].astype(np.int32),
            np.bincount(v[keep] - start, minlength=vox.size),
            val[keep],
        )


@dataclass
class _Columns:
    """W's columns as traced (:func:`_trace_columns`), chunk by chunk in voxel order: each
    part's entries' pixels and values, the entries per voxel (``counts``), and which pixels
    any voxel reaches (``seen``)."""

    pix_parts: list[np.ndarray]
    val_parts: list[np.ndarray]
    counts: np.ndarray
    seen: np.ndarray


def _trace_columns(
    tracer: _ChunkTracer, threads: int, progress: Callable[[int], None] | None
) -> _Columns:
    """Trace every chunk on ``threads`` threads, at most 2 chunks per thread in flight,
    collected in voxel order; ``progress`` is told each chunk's voxels."""
    n_vox = tracer.n_voxels
    cols, rows = tracer.cam.pixels
    # Memory: only the pixel (int32) and value (float32) of each entry are kept while tracing,
    # with at most 2 chunks per thread in flight; the rest is counts and masks of the sensor.
    # The chunks come in voxel order and, within a voxel, in pixel order: a CSC matrix, whose
    # conversion to CSR (scipy's counting sort) costs only the output. Peak: ~3x the matrix.
    starts = list(range(0, n_vox, tracer.chunk))
    out = _Columns([], [], np.zeros(n_vox, dtype=np.int64), np.zeros(rows * cols, dtype=bool))
    with ThreadPoolExecutor(max_workers=threads) as pool:
        pending: deque = deque()
        todo = iter(starts)
        for start in todo:
            pending.append((start, pool.submit(tracer.trace, start)))
            if len(pending) >= 2 * threads:
                break
        while pending:
            start, fut = pending.popleft()
            nxt = next(todo, None)
            if nxt is not None:
                pending.append((nxt, pool.submit(tracer.trace, nxt)))
            p, cnt, w = fut.result()
            out.pix_parts.append(p)
            out.val_parts.append(w)
            out.counts[start : start + cnt.size] = cnt
            out.seen[p] = True
            if progress:
                progress(cnt.size)
    return out


def _csr_rows(columns: _Columns, kept: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The traced columns as CSR rows over the ``kept`` pixels (row r is pixel ``kept[r]``):
    (indptr int64, indices int32, data float32), each row's voxels sorted. The parts are
    consumed (emptied) on the way, to bound the peak memory."""
    n_vox = columns.counts.size
    nnz = int(columns.counts.sum())
    # int32 offsets while they fit: scipy would otherwise copy the int32 row indices to int64
    ptr_t = np.int32 if nnz < np.iinfo(np.int32).max else np.int64
    col_ptr = np.zeros(n_vox + 1, dtype=ptr_t)
    np.cumsum(columns.counts, out=col_ptr[1:])
    row_of = np.full(columns.seen.size, -1, dtype=np.int32)
    row_of[kept] = np.arange(kept.size, dtype=np.int32)
    pix_parts = columns.pix_parts
    for k, part in enumerate(pix_parts):  # pixel -> row, in place, part by part
        pix_parts[k] = row_of[part]
    del row_of
    r = _concatenate(pix_parts, np.int32)
    val = _concatenate(columns.val_parts, np.float32)
    import scipy.sparse as sp  # heavy: scipy

    csr = sp.csc_matrix((val, r, col_ptr), shape=(kept.size, n_vox)).tocsr()
    del val, r, col_ptr
    csr.sort_indices()
    indptr = csr.indptr.astype(np.int64)
    indices = csr.indices.astype(np.int32, copy=False)
    data = csr.data.astype(np.float32, copy=False)
    return indptr, indices, data


def _concatenate(parts: list, dtype) -> np.ndarray:
    """The parts end to end (an empty ``dtype`` array for none), emptying ``parts``."""
    out = np.concatenate(parts) if parts else np.zeros(0, dtype)
    parts.clear()
    return out
