"""Reconstructing a particle volume from a raw light-field image with a trained LF-DNN.

raw (rows, cols) -> decode (the run record's camera and decoder settings,
:class:`lftrain.lfdnn.run.RunRecord`; the grid from the optics or a calibration) -> views
(V, ny, nx) -> LF-DNN -> volume [iz, iy, ix] on the config's voxel grid (lftrain.data.targets:
object-space axes, voxel centres at -size/2 + (i + 1/2) h), written to HDF5 (and VTK .vti).

**Frames.** The network sees the light field in the MLA's frame (:class:`lftrain.data.decode.
MlaFrame`): for a grid with a rotation or a centre off the axis (a misaligned MLA, from a
calibration) its volume is the world turned by -rotation about the optical axis and shifted.
:class:`LFDNNReconstructor` gives the world's frame by default (``frame="world"``:
:func:`volume_to_world`, linear interpolation per depth slice) or the network's own
(``frame="mla"``); :attr:`Reconstruction.frame` says which. For an aligned grid the two are
the same volume and nothing is resampled.

A network trained in the camera's **chief-ray grid** (its record's ``target.frame``,
:mod:`lftrain.data.chiefray`) is resampled from that grid into the world's first
(:func:`lftrain.data.chiefray.chief_ray_to_world`) when ``frame="world"``; ``frame="mla"`` keeps
the network's own volume, in the chief-ray grid.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch

from lfsim.camera.grids import VoxelGrid, sensor_shape
from lfsim.camera.optics import Camera
from lfsim.common.finite import nonfinite
from lfsim.common.io import hdf5_bytes, write_bytes
from lftrain.data.chiefray import chief_ray_to_world
from lftrain.data.decode import MlaFrame, SubimageGrid, decoder_for, volume_crop
from lftrain.lfdnn.checkpoint import load_run_checkpoint, model_from_checkpoint
from lftrain.lfdnn.run import RECORD_KEY

__all__ = [
    "Reconstruction",
    "LFDNNReconstructor",
    "reconstruct",
    "write_volume",
    "load_run_checkpoint",
    "volume_to_world",
    "positions_to_world",
    "Frame",
]

Frame = Literal["world", "mla"]
_FRAMES = ("world", "mla")


@dataclass
class Reconstruction:
    volume: np.ndarray  # (nz, ny, nx) float32, the network's output (target units: max ~1)
    origin_mm: tuple[float, float, float]  # centre of voxel (0, 0, 0), (x, y, z)
    spacing_mm: tuple[float, float, float]
    seconds: float  # decode + network
    frame: str = "world"  # "world", or "mla": the MLA's frame (module docstring)
    mla_frame: MlaFrame | None = None  # the decoder's MLA frame (None: the world's)


def positions_to_world(idx: np.ndarray, frame: MlaFrame, vox: VoxelGrid) -> np.ndarray:
    """Particle positions found in an MLA-frame volume, in the world's frame (exact).

    Args:
        idx: (N, 3) continuous voxel indices (iz, iy, ix) on ``vox`` in the MLA's frame (as
            :func:`lftrain.evaluate.positions.localize` gives them; voxel i's centre at i).
        frame: the decoder's :class:`lftrain.data.decode.MlaFrame`.
        vox: the voxel grid.

    Returns:
        (N, 3) continuous voxel indices (iz, iy, ix) of the same points in the world's frame
        (``MlaFrame.to_world`` of their positions in mm).
    """
    idx = np.asarray(idx, dtype=np.float64).reshape(-1, 3)
    o = np.asarray(vox.origin)  # (x, y, z) of voxel (0, 0, 0)'s centre
    xyz = o[None, :] + idx[:, ::-1] * vox.voxel
    return ((frame.to_world(xyz) - o[None, :]) / vox.voxel)[:, ::-1]


def volume_to_world(volume: np.ndarray, frame: MlaFrame, vox: VoxelGrid) -> np.ndarray:
    """A volume reconstructed in the MLA's frame, resampled into the world's on the same grid.

    World voxel centre p = (x, y, z) takes the MLA-frame volume's value at ``frame.to_mla(p)``
    (same z, so per depth slice), by bilinear interpolation in (x, y); points outside the
    MLA-frame grid read 0 (the camera's crop does not see there). Linear interpolation keeps
    the volume non-negative and adds no ringing, but it smooths blobs of sigma 0.75 voxel: the
    truth voxelised in the MLA frame and resampled keeps Q 0.91-0.92 against the world truth
    (``python -m benchmarks.misaligned``; cubic splines give 0.94, with negative lobes).
    Particle positions are better converted exactly: detect in the MLA-frame volume and map
    the positions with :func:`positions_to_world`.

    Args:
        volume: (nz, ny, nx) [iz, iy, ix] on ``vox`` (object-space axes), in the MLA's frame.
        frame: :class:`lftrain.data.decode.MlaFrame` of the decoder (``MlaFrame.from_grid``).
        vox: the voxel grid (:class:`lfsim.camera.grids.VoxelGrid`).

    Returns:
        (nz, ny, nx) float32 in the world's frame (``volume`` itself when the frame is the
        identity).
    """
    from scipy.ndimage import map_coordinates  # heavy: scipy

    volume = np.asarray(volume)
    if volume.shape != vox.shape:
        raise ValueError(f"the volume is {volume.shape}, the voxel grid {vox.shape}")
    if frame.is_identity:
        return volume
    zc, yc, xc = (vox.centres(a) for a in (2, 1, 0))
    Z, Y, X = np.meshgrid(zc, yc, xc, indexing="ij")
    q = frame.to_mla(np.stack([X, Y, Z], axis=-1))  # (nz, ny, nx, 3) x', y', z mm
    x0, y0, _ = vox.origin
    coords = np.stack(
        [
            np.broadcast_to(np.arange(vox.shape[0])[:, None, None], vox.shape),
            (q[..., 1] - y0) / vox.voxel,
            (q[..., 0] - x0) / vox.voxel,
        ]
    )
    out = map_coordinates(volume.astype(np.float64), coords, order=1, mode="constant", cval=0.0)
    return out.astype(np.float32)


class LFDNNReconstructor:
    """A checkpoint's decoder and network, set up once and applied to many raw images.

    Everything comes from the checkpoint's run record (``ck["run"]``): the camera, the decoder
    settings (views, orientation, interpolation); a ``calibration`` replaces only the grid. A
    calibrated grid with a rotation or an offset puts the network's volume in the MLA's frame
    (:attr:`mla_frame`); ``frame="world"`` (the default) turns it into the world's frame
    (:func:`volume_to_world`), ``frame="mla"`` keeps the network's own."""

    def __init__(
        self,
        ck: dict,
        calibration=None,
        device: str | None = None,
        amp: str = "off",
        frame: Frame = "world",
    ):
        if frame not in _FRAMES:
            raise ValueError(f"frame must be one of {', '.join(_FRAMES)} (got {frame!r})")

        self.record = rec = ck[RECORD_KEY]
        self.cfg = cfg = rec.config
        cam = Camera.from_config(cfg)
        grid = calibration or SubimageGrid.from_camera(cam)
        self.sensor = sensor_shape(grid.pixels)
        d = rec.decoder
        self.decoder = decoder_for(
            grid, volume_crop(cfg, grid.lenses), d.views, d.orientation, d.interpolation
        )
        self.device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
        self.model = model_from_checkpoint(ck, self.device)
        self.amp = amp
        if amp == "bf16":  # bf16 convolutions on a CPU are fast in channels-last only (70 s
            # against 0.3 s for a paper-scale image with models/small: docs/model.md, "Speed")
            self.model = self.model.to(memory_format=torch.channels_last)
        self.frame = frame
        #: the frame the network's volume is in (the decoder's grid against the record's optics)
        self.mla_frame = MlaFrame.from_grid(grid, cam)
        self.object_distance = cam.object_distance
        vox = VoxelGrid.from_config(cfg)
        self.voxel_grid = vox
        self.shape = vox.shape
        self.origin = vox.origin
        self.spacing = (vox.voxel,) * 3

    def __call__(self, raw: np.ndarray) -> Reconstruction:
        if raw.shape != self.sensor:
            raise ValueError(
                f"the raw image is {raw.shape[0]} x {raw.shape[1]}, "
                f"the run's camera {self.sensor[0]} x {self.sensor[1]}"
            )
        why = nonfinite(raw, "pixels")
        if why:
            raise ValueError(f"the raw image: {why} (a damaged image)")
        dev = self.device
        t0 = time.perf_counter()
        views = self.decoder(
            np.clip(raw.astype(np.float32) / max(float(raw.max()), 1e-30), 0.0, 1.0)
        )
        x = torch.from_numpy(views)[None].to(dev)
        if self.amp == "bf16":
            x = x.contiguous(memory_format=torch.channels_last)
        with (
            torch.no_grad(),
            torch.autocast(dev.type, dtype=torch.bfloat16, enabled=self.amp == "bf16"),
        ):
            out = self.model(x)
        vol = out[0].float().cpu().numpy()
        if vol.shape != self.shape:
            raise ValueError(f"the network gives {vol.shape}, the voxel grid is {self.shape}")
        if self.frame == "world":
            if self.record.target.frame == "chief-ray":  # a network trained in that grid
                vol = chief_ray_to_world(vol, self.voxel_grid, self.object_distance)
            vol = volume_to_world(vol, self.mla_frame, self.voxel_grid)
        seconds = time.perf_counter() - t0
        mla = None if self.mla_frame.is_identity else self.mla_frame
        return Reconstruction(
            vol.astype(np.float32), self.origin, self.spacing, seconds, self.frame, mla
        )


def reconstruct(
    ck: dict,
    raw: np.ndarray,
    calibration=None,
    device: str | None = None,
    amp: str = "off",
    frame: Frame = "world",
) -> Reconstruction:
    """Reconstruct one raw image with the checkpoint ``ck`` (:func:`lftrain.lfdnn.checkpoint.load_checkpoint`)."""
    return LFDNNReconstructor(ck, calibration, device, amp, frame)(raw)


def write_volume(path: str | Path, rec: Reconstruction, meta: dict) -> None:
    """Write VOLUME.h5 (dataset ``volume``, attributes ``origin_mm``, ``spacing_mm``, ``frame``
    ("world" or "mla"; with an MLA frame also ``mla_rotation_deg``, ``mla_offset_mm``), ...). The
    file is built in memory and written atomically (:func:`lfsim.common.io.write_bytes`): a full disk
    is an :class:`lfsim.common.errors.EnvironmentFailure` naming ``path``, nothing half-written (h5py
    writing straight to a full disk crashed the process)."""
    frame = {"frame": rec.frame}
    if rec.mla_frame is not None:  # the MLA's frame against the world's (docs/conventions.md)
        frame["mla_rotation_deg"] = rec.mla_frame.rotation_deg
        frame["mla_offset_mm"] = list(rec.mla_frame.offset_mm)

    def fill(f) -> None:
        f.create_dataset("volume", data=rec.volume, compression="gzip", compression_opts=4)
        f.attrs.update(
            {
                **frame,
                "layout": "volume[iz, iy, ix]: object space (x, y lateral, z depth from the focal plane, "
                "positive away from the camera); voxel centres at origin + i * spacing",
                "origin_mm": list(rec.origin_mm),
                "spacing_mm": list(rec.spacing_mm),
                "seconds": rec.seconds,
                **meta,
            }
        )

    write_bytes(path, hdf5_bytes(fill))
