"""``plenodepth adapt``: fine-tuning to one camera, end to end on a tiny camera crop and a tiny
model (an interrupted run, its resume, a finished run's resume, predict with the result), and
its one-line refusals."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from plenodepth.adapt import AdaptConfig, score_lenses
from plenodepth.calibration import Calibration
from plenodepth.calibration.json_format import save_calibration
from plenodepth.cli import main
from plenodepth.optics import Camera
from plenodepth.sparse.checkpoint import save_model
from plenodepth.sparse.model import MicrolensDepthNet, ModelConfig

CAMERA = "r42-like"  # 31 px pitch: not the base model's camera, which refuses it
OPTIONS = ["--captures", "2", "--held-back", "1", "--size", "160", "160", "--samples", "1"]


@pytest.fixture(scope="module")
def inputs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    import torch

    root = tmp_path_factory.mktemp("adapt")
    torch.manual_seed(0)
    cfg = ModelConfig.preset("tiny", target_mean=float(np.log(0.7)), target_std=0.3)
    base = root / "base.safetensors"
    card = {"camera": Camera.preset("r5-like").to_dict(), "rings": 1, "name": "tiny-base",
            "texture_threshold": 0.0}  # fmt: skip
    save_model(MicrolensDepthNet(cfg).eval(), base, card)
    calibration = root / "calibration.json"
    save_calibration(Calibration.for_camera(Camera.preset(CAMERA)), calibration)
    grid_only = root / "grid_only.json"
    data = json.loads(calibration.read_text())
    data["camera"] = None
    grid_only.write_text(json.dumps(data))
    return {"root": root, "base": base, "calibration": calibration, "grid_only": grid_only}


def _argv(inputs: dict[str, Path], out: Path, *extra: str) -> list[str]:
    return ["adapt", "--camera", str(inputs["calibration"]), "--out", str(out), "--model",
            str(inputs["base"]), *OPTIONS, *extra]  # fmt: skip


def _mtimes(folder: Path, pattern: str) -> dict[str, int]:
    return {str(p.relative_to(folder)): p.stat().st_mtime_ns for p in sorted(folder.glob(pattern))}


@pytest.fixture(scope="module")
def adapted(inputs: dict[str, Path]) -> dict[str, object]:
    """An adapt run interrupted after its first epoch, resumed with a capture gone, then
    resumed again once finished; what each step did."""
    from plenodepth.sparse.train import Trainer

    out = inputs["root"] / "model"
    mp = pytest.MonkeyPatch()
    original = Trainer.save_checkpoint

    def interrupt(self: Trainer, epoch: int) -> None:
        original(self, epoch)
        raise KeyboardInterrupt

    mp.setattr(Trainer, "save_checkpoint", interrupt)
    try:
        rc_interrupted = main(_argv(inputs, out, "--epochs", "2"))
    finally:
        mp.undo()
    work = out / "work"
    state = json.loads((work / "adapt.json").read_text())
    captures = _mtimes(work, "*/**/scene_*/capture.json")
    stacks = (work / "stacks" / "dataset.json").stat().st_mtime_ns
    (work / "held_back" / "scene_0000" / "capture.json").unlink()  # a capture left unfinished
    staging = work / "held_back" / ".scene_0000.x.partial"  # what a killed write leaves
    staging.mkdir()
    (staging / "raw.png").write_bytes(b"")
    rc_resumed = main(_argv(inputs, out, "--epochs", "2", "--resume"))
    after = _mtimes(work, "*/**/scene_*/capture.json")
    stacks_after = (work / "stacks" / "dataset.json").stat().st_mtime_ns
    checkpoint = (work / "run" / "checkpoints" / "last.safetensors").stat().st_mtime_ns
    return {"out": out, "rc_interrupted": rc_interrupted, "state": state, "captures": captures,
            "captures_after": after, "stacks_rebuilt": stacks_after != stacks,
            "rc_resumed": rc_resumed, "checkpoint": checkpoint,
            "staging_left": staging.exists()}  # fmt: skip


def test_interrupted_run_resumes_where_it_stopped(adapted: dict[str, object]) -> None:
    assert adapted["rc_interrupted"] == 130
    state = adapted["state"]
    assert isinstance(state, dict)
    assert {"simulate", "stacks"} <= set(state["done"]) and "train" not in state["done"]
    assert state["seconds"]["train"] > 0  # time of the interrupted step is counted too
    assert adapted["rc_resumed"] == 0
    before, after = adapted["captures"], adapted["captures_after"]
    assert isinstance(before, dict) and isinstance(after, dict)
    assert len(before) == 3 and before.keys() == after.keys()
    redone = [k for k in before if before[k] != after[k]]
    assert redone == ["held_back/scene_0000/capture.json"]  # only the missing capture
    assert not adapted["stacks_rebuilt"] and not adapted["staging_left"]
    out = adapted["out"]
    assert isinstance(out, Path)
    history = (out / "work" / "run" / "metrics.csv").read_text().splitlines()
    assert len(history) == 3  # header + epoch 1 (before the interruption) + epoch 2


def test_outputs_and_card(adapted: dict[str, object]) -> None:
    from plenodepth.io import read_manifest
    from plenodepth.sparse.card import ModelCard

    out = adapted["out"]
    assert isinstance(out, Path)
    card = ModelCard.read(out / "model.safetensors")
    assert card.target == "apparent" and card.camera is None
    assert card.name == f"mdn-adapted-{CAMERA}"
    envelope = card.camera_envelope
    assert envelope is not None
    cam = Camera.preset(CAMERA)
    assert envelope.violations(cam) == []
    assert card.max_uncertainty is not None and card.selected_on == "val"
    block = card.extra["adapted"]
    assert block["camera"] == CAMERA and block["crop_px"] == [160, 160]
    assert block["base"]["name"] == "tiny-base" and block["base"]["target"] == "metric"
    assert block["captures"]["random"] == block["captures"]["planes"] == 1
    assert len(block["captures"]["splits"]["val"]) >= 1
    assert len(set(block["seeds"].values())) == 3
    assert block["sessions"] == 2 and block["wall_s"] > 0
    held = block["held_back"]
    assert held["captures"] == ["work/held_back/scene_0000"]
    # The metric r5-like base refuses this camera; the adapted model runs and is scored.
    assert "focal_length_mm" in held["base"]["refused"]
    scores = held["adapted"]
    for key in ("v_rel_error", "mare", "delta1", "coverage"):
        assert math.isfinite(scores[key])
    assert 0 < scores["coverage"] <= 1 and scores["kept"] > 0
    assert {"model.safetensors", "model.json", "work/adapt.json"} <= set(read_manifest(out))


def test_finished_run_resume_skips_every_step(
    adapted: dict[str, object], inputs: dict[str, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    out = adapted["out"]
    assert isinstance(out, Path)
    capsys.readouterr()
    assert main(_argv(inputs, out, "--epochs", "2", "--resume")) == 0
    text = capsys.readouterr().out
    assert "skipped (already done): simulate, stacks, train" in text
    assert "refused" in text and "adapted" in text and "v rel. error" in text
    ckpt = out / "work" / "run" / "checkpoints" / "last.safetensors"
    assert ckpt.stat().st_mtime_ns == adapted["checkpoint"]


def test_adapted_model_runs_in_predict(adapted: dict[str, object], tmp_path: Path) -> None:
    out = adapted["out"]
    assert isinstance(out, Path)
    result = tmp_path / "pred"
    capture = out / "work" / "held_back" / "scene_0000"
    argv = ["predict", str(capture), "--out", str(result), "--model",
            str(out / "model.safetensors"), "--prior", "guided"]  # fmt: skip
    assert main(argv) == 0
    report = json.loads((result / "report.json").read_text())
    assert report["metrics"]["sparse_kept"]["n"] > 0


def test_refusals_are_one_line(
    adapted: dict[str, object], inputs: dict[str, Path], tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    def error(argv: list[str]) -> str:
        capsys.readouterr()
        assert main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert "\n" not in err and err.startswith("plenodepth adapt: error: ")
        return err

    fresh = tmp_path / "m"
    err = error(["adapt", "--camera", str(inputs["grid_only"]), "--out", str(fresh)])
    assert "no camera block" in err and "plenodepth calibrate --raytrix" in err
    assert "--focal-length-mm" in err and not fresh.exists()
    assert "not found" in error(["adapt", "--camera", str(tmp_path / "nope.json"), "--out",
                                 str(fresh)])  # fmt: skip
    out = adapted["out"]
    assert isinstance(out, Path)
    assert "--resume" in error(_argv(inputs, out, "--epochs", "2"))
    err = error(_argv(inputs, out, "--epochs", "3", "--resume"))
    assert "--epochs 2, not 3" in err and "--force" in err
    other = tmp_path / "other.json"
    save_calibration(Calibration.for_camera(Camera.preset("r29-like")), other)
    argv = _argv(inputs, out, "--epochs", "2", "--resume")
    argv[argv.index("--camera") + 1] = str(other)
    assert "another camera calibration" in error(argv)
    foreign = tmp_path / "mine"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    assert "did not write" in error(_argv(inputs, foreign, "--force"))
    assert (foreign / "notes.txt").is_file()


def test_score_lenses_in_virtual_depth() -> None:
    cam = Camera.preset("r12-a")
    near, far = cam.scene_depth_range_m()
    gt = np.array([near, far, far, np.nan])
    v_gt = cam.virtual_depth(gt[:3])
    z = cam.object_distance(v_gt * np.array([1.1, 0.95, 1.0]))
    z = np.append(z, 0.36)
    kept = np.array([True, True, False, True])
    s = score_lenses(cam, z, gt, kept)
    assert s["v_rel_error"] == pytest.approx((0.1 + 0.05) / 2, rel=1e-9)
    assert s["coverage"] == pytest.approx(2 / 3) and s["kept"] == 2 and s["lenses"] == 3
    assert s["mare"] == pytest.approx(np.mean(np.abs(z[:2] - gt[:2]) / gt[:2]))


def test_config_checks() -> None:
    from plenodepth.errors import PlenodepthError

    with pytest.raises(PlenodepthError, match="at least 2"):
        AdaptConfig(captures=1)
    cfg = AdaptConfig()
    assert cfg.n_planes == cfg.captures // 4 == 32
    assert cfg.crop(Camera.preset("r12-a")) == (512, 512)
    with pytest.raises(PlenodepthError, match="larger than the camera's sensor"):
        AdaptConfig(size=(9000, 9000)).crop(Camera.preset("r12-a"))


def test_comparison_table_and_note() -> None:
    from plenodepth.adapt import format_comparison

    def s(v: float, cov: float) -> dict[str, float]:
        return {"v_rel_error": v, "mare": v, "delta1": 0.9, "coverage": cov, "kept": 10}

    table = format_comparison({"base": {"refused": "outside its envelope"}, "adapted": s(.05, .5)})
    assert "refused: outside its envelope" in table and "5.00 %" in table
    assert "note:" not in table
    assert "note: the base model" in format_comparison({"base": s(.04, .6), "adapted": s(.05, .5)})
    # More lenses kept at a slightly higher error is a trade-off, not a worse model.
    assert "note:" not in format_comparison({"base": s(.04, .5), "adapted": s(.045, .6)})
