"""A fixed plane-sweep front end for the Microlens Depth Network (beyond the paper).

The paper's network must discover micro-image parallax by itself from the 21 stacked channels.
The geometry of that parallax is known exactly, though: a point at virtual depth ``v`` seen by
the centre lens at ``x`` appears in member ``i`` at ``x - o_i f(v)``, where ``o_i`` is the
member's micro-image offset in pixels and ``f(v) = (D + v B) / (v (D + B))``
(:meth:`plenodepth.optics.Camera.disparity_px`). This module warps every member onto the centre
crop for ``K`` hypotheses of ``f`` and returns, per hypothesis and pixel, the mean absolute
colour difference to the centre over the members whose warped sample lies on their micro-image:
a ``(K, S, S)`` cost volume, the input a stereo network would get (as in plane-sweep stereo
networks). It has no weights; the network still decides, so occlusions, blur and weak texture
remain learned.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
import torch.nn.functional as F
from numpy.typing import NDArray
from torch import nn

from ..grid import MicrolensGrid, stack_offsets
from ..optics import Camera

#: Depth span the hypotheses cover (a margin around the 0.3-2 m working range).
SWEEP_RANGE_M = (0.25, 2.5)
#: Cost where no member sees the warped point (a typical mismatch in unit-range colours).
NO_MATCH_COST = 0.25


def sweep_geometry(
    grid: MicrolensGrid, camera: Camera, rings: int, hypotheses: int
) -> tuple[tuple[tuple[float, float], ...], tuple[float, ...]]:
    """Member offsets ``(M - 1)`` x 2 px (stack order, centre excluded) and ``K`` disparity
    factors spaced evenly in ``f`` (even in disparity, so even in matching precision)."""
    offsets = member_offsets_px(grid, rings)
    z_lo, z_hi = SWEEP_RANGE_M
    v = camera.virtual_depth(np.array([z_lo, z_hi]))
    f = camera.disparity_px(v, 1.0)
    factors = np.linspace(float(f.min()), float(f.max()), hypotheses)
    return (
        tuple((float(a), float(b)) for a, b in offsets),
        tuple(float(x) for x in factors),
    )


class SweepFrontEnd(nn.Module):
    """``(N, 3 M, S, S)`` flower stacks -> ``(N, K, S, S)`` photometric cost volume."""

    def __init__(self, offsets_px: Sequence[Sequence[float]], factors: Sequence[float], size: int):
        super().__init__()
        off = torch.as_tensor(np.asarray(offsets_px, dtype=np.float32))  # (M-1, 2)
        fac = torch.as_tensor(np.asarray(factors, dtype=np.float32))  # (K,)
        r = (size - 1) / 2.0
        ax = torch.arange(size, dtype=torch.float32) - r
        yy, xx = torch.meshgrid(ax, ax, indexing="ij")
        # Sampling positions of member i for hypothesis k: x - o_i f_k, in grid_sample units
        # (align_corners=True: -1 and +1 are the first and last pixel centres).
        sx = xx[None, None] - off[:, 0, None, None, None] * fac[None, :, None, None]
        sy = yy[None, None] - off[:, 1, None, None, None] * fac[None, :, None, None]
        grid = torch.stack([sx / r, sy / r], dim=-1)  # (M-1, K, S, S, 2)
        m, k = grid.shape[:2]
        self.register_buffer("grid", grid.reshape(m, k * size, size, 2), persistent=False)
        self.k, self.size = k, size

    @torch.no_grad()
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        n, c, s, _ = x.shape
        members = c // 3
        centre = x[:, :3]
        # Guided demosaicing leaves exact zeros off the micro-image: those pixels hold no data.
        centre_on = (centre.amax(dim=1, keepdim=True) > 0).float()
        cost = x.new_zeros(n, self.k, s, s)
        count = x.new_zeros(n, self.k, s, s)
        for i in range(1, members):
            member = x[:, 3 * i : 3 * i + 3]
            # The member's data mask rides along as a 4th channel: a warped sample counts only
            # if all its bilinear taps lie on data (not the padding or the gaps between images).
            data = (member.amax(dim=1, keepdim=True) > 0).to(x.dtype)
            g = self.grid[i - 1].unsqueeze(0).expand(n, -1, -1, -1)
            warped = F.grid_sample(torch.cat([member, data], dim=1), g, mode="bilinear",
                                   padding_mode="zeros", align_corners=True)  # fmt: skip
            warped = warped.view(n, 4, self.k, s, s)
            on = (warped[:, 3] > 0.999).to(x.dtype) * centre_on
            diff = (warped[:, :3] - centre[:, :, None]).abs().mean(dim=1)
            cost += diff * on
            count += on
        return torch.where(count > 0, cost / count.clamp_min(1.0), NO_MATCH_COST)


def member_offsets_px(grid: MicrolensGrid, rings: int) -> NDArray[np.float64]:
    """Micro-image offsets ``(M - 1, 2)`` px of the stack members around the centre lens."""
    return stack_offsets(rings)[1:] @ grid.basis


def member_offsets_match(
    grid: MicrolensGrid, rings: int, offsets_px: Sequence[Sequence[float]], tol_px: float = 0.2
) -> bool:
    """Whether ``grid``'s member offsets equal those a sweep model was built for."""
    ours = member_offsets_px(grid, rings)
    theirs = np.asarray(offsets_px, dtype=np.float64)
    return ours.shape == theirs.shape and bool(np.all(np.abs(ours - theirs) <= tol_px))
