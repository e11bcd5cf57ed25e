"""Stereo matching: debayer, undistort + rectify, SGBM both ways, clean-up, triangulation.

All images are ``(H, W, 3)`` uint8 RGB after :func:`to_rgb8`. Disparities are float32 pixels
at the matching scale, NaN where invalid. Points are returned in the *plenoptic* camera frame
(metres), so the reprojection step never needs the stereo geometry again.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from ..errors import CalibrationError, PlenodepthError
from ..stacks.demosaic import cv2_bayer_code
from .calibration import StereoCalibration
from .config import StereoConfig

_MODES = {"sgbm": cv2.STEREO_SGBM_MODE_SGBM, "3way": cv2.STEREO_SGBM_MODE_SGBM_3WAY,
          "hh4": cv2.STEREO_SGBM_MODE_HH4}


# ------------------------------------------------------------------------------ images
def to_rgb8(
    left: NDArray[Any], right: NDArray[Any], bayer_pattern: str | None = None
) -> tuple[NDArray[np.uint8], NDArray[np.uint8]]:
    """Both images as ``(H, W, 3)`` uint8 RGB: debayer mosaics (OpenCV), replicate grey.

    16-bit images are scaled by one factor shared by the pair (the brighter image's maximum), so
    the matcher sees the same exposure relation the cameras recorded.
    """
    out = []
    peak = max(int(left.max(initial=0)), int(right.max(initial=0)), 1)
    for image in (left, right):
        img = image
        if img.ndim == 2 and bayer_pattern is not None:
            if img.dtype not in (np.uint8, np.uint16):
                raise PlenodepthError(f"Bayer images must be 8 or 16 bit, got {img.dtype}")
            img = cv2.cvtColor(img, cv2_bayer_code(bayer_pattern))
        elif img.ndim == 2:
            img = np.repeat(img[..., None], 3, axis=2)
        if img.dtype == np.uint16:
            img = np.clip(img.astype(np.float32) * (255.0 / peak) + 0.5, 0, 255).astype(np.uint8)
        elif img.dtype != np.uint8:
            raise PlenodepthError(f"stereo images must be 8 or 16 bit, got {img.dtype}")
        out.append(np.ascontiguousarray(img))
    return out[0], out[1]


# ------------------------------------------------------------------------------ rectification
@dataclass(frozen=True, eq=False)
class Rectification:
    """Undistort-rectify maps and the rectified geometry at the matching scale.

    ``r1`` / ``r2`` rotate left / right camera coordinates into the common rectified frame
    (``cv2.stereoRectify``); in that frame the left camera sits at the origin and the right one at
    ``(baseline_m, 0, 0)``. ``focal_px``, ``cx1``, ``cx2``, ``cy`` are the rectified intrinsics
    after resizing by the matching scale.
    """

    maps: tuple[tuple[NDArray[np.float32], NDArray[np.float32]], ...]
    r1: NDArray[np.float64]
    r2: NDArray[np.float64]
    size: tuple[int, int]  # rectified full-resolution (W, H)
    scale: float
    focal_px: float
    cx1: float
    cx2: float
    cy: float
    baseline_m: float

    @property
    def match_size(self) -> tuple[int, int]:
        w, h = self.size
        return max(1, round(w * self.scale)), max(1, round(h * self.scale))


def rectify(calib: StereoCalibration, config: StereoConfig) -> Rectification:
    """``cv2.stereoRectify`` of a horizontal pair (left camera on the left)."""
    lc, rc = calib.left, calib.right
    if lc.size != rc.size:
        raise CalibrationError(
            f"{calib.source}: left and right images differ in size ({lc.size} vs {rc.size}); "
            "rectification needs equal sizes"
        )
    r, t = calib.relative_pose()
    size = lc.size
    r1, r2, p1, p2, _q, _roi1, _roi2 = cv2.stereoRectify(
        lc.K, lc.distortion.reshape(1, -1), rc.K, rc.distortion.reshape(1, -1), size, r,
        t.reshape(3, 1), flags=cv2.CALIB_ZERO_DISPARITY, alpha=config.rectify_alpha,
    )  # fmt: skip
    if abs(p2[1, 3]) > abs(p2[0, 3]):
        raise CalibrationError(
            f"{calib.source}: the cameras are stacked vertically; plenodepth matches "
            "horizontal pairs only (rotate both images by 90 degrees and their calibration)"
        )
    if p2[0, 3] >= 0:
        raise CalibrationError(
            f"{calib.source}: the 'right' camera lies left of the 'left' camera; swap "
            "left.png and right.png (and their calibration)"
        )
    maps = tuple(
        cv2.initUndistortRectifyMap(cam.K, cam.distortion.reshape(1, -1), rr, pp, size,
                                    cv2.CV_32FC1)
        for cam, rr, pp in ((lc, r1, p1), (rc, r2, p2))
    )
    s = float(config.match_scale)
    w, h = size
    sx = max(1, round(w * s)) / w  # exact per-axis factors of the resize
    sy = max(1, round(h * s)) / h
    if abs(sx - sy) > 1e-3:
        raise PlenodepthError("match scale gives unequal x/y factors; choose one that divides")
    f = float(p1[0, 0])
    # Resizing with pixel centres at integers: x' = (x + 0.5) s - 0.5.
    return Rectification(
        maps=maps, r1=r1, r2=r2, size=size, scale=sx, focal_px=f * sx,
        cx1=(float(p1[0, 2]) + 0.5) * sx - 0.5, cx2=(float(p2[0, 2]) + 0.5) * sx - 0.5,
        cy=(float(p1[1, 2]) + 0.5) * sy - 0.5, baseline_m=float(-p2[0, 3] / p2[0, 0]),
    )  # fmt: skip


def rectify_images(
    rect: Rectification, left: NDArray[np.uint8], right: NDArray[np.uint8]
) -> tuple[NDArray[np.uint8], NDArray[np.uint8], NDArray[np.bool_], NDArray[np.bool_]]:
    """Rectified RGB pair at the matching scale and masks of pixels that lie inside the sources."""
    out = []
    masks = []
    for image, (mx, my) in zip((left, right), rect.maps, strict=True):
        h, w = image.shape[:2]
        if (w, h) != rect.size:
            raise PlenodepthError(
                f"stereo image is {w}x{h} but its calibration is for {rect.size[0]}x"
                f"{rect.size[1]}; use the images the rig was calibrated for"
            )
        img = cv2.remap(image, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        # One pixel inside the source on every side: bilinear taps at the border mix in black.
        inside = (mx >= 0.5) & (mx <= w - 1.5) & (my >= 0.5) & (my <= h - 1.5)
        if rect.scale != 1.0:
            img = cv2.resize(img, rect.match_size, interpolation=cv2.INTER_AREA)
            inside = cv2.resize(inside.astype(np.float32), rect.match_size,
                                interpolation=cv2.INTER_AREA) > 0.999
        out.append(img)
        masks.append(inside)
    return out[0], out[1], masks[0], masks[1]


# ------------------------------------------------------------------------------ matching
def disparity_range(rect: Rectification, config: StereoConfig) -> tuple[int, int]:
    """``(min_disparity, num_disparities)`` covering the configured depth range."""
    fb = rect.focal_px * rect.baseline_m
    offset = rect.cx1 - rect.cx2  # zero with CALIB_ZERO_DISPARITY, kept for generality
    d_lo = int(np.floor(fb / config.max_depth_m + offset)) - 1
    d_hi = int(np.ceil(fb / config.min_depth_m + offset)) + 1
    w = rect.match_size[0]
    d_lo = max(d_lo, 0)
    d_hi = min(d_hi, w - 1)  # a match cannot lie further than the image is wide
    n = int(np.ceil(max(d_hi - d_lo, 16) / 16.0) * 16)
    return d_lo, n


def _sgbm(matcher: Any, ref: NDArray[np.uint8], other: NDArray[np.uint8], pad: int) -> Any:
    """``matcher.compute`` on both images padded with ``pad`` black columns on the left.

    OpenCV leaves the first ``min + num`` disparity columns of the reference unmatched whatever
    their true disparity; with the padding every real column is searched, and matches that fall
    into the padding are rejected later (they land outside the other image's valid area).
    """
    ref_p = cv2.copyMakeBorder(ref, 0, 0, pad, 0, cv2.BORDER_CONSTANT, value=0)
    other_p = cv2.copyMakeBorder(other, 0, 0, pad, 0, cv2.BORDER_CONSTANT, value=0)
    return matcher.compute(ref_p, other_p)[:, pad:]


def _matcher(config: StereoConfig, d_min: int, n_disp: int) -> Any:
    bs = config.block_size
    return cv2.StereoSGBM_create(
        minDisparity=d_min, numDisparities=n_disp, blockSize=bs,
        P1=8 * bs * bs, P2=32 * bs * bs,  # OpenCV's recommended smoothness for one channel
        disp12MaxDiff=-1,  # our own two-way check below is symmetric and sub-pixel
        preFilterCap=config.pre_filter_cap, uniquenessRatio=config.uniqueness_ratio,
        speckleWindowSize=0, speckleRange=0, mode=_MODES[config.mode],
    )  # fmt: skip


def _clean(raw: NDArray[np.int16], d_min: int, config: StereoConfig) -> NDArray[np.float32]:
    """SGBM fixed-point disparity -> float pixels with speckles removed, NaN invalid."""
    disp = raw.copy()
    bad = np.int16((d_min - 1) * 16)
    if config.speckle_window_px > 0:
        # In place on the 1/16-px fixed-point map: maxDiff is in the same units.
        cv2.filterSpeckles(disp, bad, config.speckle_window_px,
                           max(1, int(round(config.speckle_range_px * 16))))
    out = disp.astype(np.float32) / 16.0
    out[disp < d_min * 16] = np.nan
    return out


def texture_mask(grey: NDArray[np.uint8], block_size: int, min_gradient: float) -> NDArray[Any]:
    """Pixels whose block has enough intensity gradient to match (mean |grad| in DN/px)."""
    g = grey.astype(np.float32)
    gx = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3) / 8.0
    gy = cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3) / 8.0
    k = max(3, block_size)
    energy = cv2.blur(np.abs(gx) + np.abs(gy), (k, k))
    return energy >= min_gradient


def _cross_check(
    d_ref: NDArray[np.float32], d_other: NDArray[np.float32], sign: int, tol: float
) -> NDArray[np.bool_]:
    """Pixels of ``d_ref`` whose match in the other view points back within ``tol`` px.

    ``sign = -1`` for the left reference (its match is at ``x - d``), ``+1`` for the right.
    """
    h, w = d_ref.shape
    x = np.arange(w, dtype=np.float32)[None, :]
    xm = np.rint(x + sign * np.nan_to_num(d_ref, nan=0.0)).astype(np.intp)
    inside = (xm >= 0) & (xm < w) & np.isfinite(d_ref)
    rows = np.broadcast_to(np.arange(h)[:, None], (h, w))
    back = d_other[rows, np.clip(xm, 0, w - 1)]
    with np.errstate(invalid="ignore"):
        return inside & (np.abs(back - d_ref) <= tol)


@dataclass(frozen=True, eq=False)
class Disparities:
    """Cleaned disparities of both references (NaN invalid) and the rectified colour images."""

    left: NDArray[np.float32]
    right: NDArray[np.float32]
    left_rgb: NDArray[np.uint8]
    right_rgb: NDArray[np.uint8]
    d_min: int
    n_disp: int
    left_occluder: NDArray[np.bool_]  # True: the point only occludes (edge band), no depth
    right_occluder: NDArray[np.bool_]


def match(
    rect: Rectification, left: NDArray[np.uint8], right: NDArray[np.uint8], config: StereoConfig
) -> Disparities:
    """SGBM with the left and the right image as reference, then the paper's clean-up."""
    lr, rr, inside_l, inside_r = rectify_images(rect, left, right)
    gl = cv2.cvtColor(lr, cv2.COLOR_RGB2GRAY)
    gr = cv2.cvtColor(rr, cv2.COLOR_RGB2GRAY)
    d_min, n_disp = disparity_range(rect, config)
    sgbm = _matcher(config, d_min, n_disp)
    pad = d_min + n_disp + config.block_size
    disp_l = _clean(_sgbm(sgbm, gl, gr, pad), d_min, config)
    # Right-reference disparity: match the mirrored pair (mirroring swaps the search direction),
    # the standard way to get it from the plain OpenCV matcher.
    disp_r = _clean(_sgbm(sgbm, gr[:, ::-1].copy(), gl[:, ::-1].copy(), pad), d_min, config)
    disp_r = disp_r[:, ::-1]
    disp_r = np.ascontiguousarray(disp_r)
    ok_l = _cross_check(disp_l, disp_r, -1, config.lr_max_diff_px)
    ok_r = _cross_check(disp_r, disp_l, +1, config.lr_max_diff_px)
    ok_l &= texture_mask(gl, config.block_size, config.min_gradient) & inside_l
    ok_r &= texture_mask(gr, config.block_size, config.min_gradient) & inside_r
    # The match must land inside the other image's valid (non-black) area too.
    ok_l &= _lands_inside(disp_l, inside_r, -1)
    ok_r &= _lands_inside(disp_r, inside_l, +1)
    disp_l = np.where(ok_l, disp_l, np.float32(np.nan))
    disp_r = np.where(ok_r, disp_r, np.float32(np.nan))
    # Occluder-only pixels: they hide what lies behind them in the natural view but give no depth.
    occ = []
    for d in (disp_l, disp_r):
        occ.append(foreground_rim(d, config.block_size // 2, config.speckle_range_px))
    if config.edge_gap_px > 0:
        disp_l, fill_l = close_edge_gaps(disp_l, config.edge_gap_px, config.speckle_range_px)
        disp_r, fill_r = close_edge_gaps(disp_r, config.edge_gap_px, config.speckle_range_px)
        occ = [occ[0] | fill_l, occ[1] | fill_r]
    if config.hole_occluder_px > 0:
        disp_l, fill_l = fill_holes_as_occluders(disp_l, inside_l, config.hole_occluder_px)
        disp_r, fill_r = fill_holes_as_occluders(disp_r, inside_r, config.hole_occluder_px)
        occ = [occ[0] | fill_l, occ[1] | fill_r]
    return Disparities(disp_l, disp_r, lr, rr, d_min, n_disp, occ[0], occ[1])


def fill_holes_as_occluders(
    disp: NDArray[np.float32], inside: NDArray[np.bool_], radius: int
) -> tuple[NDArray[np.float32], NDArray[np.bool_]]:
    """Grow the surrounding (nearest-surface) disparity up to ``radius`` px into unmatched holes.

    A hole inside a weakly textured surface hides whatever lies behind it from the plenoptic
    view too; without points there, background the stereo cameras see past the surface's edge
    would splat through it. The filled pixels only occlude (they never give depth).
    """
    hole = ~np.isfinite(disp) & inside
    cur = np.where(np.isfinite(disp), disp, np.float32(-1.0))
    kernel = np.ones((3, 3), np.uint8)
    for _ in range(radius):
        grown = cv2.dilate(cur, kernel)
        todo = hole & (cur < 0) & (grown >= 0)
        if not todo.any():
            break
        cur = np.where(todo, grown, cur)
    filled = hole & (cur >= 0)
    return np.where(filled, cur, disp), filled


def close_edge_gaps(
    disp: NDArray[np.float32], max_gap: int, jump_px: float
) -> tuple[NDArray[np.float32], NDArray[np.bool_]]:
    """Fill short vertical gaps at depth edges with the nearer side's disparity (and say where).

    The matching window loses a few rows of the nearer surface at horizontal edges. Both stereo
    cameras sit on the same side (above or below) of the plenoptic camera, so the background just
    past such an edge is seen by both (it passes the left-right check) yet hidden from the
    plenoptic view; with the foreground rows missing, the z-buffer would let it through. Filling
    the gap with the foreground keeps it hidden (at the cost of <= ``max_gap`` px of foreground
    fattening, so the filled pixels only occlude: they never give depth). Horizontal gaps need no
    such care: the plenoptic camera lies between the two
    stereo cameras, so background it cannot see fails the left-right check.
    """
    h, w = disp.shape
    ok = np.isfinite(disp)
    rows = np.arange(h)[:, None]
    above = np.maximum.accumulate(np.where(ok, rows, -1), axis=0)
    below = np.minimum.accumulate(np.where(ok, rows, h)[::-1], axis=0)[::-1]
    gap = ~ok & (above >= 0) & (below < h) & (below - above - 1 <= max_gap)
    cols = np.broadcast_to(np.arange(w)[None, :], (h, w))
    ya, yb, xs = above[gap], below[gap], cols[gap]
    da, db = disp[ya, xs], disp[yb, xs]
    edge = np.abs(da - db) > jump_px
    out = disp.copy()
    ys = np.nonzero(gap)[0]
    out[ys[edge], xs[edge]] = np.maximum(da[edge], db[edge])
    filled = np.zeros((h, w), bool)
    filled[ys[edge], xs[edge]] = True
    return out, filled


def foreground_rim(disp: NDArray[np.float32], radius: int, jump_px: float) -> NDArray[np.bool_]:
    """Pixels within ``radius`` px of a farther surface: block matching fattens the nearer side
    of a depth edge by about half a block, so these may really show the background."""
    if radius <= 0:
        return np.zeros(disp.shape, bool)
    far = np.where(np.isfinite(disp), disp, np.float32(1e6))
    k = 2 * radius + 1
    local_min = cv2.erode(far, cv2.getStructuringElement(cv2.MORPH_RECT, (k, k)))
    with np.errstate(invalid="ignore"):
        return np.isfinite(disp) & (local_min < disp - jump_px)


def _lands_inside(d: NDArray[np.float32], inside: NDArray[np.bool_], sign: int) -> NDArray[Any]:
    h, w = d.shape
    xm = np.rint(np.arange(w)[None, :] + sign * np.nan_to_num(d, nan=0.0)).astype(np.intp)
    rows = np.broadcast_to(np.arange(h)[:, None], (h, w))
    return inside[rows, np.clip(xm, 0, w - 1)] & (xm >= 0) & (xm < w)


# ------------------------------------------------------------------------------ triangulation
def triangulate(
    rect: Rectification, disparity: NDArray[np.float32], side: str, calib: StereoCalibration
) -> tuple[NDArray[np.float64], NDArray[np.intp], NDArray[np.float64]]:
    """Valid pixels of a disparity map as points in the plenoptic frame.

    Returns ``(points (N, 3) metres, flat pixel indices (N,), source depth Z (N,))``; the source
    depth (along the rectified axis) sets the splat footprint later.
    """
    h, w = disparity.shape
    idx = np.flatnonzero(np.isfinite(disparity))
    ys, xs = np.divmod(idx, w)
    d = disparity.ravel()[idx].astype(np.float64)
    f, b = rect.focal_px, rect.baseline_m
    z = f * b / np.maximum(d - (rect.cx1 - rect.cx2), 1e-6)
    if side == "left":
        x = (xs - rect.cx1) * z / f
        cam, r_rect = calib.left, rect.r1
    else:
        # Coordinates in the right camera's own rectified frame (same axes as the left one,
        # origin at the right camera); r2 and the right pose take them to the plenoptic frame.
        x = (xs - rect.cx2) * z / f
        cam, r_rect = calib.right, rect.r2
    y = (ys - rect.cy) * z / f
    p_rect = np.stack([x, y, z], axis=1)
    p_cam = p_rect @ r_rect  # r_rect maps camera -> rectified, so rows times r_rect = R^T p
    p_plen = (p_cam - cam.t[None, :]) @ cam.R  # X_p = R^T (X_cam - t)
    return p_plen, idx, z
