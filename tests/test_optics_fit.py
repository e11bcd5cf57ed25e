"""Metric optics calibration (F, D, B) from plane targets at known distances."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from plenodepth.calibration import Calibration
from plenodepth.calibration.optics_fit import (
    calibrate_optics,
    fit_optics,
    load_camera,
    measure_plane_virtual_depth,
    parallax_line,
    save_camera,
)
from plenodepth.capture import Capture, load_capture
from plenodepth.cli import main
from plenodepth.errors import CalibrationError
from plenodepth.optics import Camera

TRUTH = Camera.preset("r5-like")
DISTANCES = (0.3, 0.45, 0.7, 1.0, 1.4, 2.0)


def perturbed(cam: Camera, f: float = 1.1, d: float = 0.9, b: float = 1.1) -> Camera:
    return dataclasses.replace(
        cam, focal_length_mm=cam.focal_length_mm * f, mla_distance_mm=cam.mla_distance_mm * d,
        sensor_distance_mm=cam.sensor_distance_mm * b,
    )  # fmt: skip


def exact_v(z: tuple[float, ...] = DISTANCES, cam: Camera = TRUTH) -> np.ndarray:
    return np.asarray(cam.virtual_depth(np.asarray(z)))


# --------------------------------------------------------------------------------- the model
def test_parallax_determines_only_two_combinations() -> None:
    """A different camera with the same (a, c) gives the same parallax at every distance."""
    a, c = parallax_line(TRUTH)
    d2 = TRUTH.mla_distance_mm * 1.05
    # Solve c = (D + B) D / B for B, then a for F.
    b2 = d2 * d2 / (c - d2)
    f2 = d2 / (1.0 - a * b2 / (d2 + b2))
    other = dataclasses.replace(
        TRUTH, focal_length_mm=f2, mla_distance_mm=d2, sensor_distance_mm=b2
    )
    assert parallax_line(other) == pytest.approx((a, c), rel=1e-12)
    z = np.linspace(0.2, 5.0, 50)
    k_truth = TRUTH.disparity_px(TRUTH.virtual_depth(z), 1.0)
    k_other = other.disparity_px(other.virtual_depth(z), 1.0)
    np.testing.assert_allclose(k_other, k_truth, rtol=1e-10)
    assert abs(b2 / TRUTH.sensor_distance_mm - 1.0) > 0.05  # yet B differs a lot
    with pytest.raises(CalibrationError, match="only two combinations of F, D and B"):
        fit_optics(exact_v(), DISTANCES, perturbed(TRUTH))


@pytest.mark.parametrize(
    "constraint",
    [
        {"natural_focal_px": TRUTH.natural_focal_px},
        {"mla_pitch_mm": TRUTH.pitch_mm, "grid_pitch_px": TRUTH.micro_image_pitch_px},
        {"fixed": ("F",)},
    ],
    ids=["natural-focal", "mla-pitch", "fixed-F"],
)
def test_exact_virtual_depths_give_the_exact_optics(constraint: dict) -> None:
    start = perturbed(TRUTH)
    if "fixed" in constraint:  # a held parameter must be right for the others to be
        start = dataclasses.replace(start, focal_length_mm=TRUTH.focal_length_mm)
    fit = fit_optics(exact_v(), DISTANCES, start, measured_with=TRUTH, **constraint)
    errors = fit.relative_errors(TRUTH)
    assert max(abs(e) for e in errors.values()) < 1e-6, errors
    assert fit.rms_px < 1e-6
    assert np.abs(fit.depth_rel_errors).max() < 1e-6
    assert set(fit.sigma) == {"F", "D", "B"} - set(constraint.get("fixed", ()))


def test_measured_with_other_optics_is_relabelled_through_b_over_d() -> None:
    """Virtual depths labelled with wrong optics carry the same parallax; the fit undoes it."""
    wrong = perturbed(TRUTH, 1.05, 0.93, 1.08)
    k = TRUTH.disparity_px(exact_v(), 1.0)
    v_wrong = wrong.virtual_depth_from_disparity(k, 1.0)
    fit = fit_optics(
        v_wrong, DISTANCES, perturbed(TRUTH), measured_with=wrong,
        natural_focal_px=TRUTH.natural_focal_px,
    )  # fmt: skip
    assert max(abs(e) for e in fit.relative_errors(TRUTH).values()) < 1e-6


def test_distance_offset_and_an_outlier() -> None:
    z = np.array([0.3, 0.4, 0.55, 0.75, 1.0, 1.3, 1.7, 2.0])
    offset = 0.012  # tape measured from 12 mm in front of the principal plane
    v = exact_v(tuple(z + offset))
    fit = fit_optics(
        v, z, perturbed(TRUTH), measured_with=TRUTH, natural_focal_px=TRUTH.natural_focal_px,
        fit_distance_offset=True,
    )  # fmt: skip
    assert fit.distance_offset_m == pytest.approx(offset, abs=1e-7)
    assert max(abs(e) for e in fit.relative_errors(TRUTH).values()) < 1e-6
    # A mismatched target (5 % off in v) barely moves the robust fit; least squares moves more.
    v_bad = v.copy()
    v_bad[3] *= 1.05
    kw = {"natural_focal_px": TRUTH.natural_focal_px, "measured_with": TRUTH}
    robust = fit_optics(v_bad, z + offset, perturbed(TRUTH), **kw)
    plain = fit_optics(v_bad, z + offset, perturbed(TRUTH), loss="linear", **kw)
    err_r = max(abs(e) for e in robust.relative_errors(TRUTH).values())
    err_p = max(abs(e) for e in plain.relative_errors(TRUTH).values())
    assert err_r < 0.5 * err_p
    assert np.argmax(np.abs(robust.residuals_px)) == 3


def test_fit_input_errors() -> None:
    cam = perturbed(TRUTH)
    kw = {"natural_focal_px": TRUTH.natural_focal_px}
    with pytest.raises(CalibrationError, match="6 virtual depths but 5 distances"):
        fit_optics(exact_v(), DISTANCES[:5], cam, **kw)
    with pytest.raises(CalibrationError, match="2 or more different distances"):
        fit_optics([3.0, 3.0], [1.0, 1.0], cam, **kw)
    with pytest.raises(CalibrationError, match="3 or more different distances"):
        fit_optics(exact_v()[:2], DISTANCES[:2], cam, fit_distance_offset=True, **kw)
    with pytest.raises(CalibrationError, match=r"targets at 0\.7 m have no valid virtual depth"):
        fit_optics(np.where(np.arange(6) == 2, np.nan, exact_v()), DISTANCES, cam, **kw)
    with pytest.raises(CalibrationError, match="cannot fix"):
        fit_optics(exact_v(), DISTANCES, cam, fixed=("N",))


def test_camera_files(tmp_path: Path) -> None:
    assert load_camera("r5-like") == TRUTH
    p = tmp_path / "camera.json"
    save_camera(TRUTH, p)
    assert load_camera(p) == TRUTH
    cal = tmp_path / "calibration.json"
    cal.write_text(json.dumps(Calibration.for_camera(TRUTH).to_dict()))
    assert load_camera(cal) == TRUTH
    grid_only = Calibration.for_camera(TRUTH).to_dict() | {"camera": None}
    cal.write_text(json.dumps(grid_only))
    with pytest.raises(CalibrationError, match=r"calibration\.json: holds no camera optics"):
        load_camera(cal)
    with pytest.raises(CalibrationError, match=r"nope\.json: no such camera file"):
        load_camera(tmp_path / "nope.json")


# --------------------------------------------------------------------------------- rendered
SIZE = 384
_TARGETS: list[Capture] = []


def targets() -> list[Capture]:
    """r5-like plane targets (384 x 384 crops, 4 rays per pixel) at ``DISTANCES``."""
    if not _TARGETS:
        sim = pytest.importorskip("plenodepth.simulate")
        cam = TRUTH.with_sensor(SIZE, SIZE)
        for i, z in enumerate(DISTANCES):
            # Texture features of ~3 micro-image pixels at every depth (as test_geometric).
            span = 0.006 * z * float(cam.virtual_depth(z))
            tex = sim.TextureSpec("noise", seed=5, span_m=span, offset=(0.37 * i, 0.21 * i))
            _TARGETS.append(sim.render_capture(sim.Scene.plane(z, tex), cam, samples=4, seed=i))
    return _TARGETS


def test_rendered_plane_targets_recover_f_d_b_within_one_percent(record_property) -> None:
    caps = targets()
    start = perturbed(TRUTH.with_sensor(SIZE, SIZE))
    fit = calibrate_optics(
        caps, DISTANCES, start, natural_focal_px=TRUTH.natural_focal_px, max_iterations=3
    )
    errors = fit.relative_errors(TRUTH)
    record_property(
        "optics_fit", " ".join(f"{k}={v * 100:+.3f}%" for k, v in errors.items())
        + f" passes={len(fit.history)} rms={fit.rms_px:.4f}px",
    )  # fmt: skip
    assert max(abs(e) for e in errors.values()) < 0.01, errors
    assert len(fit.distances_m) == len(DISTANCES)
    # The fitted camera turns each target's measured virtual depth into its distance.
    # (per-target measurement scatter: up to ~1 % at 0.3 m, where depth is least sensitive to v)
    assert np.abs(fit.depth_rel_errors).max() < 0.02
    assert fit.history[-1]["step"] < fit.history[0]["step"]


def test_measure_plane_with_true_optics() -> None:
    cap = targets()[2]
    m = measure_plane_virtual_depth(cap)
    v_true = float(TRUTH.virtual_depth(DISTANCES[2]))
    assert m.v == pytest.approx(v_true, rel=0.005)
    assert m.n_lenses > 0.8 * m.n_total


def test_cli_calibrate_optics_writes_a_camera_for_import(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    folders = []
    for i, cap in enumerate(targets()[:4]):
        folders.append(cap.write(tmp_path / "targets" / f"t{i}"))
    out = tmp_path / "camera.json"
    args = ["calibrate", "--optics", str(tmp_path / "targets"), "--camera", "r5-like",
            "--natural-focal-px", str(TRUTH.natural_focal_px), "--iterations", "1",
            "--out", str(out)]  # fmt: skip
    rc = main([*args, "--distances", *map(str, DISTANCES[:3])])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "4 targets (t0, t1, t2, t3) but 3 distances" in err[0]
    assert main([*args, "--distances", *map(str, DISTANCES[:4])]) == 0
    text = capsys.readouterr().out
    assert "F = " in text and "target 0.300 m" in text
    cam = load_camera(out)
    assert abs(cam.sensor_distance_mm / TRUTH.sensor_distance_mm - 1.0) < 0.02
    fit = json.loads(out.read_text())["fit"]
    assert len(fit["targets"]) == 4 and fit["constraints"]["natural_focal_px"] > 0
    # The camera file is what `import` takes for the optics.
    loaded = load_capture(folders[0])
    assert loaded.camera is not None
    assert main(["calibrate", "--optics", str(folders[0]), "--camera", "r5-like",
                 "--distances", "0.3", "--out", str(out)]) == 2  # fmt: skip
    assert "already exists" in capsys.readouterr().err
