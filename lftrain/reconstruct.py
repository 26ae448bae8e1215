"""Reconstructing a particle volume from a raw light-field image with a trained LF-DNN.

raw (rows, cols) -> decode (the run record's camera and decoder settings,
:class:`lftrain.run.RunRecord`; the grid from the optics or a calibration) -> views
(V, ny, nx) -> LF-DNN -> volume [iz, iy, ix] on the config's voxel grid (lftrain.targets:
object-space axes, voxel centres at -size/2 + (i + 1/2) h), written to HDF5 (and VTK .vti).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from lftrain.checkpoint import load_run_checkpoint, model_from_checkpoint
from lftrain.run import RECORD_KEY

__all__ = ["Reconstruction", "LFDNNReconstructor", "reconstruct", "write_volume", "load_run_checkpoint"]


@dataclass
class Reconstruction:
    volume: np.ndarray  # (nz, ny, nx) float32, the network's output (target units: max ~1)
    origin_mm: tuple[float, float, float]  # centre of voxel (0, 0, 0), (x, y, z)
    spacing_mm: tuple[float, float, float]
    seconds: float  # decode + network


class LFDNNReconstructor:
    """A checkpoint's decoder and network, set up once and applied to many raw images.

    Everything comes from the checkpoint's run record (``ck["run"]``): the camera, the decoder
    settings (views, orientation, interpolation); a ``calibration`` replaces only the grid."""

    def __init__(self, ck: dict, calibration=None, device: str | None = None, amp: str = "off"):
        from lfsim.grids import VoxelGrid, sensor_shape
        from lfsim.optics import Camera
        from lftrain.decode import SubimageGrid, decoder_for, volume_crop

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
        vox = VoxelGrid.from_config(cfg)
        self.shape = vox.shape
        self.origin = vox.origin
        self.spacing = (vox.voxel,) * 3

    def __call__(self, raw: np.ndarray) -> Reconstruction:
        if raw.shape != self.sensor:
            raise ValueError(
                f"the raw image is {raw.shape[0]} x {raw.shape[1]}, "
                f"the run's camera {self.sensor[0]} x {self.sensor[1]}"
            )
        if not np.all(np.isfinite(raw)):
            n = int((~np.isfinite(raw)).sum())
            raise ValueError(f"the raw image has {n} NaN or infinite pixels (a damaged image)")
        dev = self.device
        t0 = time.perf_counter()
        views = self.decoder(
            np.clip(raw.astype(np.float32) / max(float(raw.max()), 1e-30), 0.0, 1.0)
        )
        x = torch.from_numpy(views)[None].to(dev)
        with (
            torch.no_grad(),
            torch.autocast(dev.type, dtype=torch.bfloat16, enabled=self.amp == "bf16"),
        ):
            out = self.model(x)
        vol = out[0].float().cpu().numpy()
        seconds = time.perf_counter() - t0
        if vol.shape != self.shape:
            raise ValueError(f"the network gives {vol.shape}, the voxel grid is {self.shape}")
        return Reconstruction(vol.astype(np.float32), self.origin, self.spacing, seconds)


def reconstruct(
    ck: dict, raw: np.ndarray, calibration=None, device: str | None = None, amp: str = "off"
) -> Reconstruction:
    """Reconstruct one raw image with the checkpoint ``ck`` (:func:`lftrain.checkpoint.load_checkpoint`)."""
    return LFDNNReconstructor(ck, calibration, device, amp)(raw)


def write_volume(path: str | Path, rec: Reconstruction, meta: dict) -> None:
    """Write VOLUME.h5 (dataset ``volume``, attributes ``origin_mm``, ``spacing_mm``, ...). The
    file is built in memory and written atomically (:func:`lfsim.io.write_bytes`): a full disk
    is an :class:`lfsim.errors.EnvironmentFailure` naming ``path``, nothing half-written (h5py
    writing straight to a full disk crashed the process)."""
    from lfsim.io import hdf5_bytes, write_bytes

    def fill(f) -> None:
        f.create_dataset("volume", data=rec.volume, compression="gzip", compression_opts=4)
        f.attrs.update(
            {
                "layout": "volume[iz, iy, ix]: object space (x, y lateral, z depth from the focal plane, "
                "positive away from the camera); voxel centres at origin + i * spacing",
                "origin_mm": list(rec.origin_mm),
                "spacing_mm": list(rec.spacing_mm),
                "seconds": rec.seconds,
                **meta,
            }
        )

    write_bytes(path, hdf5_bytes(fill))
