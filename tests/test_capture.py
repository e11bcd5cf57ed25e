"""Capture folder format and calibration JSON: round trips, validation, atomic writes."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from plenodepth.calibration import Calibration, load_calibration, save_calibration
from plenodepth.capture import Capture, find_captures, load_capture
from plenodepth.errors import CalibrationError, CaptureError, PlenodepthError
from plenodepth.io import safe_child, staged_output_dir
from plenodepth.optics import Camera

W, H = 96, 80


@pytest.fixture()
def calib() -> Calibration:
    return Calibration.for_camera(Camera.preset("r5-like"), (W, H))


def _capture(calib: Calibration, **kw) -> Capture:
    rng = np.random.default_rng(0)
    parts = dict(
        raw=rng.integers(0, 4096, (H, W)).astype(np.uint16),
        calibration=calib,
        white=rng.integers(0, 4096, (H, W)).astype(np.uint16),
        natural=rng.integers(0, 256, (H, W, 3)).astype(np.uint8),
        depth_gt=rng.uniform(0.3, 2, (H, W)).astype(np.float32),
        raw_depth_gt=np.full((H, W), np.nan, np.float32),
        raw_rgb=rng.integers(0, 4096, (H, W, 3)).astype(np.uint16),
        scene={"seed": 3},
    )
    parts.update(kw)
    return Capture(**parts)


def test_calibration_json_round_trip_exact(tmp_path: Path, calib: Calibration) -> None:
    odd = Calibration(
        grid=calib.grid.replace(rotation_rad=1.2345678901234567e-5, reference_px=(0.1, 1 / 3)),
        camera=calib.camera,
        source="test",
    )
    save_calibration(odd, tmp_path / "c.json")
    assert load_calibration(tmp_path / "c.json") == odd
    data = json.loads((tmp_path / "c.json").read_text())
    assert data["version"] == 1 and data["grid"]["pitch_px"] == odd.grid.pitch_px
    grid_only = Calibration(grid=calib.grid)
    save_calibration(grid_only, tmp_path / "g.json")
    back = load_calibration(tmp_path / "g.json")
    assert back.camera is None
    with pytest.raises(CalibrationError, match="metric optics"):
        back.require_camera("metric depth")


def test_calibration_errors_name_the_file(tmp_path: Path) -> None:
    with pytest.raises(CalibrationError, match="not found"):
        load_calibration(tmp_path / "missing.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(CalibrationError, match="bad.json: not valid JSON"):
        load_calibration(bad)
    bad.write_text(json.dumps({"format": "plenodepth-calibration", "version": 99}))
    with pytest.raises(CalibrationError, match="version 99"):
        load_calibration(bad)


def test_capture_round_trip(tmp_path: Path, calib: Calibration) -> None:
    cap = _capture(calib)
    cap.write(tmp_path / "cap")
    back = load_capture(tmp_path / "cap")
    for name in ("raw", "white", "natural", "raw_rgb", "depth_gt"):
        np.testing.assert_array_equal(getattr(back, name), getattr(cap, name))
        assert getattr(back, name).dtype == getattr(cap, name).dtype
    assert np.isnan(back.raw_depth_gt).all()
    assert back.calibration == calib and back.scene == {"seed": 3}
    meta = json.loads((tmp_path / "cap" / "capture.json").read_text())
    assert set(meta["files"]) >= {"raw.png", "depth_gt.npy", "white.png"}
    assert find_captures(tmp_path) == [tmp_path / "cap"]


def test_optional_parts_absent(tmp_path: Path, calib: Calibration) -> None:
    cap = Capture(raw=np.zeros((H, W), np.uint16), calibration=calib)
    cap.write(tmp_path / "c")
    back = load_capture(tmp_path / "c")
    assert back.white is None and back.depth_gt is None and back.natural is None


def test_never_overwrites_without_force(tmp_path: Path, calib: Calibration) -> None:
    cap = _capture(calib)
    cap.write(tmp_path / "cap")
    with pytest.raises(PlenodepthError, match="--force"):
        cap.write(tmp_path / "cap")
    cap2 = _capture(calib, scene={"seed": 4})
    cap2.write(tmp_path / "cap", force=True)
    assert load_capture(tmp_path / "cap").scene == {"seed": 4}
    assert [p.name for p in tmp_path.iterdir()] == ["cap"]  # no staging leftovers


def test_failed_write_leaves_nothing(tmp_path: Path) -> None:
    with pytest.raises(RuntimeError), staged_output_dir(tmp_path / "out") as tmp:
        (tmp / "half.txt").write_text("x")
        raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []


def test_validation_names_the_file(tmp_path: Path, calib: Calibration) -> None:
    with pytest.raises(CaptureError, match="calibration is for 96x80"):
        Capture(raw=np.zeros((H, W + 2), np.uint16), calibration=calib)
    with pytest.raises(CaptureError, match="depth_gt.npy"):
        _capture(calib, depth_gt=np.zeros((H, W), np.float64))
    with pytest.raises(CaptureError, match="white.png"):
        _capture(calib, white=np.zeros((H, W + 1), np.uint16))
    with pytest.raises(CaptureError, match="8- or 16-bit"):
        Capture(raw=np.zeros((H, W), np.float32), calibration=calib)
    # On disk: a missing calibration, a mismatched image, and a corrupt depth file.
    cap = _capture(calib)
    cap.write(tmp_path / "cap")
    (tmp_path / "cap" / "depth_gt.npy").write_bytes(b"garbage")
    with pytest.raises(CaptureError, match="depth_gt.npy"):
        load_capture(tmp_path / "cap")
    (tmp_path / "cap" / "calibration.json").unlink()
    with pytest.raises(CalibrationError, match="calibration.json"):
        load_capture(tmp_path / "cap")
    with pytest.raises(CaptureError, match="raw.png: missing"):
        load_capture(tmp_path)
    with pytest.raises(CaptureError, match="not found"):
        load_capture(tmp_path / "nope")


def test_bit_depth_checked(tmp_path: Path, calib: Calibration) -> None:
    cap = Capture(raw=np.full((H, W), 60000, np.uint16), calibration=calib, bit_depth=16)
    cap.write(tmp_path / "c")
    meta_path = tmp_path / "c" / "capture.json"
    meta = json.loads(meta_path.read_text())
    meta["bit_depth"] = 12
    meta_path.write_text(json.dumps(meta))
    with pytest.raises(CaptureError, match="bit_depth"):
        load_capture(tmp_path / "c")


def test_safe_child_refuses_escape(tmp_path: Path) -> None:
    assert safe_child(tmp_path, "a/b.png") == (tmp_path / "a" / "b.png").resolve()
    with pytest.raises(PlenodepthError, match="outside"):
        safe_child(tmp_path, "../evil.png")
    with pytest.raises(PlenodepthError, match="outside"):
        safe_child(tmp_path, "/etc/passwd")
