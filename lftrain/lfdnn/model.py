"""The LF-DNN (paper §3.1, Fig. 4 and 9, Table 1): a residual 2-D CNN from sub-aperture views to
depth slices.

Input (B, V, H, W): the V sub-aperture views as channels, H x W the lens grid cropped to the
volume. Output (B, K, f H, f W): K depth slices of the voxel grid as channels, f the up-sampling
factor from the lens grid to the voxel grid (1 at paper scale: one 0.1 mm voxel per lens).

    stem:     conv 3x3 V -> C, Swish
    encoder:  n_enc residual blocks (paper Eq. 3: y = Swish(x + conv(Swish(conv(x)))))
    up:       nearest up-sampling by f, conv 3x3 C -> C, Swish   (the "up-sampling layer")
    decoder:  n_dec residual blocks
    head:     conv 3x3 C -> K (no activation: the last layer)

Swish(x) = x sigmoid(beta x) with beta = 1 (paper Eq. 9; torch's SiLU). No pooling, no fully
connected layer: any input size works. The paper preset is C = 256, 3 + 4 blocks (Table 1's
"7 residual layers" of "256" kernels).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
from torch import nn

Preset = Literal["paper", "small", "tiny"]


#: the model presets (:meth:`ModelSpec.preset`)
Preset = Literal["paper", "small", "tiny"]


@dataclass(frozen=True)
class ModelSpec:
    """Width and depth of an LF-DNN (the views and slices come from the camera)."""

    width: int = 256
    enc_blocks: int = 3
    dec_blocks: int = 4

    @classmethod
    def preset(cls, name: Preset) -> ModelSpec:
        presets = {
            "paper": cls(256, 3, 4),
            "small": cls(64, 2, 2),
            "tiny": cls(16, 1, 1),
        }
        if name not in presets:
            raise ValueError(f"model preset must be one of {', '.join(presets)} (got {name!r})")
        return presets[name]


def conv3x3(c_in: int, c_out: int) -> nn.Conv2d:
    return nn.Conv2d(c_in, c_out, kernel_size=3, padding=1)


class ResidualBlock(nn.Module):
    """Paper Eq. 3: y = H(x) + x with H two 3x3 convolutions (Swish between, and after the sum)."""

    def __init__(self, width: int):
        super().__init__()
        self.conv1 = conv3x3(width, width)
        self.conv2 = conv3x3(width, width)
        self.act = nn.SiLU()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.act(x + self.conv2(self.act(self.conv1(x))))


class LFDNN(nn.Module):
    """See the module docstring. ``views`` V input channels, ``slices`` K output channels."""

    def __init__(self, views: int, slices: int, spec: ModelSpec = ModelSpec(), upsample: int = 1):
        super().__init__()
        if views < 1 or slices < 1:
            raise ValueError(f"views and slices must be >= 1 (got {views}, {slices})")
        if upsample < 1:
            raise ValueError(f"upsample must be >= 1 (got {upsample})")
        self.views, self.slices, self.spec, self.upsample = views, slices, spec, upsample
        w = spec.width
        self.stem = nn.Sequential(conv3x3(views, w), nn.SiLU())
        self.encoder = nn.Sequential(*[ResidualBlock(w) for _ in range(spec.enc_blocks)])
        up: list[nn.Module] = (
            [nn.Upsample(scale_factor=upsample, mode="nearest")] if upsample > 1 else []
        )
        self.up = nn.Sequential(*up, conv3x3(w, w), nn.SiLU())
        self.decoder = nn.Sequential(*[ResidualBlock(w) for _ in range(spec.dec_blocks)])
        self.head = conv3x3(w, slices)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, V, H, W) -> (B, K, f H, f W)."""
        if x.ndim != 4 or x.shape[1] != self.views:
            raise ValueError(f"expected input (B, {self.views}, H, W), got {tuple(x.shape)}")
        return self.head(self.decoder(self.up(self.encoder(self.stem(x)))))

    def config(self) -> dict:
        """Everything needed to rebuild the network (saved in checkpoints as plain data)."""
        return {
            "views": self.views,
            "slices": self.slices,
            "upsample": self.upsample,
            "width": self.spec.width,
            "enc_blocks": self.spec.enc_blocks,
            "dec_blocks": self.spec.dec_blocks,
        }

    @classmethod
    def from_config(cls, c: dict) -> LFDNN:
        spec = ModelSpec(int(c["width"]), int(c["enc_blocks"]), int(c["dec_blocks"]))
        return cls(int(c["views"]), int(c["slices"]), spec, int(c["upsample"]))


def parameter_count(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def model_size_mb(model: nn.Module) -> float:
    """Bytes of the float32 weights (what a checkpoint of the model alone holds), in MB."""
    return sum(p.numel() * p.element_size() for p in model.parameters()) / 1e6
