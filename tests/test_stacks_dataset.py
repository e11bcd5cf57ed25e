"""On-disk flower-stack training sets: build, split, memory maps, torch Dataset, CLI."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from plenodepth import cli
from plenodepth.calibration import Calibration
from plenodepth.capture import Capture
from plenodepth.errors import PlenodepthError
from plenodepth.optics import Camera
from plenodepth.stacks import (
    BuildConfig,
    StackDataset,
    build_dataset,
    capture_stacks,
    load_dataset_info,
    load_split_arrays,
    stack_targets,
)
from plenodepth.stacks.dataset import Augmentation, augment_stacks, gather_batch, split_captures
from plenodepth.stacks.demosaic import synthetic_plenoptic

CAMERA = Camera.preset("r5-like")
W, H = 160, 144


def _capture(seed: int) -> Capture:
    calib = Calibration.for_camera(CAMERA, (W, H))
    raw, white, truth = synthetic_plenoptic(calib.grid, CAMERA.micro_image_radius_px, seed=seed)
    ys, xs = np.mgrid[0:H, 0:W].astype(np.float32)
    depth = (0.5 + 0.1 * seed + 1e-3 * xs + 5e-4 * ys).astype(np.float32)
    depth[:60] = np.nan  # hides the first row of stack centres (y = 51)
    return Capture(raw=raw, calibration=calib, white=white, raw_rgb=truth, depth_gt=depth)


@pytest.fixture(scope="module")
def captures_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("captures")
    for i in range(3):
        _capture(i).write(root / f"cap{i:02d}")
    return root


@pytest.fixture(scope="module")
def dataset(captures_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("sets") / "ds"
    config = BuildConfig(rings=1, size=23, split_seed=3, test_fraction=0.2)
    build_dataset(captures_dir, out, config, progress=False, command="test")
    return out


def test_split_rules() -> None:
    assert [len(t) for t in split_captures(59, 0.2, 0)] == [47, 12]
    assert [len(t) for t in split_captures(3, 0.2, 0)] == [2, 1]  # at least one test capture
    assert [len(t) for t in split_captures(2, 0.2, 0)] == [1, 1]
    assert [len(t) for t in split_captures(1, 0.2, 0)] == [1, 0]
    assert [len(t) for t in split_captures(5, 0.0, 0)] == [5, 0]
    a, b = split_captures(20, 0.25, seed=7)
    assert set(a.tolist()).isdisjoint(b.tolist()) and len(a) + len(b) == 20
    assert np.array_equal(b, split_captures(20, 0.25, seed=7)[1])
    assert not np.array_equal(b, split_captures(20, 0.25, seed=8)[1])
    with pytest.raises(ValueError):
        split_captures(5, 1.0)


def test_val_split_is_carved_from_train_by_capture() -> None:
    from plenodepth.stacks.dataset import VAL_FRACTION, carve_val

    train, test = split_captures(59, 0.2, 0)
    keep, val = carve_val(train, 59, 0.1, seed=0)
    assert len(val) == 6 and len(keep) == 41  # round(5.9); test (12) untouched
    assert set(keep.tolist()) | set(val.tolist()) == set(train.tolist())
    assert set(val.tolist()).isdisjoint(test.tolist())
    assert np.array_equal(val, carve_val(train, 59, 0.1, seed=0)[1])  # deterministic
    assert not np.array_equal(val, carve_val(train, 59, 0.1, seed=1)[1])
    assert [len(v) for v in carve_val([0, 1], 3, 0.1)] == [1, 1]  # at least one
    assert [len(v) for v in carve_val([4], 2, 0.5)] == [1, 0]  # never all of train
    assert [len(v) for v in carve_val([0, 1, 2], 4, 0.0)] == [3, 0]
    # The CLI states the build's default (its module stays free of the stack code's imports).
    from plenodepth.commands.stacks import add_arguments

    parser = __import__("argparse").ArgumentParser()
    add_arguments(parser)
    args = parser.parse_args(["build", "caps", "--out", "x"])
    assert args.val_fraction == VAL_FRACTION == BuildConfig().val_fraction
    assert args.test_fraction == BuildConfig().test_fraction


def test_stack_code_imports_without_torch() -> None:
    import subprocess
    import sys

    code = ("import sys, plenodepth.stacks.demosaic, plenodepth.stacks.dataset; "
            "print('torch' in sys.modules)")  # fmt: skip
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-500:]
    assert out.stdout.strip() == "False"


def test_build_writes_disjoint_splits_with_counts(dataset: Path, captures_dir: Path) -> None:
    meta = load_dataset_info(dataset)
    assert meta["version"] == 1 and meta["rings"] == 1 and meta["size"] == 23
    assert meta["channels"] == 21 and meta["camera"] == "r5-like" and meta["command"] == "test"
    train, val, test = (meta["splits"][s] for s in ("train", "val", "test"))
    assert set(train["captures"]).isdisjoint(test["captures"] + val["captures"])
    assert set(val["captures"]).isdisjoint(test["captures"])
    assert sorted(train["captures"] + val["captures"] + test["captures"]) == [0, 1, 2]
    assert len(test["captures"]) == 1 and len(val["captures"]) == 1  # at least one each
    grid = Calibration.for_camera(CAMERA, (W, H)).grid
    per_capture = int(grid.stack_inside(23, 1).sum())
    assert per_capture > 0
    for entry in meta["captures"]:
        assert entry["count"] == per_capture
        assert Path(entry["path"]).parent == captures_dir.resolve()
    assert train["count"] == val["count"] == test["count"] == per_capture
    assert meta["split"] == {"seed": 3, "test_fraction": 0.2, "val_fraction": 0.1}
    assert not list(dataset.parent.glob(".*partial"))  # staging folder renamed away


def test_memmaps_hold_what_capture_stacks_computes(dataset: Path) -> None:
    meta = load_dataset_info(dataset)
    arrays = load_split_arrays(dataset, "train")
    n = meta["splits"]["train"]["count"]
    assert isinstance(arrays["stacks"], np.memmap)
    assert arrays["stacks"].shape == (n, 21, 23, 23) and arrays["stacks"].dtype == np.uint8
    assert arrays["target"].shape == (n, 1, 23, 23) and arrays["target"].dtype == np.float32
    assert arrays["mask"].dtype == np.bool_ and arrays["centre_depth"].shape == (n,)
    assert arrays["centres"].shape == (n, 2)
    first = meta["splits"]["train"]["captures"][0]
    entry = meta["captures"][first]
    sl = slice(entry["offset"], entry["offset"] + entry["count"])
    assert (arrays["capture_id"][sl] == first).all()
    from plenodepth.capture import load_capture

    capture = load_capture(entry["path"])
    batch = capture_stacks(capture, rings=1, dtype=np.uint8)
    assert np.array_equal(arrays["stacks"][sl], batch.stacks)
    assert np.array_equal(arrays["lens_index"][sl], batch.lens_index)
    target, mask, centre = stack_targets(capture.depth_gt, capture.grid, batch.lens_index)
    assert np.array_equal(arrays["target"][sl], target)
    assert np.array_equal(arrays["mask"][sl], mask)
    np.testing.assert_array_equal(arrays["centre_depth"][sl], centre)
    assert np.isnan(arrays["centre_depth"]).any() and np.isfinite(arrays["centre_depth"]).any()


def test_stack_dataset_items(dataset: Path) -> None:
    ds = StackDataset(dataset, "test")
    assert len(ds) == load_dataset_info(dataset)["splits"]["test"]["count"]
    item = ds[0]
    assert item["stack"].shape == (21, 23, 23) and item["stack"].dtype == torch.float32
    assert 0.0 <= float(item["stack"].min()) and float(item["stack"].max()) <= 1.0
    assert item["target"].shape == (1, 23, 23) and item["target"].dtype == torch.float32
    assert item["mask"].shape == (1, 23, 23) and item["mask"].dtype == torch.bool
    assert item["centre_depth"].shape == () and item["centre_depth"].dtype == torch.float32
    assert ds[-1]["lens_index"] == ds[len(ds) - 1]["lens_index"]
    with pytest.raises(IndexError):
        ds[len(ds)]
    loader = torch.utils.data.DataLoader(ds, batch_size=4, shuffle=False)
    batch = next(iter(loader))
    assert batch["stack"].shape == (4, 21, 23, 23)


def test_augmentation_keeps_shape_and_is_deterministic(dataset: Path) -> None:
    plain = StackDataset(dataset, "train")
    aug = StackDataset(dataset, "train", augment=True, seed=5)
    again = StackDataset(dataset, "train", augment=True, seed=5)
    other = StackDataset(dataset, "train", augment=True, seed=6)
    a, b, c, p = aug[3]["stack"], again[3]["stack"], other[3]["stack"], plain[3]["stack"]
    assert a.shape == p.shape == (21, 23, 23)
    assert torch.equal(a, b) and not torch.equal(a, c) and not torch.equal(a, p)
    assert (p == 0).any() and (a[p == 0] == 0).all()  # the dark gaps stay exactly dark
    assert 0.0 <= float(a.min()) and float(a.max()) <= 1.0
    assert torch.equal(aug[3]["target"], plain[3]["target"])  # geometry untouched
    aug.set_epoch(1)
    assert not torch.equal(aug[3]["stack"], a)
    g = torch.Generator().manual_seed(0)
    x = torch.rand(2, 21, 23, 23)
    y = augment_stacks(x, g, Augmentation(brightness=0, contrast=0, colour=0, noise_std=0))
    assert torch.allclose(x, y)


def test_gather_batch_fast_path(dataset: Path) -> None:
    arrays = load_split_arrays(dataset, "train")
    idx = np.array([5, 0, 9, 2])
    batch = gather_batch(arrays, idx)
    assert batch["stack"].shape == (4, 21, 23, 23) and batch["stack"].dtype == torch.float32
    expected = torch.from_numpy(np.array(arrays["stacks"][5], dtype=np.float32)) / 255.0
    assert torch.equal(batch["stack"][0], expected)
    assert torch.equal(batch["stack"][0], StackDataset(dataset, "train")[5]["stack"])
    assert torch.equal(batch["target"][2], torch.from_numpy(np.array(arrays["target"][9])))


def test_cli_refuses_to_overwrite(
    dataset: Path, captures_dir: Path, capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # Only this command: others in COMMANDS may not be importable in every checkout.
    monkeypatch.setattr(cli, "COMMANDS", (("stacks", "plenodepth.commands.stacks"),))
    before = (dataset / "dataset.json").read_text()
    rc = cli.main(["stacks", "build", str(captures_dir), "--out", str(dataset), "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2
    assert err.count("\n") == 1 and "already exists" in err and "--force" in err
    assert (dataset / "dataset.json").read_text() == before


def test_cli_build_force_and_info(
    captures_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setattr(cli, "COMMANDS", (("stacks", "plenodepth.commands.stacks"),))
    out = tmp_path / "set"
    args = ["stacks", "build", str(captures_dir), "--out", str(out), "--rings", "0",
            "--test-fraction", "0.34", "--split-seed", "1", "--no-progress"]
    assert cli.main(args) == 0
    assert cli.main([*args, "--force"]) == 0
    meta = json.loads((out / "dataset.json").read_text())
    assert meta["channels"] == 3 and "--rings 0" in meta["command"]
    assert load_split_arrays(out, "test")["stacks"].shape[1:] == (3, 23, 23)
    assert cli.main(["stacks", "info", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "train:" in printed and "val:" in printed and "val stacks" in printed
    assert cli.main(["stacks", "build", str(captures_dir), "--out", str(tmp_path / "x"),
                     "--size", "22"]) == 2


def test_build_needs_ground_truth(tmp_path: Path) -> None:
    cap = _capture(0)
    no_gt = Capture(raw=cap.raw, calibration=cap.calibration, white=cap.white)
    no_gt.write(tmp_path / "caps" / "a")
    with pytest.raises(PlenodepthError, match="depth_gt"):
        build_dataset(tmp_path / "caps", tmp_path / "ds", progress=False)
    assert not (tmp_path / "ds").exists()
    with pytest.raises(PlenodepthError, match="not found"):
        load_dataset_info(tmp_path / "ds")
