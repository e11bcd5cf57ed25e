"""Stereo ground truth against the simulator's exact depth: accuracy, occlusions, formats, CLI."""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from plenodepth import cli
from plenodepth.capture import DEPTH_GT, DEPTH_STEREO, STEREO_RGB, load_capture
from plenodepth.errors import CalibrationError, PlenodepthError
from plenodepth.optics import Camera
from plenodepth.simulate.dataset import StereoRig, render_stereo, write_stereo
from plenodepth.simulate.render import render_capture
from plenodepth.simulate.scene import Box, Rectangle, Scene
from plenodepth.simulate.textures import TextureSpec
from plenodepth.stereo import (
    StereoConfig,
    compare_depth,
    load_stereo_calibration,
    stereo_ground_truth,
)
from plenodepth.stereo.calibration import save_opencv_yaml

CAMERA = Camera.preset("r5-like").with_sensor(320, 320)
# A small rig whose pixels are about as fine as the plenoptic natural frame (the simulator's
# default Mako rig scales its focal length with the crop, which is too coarse for a crop this
# small): 40 mm baseline, 16 mm lens at 5.5 um, 10 mm above the plenoptic camera.
RIG = StereoRig(size=(512, 384), baseline_m=0.04, offset_m=(0.0, -0.01, 0.0),
                reference_width_px=512)
# Nothing in the test scene is nearer than 0.82 m: rays are checked from 0.7 m on.
CONFIG = StereoConfig(min_depth_m=0.7, max_depth_m=2.0)
WALL_Z, BOX_Z = 1.2, 0.85


def _texture(kind: str, name: str, z: float, seed: int) -> TextureSpec:
    # Texels of about 2 natural-frame pixels at that depth (512 px texture tiles).
    return TextureSpec(kind, name, seed, span_m=512 * 2 * z / CAMERA.natural_focal_px)


def _scene() -> Scene:
    """A textured box in front of a wall: occlusions beside and below the box."""
    wall = Rectangle((0, 0, WALL_Z), (1, 0, 0), (0, 1, 0), None,
                     _texture("photo", "gravel", WALL_Z, 1))
    box = Box((0.0, -0.005, BOX_Z), ((1, 0, 0), (0, 1, 0), (0, 0, 1)), (0.012, 0.015, 0.03),
              _texture("colour_noise", "", BOX_Z, 3))
    return Scene((wall, box), ambient=0.6, light_dir=(0.3, 0.2, -1.0), name="box on wall")


@pytest.fixture(scope="module")
def capture_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("stereo") / "scene_0000"
    scene = _scene()
    render_capture(scene, CAMERA, samples=2, seed=0).write(folder)
    write_stereo(folder, render_stereo(scene, RIG, samples=2, seed=0))
    return folder


@pytest.fixture(scope="module")
def pair(capture_dir: Path) -> dict:
    from plenodepth.stereo.pipeline import load_stereo_pair

    left, right, calib = load_stereo_pair(capture_dir)
    gt = np.load(capture_dir / DEPTH_GT)
    return {"left": left, "right": right, "calib": calib, "gt": gt}


@pytest.fixture(scope="module")
def result(pair: dict):
    return stereo_ground_truth(pair["left"], pair["right"], pair["calib"], CAMERA, CONFIG)


def test_stereo_depth_agrees_with_exact_depth(result, pair: dict) -> None:
    m = compare_depth(result.depth, pair["gt"])
    # Measured: 79.8 % valid, 99.67 % within 1 %, 99.70 % within 5 %, median 0.16 %. The holes
    # are the occlusion bands beside and below the box and the image rims.
    assert m["valid_share"] >= 0.75
    assert m["within_0.01"] >= 0.985
    assert m["within_0.05"] >= 0.99
    assert m["median_rel"] <= 0.004
    # Both surfaces are there: the box and the wall, each at its depth.
    d = result.depth[np.isfinite(result.depth)]
    assert np.mean(np.abs(d - BOX_Z + 0.03) < 0.01) > 0.1
    assert np.mean(np.abs(d - WALL_Z) < 0.012) > 0.5
    assert result.rgb.shape == (*pair["gt"].shape, 3)
    assert np.all(result.rgb[~np.isfinite(result.depth)] == 0)


def _occluded_from(camera_centre: np.ndarray, points: np.ndarray, scene: Scene) -> np.ndarray:
    """Points (N, 3) that ``camera_centre`` cannot see (something lies in between)."""
    d = points - camera_centre[None, :]
    o = tuple(torch.full((len(points),), float(c), dtype=torch.float64) for c in camera_centre)
    dd = tuple(torch.as_tensor(d[:, i]) for i in range(3))
    t, _ = scene.intersect(o, dd)
    return t.numpy() < 1.0 - 1e-3


def test_occluded_regions_are_invalid(result, pair: dict) -> None:
    gt = pair["gt"]
    h, w = gt.shape
    ys, xs = np.mgrid[0:h, 0:w]
    f = CAMERA.natural_focal_px
    cx, cy = CAMERA.principal_point_px
    pts = np.stack([(xs - cx) * gt / f, (ys - cy) * gt / f, gt], -1).reshape(-1, 3)
    scene = _scene()
    calib = pair["calib"]
    hidden = np.zeros(len(pts), bool)
    for cam in (calib.left, calib.right):
        hidden |= _occluded_from(cam.centre, pts, scene)
    hidden = hidden.reshape(h, w)
    assert hidden.mean() > 0.05  # the scene really has occlusions to test
    valid = np.isfinite(result.depth)
    # Points either stereo camera cannot see cannot be matched: they must be NaN. The band edges
    # may take a neighbour's splat footprint, so look 2 px inside the bands (measured: 0.37 % of
    # those pixels valid, 1.0 % without the left-right and uniqueness checks; 1.7 % of the whole
    # bands; 92.5 % valid where both cameras see).
    core = cv2.erode(hidden.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    assert core.mean() > 0.05
    assert valid[core].mean() <= 0.008
    assert valid[~hidden].mean() >= 0.88


def test_bayer_pair_is_debayered(pair: dict, result) -> None:
    calib = pair["calib"]
    from dataclasses import replace

    def mosaic(rgb: np.ndarray) -> np.ndarray:  # RGGB
        m = np.empty(rgb.shape[:2], np.uint8)
        m[0::2, 0::2] = rgb[0::2, 0::2, 0]
        m[0::2, 1::2] = rgb[0::2, 1::2, 1]
        m[1::2, 0::2] = rgb[1::2, 0::2, 1]
        m[1::2, 1::2] = rgb[1::2, 1::2, 2]
        return m

    bayer = replace(calib, bayer_pattern="RGGB")
    res = stereo_ground_truth(mosaic(pair["left"]), mosaic(pair["right"]), bayer, CAMERA, CONFIG)
    m = compare_depth(res.depth, pair["gt"])
    assert m["valid_share"] >= 0.7 and m["within_0.01"] >= 0.97
    # Colours survive debayering: the splatted colour matches the RGB run where both are valid.
    both = np.isfinite(res.depth) & np.isfinite(result.depth)
    diff = np.abs(res.rgb[both].astype(int) - result.rgb[both].astype(int))
    assert np.median(diff) <= 12


def test_calibration_round_trips_through_opencv_yaml_and_json(pair: dict, tmp_path: Path) -> None:
    calib = pair["calib"]
    yaml = tmp_path / "rig.yaml"
    save_opencv_yaml(calib, yaml)
    assert yaml.read_text().startswith("%YAML")
    back = load_stereo_calibration(yaml)
    for a, b in ((calib.left, back.left), (calib.right, back.right)):
        np.testing.assert_allclose(b.K, a.K, atol=1e-9)
        np.testing.assert_allclose(b.R, a.R, atol=1e-9)
        np.testing.assert_allclose(b.t, a.t, atol=1e-9)
        assert b.size == a.size
    # OpenCV-style JSON with matrix objects and millimetres gives the same rig.
    r, t = calib.relative_pose()

    def mat(a: np.ndarray) -> dict:
        a = np.atleast_2d(a)
        return {"type_id": "opencv-matrix", "rows": a.shape[0], "cols": a.shape[1], "dt": "d",
                "data": a.ravel().tolist()}

    doc = {"K1": mat(calib.left.K), "D1": mat(calib.left.distortion), "K2": mat(calib.right.K),
           "D2": calib.right.distortion.tolist(), "R": mat(r), "T": (1000 * t).tolist(),
           "R1_plenoptic": calib.left.R.tolist(), "T1_plenoptic": (1000 * calib.left.t).tolist(),
           "image_size": list(calib.left.size), "unit": "mm"}
    path = tmp_path / "rig.json"
    path.write_text(json.dumps(doc))
    again = load_stereo_calibration(path)
    np.testing.assert_allclose(again.right.t, calib.right.t, atol=1e-12)
    np.testing.assert_allclose(again.right.R, calib.right.R, atol=1e-12)
    assert again.baseline_m == pytest.approx(0.04)


def test_bad_calibration_names_file_and_key(pair: dict, tmp_path: Path) -> None:
    p = tmp_path / "cal.json"
    p.write_text(json.dumps({"K1": np.eye(3).tolist()}))
    with pytest.raises(CalibrationError, match=r"cal\.json: missing key 'D1'"):
        load_stereo_calibration(p)
    p.write_text(json.dumps({"format": "plenodepth-stereo", "cameras": {"left": {}}}))
    with pytest.raises(CalibrationError, match=r"missing key 'cameras\.left\.K'"):
        load_stereo_calibration(p)
    p.write_text("{not json")
    with pytest.raises(CalibrationError, match="not valid JSON"):
        load_stereo_calibration(p)
    y = tmp_path / "cal.yaml"
    save_opencv_yaml(pair["calib"], y)
    y.write_text(y.read_text().replace("K2:", "K3:"))
    with pytest.raises(CalibrationError, match=r"cal\.yaml: missing key 'K2'"):
        load_stereo_calibration(y)
    # Swapped cameras are caught before matching.
    from dataclasses import replace

    from plenodepth.stereo.matching import rectify

    swapped = replace(pair["calib"], left=pair["calib"].right, right=pair["calib"].left)
    with pytest.raises(CalibrationError, match="swap"):
        rectify(swapped, CONFIG)


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_cli_writes_stereo_gt_and_refuses_to_overwrite(
    capture_dir: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    before = _sha(capture_dir / DEPTH_GT)
    args = ["stereo-gt", str(capture_dir), "--min-depth", "0.7", "--max-depth", "2"]
    assert cli.main(args) == 0
    out = capsys.readouterr().out
    assert "within 1 %" in out and "valid" in out
    assert _sha(capture_dir / DEPTH_GT) == before
    cap = load_capture(capture_dir)
    assert cap.depth_stereo is not None
    assert compare_depth(cap.depth_stereo, cap.depth_gt)["within_0.01"] >= 0.985
    rgb = cv2.imread(str(capture_dir / STEREO_RGB))
    assert rgb.shape == (*cap.depth_gt.shape, 3)
    meta = json.loads((capture_dir / "capture.json").read_text())
    assert DEPTH_STEREO in meta["files"] and "stereo_gt" in meta
    assert cli.main(args) == 2
    assert "--force" in capsys.readouterr().err
    assert cli.main([*args, "--force"]) == 0
    assert _sha(capture_dir / DEPTH_GT) == before


def test_cli_missing_stereo_folder_is_one_clear_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "cap").mkdir()
    (tmp_path / "cap" / "calibration.json").write_text("{}")
    assert cli.main(["stereo-gt", str(tmp_path / "cap")]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "calibration.json" in err


def test_stacks_and_training_on_stereo_ground_truth(
    capture_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    if not (capture_dir / DEPTH_STEREO).exists():
        assert cli.main(["stereo-gt", str(capture_dir), "--min-depth", "0.7",
                         "--max-depth", "2"]) == 0
    root = tmp_path / "captures"
    for i in range(2):
        shutil.copytree(capture_dir, root / f"scene_{i:04d}")
    ds = tmp_path / "ds"
    assert cli.main(["stacks", "build", str(root), "--out", str(ds), "--gt", "stereo",
                     "--no-progress"]) == 0
    info = json.loads((ds / "dataset.json").read_text())
    assert info["ground_truth"] == "stereo"
    assert "--gt stereo" in info["command"]
    # Stereo targets: the natural-frame stereo depth around each micro-image centre.
    centre = np.load(ds / "train" / "centre_depth.npy")
    exact = tmp_path / "ds_exact"
    assert cli.main(["stacks", "build", str(root), "--out", str(exact), "--no-progress"]) == 0
    centre_exact = np.load(exact / "train" / "centre_depth.npy")
    ok = np.isfinite(centre)
    assert 0.5 < ok.mean() < 1.0  # holes where the stereo pair saw nothing
    assert np.median(np.abs(centre[ok] / centre_exact[ok] - 1)) < 0.005
    # Training checks the source and records it.
    run = tmp_path / "run"
    assert cli.main(["train", str(ds), "--out", str(run), "--epochs", "1", "--preset", "tiny",
                     "--max-batches", "2", "--gt", "stereo", "--device", "cpu"]) == 0
    card = json.loads((run / "model.json").read_text())
    assert card["training"]["ground_truth"] == "stereo"
    capsys.readouterr()
    assert cli.main(["train", str(ds), "--out", str(tmp_path / "run2"), "--epochs", "1",
                     "--preset", "tiny", "--gt", "exact"]) == 2
    assert "stacks build --gt exact" in capsys.readouterr().err
    # A capture without stereo ground truth is refused with the fix.
    (root / "scene_0001" / DEPTH_STEREO).unlink()
    with pytest.raises(PlenodepthError, match="stereo-gt"):
        from plenodepth.stacks.dataset import BuildConfig, build_dataset

        build_dataset(root, tmp_path / "ds3", BuildConfig(gt="stereo"), progress=False)
