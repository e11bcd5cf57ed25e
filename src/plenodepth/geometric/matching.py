r"""Virtual depth per microlens by multi-baseline matching of micro-images (the classical method).

Geometry
--------
A virtual point ``X`` (sensor-frame lateral position, virtual depth ``v``) seen through the
microlens whose micro-image centre is ``c`` lands at offset ``(X - c) k(v)`` from that centre,
``k(v) = (D + v B) / (v (D + B))`` (:meth:`plenodepth.optics.Camera.disparity_px` per pixel of
baseline, ``~ 1/v``). With ``c_j = c_i + b`` the same point sits at ``u_i = (X - c_i) k`` and
``u_j = (X - c_j) k = u_i - b k``:

    a pixel at offset ``u`` from the centre lens's centre matches offset ``u - b k(v)`` in the
    neighbour at baseline vector ``b``.

``k`` is affine in ``1/v`` (``k = D / ((D + B) v) + B / (D + B)``), so hypotheses uniform in
``1/v`` are uniform in disparity at every baseline and the sub-pixel parabola is fitted in ``k``.
Blurred lens types see every pixel slightly off its chief ray (vignetting and ``cos^4``,
:mod:`.defocus`); with ``defocus_correction`` the match uses ``u + d_c(u) = w + d_n(w) + b k``
instead, ``d`` being that apparent shift for the lens type at the hypothesis.

Visibility
----------
Samples count where they lie inside both valid discs, ``|u| < r`` and ``|u - b k| < r``,
``r = R - lens_border - rim_margin`` (``R`` = :attr:`Camera.micro_image_radius_px`), cut where
the neighbouring micro-images' soft rims bring more than ``max_crosstalk`` of the lens's own
light (:func:`.config.valid_radius_px`: designs whose micro-images touch, like r29-like, would
otherwise match the neighbours' light mixed into the rim and read v up to 2.6 % high; 0.9 %
remains). The discs
overlap iff ``|b| k(v) < 2 r``, i.e. about ``v > |b| / (2 r)``: a point is seen by the lenses
within ``~2 r v`` px of it. For the r5-like camera (``r`` = 9.6 px, pitch 23.5 px) ring 1 sees
all hypotheses above v = 1.3, the sqrt(3)-pitch lenses from v ~ 2.2 and the 2-pitch lenses from
v ~ 2.5 (r29-like, ``r`` = 16.1 px of 38.4: 1.2, 2.1, 2.4). Samples whose apparent shift
is large (blurred rims) are down-weighted, ``1 / (1 + (shift / max_rim_shift_px)^2)``; pairs
with less than ``min_overlap_px`` of weight are skipped. These and every other pixel setting
are canonical pixels (:class:`.config.GeometricConfig`), scaled by ``pitch / 23.5``. Neighbour
baselines are the lattice offsets on the grid's own basis, so ``columns`` lattices and rotated
grids need nothing special; the search range follows the camera's scene virtual depths.

Cost
----
Weighted zero-mean normalised cross-correlation over the overlap of the centre micro-image and
each neighbour (luminance of the devignetted image; ZNCC ignores residual gain and the contrast
loss of blurred lens types), cost ``1 - ZNCC``. A variance floor (``noise_floor``) keeps flat
micro-images at cost ~1 rather than matching noise. Pair costs are averaged with weights
``overlap * g(blur_i(v)) * g(blur_j(v))``, ``g(b) = 1 / (1 + (b / sharp_blur_px)^2)``,
``blur`` = :meth:`Camera.blur_radius_px`: the lens types whose focus range holds the hypothesis
dominate, as the multi-focus design intends.

Search and confidence
---------------------
One sweep over ``n_hypotheses`` values of ``k`` (vectorised over lenses and samples; the loops
run over neighbour slots, lens-type pairs and hypotheses) gives per-pair costs. Their weighted
mean over the pairs that see each hypothesis picks the best hypothesis; the final, sub-pixel
estimate comes from a parabola on a local curve (``refine_window`` steps either side) that uses
only the pairs seeing that whole window, with fixed weights: the global mean jumps where a
long-baseline pair starts to see, and a parabola across such a jump is biased.
``curvature``: second difference of the local cost at the minimum per (ring-1
disparity in canonical px)^2; ``uniqueness``: best cost / best local minimum at least
``uniqueness_separation_px`` of ring-1 disparity away (lower is better); ``texture``:
:func:`plenodepth.stacks.texture_score` of the centre micro-image's canonical-pitch crop (the
learned method's score).
``score = (1 - uniqueness) (1 - cost) c / (c + curvature_ref) t / (t + texture_ref)``;
``kept`` applies the thresholds of :class:`GeometricConfig`.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray

from ..grid import MicrolensGrid
from ..optics import Camera
from .config import (
    GeometricConfig,
    VirtualDepthResult,
    hypotheses,
    luminance,
    px_scale,
    v_of_k,
)
from .sweep import PairSweep


def _parabola(
    cm: NDArray[Any], c0: NDArray[Any], cp: NDArray[Any], limit: float = 0.5
) -> tuple[Any, Any]:
    """Vertex offset (in steps, clipped to ``+-limit``; within 0.5 when ``c0`` is the
    minimum) and second difference of three equally spaced samples."""
    curv = cm + cp - 2.0 * c0
    with np.errstate(divide="ignore", invalid="ignore"):
        off = np.where(curv > 0, 0.5 * (cm - cp) / curv, 0.0)
    return np.clip(np.nan_to_num(off), -limit, limit), curv


# ------------------------------------------------------------------------------ main entry
def estimate_virtual_depth(
    image_rgb_float: NDArray[Any],
    grid: MicrolensGrid,
    camera: Camera,
    config: GeometricConfig | None = None,
    lens_index: NDArray[np.intp] | None = None,
) -> VirtualDepthResult:
    """Virtual depth of every lens in ``lens_index`` (default: complete flower stacks of
    ``config.output_size`` / ``config.output_rings``) from a devignetted image.

    ``image_rgb_float`` is ``(H, W, 3)`` RGB or ``(H, W)`` luminance on the grid's pixel grid,
    in any linear scale (ZNCC is gain invariant), e.g. :func:`plenodepth.stacks.demosaic` output.
    """
    from ..stacks import extract_crops, stack_lenses, texture_score
    from ..stacks.crops import crop_footprint, stack_scale

    cfg = config or GeometricConfig()
    times: dict[str, float] = {}
    t0 = time.perf_counter()
    h, w = image_rgb_float.shape[:2]
    if grid.image_size != (w, h):
        raise ValueError(f"image is {w}x{h} but the grid is for {grid.image_size} images")
    lum = luminance(image_rgb_float)
    if lens_index is None:
        lens_index = stack_lenses(grid, cfg.output_rings, cfg.output_size)
    lens_index = np.asarray(lens_index, dtype=np.intp)
    matcher = PairSweep(lum, grid, camera, lens_index, cfg)
    times["prepare_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    k_hyp = hypotheses(camera, cfg)
    with _torch_threads(cfg.num_threads):
        pair_cost, pair_w = matcher.costs(k_hyp)
    times["match_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    costs = _aggregate(pair_cost, pair_w)
    n_l, n_h = costs.shape
    rows = np.arange(n_l)
    c_inf = np.where(np.isfinite(costs), costs, np.inf)
    best = np.argmin(c_inf, axis=1)
    found = np.isfinite(c_inf[rows, best]) & (best > 0) & (best < n_h - 1)
    # Final estimate: a local curve with a fixed sample set per pair; re-centred once where
    # its minimum sits on the window's edge (the global minimum was pulled aside).
    m = cfg.refine_window
    centre = np.clip(best, m, n_h - 1 - m)
    with _torch_threads(cfg.num_threads):
        lc, lw = matcher.window_costs(k_hyp, centre, m, lenses=found)
        l_inf = _combine(lc, lw)
        j = np.argmin(l_inf, axis=1)
        moved = np.clip(centre + np.sign(j - m) * m, m, n_h - 1 - m)
        edge = found & ((j == 0) | (j == 2 * m)) & (moved != centre)
        if edge.any():
            centre = np.where(edge, moved, centre)
            lc2, lw2 = matcher.window_costs(k_hyp, centre, m, lenses=edge)
            lc[edge], lw[edge] = lc2[edge], lw2[edge]
            l_inf = _combine(lc, lw)
    times["refine_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    n_pairs = (lw > 0).sum(axis=1).astype(np.int32)
    j = np.clip(np.argmin(l_inf, axis=1), 1, 2 * m - 1)
    cm, c0, cp = (l_inf[rows, j + d] for d in (-1, 0, 1))
    valid = found & np.isfinite(cm) & np.isfinite(c0) & np.isfinite(cp)
    cm, c0, cp = (np.where(valid, c, 0.0) for c in (cm, c0, cp))
    # k is linear in disparity, so this is the usual sub-pixel disparity parabola.
    off, curv = _parabola(cm, c0, cp, limit=1.0)
    step = float(k_hyp[1] - k_hyp[0])
    k_est = k_hyp[centre + j - m] + off * step
    v = np.where(valid, v_of_k(camera, k_est), np.nan)
    valid &= np.isfinite(v) & matcher.centre_ok
    v = np.where(valid, v, np.nan)
    cost = np.where(valid, c0 - 0.25 * off * (cm - cp), np.nan)  # the parabola's minimum
    step_px = step * grid.pitch_px / px_scale(grid)  # ring-1 disparity step, canonical px
    curvature = np.where(valid, curv / step_px**2, 0.0).astype(np.float32)
    sep = max(1, int(np.ceil(cfg.uniqueness_separation_px / step_px)))
    uniqueness = np.where(valid, _uniqueness(c_inf, best, sep), 1.0).astype(np.float32)
    texture = np.zeros(n_l, dtype=np.float32)
    scale = stack_scale(grid.pitch_px)  # the flower stacks' canonical-pitch centre crop
    inside = grid.crop_inside(crop_footprint(cfg.output_size, scale))[lens_index]
    if inside.any():
        crops = extract_crops(image_rgb_float if image_rgb_float.ndim == 3 else lum,
                              grid.centres[lens_index[inside]], cfg.output_size, scale=scale)
        if crops.shape[1] == 1:  # luminance: a grey RGB image has the same luma
            crops = np.broadcast_to(crops, (len(crops), 3) + crops.shape[2:])
        texture[inside] = texture_score(crops)
    cost_ok = np.nan_to_num(cost, nan=np.inf) <= cfg.max_cost
    kept = (
        valid
        & (texture >= cfg.min_texture)
        & (curvature >= cfg.min_curvature)
        & (uniqueness <= cfg.max_uniqueness)
        & cost_ok
        & (n_pairs >= cfg.min_pairs)
    )
    score = (
        (1.0 - uniqueness)
        * np.clip(1.0 - np.nan_to_num(cost, nan=1.0), 0.0, 1.0)
        * np.maximum(curvature, 0.0) / (np.maximum(curvature, 0.0) + cfg.curvature_ref)
        * texture / (texture + cfg.texture_ref)
    )
    times["confidence_s"] = time.perf_counter() - t0
    return VirtualDepthResult(
        lens_index=lens_index,
        v=v,
        disparity_px=np.where(valid, k_est * grid.pitch_px, np.nan),
        cost=cost.astype(np.float32),
        curvature=curvature,
        uniqueness=uniqueness,
        texture=np.asarray(texture, dtype=np.float32),
        pairs=np.where(valid, n_pairs, 0).astype(np.int32),
        valid=valid,
        kept=kept,
        score=np.where(valid, score, 0.0).astype(np.float32),
        v_hypotheses=v_of_k(camera, k_hyp),
        costs=costs,
        timings=times,
    )


def _aggregate(pair_cost: NDArray[np.float32], pair_w: NDArray[np.float32]) -> Any:
    """``(N, H)`` weighted mean cost over the pairs that see each hypothesis (NaN: none)."""
    num = np.where(pair_w > 0, pair_cost * pair_w, 0.0).sum(axis=1)
    den = pair_w.sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0, num / den, np.nan).astype(np.float32)


def _combine(cost: NDArray[np.float32], weight: NDArray[np.float32]) -> Any:
    """``(N, L)`` weighted mean over the pairs (axis 1) of window costs ``(N, K, L)`` with
    one weight per pair ``(N, K)``; ``inf`` where no pair has weight."""
    w = np.where(np.isfinite(cost).all(axis=2), weight, 0.0)
    den = w.sum(axis=1)
    num = np.einsum("nk,nkl->nl", w, np.where(w[..., None] > 0, cost, 0.0))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den[:, None] > 0, num / den[:, None], np.inf)


@contextmanager
def _torch_threads(n: int) -> Iterator[None]:
    """Run with ``n`` torch intra-op threads (0: unchanged), restoring the setting after."""
    before = torch.get_num_threads()
    if n > 0:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _uniqueness(c_inf: NDArray[Any], best: NDArray[np.intp], sep: int) -> NDArray[np.float64]:
    """Best cost over the best local minimum at least ``sep`` hypotheses away (1 = ambiguous).

    Without such a minimum the lowest cost outside the window stands in (a monotone curve); a
    lens with no hypothesis outside the window gets 0.
    """
    n_l, n_h = c_inf.shape
    pad = np.full((n_l, 1), np.inf)
    left = np.concatenate([pad, c_inf[:, :-1]], axis=1)
    right = np.concatenate([c_inf[:, 1:], pad], axis=1)
    local = (c_inf <= left) & (c_inf <= right) & np.isfinite(c_inf)
    outside = np.abs(np.arange(n_h)[None, :] - best[:, None]) > sep
    second = np.where(local & outside, c_inf, np.inf).min(axis=1, initial=np.inf)
    fallback = np.where(outside, c_inf, np.inf).min(axis=1, initial=np.inf)
    second = np.where(np.isfinite(second), second, fallback)
    c0 = c_inf[np.arange(n_l), best]
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = np.where(np.isfinite(second) & (second > 0), c0 / second, 0.0)
    return np.clip(ratio, 0.0, 1.0)
