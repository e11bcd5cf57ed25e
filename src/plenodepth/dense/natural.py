"""Natural (total-focus) image synthesis from the raw plenoptic image.

The natural frame (see :mod:`plenodepth.capture`) shows at pixel ``p`` the scene point on the
line from the main-lens centre through sensor point ``p``. That point's main-lens image lies on
the same line at virtual depth ``v``; microlens ``j`` (micro-image centre ``c_j``) images it at
raw position

    r = c_j + (p - c_j) k(v),     k(v) = (D + v B) / (v (D + B))  (~ 1 / v)

(the same factor as :meth:`plenodepth.optics.Camera.disparity_px`). So every micro-image holds a
patch of the natural image, demagnified by ``k(v_j)`` about its centre: the Lumsdaine-Georgiev
full-resolution rendering, with the patch size set by that lens's virtual depth. A natural pixel
is seen by every lens whose micro-image disc contains its ``r``; we blend the nearest 19 lenses
(centre, rings 1 and 2) with a smooth window over the disc and a weight favouring the lens type
that sees ``v`` sharply, as the multi-focus design intends.

Everything runs as 19 full-image remaps (one per candidate slot), not per lens or per pixel.
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

from ..grid import RING1_OFFSETS, RING2_OFFSETS, MicrolensGrid, hex_round
from ..optics import Camera

_CANDIDATES = np.concatenate([np.zeros((1, 2), np.int64), RING1_OFFSETS, RING2_OFFSETS])


def fill_virtual_depth(
    grid: MicrolensGrid, v: NDArray[np.floating], valid: NDArray[np.bool_], iterations: int = 8
) -> NDArray[np.float64]:
    """Per-lens virtual depth with gaps filled from ring-1 neighbours (then the global median).

    Lenses without a trusted estimate (weak texture) still need a patch size; their neighbours'
    median is the best local guess.
    """
    v = np.where(valid & np.isfinite(v), v, np.nan).astype(np.float64)
    if not np.any(np.isfinite(v)):
        return np.full(len(v), 2.5)
    nb = grid.neighbours(1)
    for _ in range(iterations):
        missing = ~np.isfinite(v)
        if not missing.any():
            break
        vals = np.where(nb >= 0, v[np.where(nb >= 0, nb, 0)], np.nan)[missing]
        # Median of the finite neighbours; rows with none stay NaN for the next pass.
        vals = np.sort(vals, axis=1)  # NaNs sort last
        count = np.sum(np.isfinite(vals), axis=1)
        rows = np.arange(len(vals))
        lo = vals[rows, np.maximum((count - 1) // 2, 0)]
        hi = vals[rows, np.maximum(count // 2, 0)]
        v[missing] = np.where(count > 0, 0.5 * (lo + hi), np.nan)
    return np.where(np.isfinite(v), v, np.nanmedian(v))


def render_natural(
    image: NDArray[np.floating],
    grid: MicrolensGrid,
    camera: Camera,
    lens_virtual_depth: NDArray[np.floating],
    border_px: float | None = None,
    focus_sigma_px: float = 1.0,
) -> NDArray[np.float32]:
    """Total-focus image ``(H, W, 3)`` float32 from a devignetted RGB raw ``(H, W, 3)``.

    ``lens_virtual_depth`` is one virtual depth per grid lens (fill gaps first with
    :func:`fill_virtual_depth`). ``border_px`` is the micro-image rim to ignore (default: the
    grid's ``lens_border_px`` + 1 px, since the rim is vignetted and mixes with the gap).
    Pixels no lens sees come out as 0.
    """
    img = np.ascontiguousarray(image, dtype=np.float32)
    h, w = img.shape[:2]
    d_mm, b_mm = camera.mla_distance_mm, camera.sensor_distance_mm
    v = np.asarray(lens_virtual_depth, dtype=np.float64)
    k_lens = ((d_mm + v * b_mm) / (v * (d_mm + b_mm))).astype(np.float32)
    border = (grid.lens_border_px + 1.0) if border_px is None else border_px
    radius = float(camera.micro_image_radius_px - border)
    blur = camera.blur_radius_px(v, grid.types).astype(np.float32)
    # Sharpness weight with a floor, so a wrongly typed or unknown v never leaves a hole.
    sharp = (0.05 + np.exp(-0.5 * (blur / focus_sigma_px) ** 2)).astype(np.float32)

    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    nearest = hex_round(grid.xy_to_axial(np.stack([xs.ravel(), ys.ravel()], axis=1)))
    centres = grid.centres.astype(np.float32)
    acc = np.zeros((h, w, 3), np.float32)
    wsum = np.zeros((h, w), np.float32)
    for offset in _CANDIDATES:
        idx = grid.index_of(nearest + offset).reshape(h, w)
        ok = idx >= 0
        j = np.where(ok, idx, 0)
        cx, cy = centres[j, 0], centres[j, 1]
        k = k_lens[j]
        rx = cx + (xs - cx) * k
        ry = cy + (ys - cy) * k
        dist = np.hypot(rx - cx, ry - cy)
        u = dist / radius
        weight = np.where(ok & (u < 1.0), (1.0 - u * u) ** 2, 0.0).astype(np.float32)
        weight *= sharp[j]
        if not weight.any():
            continue
        sample = cv2.remap(img, rx, ry, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        acc += sample * weight[..., None]
        wsum += weight
    out = np.zeros_like(acc)
    seen = wsum > 1e-6
    out[seen] = acc[seen] / wsum[seen, None]
    return out


def psnr(a: NDArray[np.floating], b: NDArray[np.floating], peak: float = 1.0) -> float:
    """Peak signal-to-noise ratio in dB."""
    mse = float(np.mean((np.asarray(a, np.float64) - np.asarray(b, np.float64)) ** 2))
    return float("inf") if mse == 0 else 10.0 * np.log10(peak * peak / mse)
