"""Demosaicing of the Bayer raw image, plain (OpenCV) or white-image guided, and devignetting.

Output convention
-----------------
Every function returns an ``(H, W, 3)`` RGB image. By default it is float32 in ``[0, 1]``: DN
divided by the white level of the bit depth (``2**bit_depth - 1``; 12-bit raws -> 4095).
``keep_dtype=True`` returns the input dtype in the input's DN scale instead (rounded, clipped).

Devignetted images are *relative to the white image*, scaled per channel so that the brightest
part of each micro-image (the white's 99.5th percentile) keeps its raw level:
``out_c = raw_c / (white_c / peak_c) / white_level``. A scene point as bright as the white
(flat-field) target reads the same at a micro-image's centre and at its rim.

Guided demosaicing
------------------
Plain demosaicing interpolates across the dark gaps between micro-images, across the steep
vignetting fall-off at their rims and, where discs touch, across the seam into the neighbouring
micro-image. The guided variant is a normalised convolution per channel ``c`` and lens class
``k``::

    ratio_c = conv(raw * M_c * A_k, K_c) / conv(white * M_c * A_k, K_c)

with ``M_c`` the CFA sampling mask, ``A_k`` the pixels of the lens cells of class ``k`` (a
3-colouring of the hexagonal lattice: lenses of one class are sqrt(3) pitches apart, so a kernel
centred in one cell reads no other micro-image) and ``K_c`` the bilinear-demosaic kernel. The
white image weights every sample, so gaps count nothing and dark rim samples little; the ratio
raw/white is smooth where raw itself is steep, and dividing by the white devignettes. The result
is exact at a CFA sample of its own channel, written inside the disc mask (:func:`lens_mask`:
white above 20 % of its local maximum, strictly inside the lens cell, minus ``lens_border_px``)
and 0 elsewhere. Inside that mask every 3x3 window lies in one lens cell, so each channel is
computed as one plain convolution; only pixels of a custom mask whose window spans two classes,
and rim pixels that fall back to a 5x5 kernel, are convolved per class (a gather of their taps).
:func:`demosaic_guided_torch` runs the same on a torch device.

Measured (``benchmarks/bench_stacks.py``, tests; RMSE in fractions of full scale, 2 px rims):
on a synthetic plenoptic image with the r5-like disc radius, guided with the white's per-pixel
vignetting multiplied back in cuts the rim error ~4x (0.0096 vs 0.0413 for OpenCV). Devignetted,
OpenCV divided by the demosaiced white is the same normalised bilinear convolution minus the
cell separation, so both tie inside the mask (rim 0.0177 vs 0.0178); guided wins where discs
touch and the seams are kept (rim 0.0189 vs 0.0220, interior 0.0125 vs 0.0143). On the
project's simulator the two also tie on rims (devignetted 0.0301 vs 0.0306; guided ~10 % better
inside): its raw_rgb carries Monte Carlo vignetting noise at the rims (16 rays per pixel) that the
separately sampled white image cannot predict, so a flat scene's raw/white ratio scatters 4-9 %
there. Guided is the default: never worse, clean zeros outside the discs, and no cross-talk
between touching micro-images.
"""

from __future__ import annotations

import functools
from typing import Any, Literal

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from ..grid import MicrolensGrid, hex_round_axes

DemosaicMethod = Literal["auto", "opencv", "guided"]

#: OpenCV names Bayer patterns after the *second* row, so an RGGB sensor needs ``BayerBG``.
#: Each code below yields RGB order (verified in tests on mosaics with known colours).
_CV2_BAYER_TO_RGB: dict[str, int] = {
    "RGGB": cv2.COLOR_BayerBG2RGB,
    "BGGR": cv2.COLOR_BayerRG2RGB,
    "GRBG": cv2.COLOR_BayerGB2RGB,
    "GBRG": cv2.COLOR_BayerGR2RGB,
}

#: Bilinear-demosaic kernels (scale is irrelevant: normalised convolution divides it out).
_K_RB = np.array([[1, 2, 1], [2, 4, 2], [1, 2, 1]], dtype=np.float32)
_K_G = np.array([[0, 1, 0], [1, 4, 1], [0, 1, 0]], dtype=np.float32)
#: Wider fallback where the 3x3 window holds no sample of a channel inside the disc (rim pixels).
_K_WIDE = np.outer([1, 2, 3, 2, 1], [1, 2, 3, 2, 1]).astype(np.float32)

#: Percentile of a white image's samples taken as its per-channel peak (robust to hot pixels).
WHITE_PEAK_PERCENTILE = 99.5


def cv2_bayer_code(pattern: str = "RGGB") -> int:
    """The ``cv2.cvtColor`` code that turns a mosaic with this pattern into RGB."""
    try:
        return _CV2_BAYER_TO_RGB[pattern]
    except KeyError:
        raise ValueError(
            f"unknown Bayer pattern {pattern!r}; use one of {', '.join(_CV2_BAYER_TO_RGB)}"
        ) from None


def cfa_channels(shape: tuple[int, int], pattern: str = "RGGB") -> NDArray[np.uint8]:
    """``(H, W)`` map of the colour (0 R, 1 G, 2 B) each sensor pixel samples."""
    cv2_bayer_code(pattern)  # validates the name
    colour = {"R": 0, "G": 1, "B": 2}
    tile = np.array([[colour[pattern[0]], colour[pattern[1]]],
                     [colour[pattern[2]], colour[pattern[3]]]], dtype=np.uint8)  # fmt: skip
    h, w = shape
    return np.tile(tile, ((h + 1) // 2, (w + 1) // 2))[:h, :w]


def white_level(dtype: np.dtype[Any] | type, bit_depth: int | None = None) -> int:
    """Full-scale DN: ``2**bit_depth - 1``; default bit depth 8 for uint8 and 12 for uint16."""
    if bit_depth is None:
        bit_depth = 8 if np.dtype(dtype) == np.uint8 else 12
    if not 1 <= bit_depth <= 16:
        raise ValueError(f"bit_depth must be 1..16, got {bit_depth}")
    return (1 << bit_depth) - 1


def _check_mosaic(raw: NDArray[Any], name: str = "raw") -> None:
    if raw.ndim != 2:
        raise ValueError(f"{name}: expected a (H, W) Bayer mosaic, got shape {raw.shape}")
    if raw.dtype not in (np.uint8, np.uint16):
        raise ValueError(f"{name}: OpenCV demosaicing needs uint8 or uint16, got {raw.dtype}")


def _finish(rgb: NDArray[np.float32], level: int, keep_dtype: bool, dtype: Any) -> NDArray[Any]:
    """``rgb`` is in [0, 1]-ish float32; return it as float32 or in the input's DN scale."""
    if not keep_dtype:
        return rgb
    return np.clip(np.rint(rgb * np.float32(level)), 0, np.iinfo(dtype).max).astype(dtype)


def _cfa_sites(pattern: str) -> dict[int, list[tuple[int, int]]]:
    """``channel -> [(row0, col0), ...]`` offsets of its sites in the 2x2 tile."""
    tile = cfa_channels((2, 2), pattern)
    sites: dict[int, list[tuple[int, int]]] = {0: [], 1: [], 2: []}
    for r in range(2):
        for c in range(2):
            sites[int(tile[r, c])].append((r, c))
    return sites


def white_peaks(white: NDArray[Any], pattern: str = "RGGB") -> NDArray[np.float32]:
    """Per-channel (R, G, B) peak of a white mosaic: a high percentile of that channel's samples."""
    _check_mosaic(white, "white")
    peaks = np.empty(3, dtype=np.float32)
    for c, sites in _cfa_sites(pattern).items():
        samples = np.concatenate([white[r::2, q::2].ravel() for r, q in sites])
        peaks[c] = np.percentile(samples, WHITE_PEAK_PERCENTILE)
    if np.any(peaks <= 0):
        raise ValueError("white image is black in at least one colour channel")
    return peaks


def relative_vignetting(
    white: NDArray[Any], pattern: str = "RGGB", peaks: NDArray[np.float32] | None = None
) -> NDArray[np.float32]:
    """``(H, W)`` white image over its channel's peak: the vignetting at every sensor pixel.

    Vignetting is optical and colour-blind, so one mosaic sample per pixel gives it for all
    three channels; dividing by the channel's own peak removes the sensor's colour gains.
    """
    peaks = white_peaks(white, pattern) if peaks is None else peaks
    out = white.astype(np.float32)
    for c, sites in _cfa_sites(pattern).items():
        for r, q in sites:
            out[r::2, q::2] *= np.float32(1.0) / peaks[c]
    return out


# --------------------------------------------------------------------------- plain demosaicing
def demosaic_opencv(
    raw: NDArray[Any],
    pattern: str = "RGGB",
    bit_depth: int | None = None,
    keep_dtype: bool = False,
) -> NDArray[Any]:
    """OpenCV's bilinear demosaicing of a uint8/uint16 mosaic into RGB (see module docs)."""
    _check_mosaic(raw)
    rgb = cv2.cvtColor(raw, cv2_bayer_code(pattern))
    if keep_dtype:
        return rgb
    level = white_level(raw.dtype, bit_depth)
    return rgb.astype(np.float32) * np.float32(1.0 / level)


def devignette(
    rgb: NDArray[Any],
    white_rgb: NDArray[Any],
    min_fraction: float = 0.05,
) -> NDArray[np.float32]:
    """Divide an RGB image by a demosaiced white image, per channel relative to its peak.

    ``rgb`` and ``white_rgb`` are ``(H, W, 3)`` in the same scale (any dtype). Where the white is
    below ``min_fraction`` of its channel's peak the division would only amplify noise, so the
    output is 0 there. The result is float32 in the scale of ``rgb`` (see module docs).
    """
    if rgb.shape != white_rgb.shape or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"devignette needs two (H, W, 3) images, got {rgb.shape}, "
                         f"{white_rgb.shape}")
    w = white_rgb.astype(np.float32)
    peaks = np.percentile(w.reshape(-1, 3), WHITE_PEAK_PERCENTILE, axis=0).astype(np.float32)
    if np.any(peaks <= 0):
        raise ValueError("white image is black in at least one colour channel")
    rel = w / peaks
    ok = rel > np.float32(min_fraction)
    out = np.zeros(rgb.shape, dtype=np.float32)
    np.divide(rgb.astype(np.float32), rel, out=out, where=ok)
    return out


# --------------------------------------------------------------------------- lens masks
def lens_labels(grid: MicrolensGrid) -> NDArray[np.int32]:
    """``(H, W)`` index of the lens whose hexagonal cell holds each pixel (-1 if off-grid).

    Read-only and cached per grid (it costs ~0.7 s on a 2048 x 2048 sensor).
    """
    return _lens_labels_cached(grid)


@functools.lru_cache(maxsize=4)
def _lens_labels_cached(grid: MicrolensGrid) -> NDArray[np.int32]:
    w, h = grid.image_size
    labels = np.empty((h, w), dtype=np.int32)
    xs = np.arange(w, dtype=np.float64)
    if grid.has_distortion:
        step = max(1, (1 << 20) // w)  # rows per block: bounds the float64 temporaries
        for y in range(0, h, step):
            ys = np.arange(y, min(h, y + step), dtype=np.float64)
            xy = np.stack(np.broadcast_arrays(xs[None, :], ys[:, None]), axis=-1).reshape(-1, 2)
            labels[y : y + len(ys)] = grid.nearest_lens(xy).reshape(len(ys), w)
    else:
        _undistorted_labels(grid, labels)
    labels.setflags(write=False)
    return labels


def _undistorted_labels(grid: MicrolensGrid, labels: NDArray[np.int32]) -> None:
    """:meth:`MicrolensGrid.nearest_lens` of every pixel of an undistorted grid, written into
    ``labels``: the same float64 arithmetic (axial coordinates, cube rounding, table lookup),
    but each axial coordinate as a row term plus a column term (no per-pixel matrix product)
    and in blocks of rows that stay in the cache."""
    h, w = labels.shape
    m = np.linalg.inv(grid.basis)
    ref = np.asarray(grid.reference_px, dtype=np.float64)
    x = np.arange(w, dtype=np.float64) - ref[0]
    y = np.arange(h, dtype=np.float64) - ref[1]
    col0, col1 = x * m[0, 0], x * m[0, 1]
    row0, row1 = y * m[1, 0], y * m[1, 1]
    lattice = grid._lattice()
    table, lo = lattice["table"], lattice["lo"]
    # Padded by one all-(-1) row and column: out-of-table coordinates are clamped onto them.
    padded = np.full((table.shape[0] + 2, table.shape[1] + 2), -1, dtype=np.int32)
    padded[1:-1, 1:-1] = table
    step = max(1, (1 << 16) // w)
    for y0 in range(0, h, step):
        y1 = min(h, y0 + step)
        q = col0[None, :] + row0[y0:y1, None]  # a0
        s = col1[None, :] + row1[y0:y1, None]  # a1
        rq, rs = hex_round_axes(q, s)
        row = np.clip(rs - (lo[1] - 1), 0, padded.shape[0] - 1).astype(np.intp)
        col = np.clip(rq - (lo[0] - 1), 0, padded.shape[1] - 1).astype(np.intp)
        labels[y0:y1] = padded[row, col]


def lens_mask(
    white: NDArray[Any] | None = None,
    grid: MicrolensGrid | None = None,
    *,
    pattern: str = "RGGB",
    threshold: float = 0.2,
    radius_px: float | None = None,
    border_px: float | None = None,
) -> NDArray[np.bool_]:
    """``(H, W)`` mask of the usable micro-image discs.

    From the white mosaic: pixels brighter than ``threshold`` times the local maximum (window of
    one pitch, so every window holds a micro-image centre; per-channel gains removed first), which
    follows the real vignetting and also the main lens's fall-off towards the sensor corners.
    From the grid: pixels strictly inside their lens's hexagonal cell (a 3x3 window never spans
    two lenses, so a 3x3 demosaic kernel cannot mix neighbouring micro-images even where discs
    touch) and, if ``radius_px`` is given, within that distance of the micro-image centre.
    Both are combined when both are given. Finally a rim of ``border_px`` (default: the grid's
    ``lens_border_px``, else 0) is eroded away.
    """
    return _lens_mask(white, grid, pattern, threshold, radius_px, border_px)


def _lens_mask(
    white: NDArray[Any] | None,
    grid: MicrolensGrid | None,
    pattern: str = "RGGB",
    threshold: float = 0.2,
    radius_px: float | None = None,
    border_px: float | None = None,
    peaks: NDArray[np.float32] | None = None,
) -> NDArray[np.bool_]:
    """:func:`lens_mask`, with the white's channel peaks when the caller has them."""
    if white is None and grid is None:
        raise ValueError("lens_mask needs a white image, a grid, or both")
    shape = white.shape if white is not None else (grid.image_size[1], grid.image_size[0])
    mask = np.ones(shape, dtype=bool)
    if white is not None:
        rel = relative_vignetting(white, pattern, peaks)
        window = (int(np.ceil(grid.pitch_px)) | 1) if grid is not None else 25
        # cv2.dilate with a rectangle is a fast separable max filter.
        local_max = cv2.dilate(rel, np.ones((window, window), np.uint8),
                               borderType=cv2.BORDER_REPLICATE)
        mask &= rel > np.float32(threshold) * local_max
    if grid is not None:
        if grid.image_size != (shape[1], shape[0]):
            raise ValueError(f"grid is for {grid.image_size} images, mask is {shape[::-1]}")
        mask &= _cell_interior(grid)
        if radius_px is not None:
            d2 = _squared_distance_to_centre(grid, lens_labels(grid))
            mask &= d2 < np.float32(radius_px) ** 2
    if border_px is None:
        border_px = grid.lens_border_px if grid is not None else 0.0
    if border_px > 0:
        # Euclidean distance to the nearest masked-out pixel; 1 for pixels touching the rim
        # (OpenCV's exact transform, as scipy's distance_transform_edt but several times faster;
        # scipy for a mask without any masked-out pixel, where OpenCV has no distance).
        if mask.all():
            mask = ndimage.distance_transform_edt(mask) > border_px
        else:
            dist = cv2.distanceTransform(mask.view(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
            mask = dist > np.float32(border_px)
    return mask


@functools.lru_cache(maxsize=4)
def _cell_interior(grid: MicrolensGrid) -> NDArray[np.bool_]:
    """Pixels whose 3x3 neighbourhood lies in one lens cell (cached per grid)."""
    labels = lens_labels(grid).astype(np.float32)  # exact below 2**24 lenses
    k = np.ones((3, 3), np.uint8)
    lo = cv2.erode(labels, k, borderType=cv2.BORDER_REPLICATE)
    hi = cv2.dilate(labels, k, borderType=cv2.BORDER_REPLICATE)
    out = (lo == hi) & (labels >= 0)
    out.setflags(write=False)
    return out


def _squared_distance_to_centre(grid: MicrolensGrid, labels: NDArray[np.int32]) -> NDArray[Any]:
    h, w = labels.shape
    centres = grid.centres.astype(np.float32)
    safe = np.where(labels >= 0, labels, 0)
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    dx = xs - centres[safe, 0]
    dy = ys - centres[safe, 1]
    return np.where(labels >= 0, dx * dx + dy * dy, np.inf)


# --------------------------------------------------------------------------- guided demosaicing
def lens_classes(grid: MicrolensGrid) -> NDArray[np.int8]:
    """``(H, W)`` 3-colouring of the lens cells (-1 off-grid): ``(a0 - a1) mod 3`` of the lens.

    Lenses of one class lie sqrt(3) pitches apart, so a small kernel centred in one lens's cell
    never reaches another lens of the same class: convolving each class separately keeps
    neighbouring micro-images apart exactly, even where their discs touch. Cached per grid.
    """
    return _lens_classes_cached(grid)


@functools.lru_cache(maxsize=4)
def _lens_classes_cached(grid: MicrolensGrid) -> NDArray[np.int8]:
    labels = lens_labels(grid)
    a = grid.axial
    cls = np.mod(a[:, 0] - a[:, 1], 3).astype(np.int8)
    out = np.where(labels >= 0, cls[np.where(labels >= 0, labels, 0)], np.int8(-1))
    out.setflags(write=False)
    return out


@functools.lru_cache(maxsize=4)
def _class_uniform(grid: MicrolensGrid) -> NDArray[np.bool_]:
    """Pixels whose 3x3 neighbourhood (mirrored at the image edge, as the demosaic kernels
    are) holds one lens class only (cached per grid): there a per-class 3x3 convolution is the
    plain one."""
    cls = (lens_classes(grid) + 1).astype(np.uint8)  # off-grid -1 -> 0
    k = np.ones((3, 3), np.uint8)
    lo = cv2.erode(cls, k, borderType=cv2.BORDER_REFLECT_101)
    hi = cv2.dilate(cls, k, borderType=cv2.BORDER_REFLECT_101)
    out = (lo == hi) & (cls > 0)
    out.setflags(write=False)
    return out


def _mirror(i: NDArray[np.intp], n: int) -> NDArray[np.intp]:
    """Indices reflected into ``0 .. n - 1`` like ``cv2.BORDER_REFLECT_101``."""
    i = np.abs(i)
    return np.where(i >= n, 2 * (n - 1) - i, i) if n > 1 else np.zeros_like(i)


def _class_convolution(
    images: tuple[NDArray[np.float32], ...],
    classes: NDArray[np.int8],
    pixels: NDArray[np.intp],
    kernel: NDArray[np.float32],
) -> list[NDArray[np.float32]]:
    """Each image convolved with ``kernel`` at the flat ``pixels`` only, over the samples of
    the pixel's own lens class (the per-class normalised convolution of the module docs,
    edges mirrored like ``cv2.BORDER_REFLECT_101``): one gather of the kernel's taps."""
    h, w = classes.shape
    r = kernel.shape[0] // 2
    dy, dx = np.nonzero(kernel)
    taps = kernel[dy, dx].astype(np.float32)
    py, px = np.divmod(pixels, w)
    yy = _mirror(py[:, None] + (dy - r)[None, :], h)
    xx = _mirror(px[:, None] + (dx - r)[None, :], w)
    weight = np.where(classes[yy, xx] == classes[py, px][:, None], taps, np.float32(0.0))
    return [np.einsum("nk,nk->n", img[yy, xx], weight) for img in images]


def demosaic_guided(
    raw: NDArray[Any],
    white: NDArray[Any] | None,
    grid: MicrolensGrid | None = None,
    mask: NDArray[np.bool_] | None = None,
    pattern: str = "RGGB",
    bit_depth: int | None = None,
    devignette: bool = True,
    keep_dtype: bool = False,
) -> NDArray[Any]:
    """White-guided normalised-convolution demosaicing (see module docs).

    The convolution reads only pixels of the same micro-image (per lens class, when ``grid`` is
    given) weighted by the white image, so dark rim samples count little and gaps not at all;
    the result is written inside ``mask`` (default :func:`lens_mask` of the white and the grid)
    and is 0 elsewhere. ``devignette=False`` multiplies the vignetting back in with the white's
    per-pixel value, so the result estimates the sensor's pre-mosaic image (what it is measured
    against). Without a white image the guide is uniform: a masked bilinear demosaic per lens,
    never devignetted.

    Each channel is one plain 3x3 convolution of the image: wherever a pixel's 3x3
    neighbourhood holds a single lens class (all of the default mask, which keeps to the cell
    interiors) it equals the per-class one, and the few other pixels, plus the rim pixels that
    fall back to 5x5, are convolved per class by a gather of their taps.
    """
    _check_mosaic(raw)
    if white is None and grid is None and mask is None:
        raise ValueError("guided demosaicing needs a white image, a grid or a mask")
    if white is not None and white.shape != raw.shape:
        raise ValueError(f"white shape {white.shape} differs from raw {raw.shape}")
    if white is not None:
        peaks = white_peaks(white, pattern)
        guide = white.astype(np.float32)
    else:
        peaks = np.ones(3, dtype=np.float32)
        guide = np.ones(raw.shape, dtype=np.float32)
    if mask is None:
        mask = _lens_mask(white, grid, pattern, peaks=peaks if white is not None else None)
    if mask.shape != raw.shape:
        raise ValueError(f"mask shape {mask.shape} differs from raw {raw.shape}")
    level = white_level(raw.dtype, bit_depth)
    h, w = raw.shape
    classes = lens_classes(grid) if grid is not None else None
    # Mask pixels whose 3x3 window spans two lens classes: convolved per class below.
    mixed = np.flatnonzero(mask & ~_class_uniform(grid)) if grid is not None else None
    usable = mask & (classes >= 0) if classes is not None else mask
    data = raw.astype(np.float32)
    out = np.zeros((h, w, 3), dtype=np.float32)
    border = cv2.BORDER_REFLECT_101  # keeps the CFA parity at the image edge
    for c, sites in _cfa_sites(pattern).items():
        kernel = _K_G if len(sites) == 2 else _K_RB
        d = np.zeros((h, w), dtype=np.float32)
        g = np.zeros((h, w), dtype=np.float32)
        for r, q in sites:
            d[r::2, q::2] = data[r::2, q::2]
            g[r::2, q::2] = guide[r::2, q::2]
        num = cv2.filter2D(d, cv2.CV_32F, kernel, borderType=border)
        den = cv2.filter2D(g, cv2.CV_32F, kernel, borderType=border)
        if classes is not None and len(mixed):
            num.flat[mixed], den.flat[mixed] = _class_convolution((d, g), classes, mixed, kernel)
        eps = np.float32(1e-6) * peaks[c]
        ok = den > eps
        # Rim pixels whose 3x3 window holds no sample of this channel fall back to 5x5.
        thin = np.flatnonzero(mask > ok)  # mask & ~ok
        if len(thin):
            if classes is not None:
                wide = _class_convolution((d, g), classes, thin, _K_WIDE)
            else:
                wide = [cv2.filter2D(a, cv2.CV_32F, _K_WIDE, borderType=border).flat[thin]
                        for a in (d, g)]  # fmt: skip
            num.flat[thin], den.flat[thin] = wide
            ok.flat[thin] = den.flat[thin] > eps
        ok &= usable
        ratio = np.zeros((h, w), dtype=np.float32)
        np.divide(num, den, out=ratio, where=ok)
        np.multiply(ratio, peaks[c] / np.float32(level), out=out[..., c])
    if white is not None and not devignette:
        out *= relative_vignetting(white, pattern, peaks)[..., None]
    return _finish(out, level, keep_dtype, raw.dtype)


def demosaic_guided_torch(
    raw: NDArray[Any],
    white: NDArray[Any] | None,
    grid: MicrolensGrid | None = None,
    mask: NDArray[np.bool_] | None = None,
    pattern: str = "RGGB",
    bit_depth: int | None = None,
    devignette: bool = True,
    device: str = "cuda",
) -> NDArray[np.float32]:
    """:func:`demosaic_guided` (float32 output) with its convolutions and per-class gathers
    as torch operations on ``device``; the white's peaks and mask (per white image, not per
    shot) stay in numpy. Matches :func:`demosaic_guided` to float rounding (tests compare
    them on the CPU)."""
    import torch
    from torch.nn.functional import conv2d, pad

    _check_mosaic(raw)
    if white is None and grid is None and mask is None:
        raise ValueError("guided demosaicing needs a white image, a grid or a mask")
    if white is not None and white.shape != raw.shape:
        raise ValueError(f"white shape {white.shape} differs from raw {raw.shape}")
    peaks = white_peaks(white, pattern) if white is not None else np.ones(3, dtype=np.float32)
    if mask is None:
        mask = _lens_mask(white, grid, pattern, peaks=peaks if white is not None else None)
    if mask.shape != raw.shape:
        raise ValueError(f"mask shape {mask.shape} differs from raw {raw.shape}")
    level = white_level(raw.dtype, bit_depth)
    h, w = raw.shape
    dev = torch.device(device)
    data = torch.as_tensor(raw.astype(np.float32), device=dev)
    guide = (torch.as_tensor(white.astype(np.float32), device=dev) if white is not None
             else torch.ones((h, w), dtype=torch.float32, device=dev))  # fmt: skip
    cfa = torch.as_tensor(cfa_channels((h, w), pattern), device=dev)
    chans = torch.arange(3, device=dev)[:, None, None]
    # (2, 3, H, W): each channel's samples of the raw and of the guide, zero elsewhere.
    planes = torch.stack([torch.where(cfa == chans, x, 0.0) for x in (data, guide)])
    sites = _cfa_sites(pattern)
    kernels = torch.stack([torch.as_tensor(_K_G if len(sites[c]) == 2 else _K_RB)
                           for c in range(3)])[:, None].to(dev)  # fmt: skip

    def convolve(k: Any) -> Any:
        r = k.shape[-1] // 2
        return conv2d(pad(planes, (r, r, r, r), mode="reflect"), k, groups=3)

    num, den = convolve(kernels)  # (3, H, W) each
    mask_t = torch.as_tensor(mask, device=dev)
    classes = lens_classes(grid) if grid is not None else None
    cls_t = torch.as_tensor(classes.astype(np.int64), device=dev) if classes is not None else None

    def class_convolution(c: int, pixels: Any, kernel: NDArray[np.float32]) -> list[Any]:
        r = kernel.shape[0] // 2
        dy, dx = np.nonzero(kernel)
        taps = torch.as_tensor(kernel[dy, dx], device=dev)
        py, px = pixels // w, pixels % w
        yy = (py[:, None] + torch.as_tensor(dy - r, device=dev)[None]).abs()
        yy = torch.where(yy >= h, 2 * (h - 1) - yy, yy) if h > 1 else torch.zeros_like(yy)
        xx = (px[:, None] + torch.as_tensor(dx - r, device=dev)[None]).abs()
        xx = torch.where(xx >= w, 2 * (w - 1) - xx, xx) if w > 1 else torch.zeros_like(xx)
        same = cls_t[yy, xx] == cls_t[py, px][:, None]
        weight = torch.where(same, taps, 0.0)
        return [(planes[i, c][yy, xx] * weight).sum(dim=1) for i in (0, 1)]

    if cls_t is not None:
        mixed = torch.as_tensor(np.flatnonzero(mask & ~_class_uniform(grid)), device=dev)
    wide_all = None
    out = torch.zeros((3, h, w), dtype=torch.float32, device=dev)
    for c in range(3):
        n_c, d_c = num[c].reshape(-1), den[c].reshape(-1)
        kernel = _K_G if len(sites[c]) == 2 else _K_RB
        if cls_t is not None and len(mixed):
            n_c[mixed], d_c[mixed] = class_convolution(c, mixed, kernel)
        eps = float(np.float32(1e-6) * peaks[c])
        thin = torch.nonzero((mask_t & ~(den[c] > eps)).reshape(-1))[:, 0]
        if len(thin):
            if cls_t is not None:
                n_c[thin], d_c[thin] = class_convolution(c, thin, _K_WIDE)
            else:
                if wide_all is None:
                    k = torch.as_tensor(_K_WIDE, device=dev)[None, None].expand(3, 1, 5, 5)
                    wide_all = convolve(k.contiguous())
                n_c[thin] = wide_all[0, c].reshape(-1)[thin]
                d_c[thin] = wide_all[1, c].reshape(-1)[thin]
        ok = mask_t & (den[c] > eps)
        if cls_t is not None:
            ok &= cls_t >= 0
        ratio = torch.where(ok, num[c] / torch.where(ok, den[c], 1.0), 0.0)
        out[c] = ratio * float(peaks[c] / np.float32(level))
    rgb = out.permute(1, 2, 0)
    if white is not None and not devignette:
        vignetting = torch.as_tensor(relative_vignetting(white, pattern, peaks), device=dev)
        rgb = rgb * vignetting[..., None]
    return rgb.contiguous().cpu().numpy()


# --------------------------------------------------------------------------- entry point
def demosaic(
    raw: NDArray[Any],
    white: NDArray[Any] | None = None,
    method: DemosaicMethod = "auto",
    bit_depth: int | None = None,
    *,
    pattern: str = "RGGB",
    grid: MicrolensGrid | None = None,
    mask: NDArray[np.bool_] | None = None,
    devignette_output: bool | None = None,
    keep_dtype: bool = False,
) -> NDArray[Any]:
    """Demosaic a raw mosaic into RGB (float32 in [0, 1] unless ``keep_dtype``).

    ``method="auto"`` picks ``"guided"`` when a white image, a grid or a mask is given (it is the
    more accurate of the two, most of all on the micro-image rims) and ``"opencv"`` otherwise.
    ``devignette_output`` defaults to True when a white image is given: the guided method divides
    by the white inside its normalised convolution, the OpenCV one divides by the demosaiced white.
    ``grid`` (and its ``lens_border_px``) shapes the guided method's disc mask; ``mask`` overrides
    it. ``bit_depth`` defaults to 8 for uint8 and 12 for uint16 input.
    """
    if method not in ("auto", "opencv", "guided"):
        raise ValueError(f"demosaic method must be auto, opencv or guided, got {method!r}")
    if method == "auto":
        method = "guided" if (white is not None or grid is not None or mask is not None) else (
            "opencv"
        )
    dev = white is not None if devignette_output is None else devignette_output
    if dev and white is None:
        raise ValueError("devignetting needs a white image")
    if method == "opencv":
        if not dev:
            return demosaic_opencv(raw, pattern, bit_depth, keep_dtype)
        level = white_level(raw.dtype, bit_depth)
        rgb = demosaic_opencv(raw, pattern, bit_depth)
        white_rgb = demosaic_opencv(white, pattern, bit_depth)  # type: ignore[arg-type]
        return _finish(devignette(rgb, white_rgb), level, keep_dtype, raw.dtype)
    return demosaic_guided(raw, white, grid, mask, pattern, bit_depth, devignette=dev,
                           keep_dtype=keep_dtype)


# --------------------------------------------------------------------------- measurement
def synthetic_plenoptic(
    grid: MicrolensGrid,
    radius_px: float,
    *,
    seed: int = 0,
    texture_sigma_px: float = 2.0,
    edge_px: float = 1.5,
    noise: bool = True,
    bit_depth: int = 12,
    pattern: str = "RGGB",
) -> tuple[NDArray[np.uint16], NDArray[np.uint16], NDArray[np.uint16]]:
    """A plenoptic-like test image with known truth: ``(raw mosaic, white mosaic, raw_rgb)``.

    Each lens cell shows its own patch of a smooth random colour texture (Gaussian-filtered noise
    of ``texture_sigma_px``) under a disc vignetting of ``radius_px`` (quadratic fall-off, soft
    edge ``edge_px``, dark gaps where discs do not touch); ``raw_rgb`` is the noise-free
    pre-mosaic image, ``raw`` its ``pattern`` mosaic with shot and read noise (1 DN per electron,
    2 DN read) if ``noise``. All uint16 in ``bit_depth`` range.
    """
    rng = np.random.default_rng(seed)
    w, h = grid.image_size
    level = (1 << bit_depth) - 1
    labels = lens_labels(grid)
    d2 = _squared_distance_to_centre(grid, labels)
    r = np.sqrt(np.minimum(d2, np.float32(radius_px) ** 2)).astype(np.float32)  # off-grid: dark
    vig = np.clip((radius_px - r) / edge_px, 0.0, 1.0) * (1.0 - 0.35 * (r / radius_px) ** 2)
    vig = vig.astype(np.float32)
    margin = 64
    tex = ndimage.gaussian_filter(
        rng.random((h + margin, w + margin, 3), dtype=np.float32),
        (texture_sigma_px, texture_sigma_px, 0),
    )
    tex = (tex - tex.min()) / (tex.max() - tex.min()) * 0.8 + 0.1
    shift = rng.integers(0, margin, (max(len(grid), 1), 2))
    safe = np.where(labels >= 0, labels, 0)
    ys, xs = np.mgrid[0:h, 0:w]
    image = tex[ys + shift[safe, 1], xs + shift[safe, 0]]
    truth = vig[..., None] * image * np.float32(0.9 * level)
    white = vig * np.float32(0.9 * level)
    cfa = cfa_channels((h, w), pattern)
    mosaic = np.take_along_axis(truth, cfa[..., None].astype(np.intp), axis=2)[..., 0]
    if noise:
        mosaic = mosaic + rng.standard_normal(mosaic.shape, dtype=np.float32) * np.sqrt(
            mosaic + np.float32(4.0)
        )

    def u16(x: NDArray[Any]) -> NDArray[np.uint16]:
        return np.clip(np.rint(x), 0, level).astype(np.uint16)

    return u16(mosaic), u16(white), u16(truth)


def demosaic_errors(
    estimate: NDArray[Any], truth: NDArray[Any], mask: NDArray[np.bool_], rim_px: float = 2.0
) -> dict[str, float]:
    """RMSE (in the images' units) over the interior of ``mask`` and over its rim.

    The rim is the part of the mask within ``rim_px`` of its edge (Euclidean distance).
    """
    dist = ndimage.distance_transform_edt(mask)
    out: dict[str, float] = {}
    for name, region in (("interior", dist > rim_px), ("rim", mask & (dist <= rim_px))):
        diff = estimate[region].astype(np.float64) - truth[region].astype(np.float64)
        out[name] = float(np.sqrt(np.mean(diff * diff))) if diff.size else float("nan")
        out[f"n_{name}"] = int(region.sum())
    return out


def compare_demosaicers(
    raw: NDArray[Any],
    white: NDArray[Any],
    truth_rgb: NDArray[Any],
    grid: MicrolensGrid | None = None,
    pattern: str = "RGGB",
    bit_depth: int | None = None,
    rim_px: float = 2.0,
    mask: NDArray[np.bool_] | None = None,
) -> dict[str, dict[str, dict[str, float]]]:
    """Plain (OpenCV) vs guided demosaicing against the pre-mosaic truth, in fractions of full
    scale, inside the micro-image mask (:func:`lens_mask`) and on its rim.

    ``"vignetted"`` compares with ``truth_rgb`` itself (guided with ``devignette=False``);
    ``"devignetted"`` compares both devignetted outputs (OpenCV divided by the demosaiced white)
    with the truth divided by the white's per-pixel vignetting. ``mask`` overrides the region
    (and the guided method's output mask), e.g. ``lens_mask(white, None)`` to include the seams
    between touching micro-images.
    """
    level = white_level(raw.dtype, bit_depth)
    truth = truth_rgb.astype(np.float32) / np.float32(level)
    if mask is None:
        mask = lens_mask(white, grid, pattern=pattern)
    vig = relative_vignetting(white, pattern)
    truth_dev = np.zeros_like(truth)
    np.divide(truth, vig[..., None], out=truth_dev, where=(vig > 0)[..., None] & mask[..., None])
    plain = demosaic_opencv(raw, pattern, bit_depth)
    plain_dev = devignette(plain, demosaic_opencv(white, pattern, bit_depth))
    guided = demosaic_guided(raw, white, grid, mask, pattern, bit_depth, devignette=False)
    guided_dev = demosaic_guided(raw, white, grid, mask, pattern, bit_depth, devignette=True)
    return {
        "vignetted": {
            "opencv": demosaic_errors(plain, truth, mask, rim_px),
            "guided": demosaic_errors(guided, truth, mask, rim_px),
        },
        "devignetted": {
            "opencv": demosaic_errors(plain_dev, truth_dev, mask, rim_px),
            "guided": demosaic_errors(guided_dev, truth_dev, mask, rim_px),
        },
    }
