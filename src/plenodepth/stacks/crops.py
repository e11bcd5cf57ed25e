"""Micro-image crops, flower stacks, per-stack depth targets and texture scores.

Canonical pitch
---------------
Every flower stack is resampled to one **canonical micro-image pitch**,
:data:`CANONICAL_PITCH_PX` = 23.5 px (the r5-like camera's), whatever the camera: crop pixel
``(i, j)`` of a lens with centre ``c`` and native pitch ``mu`` holds the image at
``c + s (i - h, j - h)``, ``s = mu / 23.5`` source pixels per stack pixel. The alternative, crops
whose size grows with the pitch (37 px for a 38.37 px R29), was rejected:

- a network shared across cameras needs camera-independent inputs. A point at virtual depth
  ``v`` moves by ``~mu / v`` px between neighbours, so at the canonical pitch the disparity in
  stack pixels is ``~23.5 / v`` on every camera (exactly ``23.5 (D + vB) / (v (D + B))``) and
  the lattice offsets of the members, the disc radii and the depth cues are the same numbers;
  crops that scale would give each pitch its own input size and disparity scale, i.e. its own
  network;
- the shipped r5-like weights keep working unchanged: pitches within
  :data:`CANONICAL_PITCH_RTOL` of 23.5 px (r5-like: 23.499 px) are cropped natively, so those
  stacks are the very same bytes as before (the 0.004 % pitch mismatch moves a crop's edge by
  0.0005 px, far below the 0.1 px disparity yardstick);
- compute and storage stay per stack 23 x 23 px for every camera.

Downsampling (``s > 1``, e.g. r29-like ``s`` = 1.633) is anti-aliased by a Gaussian prefilter
of ``sigma = 0.5 sqrt(s^2 - 1)`` source px (:func:`antialias_sigma`): it adds the variance that
makes the blur of one native pixel plus bilinear interpolation (box 1/12 + mean bilinear 1/6
px^2) equal to that of the same two at the canonical pitch, i.e. the stack looks as if the
optical image had been sampled by 23.5-px-pitch pixels, and it removes what the coarser grid
cannot represent (gain 0.46 at the canonical Nyquist frequency). Upsampling (``s < 1``, r12-a
0.992) is plain bilinear. Prefilter and bilinear weights fold into one separable 1-D kernel per
crop row and column, so a crop is ``W_y @ window @ W_x^T`` with one window gathered per lens
(vectorised over lenses, no loop per lens); it equals ``scipy.ndimage.gaussian_filter`` (same
truncation) followed by ``map_coordinates(order=1)`` at the exact positions.

Crops
-----
A crop of size ``S`` (odd, default 23) around a micro-image centre ``(x, y)`` holds the image at
``(x + s (i - h), y + s (j - h))`` for ``i, j = 0..S-1``, ``h = (S - 1) / 2``: its centre pixel
``[h, h]`` sits on the micro-image centre (``s = 1`` in :func:`extract_crops` unless given).
Centres are sub-pixel, so at ``s = 1`` there are two ways to read it:

- ``"bilinear"`` (default): resample at the exact positions. Every crop's centre pixel lies exactly
  on its micro-image centre, so the offset between neighbouring crops is the true lattice offset
  and a disparity the network reads off a flower stack means the same for every lens. The cost is
  a slight, position-dependent blur (largest at half-pixel offsets).
- ``"nearest"``: snap the centre to the nearest pixel, no resampling. Sharp, but each crop is
  shifted by up to 0.5 px per axis, and two neighbours by up to 1 px relative to each other:
  at the one-pitch baseline of the r5-like camera 0.1 px of disparity is already 19 mm at 1 m.
  Only at the native pitch (a resampled crop is bilinear by construction).

Because every pixel of one crop shares the same fractional offset, bilinear resampling at
``s = 1`` is one gather of ``(S + 1)^2`` windows plus two per-lens linear blends, all vectorised.

Flower stacks
-------------
``stacks[n, 3k:3k+3]`` is the RGB crop around member ``k`` of stack ``n``: ``k = 0`` the centre
lens, then ring 1 and ring 2 in the documented ``MicrolensGrid.stack_members`` order. Every lens
crop is gathered once and the stacks index that crop array (no re-sampling per member).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from functools import cached_property
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view
from numpy.typing import NDArray
from scipy import ndimage

from ..colour import LUMA
from ..grid import MicrolensGrid
from .demosaic import DemosaicMethod, demosaic, devignette, white_level

if TYPE_CHECKING:
    from ..capture import Capture

Sampling = Literal["bilinear", "nearest"]

DEFAULT_SIZE = 23
DEFAULT_SAMPLING: Sampling = "bilinear"
#: Micro-image pitch [px] of every flower stack (module docs): the r5-like camera's 23.5 px.
CANONICAL_PITCH_PX = 23.5
#: Native pitches within this relative distance of the canonical one are cropped without
#: resampling (the crop's edge moves by at most ``11 x 1e-3`` = 0.011 px).
CANONICAL_PITCH_RTOL = 1e-3
#: Gaussian prefilter support in standard deviations (as ``scipy.ndimage.gaussian_filter``).
_TRUNCATE = 4.0
#: Lenses blended per chunk: keeps the float32 temporaries in cache (about 2x faster).
_CHUNK = 256
#: Fallback texture threshold for the sparse-depth filter (keep stacks scoring at least this):
#: the 99th percentile of :func:`texture_score` on flat (uniform) micro-images rendered by the
#: r5-like simulator with its default sensor noise (0.0136 at 50 % grey, 0.0151 at 10 % grey).
#: It only rejects noise-only micro-images; a trained model's card should set its own.
DEFAULT_TEXTURE_THRESHOLD = 0.015


def _check_size(size: int) -> int:
    size = int(size)
    if size < 3 or size % 2 == 0:
        raise ValueError(f"crop size must be odd and >= 3 (a centre pixel), got {size}")
    return size


def _check_sampling(sampling: str) -> None:
    if sampling not in ("bilinear", "nearest"):
        raise ValueError(f"sampling must be 'bilinear' or 'nearest', got {sampling!r}")


def stack_scale(pitch_px: float, target_pitch_px: float | None = CANONICAL_PITCH_PX) -> float:
    """Source pixels per stack pixel for micro-images of native pitch ``pitch_px`` resampled to
    ``target_pitch_px`` (``None``: native, 1.0). Exactly 1.0 within :data:`CANONICAL_PITCH_RTOL`
    of the target, so such cameras (r5-like) are cropped without resampling."""
    if target_pitch_px is None:
        return 1.0
    if not (np.isfinite(target_pitch_px) and target_pitch_px > 0):
        raise ValueError(f"target pitch must be > 0 px, got {target_pitch_px}")
    scale = float(pitch_px) / float(target_pitch_px)
    return 1.0 if abs(scale - 1.0) <= CANONICAL_PITCH_RTOL else scale


def antialias_sigma(scale: float) -> float:
    """Gaussian prefilter [source px] for resampling by ``scale`` source px per output px:
    ``0.5 sqrt(scale^2 - 1)`` when downsampling, 0 otherwise (module docs)."""
    return 0.5 * float(np.sqrt(scale * scale - 1.0)) if scale > 1.0 else 0.0


def crop_footprint(size: int = DEFAULT_SIZE, scale: float = 1.0) -> int:
    """Odd side [source px] of the square around a micro-image centre that holds every pixel a
    ``size`` crop at ``scale`` reads (``size`` itself at ``scale`` 1, as
    :meth:`MicrolensGrid.crop_inside` counts it): select lenses with
    ``grid.crop_inside(crop_footprint(size, scale))``."""
    size = _check_size(size)
    if scale == 1.0:
        return size
    radius = int(_TRUNCATE * antialias_sigma(scale) + 0.5)
    return 2 * int(np.ceil((size - 1) / 2 * scale + radius + 1)) + 1


def channels_per_lens(rings: int) -> int:
    """Lenses in a flower stack of ``rings`` rings: 1, 7 or 19."""
    return {0: 1, 1: 7, 2: 19}[rings]


# --------------------------------------------------------------------------- crops
def _origins(
    centres: NDArray[Any], size: int, shape: tuple[int, int], sampling: Sampling
) -> tuple[NDArray[np.intp], NDArray[np.intp], NDArray[np.float32], NDArray[np.float32]]:
    """Top-left window corners (x, y) and fractional weights of every crop."""
    h = (size - 1) // 2
    height, width = shape
    c = np.asarray(centres, dtype=np.float64)
    if c.ndim != 2 or c.shape[1] != 2:
        raise ValueError(f"centres must be (N, 2) (x, y), got shape {c.shape}")
    if sampling == "nearest":
        x0 = np.floor(c[:, 0] + 0.5).astype(np.intp)
        y0 = np.floor(c[:, 1] + 0.5).astype(np.intp)
        zero = np.zeros(len(c), dtype=np.float32)
        ox, oy, fx, fy = x0 - h, y0 - h, zero, zero
        hi_x, hi_y = width - size, height - size
    else:
        # A centre exactly on the last valid integer keeps weight 1 on the second sample, so
        # the (S + 1)-wide window never reaches past the image.
        x0 = np.minimum(np.floor(c[:, 0]).astype(np.intp), width - 2 - h)
        y0 = np.minimum(np.floor(c[:, 1]).astype(np.intp), height - 2 - h)
        fx = (c[:, 0] - x0).astype(np.float32)
        fy = (c[:, 1] - y0).astype(np.float32)
        ox, oy = x0 - h, y0 - h
        hi_x, hi_y = width - size - 1, height - size - 1
    bad = (ox < 0) | (oy < 0) | (ox > hi_x) | (oy > hi_y) | ~np.isfinite(c).all(axis=1)
    if np.any(bad):
        raise ValueError(
            f"{int(bad.sum())} of {len(c)} crops of size {size} reach outside the "
            f"{width}x{height} image (first at centre {c[np.argmax(bad)].tolist()}); select "
            "lenses with MicrolensGrid.crop_inside / stack_inside first"
        )
    return ox, oy, fx, fy


def extract_crops(
    image: NDArray[Any],
    centres: NDArray[Any],
    size: int = DEFAULT_SIZE,
    sampling: Sampling = DEFAULT_SAMPLING,
    scale: float = 1.0,
) -> NDArray[Any]:
    """``(N, C, S, S)`` crops of an ``(H, W)`` or ``(H, W, C)`` image around ``centres`` (N, 2).

    ``scale`` is the step between crop pixels in image pixels (1: native; see
    :func:`stack_scale` for the canonical pitch), anti-aliased when above 1; only ``"bilinear"``
    resamples. dtype: uint8 in -> uint8 out (bilinear values rounded); any float in -> float32
    out; other integer types are kept for ``"nearest"`` and become float32 for ``"bilinear"``.
    Every crop must lie inside the image (else ValueError).
    """
    size = _check_size(size)
    _check_sampling(sampling)
    scale = float(scale)
    if not (np.isfinite(scale) and scale > 0):
        raise ValueError(f"crop scale must be > 0, got {scale}")
    if scale != 1.0 and sampling != "bilinear":
        raise ValueError(
            f"sampling {sampling!r} reads native pixels but these crops are resampled by "
            f"{scale:.4g}; use 'bilinear', or native stacks (target_pitch_px=None)"
        )
    img = image[..., None] if image.ndim == 2 else image
    if img.ndim != 3:
        raise ValueError(f"image must be (H, W) or (H, W, C), got shape {image.shape}")
    if np.issubdtype(img.dtype, np.floating) and img.dtype != np.float32:
        img = img.astype(np.float32)
    if scale != 1.0:
        return _resampled_crops(img, centres, size, scale)
    ox, oy, fx, fy = _origins(centres, size, img.shape[:2], sampling)
    n, ch = len(ox), img.shape[2]
    if sampling == "nearest":
        windows = sliding_window_view(img, (size, size), axis=(0, 1))  # (H', W', C, S, S)
        # The gather copies whole crop rows (fast); the result is a channels-first view of a
        # channels-last buffer, made contiguous once.
        return np.ascontiguousarray(windows[oy, ox])
    out_dtype = np.uint8 if img.dtype == np.uint8 else np.float32
    out = np.empty((n, ch, size, size), dtype=out_dtype)
    windows = sliding_window_view(img, (size + 1, size + 1), axis=(0, 1))
    for s in range(0, n, _CHUNK):
        e = min(n, s + _CHUNK)
        a = windows[oy[s:e], ox[s:e]].transpose(0, 2, 3, 1)  # (n, S+1, S+1, C), contiguous
        a = a.astype(np.float32, copy=False)
        wx = fx[s:e, None, None, None]
        wy = fy[s:e, None, None, None]
        # (1 - f) a0 + f a1 rather than a0 + f (a1 - a0): exact at f = 0 and at f = 1.
        tx = a[:, :, :-1] * (1.0 - wx)
        tx += a[:, :, 1:] * wx
        blended = tx[:, :-1] * (1.0 - wy)
        blended += tx[:, 1:] * wy
        if out_dtype == np.uint8:
            blended += np.float32(0.5)  # round half up; a convex blend of uint8 stays in range
        out[s:e] = blended.transpose(0, 3, 1, 2)
    return out


def _kernel_matrices(
    local: NDArray[np.float64], taps: NDArray[np.float64], n_win: int
) -> NDArray[np.float32]:
    """``(n, S, n_win)`` 1-D weights of bilinear interpolation at window-local positions
    ``local`` (n, S) of an image prefiltered by the centred kernel ``taps`` (2 r + 1 values).

    Interpolating the prefiltered samples ``sum_k g(k - m) img[m]`` linearly at ``p`` weights
    sample ``m`` by the linear interpolant of ``g`` at ``p - m``: one ``np.interp``.
    """
    rad = (len(taps) - 1) // 2
    xp = np.arange(-rad - 1, rad + 2, dtype=np.float64)
    fp = np.concatenate([[0.0], taps, [0.0]])
    d = local[..., None] - np.arange(n_win, dtype=np.float64)
    return np.interp(d, xp, fp).astype(np.float32)


def _resampled_crops(
    img: NDArray[Any], centres: NDArray[Any], size: int, scale: float
) -> NDArray[Any]:
    """Crops at ``c + scale (i - h, j - h)``: Gaussian prefilter (:func:`antialias_sigma`) and
    bilinear interpolation as one separable kernel, ``W_y @ window @ W_x^T`` per lens."""
    c = np.asarray(centres, dtype=np.float64)
    if c.ndim != 2 or c.shape[1] != 2:
        raise ValueError(f"centres must be (N, 2) (x, y), got shape {c.shape}")
    height, width, ch = img.shape
    sigma = antialias_sigma(scale)
    rad = int(_TRUNCATE * sigma + 0.5)
    if rad > 0:
        x = np.arange(-rad, rad + 1, dtype=np.float64)
        taps = np.exp(-0.5 * (x / sigma) ** 2)
        taps /= taps.sum()
    else:
        taps = np.ones(1)
    h = (size - 1) / 2.0
    t = (np.arange(size) - h) * scale  # crop pixel offsets in image pixels
    n_win = int(np.floor(2 * h * scale)) + 3 + 2 * rad
    ox = np.floor(c[:, 0] + t[0]).astype(np.intp) - rad
    oy = np.floor(c[:, 1] + t[0]).astype(np.intp) - rad
    bad = ~np.isfinite(c).all(axis=1)
    bad |= (ox < 0) | (oy < 0) | (ox + n_win > width) | (oy + n_win > height)
    if np.any(bad):
        raise ValueError(
            f"{int(bad.sum())} of {len(c)} crops of size {size} at scale {scale:.4g} reach "
            f"outside the {width}x{height} image (first at centre "
            f"{c[np.argmax(bad)].tolist()}); select lenses with MicrolensGrid.crop_inside("
            "crop_footprint(size, scale)) / stack_lenses first"
        )
    out_dtype = np.uint8 if img.dtype == np.uint8 else np.float32
    out = np.empty((len(c), ch, size, size), dtype=out_dtype)
    windows = sliding_window_view(img, (n_win, n_win), axis=(0, 1))  # (H', W', C, n, n)
    for s in range(0, len(c), _CHUNK):
        e = min(len(c), s + _CHUNK)
        wy = _kernel_matrices(c[s:e, 1, None] + t[None] - oy[s:e, None], taps, n_win)
        wx = _kernel_matrices(c[s:e, 0, None] + t[None] - ox[s:e, None], taps, n_win)
        # Gather channels-last (whole window rows, fast), then make channels-first once.
        win = windows[oy[s:e], ox[s:e]].transpose(0, 2, 3, 1).astype(np.float32, copy=False)
        win = np.ascontiguousarray(win.transpose(0, 3, 1, 2))  # (n, C, rows, cols)
        blended = np.matmul(np.matmul(wy[:, None], win), wx[:, None].transpose(0, 1, 3, 2))
        if out_dtype == np.uint8:
            blended = np.clip(blended + np.float32(0.5), 0, 255.5)  # round half up
        out[s:e] = blended
    return out


def crop_centre_offsets(
    centres: NDArray[Any], sampling: Sampling = DEFAULT_SAMPLING
) -> NDArray[np.float64]:
    """``(N, 2)`` position of each crop's centre pixel minus the micro-image centre, in px."""
    _check_sampling(sampling)
    c = np.asarray(centres, dtype=np.float64)
    if sampling == "bilinear":
        return np.zeros_like(c)
    return np.floor(c + 0.5) - c


# --------------------------------------------------------------------------- flower stacks
def stack_lenses(
    grid: MicrolensGrid,
    rings: int = 1,
    size: int = DEFAULT_SIZE,
    target_pitch_px: float | None = CANONICAL_PITCH_PX,
) -> NDArray[np.intp]:
    """Indices of the lenses whose whole flower stack (each member's :func:`crop_footprint`
    at the grid's :func:`stack_scale`) lies inside the image."""
    footprint = crop_footprint(size, stack_scale(grid.pitch_px, target_pitch_px))
    return np.flatnonzero(grid.stack_inside(footprint, rings)).astype(np.intp)


def _check_image_grid(image: NDArray[Any], grid: MicrolensGrid, what: str) -> None:
    h, w = image.shape[:2]
    if grid.image_size != (w, h):
        raise ValueError(f"{what} is {w}x{h} but the grid is for {grid.image_size[0]}x"
                         f"{grid.image_size[1]} images")


def flower_crops(
    image: NDArray[Any],
    grid: MicrolensGrid,
    rings: int = 1,
    size: int = DEFAULT_SIZE,
    sampling: Sampling = DEFAULT_SAMPLING,
    lens_index: NDArray[np.intp] | None = None,
    target_pitch_px: float | None = CANONICAL_PITCH_PX,
) -> tuple[NDArray[Any], NDArray[np.intp], NDArray[np.intp]]:
    """The flower stacks around ``lens_index`` as ``(crops, members, lens_index)``, unassembled.

    ``crops`` ``(M, 3, S, S)`` holds every lens that any stack needs, once; ``members`` ``(N, K)``
    are rows of ``crops`` (member ``k`` of stack ``n``, in :meth:`MicrolensGrid.stack_members`
    order). A full-sensor r5-like shot's assembled stacks take 364 MB of float32 that each
    neighbour repeats seven times; inference assembles a few hundred at a time instead
    (:func:`gather_stacks`), and :func:`flower_stacks` assembles them all. Arguments as there.
    """
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"flower stacks need an (H, W, 3) RGB image, got shape {image.shape}")
    _check_image_grid(image, grid, "image")
    if rings not in (0, 1, 2):
        raise ValueError(f"rings must be 0, 1 or 2, got {rings}")
    if lens_index is None:
        lens_index = stack_lenses(grid, rings, size, target_pitch_px)
    lens_index = np.asarray(lens_index, dtype=np.intp)
    members = grid.stack_members(rings)[lens_index]  # (N, K)
    if np.any(members < 0):
        raise ValueError("some requested stacks have members off the image; use stack_lenses")
    needed, position = np.unique(members, return_inverse=True)
    scale = stack_scale(grid.pitch_px, target_pitch_px)
    crops = extract_crops(image, grid.centres[needed], size, sampling, scale)  # each lens once
    return crops, position.reshape(members.shape).astype(np.intp), lens_index


def gather_stacks(
    crops: NDArray[Any],
    members: NDArray[np.intp],
    rows: NDArray[np.intp] | slice | None = None,
    out: NDArray[Any] | None = None,
) -> NDArray[Any]:
    """Assemble flower stacks ``(n, 3 K, S, S)`` from :func:`flower_crops`' output.

    ``rows`` picks stacks (default all); ``out``, when given, is a buffer of at least ``n``
    stacks of the crops' dtype that the result is a view of (inference reuses one, so no
    per-batch allocation or page faults).
    """
    pos = members if rows is None else members[rows]
    n, k = pos.shape
    item = crops.shape[1:]
    if out is None:
        buf = np.empty((n, k, *item), dtype=crops.dtype)
    else:
        if out.dtype != crops.dtype or len(out) < n or out[0].size != k * crops[0].size:
            raise ValueError(f"stack buffer {out.shape} {out.dtype} cannot hold {n} stacks "
                             f"of {k} x {item} {crops.dtype}")  # fmt: skip
        buf = out[:n].reshape(n, k, *item)
    # mode="clip" writes straight into the buffer (the default "raise" goes through a
    # temporary, twice the copying); the rows come from np.unique and are all valid.
    np.take(crops, pos, axis=0, out=buf, mode="clip")
    return buf.reshape(n, k * item[0], *item[1:])


def flower_stacks(
    image: NDArray[Any],
    grid: MicrolensGrid,
    rings: int = 1,
    size: int = DEFAULT_SIZE,
    sampling: Sampling = DEFAULT_SAMPLING,
    lens_index: NDArray[np.intp] | None = None,
    target_pitch_px: float | None = CANONICAL_PITCH_PX,
) -> tuple[NDArray[Any], NDArray[np.intp]]:
    """Flower stacks ``(N, 3 K, S, S)`` (K = 1, 7, 19 for rings 0, 1, 2) and their lens indices.

    ``image`` is ``(H, W, 3)`` RGB (channels-last) on the grid's pixel grid; stack ``n`` is built
    around lens ``lens_index[n]`` (default: :func:`stack_lenses`), whose micro-image centre is
    ``grid.centres[lens_index[n]]``. Crops are resampled to ``target_pitch_px`` (default the
    canonical pitch; ``None``: native pixels), see the module docs. dtype as for
    :func:`extract_crops`: uint8 stays uint8 (the on-disk format), float becomes float32.
    """
    crops, members, lens_index = flower_crops(
        image, grid, rings, size, sampling, lens_index, target_pitch_px
    )
    return gather_stacks(crops, members), lens_index


# --------------------------------------------------------------------------- targets
def stack_targets(
    depth_gt: NDArray[Any],
    grid: MicrolensGrid,
    lens_index: NDArray[np.intp],
    size: int = DEFAULT_SIZE,
    sampling: Sampling = DEFAULT_SAMPLING,
    target_pitch_px: float | None = CANONICAL_PITCH_PX,
) -> tuple[NDArray[np.float32], NDArray[np.bool_], NDArray[np.float32]]:
    """Depth targets of the stacks around ``lens_index``, sampled exactly like the crops
    (resampled to ``target_pitch_px`` as :func:`flower_stacks`).

    ``depth_gt`` is ``(H, W)`` metres in the natural frame, NaN (or non-positive) where unknown;
    it shares the sensor's pixel grid, so the crop of the depth map around a micro-image centre is
    that lens's target. Returns ``target (N, 1, S, S)`` float32 with unknowns set to 0, ``mask
    (N, 1, S, S)`` (True where every pixel the sample reads is known) and ``centre_depth (N,)``,
    the value at the micro-image centre (NaN where unknown). Bilinear depth mixes the two sides of
    a depth edge over one pixel; ``sampling="nearest"`` avoids that but is off-centre by <= 0.5 px.
    """
    if depth_gt.ndim != 2:
        raise ValueError(f"depth_gt must be (H, W), got shape {depth_gt.shape}")
    _check_image_grid(depth_gt, grid, "depth_gt")
    depth = depth_gt.astype(np.float32, copy=False)
    known = np.isfinite(depth) & (depth > 0)
    filled = np.where(known, depth, np.float32(0.0))
    centres = grid.centres[np.asarray(lens_index, dtype=np.intp)]
    both = np.stack([filled, known.astype(np.float32)], axis=-1)
    scale = stack_scale(grid.pitch_px, target_pitch_px)
    crops = extract_crops(both, centres, size, sampling, scale)  # (N, 2, S, S)
    target = crops[:, :1]
    # All contributing samples known <=> the blended indicator is 1 (up to rounding).
    mask = crops[:, 1:] > np.float32(1.0 - 1e-5)
    target = np.where(mask, target, np.float32(0.0))
    h = (size - 1) // 2
    centre = np.where(mask[:, 0, h, h], target[:, 0, h, h], np.float32(np.nan))
    return target, mask, centre.astype(np.float32)


# --------------------------------------------------------------------------- texture
def texture_score(
    crops: NDArray[Any],
    radius: float | None = None,
    eps: float = 0.02,
    ignore_zeros: bool = True,
    smooth_px: float = 0.7,
) -> NDArray[np.float32]:
    """Contrast-invariant texture of the centre crop of each stack, ``(N,)`` float32.

    ``crops`` is ``(N, C >= 3, S, S)`` (flower stacks or single crops; channels 0..2, the centre
    lens, are used) in any scale. The score is the RMS finite-difference gradient of the luma
    over pixel pairs inside a disc of ``radius`` px (default ``0.75 (S - 1) / 2``) around the
    crop centre, divided by the disc's mean luma plus ``eps`` (in units of full scale; keeps
    near-black noise from scoring high). The luma is first smoothed by a Gaussian of
    ``smooth_px`` (normalised over the valid pixels), which removes much more pixel noise than
    texture: on simulated flat micro-images it halves the noise floor. Pixels that are exactly 0
    are skipped when ``ignore_zeros`` (guided demosaicing writes 0 outside the micro-image), so
    the rim and gaps never count as texture. Unit: 1/px; ~0 for a flat micro-image.
    """
    if crops.ndim != 4 or crops.shape[1] < 3:
        raise ValueError(f"texture_score needs (N, C>=3, S, S) crops, got shape {crops.shape}")
    s = crops.shape[-1]
    scale = np.float32(1.0 / 255.0) if crops.dtype == np.uint8 else np.float32(1.0)
    rgb = crops[:, :3].astype(np.float32, copy=False)
    luma = np.einsum("ncij,c->nij", rgb, LUMA * scale, dtype=np.float32)
    half = (s - 1) / 2.0
    r = 0.75 * half if radius is None else float(radius)
    yy, xx = np.mgrid[0:s, 0:s].astype(np.float32) - np.float32(half)
    inside = (xx * xx + yy * yy) <= np.float32(r * r)
    nonzero = luma != 0 if ignore_zeros else np.ones(luma.shape, dtype=bool)
    if smooth_px > 0:
        sig = (0.0, float(smooth_px), float(smooth_px))
        weight = ndimage.gaussian_filter(nonzero.astype(np.float32), sig, mode="constant")
        smoothed = ndimage.gaussian_filter(luma * nonzero, sig, mode="constant")
        luma = np.divide(smoothed, weight, out=np.zeros_like(luma), where=weight > 1e-3)
    valid = inside[None] & nonzero
    pair_x = valid[:, :, 1:] & valid[:, :, :-1]
    pair_y = valid[:, 1:, :] & valid[:, :-1, :]
    gx = np.diff(luma, axis=2)
    gy = np.diff(luma, axis=1)
    energy = (np.where(pair_x, gx * gx, 0).sum(axis=(1, 2)) / np.maximum(pair_x.sum((1, 2)), 1)
              + np.where(pair_y, gy * gy, 0).sum(axis=(1, 2)) / np.maximum(pair_y.sum((1, 2)), 1))
    mean = np.where(valid, luma, 0).sum(axis=(1, 2)) / np.maximum(valid.sum(axis=(1, 2)), 1)
    return (np.sqrt(energy) / (mean + np.float32(eps))).astype(np.float32)


# --------------------------------------------------------------------------- capture -> stacks
def demosaic_capture(
    capture: Capture, method: DemosaicMethod = "auto", device: str | None = None
) -> NDArray[np.float32]:
    """The capture's raw image as float32 RGB in [0, 1], devignetted when it has a white image.

    Mosaics go through :func:`plenodepth.stacks.demosaic` (guided by the white image and the grid
    under ``"auto"``); an already-RGB raw is scaled by its white level and divided by an RGB white.
    A torch ``device`` other than the CPU (``"cuda"``) runs the guided demosaic's convolutions
    there (:func:`plenodepth.stacks.demosaic.demosaic_guided_torch`).
    """
    raw = capture.raw
    grid = capture.grid
    if capture.bayer_pattern is None:
        rgb = raw.astype(np.float32) * np.float32(1.0 / white_level(raw.dtype, capture.bit_depth))
        if capture.white is not None:
            rgb = devignette(rgb, capture.white)
        return rgb
    if device is not None and method in ("auto", "guided"):
        from ..dense.natural import _on_accelerator

        if _on_accelerator(device):
            from .demosaic import demosaic_guided_torch

            return demosaic_guided_torch(raw, capture.white, grid, None, capture.bayer_pattern,
                                         capture.bit_depth, capture.white is not None,
                                         device=device)  # fmt: skip
    return demosaic(
        raw, capture.white, method, capture.bit_depth, pattern=capture.bayer_pattern, grid=grid
    )


@dataclass(frozen=True, eq=False)
class StackBatch:
    """Every flower stack of one capture, ready for the Microlens Depth Network.

    The stacks are kept unassembled (:func:`flower_crops`): ``crops`` ``(M, 3, S, S)`` (float32
    in [0, 1] or uint8), each lens once, and ``members`` ``(N, K)`` rows of ``crops``;
    :meth:`gather` assembles some, :attr:`stacks` all ``(N, 3 K, S, S)`` (built on first use).
    ``lens_index`` ``(N,)`` into the grid, ``centres`` ``(N, 2)`` micro-image centres (x, y) px,
    ``lens_types`` ``(N,)``, ``texture`` ``(N,)`` (:func:`texture_score` of the centre crop),
    ``image`` the demosaiced ``(H, W, 3)`` float32, ``scale`` the source pixels per stack pixel
    (:func:`stack_scale`; 1.0 = native crops).
    """

    crops: NDArray[Any]
    members: NDArray[np.intp]
    lens_index: NDArray[np.intp]
    centres: NDArray[np.float64]
    lens_types: NDArray[np.int64]
    texture: NDArray[np.float32]
    image: NDArray[np.float32]
    rings: int
    size: int
    sampling: Sampling
    scale: float = 1.0

    def __len__(self) -> int:
        return len(self.lens_index)

    @property
    def channels(self) -> int:
        """Input channels of one stack (3 K)."""
        return int(self.members.shape[1] * self.crops.shape[1])

    @cached_property
    def stacks(self) -> NDArray[Any]:
        """All stacks ``(N, 3 K, S, S)``, assembled once (training sets; inference gathers)."""
        return gather_stacks(self.crops, self.members)

    def gather(
        self, rows: NDArray[np.intp] | slice | None = None, out: NDArray[Any] | None = None
    ) -> NDArray[Any]:
        """Stacks ``rows`` (default all) ``(n, 3 K, S, S)``, into ``out`` if given
        (:func:`gather_stacks`)."""
        return gather_stacks(self.crops, self.members, rows, out)

    def batches(self, batch_size: int) -> Iterator[slice]:
        """Slices of at most ``batch_size`` stacks, in order (for chunked inference)."""
        for s in range(0, len(self), batch_size):
            yield slice(s, min(len(self), s + batch_size))


def to_uint8(x: NDArray[Any]) -> NDArray[np.uint8]:
    """Float in [0, 1] -> uint8 (round half up, clipped): the on-disk stack format.

    Works in chunks along the first axis so a full capture's float crops or stacks never need
    a float temporary of the same size.
    """
    out = np.empty(x.shape, dtype=np.uint8)
    flat_in = x.reshape(len(x), -1) if x.ndim > 1 else x.reshape(1, -1)
    flat_out = out.reshape(flat_in.shape)
    step = max(1, (1 << 22) // max(1, flat_in.shape[1]))
    for s in range(0, flat_in.shape[0], step):
        y = np.clip(flat_in[s : s + step], 0.0, 1.0).astype(np.float32, copy=False)
        y *= np.float32(255.0)
        y += np.float32(0.5)
        flat_out[s : s + step] = y  # float -> uint8 truncates: with the +0.5, rounds half up
    return out


def capture_stacks(
    capture: Capture,
    rings: int = 1,
    size: int = DEFAULT_SIZE,
    demosaic_method: DemosaicMethod = "auto",
    sampling: Sampling = DEFAULT_SAMPLING,
    dtype: type = np.float32,
    target_pitch_px: float | None = CANONICAL_PITCH_PX,
    image: NDArray[np.float32] | None = None,
) -> StackBatch:
    """Raw capture -> demosaiced image -> every complete flower stack, in one call.

    Stacks are resampled from the float image (to the canonical pitch unless
    ``target_pitch_px`` says otherwise); ``dtype=np.uint8`` quantises the result (so on-disk
    training stacks and float inference stacks differ only by that rounding). ``image``: the
    capture's :func:`demosaic_capture` output when the caller has it already.
    """
    if dtype not in (np.float32, np.uint8):
        raise ValueError(f"stack dtype must be float32 or uint8, got {dtype}")
    if image is None:
        image = demosaic_capture(capture, demosaic_method)
    grid = capture.grid
    crops, members, lens_index = flower_crops(
        image, grid, rings, size, sampling, target_pitch_px=target_pitch_px
    )
    texture = texture_score(crops[members[:, 0]])  # the centre lens of each stack
    if dtype == np.uint8:
        crops = to_uint8(crops)  # quantising each crop once equals quantising the stacks
    return StackBatch(
        crops=crops,
        members=members,
        lens_index=lens_index,
        centres=grid.centres[lens_index],
        lens_types=grid.types[lens_index],
        texture=texture,
        image=image,
        rings=rings,
        size=size,
        sampling=sampling,
        scale=stack_scale(grid.pitch_px, target_pitch_px),
    )
