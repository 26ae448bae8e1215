"""The one base of lftrain's two sources of training samples: pre-rendered shards
(:class:`lftrain.data.dataset.ShardDataset`) and fields rendered on the fly
(:class:`lftrain.data.synthetic.FieldStream`).

Both turn a raw image and its particle table into one item, the same way: raw (rows, cols)
-> the augmentation noise (:func:`augment`, paper §3.3) on the decoder's footprint -> views
(V, ny, nx) by the decoder (:func:`lftrain.data.decode.decoder_for`) -> the voxel target
(nz, ny, nx) of :class:`lftrain.data.targets.TargetSettings`. What differs is where the raw image
comes from and how samples are numbered and split; each source says so in its
:meth:`SampleSource.provenance` (camera, decoder, target, split, data), from which
:meth:`lftrain.lfdnn.run.RunRecord.for_training` makes the run record.

The noise that evaluation adds to a stored image at a fixed level is :func:`noisy_image`:
``lftrain evaluate`` and ``lftrain evaluate --flows`` both use it, so that a sample gets the
same noisy image in both.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.utils.data

from lfsim.camera.config import Config
from lfsim.camera.grids import VoxelGrid
from lfsim.camera.optics import Camera
from lfsim.common.settings import ConfigError
from lfsim.data.noise import (
    DEFAULT_FULL_WELL_E,
    camera_noise,
    gaussian_noise,
    rng_for,
    sample_mu,
)
from lftrain.data.chiefray import to_chief_ray
from lftrain.data.decode import DecoderSettings, SubimageGrid, decoder_for, volume_crop
from lftrain.data.targets import TargetSettings

__all__ = ["SplitInfo", "Provenance", "SampleSource", "augment", "augment_camera", "noisy_image"]


@dataclass(frozen=True)
class SplitInfo:
    """Which split the run used (:func:`lftrain.data.dataset.split_of`): the rule and its seed."""

    rule: str
    seed: int
    fractions: tuple[float, float, float]


@dataclass(frozen=True)
class Provenance:
    """Where a source's samples come from: what a run trained on them records."""

    config: Config  # the camera
    decoder: DecoderSettings
    target: TargetSettings
    split: SplitInfo
    data: str  # the shards' path, or ``analytic:NAME`` for fields rendered on the fly


def augment(
    raw: np.ndarray,
    footprint: tuple[Any, Any],
    noise_mu: tuple[float, float],
    rng: np.random.Generator,
    copy: bool = True,
) -> tuple[np.ndarray, float]:
    """The training augmentation: a noise level mu drawn log-uniform in ``noise_mu``
    (:func:`lfsim.data.noise.sample_mu`), then the paper's Gaussian noise N(mu, mu^2)
    (:func:`lfsim.data.noise.gaussian_noise`) on the pixels the decoder reads (``footprint``:
    (rows, cols) index arrays), from ``rng``. Returns (a noisy copy of ``raw``, mu); with
    ``copy`` False ``raw`` itself is changed (a caller that owns it: a 3001^2 copy is 36 MB)."""
    mu = sample_mu(rng, *noise_mu)
    rows, cols = footprint
    raw = raw.copy() if copy else raw
    raw[rows, cols] = gaussian_noise(raw[rows, cols], mu, rng)
    return raw, mu


#: the physical camera's exposure range of the augmentation (photo-electrons at the brightest
#: pixel, log-uniform): from a dim 200 e- to the full well of lfsim.data.noise's default sensor
CAMERA_PEAK_E_RANGE = (200.0, DEFAULT_FULL_WELL_E)


def augment_camera(
    raw: np.ndarray, footprint: tuple[Any, Any], rng: np.random.Generator, copy: bool = True
) -> tuple[np.ndarray, float]:
    """The physical camera's noise (:func:`lfsim.data.noise.camera_noise`: shot noise, 5 e- read
    noise, 12-bit ADC, full well 20000 e-) at an exposure drawn log-uniform in
    :data:`CAMERA_PEAK_E_RANGE` (photo-electrons at the image's brightest pixel), on the pixels
    the decoder reads, renormalised to the brightest of them. Returns (a noisy copy, peak_e)."""
    lo, hi = CAMERA_PEAK_E_RANGE
    peak_e = float(math.exp(rng.uniform(math.log(lo), math.log(hi))))
    rows, cols = footprint
    raw = raw.copy() if copy else raw
    block = camera_noise(raw[rows, cols], rng, photons_per_unit=peak_e)
    raw[rows, cols] = block / max(float(block.max()), 1e-12)
    return raw, peak_e


def noisy_image(raw: np.ndarray, mu: float, seed: int, sample_id: int) -> np.ndarray:
    """The evaluation's noisy image of sample ``sample_id`` at level ``mu``: Gaussian noise
    (:func:`lfsim.data.noise.gaussian_noise`) from the stream ``(seed, (id, round(mu * 1e6)))``
    of the one seeding rule (:func:`lfsim.data.noise.rng_for`)."""
    return gaussian_noise(raw, mu, rng_for(seed, sample_id, int(round(mu * 1e6))))


class SampleSource(torch.utils.data.Dataset):
    """What both sources share: the camera (``config``, ``camera``), the sub-image ``grid``, the
    lens ``crop`` of the volume, the voxel grid ``voxels``, the decoder (``decoder_settings``,
    :meth:`decoder`, ``views_shape``, ``uv``), the target model ``target_settings``, the
    augmentation range ``noise_mu`` and the ``epoch`` (:meth:`set_epoch`). A source of
    windows (``window`` n > 0 lenses a side) makes its items with :meth:`window_decoder` and
    :meth:`window_item`."""

    #: lenses a side of the windows the items are cut to (0: the whole volume)
    window = 0
    #: voxels of target beyond each window edge voxelised before the crop (> 5 sigma of the
    #: widest Gaussian truth: a particle just outside still gives the window its tail)
    WINDOW_PAD = 6

    def _set_camera(
        self,
        config: Config,
        camera: Camera,
        grid: SubimageGrid | None,
        views: str,
        orientation: str,
        interpolation: str,
        target: TargetSettings,
    ) -> None:
        self.config = config
        self.camera = camera
        self.grid = grid or SubimageGrid.from_camera(camera)
        self.crop = volume_crop(config, self.grid.lenses)
        self.voxels = VoxelGrid.from_config(config)
        self.target_settings = target
        self.decoder_settings = DecoderSettings(views, orientation, interpolation)
        self._decoder_args = (self.grid, self.crop, views, orientation, interpolation)
        self.epoch = 0

    def _check_decoder(self) -> None:
        """Validates the decoder options here, not in a worker; sets ``views_shape``, ``uv``."""
        decoder = self.decoder()
        self.views_shape = decoder.shape
        self.uv = decoder.uv

    def decoder(self):
        """The decoder of this source's settings (built on use: it is not pickled to workers)."""
        return decoder_for(*self._decoder_args)

    def set_epoch(self, epoch: int) -> None:
        """The epoch the next items belong to (it seeds the augmentation noise)."""
        self.epoch = int(epoch)

    #: the share of augmented samples that get the physical camera's noise
    #: (:func:`augment_camera`) instead of the paper's Gaussian noise
    camera_share = 0.0

    def augmented(self, raw: np.ndarray, decoder, rng: np.random.Generator) -> tuple[np.ndarray, float]:
        """``raw`` with this source's augmentation noise (:func:`augment`; with
        ``camera_share`` > 0 that share of samples gets :func:`augment_camera` instead, and
        reports mu 0), or as it is (mu 0) when ``noise_mu`` is None. ``raw`` is changed in
        place: both sources pass an image of their own (a read, or a mirrored copy)."""
        if self.noise_mu is None:
            return raw, 0.0
        if self.camera_share > 0 and rng.random() < self.camera_share:
            return augment_camera(raw, decoder.footprint, rng, copy=False)[0], 0.0
        return augment(raw, decoder.footprint, self.noise_mu, rng, copy=False)

    def item(self, raw: np.ndarray, table: np.ndarray, decoder, **meta: Any) -> dict[str, Any]:
        """One item of ``raw`` (rows, cols) and its particle ``table`` (P, 5): ``views``
        (V, ny, nx) and ``target`` (nz, ny, nx) float32 tensors, the metadata ``meta`` and the
        target's ``target_scale``."""
        if self.target_settings.frame == "chief-ray":
            table = to_chief_ray(table, self.camera.object_distance)
        target = self.target_settings.voxelize(table, self.voxels)
        return {
            "views": torch.from_numpy(decoder(raw)),
            "target": torch.from_numpy(target.volume),
            **meta,
            "target_scale": target.scale,
        }

    def _set_window(self, window: int, orientation: str) -> None:
        """Sets ``window`` (0: none) after checking it; the margin (mm) within which a particle
        can light a window (its chief ray within the largest blur radius plus 2 lenses)."""
        self.window = n = int(window)
        if not n:
            return
        (_, cx), (_, cy) = self.crop
        nx, ny, _ = self.voxels.counts
        name = self.config.name or "the camera config"
        if n < 1 or n % 2 == 0 or n > min(cx, cy):
            raise ConfigError(
                name, "data.window", f"must be an odd number of lenses up to {min(cx, cy)} (got {n})"
            )
        if (nx, ny) != (cx, cy) or orientation != "object":
            raise ConfigError(
                name, "data.window", "windows need one voxel per lens and object-oriented views "
                f"(the volume has {nx} x {ny} voxels over {cx} x {cy} lenses, views {orientation!r})",
            )  # fmt: skip
        cam = self.camera
        half_depth = 0.5 * self.config.volume.size_mm[2]
        blur = max(float(cam.blur_diameter(z)) for z in (-half_depth, half_depth))
        m = abs(cam.magnification)
        self._margin_mm = (0.5 * blur / m) + 2.0 * cam.mla_pitch / m

    def window_decoder(self, j0: int, i0: int):
        """The decoder of the window of ``window`` x ``window`` lenses whose first voxel column
        (x) is ``j0`` and row (y) ``i0``: its views are those of the whole decoder's
        ``[:, i0:i0 + n, j0:j0 + n]`` (tested). Object-oriented views run against the lens
        index when the camera inverts (M < 0), so the lens crop is counted from the far end."""
        n = self.window
        (x0, nx), (y0, ny) = self.crop
        if self.camera.magnification < 0:
            crop = ((x0 + nx - n - j0, n), (y0 + ny - n - i0, n))
        else:
            crop = ((x0 + j0, n), (y0 + i0, n))
        grid, _, views, orientation, interpolation = self._decoder_args
        return decoder_for(grid, crop, views, orientation, interpolation)

    def window_item(
        self, raw: np.ndarray, table: np.ndarray, decoder, j0: int, i0: int, **meta: Any
    ) -> dict[str, Any]:
        """:meth:`item` of the window (j0, i0): views (V, n, n) by ``decoder``
        (:meth:`window_decoder`), target (nz, n, n) the voxels ``[:, i0:i0 + n, j0:j0 + n]`` of
        the whole volume's (voxelised on the window padded by :attr:`WINDOW_PAD`, then cut)."""
        n, pad = self.window, self.WINDOW_PAD
        vox = self.voxels
        if self.target_settings.frame == "chief-ray":
            table = to_chief_ray(table, self.camera.object_distance)
        t = np.array(table, dtype=np.float64, copy=True).reshape(-1, 5)
        t[:, 0] -= vox.centres(0)[j0 + n // 2]
        t[:, 1] -= vox.centres(1)[i0 + n // 2]
        side = (n + 2 * pad) * vox.voxel
        t = t[(np.abs(t[:, 0]) <= side / 2) & (np.abs(t[:, 1]) <= side / 2)]  # the rest is outside
        padded = VoxelGrid((side, side, vox.size[2]), vox.voxel)
        target = self.target_settings.voxelize(t, padded)
        volume = np.ascontiguousarray(target.volume[:, pad : pad + n, pad : pad + n])
        return {
            "views": torch.from_numpy(decoder(raw)),
            "target": torch.from_numpy(volume),
            **meta,
            "target_scale": target.scale,
        }

    def provenance(self) -> Provenance:
        """Where the samples come from (each source says its split and data)."""
        raise NotImplementedError
