"""Confidence-weighted, edge-aware densification of sparse metric depth (in inverse depth).

The sparse stage gives one depth per microlens with a calibrated expected relative error
``sigma`` (:mod:`plenodepth.dense.fusion`). :func:`densify` turns those points into a dense map
on the natural image:

1. **Working scale.** The natural image is area-resampled so that one micro-image pitch spans
   ``work_pitch_px`` pixels (about 12: 2048 px -> 1046 px on the r5-like camera); there is no
   depth information finer than a lens anyway, and the solver's cost scales with the pixels.
2. **Base and residual.** Without a monocular prior the base is zero and the solver
   interpolates inverse depth itself. With one (Depth Anything, ONNX), the prior is aligned to
   the points by an inverse-variance weighted robust line fit (``1/z = m p + b``, Cauchy IRLS);
   the solver then interpolates only the *residual* of the points to the aligned prior, so where
   the points are dense they win, and far from them the aligned prior is left as it is.
3. **Normalised convolution with the fast global smoother** (``cv2.ximgproc``): the points'
   weighted values ``w r`` and their weights ``w = 1 / sigma**2`` are splatted onto the working
   grid and smoothed with the same edge-aware operator; their ratio is the weighted local
   average, bounded by image edges. A texture edge inside a flat surface cannot become a depth
   step: both sides average points that agree. Two robust passes (Cauchy weights on each
   point's residual to the previous solution, in units of its sigma) remove isolated wrong
   points. Lenses on the near side of a jump in the evidence are discounted
   (:func:`near_side_of_jump`): a lens sees every point within ``mu v / 2`` of it, so those
   beside a near surface's edge report its depth although their chief ray hits the background
   (near surfaces look fattened by a lens or two: on the calibration captures the kept lenses
   within 8 px of a nearer surface read a median 22 % too near while predicting 5 %). The
   discount applies to the first pass only; the robust passes then restore the discounted
   points that agree with the first solution at their own pixel (true near-side lenses) and
   keep down-weighting those that do not (fattened ones, on the background's side of the image
   edge). ``first_order=True`` interpolates local planes
   (value and gradient per point) instead of values: exact on slanted planes, but noisier on
   real points (measured 0.4 points of MARE worse on the calibration captures), so off.
4. **Discontinuities from the sparse evidence.** The guide of the final pass is the image's
   lightness plus the first pass's log inverse depth scaled so that a relative jump of
   ``jump_rel`` is one ``sigma_color``: where neighbouring lenses disagree the guide has an edge
   even when the colours do not, and where they agree only the lightness edge is left.
5. **Uncertainty.** The same smoother spreads each point's sigma and its squared residual, and
   the smoothed weight tells how much evidence reaches a pixel; these three give a raw score
   that :mod:`plenodepth.dense.uncertainty` maps to an expected relative error.

Everything is vectorised (splats by ``np.bincount``, neighbours by one k-d tree query, four
smoother calls at the working scale); on a 2048 x 2048 capture the stage takes about a second
on two cores (``benchmarks/eval_dense.py`` measures it against the guided prior + alignment).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True)
class SolverConfig:
    """Settings of :func:`densify`. The defaults were compared only on the calibration captures
    (seeds 92000-92011, RGB-D 94000-94004; ``benchmarks/calibrate_dense.py``), never on the
    held-out ones ``benchmarks/eval_dense.py`` scores."""

    #: Micro-image pitch in working pixels (sets the working scale; >= the full resolution).
    work_pitch_px: float = 12.0
    #: Fast global smoother: smoothness ``lambda`` and ``sigma_color`` (8-bit guide units).
    smoothness: float = 100.0
    sigma_color: float = 4.0
    #: Point weights ``sigma ** -weight_power`` (2: inverse variance).
    weight_power: float = 2.0
    #: Half-width (working px) of the box each point is splatted into.
    splat_px: int = 1
    #: Robust passes and the Cauchy scale in units of a point's sigma.
    robust_iters: int = 2
    robust_sigmas: float = 3.0
    #: Relative inverse-depth jump that counts as one ``sigma_color`` in the depth guide.
    jump_rel: float = 0.03
    depth_guide: bool = True
    #: Lightness gain in the depth guide (< 1: texture edges are weaker barriers than jumps).
    lightness_gain: float = 0.5
    #: Occlusion-aware weighting: a point with a neighbour within ``occlusion_pitches`` pitches
    #: that is farther by more than ``occlusion_jump`` (relative inverse depth) may be a lens
    #: that sees a nearer surface's edge from beside it; its weight is scaled by
    #: ``occlusion_weight`` (1: off).
    occlusion_pitches: float = 2.0
    occlusion_jump: float = 0.1
    occlusion_weight: float = 0.1
    #: Discount only in the first pass: the robust passes then restore the discounted points
    #: that agree with the first solution at their own pixel (true near-side lenses) and keep
    #: down-weighting those that do not (fattened ones, on the background's side of the edge).
    occlusion_verify: bool = True
    #: Interpolate local planes (first order) instead of values; ridge of their gradients.
    first_order: bool = False
    gradient_ridge: float = 0.3
    #: Weight (relative) and width (pitches) of the image-blind average that fills pixels no
    #: point reaches through the edge-aware smoother.
    fallback_weight: float = 1e-3
    fallback_pitches: float = 3.0

    def __post_init__(self) -> None:
        for name in ("work_pitch_px", "smoothness", "sigma_color", "robust_sigmas", "jump_rel"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"SolverConfig.{name} must be a positive number, got {value}")


@dataclass(frozen=True, eq=False)
class DenseSolution:
    """``depth`` (H, W) float32 metres (NaN invalid), ``uncertainty`` (H, W) float32 expected
    absolute relative error, ``score`` (H, W) float32 the uncalibrated uncertainty score, and
    ``info`` (JSON-friendly: scale, point counts, alignment of a prior, timings)."""

    depth: NDArray[np.float32]
    uncertainty: NDArray[np.float32]
    score: NDArray[np.float32]
    info: dict[str, Any] = field(default_factory=dict)


# --------------------------------------------------------------------------------------------
# Building blocks
# --------------------------------------------------------------------------------------------

#: Weight of each coarser pyramid level of the fallback relative to the finer one: small, so a
#: coarser level decides only pixels the finer one leaves (almost) without evidence.
COARSER = 1e-3


def _splat(shape: tuple[int, int], xi: NDArray[np.intp], yi: NDArray[np.intp],
           values: NDArray[np.float64]) -> NDArray[np.float32]:  # fmt: skip
    """Sum ``values`` (N, C) into an (H, W, C) float32 image at integer pixels."""
    h, w = shape
    flat = yi * w + xi
    out = np.empty((h * w, values.shape[1]), np.float32)
    for c in range(values.shape[1]):
        out[:, c] = np.bincount(flat, values[:, c], minlength=h * w)
    return out.reshape(h, w, values.shape[1])


def _smooth(guide: NDArray[np.uint8], img: NDArray[np.float32], cfg: SolverConfig,
            splat_px: int) -> NDArray[np.float32]:  # fmt: skip
    import cv2

    if splat_px > 0:
        k = 2 * splat_px + 1
        img = cv2.boxFilter(img, -1, (k, k), normalize=False)
    out = cv2.ximgproc.fastGlobalSmootherFilter(guide, img, cfg.smoothness, cfg.sigma_color)
    return out.reshape(img.shape)


def _coarse_average(splat: NDArray[np.float32], cfg: SolverConfig) -> NDArray[np.float32]:
    """The splatted sums averaged over about ``fallback_pitches`` pitches (pyramid: area
    down-sampling, a Gaussian, linear up-sampling): a local mean, like the smoother's output.

    A Gaussian of a few pitches does not reach everywhere: a textureless area many lenses wide
    whose lenses carry no depth (the network skips lenses below the texture threshold) would get
    no weight at all and end at the clip bound of :func:`densify` (measured: 8.9 % of one
    held-out capture's pixels at twice the farthest point). So the coarse grid is also
    *pulled* up a pyramid of halvings down to a cell or two and *pushed* back, each coarser level
    added with a factor ``COARSER`` that only matters where the finer one has (almost) no
    weight: every pixel then averages the nearest evidence that exists, at the scale where it
    first appears, and its tiny weight tells the uncertainty map so.
    """
    import cv2

    h, w = splat.shape[:2]
    step = max(1, int(cfg.work_pitch_px))
    small = cv2.resize(splat, (max(1, w // step), max(1, h // step)), interpolation=cv2.INTER_AREA)
    small = small.reshape(small.shape[0], small.shape[1], -1)
    small = cv2.GaussianBlur(small, (0, 0), cfg.fallback_pitches, borderType=cv2.BORDER_REFLECT)
    levels = [small]
    while max(levels[-1].shape[:2]) > 2:
        lh, lw = levels[-1].shape[:2]
        down = cv2.resize(levels[-1], (max(1, lw // 2), max(1, lh // 2)),
                          interpolation=cv2.INTER_AREA)  # fmt: skip
        levels.append(down.reshape(down.shape[0], down.shape[1], -1))
    for k in range(len(levels) - 2, -1, -1):
        lh, lw = levels[k].shape[:2]
        up = cv2.resize(levels[k + 1], (lw, lh), interpolation=cv2.INTER_LINEAR)
        levels[k] = levels[k] + np.float32(COARSER) * up.reshape(levels[k].shape)
    return cv2.resize(levels[0], (w, h), interpolation=cv2.INTER_LINEAR).reshape(splat.shape)


def normalised_smooth(
    guide: NDArray[np.uint8],
    xi: NDArray[np.intp],
    yi: NDArray[np.intp],
    values: NDArray[np.float64],
    weights: NDArray[np.float64],
    cfg: SolverConfig,
) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """Edge-aware weighted average of point ``values`` (N, C) over the guide's pixels.

    Returns ``(average (H, W, C), smoothed weight (H, W))``; the average is 0 where no weight
    arrives at all.
    """
    shape = guide.shape[:2]
    stack = np.concatenate([values * weights[:, None], weights[:, None]], axis=1)
    splat = _splat(shape, xi, yi, stack)
    out = _smooth(guide, splat, cfg, cfg.splat_px)
    # Where texture or edges seal a pixel off from every point, the edge-aware average has no
    # weight; a faint, image-blind average over a few pitches takes over there only.
    out += np.float32(cfg.fallback_weight) * _coarse_average(splat, cfg)
    wsum = out[..., -1]
    # Only an exact zero is guarded: a pixel the pyramid fallback reaches at its third or fourth
    # level has a weight of 1e-12 or less (the smoother's and the fallback's outputs are both
    # linear in the splat, so their ratio stays a weighted average of point values however small
    # the weight); a relative floor here would turn those pixels into the clip bound.
    tiny = np.float32(np.finfo(np.float32).tiny)
    avg = out[..., :-1] / np.maximum(wsum, tiny)[..., None]
    return avg, np.maximum(wsum, 0.0)


def weighted_line_fit(
    x: NDArray[np.float64], y: NDArray[np.float64], w: NDArray[np.float64], iters: int = 5
) -> tuple[float, float]:
    """Robust weighted line ``y = m x + b``: weighted least squares with Cauchy re-weighting
    (scale: 2.5 x the weighted median absolute residual), from weights ``w`` (e.g.
    ``1 / sigma**2``)."""
    rw = np.ones_like(y)
    m, b = 0.0, float(np.median(y))
    for _ in range(iters + 1):
        ww = w * rw
        sw = ww.sum()
        mx, my = (ww * x).sum() / sw, (ww * y).sum() / sw
        vx = (ww * (x - mx) ** 2).sum()
        m = float((ww * (x - mx) * (y - my)).sum() / vx) if vx > 0 else 0.0
        b = float(my - m * mx)
        r = np.abs(y - (m * x + b))
        order = np.argsort(r)
        cum = np.cumsum(w[order])
        scale = max(float(r[order][np.searchsorted(cum, 0.5 * cum[-1])]), 1e-12)
        rw = 1.0 / (1.0 + (r / (2.5 * scale)) ** 2)
    return m, b


def near_side_of_jump(
    xy: NDArray[np.float64],
    inv: NDArray[np.float64],
    sigma: NDArray[np.float64],
    pitch_px: float,
    cfg: SolverConfig,
) -> NDArray[np.bool_]:
    """Points on the near side of a depth jump in the sparse evidence.

    A lens images a point at virtual depth ``v`` if it lies within ``mu v / 2`` of it, so the
    lenses beside a near surface's edge see that surface in their micro-images and tend to
    report its depth although their chief ray hits the background: near surfaces look fattened
    by a lens or two in the sparse points. Such points have a neighbour within
    ``occlusion_pitches`` pitches that is farther by more than ``occlusion_jump`` (and by more
    than three of their sigmas). Returned for down-weighting: true near-side points lose
    nothing inside their own surface (the weighted average is a ratio), but where they sit on
    the background's side of the image edge, the background's points win.
    """
    from scipy.spatial import cKDTree

    if cfg.occlusion_weight >= 1.0 or len(inv) < 2:
        return np.zeros(len(inv), bool)
    k = min(len(inv), 19)  # the lens and its two rings
    dist, nb = cKDTree(xy).query(xy, k)
    near = dist <= cfg.occlusion_pitches * pitch_px * 1.05
    drop = (inv[:, None] - inv[nb]) / inv[:, None]
    limit = np.maximum(cfg.occlusion_jump, 3.0 * sigma)[:, None]
    return np.any(near & (drop > limit), axis=1)


def local_gradients(
    xy: NDArray[np.float64],
    value: NDArray[np.float64],
    weight: NDArray[np.float64],
    inv: NDArray[np.float64],
    sigma: NDArray[np.float64],
    pitch_px: float,
    cfg: SolverConfig,
) -> NDArray[np.float64]:
    """(N, 2) gradient of ``value`` per pixel at each point: a weighted plane through the point's
    two rings of lenses that lie on its own surface (no jump in ``inv`` beyond
    ``occlusion_jump`` or three sigmas), shrunk towards zero by a ridge of ``gradient_ridge``
    (in units of the fit's own weight at one pitch): few or collinear neighbours give a flat
    plane, not a wild one."""
    from scipy.spatial import cKDTree

    k = min(len(value), 19)
    dist, nb = cKDTree(xy).query(xy, k)
    same = (dist <= 2.1 * pitch_px) & (
        np.abs(inv[nb] - inv[:, None]) / inv[:, None]
        <= np.maximum(cfg.occlusion_jump, 3.0 * np.hypot(sigma[nb], sigma[:, None]))
    )
    w = weight[nb] * same
    dx = (xy[nb, 0] - xy[:, None, 0]) / pitch_px
    dy = (xy[nb, 1] - xy[:, None, 1]) / pitch_px
    dv = value[nb] - value[:, None]
    ridge = cfg.gradient_ridge * w.sum(1) + 1e-30
    a11 = (w * dx * dx).sum(1) + ridge
    a22 = (w * dy * dy).sum(1) + ridge
    a12 = (w * dx * dy).sum(1)
    b1, b2 = (w * dx * dv).sum(1), (w * dy * dv).sum(1)
    det = a11 * a22 - a12 * a12
    gx = (a22 * b1 - a12 * b2) / det
    gy = (a11 * b2 - a12 * b1) / det
    return np.stack([gx, gy], 1) / pitch_px


def _depth_guide(lightness: NDArray[np.uint8], inv: NDArray[np.float32],
                 cfg: SolverConfig) -> NDArray[np.uint8]:  # fmt: skip
    """[lightness, depth, depth]: the depth channel steps by ``sigma_color`` per relative
    inverse-depth change of ``jump_rel``."""
    log_inv = np.log(np.maximum(inv, 1e-6))
    centre = float(np.median(log_inv))
    d = 128.0 + (log_inv - centre) * (cfg.sigma_color / cfg.jump_rel)
    d8 = np.clip(np.rint(d), 0, 255).astype(np.uint8)
    light = lightness
    if cfg.lightness_gain != 1.0:
        light = np.clip(np.rint(lightness * cfg.lightness_gain), 0, 255).astype(np.uint8)
    return np.ascontiguousarray(np.dstack([light, d8, d8]))


# --------------------------------------------------------------------------------------------
# The solver
# --------------------------------------------------------------------------------------------


def densify(
    natural: NDArray[np.uint8],
    xy: NDArray[np.floating[Any]],
    z_m: NDArray[np.floating[Any]],
    sigma: NDArray[np.floating[Any]],
    pitch_px: float,
    *,
    prior: NDArray[np.floating[Any]] | None = None,
    min_inv_depth: float = 0.0,
    config: SolverConfig | None = None,
) -> DenseSolution:
    """Dense metric depth from sparse points (see the module notes).

    Args:
        natural: (H, W, 3) uint8 RGB natural image (the guide).
        xy: (N, 2) point positions ``(x, y)`` in natural-image pixels.
        z_m: (N,) depths in metres (finite, > 0).
        sigma: (N,) expected absolute relative error of each point (> 0).
        pitch_px: micro-image pitch in natural-image pixels.
        prior: optional (H, W) relative inverse depth of a monocular model (aligned here).
        min_inv_depth: ``1 / max range``: pixels at or beyond it are NaN.

    Raises:
        ValueError: fewer than 3 usable points or mismatched shapes.
    """
    import time

    import cv2

    from .uncertainty import calibrate_score

    cfg = config or SolverConfig()
    t0 = time.perf_counter()
    nat = np.asarray(natural)
    if nat.ndim != 3 or nat.shape[2] != 3 or nat.dtype != np.uint8:
        raise ValueError(f"natural must be (H, W, 3) uint8, got {nat.shape} {nat.dtype}")
    h, w = nat.shape[:2]
    pts = np.asarray(xy, np.float64).reshape(-1, 2)
    z = np.asarray(z_m, np.float64).ravel()
    sig = np.asarray(sigma, np.float64).ravel()
    if not (len(pts) == len(z) == len(sig)):
        raise ValueError(f"xy, z_m and sigma differ in length: {len(pts)}, {len(z)}, {len(sig)}")
    ok = (np.isfinite(z) & (z > 0) & np.isfinite(sig) & (sig > 0) & np.all(np.isfinite(pts), 1)
          & (pts[:, 0] > -0.5) & (pts[:, 0] < w - 0.5) & (pts[:, 1] > -0.5)
          & (pts[:, 1] < h - 0.5))  # fmt: skip
    if int(ok.sum()) < 3:
        raise ValueError(f"the dense solver needs at least 3 usable points, got {int(ok.sum())}")
    pts, u, sig = pts[ok], 1.0 / z[ok], np.maximum(sig[ok], 1e-3)

    # 1. Working scale.
    f = max(1.0, float(pitch_px) / cfg.work_pitch_px)
    ww_, hw_ = max(8, round(w / f)), max(8, round(h / f))
    sx, sy = ww_ / w, hw_ / h
    guide = cv2.resize(nat, (ww_, hw_), interpolation=cv2.INTER_AREA) if f > 1 else nat.copy()
    lightness = np.ascontiguousarray(cv2.cvtColor(guide, cv2.COLOR_RGB2LAB)[..., 0])
    xi = np.clip(np.rint((pts[:, 0] + 0.5) * sx - 0.5).astype(np.intp), 0, ww_ - 1)
    yi = np.clip(np.rint((pts[:, 1] + 0.5) * sy - 0.5).astype(np.intp), 0, hw_ - 1)
    weight = sig ** (-cfg.weight_power)
    weight /= weight.max()
    occluding = near_side_of_jump(pts, u, sig, pitch_px, cfg)
    first = weight.copy()
    first[occluding] *= cfg.occlusion_weight

    # 2. Base: zero, or the prior aligned to the points.
    info: dict[str, Any] = {"scale": f, "work_size": [ww_, hw_], "points": int(len(u))}
    if prior is not None:
        p_full = np.asarray(prior, np.float32)
        if p_full.shape != (h, w):
            raise ValueError(f"prior has shape {p_full.shape}, the image {(h, w)}")
        p_work = cv2.resize(p_full, (ww_, hw_), interpolation=cv2.INTER_AREA) if f > 1 else p_full
        p_pts = p_work[yi, xi].astype(np.float64)
        good = np.isfinite(p_pts)
        m, b = weighted_line_fit(p_pts[good], u[good], weight[good])
        base = (m * np.nan_to_num(p_work, nan=float(np.nanmedian(p_work))) + b).astype(np.float32)
        info["prior_alignment"] = {"slope": m, "intercept": b}
    else:
        base = np.zeros((hw_, ww_), np.float32)
    resid = u - base[yi, xi]

    # 3. Normalised smoothing, robust passes, 4. depth guide.
    if cfg.first_order:
        px = np.stack([(pts[:, 0] + 0.5) * sx - 0.5, (pts[:, 1] + 0.5) * sy - 0.5], 1)
        grad = local_gradients(px, resid, weight, u, sig, pitch_px * sx, cfg)
        cx, cy = (ww_ - 1) / 2, (hw_ - 1) / 2
        xs, ys = xi - cx, yi - cy
        values = np.stack([resid - grad[:, 0] * xs - grad[:, 1] * ys, grad[:, 0], grad[:, 1]], 1)
        col = (np.arange(ww_, dtype=np.float32) - cx)[None, :]
        row = (np.arange(hw_, dtype=np.float32) - cy)[:, None]

        def solve(guide_img: NDArray[np.uint8], wts: NDArray[np.float64]) -> tuple[Any, Any]:
            avg, wsum = normalised_smooth(guide_img, xi, yi, values, wts, cfg)
            return avg[..., 0] + avg[..., 1] * col + avg[..., 2] * row, wsum
    else:

        def solve(guide_img: NDArray[np.uint8], wts: NDArray[np.float64]) -> tuple[Any, Any]:
            avg, wsum = normalised_smooth(guide_img, xi, yi, resid[:, None], wts, cfg)
            return avg[..., 0], wsum

    rw = np.ones_like(u)
    g = guide
    field, wsum = solve(g, first)
    if not cfg.occlusion_verify:
        weight = first
    for _ in range(cfg.robust_iters):
        fit = base[yi, xi] + field[yi, xi]
        r = (u - fit) / u / sig
        rw = 1.0 / (1.0 + (r / cfg.robust_sigmas) ** 2)
        if cfg.depth_guide:
            g = _depth_guide(lightness, base + field, cfg)
        field, wsum = solve(g, weight * rw)
    if cfg.depth_guide and cfg.robust_iters == 0:
        g = _depth_guide(lightness, base + field, cfg)
        field, wsum = solve(g, first)
    inv_work = (base + field).astype(np.float32)
    ref = float(np.median(wsum[yi, xi]))
    evidence = np.clip(wsum / max(ref, 1e-30), 1e-4, 1.0)
    lo, hi = 0.5 * float(u.min()), 2.0 * float(u.max())
    np.clip(inv_work, lo, hi, out=inv_work)

    # 5. Uncertainty score from spread, point sigma and how much evidence arrives.
    fit = inv_work[yi, xi].astype(np.float64)
    rel_res2 = ((u - fit) / u) ** 2
    stats, _ = normalised_smooth(g, xi, yi, np.stack([rel_res2, sig], 1), weight * rw, cfg)
    score = np.hypot(np.sqrt(np.maximum(stats[..., 0], 0.0)), stats[..., 1]) / np.sqrt(evidence)

    # Back to full resolution.
    if f > 1:
        inv_full = cv2.resize(inv_work, (w, h), interpolation=cv2.INTER_LINEAR)
        score = cv2.resize(score.astype(np.float32), (w, h), interpolation=cv2.INTER_LINEAR)
    else:
        inv_full = inv_work
    valid = np.isfinite(inv_full) & (inv_full > min_inv_depth)
    depth = np.full((h, w), np.nan, np.float32)
    np.divide(1.0, inv_full, out=depth, where=valid)
    score = score.astype(np.float32)
    unc = calibrate_score(score).astype(np.float32)
    unc[~valid] = np.nan
    info["outliers"] = int(np.count_nonzero(rw < 0.5))
    info["seconds"] = round(time.perf_counter() - t0, 4)
    return DenseSolution(depth=depth, uncertainty=unc, score=score, info=info)
