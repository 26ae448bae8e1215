"""Reconstructing a particle volume from a raw light-field image with a trained LF-DNN.

raw (rows, cols) -> decode (the run's camera and decoder settings, or a calibration) -> views
(V, ny, nx) -> LF-DNN -> volume [iz, iy, ix] on the config's voxel grid (lftrain.targets:
object-space axes, voxel centres at -size/2 + (i + 1/2) h), written to HDF5 (and VTK .vti).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from lftrain.fit import load_checkpoint, model_from_checkpoint


@dataclass
class Reconstruction:
    volume: np.ndarray  # (nz, ny, nx) float32, the network's output (target units: max ~1)
    origin_mm: tuple[float, float, float]  # centre of voxel (0, 0, 0), (x, y, z)
    spacing_mm: tuple[float, float, float]
    seconds: float  # decode + network


def decoder_settings(ck: dict) -> dict:
    return dict(
        ck.get("data", {}).get(
            "decoder", {"views": "all", "orientation": "object", "interpolation": "bilinear"}
        )
    )


class LFDNNReconstructor:
    """A checkpoint's decoder and network, set up once and applied to many raw images."""

    def __init__(self, ck: dict, calibration=None, device: str | None = None, amp: str = "off"):
        from lfsim.optics import Camera, voxel_grid
        from lftrain.decode import SubimageGrid, decoder_for, volume_crop
        from lftrain.shards import config_from_toml

        self.cfg = cfg = config_from_toml(ck["camera_toml"], "checkpoint:camera_toml")
        cam = Camera.from_config(cfg)
        grid = calibration or SubimageGrid.from_camera(cam)
        self.sensor = (grid.pixels[1], grid.pixels[0])
        d = decoder_settings(ck)
        self.decoder = decoder_for(
            grid, volume_crop(cfg, grid.lenses), d["views"], d["orientation"], d["interpolation"]
        )
        self.device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
        self.model = model_from_checkpoint(ck, self.device)
        self.amp = amp
        h = cfg.volume.voxel_um * 1e-3
        sx, sy, sz = cfg.volume.size_mm
        nx, ny, nz = voxel_grid(cfg)
        self.shape = (nz, ny, nx)
        self.origin = (-sx / 2 + h / 2, -sy / 2 + h / 2, -sz / 2 + h / 2)
        self.spacing = (h, h, h)

    def __call__(self, raw: np.ndarray) -> Reconstruction:
        if raw.shape != self.sensor:
            raise ValueError(
                f"the raw image is {raw.shape[0]} x {raw.shape[1]}, "
                f"the run's camera {self.sensor[0]} x {self.sensor[1]}"
            )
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
    """Reconstruct one raw image with the checkpoint ``ck`` (:func:`lftrain.fit.load_checkpoint`)."""
    return LFDNNReconstructor(ck, calibration, device, amp)(raw)


def write_volume(path: str | Path, rec: Reconstruction, meta: dict) -> None:
    import h5py

    from lfsim.io import atomic_output

    with atomic_output(path) as tmp, h5py.File(tmp, "w") as f:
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


def load_run_checkpoint(run: str | Path, which: str = "best") -> dict:
    run = Path(run)
    path = run / f"{which}.pt" if run.is_dir() else run
    return load_checkpoint(path)
