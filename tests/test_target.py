"""Camera-independent targets: metres <-> apparent virtual depth (plenodepth.sparse.target)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from plenodepth.optics import Camera
from plenodepth.sparse.target import metres_to_camera_target, metres_to_target, target_to_metres

PRESETS = ["r5-like", "r12-a", "r29-like", "r42-like"]


@pytest.mark.parametrize("name", PRESETS)
def test_apparent_depth_is_baseline_over_disparity(name: str) -> None:
    # Independent route: the exact disparity between micro-images one pitch apart.
    cam = Camera.preset(name)
    z = np.geomspace(*cam.scene_depth_range_m(), 9)
    q = cam.apparent_virtual_depth(z)
    mu = cam.micro_image_pitch_px
    np.testing.assert_allclose(q, mu / cam.disparity_px(cam.virtual_depth(z), mu), rtol=1e-12)
    np.testing.assert_allclose(cam.object_distance_from_apparent(q), z, rtol=1e-10)


@pytest.mark.parametrize("name", PRESETS)
def test_metres_to_target_matches_camera_in_numpy_and_torch(name: str) -> None:
    cam = Camera.preset(name)
    z = np.geomspace(*cam.scene_depth_range_m(), 6)
    optics = np.tile([cam.mla_distance_mm, cam.sensor_distance_mm, cam.focal_length_mm], (6, 1))
    np.testing.assert_allclose(metres_to_target(z, optics, "apparent"),
                               cam.apparent_virtual_depth(z), rtol=1e-12)  # fmt: skip
    maps = torch.as_tensor(z, dtype=torch.float64)[:, None, None, None].expand(6, 1, 3, 3)
    q = metres_to_target(maps, torch.as_tensor(optics), "apparent")
    np.testing.assert_allclose(q[:, 0, 1, 1].numpy(), cam.apparent_virtual_depth(z), rtol=1e-12)
    assert metres_to_target(z, optics, "metric") is z
    # Nothing at or inside the focal length has an image: NaN, not a number.
    inside = np.array([0.5 * cam.focal_length_mm * 1e-3])
    assert np.isnan(metres_to_target(inside, optics[:1], "apparent")).all()


@pytest.mark.parametrize("name", PRESETS)
def test_uncertainty_converts_by_the_log_derivative(name: str) -> None:
    cam = Camera.preset(name)
    q = cam.apparent_virtual_depth(np.geomspace(*cam.scene_depth_range_m(), 5))
    z, unc = target_to_metres(q, np.full(5, 0.01), cam, "apparent")
    z64 = cam.object_distance_from_apparent(q)
    np.testing.assert_allclose(z, z64, rtol=1e-6)
    # A 1 % error in q moves z by (to first order) 1 % times |dln z / dln q|, by differences.
    dz = np.abs(cam.object_distance_from_apparent(q * 1.0001) / z64 - 1.0) / 1e-4
    np.testing.assert_allclose(unc, 0.01 * dz, rtol=1e-3)


def test_metres_to_camera_target_inverts_target_to_metres() -> None:
    cam = Camera.preset("r12-a")
    q = np.array([2.0, 2.5, 3.5, 6.0])
    u = np.array([0.02, 0.03, 0.05, 0.1])
    z, u_m = target_to_metres(q, u, cam, "apparent")
    assert u_m is not None
    q_back, u_back = metres_to_camera_target(z, u_m, cam, "apparent")
    np.testing.assert_allclose(q_back, q, rtol=1e-5)
    np.testing.assert_allclose(u_back, u, rtol=1e-5)
    z2, u2 = metres_to_camera_target(z, u_m, None, "metric")  # a metric network: as it is
    np.testing.assert_array_equal(z2, z)
    np.testing.assert_array_equal(u2, u_m)
