"""Colour: sRGB encoding (IEC 61966-2-1), shared by the simulator and the natural-image output,
and the luma weights every stage that needs a grey image uses."""

from __future__ import annotations

import functools
import sys
from typing import Any

import numpy as np
from numpy.typing import NDArray

#: Rec. 601 luma weights (RGB -> Y).
LUMA = np.array([0.299, 0.587, 0.114], dtype=np.float32)


def srgb_to_linear(c: NDArray[Any]) -> NDArray[np.float32]:
    """sRGB-encoded values in [0, 1] -> linear."""
    c = np.asarray(c, dtype=np.float32)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4).astype(np.float32)


def linear_to_srgb(c: NDArray[Any]) -> NDArray[np.float32]:
    """Linear values in [0, 1] (clipped) -> sRGB encoding (inverse of :func:`srgb_to_linear`)."""
    c = np.clip(np.asarray(c, dtype=np.float32), 0.0, 1.0)
    return np.where(c <= 0.0031308, c * 12.92, 1.055 * c ** (1 / 2.4) - 0.055).astype(np.float32)


def linear_to_srgb8(c: NDArray[Any]) -> NDArray[np.uint8]:
    """Linear [0, 1] -> 8-bit sRGB: the encoding of every ``natural.png``.

    ``round(255 linear_to_srgb(c))``. Large float32 arrays go through two tables indexed by
    the upper 16 bits of each value's bit pattern (:func:`_srgb8_tables`): the same bytes as
    the direct formula, about 5x faster (no power function per pixel)."""
    a = np.asarray(c)
    if a.dtype != np.float32 or a.size < 1 << 16 or sys.byteorder != "little":
        return _srgb8_direct(a)
    a = np.ascontiguousarray(a)
    level, step = _srgb8_tables()
    halves = a.reshape(-1).view(np.uint16).reshape(-1, 2)  # little-endian: (low, high) 16 bits
    high = halves[:, 1]
    out = level[high]
    out += halves[:, 0] > step[high]
    if not np.isfinite(a).all():  # inf and NaN: their exponent's buckets are not tabulated
        bad = np.flatnonzero(~np.isfinite(a.reshape(-1)))
        out[bad] = _srgb8_direct(a.reshape(-1)[bad])
    return out.reshape(a.shape)


def _srgb8_direct(c: NDArray[Any]) -> NDArray[np.uint8]:
    with np.errstate(invalid="ignore"):  # NaN -> 0, as the cast gives
        return np.round(255.0 * linear_to_srgb(c)).astype(np.uint8)


@functools.cache
def _srgb8_tables() -> tuple[NDArray[np.uint8], NDArray[np.uint16]]:
    """``(level, step)`` per upper-16-bit bucket of float32 bit patterns: a value with low
    16 bits ``lo`` encodes to ``level + (lo > step)``.

    The encoding is monotone in the value, and one bucket (65,536 consecutive floats) spans at
    most 0.45 of an 8-bit step, so each bucket holds at most one rounding threshold, found by
    bisection on the direct formula itself (16 evaluations of 256 values); ``step`` 0xFFFF
    means none. Exhaustively checked around every threshold in the tests."""
    buckets = np.arange(1 << 16, dtype=np.uint32) << 16
    first = _srgb8_direct(buckets.view(np.float32))
    last = _srgb8_direct((buckets | 0xFFFF).view(np.float32))
    step = np.full(1 << 16, 0xFFFF, np.uint16)
    finite = (np.arange(1 << 16) & 0x7F80) != 0x7F80
    ambiguous = np.flatnonzero(finite & (first != last))
    if np.any(last[ambiguous] != first[ambiguous] + 1):
        raise AssertionError("sRGB encoding not monotone in steps of one")  # never expected
    lo = np.zeros(len(ambiguous), np.uint32)  # encodes to first
    hi = np.full(len(ambiguous), 0xFFFF, np.uint32)  # encodes to first + 1
    base = buckets[ambiguous]
    while np.any(hi - lo > 1):
        mid = (lo + hi) // 2
        up = _srgb8_direct((base | mid).view(np.float32)) != first[ambiguous]
        hi = np.where(up, mid, hi)
        lo = np.where(up, lo, mid)
    step[ambiguous] = lo
    return first, step
