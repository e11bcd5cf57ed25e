"""Image Processing Toolkit: demosaicing, crops, flower stacks, targets, texture."""

from __future__ import annotations

import dataclasses
import importlib
import importlib.util

import cv2
import numpy as np
import pytest

from plenodepth.calibration import Calibration
from plenodepth.capture import Capture
from plenodepth.grid import MicrolensGrid
from plenodepth.optics import Camera
from plenodepth.stacks import (
    CANONICAL_PITCH_PX,
    StackBatch,
    capture_stacks,
    demosaic,
    demosaic_capture,
    extract_crops,
    flower_stacks,
    stack_lenses,
    stack_targets,
    texture_score,
)
from plenodepth.stacks.crops import (
    antialias_sigma,
    crop_centre_offsets,
    crop_footprint,
    stack_scale,
    to_uint8,
)
from plenodepth.stacks.demosaic import (
    cfa_channels,
    compare_demosaicers,
    cv2_bayer_code,
    demosaic_guided,
    demosaic_opencv,
    lens_classes,
    lens_mask,
    synthetic_plenoptic,
)

CAMERA = Camera.preset("r5-like")
R_MI = CAMERA.micro_image_radius_px


def small_grid(w: int = 192, h: int = 160, **kw) -> MicrolensGrid:
    return Calibration.for_camera(CAMERA, (w, h)).grid.replace(**kw)


def coordinate_image(w: int, h: int) -> np.ndarray:
    """float32 image whose pixels hold their own (x, y) and a constant: crops show where they
    were taken."""
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    return np.stack([xs, ys, np.full_like(xs, 7.0)], axis=-1)


# --------------------------------------------------------------------------- demosaicing
def test_cfa_layout_rggb() -> None:
    cfa = cfa_channels((4, 4), "RGGB")
    assert cfa[0, 0] == 0 and cfa[0, 1] == 1 and cfa[1, 0] == 1 and cfa[1, 1] == 2
    assert cfa_channels((2, 2), "GBRG").tolist() == [[1, 2], [0, 1]]


@pytest.mark.parametrize("pattern", ["RGGB", "BGGR", "GRBG", "GBRG"])
def test_opencv_bayer_naming_gives_rgb(pattern: str) -> None:
    colour = np.array([1000, 2000, 3000], dtype=np.uint16)  # R, G, B
    cfa = cfa_channels((16, 16), pattern)
    mosaic = colour[cfa]
    rgb = demosaic_opencv(mosaic, pattern, keep_dtype=True)
    assert rgb[4:12, 4:12].reshape(-1, 3).tolist() == [colour.tolist()] * 64


def test_opencv_rggb_is_bayer_bg_not_rg() -> None:
    # OpenCV names patterns after the second row: an RGGB sensor is "BayerBG".
    mosaic = np.zeros((8, 8), np.uint16)
    mosaic[0::2, 0::2] = 1000  # the red sites of RGGB
    assert cv2_bayer_code("RGGB") == cv2.COLOR_BayerBG2RGB
    assert cv2.cvtColor(mosaic, cv2.COLOR_BayerBG2RGB)[4, 4].tolist() == [1000, 0, 0]
    assert cv2.cvtColor(mosaic, cv2.COLOR_BayerRG2RGB)[4, 4].tolist() == [0, 0, 1000]  # BGR


def test_demosaic_scaling_and_dtypes() -> None:
    full12 = np.full((8, 8), 4095, np.uint16)
    out = demosaic(full12)
    assert out.dtype == np.float32 and out.shape == (8, 8, 3) and np.allclose(out, 1.0)
    assert np.allclose(demosaic(full12 // 2, bit_depth=12), 2047 / 4095)
    assert np.allclose(demosaic(np.full((8, 8), 255, np.uint8)), 1.0)  # uint8 -> 8 bit
    kept = demosaic(full12, keep_dtype=True)
    assert kept.dtype == np.uint16 and (kept == 4095).all()
    with pytest.raises(ValueError, match="method"):
        demosaic(full12, method="magic")  # type: ignore[arg-type]


def test_guided_reproduces_each_cfa_sample_exactly() -> None:
    grid = small_grid()
    raw, white, _ = synthetic_plenoptic(grid, R_MI, seed=1)
    mask = lens_mask(white, grid)
    out = demosaic_guided(raw, white, grid, mask, devignette=False, keep_dtype=True)
    cfa = cfa_channels(raw.shape)
    sample = np.take_along_axis(out, cfa[..., None].astype(np.intp), axis=2)[..., 0]
    assert np.array_equal(sample[mask], raw[mask])
    assert (out[~mask] == 0).all()  # nothing written outside the micro-images


def test_guided_never_mixes_touching_micro_images() -> None:
    # Discs larger than half the pitch touch along the cell edges; one flat colour per lens.
    grid = small_grid()
    rng = np.random.default_rng(3)
    colours = rng.uniform(0.1, 0.9, (len(grid), 3)).astype(np.float32)
    from plenodepth.stacks.demosaic import lens_labels

    labels = lens_labels(grid)
    ok = labels >= 0
    truth = np.where(ok[..., None], colours[np.where(ok, labels, 0)], 0) * 4000
    cfa = cfa_channels(labels.shape)
    raw = np.rint(np.take_along_axis(truth, cfa[..., None].astype(np.intp), 2)[..., 0])
    raw = raw.astype(np.uint16)
    white = np.where(ok, 4000, 0).astype(np.uint16)
    mask = lens_mask(white, None)  # whole cells, seams included
    guided = demosaic_guided(raw, white, grid, mask, devignette=False)
    expected = truth / 4095
    assert np.abs(guided - expected)[mask].max() < 1e-3
    plain = demosaic_opencv(raw)
    assert np.abs(plain - expected)[mask].max() > 0.1  # OpenCV does bleed across the seams
    classes = lens_classes(grid)
    assert set(np.unique(classes[ok]).tolist()) == {0, 1, 2}


@pytest.mark.parametrize("radius", [R_MI, 12.5])
def test_guided_beats_opencv_on_micro_image_rims(radius: float) -> None:
    grid = small_grid(256, 256)
    raw, white, truth = synthetic_plenoptic(grid, radius, seed=2)
    err = compare_demosaicers(raw, white, truth, grid)
    vig, dev = err["vignetted"], err["devignetted"]
    assert vig["guided"]["rim"] < 0.5 * vig["opencv"]["rim"]
    assert vig["guided"]["interior"] <= vig["opencv"]["interior"]
    # Devignetted, bilinear/bilinear is the same normalised convolution up to the mask: equal.
    assert dev["guided"]["rim"] <= 1.02 * dev["opencv"]["rim"]
    assert dev["guided"]["interior"] <= 1.02 * dev["opencv"]["interior"]


def _simulator():
    if importlib.util.find_spec("plenodepth.simulate") is None:
        return None
    try:
        sim = importlib.import_module("plenodepth.simulate")
    except ImportError:
        return None
    return sim if hasattr(sim, "render_capture") else None


@pytest.mark.skipif(_simulator() is None, reason="plenodepth.simulate.render_capture not present")
def test_guided_vs_opencv_on_a_simulated_capture() -> None:
    sim = _simulator()
    camera = CAMERA.with_sensor(128, 112)
    capture = sim.render_capture(sim.Scene.plane(0.8), camera, samples=16, seed=0)
    assert capture.raw_rgb is not None and capture.white is not None
    err = compare_demosaicers(
        capture.raw, capture.white, capture.raw_rgb, capture.grid,
        capture.bayer_pattern or "RGGB", capture.bit_depth,
    )
    dev = err["devignetted"]
    # The network's input is the devignetted image: guided is better inside, no worse on rims.
    # (Rim errors here are dominated by the renderer's Monte Carlo vignetting noise, which the
    # separately sampled white image cannot predict; see the module docs of stacks.demosaic.)
    assert dev["guided"]["interior"] < dev["opencv"]["interior"]
    assert dev["guided"]["rim"] <= 1.02 * dev["opencv"]["rim"]
    assert err["vignetted"]["guided"]["interior"] <= 1.01 * err["vignetted"]["opencv"]["interior"]


# --------------------------------------------------------------------------- crops
@pytest.mark.parametrize("sampling", ["bilinear", "nearest"])
def test_crop_centres_reveal_where_they_were_taken(sampling: str) -> None:
    grid = small_grid(rotation_rad=0.013)
    image = coordinate_image(*grid.image_size)
    lenses = np.flatnonzero(grid.crop_inside(23))
    crops = extract_crops(image, grid.centres[lenses], 23, sampling)  # type: ignore[arg-type]
    assert crops.shape == (len(lenses), 3, 23, 23) and crops.dtype == np.float32
    expected = grid.centres[lenses] + crop_centre_offsets(grid.centres[lenses], sampling)  # type: ignore[arg-type]
    assert np.abs(crops[:, :2, 11, 11] - expected).max() < 1e-3
    # Rows run along y, columns along x, one pixel per step.
    assert np.allclose(crops[:, 0, 11, 12] - crops[:, 0, 11, 11], 1.0, atol=1e-3)
    assert np.allclose(crops[:, 1, 12, 11] - crops[:, 1, 11, 11], 1.0, atol=1e-3)
    if sampling == "nearest":
        assert np.abs(expected - grid.centres[lenses]).max() <= 0.5


def test_integer_centres_snapping_and_bilinear_agree_exactly() -> None:
    rng = np.random.default_rng(0)
    image8 = rng.integers(0, 256, (64, 80, 3), dtype=np.uint8)
    centres = np.array([[11, 11], [40, 30], [68, 52], [20, 41]], dtype=np.float64)
    for image in (image8, image8.astype(np.float32) / 255):
        a = extract_crops(image, centres, 23, "nearest")
        b = extract_crops(image, centres, 23, "bilinear")
        assert a.dtype == b.dtype == image.dtype
        assert np.array_equal(a, b)
        assert np.array_equal(a[1].transpose(1, 2, 0), image[19:42, 29:52])


def test_uint8_bilinear_matches_float_bilinear_rounded() -> None:
    rng = np.random.default_rng(1)
    image8 = rng.integers(0, 256, (64, 64, 3), dtype=np.uint8)
    centres = rng.uniform(12, 51, (50, 2))
    a = extract_crops(image8, centres, 23, "bilinear")
    b = extract_crops(image8.astype(np.float32), centres, 23, "bilinear")
    assert a.dtype == np.uint8
    assert np.abs(a.astype(np.float32) - b).max() <= 0.5 + 1e-3


def test_crops_outside_the_image_are_refused() -> None:
    image = np.zeros((50, 50, 3), np.float32)
    with pytest.raises(ValueError, match="outside"):
        extract_crops(image, np.array([[10.4, 25.0]]), 23)
    # A centre exactly on the last valid position still works for both samplings.
    for sampling in ("bilinear", "nearest"):
        crop = extract_crops(image, np.array([[38.0, 38.0]]), 23, sampling)  # type: ignore[arg-type]
        assert crop.shape == (1, 3, 23, 23)
    with pytest.raises(ValueError, match="odd"):
        extract_crops(image, np.array([[25.0, 25.0]]), 22)


# --------------------------------------------------------------------------- flower stacks
@pytest.mark.parametrize(("rings", "channels"), [(0, 3), (1, 21), (2, 57)])
def test_stack_channel_blocks_are_the_member_crops(rings: int, channels: int) -> None:
    grid = small_grid(320, 288, rotation_rad=-0.02)
    image = coordinate_image(*grid.image_size)
    stacks, lens_index = flower_stacks(image, grid, rings=rings, size=23)
    assert stacks.shape == (len(lens_index), channels, 23, 23) and stacks.dtype == np.float32
    assert np.array_equal(lens_index, np.flatnonzero(grid.stack_inside(23, rings)))
    assert len(lens_index) > 0
    members = grid.stack_members(rings)[lens_index]
    for k in range(members.shape[1]):
        xy = stacks[:, 3 * k : 3 * k + 2, 11, 11]
        assert np.abs(xy - grid.centres[members[:, k]]).max() < 1e-3
    # Each block is a whole crop, e.g. the pixel right of centre is one pixel further along x.
    assert np.allclose(stacks[:, 3 * (members.shape[1] - 1), 11, 12],
                       grid.centres[members[:, -1], 0] + 1, atol=1e-3)


def test_ring1_neighbours_sit_one_pitch_away_in_documented_order() -> None:
    grid = small_grid(320, 288)
    image = coordinate_image(*grid.image_size)
    stacks, _ = flower_stacks(image, grid, rings=1)
    centre = stacks[:, 0:2, 11, 11]
    for k in range(1, 7):
        d = stacks[:, 3 * k : 3 * k + 2, 11, 11] - centre
        assert np.allclose(np.hypot(d[:, 0], d[:, 1]), grid.pitch_px, atol=1e-3)
        angle = np.degrees(np.arctan2(d[:, 1], d[:, 0]))
        assert np.allclose((angle - (k - 1) * 60.0 + 180.0) % 360.0 - 180.0, 0.0, atol=1e-3)


def test_stacks_keep_uint8_and_exclude_border_lenses() -> None:
    grid = small_grid()
    rng = np.random.default_rng(0)
    image = rng.integers(0, 256, (grid.image_size[1], grid.image_size[0], 3), dtype=np.uint8)
    stacks, lens_index = flower_stacks(image, grid)
    assert stacks.dtype == np.uint8
    assert set(lens_index.tolist()) == set(np.flatnonzero(grid.stack_inside(23, 1)).tolist())
    outside = np.flatnonzero(~grid.stack_inside(23, 1))
    with pytest.raises(ValueError):
        flower_stacks(image, grid, lens_index=outside[:1])
    with pytest.raises(ValueError, match="grid"):
        flower_stacks(image[:-2], grid)
    # float64 input is computed in float32
    f64, _ = flower_stacks(image.astype(np.float64), grid)
    assert f64.dtype == np.float32 and np.array_equal(stack_lenses(grid), lens_index)


# --------------------------------------------------------------------------- canonical pitch
def pitch_grid(pitch_px: float, w: int = 300, h: int = 260, **kw) -> MicrolensGrid:
    """A grid of any pitch (the optics do not matter to the crops)."""
    return MicrolensGrid((w, h), pitch_px, ((w - 1) / 2, (h - 1) / 2), **kw)


def test_canonical_scale_keeps_r5_like_native() -> None:
    assert stack_scale(CAMERA.micro_image_pitch_px) == 1.0  # 23.499 px: within the tolerance
    assert stack_scale(38.3738) == pytest.approx(38.3738 / CANONICAL_PITCH_PX)
    assert stack_scale(38.3738, None) == 1.0
    assert antialias_sigma(0.99) == 0.0 and antialias_sigma(2.0) == pytest.approx(0.5 * 3**0.5)
    assert crop_footprint(23, 1.0) == 23
    grid = small_grid(256, 224, rotation_rad=0.01)
    image = np.random.default_rng(3).random((224, 256, 3), dtype=np.float32)
    a, ia = flower_stacks(image, grid)
    b, ib = flower_stacks(image, grid, target_pitch_px=None)
    assert np.array_equal(ia, ib) and np.array_equal(a, b)  # the shipped weights' inputs


@pytest.mark.parametrize("pitch", [30.0, 38.3738, 20.0])
def test_canonical_crops_equal_prefiltered_map_coordinates(pitch: float) -> None:
    """Reference: scipy's Gaussian prefilter (same sigma and truncation) and bilinear
    ``map_coordinates`` at the exact positions ``c + s (i - h, j - h)``."""
    from scipy import ndimage

    scale = stack_scale(pitch)
    rng = np.random.default_rng(4)
    image = rng.random((150, 160, 3)).astype(np.float32)
    half = (crop_footprint(23, scale) - 1) / 2
    centres = rng.uniform(half, np.array([160, 150]) - 1 - half, (25, 2))
    crops = extract_crops(image, centres, 23, scale=scale)
    assert crops.shape == (25, 3, 23, 23) and crops.dtype == np.float32
    sigma = antialias_sigma(scale)
    t = (np.arange(23) - 11) * scale
    for ch in range(3):
        plane = image[..., ch].astype(np.float64)
        if sigma > 0:
            plane = ndimage.gaussian_filter(plane, sigma, truncate=4.0)
        for n, (x, y) in enumerate(centres):
            yy, xx = np.meshgrid(y + t, x + t, indexing="ij")
            ref = ndimage.map_coordinates(plane, [yy, xx], order=1)
            assert np.abs(crops[n, ch] - ref).max() < 2e-6
    u8 = extract_crops(to_uint8(image), centres, 23, scale=scale)
    f = extract_crops(to_uint8(image).astype(np.float32), centres, 23, scale=scale)
    assert u8.dtype == np.uint8 and np.abs(u8 - f).max() <= 0.5 + 1e-3


@pytest.mark.parametrize("pitch", [30.0, 38.3738])
def test_canonical_stacks_show_the_lattice_in_canonical_pixels(pitch: float) -> None:
    """A coordinate image is linear, so prefilter and bilinear reproduce it exactly: crop
    pixel (i, j) of member k holds member k's centre + s (j - 11, i - 11)."""
    grid = pitch_grid(pitch, 320, 300, orientation="columns", rotation_rad=0.02)
    scale = stack_scale(pitch)
    image = coordinate_image(*grid.image_size)
    stacks, lens_index = flower_stacks(image, grid, rings=1)
    assert len(lens_index) > 0 and stacks.shape == (len(lens_index), 21, 23, 23)
    assert np.array_equal(lens_index, np.flatnonzero(
        grid.stack_inside(crop_footprint(23, scale), 1)))
    assert np.array_equal(stack_lenses(grid), lens_index)
    members = grid.stack_members(1)[lens_index]
    jj, ii = np.meshgrid(np.arange(23) - 11.0, np.arange(23) - 11.0)
    for k in range(7):
        c = grid.centres[members[:, k]]
        assert np.abs(stacks[:, 3 * k] - (c[:, 0, None, None] + scale * jj)).max() < 2e-3
        assert np.abs(stacks[:, 3 * k + 1] - (c[:, 1, None, None] + scale * ii)).max() < 2e-3
    # Ring-1 members sit one canonical pitch from the centre in stack pixels.
    d = (grid.centres[members[:, 1:]] - grid.centres[members[:, :1]]) / scale
    assert np.allclose(np.hypot(d[..., 0], d[..., 1]), pitch / scale)
    assert np.allclose(pitch / scale, CANONICAL_PITCH_PX)
    # Depth targets follow the same resampling.
    depth = (0.5 + 1e-3 * image[..., 0] + 2e-3 * image[..., 1]).astype(np.float32)
    target, mask, centre = stack_targets(depth, grid, lens_index)
    c = grid.centres[lens_index]
    assert mask.all()
    assert np.allclose(centre, 0.5 + 1e-3 * c[:, 0] + 2e-3 * c[:, 1], rtol=1e-5)
    full = (0.5 + 1e-3 * (c[:, 0, None, None] + scale * jj)
            + 2e-3 * (c[:, 1, None, None] + scale * ii))
    assert np.allclose(target[:, 0], full, rtol=1e-5)


def test_canonical_downsampling_is_anti_aliased() -> None:
    """A pattern above the canonical Nyquist frequency aliases into a low-frequency ghost
    without the prefilter; with it, it is attenuated."""
    from scipy import ndimage

    pitch = 47.0  # scale 2: the canonical grid samples every second pixel
    scale = stack_scale(pitch)
    ys, xs = np.mgrid[0:200, 0:200].astype(np.float64)
    stripes = 0.5 + 0.4 * np.cos(2 * np.pi * 0.45 * xs)  # 0.9 cycles / canonical px
    image = np.repeat(stripes[..., None], 3, axis=2).astype(np.float32)
    centres = np.array([[100.0, 99.6], [90.0, 110.0]])  # integer x: exact samples
    crops = extract_crops(image, centres, 23, scale=scale)
    t = (np.arange(23) - 11) * scale
    naive = np.stack([ndimage.map_coordinates(stripes, np.meshgrid(y + t, x + t, indexing="ij"),
                                              order=1) for x, y in centres])
    assert naive.std(axis=(1, 2)).min() > 0.2  # a strong alias
    assert crops[:, 0].std(axis=(1, 2)).max() < 0.1 * naive.std(axis=(1, 2)).min()


def test_resampled_crops_refuse_nearest_and_outside() -> None:
    image = np.zeros((80, 80, 3), np.float32)
    with pytest.raises(ValueError, match="bilinear"):
        extract_crops(image, np.array([[40.0, 40.0]]), 23, "nearest", scale=1.5)
    with pytest.raises(ValueError, match="outside"):
        extract_crops(image, np.array([[18.0, 40.0]]), 23, scale=1.5)
    half = (crop_footprint(23, 1.5) - 1) // 2
    assert extract_crops(image, np.array([[half, 79.0 - half]]), 23, scale=1.5).shape == (
        1, 3, 23, 23)


# --------------------------------------------------------------------------- targets
@pytest.mark.parametrize("sampling", ["bilinear", "nearest"])
def test_targets_line_up_with_a_gradient_depth_map(sampling: str) -> None:
    grid = small_grid(320, 288, rotation_rad=0.01)
    w, h = grid.image_size
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    a, b, c = 0.8, 2e-3, -1e-3
    depth = (a + b * xs + c * ys).astype(np.float32)
    depth[:60, :] = np.nan  # unknown band at the top
    lens_index = stack_lenses(grid)
    target, mask, centre = stack_targets(depth, grid, lens_index, 23, sampling)  # type: ignore[arg-type]
    n = len(lens_index)
    assert target.shape == (n, 1, 23, 23) and target.dtype == np.float32
    assert mask.shape == (n, 1, 23, 23) and mask.dtype == np.bool_
    assert centre.shape == (n,) and centre.dtype == np.float32
    cxy = grid.centres[lens_index] + crop_centre_offsets(grid.centres[lens_index], sampling)  # type: ignore[arg-type]
    analytic = a + b * cxy[:, 0] + c * cxy[:, 1]
    known = cxy[:, 1] > 61
    assert np.all(np.abs(centre[known] / analytic[known] - 1) < 1e-4)
    assert np.all(np.isnan(centre[cxy[:, 1] < 59]))
    # Every pixel of the target: crop pixel (i, j) sits at (cx + j - 11, cy + i - 11).
    jj, ii = np.meshgrid(np.arange(23) - 11, np.arange(23) - 11)
    px = cxy[:, 0, None, None] + jj
    py = cxy[:, 1, None, None] + ii
    full = a + b * px + c * py
    assert np.all(np.abs(target[:, 0][mask[:, 0]] / full[mask[:, 0]] - 1) < 1e-4)
    assert not mask[:, 0][py < 59].any() and mask[:, 0][py > 61].all()
    assert (target[~mask] == 0).all()


def test_targets_mask_isolated_nan_pixels() -> None:
    grid = small_grid()
    depth = np.ones((grid.image_size[1], grid.image_size[0]), np.float32)
    lens_index = stack_lenses(grid)
    cx, cy = np.floor(grid.centres[lens_index[0]]).astype(int)
    depth[cy, cx] = np.nan
    target, mask, centre = stack_targets(depth, grid, lens_index)
    assert np.isnan(centre[0]) and not mask[0, 0, 11, 11]
    assert mask[0].sum() >= 23 * 23 - 4 and np.isfinite(centre[1:]).all()


# --------------------------------------------------------------------------- texture
def test_texture_score_is_contrast_invariant_and_ignores_the_rim() -> None:
    rng = np.random.default_rng(0)
    s = 23
    flat = np.full((1, 3, s, s), 0.5, np.float32)
    textured = (0.5 + 0.2 * rng.standard_normal((1, 3, s, s))).astype(np.float32)
    yy, xx = np.mgrid[0:s, 0:s] - 11
    disc = (xx**2 + yy**2 <= 9.5**2).astype(np.float32)
    both = np.concatenate([flat, textured, flat * disc, flat * 0.3, textured * 0.5])
    score = texture_score(both, eps=0.0)
    assert score.shape == (5,) and score.dtype == np.float32
    assert score[0] == pytest.approx(0.0, abs=1e-6)
    assert score[1] > 0.1
    assert score[2] == pytest.approx(0.0, abs=1e-6)  # the disc edge is not texture
    assert score[3] == pytest.approx(0.0, abs=1e-6)
    assert score[4] == pytest.approx(score[1], rel=1e-4)  # contrast-invariant
    assert texture_score(to_uint8(both))[1] == pytest.approx(texture_score(both)[1], rel=0.02)


# --------------------------------------------------------------------------- capture -> stacks
def _synthetic_capture(w: int = 192, h: int = 160, seed: int = 0) -> Capture:
    calib = Calibration.for_camera(CAMERA, (w, h))
    raw, white, truth = synthetic_plenoptic(calib.grid, R_MI, seed=seed)
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    depth = (0.5 + 1e-3 * xs + 5e-4 * ys).astype(np.float32)
    return Capture(raw=raw, calibration=calib, white=white, raw_rgb=truth, depth_gt=depth)


def test_capture_stacks_one_call() -> None:
    capture = _synthetic_capture()
    batch = capture_stacks(capture, rings=1)
    assert isinstance(batch, StackBatch)
    n = len(batch)
    assert batch.stacks.shape == (n, 21, 23, 23) and batch.stacks.dtype == np.float32
    assert np.array_equal(batch.lens_index, np.flatnonzero(capture.grid.stack_inside(23, 1)))
    assert np.array_equal(batch.centres, capture.grid.centres[batch.lens_index])
    assert batch.texture.shape == (n,) and np.all(batch.texture > 0)
    assert batch.image.shape == (160, 192, 3) and batch.image.dtype == np.float32
    assert 0.0 <= batch.stacks.min() and batch.stacks.max() <= 1.0
    # Centre-crop pixels are the demosaiced image (bilinear at the exact centre).
    direct = extract_crops(batch.image, batch.centres, 23)
    assert np.array_equal(batch.stacks[:, :3], direct)
    u8 = capture_stacks(capture, rings=1, dtype=np.uint8)
    assert u8.stacks.dtype == np.uint8
    assert np.abs(u8.stacks / 255.0 - batch.stacks).max() <= 0.5 / 255 + 1e-6
    assert [s.stop - s.start for s in batch.batches(4)][:1] == [min(4, n)]
    with pytest.raises(dataclasses.FrozenInstanceError):
        batch.rings = 2  # type: ignore[misc]
    opencv = capture_stacks(capture, rings=0, demosaic_method="opencv")
    assert opencv.stacks.shape[1] == 3


def test_stacks_are_assembled_from_each_lens_crop_on_demand() -> None:
    """The unassembled batch (crops once per lens + member rows) gives the very stacks that
    flower_stacks builds, whole, by rows, and through a reused buffer."""
    capture = _synthetic_capture()
    batch = capture_stacks(capture, rings=1)
    image = demosaic_capture(capture)
    whole, lens_index = flower_stacks(image, capture.grid, rings=1)
    assert np.array_equal(lens_index, batch.lens_index)
    assert np.array_equal(batch.stacks, whole)
    # Every lens is cropped once: fewer crops than stack members, each member a crop row.
    assert len(batch.crops) < batch.members.size and batch.channels == 21
    rows = np.array([5, 0, len(batch) - 1, 5])
    assert np.array_equal(batch.gather(rows), whole[rows])
    buffer = np.full((8, 21, 23, 23), np.nan, np.float32)
    got = batch.gather(rows, out=buffer)
    assert np.shares_memory(got, buffer) and np.array_equal(got, whole[rows])
    assert np.isnan(buffer[len(rows):]).all()  # only the rows asked for are written
    with pytest.raises(ValueError, match="cannot hold"):
        batch.gather(np.arange(9), out=buffer)
    with pytest.raises(ValueError, match="cannot hold"):
        batch.gather(rows, out=buffer.astype(np.float64))
    u8 = capture_stacks(capture, rings=1, dtype=np.uint8)
    # Quantising the crops equals quantising the assembled stacks.
    assert np.array_equal(u8.stacks, to_uint8(whole))


def test_lens_mask_from_grid_radius_and_border() -> None:
    grid = small_grid()
    mask = lens_mask(None, grid, radius_px=9.0)
    centres = grid.centres
    ys, xs = np.nonzero(mask)
    from plenodepth.stacks.demosaic import lens_labels

    lab = lens_labels(grid)[ys, xs]
    d = np.hypot(xs - centres[lab, 0], ys - centres[lab, 1])
    assert d.max() < 9.0 and mask.sum() > 0.8 * np.pi * 81 * 4
    eroded = lens_mask(None, grid.replace(lens_border_px=1.0), radius_px=9.0)
    assert eroded.sum() < mask.sum() and not (eroded & ~mask).any()
    _, white, _ = synthetic_plenoptic(grid, R_MI, noise=False)
    from_white = lens_mask(white, None)
    assert from_white[white > 0.5 * white.max()].all() and not from_white[white == 0].any()
