"""Fast paths of the single shot against their direct formulas (speed is never checked here)."""

from __future__ import annotations

import importlib

import numpy as np
import pytest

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


@pytest.fixture(scope="module")
def plenoptic() -> tuple:
    from plenodepth.grid import MicrolensGrid
    from plenodepth.stacks.demosaic import synthetic_plenoptic

    grid = MicrolensGrid(image_size=(160, 120), pitch_px=14.3, reference_px=(7.1, 6.4),
                         rotation_rad=0.02, lens_border_px=1.0)  # fmt: skip
    raw, white, _ = synthetic_plenoptic(grid, 6.5, seed=1)
    return grid, raw, white


@pytest.mark.parametrize("case", ["default", "seams", "all", "no-white", "no-grid", "vignetted"])
def test_guided_demosaic_torch_matches_numpy_on_cpu(plenoptic: tuple, case: str) -> None:
    pytest.importorskip("torch")
    from plenodepth.stacks.demosaic import demosaic_guided, demosaic_guided_torch, lens_mask

    grid, raw, white = plenoptic
    # "seams" and "all" reach pixels whose window spans two lens classes, "all" also the dark
    # gaps, where the 3x3 window has no weighted sample and the 5x5 fallback runs.
    args = {
        "default": (white, grid, None, True),
        "seams": (white, grid, lens_mask(white, None), True),
        "all": (white, grid, np.ones(raw.shape, bool), True),
        "no-white": (None, grid, None, True),
        "no-grid": (white, None, np.ones(raw.shape, bool), True),
        "vignetted": (white, grid, None, False),
    }[case]
    w, g, m, dev = args
    ref = demosaic_guided(raw, w, g, m, devignette=dev)
    out = demosaic_guided_torch(raw, w, g, m, devignette=dev, device="cpu")
    assert out.shape == ref.shape and out.dtype == np.float32
    assert np.count_nonzero(ref) > 0.3 * ref.size
    np.testing.assert_allclose(out, ref, rtol=1e-5, atol=1e-6)


def test_stages_dispatch_to_torch_off_the_cpu(monkeypatch: pytest.MonkeyPatch) -> None:
    """``device`` other than the CPU sends demosaic_capture and render_natural to their torch
    twins (faked here on the CPU: no GPU in CI); the results match the numpy stages."""
    pytest.importorskip("torch")
    from plenodepth.dense import natural
    from plenodepth.optics import Camera
    from plenodepth.simulate import Scene, render_capture
    from plenodepth.stacks import demosaic_capture

    cam = Camera.preset("r5-like").with_sensor(96, 80)
    cap = render_capture(Scene.slanted_plane(0.6, tilt_x_deg=10.0), cam, samples=1, seed=1)
    ref_image = demosaic_capture(cap)
    v = np.full(cap.grid.n_lenses, 3.0)
    ref_natural = natural.render_natural(ref_image, cap.grid, cam, v)
    calls: list[str] = []

    def spy(name: str, module: object) -> None:
        real = getattr(module, name)

        def wrapped(*args: object, **kwargs: object) -> np.ndarray:
            calls.append(name)
            return real(*args, **kwargs)

        monkeypatch.setattr(module, name, wrapped)

    monkeypatch.setattr(natural, "_on_accelerator", lambda device: True)
    spy("render_natural_torch", natural)
    spy("demosaic_guided_torch", importlib.import_module("plenodepth.stacks.demosaic"))
    image = demosaic_capture(cap, device="cpu")
    np.testing.assert_allclose(image, ref_image, rtol=1e-5, atol=1e-6)
    out = natural.render_natural(ref_image, cap.grid, cam, v, device="cpu")
    assert calls == ["demosaic_guided_torch", "render_natural_torch"]
    np.testing.assert_allclose(out, ref_natural, atol=1e-4)
