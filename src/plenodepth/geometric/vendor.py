"""Raytrix-style virtual-depth images: conversion to metric depth and sampling at the lenses.

Encoding assumption
-------------------
Vendor software (e.g. Raytrix RxLive) exports the virtual depth ``v`` (unit ``B``, the MLA ->
sensor distance) per pixel. Floating-point images are taken to store ``v`` directly. Integer
images (8/16-bit PNG or TIFF) have no universal encoding, so the caller states it:
``v = offset + scale * stored``; e.g. ``scale=1e-3`` for a 16-bit image holding ``1000 v``.
Pixels whose stored value equals ``invalid`` (before scaling; ``None`` disables the test), that
are not finite, or whose ``v`` has no real object point (``v <= 0`` or ``D + v B <= F``) are
invalid (NaN). Metric depth is the thin-lens conversion :meth:`Camera.object_distance`.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..errors import PlenodepthError
from ..grid import MicrolensGrid
from ..optics import Camera


def decode_virtual_depth(
    vd_image: NDArray[Any],
    scale: float | None = None,
    invalid: float | None = 0,
    offset: float = 0.0,
) -> NDArray[np.float64]:
    """``(H, W)`` float64 virtual depth of a vendor image, NaN where invalid (module docs)."""
    img = np.asarray(vd_image)
    if img.ndim == 3:
        if img.shape[2] == 1 or np.all(img == img[..., :1]):
            img = img[..., 0]  # grey stored as RGB(A): all channels hold the same value
        else:
            raise PlenodepthError(
                f"virtual-depth image has {img.shape[2]} differing channels; pass the single "
                "depth channel (a colour-coded preview cannot be decoded)"
            )
    if img.ndim != 2:
        raise PlenodepthError(f"virtual-depth image must be (H, W), got shape {img.shape}")
    if np.issubdtype(img.dtype, np.floating):
        v = img.astype(np.float64)
        if scale is not None:
            v = offset + float(scale) * v
        elif offset:
            v = v + offset
    elif np.issubdtype(img.dtype, np.integer):
        if scale is None:
            raise PlenodepthError(
                f"virtual-depth image is {img.dtype}: pass scale (v = offset + scale * value), "
                "e.g. scale=1e-3 for an image holding 1000 v"
            )
        v = offset + float(scale) * img.astype(np.float64)
    else:
        raise PlenodepthError(f"virtual-depth image has unsupported dtype {img.dtype}")
    bad = ~np.isfinite(v) | (v <= 0)
    if invalid is not None:
        bad |= img == invalid
    return np.where(bad, np.nan, v)


def virtual_depth_image_to_metric(
    vd_image: NDArray[Any],
    camera: Camera,
    scale: float | None = None,
    invalid: float | None = 0,
    *,
    offset: float = 0.0,
) -> NDArray[np.float32]:
    """``(H, W)`` float32 metric depth [m] of a vendor virtual-depth image (NaN where invalid).

    See the module docstring for the encoding; ``z = camera.object_distance(v)``.
    """
    v = decode_virtual_depth(vd_image, scale, invalid, offset)
    with np.errstate(invalid="ignore"):
        return camera.object_distance(v).astype(np.float32)


def sample_virtual_depth_at_lenses(
    vd_image: NDArray[Any],
    grid: MicrolensGrid,
    window: int = 3,
    scale: float | None = None,
    invalid: float | None = 0,
    *,
    offset: float = 0.0,
) -> NDArray[np.float64]:
    """``(N,)`` virtual depth at every micro-image centre of ``grid``: the median of the valid
    pixels of a ``window`` x ``window`` neighbourhood of the nearest pixel (NaN if none).

    ``vd_image`` lies on the raw sensor grid (the vendor's per-pixel virtual depth).
    """
    if window < 1 or window % 2 == 0:
        raise ValueError(f"window must be odd and >= 1, got {window}")
    v = decode_virtual_depth(vd_image, scale, invalid, offset)
    h, w = v.shape
    if grid.image_size != (w, h):
        raise PlenodepthError(
            f"virtual-depth image is {w}x{h} but the grid is for {grid.image_size} images"
        )
    half = window // 2
    d = np.arange(-half, half + 1)
    c = np.rint(grid.centres).astype(np.intp)
    xs = c[:, 0][:, None, None] + d[None, None, :]
    ys = c[:, 1][:, None, None] + d[None, :, None]
    inside = (xs >= 0) & (xs < w) & (ys >= 0) & (ys < h)
    vals = np.where(inside, v[np.clip(ys, 0, h - 1), np.clip(xs, 0, w - 1)], np.nan)
    vals = vals.reshape(len(c), -1)
    # nanmedian without the all-NaN warning: sort (NaN last) and pick the middle valid entry.
    count = np.isfinite(vals).sum(axis=1)
    srt = np.sort(vals, axis=1)
    lo = np.clip((count - 1) // 2, 0, vals.shape[1] - 1)
    hi = np.clip(count // 2, 0, vals.shape[1] - 1)
    rows = np.arange(len(c))
    med = 0.5 * (srt[rows, lo] + srt[rows, hi])
    return np.where(count > 0, med, np.nan)
