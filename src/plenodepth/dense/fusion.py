"""Sparse evidence for the dense stage: per-point calibrated uncertainties, and their fusion.

Every sparse method reports something about its own reliability, in its own units: the network a
Laplace-derived relative uncertainty (:attr:`SparseDepth.uncertainty`), the geometric matcher a
score in [0, 1] (:attr:`SparseDepth.score`). The dense solver needs one common currency, the
**expected absolute relative depth error** ``sigma`` of each point, so that it can weight a point
by ``1 / sigma**2`` and fuse two estimates of one lens.

Calibration
-----------
The tables below map each method's own number to ``sigma`` by linear interpolation (constant
beyond the ends). They were measured by ``python benchmarks/calibrate_dense.py --stage sparse``
on 17 simulated r5-like 768 x 768 captures that no evaluation uses (random scenes, seeds
92000-92011, and ``simulate --rgbd`` Motorcycle placements, seeds 94000-94004; 8 rays per pixel,
shipped weights): every lens with a finite depth was binned by deciles (network, all lenses) or
octiles (geometric, kept lenses) of its number, and each bin's mean absolute relative error
against the exact ``depth_gt`` is the table entry at the bin's median.

* Network: errors are heavy-tailed, so the mean lies above the predicted scale at the confident
  end (0.053 at a predicted 0.018) and close to it elsewhere; lenses the filter drops (predicted
  > 0.1) still carry their 0.17-0.45 expected error and enter the solver with that weight. One
  failure the predicted uncertainty misses: kept lenses on the background side within 8 px of a
  nearer surface are off by a median -22 % (they see the near surface's edge in their
  micro-images; predicted 0.05), which :func:`plenodepth.dense.solver.near_side_of_jump`
  handles.
* Geometric: its score ranks errors (mean 0.20 at the lowest octile, 0.04 at the highest), but
  on textureless surfaces it can be confidently wrong (a whole face off by 35 % in one of the
  calibration captures). Fusion therefore trusts a geometric point only where it agrees with
  the network at the same lens (see :func:`fuse`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from ..sparse_depth import SparseDepth

#: Network: predicted relative uncertainty -> expected absolute relative error.
NETWORK_PREDICTED = (0.018, 0.026, 0.034, 0.041, 0.050, 0.068, 0.103, 0.154, 0.258, 0.462)
NETWORK_ERROR = (0.053, 0.052, 0.053, 0.060, 0.076, 0.109, 0.171, 0.220, 0.329, 0.449)
#: Geometric: matching score -> expected absolute relative error (kept lenses).
GEOMETRIC_SCORE = (0.122, 0.194, 0.252, 0.306, 0.360, 0.417, 0.493, 0.602)
GEOMETRIC_ERROR = (0.195, 0.196, 0.150, 0.115, 0.097, 0.083, 0.072, 0.037)
#: A method without any per-point reliability (e.g. a network without the uncertainty head).
DEFAULT_SIGMA = 0.10
#: Points closer than this (relative, in multiples of the combined sigma) count as agreeing.
AGREE_SIGMAS = 2.0


@dataclass(frozen=True, eq=False)
class Evidence:
    """Sparse points for the solver: ``xy`` (N, 2) natural-frame pixels, ``z_m`` (N,) metres,
    ``sigma`` (N,) expected absolute relative error, ``lens_index`` (N,) and ``source`` (N,)
    ``uint8``: 1 network, 2 geometric, 3 both fused."""

    xy: NDArray[np.float64]
    z_m: NDArray[np.float64]
    sigma: NDArray[np.float64]
    lens_index: NDArray[np.intp]
    source: NDArray[np.uint8]

    def __len__(self) -> int:
        return len(self.z_m)

    def info(self) -> dict[str, float | int]:
        return {
            "points": len(self),
            "fused": int(np.count_nonzero(self.source == 3)),
            "median_sigma": float(np.median(self.sigma)) if len(self) else float("nan"),
        }


def calibrated_sigma(sparse: SparseDepth) -> NDArray[np.float64]:
    """Expected absolute relative error of every point of ``sparse`` (see the tables)."""
    n = len(sparse)
    if sparse.uncertainty is not None:
        u = np.asarray(sparse.uncertainty, np.float64)
        return np.interp(np.nan_to_num(u, nan=1.0), NETWORK_PREDICTED, NETWORK_ERROR)
    if sparse.method == "geometric" and sparse.score is not None:
        s = np.asarray(sparse.score, np.float64)
        return np.interp(np.nan_to_num(s, nan=0.0), GEOMETRIC_SCORE, GEOMETRIC_ERROR)
    return np.full(n, DEFAULT_SIGMA)


def evidence(sparse: SparseDepth, *, kept_only: bool | None = None) -> Evidence:
    """One method's points with calibrated sigmas.

    ``kept_only`` (default: True unless the method predicts its own uncertainty) drops what the
    method's filter rejected; with a predicted uncertainty the solver takes every lens and lets
    its weight decide.
    """
    if kept_only is None:
        kept_only = sparse.uncertainty is None
    z = np.asarray(sparse.z_m, np.float64)
    ok = np.isfinite(z) & (z > 0)
    if kept_only:
        ok &= np.asarray(sparse.kept, bool)
    sigma = calibrated_sigma(sparse)
    code = 2 if sparse.method == "geometric" else 1
    return Evidence(
        xy=np.asarray(sparse.xy, np.float64)[ok], z_m=z[ok], sigma=sigma[ok],
        lens_index=np.asarray(sparse.lens_index, np.intp)[ok],
        source=np.full(int(ok.sum()), code, np.uint8),
    )  # fmt: skip


def fuse(primary: Evidence, secondary: Evidence, agree: float = AGREE_SIGMAS) -> Evidence:
    """Combine two methods' points lens by lens, in inverse depth.

    Where both measured a lens and agree (``|du| / u <= agree * hypot(sigma_1, sigma_2)``) the
    inverse depths are averaged with weights ``1 / sigma**2`` and ``sigma`` becomes
    ``1 / sqrt(sum of weights)``. Where they disagree the primary value stays and its sigma is
    raised to at least the disagreement (one of the two is at least that wrong). Lenses only the
    secondary measured are added with their own sigma. Vectorised over lenses.
    """
    if len(secondary) == 0:
        return primary
    n_lens = int(max(primary.lens_index.max(initial=-1), secondary.lens_index.max()) + 1)
    u2 = np.full(n_lens, np.nan)
    s2 = np.full(n_lens, np.nan)
    u2[secondary.lens_index] = 1.0 / secondary.z_m
    s2[secondary.lens_index] = secondary.sigma
    u1 = 1.0 / primary.z_m
    s1 = primary.sigma
    uo, so = u2[primary.lens_index], s2[primary.lens_index]
    has = np.isfinite(uo)
    rel = np.abs(u1 - np.where(has, uo, u1)) / u1
    both = has & (rel <= agree * np.hypot(s1, np.where(has, so, 0.0)))
    w1 = 1.0 / s1**2
    w2 = np.where(both, 1.0 / np.where(has, so, 1.0) ** 2, 0.0)
    u = (w1 * u1 + w2 * np.where(both, uo, 0.0)) / (w1 + w2)
    sigma = np.where(has & ~both, np.maximum(s1, rel), 1.0 / np.sqrt(w1 + w2))
    source = np.where(both, 3, primary.source).astype(np.uint8)
    only = np.ones(n_lens, bool)
    only[primary.lens_index] = False
    extra = only[secondary.lens_index]
    return Evidence(
        xy=np.concatenate([primary.xy, secondary.xy[extra]]),
        z_m=np.concatenate([1.0 / u, secondary.z_m[extra]]),
        sigma=np.concatenate([sigma, secondary.sigma[extra]]),
        lens_index=np.concatenate([primary.lens_index, secondary.lens_index[extra]]),
        source=np.concatenate([source, secondary.source[extra]]),
    )
