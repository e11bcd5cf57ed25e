"""Neighbour consensus: pool each lens's depth with the lenses around it that see the same surface.

The network reads every flower stack on its own, so the depths of neighbouring lenses carry
partly independent errors, while the surface they see is locally smooth: a lens two pitches
away on the same surface is a second measurement of nearly the same depth. Each lens's depth
therefore becomes the inverse-variance weighted mean of the **inverse depths** of the lenses
within ``radius`` lattice steps (itself included) that **agree** with it, i.e. whose relative
difference is within ``agreement`` combined sigmas, ``|1/z_j - 1/z_i| / (1/z_i) <=
agreement * sqrt(s_i^2 + s_j^2)``. The agreement gate keeps lenses on another surface (a jump
at an occlusion edge, many sigmas apart) out of the mean, so edges between lenses stay as they
were. Inverse depth is affine in image position on a plane, so a symmetric neighbourhood on a
slanted plane averages to the centre's own value: no bias on planes.

The per-lens filter (``kept``) and the uncertainty stay those of the lens itself: they describe
how far its own reading can be trusted (an occluded or weakly textured lens), which pooling
does not change. Measured on the r5-like tuning captures (seeds 97000 and 97010, never the
held-out ones), with mirror test-time augmentation: kept-lens MARE 2.97 -> 1.83 % and 3.74 ->
2.87 % (docs/results, sparse). The dense solver reads the lens readings before pooling
(:meth:`plenodepth.pipeline.Shot.readings`): it pools over the image itself, edge-aware, and
pooled evidence measured slightly worse there.

A plain function over arrays: ``(N, K)`` neighbour tables from the lattice, no loop per lens.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from ..grid import MicrolensGrid
from ..optics import Camera
from ..sparse_depth import SparseDepth
from .target import metres_to_camera_target, target_to_metres

#: Floor of a lens's relative uncertainty in the weights (a network can claim 0.1 %).
MIN_SIGMA = 0.005


@dataclass(frozen=True)
class ConsensusConfig:
    """Settings of :func:`neighbour_consensus` (chosen on the tuning captures only)."""

    #: Hexagonal lattice distance of the pooled neighbours: 2 is the lens, its 6 nearest and
    #: the 12 around them (19 lenses, about +-2 pitches).
    radius: int = 2
    #: Agreement gate in combined sigmas. 2 and 3 tie on the tuning captures; 3 leaves less
    #: pull towards a lens's own noise (Gaussian errors of the predicted size: 2 cuts the error
    #: of a plane's lenses to 0.59x, 3 to 0.27x, the ideal 19-lens mean to 0.23x) and still
    #: keeps a jump of a few sigmas between surfaces out of the mean.
    agreement: float = 3.0
    #: Passes: the first gates around the lens's own reading, each later one around the
    #: previous pooled value (less pull towards the lens's own noise).
    iterations: int = 2

    def __post_init__(self) -> None:
        if not (isinstance(self.radius, int) and 1 <= self.radius <= 6):
            raise ValueError(f"consensus radius must be an integer in 1..6, got {self.radius}")
        if not (np.isfinite(self.agreement) and self.agreement > 0):
            raise ValueError(f"consensus agreement must be positive, got {self.agreement}")
        if not (isinstance(self.iterations, int) and self.iterations >= 1):
            raise ValueError(f"consensus iterations must be a positive integer, got "
                             f"{self.iterations}")  # fmt: skip


def hex_disc_offsets(radius: int) -> NDArray[np.int64]:
    """Axial offsets ``(K, 2)`` of the lattice sites at hexagonal distance 1..``radius``."""
    r = np.arange(-radius, radius + 1)
    a, b = (x.ravel() for x in np.meshgrid(r, r, indexing="ij"))
    dist = (np.abs(a) + np.abs(b) + np.abs(a + b)) // 2
    keep = (dist >= 1) & (dist <= radius)
    return np.stack([a[keep], b[keep]], axis=1).astype(np.int64)


def neighbour_consensus(
    sparse: SparseDepth,
    grid: MicrolensGrid,
    config: ConsensusConfig | None = None,
    camera: Camera | None = None,
) -> SparseDepth:
    """``sparse`` with each depth pooled over its agreeing neighbours (see the module notes).

    Needs a per-lens ``uncertainty``; a sparse depth without one (the geometric matcher) is
    returned as it is. Lenses without a depth stay NaN and lend nothing to their neighbours.
    The readings of a camera-independent network (``info["target"] == "apparent"``) are pooled
    in its own quantity, the apparent virtual depth ``q``, with its own uncertainty, which needs
    the capture's ``camera``. In metres they would mix surfaces that the network tells apart: on
    a camera with a short working range (r12-a: 0.353-0.376 m), ``v`` 2.1 and 4 are 7 % apart
    in metres, while the network's 2 % in ``q`` is 0.16-0.28 % in metres, so the metric gate
    would be far too wide for the metric step and pool both surfaces.
    """
    if sparse.uncertainty is None or len(sparse) == 0:
        return sparse
    cfg = config or ConsensusConfig()
    # The pooled quantity: the network's own (metres, or q for a camera-independent network).
    target = str(sparse.info.get("target", "metric"))
    if target != "metric" and camera is None:
        raise ValueError("pooling a camera-independent network's readings needs the camera")
    value, sigma = metres_to_camera_target(sparse.z_m, sparse.uncertainty, camera, target)
    sigma = np.maximum(sigma, MIN_SIGMA)
    ok = np.isfinite(value) & (value > 0) & np.isfinite(sigma)
    # Row of each lens of the grid in this sparse depth (-1: not in it).
    row_of = np.full(grid.n_lenses, -1, dtype=np.intp)
    lens = np.asarray(sparse.lens_index, dtype=np.intp)
    row_of[lens] = np.arange(len(lens))
    sites = grid.axial[lens][:, None, :] + hex_disc_offsets(cfg.radius)[None]
    neighbour = grid.index_of(sites)
    rows = np.where(neighbour >= 0, row_of[np.maximum(neighbour, 0)], -1)
    rows = np.concatenate([np.arange(len(value))[:, None], rows], axis=1)  # the lens first
    present = rows >= 0
    r = np.maximum(rows, 0)
    present &= ok[r]
    inv = np.where(present, 1.0 / np.where(ok[r], value[r], 1.0), 0.0)
    s = np.where(present, sigma[r], 1.0)
    centre = inv[:, 0]
    gate = cfg.agreement * np.sqrt(s * s + sigma[:, None] ** 2)
    for _ in range(cfg.iterations):
        with np.errstate(divide="ignore", invalid="ignore"):
            rel = np.abs(inv - centre[:, None]) / centre[:, None]
        weight = np.where(present & (rel <= gate), 1.0 / (s * s), 0.0)
        total = weight.sum(axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):
            pooled = (weight * inv).sum(axis=1) / total
        centre = np.where(total > 0, pooled, centre)
    # ``centre`` is each lens's own inverse reading, replaced by the pooled one in every pass
    # that had agreeing lenses; lenses without a reading keep theirs (NaN).
    with np.errstate(divide="ignore"):
        pooled_value = np.where(ok & (centre > 0), 1.0 / centre, value)
    back, _ = target_to_metres(pooled_value, None, camera, target)
    z_new = np.where(ok & np.isfinite(back), back, sparse.z_m).astype(np.float32)
    info = dict(sparse.info)
    info["consensus"] = {"radius": cfg.radius, "agreement": cfg.agreement,
                         "iterations": cfg.iterations}
    return replace(sparse, z_m=z_new, info=info)
