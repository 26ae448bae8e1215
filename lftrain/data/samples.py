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

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.utils.data

from lfsim.camera.config import Config
from lfsim.camera.grids import VoxelGrid
from lfsim.camera.optics import Camera
from lfsim.data.noise import gaussian_noise, rng_for, sample_mu
from lftrain.data.decode import DecoderSettings, SubimageGrid, decoder_for, volume_crop
from lftrain.data.targets import TargetSettings

__all__ = ["SplitInfo", "Provenance", "SampleSource", "augment", "noisy_image"]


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
) -> tuple[np.ndarray, float]:
    """The training augmentation: a noise level mu drawn log-uniform in ``noise_mu``
    (:func:`lfsim.data.noise.sample_mu`), then the paper's Gaussian noise N(mu, mu^2)
    (:func:`lfsim.data.noise.gaussian_noise`) on the pixels the decoder reads (``footprint``:
    (rows, cols) index arrays), from ``rng``. Returns (a noisy copy of ``raw``, mu)."""
    mu = sample_mu(rng, *noise_mu)
    rows, cols = footprint
    raw = raw.copy()
    raw[rows, cols] = gaussian_noise(raw[rows, cols], mu, rng)
    return raw, mu


def noisy_image(raw: np.ndarray, mu: float, seed: int, sample_id: int) -> np.ndarray:
    """The evaluation's noisy image of sample ``sample_id`` at level ``mu``: Gaussian noise
    (:func:`lfsim.data.noise.gaussian_noise`) from the stream ``(seed, (id, round(mu * 1e6)))``
    of the one seeding rule (:func:`lfsim.data.noise.rng_for`)."""
    return gaussian_noise(raw, mu, rng_for(seed, sample_id, int(round(mu * 1e6))))


class SampleSource(torch.utils.data.Dataset):
    """What both sources share: the camera (``config``, ``camera``), the sub-image ``grid``, the
    lens ``crop`` of the volume, the voxel grid ``voxels``, the decoder (``decoder_settings``,
    :meth:`decoder`, ``views_shape``, ``uv``), the target model ``target_settings``, the
    augmentation range ``noise_mu`` and the ``epoch`` (:meth:`set_epoch`)."""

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

    def augmented(self, raw: np.ndarray, decoder, rng: np.random.Generator) -> tuple[np.ndarray, float]:
        """``raw`` with this source's augmentation noise (:func:`augment`), or as it is (mu 0)
        when ``noise_mu`` is None."""
        if self.noise_mu is None:
            return raw, 0.0
        return augment(raw, decoder.footprint, self.noise_mu, rng)

    def item(self, raw: np.ndarray, table: np.ndarray, decoder, **meta: Any) -> dict[str, Any]:
        """One item of ``raw`` (rows, cols) and its particle ``table`` (P, 5): ``views``
        (V, ny, nx) and ``target`` (nz, ny, nx) float32 tensors, the metadata ``meta`` and the
        target's ``target_scale``."""
        target = self.target_settings.voxelize(table, self.voxels)
        return {
            "views": torch.from_numpy(decoder(raw)),
            "target": torch.from_numpy(target.volume),
            **meta,
            "target_scale": target.scale,
        }

    def provenance(self) -> Provenance:
        """Where the samples come from (each source says its split and data)."""
        raise NotImplementedError
