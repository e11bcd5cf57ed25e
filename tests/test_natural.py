"""Natural image: the cell-grouped renderer against a per-pixel reference, and its torch twin."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from plenodepth.dense.natural import (
    _CANDIDATES,
    _cells,
    render_natural,
    render_natural_torch,
)
from plenodepth.grid import MicrolensGrid, hex_round
from plenodepth.optics import Camera

SIZE = (150, 122)  # (W, H): not a multiple of the pitch, so cells of off-image sites hold pixels


@pytest.fixture(scope="module")
def scene() -> tuple[np.ndarray, MicrolensGrid, Camera, np.ndarray]:
    cam = Camera.preset("r5-like").with_sensor(*SIZE)
    grid = MicrolensGrid.for_camera(cam, SIZE).replace(rotation_rad=0.011)
    rng = np.random.default_rng(5)
    image = cv2.GaussianBlur(rng.random((SIZE[1], SIZE[0], 3), dtype=np.float32), (0, 0), 1.2)
    # Near lenses (small patches, most outer slots skipped) and far ones (ring 2 reaches).
    v = rng.uniform(1.3, 9.0, grid.n_lenses)
    return image, grid, cam, v


def _reference(image: np.ndarray, grid: MicrolensGrid, cam: Camera, v: np.ndarray) -> np.ndarray:
    """The blend of the module docs written per pixel and candidate: every pixel's own lattice
    cell, its 19 candidate lenses, the window weight and a bilinear sample, no skipping."""
    h, w = image.shape[:2]
    d_mm, b_mm = cam.mla_distance_mm, cam.sensor_distance_mm
    k = (d_mm + v * b_mm) / (v * (d_mm + b_mm))
    radius = cam.micro_image_radius_px - (grid.lens_border_px + 1.0)
    blur = cam.blur_radius_px(v, grid.types)
    sharp = 0.05 + np.exp(-0.5 * blur**2)
    ys, xs = np.mgrid[0:h, 0:w]
    p = np.stack([xs.ravel(), ys.ravel()], axis=1).astype(np.float64)
    own = hex_round(grid.xy_to_axial(p))
    acc = np.zeros((h * w, 3))
    wsum = np.zeros(h * w)
    for offset in _CANDIDATES:
        j = grid.index_of(own + offset)
        ok = j >= 0
        c = grid.centres[j[ok]]
        r = c + (p[ok] - c) * k[j[ok], None]
        weight = np.maximum(1.0 - np.sum((r - c) ** 2, axis=1) / radius**2, 0.0) ** 2
        weight *= sharp[j[ok]]
        mx = r[:, 0].astype(np.float32)[None]
        my = r[:, 1].astype(np.float32)[None]
        sample = cv2.remap(image, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)[0]
        acc[ok] += sample * weight[:, None]
        wsum[ok] += weight
    out = np.where(wsum[:, None] > 1e-6, acc / np.maximum(wsum, 1e-300)[:, None], 0.0)
    return out.reshape(h, w, 3)


def test_cell_layout_holds_every_pixel_once(scene: tuple) -> None:
    image, grid, _, _ = scene
    cells = _cells(grid)
    w, h = grid.image_size
    flat_x, flat_y = cells.x.ravel(), cells.y.ravel()
    # source is injective (a pixel per layout slot) and points at the pixel's own coordinates.
    assert len(np.unique(cells.source)) == w * h
    pix = np.arange(w * h)
    np.testing.assert_array_equal(flat_x[cells.source], pix % w)
    np.testing.assert_array_equal(flat_y[cells.source], pix // w)
    assert not cells.real.all()  # the rim band belongs to lattice sites off the image


def test_render_natural_matches_per_pixel_reference(scene: tuple) -> None:
    image, grid, cam, v = scene
    out = render_natural(image, grid, cam, v)
    ref = _reference(image, grid, cam, v)
    assert out.shape == ref.shape and out.dtype == np.float32
    np.testing.assert_allclose(out, ref, atol=2e-5)
    assert np.count_nonzero(out.any(axis=2)) > 0.99 * out.shape[0] * out.shape[1]


def test_render_natural_torch_matches_numpy_on_cpu(scene: tuple) -> None:
    pytest.importorskip("torch")
    image, grid, cam, v = scene
    ref = render_natural(image, grid, cam, v)
    out = render_natural_torch(image, grid, cam, v, device="cpu")
    assert out.shape == ref.shape and out.dtype == np.float32
    np.testing.assert_allclose(out, ref, atol=1e-4)
