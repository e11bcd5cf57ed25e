"""The exact lattice mirror of flower stacks, as training augmentation and at test time.

On an axis-aligned hexagonal lattice, flipping every member crop of a flower stack along one
image axis and re-ordering the members (:meth:`plenodepth.grid.MicrolensGrid.stack_mirror`)
gives exactly the stack the same camera would record of the mirrored scene, with every lens
type in place. A mirrored scene has the same depth, so the mirror is

* a free, exact augmentation in training (:mod:`plenodepth.sparse.train`), and
* a second, independent look at each lens at test time: the network's errors on a stack and on
  its mirror are only partly correlated, so their geometric mean is more accurate than either,
  and their disagreement is evidence of error the network's own uncertainty may miss
  (measured on the r5-like tuning captures, never on held-out seeds: docs/results, sparse).

It costs a second forward pass per stack, so it is opt-in (``plenodepth predict
--mirror-tta``).
"""

from __future__ import annotations

import warnings
from typing import TYPE_CHECKING

import numpy as np
import torch
from numpy.typing import NDArray

if TYPE_CHECKING:
    from ..grid import MicrolensGrid

#: ``(axis, source)`` of :meth:`plenodepth.grid.MicrolensGrid.stack_mirror`.
Mirror = tuple[int, NDArray[np.intp]]


def mirror_stacks(x: torch.Tensor, mirror: Mirror) -> torch.Tensor:
    """``(N, 3 K, S, S)`` stacks (or ``(N, K', S, S)`` single-channel maps when K' == K) under
    the lattice mirror: member ``source[j]`` becomes member ``j``, every crop flipped along
    ``axis`` (0: rows, y -> -y; 1: columns, x -> -x)."""
    axis, source = mirror
    n, c, s, s2 = x.shape
    k = len(source)
    if c % k:
        raise ValueError(f"{c} channels do not split into {k} stack members")
    dim = -2 if axis == 0 else -1
    index = torch.as_tensor(np.asarray(source), dtype=torch.int64, device=x.device)
    members = x.reshape(n, k, c // k, s, s2).index_select(1, index)
    return members.flip(dim).reshape(n, c, s, s2)


def combine_mirrored(
    value: torch.Tensor,
    uncertainty: torch.Tensor | None,
    value_mirrored: torch.Tensor,
    uncertainty_mirrored: torch.Tensor | None,
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """One prediction from a stack's and its mirror's (positive values, relative uncertainty).

    The value is the geometric mean (the networks predict in log space). The relative
    uncertainty adds in quadrature the mean of the two predicted variances and each look's
    deviation from the mean, ``|ln a - ln b| / 2``: two looks that disagree by 10 % cannot both
    be within 2 % of the truth, whatever each one claims.
    """
    la, lb = torch.log(value), torch.log(value_mirrored)
    out = torch.exp(0.5 * (la + lb))
    if uncertainty is None or uncertainty_mirrored is None:
        return out, None
    spread = 0.5 * (la - lb)
    var = 0.5 * (uncertainty.square() + uncertainty_mirrored.square()) + spread.square()
    return out, var.sqrt()


def mirror_for_tta(grid: MicrolensGrid, rings: int) -> Mirror | None:
    """The lattice's stack mirror for test-time augmentation, or None (with a warning) for a
    rotated lattice, which has no pixel-exact mirror: the prediction then runs without it."""
    mirror = grid.stack_mirror(rings)
    if mirror is None:
        warnings.warn(
            f"mirror test-time augmentation needs an axis-aligned microlens lattice; this one is "
            f"rotated by {np.degrees(grid.rotation_rad):.2f} degrees, so each lens is predicted "
            "once",
            stacklevel=2,
        )
    return mirror
