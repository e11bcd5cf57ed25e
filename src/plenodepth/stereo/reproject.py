"""Splat a coloured point cloud into the plenoptic camera's natural frame with a z-buffer.

The natural frame (``plenodepth.capture``) is a pinhole camera with focal ``f`` and principal
point ``(cx, cy)``: ``x = f X / Z + cx``. Each point covers the square its source pixel spans
when seen from the natural view (half-width ``margin * max(0.5, m / 2)`` px, ``m`` the
magnification natural/source), so a surface splats without cracks and the nearest point wins
each pixel. Pixels no point reaches (occluded from the stereo cameras, unmatched) stay NaN.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view
from numpy.typing import NDArray


@dataclass(frozen=True, eq=False)
class Splat:
    """Natural-frame depth (float32 m, NaN empty), colour (uint8, black empty), hit counts."""

    depth: NDArray[np.float32]
    rgb: NDArray[np.uint8]
    hits: NDArray[np.int32]


def splat_points(
    points: NDArray[np.float64],
    colours: NDArray[np.uint8],
    magnification: NDArray[np.float64],
    focal_px: float,
    principal_point: tuple[float, float],
    size: tuple[int, int],
    margin: float = 1.1,
    occluder: NDArray[np.bool_] | None = None,
) -> Splat:
    """Z-buffer splat of ``points (N, 3)`` (natural camera frame, metres) with ``colours``.

    ``magnification (N,)`` is how many natural pixels one source pixel spans at that point.
    Vectorised: one pass per footprint offset (9 for ``m < 2``), ``np.minimum.at`` as z-buffer.
    Pixels won by an ``occluder`` point (edge bands whose depth is not trusted) stay NaN.
    """
    if occluder is None:
        occluder = np.zeros(len(points), bool)
    w, h = size
    cx, cy = principal_point
    z = points[:, 2]
    front = z > 1e-6
    pts, col, mag, occ = points[front], colours[front], magnification[front], occluder[front]
    z = pts[:, 2]
    u = focal_px * pts[:, 0] / z + cx
    v = focal_px * pts[:, 1] / z + cy
    half = margin * np.maximum(0.5, 0.5 * mag)
    r = int(np.ceil(half.max(initial=0.5)))
    keep = (u > -r - 1) & (u < w + r) & (v > -r - 1) & (v < h + r)
    u, v, z, half, col, occ = u[keep], v[keep], z[keep], half[keep], col[keep], occ[keep]
    iu, iv = np.rint(u).astype(np.intp), np.rint(v).astype(np.intp)
    lin_all, z_all, src_all = [], [], []
    for dy in range(-r, r + 1):
        for dx in range(-r, r + 1):
            px, py = iu + dx, iv + dy
            ok = (np.abs(px - u) <= half) & (np.abs(py - v) <= half)
            ok &= (px >= 0) & (px < w) & (py >= 0) & (py < h)
            sel = np.flatnonzero(ok)
            lin_all.append(py[sel] * w + px[sel])
            z_all.append(z[sel])
            src_all.append(sel)
    lin = np.concatenate(lin_all)
    zz = np.concatenate(z_all)
    src = np.concatenate(src_all)
    zbuf = np.full(w * h, np.inf)
    np.minimum.at(zbuf, lin, zz)
    win = zz == zbuf[lin]  # the nearest point of each pixel (ties: any, same depth)
    rgb = np.zeros((w * h, 3), np.uint8)
    rgb[lin[win]] = col[src[win]]
    hidden = np.zeros(w * h, bool)
    hidden[lin[win & occ[src]]] = True
    hits = np.bincount(lin, minlength=w * h).astype(np.int32)
    depth = np.where(np.isfinite(zbuf) & ~hidden, zbuf, np.nan).astype(np.float32)
    return Splat(depth.reshape(h, w), rgb.reshape(h, w, 3), hits.reshape(h, w))


def _neighbours(depth: NDArray[np.float32]) -> NDArray[np.float32]:
    """``(H, W, 8)`` view of each pixel's 8 neighbours (NaN outside the image)."""
    pad = np.pad(depth, 1, constant_values=np.nan)
    win = sliding_window_view(pad, (3, 3)).reshape(*depth.shape, 9)
    return np.delete(win, 4, axis=2)


def remove_cracks(depth: NDArray[np.float32], tolerance: float = 0.03) -> NDArray[np.float32]:
    """Invalidate background seen through one-pixel cracks of a nearer surface.

    A pixel at least 6 of whose 8 neighbours are nearer by more than ``tolerance`` (relative)
    cannot be visible from the natural view: a real background pixel beside an edge has at most
    about half its neighbours on the nearer side.
    """
    nb = _neighbours(depth)
    with np.errstate(invalid="ignore"):
        nearer = (nb < depth[..., None] * (1.0 - tolerance)).sum(axis=2)
    return np.where(nearer >= 6, np.float32(np.nan), depth)


def fill_holes(
    depth: NDArray[np.float32], rgb: NDArray[np.uint8], tolerance: float = 0.01, min_valid: int = 5
) -> tuple[NDArray[np.float32], NDArray[np.uint8]]:
    """Fill single-pixel holes whose valid neighbours (>= ``min_valid`` of 8) agree within
    ``tolerance`` (relative spread): never across a depth edge, never into a large gap."""
    nb = _neighbours(depth)
    valid = np.isfinite(nb)
    n = valid.sum(axis=2)
    hole = ~np.isfinite(depth) & (n >= min_valid)
    if not hole.any():
        return depth, rgb
    sub = nb[hole]
    with np.errstate(invalid="ignore", all="ignore"):
        lo, hi = np.nanmin(sub, axis=1), np.nanmax(sub, axis=1)
        mean = np.nanmean(sub, axis=1)
    ok = hi <= lo * (1.0 + tolerance)
    ys, xs = np.nonzero(hole)
    ys, xs, mean = ys[ok], xs[ok], mean[ok]
    out_d = depth.copy()
    out_d[ys, xs] = mean.astype(np.float32)
    # Colour of a filled pixel: mean of the 3x3 colours of valid neighbours.
    pad = np.pad(rgb.astype(np.float32), ((1, 1), (1, 1), (0, 0)))
    vpad = np.pad(np.isfinite(depth), 1).astype(np.float32)
    acc = np.zeros((len(ys), 3), np.float32)
    cnt = np.zeros(len(ys), np.float32)
    for dy in range(3):
        for dx in range(3):
            wgt = vpad[ys + dy, xs + dx]
            acc += pad[ys + dy, xs + dx] * wgt[:, None]
            cnt += wgt
    out_rgb = rgb.copy()
    out_rgb[ys, xs] = np.clip(acc / np.maximum(cnt, 1)[:, None] + 0.5, 0, 255).astype(np.uint8)
    return out_d, out_rgb
