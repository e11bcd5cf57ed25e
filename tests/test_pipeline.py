"""Single-shot pipeline: natural image, alignment stage, outputs, and `plenodepth predict`."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from plenodepth.capture import Capture, load_capture
from plenodepth.cli import main
from plenodepth.colour import linear_to_srgb8
from plenodepth.dense.align import sample_bilinear
from plenodepth.dense.natural import fill_virtual_depth, psnr, render_natural
from plenodepth.optics import Camera
from plenodepth.outputs import depth_to_png16, ply_bytes, point_cloud, read_ply
from plenodepth.pipeline import PipelineConfig, align_stage
from plenodepth.sparse.checkpoint import save_model
from plenodepth.sparse.model import MicrolensDepthNet, ModelConfig
from plenodepth.sparse_depth import SparseDepth, depth_at
from plenodepth.stacks import demosaic_capture

SIZE = (192, 176)


@pytest.fixture(scope="module")
def capture_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from plenodepth.simulate import Scene, render_capture

    cam = Camera.preset("r5-like").with_sensor(*SIZE)
    scene = Scene.slanted_plane(0.6, tilt_x_deg=10.0, tilt_y_deg=35.0)
    cap = render_capture(scene, cam, samples=8, seed=3)
    folder = tmp_path_factory.mktemp("caps") / "cap"
    cap.write(folder)
    return folder


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    import torch

    torch.manual_seed(0)
    cfg = ModelConfig.preset("tiny", target_mean=float(np.log(0.7)), target_std=0.3)
    path = tmp_path_factory.mktemp("model") / "m.safetensors"
    card = {"camera": Camera.preset("r5-like").to_dict(), "rings": 1, "name": "tiny-random",
            "texture_threshold": 0.0}  # fmt: skip
    save_model(MicrolensDepthNet(cfg).eval(), path, card)
    return path


def _lens_truth(capture: Capture) -> tuple[np.ndarray, SparseDepth]:
    grid = capture.grid
    idx = np.nonzero(grid.stack_inside(23, 1))[0]
    xy = grid.centres[idx]
    # Inverse depth of a plane is linear in pixel coordinates, so a bilinear read is exact.
    z = 1.0 / sample_bilinear(1.0 / capture.depth_gt, xy)
    sparse = SparseDepth(xy=xy, z_m=z.astype(np.float32), texture=np.ones(len(idx), np.float32),
                         kept=np.isfinite(z), lens_index=idx, method="truth")  # fmt: skip
    return z, sparse


def test_natural_image_matches_simulator_with_true_depth(capture_dir: Path) -> None:
    cap = load_capture(capture_dir)
    cam, grid = cap.camera, cap.grid
    image = demosaic_capture(cap)
    v_true = cam.virtual_depth(depth_at(cap.depth_gt, grid.centres))  # exact, every lens
    v = fill_virtual_depth(grid, v_true, np.isfinite(v_true))
    ref = cap.natural.astype(np.float64) / 255
    good = linear_to_srgb8(render_natural(image, grid, cam, v)).astype(np.float64) / 255
    wrong = linear_to_srgb8(render_natural(image, grid, cam, np.full_like(v, 12.0))) / 255.0
    inner = (slice(24, -24), slice(24, -24))  # lenses near the crop edge lack neighbours
    p_good, p_wrong = psnr(good[inner], ref[inner]), psnr(wrong[inner], ref[inner])
    assert p_good > 22.0, p_good
    assert p_good > p_wrong + 3.0, (p_good, p_wrong)


def test_align_stage_recovers_metric_depth_from_exact_points(capture_dir: Path) -> None:
    cap = load_capture(capture_dir)
    z, sparse = _lens_truth(cap)
    # A relative prior with an unknown scale and shift of the true inverse depth.
    prior = (3.0 * (1.0 / cap.depth_gt) - 0.7).astype(np.float32)
    depth, info = align_stage(prior, sparse, PipelineConfig(align="theil-sen"))
    assert info["slope"] == pytest.approx(1 / 3, rel=1e-3)
    ok = np.isfinite(cap.depth_gt)
    rel = np.abs(depth[ok] - cap.depth_gt[ok]) / cap.depth_gt[ok]
    assert np.median(rel) < 2e-3


def test_outputs_formats(tmp_path: Path) -> None:
    depth = np.array([[0.5, np.nan], [1.2345, 70.0]], np.float32)
    np.testing.assert_array_equal(depth_to_png16(depth), [[500, 0], [1234, 65535]])
    rgb = np.full((2, 2, 3), 7, np.uint8)
    pts, cols = point_cloud(depth, rgb, focal_px=100.0, principal_px=(0.5, 0.5))
    assert len(pts) == 3
    np.testing.assert_allclose(pts[0], [(0 - 0.5) * 0.5 / 100, (0 - 0.5) * 0.5 / 100, 0.5])
    back_pts, back_cols = read_ply(ply_bytes(pts, cols))
    np.testing.assert_array_equal(back_pts, pts)
    np.testing.assert_array_equal(back_cols, cols)


def test_predict_end_to_end(capture_dir: Path, tiny_model: Path, tmp_path: Path,
                            capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    out = tmp_path / "out"
    args = ["predict", str(capture_dir), "--out", str(out), "--model", str(tiny_model),
            "--prior", "guided"]  # fmt: skip
    assert main(args) == 0
    for name in ("sparse.csv", "depth.npy", "depth.png", "depth_preview.png", "natural.png",
                 "points.ply", "report.json", "depth_uncertainty.npy",
                 "depth_uncertainty_preview.png"):  # fmt: skip
        assert (out / name).is_file(), name
    depth = np.load(out / "depth.npy")
    assert depth.shape == (SIZE[1], SIZE[0]) and depth.dtype == np.float32
    report = json.loads((out / "report.json").read_text())
    assert report["counts"]["sparse_points"] > 10
    assert {"sparse", "natural", "dense", "total"} <= set(report["timings_s"])
    unc = np.load(out / "depth_uncertainty.npy")
    assert unc.shape == depth.shape and np.all(unc[np.isfinite(depth)] > 0)
    assert report["metrics"]["dense"]["n"] > 0
    pts, _ = read_ply((out / "points.ply").read_bytes())
    assert len(pts) == report["counts"]["valid_dense_pixels"]
    rows = (out / "sparse.csv").read_text().splitlines()
    assert rows[0] == "x,y,z_m,texture,kept" and len(rows) == report["counts"]["sparse_points"] + 1
    # Never overwrite without --force; with it, it works.
    capsys.readouterr()
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert "--force" in err and len(err.splitlines()) == 1
    assert main([*args, "--force"]) == 0
    # --max-dense-uncertainty masks what the map says it does not know.
    limit = float(np.nanmedian(unc))
    assert main([*args, "--force", "--max-dense-uncertainty", str(limit)]) == 0
    masked = np.load(out / "depth.npy")
    assert np.isnan(masked[unc > limit]).all() and np.isfinite(masked[unc <= limit]).any()
    capsys.readouterr()
    assert main([*args, "--force", "--max-dense-uncertainty", "0"]) == 2
    assert main([*args, "--force", "--dense", "align", "--max-dense-uncertainty", "0.1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and "positive" in err[0] and "--dense align" in err[1]


def test_predict_bad_inputs_give_one_line_and_no_output(
    capture_dir: Path, tiny_model: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    broken = tmp_path / "broken"
    shutil.copytree(capture_dir, broken)
    (broken / "calibration.json").unlink()
    cases = [
        ([str(broken)], "calibration.json"),
        ([str(capture_dir / "raw.png")], "--calibration"),
        ([str(capture_dir / "raw.png"), "--calibration", str(tmp_path / "none.json")],
         "not found"),
    ]  # fmt: skip
    # A calibration for another image size.
    other = tmp_path / "other"
    from plenodepth.calibration import Calibration, save_calibration

    save_calibration(Calibration.for_camera(Camera.preset("r5-like"), (100, 100)),
                     other.with_suffix(".json"))  # fmt: skip
    cases.append(([str(capture_dir / "raw.png"), "--calibration", str(other.with_suffix(".json"))],
                  "calibration is for 100x100"))  # fmt: skip
    # A model trained for another camera.
    foreign = tmp_path / "foreign.safetensors"
    card = {"camera": Camera.preset("r12-a").to_dict(), "rings": 1}
    save_model(MicrolensDepthNet(ModelConfig.preset("tiny")), foreign, card)
    cases.append(([str(capture_dir), "--model", str(foreign)], "trained for camera 'r12-a'"))
    for i, (extra, needle) in enumerate(cases):
        out = tmp_path / f"out{i}"
        argv = ["predict", *extra, "--out", str(out), "--prior", "guided"]
        if "--model" not in extra:
            argv += ["--model", str(tiny_model)]
        capsys.readouterr()
        assert main(argv) == 2, extra
        err = capsys.readouterr().err.strip()
        assert needle in err and len(err.splitlines()) == 1, err
        assert not out.exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no staging leftovers


def test_demo_end_to_end(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "demo"
    argv = ["demo", "--out", str(out), "--size", "160", "160", "--samples", "4", "--prior",
            "guided"]  # fmt: skip
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert "sparse (kept)" in text and "dense" in text and "geometric (kept)" in text
    assert load_capture(out / "capture").depth_gt is not None
    report = json.loads((out / "result" / "report.json").read_text())
    assert report["metrics"]["dense"]["n"] > 0 and report["geometric_baseline"]["n"] >= 0
    assert main(argv) == 2  # never overwrites without --force


def test_predict_with_geometric_sparse(capture_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "geo"
    argv = ["predict", str(capture_dir), "--out", str(out), "--sparse", "geometric",
            "--prior", "guided", "--dense", "align", "--align", "ransac"]  # fmt: skip
    assert main(argv) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["sparse_method"] == "geometric" and report["alignment"]["method"] == "ransac"
    # On a textured slanted plane the classical baseline is accurate.
    assert report["metrics"]["sparse_kept"]["mare"] < 0.05


def _readme_python() -> str:
    text = (Path(__file__).parents[1] / "README.md").read_text(encoding="utf-8")
    section = text[text.index("## Python API") :]
    return section[section.index("```python") + len("```python") : section.index("```\n", 12)]


def test_readme_python_snippet_runs(
    capture_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import shutil

    code = _readme_python()
    # The public API only: every import in the snippet comes from the package itself.
    imports = [ln for ln in code.splitlines() if "import" in ln]
    assert imports and all(ln.startswith("from plenodepth import") for ln in imports)
    shutil.copytree(capture_dir, tmp_path / "captures" / "scene_0000")
    monkeypatch.chdir(tmp_path)
    import plenodepth

    assert set(plenodepth.__all__) >= {"Pipeline", "PipelineConfig", "load_capture", "Camera",
                                       "MicrolensGrid", "SparseDepth"}  # fmt: skip
    scope: dict[str, object] = {}
    exec(compile(code, "README.md", "exec"), scope)
    assert (tmp_path / "out" / "scene_0000" / "depth.npy").is_file()
    result = scope["result"]
    assert result.depth.shape == load_capture(capture_dir).size[::-1]  # type: ignore[attr-defined]
    assert scope["geometric"].method == "geometric"  # type: ignore[attr-defined]


def test_predict_evaluate_and_the_pipeline_give_identical_numbers(
    capture_dir: Path, tmp_path: Path
) -> None:
    from plenodepth.cli import main
    from plenodepth.evaluation.methods import (
        CaptureContext,
        MethodSettings,
        SharedResources,
        build_methods,
    )
    from plenodepth.pipeline import Pipeline

    cap = load_capture(capture_dir)
    direct = Pipeline(PipelineConfig(prior="guided", device="cpu")).run(cap)
    # The evaluation (and the benchmark, which runs the same protocol) scores these methods.
    shared = SharedResources(MethodSettings(prior="guided"))
    ctx = CaptureContext(cap, cap.depth_gt, shared, "cap")
    methods = build_methods(("main",), ("theil-sen",), "guided")
    network = methods["network"].run(ctx)
    dense = methods["dense-solver"].run(ctx)
    np.testing.assert_array_equal(dense.depth, direct.depth)
    aligned = Pipeline(PipelineConfig(prior="guided", device="cpu", dense="align")).run(cap)
    np.testing.assert_array_equal(methods["dense-theil-sen"].run(ctx).depth, aligned.depth)
    # The network skips the untextured lenses (NaN) and gives the others what it gives when it
    # runs on every lens.
    from plenodepth.sparse.inference import sparse_from_batch

    untextured = direct.sparse.texture < direct.sparse.info["texture_threshold"]
    assert untextured.any() and np.isnan(direct.sparse.z_m[untextured]).all()
    net, card = shared.model("main", cap)
    every = sparse_from_batch(net, card, ctx.stacks(net.config.rings), textured_only=False)
    assert np.isfinite(every.z_m[untextured]).all()
    np.testing.assert_array_equal(every.kept, direct.sparse.kept)
    readings = Pipeline(PipelineConfig(prior="guided", device="cpu")).shot(cap).lens_readings()
    np.testing.assert_array_equal(every.z_m[~untextured], readings.z_m[~untextured])
    # The pipeline's sparse depth is those readings after the neighbour consensus.
    from plenodepth.sparse.consensus import neighbour_consensus

    pooled = neighbour_consensus(readings, cap.grid, camera=cap.camera)
    np.testing.assert_array_equal(direct.sparse.z_m, pooled.z_m)
    assert direct.sparse.info["consensus"] == {"radius": 2, "agreement": 3.0, "iterations": 2}
    expect = np.where(direct.sparse.kept, direct.sparse.z_m, np.nan)
    np.testing.assert_array_equal(network.depth, expect)
    # The command line writes the same map.
    out = tmp_path / "pred"
    assert main(["predict", str(capture_dir), "--out", str(out), "--prior", "guided",
                 "--device", "cpu"]) == 0  # fmt: skip
    np.testing.assert_array_equal(np.load(out / "depth.npy"), direct.depth)
