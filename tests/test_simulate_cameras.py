"""Simulating any camera inside its working range (issue 14): presets and calibration.json
cameras, centred crops that keep every lens in place, scene depths that follow the camera, and
a white-image calibration round trip on a rows and a columns camera.

Small crops and one ray per raw pixel keep this file fast; the figures each check measured are
in comments next to its tolerance.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from plenodepth.calibration import Calibration, calibrate_white_file, save_calibration
from plenodepth.capture import load_capture
from plenodepth.cli import main
from plenodepth.errors import PlenodepthError
from plenodepth.grid import MicrolensGrid, hex_round
from plenodepth.optics import Camera
from plenodepth.simulate import Scene, depth_ground_truth, simulate_dataset
from plenodepth.simulate.dataset import resolve_calibration

R12 = Camera.preset("r12-a")


def _scene_info(folder: Path) -> dict:
    return json.loads((folder / "scene.json").read_text(encoding="utf-8"))


# ------------------------------------------------------------------------------ depth ranges
def test_r12a_captures_lie_in_its_working_range(tmp_path: Path) -> None:
    """r12-a focuses only 0.353-0.376 m: its captures must lie there, not at 0.3-2 m."""
    near, far = R12.working_range_m()
    folders = simulate_dataset(tmp_path / "r12", 3, seed=0, camera="r12-a", size=(256, 256),
                               samples=1, progress=False)  # fmt: skip
    for folder in folders:
        cap = load_capture(folder)
        z = cap.depth_gt
        inside = float(np.mean((z >= near) & (z <= far)))
        assert inside >= 0.9, (folder.name, inside)  # measured 96.0 / 100 / 100 %
        info = _scene_info(folder)
        assert info["depth_range_m"] == list(R12.scene_depth_range_m())
        lo, hi = info["depth_range_m"]
        assert info["depth_in_range_fraction"] == pytest.approx(
            float(np.mean((z >= lo) & (z <= hi)))
        )
        total = sum(info[f"depth_{k}_fraction"] for k in ("in_range", "nearer", "farther"))
        assert total == pytest.approx(1.0)  # no NaN: the wall closes the scene


def test_scene_depths_follow_the_camera_with_a_small_share_outside() -> None:
    """Geometry only (64 x 64 depth maps over each crop's field of view): every camera's random
    scenes fill its own range, wall in the far part, with a few per cent outside it."""
    for name, size in (("r12-a", 256), ("r29-like", 512)):
        cam = Camera.preset(name).with_sensor(size, size)
        low = dataclasses.replace(cam, width_px=64, height_px=64,
                                  pixel_size_mm=cam.pixel_size_mm * size / 64)  # same view
        near, far = cam.scene_depth_range_m()
        out, inside, medians = [], [], []
        for seed in range(60):
            scene = Scene.random(seed, cam)
            assert scene.depth_range_m == (near, far)
            z = depth_ground_truth(scene, low)
            assert np.isfinite(z).all()
            share = float(np.mean((z >= near) & (z <= far)))
            inside.append(share)
            out.append(1.0 - share)
            medians.append(float(np.median(z)))
        # Some per cent outside, never much in one scene (measured 2.3 % pooled, worst 8 %).
        assert 0.01 < np.mean(out) < 0.08 and min(inside) >= 0.9, (name, np.mean(out))
        # Uniform in inverse depth with the wall at the far end: medians spread over the range.
        inv = (1.0 / np.asarray(medians) - 1.0 / far) / (1.0 / near - 1.0 / far)
        assert 0.0 < inv.min() and inv.max() < 1.0 and np.median(inv) < 0.5
    # The out-of-range element is drawn last: the in-range content of a seed does not move.
    cam = R12.with_sensor(256, 256)
    kinds = set()
    for seed in range(30):
        plain = Scene.random(seed, cam, outside=0.0).primitives
        full = Scene.random(seed, cam).primitives
        if full == plain:
            kinds.add("none")
        elif full[:-1] == plain:
            kinds.add("near")  # a foreground patch nearer than z_near
            assert full[-1].centre[2] < cam.scene_depth_range_m()[0]
        else:
            kinds.add("far")  # the wall became a board, a background lies beyond z_far
            assert full[2:] == plain[1:] and full[1].half_size is not None
            assert full[0].centre[2] > cam.scene_depth_range_m()[1]
    assert kinds == {"none", "near", "far"}


def test_depth_range_default_and_override_from_the_cli(tmp_path: Path, capsys) -> None:
    base = ["--camera", "r5-like", "--size", "96", "96", "--samples", "1", "--scenes", "2"]
    assert main(["simulate", str(tmp_path / "a"), *base]) == 0
    line = capsys.readouterr().out.strip()
    assert "depth_gt in 0.292-2.000 m" in line
    for i in range(2):
        info = _scene_info(tmp_path / "a" / f"scene_{i:04d}")
        assert info["depth_range_m"] == pytest.approx([0.2922704, 2.0])
    assert main(["simulate", str(tmp_path / "b"), *base, "--depth-range", "0.5", "0.8"]) == 0
    assert "depth_gt in 0.500-0.800 m" in capsys.readouterr().out
    for i in range(2):
        folder = tmp_path / "b" / f"scene_{i:04d}"
        info = _scene_info(folder)
        assert info["depth_range_m"] == [0.5, 0.8]
        assert info["scene"]["depth_range_m"] == [0.5, 0.8]
        z = load_capture(folder).depth_gt
        assert np.mean((z >= 0.5) & (z <= 0.8)) >= 0.9
        assert info["depth_in_range_fraction"] >= 0.9
    for bad in (["0.8", "0.5"], ["0.01", "0.5"], ["nan", "1"]):
        assert main(["simulate", str(tmp_path / "c"), *base, "--depth-range", *bad]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "depth range" in err[0], err
    assert not (tmp_path / "c").exists()


# ------------------------------------------------------------------------------ calibration.json
def _columns_camera() -> Camera:
    """r29-like optics with a 35 px micro-image pitch; micro-images just touch
    (``N = F B / (D p)``)."""
    cam = Camera.preset("r29-like")
    d, b = cam.mla_distance_mm, cam.sensor_distance_mm
    p = 35.0 * cam.pixel_size_mm * d / (d + b)
    return dataclasses.replace(cam, name="r29-35px", pitch_mm=p,
                               f_number=cam.focal_length_mm * b / (d * p))  # fmt: skip


@pytest.mark.parametrize(
    ("camera", "orientation", "rotation", "shift", "size"),
    [
        (R12, "rows", 0.0021, (5.3, -3.7), (256, 240)),
        (_columns_camera(), "columns", -0.0032, (11.2, 6.9), (384, 352)),
    ],
    ids=["r12-a-rows", "r29-35px-columns"],
)
def test_calibration_json_round_trips_through_the_white_image(
    tmp_path: Path, camera: Camera, orientation: str, rotation: float, shift, size
) -> None:
    """simulate --camera calibration.json renders exactly that grid (cropped around the optical
    axis), and the white-image calibration gets it back."""
    w, h = camera.sensor_px
    full = MicrolensGrid(
        image_size=(w, h),
        pitch_px=camera.micro_image_pitch_px,
        reference_px=((w - 1) / 2 + shift[0], (h - 1) / 2 + shift[1]),
        rotation_rad=rotation,
        orientation=orientation,
        type_map=(2, 0, 1),
    )
    path = tmp_path / "calibration.json"
    save_calibration(Calibration(grid=full, camera=camera, source="test"), path)
    out = tmp_path / "sim"
    size_args = [str(v) for v in size]
    assert main(["simulate", str(out), "--camera", str(path), "--size", *size_args,
                 "--samples", "1"]) == 0  # fmt: skip
    folder = out / "scene_0000"
    cap = load_capture(folder)
    truth = cap.calibration.grid
    assert cap.size == size and cap.calibration.camera == camera.with_sensor(*size)
    # Every lens keeps its place relative to the optical axis and its type.
    offset = 0.5 * (np.array([w, h]) - np.array(size))
    assert np.allclose(full.axial_to_xy(truth.axial) - offset, truth.centres, atol=1e-9)
    assert np.array_equal(full.types[full.index_of(truth.axial)], truth.types)
    assert truth.orientation == orientation and truth.type_map == (2, 0, 1)
    # The depth range is the camera's (r12-a 0.353-0.375 m, r29-35px 0.67-2.91 m).
    assert _scene_info(folder)["depth_range_m"] == list(camera.scene_depth_range_m())

    fit, _ = calibrate_white_file(cap.white, folder / "white.png")
    grid = fit.grid
    assert grid.orientation == orientation
    assert abs(grid.pitch_px - truth.pitch_px) < 0.05  # measured 0.0003 (rows), 0.0009 px
    centres = truth.centres
    found = grid.axial_to_xy(hex_round(grid.xy_to_axial(centres)))
    rms = float(np.sqrt(np.mean(np.sum((found - centres) ** 2, axis=1))))
    assert rms < 0.2, rms  # measured 0.002 (rows), 0.013 px (columns)


def test_calibration_json_mistakes_are_one_clear_line(tmp_path: Path, capsys) -> None:
    grid = MicrolensGrid.for_camera(R12)
    bare = tmp_path / "grid-only.json"
    save_calibration(Calibration(grid=grid, camera=None, source="raytrix"), bare)
    assert main(["simulate", str(tmp_path / "o"), "--camera", str(bare), "--size", "96", "96"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no camera block" in err[0]
    assert "plenodepth calibrate --raytrix" in err[0] and "--focus-distance-m" in err[0]
    other = tmp_path / "mismatch.json"
    save_calibration(Calibration(grid=grid.replace(pitch_px=25.0), camera=R12), other)
    with pytest.raises(PlenodepthError, match="pitch"):
        resolve_calibration(other, (96, 96))
    with pytest.raises(PlenodepthError, match="not a camera preset"):
        resolve_calibration("r99-like", None)
    with pytest.raises(PlenodepthError, match="larger than"):
        resolve_calibration(Calibration.for_camera(R12.with_sensor(128, 128)), (256, 256))
    assert not (tmp_path / "o").exists()


# ------------------------------------------------------------------------------ drawn cameras
def test_random_cameras_differ_per_scene_and_follow_their_seed(tmp_path: Path) -> None:
    from plenodepth.envelope import TRAINING_ENVELOPE
    from plenodepth.simulate.cameras import draw_calibration

    folders = simulate_dataset(tmp_path / "a", 3, seed=4, camera="random", size=(96, 96),
                               samples=1, progress=False)  # fmt: skip
    pitches = []
    for f in folders:
        cap = load_capture(f)
        cam, grid = cap.camera, cap.grid
        assert cam is not None and TRAINING_ENVELOPE.violations(cam, grid) == []
        # 96 canonical px = 4 lenses across on every camera, whatever its pitch.
        assert cam.width_px == round(4 * grid.pitch_px)
        assert abs(grid.pitch_px / cam.micro_image_pitch_px - 1.0) < 1e-9
        lo, hi = cam.scene_depth_range_m()
        inside = (cap.depth_gt >= lo * 0.999) & (cap.depth_gt <= hi * 1.001)
        assert inside.mean() > 0.85  # the scene follows its own camera (2-8 % put outside)
        pitches.append(grid.pitch_px)
    assert len(set(pitches)) == 3
    # Scene i's camera comes from the scene's seed alone (shards and reruns agree).
    again = draw_calibration(int(_scene_info(folders[1])["seed"]), lenses=4)
    assert again.grid == load_capture(folders[1]).grid


def test_random_cameras_span_the_envelope() -> None:
    from plenodepth.envelope import TRAINING_ENVELOPE, lattice_angle_deg
    from plenodepth.simulate.cameras import draw_calibration

    cams = [draw_calibration(s) for s in range(200)]
    pitch = np.array([c.grid.pitch_px for c in cams])
    fnum = np.array([c.camera.f_number for c in cams])
    angles = np.array([lattice_angle_deg(c.grid) for c in cams])
    assert pitch.min() < 20 and pitch.max() > 40 and fnum.min() < 2.1 and fnum.max() > 3.9
    assert 0.35 < np.mean(np.abs(angles - 30.0) < 3.0) < 0.65  # rows and columns alike
    off = np.minimum(np.abs(angles), np.abs(angles - 30.0))
    assert off.min() < 0.1 and off.max() <= TRAINING_ENVELOPE.max_rotation_deg
    for c in cams:
        assert TRAINING_ENVELOPE.violations(c.camera, c.grid) == []


def test_random_cameras_refuse_a_stereo_rig_in_one_line(tmp_path: Path, capsys) -> None:
    code = main(["simulate", str(tmp_path / "s"), "--camera", "random", "--stereo"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and "\n" not in err and "--stereo with --camera random" in err
    assert not (tmp_path / "s").exists()
