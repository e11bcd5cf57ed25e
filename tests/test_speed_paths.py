"""Fast paths of the single shot against their direct formulas (speed is never checked here)."""

from __future__ import annotations

import numpy as np

from plenodepth.colour import _srgb8_direct, _srgb8_tables, linear_to_srgb8


def test_srgb8_tables_reproduce_the_formula_around_every_threshold() -> None:
    level, step = _srgb8_tables()
    buckets = np.flatnonzero(step != 0xFFFF)
    assert len(buckets) == 255  # one rounding threshold per 8-bit level
    # Every float32 within 8192 steps of each threshold (bucket edges included), exhaustively.
    at = (buckets.astype(np.int64) << 16) | step[buckets].astype(np.int64)
    bits = (at[:, None] + np.arange(-8192, 8193)[None]).ravel()
    values = bits[bits >= 0].astype(np.uint32).view(np.float32)
    np.testing.assert_array_equal(linear_to_srgb8(values), _srgb8_direct(values))


def test_srgb8_fast_path_equals_direct_formula() -> None:
    rng = np.random.default_rng(0)
    special = np.array([np.nan, -np.nan, np.inf, -np.inf, -0.0, 0.0, 1.0, 1.5, 1e-40, -1e-40,
                        0.0031308, 1.0 - 2**-24, -1.0], np.float32)  # fmt: skip
    image = rng.random((300, 280, 3), dtype=np.float32) * 1.2 - 0.1
    image.reshape(-1)[: len(special)] = special
    np.testing.assert_array_equal(linear_to_srgb8(image), _srgb8_direct(image))
    small = image[:3, :3]  # below the table path's size: the formula itself
    np.testing.assert_array_equal(linear_to_srgb8(small), _srgb8_direct(small))
    assert linear_to_srgb8(image.astype(np.float64)).dtype == np.uint8
