"""Evaluation protocol: methods, scoring, tables, the evaluate command and the mini benchmark."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from plenodepth.cli import main
from plenodepth.evaluation import methods as M
from plenodepth.evaluation.benchmark import (
    PRESETS,
    preset_scene_seeds,
    run_benchmark,
    shipped_scene_seeds,
)
from plenodepth.evaluation.methods import CaptureContext, MethodSettings, SharedResources
from plenodepth.evaluation.protocol import EvaluationResult, MethodScore, evaluate_captures
from plenodepth.evaluation.tables import BASELINE_MARK, ORACLE_MARK, loss_lines, table
from plenodepth.metrics import aggregate_metrics, format_table
from plenodepth.simulate.dataset import simulate_dataset
from plenodepth.stacks.dataset import split_captures


@pytest.fixture(scope="module")
def captures(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("eval_captures")
    simulate_dataset(root, 2, seed=4242, size=(192, 192), samples=2, progress=False)
    return root


def _ctx(path: Path, settings: MethodSettings | None = None) -> CaptureContext:
    from plenodepth.capture import load_capture

    cap = load_capture(path)
    shared = SharedResources(settings or MethodSettings(prior="guided"))
    return CaptureContext(cap, cap.depth_gt, shared, path.name)


# ------------------------------------------------------------------------------ methods
def test_every_method_runs_on_a_tiny_capture(captures: Path) -> None:
    ctx = _ctx(captures / "scene_0000")
    h, w = ctx.gt.shape
    methods = M.build_methods(("main",), M.ALIGN_METHODS, "guided")
    assert set(methods) == {
        "random",
        "geometric",
        "network",
        "prior-median",
        "dense-solver",
        "dense-solver-fused",
        *(f"dense-{a}" for a in M.ALIGN_METHODS),
    }
    for name, method in methods.items():
        pred = method.run(ctx)
        assert pred.kind == method.kind, name
        assert pred.seconds >= 0
        if pred.kind == "sparse":
            assert pred.xy is not None and pred.xy.shape == (len(pred.depth), 2)
            assert np.isfinite(pred.depth).any(), name
        else:
            assert pred.depth.shape == (h, w), name
            assert np.isfinite(pred.depth).mean() > 0.9, name
    # Shared stages ran once; a dense method is charged for the network it needed.
    assert ctx.seconds["network:main"] > 0
    dense = methods["dense-theil-sen"].run(ctx)
    assert dense.seconds >= ctx.seconds["network:main"] + ctx.seconds["stacks:r1"]


def test_stage_times_are_exclusive_and_charged_once() -> None:
    import time

    ctx = CaptureContext(
        SimpleNamespace(path=None),
        np.ones((2, 2), np.float32),
        SharedResources(MethodSettings()),
        "x",
    )

    def inner() -> int:
        time.sleep(0.02)
        return 1

    def outer() -> int:
        time.sleep(0.02)
        return ctx.stage("inner", inner) + 1

    with ctx.charged() as used:
        assert ctx.stage("outer", outer) == 2
    assert used == {"outer", "inner"}
    assert 0.015 < ctx.seconds["outer"] < 0.035  # the inner stage is not counted twice
    with ctx.charged() as again:  # cached: still charged for both, nothing recomputed
        ctx.stage("outer", outer)
    assert again == {"outer", "inner"}


def test_random_baseline_is_seeded_and_within_gt_range(captures: Path) -> None:
    a = M.random_depth(_ctx(captures / "scene_0000"))
    b = M.random_depth(_ctx(captures / "scene_0000"))
    c = M.random_depth(_ctx(captures / "scene_0000", MethodSettings(random_seed=1)))
    np.testing.assert_array_equal(a.depth, b.depth)
    assert not np.array_equal(a.depth, c.depth)
    gt = _ctx(captures / "scene_0000").gt
    g = gt[np.isfinite(gt) & (gt > 0)]
    assert a.depth.min() >= g.min() and a.depth.max() <= g.max()
    assert a.info["range_m"] == [float(g.min()), float(g.max())]
    # Every ring-1 lens gets a depth, so its coverage is complete.
    assert np.isfinite(a.depth).all()


def test_prior_alone_is_inverted_and_median_scaled_to_gt() -> None:
    rng = np.random.default_rng(0)
    z = rng.uniform(0.3, 2.0, (40, 50)).astype(np.float32)
    u = (1.0 / (7.0 * z)).astype(np.float32)  # relative inverse depth, unknown scale
    u[0, :5] = -1.0  # non-positive disparity: no depth there
    gt = z.copy()
    gt[1, :5] = np.nan  # invalid ground truth is left out of the scale
    ctx = CaptureContext(SimpleNamespace(path=None), gt, SharedResources(MethodSettings()), "s")
    ctx._cache["prior:network"], ctx._deps["prior:network"] = u, set()
    ctx.seconds["prior:network"] = 0.5
    pred = M.prior_median(ctx)
    assert pred.kind == "dense"
    assert pred.info["median_scale"] == pytest.approx(1 / 7.0, rel=1e-5)  # z_rel = 7 z
    np.testing.assert_allclose(pred.depth[1:], z[1:], rtol=1e-5)
    assert np.isnan(pred.depth[0, :5]).all()
    assert pred.seconds >= 0.5  # charged for the prior it needed
    assert np.isnan(M.median_scale(np.full(3, np.nan), np.ones(3)))


def test_unknown_method_is_one_clear_error() -> None:
    from plenodepth.errors import PlenodepthError

    with pytest.raises(PlenodepthError, match="unknown method.*choose from"):
        M.select_methods(M.build_methods(), ["network", "nope"])


# ------------------------------------------------------------------------------ tables
def _score(name: str, role: str, p: np.ndarray, g: np.ndarray) -> MethodScore:
    return MethodScore(
        name, name.upper(), "sparse", role, "", aggregate_metrics([p], [g]), [0.1], []
    )


def test_tables_mark_and_list_losses_to_baselines() -> None:
    g = np.array([1.0, 1.0, 1.0, 1.0])
    scores = {
        "geometric": _score("geometric", "baseline", g * 1.01, g),
        "prior-median": _score("prior-median", "oracle", g * 1.5, g),
        "network": _score("network", "ours", np.array([1.1, 1.1, 1.1, 1.0]), g),
    }
    result = EvaluationResult(["c"], "exact", scores, "guided", [])
    md = table(result, ["geometric", "network", "prior-median"], "pooled")
    ours = next(line for line in md.splitlines() if line.startswith("| NETWORK"))
    cells = [c.strip() for c in ours.split("|")[1:-1]]
    assert cells[3] == "7.50" + BASELINE_MARK  # MARE: worse than geometric, better than oracle
    assert ORACLE_MARK not in cells[3]
    assert cells[1] == "75.00" + BASELINE_MARK  # MSE (3 x 10² cm²) / 4 vs geometric 1 cm²
    lines = loss_lines(result, ["network"], "pooled")
    assert len(lines) == 1 and "*GEOMETRIC*" in lines[0] and "MARE (%) 7.50 vs 1.00" in lines[0]
    # A loss to the oracle only gets the other marker.
    scores["network"] = _score("network", "ours", g * 1.6, g)
    scores["geometric"] = _score("geometric", "baseline", g * 1.7, g)
    md = table(EvaluationResult(["c"], "exact", scores, "guided", []), ["network"], "pooled")
    assert ORACLE_MARK in md and BASELINE_MARK not in md


def test_format_table_appends_marks() -> None:
    md = format_table({"a": {"mare": 0.1}, "b": {"mare": 0.2}}, ["mare"], {"b": {"mare": "†"}})
    assert "| b | 20.00† |" in md and "| a | **10.00** |" in md


# ------------------------------------------------------------------------------ protocol
def test_sparse_scored_at_points_dense_at_every_pixel(captures: Path) -> None:
    shared = SharedResources(MethodSettings(prior="guided"))
    methods = M.select_methods(
        M.build_methods(("main",), ("theil-sen",), "guided"), ["geometric", "dense-theil-sen"]
    )
    paths = [captures / "scene_0000", captures / "scene_0001"]
    res = evaluate_captures(paths, methods, shared, "exact", progress=False)
    assert res.captures == ["scene_0000", "scene_0001"]
    dense = res.scores["dense-theil-sen"].metrics
    n_valid = sum(int(np.isfinite(_ctx(p).gt).sum()) for p in paths)
    assert dense["pooled"]["n"] + dense["pooled"]["n_missing"] == n_valid
    geo = res.scores["geometric"].metrics
    assert geo["pooled"]["n"] < 200  # lens centres, not pixels
    assert res.scores["geometric"].error_by_depth and res.yardstick
    json.dumps(res.to_json())  # serialisable


# ------------------------------------------------------------------------------ commands
def test_evaluate_command_writes_tables_and_refuses_overwrite(
    captures: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "eval"
    args = [
        "evaluate",
        str(captures),
        "--out",
        str(out),
        "--prior",
        "guided",
        "--methods",
        "random",
        "geometric",
        "network",
        "prior-median",
        "dense-theil-sen",
        "dense-lstsq",
    ]
    assert main(args) == 0
    md = (out / "tables.md").read_text()
    assert "Table I" in md and "pooled" in md and "per-capture" in md
    assert "needs GT scale" in md and "Table II" in md
    data = json.loads((out / "results.json").read_text())
    assert set(data["evaluation"]["methods"]) >= {"random", "network", "dense-lstsq"}
    assert len(data["evaluation"]["methods"]["network"]["per_capture"]) == 2
    for fig in ("qualitative.png", "error_vs_depth_sparse.png", "error_vs_depth_dense.png"):
        assert (out / "figures" / fig).read_bytes()[:4] == b"\x89PNG"
    before = (out / "tables.md").read_bytes()
    capsys.readouterr()
    assert main(args) == 2  # refuses to overwrite
    assert "--force" in capsys.readouterr().err
    assert (out / "tables.md").read_bytes() == before


def test_evaluate_command_user_mistakes(
    captures: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "e"
    assert main(["evaluate", str(captures), "--out", str(out), "--methods", "nope"]) == 2
    assert "unknown method" in capsys.readouterr().err and not out.exists()
    assert (
        main(
            ["evaluate", str(captures), "--out", str(out), "--gt", "stereo", "--methods", "random"]
        )
        == 2
    )
    err = capsys.readouterr().err
    assert "depth_stereo.npy" in err and len(err.strip().splitlines()) == 1
    assert not out.exists() and not list(tmp_path.glob(".e.*"))
    assert main(["evaluate", str(captures), "--out", str(out), "--model", "x.safetensors"]) == 2
    assert "x.safetensors" in capsys.readouterr().err


# ------------------------------------------------------------------------------ benchmark
def test_presets_split_and_seeds() -> None:
    lfs = PRESETS["lfs-sim"]
    assert (lfs.n_captures, lfs.n_train, lfs.n_test) == (59, 49, 10)
    train, test = split_captures(lfs.n_captures, lfs.n_test / lfs.n_captures, lfs.split_seed)
    assert (len(train), len(test)) == (49, 10)
    shipped = shipped_scene_seeds()  # parsed from the shipped model card
    assert len(shipped) >= 870
    for p in PRESETS.values():
        assert not preset_scene_seeds(p) & shipped, p.name


def test_mini_benchmark_end_to_end(tmp_path: Path) -> None:
    out, work = tmp_path / "mini", tmp_path / "work"
    run_benchmark("mini", out, work=work, progress=False, command="test")
    md = (out / "tables.md").read_text()
    for text in (
        "Table I",
        "Table II",
        "pooled",
        "per-capture",
        "Wall time",
        "Hardware",
        "flower stack rings 0",
        "parallel encoders",
        "weighted-mask",
        "paper's recipe",
        "RANSAC",
        "shipped weights",
        "needs GT scale",
    ):
        assert text in md, text
    data = json.loads((out / "results.json").read_text())
    methods = data["evaluation"]["methods"]
    assert {"network-rings2", "network-parallel-separate", "network-paper-recipe",
            "dense-local"} <= set(methods)  # fmt: skip
    assert data["split"]["test"] == data["evaluation"]["captures"]
    assert not set(data["split"]["test"]) & set(data["split"]["train"])
    assert set(data["split"]["validation_for_model_selection"]) <= set(data["split"]["train"])
    assert (out / "figures" / "qualitative.png").is_file()
    # Nothing is overwritten without force; with it, renders, stacks and models are reused.
    from plenodepth.errors import PlenodepthError

    with pytest.raises(PlenodepthError, match="--force"):
        run_benchmark("mini", out, work=work, progress=False)
    run_benchmark("mini", out, work=work, force=True, progress=False)
    again = json.loads((out / "results.json").read_text())
    assert again["timings"]["render_reused"] is True
    assert again["timings"]["train_s"] == {} and again["timings"]["build_s"] == {}
    assert again["evaluation"]["methods"]["network"]["pooled"] == methods["network"]["pooled"]
