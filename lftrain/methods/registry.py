"""Every reconstruction method in one place: its name, its label, and how it turns a raw image
into a volume. ``lftrain evaluate``, ``lftrain evaluate --flows``, ``lftrain piv`` and
``lftrain reconstruct`` all go through here.

* :data:`METHODS` / :data:`LABELS`: ``lf-dnn`` (the trained network,
  :class:`lftrain.lfdnn.reconstruct.LFDNNReconstructor`), ``mart`` and ``pr-mart``
  (:mod:`lftrain.methods.mart` on the weight matrix of paper Eq. 2), ``truth`` (the particle
  table voxelised by the headline truth, Gaussian sigma = 0.75 voxel). :func:`method_name`
  reads a name as a user writes it (``lfdnn`` is read as ``lf-dnn``).
* :func:`camera_match`: the one "same camera?" rule between a run and the images it is given.
* :class:`WeightCache`: the weight matrices of one camera, loaded from a file when it holds the
  matrix asked for, else built (and saved).
* :class:`Reconstructors`: the volumes of one camera's raw images by any method, the LF-DNN and
  the weight matrix loaded once.

The noise evaluation adds to an image is :func:`lftrain.data.samples.noisy_image` (the data
layer's, beside the training augmentation, so that both live in one module below every method).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from pathlib import Path
from typing import Literal

import numpy as np

from lfsim.camera.config import Config
from lfsim.camera.grids import VoxelGrid, sensor_shape
from lfsim.camera.optics import Camera
from lfsim.common.errors import BadInput
from lftrain.data.targets import DEFAULT_SIGMA_VOX, TargetSettings
from lftrain.lfdnn.checkpoint import load_run_checkpoint
from lftrain.lfdnn.reconstruct import LFDNNReconstructor
from lftrain.methods.mart import MartOperator, MartSettings, check_device_memory
from lftrain.methods.weights import (
    Basis,
    MemoryError_,
    WeightMatrix,
    build_weights,
    check_memory,
    estimate_weights,
    load_weights,
)

__all__ = [
    "Method",
    "METHODS",
    "LABELS",
    "method_name",
    "camera_match",
    "WeightCache",
    "Reconstructors",
]

Method = Literal["lf-dnn", "mart", "pr-mart", "truth"]
#: every method, in the order reports list them
METHODS: tuple[str, ...] = ("lf-dnn", "mart", "pr-mart", "truth")
#: how figures and tables name them
LABELS = {"lf-dnn": "LF-DNN", "mart": "MART", "pr-mart": "PR-MART", "truth": "truth volumes"}
#: other spellings users write
_SPELLINGS = {"lfdnn": "lf-dnn", "lf_dnn": "lf-dnn", "prmart": "pr-mart", "pr_mart": "pr-mart"}


def method_name(text: str) -> str:
    """The method ``text`` names, in the spelling of :data:`METHODS` (case and the ``lfdnn``
    spelling aside); anything else comes back stripped, for the settings to refuse naming it."""
    key = text.strip().lower()
    return _SPELLINGS.get(key, key if key in METHODS else text.strip())


def camera_match(run: Config, images: Config) -> Literal["same", "misaligned", "other"]:
    """Whether images of the camera ``images`` can be reconstructed by a run of the camera
    ``run``: ``"same"`` (the same optics and voxel grid, :class:`lfsim.camera.optics.Camera`
    and :class:`lfsim.camera.grids.VoxelGrid` equal), ``"misaligned"`` (the same but for the
    MLA's rotation and offset: decoded on its own sub-image grid, docs/conventions.md) or
    ``"other"``."""
    if VoxelGrid.from_config(run) != VoxelGrid.from_config(images):
        return "other"
    ours, theirs = Camera.from_config(run), Camera.from_config(images)
    if ours == theirs:
        return "same"
    aligned = dataclasses.replace(theirs, mla_rotation=0.0, mla_offset=(0.0, 0.0))
    return "misaligned" if aligned == ours else "other"


class WeightCache:
    """The weight matrices of one camera and voxel grid (paper Eq. 2, :mod:`lftrain.methods.weights`):
    loaded from a file when it holds the matrix asked for (checked: camera, grid, supersampling,
    basis), else built (and saved to the file when one is given)."""

    def __init__(
        self, cfg, grid, basis: Basis = "point", log: Callable[[str], None] = print,
        memory_check: bool = True,
    ):  # fmt: skip
        self.cfg, self.grid, self.basis, self.log = cfg, grid, basis, log
        self.sensor = sensor_shape(cfg)
        self.memory_check = memory_check

    def check(
        self, supersamples: tuple[int, ...], override: str = "--no-memory-check",
        device: str | None = None,
    ) -> int:  # fmt: skip
        """Refuse (:class:`lftrain.methods.weights.MemoryError_`) the matrices of ``supersamples``
        together when their estimate exceeds the memory available (unless ``memory_check`` is
        off); with a CUDA ``device``, also the first one's operator there (MART runs on the
        first). Returns the estimate in bytes (the host's)."""
        ests = [estimate_weights(self.cfg, basis=self.basis, supersample=k) for k in supersamples]
        need = sum(e.bytes for e in ests)
        if self.memory_check:
            what = [
                f"the weight matrix ({self.basis} basis, supersample {k}: {e.voxels:,} voxels, "
                f"~{e.nnz:,} non-zeros)" for k, e in zip(supersamples, ests, strict=True)
            ]  # fmt: skip
            check_memory(need, " and ".join(what), override=override)
            if device is not None:
                check_device_memory(
                    ests[0].device_bytes, device, f"MART's operator of {what[0]}",
                    override=override,
                )  # fmt: skip
        return need

    def get(self, supersample: int, path: Path | None = None) -> WeightMatrix:
        """The matrix of ``supersample``: ``path``'s when it exists (ValueError naming it when it
        holds another), else built and saved there when given."""
        k, log = supersample, self.log
        if path and path.exists():
            w = load_weights(path)
            want = tuple(n * k for n in self.grid.shape)
            if (w.sensor, w.grid_shape, w.supersample, w.basis) != (self.sensor, want, k, self.basis):
                raise ValueError(
                    f"{path}: the weight matrix is for another camera, grid, supersampling or "
                    f"basis (it has {w.grid_shape} voxels, supersample {w.supersample}, "
                    f"basis {w.basis})"
                )
            log(f"weight matrix: loaded {path} ({w.nnz:,} non-zeros)")
            return w
        log(f"weight matrix ({self.basis} basis, supersample {k}): building ...")
        w = build_weights(self.cfg, basis=self.basis, supersample=k, memory_check=False)  # checked
        log(f"weight matrix: {w.nnz:,} non-zeros, {w.nbytes / 1e9:.2f} GB, {w.build_seconds:.1f} s")
        if path:
            w.save(path)
        return w


class Reconstructors:
    """The volumes of raw images of one camera by any of :data:`METHODS`, with the LF-DNN and
    MART's weight matrix loaded once and reused for every image.

    ``cfg`` the images' camera config, ``grid`` its :class:`lfsim.camera.grids.VoxelGrid`;
    ``where`` names the input in messages. The LF-DNN is loaded on the first ``lf-dnn`` call,
    the weight matrix on the first ``mart``/``pr-mart`` call (``weights``: loaded when that file
    exists, else built, and saved there when a path is given). BadInput naming the option for a
    method without what it needs, or a run of another camera."""

    def __init__(self, cfg, grid, where, *, run=None, weights=None, device=None,
                 iterations: int = 5, log=print):  # fmt: skip
        self.cfg, self.grid, self.where = cfg, grid, where
        self.run, self.weights, self.device = run, weights, device
        self.iterations, self.log = iterations, log
        self._net = None
        self._op = None
        #: seconds spent loading or building (LF-DNN, weight matrix)
        self.setup_s: dict[str, float] = {}

    def net(self):
        """The LF-DNN of ``run`` (loaded once)."""
        if self._net is None:
            if self.run is None:
                raise BadInput("--method lf-dnn needs --run RUN (a trained run or model folder)")
            t0 = time.perf_counter()
            ck = load_run_checkpoint(self.run)
            theirs = ck["run"].config
            if camera_match(theirs, self.cfg) != "same":
                raise BadInput(
                    f"--input {self.where}: made with the camera {self.cfg.name or '?'!r}, the "
                    f"run {self.run} was trained on the camera {theirs.name or '?'!r}: use a run "
                    "of that camera"
                )
            self._net = LFDNNReconstructor(ck, device=self.device)
            self.setup_s["lf-dnn"] = time.perf_counter() - t0
        return self._net

    def operator(self) -> MartOperator:
        """MART's :class:`lftrain.methods.mart.MartOperator` on the camera's weight matrix (once)."""
        if self._op is None:
            t0 = time.perf_counter()
            path = Path(self.weights) if self.weights else None
            cache = WeightCache(self.cfg, self.grid, log=self.log)
            if path is None or not path.exists():
                try:
                    cache.check((1,), override="", device=self.device)
                except MemoryError_ as exc:
                    raise BadInput(f"--method mart/pr-mart: {exc}") from None
            try:
                w = cache.get(1, path)
            except ValueError as exc:
                raise BadInput(f"--weights {exc}") from None
            try:
                self._op = MartOperator(w, self.device or "cpu")
            except MemoryError_ as exc:  # a GPU without room for it
                raise BadInput(f"--method mart/pr-mart: {exc}") from None
            self.setup_s["weights"] = time.perf_counter() - t0
        return self._op

    def __call__(self, method: str, raw: np.ndarray, particles: np.ndarray) -> np.ndarray:
        """The (nz, ny, nx) volume of one frame: ``raw`` its (rows, cols) image, ``particles``
        its (P, 5) table (used by ``truth`` only)."""
        if method == "truth":
            t = TargetSettings("gaussian", DEFAULT_SIGMA_VOX)
            return t.voxelize(particles, self.grid).volume
        if method == "lf-dnn":
            return self.net()(np.asarray(raw, dtype=np.float32)).volume
        s = MartSettings(iterations=self.iterations, pre_recognition=method == "pr-mart")
        return self.operator().reconstruct(np.asarray(raw), s).volume
