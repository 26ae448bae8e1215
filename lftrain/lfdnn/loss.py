"""The hybrid loss (paper Eq. 4-6) and the reconstruction quality Q (Eq. 5).

    MAE_w = (1/N) (sum_{zero voxels} |t - p| + w_n sum_{non-zero voxels} |t - p|)    (Eq. 4)
    Q     = sum t p / sqrt(sum t^2 sum p^2)                                         (Eq. 5)
    loss  = MAE_w + alpha (1 - Q),  alpha = 2                                        (Eq. 6)

Per sample, averaged over the batch. The adaptive weight w_n on non-zero target voxels: the paper
gives 100 at C = 0.1 ppm and 5 at C = 1 ppm. We interpolate log-linearly in C between those two
points (a power law, the natural choice for a quantity that follows the sparsity):

    w_n(C) = 100 (C / 0.1)^(-log10 20)       clipped to C in [0.1, 1] -> w_n in [5, 100]

(w_n(0.5) = 12.3). Numerically safe: all sums in float32 whatever the autocast dtype; Q's
denominator is sqrt((sum t^2 + eps)(sum p^2 + eps)) with eps = 1e-6, so an all-zero prediction or
target gives Q = 0 with a bounded gradient instead of 0/0; an empty target contributes only its
MAE (1 - Q = 1 is constant there).
"""

from __future__ import annotations

import math

import torch

ALPHA = 2.0
Q_EPS = 1e-6
_SLOPE = -math.log10(20.0)  # w(1) / w(0.1) = 5 / 100


def nonzero_weight(concentration_ppm: torch.Tensor | float) -> torch.Tensor:
    """w_n(C) of the module docstring, elementwise."""
    c = torch.as_tensor(concentration_ppm, dtype=torch.float32).clamp(0.1, 1.0)
    return 100.0 * (c / 0.1) ** _SLOPE


def quality(pred: torch.Tensor, target: torch.Tensor, eps: float = Q_EPS) -> torch.Tensor:
    """Q per sample (Eq. 5): (B, ...) -> (B,), in float32."""
    p = pred.float().flatten(1)
    t = target.float().flatten(1)
    num = (p * t).sum(1)
    den = torch.sqrt(((t * t).sum(1) + eps) * ((p * p).sum(1) + eps))
    return num / den


def weighted_mae(
    pred: torch.Tensor, target: torch.Tensor, w_nonzero: torch.Tensor, threshold: float = 0.0
) -> torch.Tensor:
    """MAE_w per sample (Eq. 4): (B, ...) with w_nonzero (B,) -> (B,), in float32.

    ``threshold``: target voxels above it count as "non-zero" (0: the paper's t != 0; a Gaussian
    target, non-zero almost everywhere, needs a threshold such as 0.01 of its peak)."""
    p = pred.float().flatten(1)
    t = target.float().flatten(1)
    err = (t - p).abs()
    heavy = (t != 0) if threshold == 0 else (t > threshold)
    w = torch.where(heavy, w_nonzero.float()[:, None].to(err.device), torch.ones_like(err))
    return (w * err).sum(1) / err.shape[1]


def hybrid_loss(
    pred: torch.Tensor,
    target: torch.Tensor,
    concentration_ppm: torch.Tensor | float,
    alpha: float = ALPHA,
    nonzero_threshold: float = 0.0,
    fixed_weight: float = 0.0,
) -> torch.Tensor:
    """Eq. 6, averaged over the batch. ``concentration_ppm`` per sample (B,) or one number;
    ``nonzero_threshold`` as in :func:`weighted_mae`; ``fixed_weight`` > 0 replaces the adaptive
    w_n(C) by that constant (the loss weight rule of ``train.nonzero_weight``)."""
    c = torch.as_tensor(concentration_ppm, dtype=torch.float32, device=pred.device)
    if c.ndim == 0:
        c = c.expand(pred.shape[0])
    w = nonzero_weight(c) if fixed_weight == 0 else torch.full_like(c, float(fixed_weight))
    loss = weighted_mae(pred, target, w, nonzero_threshold) + alpha * (1.0 - quality(pred, target))
    return loss.mean()
