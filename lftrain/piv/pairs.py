"""Both frames of a rendered image pair (``lfsim render --flow SPEC --dt S``, read with
:func:`lfsim.data.shards.read_pair`) reconstructed into a volume pair on the camera's voxel grid,
ready for :func:`lftrain.piv.field.piv`.

Methods: ``lf-dnn`` (a trained run, :class:`lftrain.lfdnn.reconstruct.LFDNNReconstructor`), ``mart``
and ``pr-mart`` (:class:`lftrain.methods.mart.MartOperator` with the weight matrix of the pair's camera:
loaded from ``weights`` when that file exists, else built, and saved there when a path is
given), and ``truth`` (the particle tables voxelised as Gaussians of sigma 0.75 voxel, the
headline truth of ``lftrain evaluate``: what the correlator alone gets from these particles).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Literal

import numpy as np

from lftrain.piv.field import Volume

__all__ = ["Method", "METHODS", "pair_volumes", "PairReconstructor"]

Method = Literal["lf-dnn", "mart", "pr-mart", "truth"]
METHODS: tuple[str, ...] = ("lf-dnn", "mart", "pr-mart", "truth")


def pair_volumes(
    input_path: str | os.PathLike[str],
    pair_id: int,
    method: str,
    *,
    run: str | os.PathLike[str] | None = None,
    weights: str | os.PathLike[str] | None = None,
    device: str | None = None,
    iterations: int = 5,
    check=None,
    log=print,
) -> tuple[Volume, Volume, dict]:
    """(volume A, volume B, pair) of pair ``pair_id`` of ``input_path`` (a pair shard or a folder
    of them) reconstructed by ``method``; ``pair`` is :func:`lfsim.data.shards.read_pair`'s dict.
    ``check(shape_zyx)``, when given, is called with the voxel grid before anything is
    reconstructed (so that a window that cannot fit is refused at once).

    Raises BadInput naming the option (``--pair``, ``--input``, ``--run``, ``--method``) for a
    pair that is not there, a run of another camera, or a method without what it needs."""
    from lfsim.camera.grids import VoxelGrid
    from lfsim.common.errors import BadInput, is_environment_error
    from lfsim.common.settings import ConfigError
    from lfsim.data.shards import PairNotFoundError, read_pair
    from lftrain.data.shards import InputError, config_from_toml
    from lftrain.lfdnn.checkpoint import CheckpointError

    if method not in METHODS:
        raise BadInput(f"--method {method}: one of {', '.join(METHODS)}")
    try:
        pair = read_pair(input_path, pair_id)
    except PairNotFoundError as exc:
        raise BadInput(f"--pair {pair_id}: {exc}") from None
    except FileNotFoundError as exc:
        raise BadInput(f"--input {exc}") from None
    cfg = config_from_toml(pair["config_toml"], f"{pair['path']}: config_toml")
    grid = VoxelGrid.from_config(cfg)
    if check is not None:
        check(grid.shape)
    where = f"{pair['path']} pair {pair_id}"
    for frame in ("a", "b"):
        if not np.all(np.isfinite(pair[f"raw_{frame}"])):
            raise BadInput(f"--input {where}: frame {frame.upper()} has NaN or infinite pixels")
    spacing = (grid.voxel,) * 3
    try:
        vols = _reconstruct(pair, cfg, grid, where, method, run, weights, device, iterations, log)
    except ValueError as exc:  # an image the method cannot use (shape, negative pixels ...)
        if is_environment_error(exc) or isinstance(exc, ConfigError | CheckpointError | InputError):
            raise  # these name their own file
        raise BadInput(f"--input {where}: {exc}") from None
    out = [
        Volume(
            np.asarray(v, dtype=np.float32), grid.origin, spacing, f"{where} frame {f} ({method})"
        )
        for v, f in zip(vols, ("A", "B"), strict=True)
    ]
    return out[0], out[1], pair


class PairReconstructor:
    """The volumes of image pairs of one camera by any of :data:`METHODS`, with the LF-DNN and
    MART's weight matrix loaded once and reused for every pair (``lftrain evaluate --flows``).

    ``cfg`` the pair's camera config, ``grid`` its :class:`lfsim.camera.grids.VoxelGrid`; ``where``
    names the input in messages. The LF-DNN is loaded on the first ``lf-dnn`` call, the weight
    matrix on the first ``mart``/``pr-mart`` call (``weights``: loaded when that file exists,
    else built, and saved there when a path is given). BadInput naming the option for a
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
            import time

            from lfsim.camera.optics import Camera
            from lfsim.common.errors import BadInput
            from lftrain.lfdnn.checkpoint import load_run_checkpoint
            from lftrain.lfdnn.reconstruct import LFDNNReconstructor

            if self.run is None:
                raise BadInput("--method lf-dnn needs --run RUN (a trained run or model folder)")
            t0 = time.perf_counter()
            ck = load_run_checkpoint(self.run)
            theirs = ck["run"].config
            if Camera.from_config(theirs) != Camera.from_config(self.cfg):
                raise BadInput(
                    f"--input {self.where}: made with the camera {self.cfg.name or '?'!r}, the "
                    f"run {self.run} was trained on the camera {theirs.name or '?'!r}: use a run "
                    "of that camera"
                )
            self._net = LFDNNReconstructor(ck, device=self.device)
            self.setup_s["lf-dnn"] = time.perf_counter() - t0
        return self._net

    def operator(self):
        """MART's :class:`lftrain.methods.mart.MartOperator` on the camera's weight matrix (once)."""
        if self._op is None:
            import time

            from lfsim.common.errors import BadInput
            from lftrain.methods.mart import MartOperator
            from lftrain.methods.weights import (
                MemoryError_,
                build_weights,
                check_memory,
                estimate_weights,
                load_weights,
            )

            t0 = time.perf_counter()
            grid = self.grid
            path = Path(self.weights) if self.weights else None
            if path is not None and path.exists():
                w = load_weights(path)
                if w.grid_shape != grid.shape or w.supersample != 1:
                    raise BadInput(
                        f"--weights {path}: for a grid of {w.grid_shape} voxels (supersample "
                        f"{w.supersample}), the pair's camera has {grid.shape}"
                    )
            else:
                est = estimate_weights(self.cfg)
                try:
                    check_memory(
                        est.bytes, "--method mart/pr-mart: the weight matrix of the camera"
                    )
                except MemoryError_ as exc:
                    raise BadInput(str(exc)) from None
                self.log(f"lftrain piv: building the weight matrix ({est.voxels:,} voxels) ...")
                w = build_weights(self.cfg, memory_check=False)
                if path is not None:
                    w.save(path)
            self._op = MartOperator(w, self.device or "cpu")
            self.setup_s["weights"] = time.perf_counter() - t0
        return self._op

    def __call__(self, method: str, raw: np.ndarray, particles: np.ndarray) -> np.ndarray:
        """The (nz, ny, nx) volume of one frame: ``raw`` its (rows, cols) image, ``particles``
        its (P, 5) table (used by ``truth`` only)."""
        if method == "truth":
            from lftrain.data.targets import DEFAULT_SIGMA_VOX, TargetSettings

            t = TargetSettings("gaussian", DEFAULT_SIGMA_VOX)
            return t.voxelize(particles, self.grid).volume
        if method == "lf-dnn":
            return self.net()(np.asarray(raw, dtype=np.float32)).volume
        from lftrain.methods.mart import MartSettings

        s = MartSettings(iterations=self.iterations, pre_recognition=method == "pr-mart")
        return self.operator().reconstruct(np.asarray(raw), s).volume


def _reconstruct(pair, cfg, grid, where, method, run, weights, device, iterations, log):
    """The two volumes [frame A, frame B] of ``method`` (pair_volumes)."""
    rec = PairReconstructor(
        cfg, grid, where, run=run, weights=weights, device=device, iterations=iterations, log=log
    )
    return [rec(method, pair[f"raw_{f}"], pair[f"particles_{f}"]) for f in ("a", "b")]
