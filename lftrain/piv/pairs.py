"""Both frames of a rendered image pair (``lfsim render --flow SPEC --dt S``, read with
:func:`lfsim.data.shards.read_pair`) reconstructed into a volume pair on the camera's voxel grid,
ready for :func:`lftrain.piv.field.piv`.

Methods (:mod:`lftrain.methods.registry`): ``lf-dnn`` (a trained run, :class:`lftrain.lfdnn.reconstruct.LFDNNReconstructor`), ``mart``
and ``pr-mart`` (:class:`lftrain.methods.mart.MartOperator` with the weight matrix of the pair's camera:
loaded from ``weights`` when that file exists, else built, and saved there when a path is
given), and ``truth`` (the particle tables voxelised as Gaussians of sigma 0.75 voxel, the
headline truth of ``lftrain evaluate``: what the correlator alone gets from these particles).
"""

from __future__ import annotations

import os

import numpy as np

from lfsim.camera.grids import VoxelGrid
from lfsim.common.errors import BadInput, is_environment_error
from lfsim.common.finite import nonfinite
from lfsim.common.settings import ConfigError
from lfsim.data.shards import PairNotFoundError, read_pair
from lftrain.data.shards import InputError, config_from_toml
from lftrain.lfdnn.checkpoint import CheckpointError
from lftrain.methods.registry import METHODS, Reconstructors
from lftrain.piv.field import Volume

__all__ = ["pair_volumes"]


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
    pair: dict | None = None,
    cache: dict | None = None,
) -> tuple[Volume, Volume, dict]:
    """(volume A, volume B, pair) of pair ``pair_id`` of ``input_path`` (a pair shard or a folder
    of them) reconstructed by ``method``; ``pair`` is :func:`lfsim.data.shards.read_pair`'s dict.
    ``check(shape_zyx)``, when given, is called with the voxel grid before anything is
    reconstructed (so that a window that cannot fit is refused at once). ``pair``: the pair
    already read (``read_pair``'s dict); ``cache``: a dict kept across calls (a series) in which
    the reconstructors of a camera are kept, so that the LF-DNN and MART's weight matrix are
    loaded once.

    Raises BadInput naming the option (``--pair``, ``--input``, ``--run``, ``--method``) for a
    pair that is not there, a run of another camera, or a method without what it needs."""
    if method not in METHODS:
        raise BadInput(f"--method {method}: one of {', '.join(METHODS)}")
    if pair is None:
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
        why = nonfinite(pair[f"raw_{frame}"], "pixels")
        if why:
            raise BadInput(f"--input {where}: frame {frame.upper()}: {why}")
    spacing = (grid.voxel,) * 3
    try:
        vols = _reconstruct(
            pair, cfg, grid, where, method, run, weights, device, iterations, log, cache
        )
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


def _reconstruct(pair, cfg, grid, where, method, run, weights, device, iterations, log, cache):
    """The two volumes [frame A, frame B] of ``method`` (pair_volumes)."""
    rec = None if cache is None else cache.get(pair["config_toml"])
    if rec is None:
        rec = Reconstructors(
            cfg, grid, where, run=run, weights=weights, device=device, iterations=iterations,
            log=log,
        )  # fmt: skip
        if cache is not None:
            cache[pair["config_toml"]] = rec
    rec.where = where
    return [rec(method, pair[f"raw_{f}"], pair[f"particles_{f}"]) for f in ("a", "b")]
