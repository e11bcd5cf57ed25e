"""Training losses of the Microlens Depth Network, all over valid ground-truth pixels only."""

from __future__ import annotations

from typing import Literal

import torch
import torch.nn.functional as F

from .model import LOG_SCALE_MAX, LOG_SCALE_MIN

LossName = Literal["masked-mse", "weighted-mask", "huber", "laplace-nll"]

#: Losses that need the uncertainty channel of the network.
UNCERTAINTY_LOSSES = ("laplace-nll",)


def centre_weights(size: int, sigma_px: float = 4.0, floor: float = 0.1) -> torch.Tensor:
    """``(1, 1, S, S)`` weights peaking at the centre pixel (the paper's "weighted mask").

    The sparse depth is read at the centre, so errors there matter most; the floor keeps the
    whole crop supervised so the decoder still learns the micro-image's depth layout.
    """
    r = torch.arange(size, dtype=torch.float32) - (size - 1) / 2
    d2 = r[:, None] ** 2 + r[None, :] ** 2
    w = floor + (1 - floor) * torch.exp(-d2 / (2 * sigma_px**2))
    return w[None, None]


def masked_loss(
    pred: torch.Tensor,
    target: torch.Tensor,
    mask: torch.Tensor,
    kind: LossName = "masked-mse",
    huber_delta: float = 0.05,
) -> torch.Tensor:
    """Mean loss over pixels with ``mask`` true: ``sum(M w l(p - y)) / sum(M w)``.

    ``masked-mse`` is the paper's equation; ``weighted-mask`` multiplies the mask by
    :func:`centre_weights`; ``huber`` uses a Huber penalty with ``huber_delta`` (in the units
    of ``pred``). Pixels outside the mask contribute nothing, not even through NaN targets.
    """
    m = mask.to(pred.dtype)
    if kind == "weighted-mask":
        m = m * centre_weights(pred.shape[-1]).to(pred.device, pred.dtype)
    diff = _masked_diff(pred, target, mask)
    if kind == "huber":
        per_px = F.huber_loss(diff, torch.zeros_like(diff), reduction="none", delta=huber_delta)
    elif kind in ("masked-mse", "weighted-mask"):
        per_px = diff * diff
    else:
        raise ValueError(f"unknown loss {kind!r}")
    return _weighted_mean(per_px, m)


def _masked_diff(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """``pred - target`` where ``mask``, else 0 (so NaN targets there never reach a gradient)."""
    return torch.where(mask, pred - target, torch.zeros_like(pred))


def _weighted_mean(per_px: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    return (per_px * weight).sum() / weight.sum().clamp_min(1e-12)


def laplace_nll(
    pred: torch.Tensor,
    log_scale: torch.Tensor,
    target: torch.Tensor,
    mask: torch.Tensor,
    log_scale_range: tuple[float, float] = (LOG_SCALE_MIN, LOG_SCALE_MAX),
) -> torch.Tensor:
    """Laplace negative log-likelihood ``|p - y| / b + log b`` (constant dropped), ``b =
    exp(log_scale)``, averaged over ``mask``.

    Its minimiser in ``p`` is the median (an L1 fit, robust to the few wrong targets at
    occlusion edges) and in ``b`` the expected absolute error, so ``b`` is a calibrated
    per-pixel confidence. ``log_scale`` is clamped so a pixel cannot buy an unbounded reward.
    """
    s = log_scale.clamp(*log_scale_range)
    per_px = _masked_diff(pred, target, mask).abs() * torch.exp(-s) + s
    return _weighted_mean(per_px, mask.to(pred.dtype))
