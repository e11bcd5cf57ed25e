"""Optics: thin-lens conversions, presets and the published R12-A values."""

from __future__ import annotations

import numpy as np
import pytest

from plenodepth.errors import CalibrationError
from plenodepth.optics import Camera


@pytest.fixture(scope="module")
def r5() -> Camera:
    return Camera.preset("r5-like")


def test_r5_like_matches_reference_values(r5: Camera) -> None:
    assert r5.sensor_px == (2048, 2048)
    assert r5.mla_distance_mm == pytest.approx(24.6425, abs=5e-4)
    assert r5.micro_image_pitch_px == pytest.approx(23.50, abs=0.01)
    assert r5.micro_image_radius_px == pytest.approx(11.1, abs=0.05)
    v = r5.virtual_depth([0.3, 0.5, 1.0, 2.0])
    np.testing.assert_allclose(v, [7.80, 4.97, 2.96, 2.00], atol=0.01)
    assert r5.virtual_depth(2.0) == pytest.approx(2.0, abs=1e-12)
    np.testing.assert_allclose(r5.lens_virtual_depths, [2.29, 3.20, 5.33], atol=1e-9)
    np.testing.assert_allclose(r5.lens_focal_lengths_mm, [0.598, 0.490, 0.415], atol=1e-3)


def test_round_trip_is_exact(r5: Camera) -> None:
    z = np.geomspace(0.05, 500.0, 2000)
    for cam in (r5, Camera.preset("r12-a")):
        back = cam.object_distance(cam.virtual_depth(z))
        np.testing.assert_allclose(back, z, rtol=1e-9)
    v = np.linspace(1.5, 12.0, 500)
    np.testing.assert_allclose(r5.virtual_depth(r5.object_distance(v)), v, rtol=1e-9)


def test_object_distance_matches_independent_thin_lens(r5: Camera) -> None:
    # Gaussian lens equation 1/F = 1/z + 1/b with b = D + v B, solved independently.
    v = np.array([2.0, 3.0, 5.0])
    b = r5.mla_distance_mm + v * r5.sensor_distance_mm
    z_ref = 1.0 / (1.0 / r5.focal_length_mm - 1.0 / b) * 1e-3
    np.testing.assert_allclose(r5.object_distance(v), z_ref, rtol=1e-12)


def test_unreachable_virtual_depth_is_nan(r5: Camera) -> None:
    # D + v B <= F: the image would lie in front of the focal plane: no real object.
    v_bad = (r5.focal_length_mm - r5.mla_distance_mm) / r5.sensor_distance_mm - 1.0
    assert np.isnan(r5.object_distance(v_bad))


def test_r12a_published_focus_distances() -> None:
    cam = Camera.preset("r12-a")
    assert cam.object_distance(2.0) * 1e3 == pytest.approx(375, abs=1.0)
    planes = [cam.object_distance(v) * 1e3 for v in cam.lens_virtual_depths]
    np.testing.assert_allclose(planes, [370, 364, 368], atol=1.0)
    # COMPOTE's calibrated 374 / 366 / 371 mm: the thin-lens model lands within ~1 %.
    np.testing.assert_allclose(planes, [374, 366, 371], rtol=0.012)
    assert cam.micro_image_pitch_px == pytest.approx(23.31, abs=1e-9)


def test_disparity_inverse_and_textbook_limit(r5: Camera) -> None:
    v = np.linspace(1.8, 9.0, 50)
    base = r5.micro_image_pitch_px
    d = r5.disparity_px(v, base)
    np.testing.assert_allclose(r5.virtual_depth_from_disparity(d, base), v, rtol=1e-12)
    # Exact mapping differs from the textbook d / v by the factor (D + vB) / (D + B).
    ratio = d / (base / v)
    expected = (r5.mla_distance_mm + v * r5.sensor_distance_mm) / (
        r5.mla_distance_mm + r5.sensor_distance_mm
    )
    np.testing.assert_allclose(ratio, expected, rtol=1e-12)
    assert np.all(np.abs(ratio - 1) < 0.12)


def test_depth_yardstick_matches_reference(r5: Camera) -> None:
    err_mm = r5.depth_error_from_disparity_error([0.3, 1.0, 2.0], 0.1) * 1e3
    np.testing.assert_allclose(err_mm, [10.6, 19.0, 36.0], rtol=0.03)
    # Longer baselines shrink the error.
    longer = r5.depth_error_from_disparity_error(1.0, 0.1, baseline_px=2 * r5.micro_image_pitch_px)
    assert longer < 0.6 * err_mm[1] * 1e-3


def test_focus_ranges_cover_working_range(r5: Camera) -> None:
    ranges = [r5.focus_range(t) for t in range(3)]
    for t, (lo, hi) in enumerate(ranges):
        vi = r5.lens_virtual_depths[t]
        assert lo < vi < hi
        assert r5.blur_radius_px(lo, t) == pytest.approx(1.0)
        assert r5.blur_radius_px(hi, t) == pytest.approx(1.0)
    # Neighbouring types overlap, so every depth in the range is sharp for some type.
    assert ranges[0][1] > ranges[1][0] and ranges[1][1] > ranges[2][0]
    near, far = r5.working_range_m()
    assert near < 0.3 and far > 2.0
    v = r5.virtual_depth(np.array([2.0, 1.0, 0.4]))
    np.testing.assert_array_equal(r5.best_lens_type(v), [0, 1, 2])


def test_presets_and_serialisation() -> None:
    assert set(Camera.preset_names()) >= {"r5-like", "r12-a"}
    for name in Camera.preset_names():
        cam = Camera.preset(name)
        assert Camera.from_dict(cam.to_dict()) == cam
    with pytest.raises(CalibrationError, match="unknown camera preset"):
        Camera.preset("lytro")


def test_invalid_optics_rejected(r5: Camera) -> None:
    data = r5.to_dict()
    data["lens_focal_lengths_mm"] = [0.2, 0.5, 0.6]  # f < B is not Galilean
    with pytest.raises(CalibrationError, match="Galilean"):
        Camera.from_dict(data)
    data = r5.to_dict()
    data["f_number"] = -1
    with pytest.raises(CalibrationError, match="f_number"):
        Camera.from_dict(data)
