"""Synthetic micro-image images straight from the exact disparity mapping (no ray tracing).

A fronto-parallel plane at virtual depth ``v`` seen through the micro-image centred at ``c_j``:
the pixel at ``p`` shows the natural-frame point ``X = c_j + (p - c_j) / k(v)``
(``k`` = :meth:`Camera.disparity_px` per pixel of baseline), so two micro-images match exactly as
the geometric method assumes. The texture is laid out in *micro-image pixels* (``T(k X)``), so
its sharpness on the sensor does not depend on ``v``. Used by the tests and the benchmark to
exercise the matcher independently of the renderer.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from ..grid import MicrolensGrid, hex_round
from ..optics import Camera


def smooth_texture(
    shape: tuple[int, int], feature_px: float = 2.0, seed: int = 0, contrast: float = 1.0
) -> NDArray[np.float64]:
    """Gaussian-filtered white noise, mean 0.5, standard deviation ``0.15 * contrast``."""
    rng = np.random.Generator(np.random.PCG64(seed))
    t = ndimage.gaussian_filter(rng.standard_normal(shape), 0.5 * feature_px, mode="wrap")
    t = (t - t.mean()) / (t.std() + 1e-12)
    return 0.5 + 0.15 * contrast * t


def synthetic_plane_image(
    camera: Camera,
    grid: MicrolensGrid,
    v: float | Callable[[NDArray[np.float64]], NDArray[np.float64]],
    *,
    feature_px: float = 2.0,
    contrast: float = 1.0,
    noise: float = 0.0,
    seed: int = 0,
    radius_px: float | None = None,
) -> NDArray[np.float32]:
    """``(H, W)`` float32 devignetted luminance of a textured plane at virtual depth ``v``.

    ``v`` may also be a function of the micro-image centres ``(n, 2)`` giving each lens its own
    plane (piecewise scenes for timing; neighbours across a depth step do not agree). Pixels
    farther than ``radius_px`` (default :attr:`Camera.micro_image_radius_px`) from their
    micro-image centre are 0; ``noise`` adds Gaussian noise of that standard deviation inside.
    """
    w, h = grid.image_size
    r = camera.micro_image_radius_px if radius_px is None else float(radius_px)
    yy, xx = np.mgrid[0:h, 0:w]
    p = np.stack([xx.ravel(), yy.ravel()], axis=1).astype(np.float64)
    # Nearest micro-image centre, lenses just off the image included (as the renderer does).
    c = grid.axial_to_xy(hex_round(grid.xy_to_axial(p)))
    u = p - c
    inside = np.hypot(u[:, 0], u[:, 1]) < r
    vv = v(c) if callable(v) else np.full(len(c), float(v))
    k = camera.disparity_px(vv, 1.0)[:, None]
    pos = k * c + u  # T(k X) with X = c + u / k
    pad = int(np.ceil(r)) + 8
    lo = pos.min(axis=0) - pad
    hi = pos.max(axis=0) - lo
    size = (int(np.ceil(hi[1])) + pad, int(np.ceil(hi[0])) + pad)
    tex = smooth_texture(size, feature_px, seed, contrast)
    vals = ndimage.map_coordinates(tex, [pos[:, 1] - lo[1], pos[:, 0] - lo[0]], order=3,
                                   mode="wrap")
    if noise > 0:
        rng = np.random.Generator(np.random.PCG64(seed + 1))
        vals = vals + noise * rng.standard_normal(vals.shape)
    out = np.where(inside, vals, 0.0)
    return out.reshape(h, w).astype(np.float32)
