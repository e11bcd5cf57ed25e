"""Microlens Depth Network: shapes, losses, training, resume, safetensors, inference checks."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from plenodepth.calibration import Calibration
from plenodepth.capture import Capture
from plenodepth.errors import ModelError, PlenodepthError
from plenodepth.optics import Camera
from plenodepth.sparse.checkpoint import load_model, save_model
from plenodepth.sparse.inference import check_compatible, predict_stacks
from plenodepth.sparse.losses import centre_weights, masked_loss
from plenodepth.sparse.model import MicrolensDepthNet, ModelConfig, count_parameters, describe
from plenodepth.sparse.train import TrainConfig, train
from plenodepth.stacks import BuildConfig, build_dataset
from plenodepth.stacks.demosaic import synthetic_plenoptic

CAMERA = Camera.preset("r5-like")


@pytest.mark.parametrize("rings,channels", [(0, 3), (1, 21), (2, 57)])
@pytest.mark.parametrize("parallel", ["none", "shared", "separate"])
def test_shapes_of_every_variant(rings: int, channels: int, parallel: str) -> None:
    cfg = ModelConfig.preset("tiny", rings=rings, parallel_encoders=parallel)
    net = MicrolensDepthNet(cfg).eval()
    assert cfg.in_channels == channels
    x = torch.rand(3, channels, 23, 23)
    assert net(x).shape == (3, 1, 23, 23)
    assert net.centre_depth(x).shape == (3,)
    assert (net(x) > 0).all()  # log-depth output is always a positive distance


def test_parameter_counts_and_flops() -> None:
    cpu = MicrolensDepthNet(ModelConfig.preset("cpu"))
    paper = MicrolensDepthNet(ModelConfig.preset("paper"))
    # Count by hand for the first conv of the cpu preset: 21 * 32 * 3 * 3 weights + BN (2 * 32).
    first = cpu.encoder[0]
    assert sum(p.numel() for p in first.parameters()) == 21 * 32 * 9 + 2 * 32
    assert count_parameters(cpu) < count_parameters(paper)
    d = describe(cpu)
    assert d["parameters"] == count_parameters(cpu)
    # Shipped weights must stay small: float32 bytes well under 20 MB.
    assert 4 * d["parameters"] < 20e6
    # Encoder conv 1 alone: 2 * (21 * 9) MACs per output * 32 channels * 12 * 12 outputs.
    assert d["flops_per_stack"] > 2 * 21 * 9 * 32 * 144
    separate = MicrolensDepthNet(ModelConfig.preset("tiny", parallel_encoders="separate"))
    shared = MicrolensDepthNet(ModelConfig.preset("tiny", parallel_encoders="shared"))
    assert count_parameters(separate) > count_parameters(shared)


@pytest.mark.parametrize("uncertainty", [False, True])
def test_centre_decoding_equals_the_full_map_at_its_centre(uncertainty: bool) -> None:
    # Inference decodes only the rows and columns that reach the centre pixel; the full decoder
    # is the independent reference. Random weights of a realistic size, eval-mode batch norm.
    torch.manual_seed(3)
    net = MicrolensDepthNet(ModelConfig(uncertainty=uncertainty))
    for module in net.modules():
        if isinstance(module, torch.nn.BatchNorm2d):
            module.running_mean.uniform_(-0.5, 0.5)
            module.running_var.uniform_(0.5, 2.0)
            torch.nn.init.uniform_(module.weight, 0.5, 1.5)
            torch.nn.init.uniform_(module.bias, -0.2, 0.2)
    net.eval()
    x = torch.rand(64, net.config.in_channels, 23, 23)
    with torch.no_grad():
        full = net.forward_normalised(x)[:, :, 11, 11]
        z_full = net.to_depth(full[:, 0])
        z, u = net.centre_prediction(x)
    torch.testing.assert_close(z, z_full, rtol=1e-5, atol=1e-6)
    if uncertainty:
        assert u is not None
        torch.testing.assert_close(u, net.relative_uncertainty(full[:, 0], full[:, 1]))
    # The inference encoder (batch norm folded, channels-last) against the modules themselves.
    with torch.no_grad():
        folded = net._encode(x)
        if net.config.input_norm == "stack":
            std, mean = torch.std_mean(x, dim=(1, 2, 3), keepdim=True)
            x_in = (x - mean) / (std + 0.02)
        else:
            x_in = x
        torch.testing.assert_close(folded, net.encoder(x_in), rtol=1e-5, atol=1e-5)
    windows = net._centre_windows()
    # The centre pixel depends on at most 5 x 5 pixels of any decoder map (of up to 23 x 23).
    assert windows[-1][2:] == (11, 11) and all(hi - lo <= 4 for lo, hi, _, _ in windows)
    net.train()  # batch statistics need the whole map: the full decoder runs
    z_train, _ = net.centre_prediction(x)
    assert z_train.shape == (64,)


def test_masked_loss_ignores_masked_pixels() -> None:
    pred = torch.zeros(2, 1, 23, 23)
    target = torch.ones(2, 1, 23, 23)
    mask = torch.zeros(2, 1, 23, 23, dtype=torch.bool)
    mask[:, :, 11, 11] = True
    target_garbage = target.clone()
    target_garbage[~mask] = float("nan")  # must not leak through
    for kind in ("masked-mse", "weighted-mask", "huber"):
        a = masked_loss(pred, target, mask, kind)
        b = masked_loss(pred, target_garbage, mask, kind)
        assert torch.isfinite(b) and torch.equal(a, b)
    assert masked_loss(pred, target, mask).item() == pytest.approx(1.0)
    w = centre_weights(23)
    assert w[0, 0, 11, 11] == 1.0 and w[0, 0, 0, 0] < 0.2


def _captures(root: Path, n: int, size: tuple[int, int] = (160, 144)) -> Path:
    calib = Calibration.for_camera(CAMERA, size)
    w, h = size
    for i in range(n):
        raw, white, truth = synthetic_plenoptic(calib.grid, CAMERA.micro_image_radius_px, seed=i)
        ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
        depth = (0.5 + 0.2 * i + 2e-3 * xs + 1e-3 * ys).astype(np.float32)
        Capture(raw=raw, calibration=calib, white=white, raw_rgb=truth, depth_gt=depth).write(
            root / f"cap{i}"
        )
    return root


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    caps = _captures(tmp_path_factory.mktemp("caps"), 3)
    out = tmp_path_factory.mktemp("ds") / "ds"
    build_dataset(caps, out, BuildConfig(rings=1, test_fraction=0.34), progress=False)
    return out


def _cfg(**kw) -> TrainConfig:
    base = TrainConfig(epochs=2, batch_size=16, lr=1e-3, seed=7, augment=True, loss="masked-mse",
                       lr_schedule="constant", device="cpu",
                       model=ModelConfig.preset("tiny"))  # fmt: skip
    return replace(base, **kw)


def test_tiny_model_overfits(tiny_dataset: Path, tmp_path: Path) -> None:
    cfg = _cfg(epochs=60, batch_size=64, augment=False, lr=3e-3)
    card = train(tiny_dataset, tmp_path / "run", cfg, progress=False)
    import csv

    rows = list(csv.DictReader((tmp_path / "run" / "metrics.csv").open()))
    first, last = float(rows[0]["train_loss"]), float(rows[-1]["train_loss"])
    assert last < first / 10, (first, last)
    assert card["rings"] == 1 and card["camera"]["name"] == "r5-like"
    assert (tmp_path / "run" / "model.safetensors").is_file()


def test_resume_equals_uninterrupted(tiny_dataset: Path, tmp_path: Path) -> None:
    train(tiny_dataset, tmp_path / "full", _cfg(epochs=3), progress=False)
    train(tiny_dataset, tmp_path / "part", _cfg(epochs=2), progress=False)
    train(tiny_dataset, tmp_path / "part", _cfg(epochs=3), resume=True, progress=False)
    from safetensors.torch import load_file

    a = load_file(str(tmp_path / "full" / "checkpoints" / "last.safetensors"))
    b = load_file(str(tmp_path / "part" / "checkpoints" / "last.safetensors"))
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    with pytest.raises(PlenodepthError, match="not empty"):
        train(tiny_dataset, tmp_path / "full", _cfg(epochs=3), progress=False)


def test_fine_tune_starts_from_the_init_model(tiny_dataset: Path, tmp_path: Path) -> None:
    train(tiny_dataset, tmp_path / "base", _cfg(epochs=1), progress=False)
    base, base_card = load_model(tmp_path / "base" / "model.safetensors")
    # lr = 0: Adam leaves every weight where the init put it (BN running stats still move).
    card = train(tiny_dataset, tmp_path / "ft", _cfg(epochs=1, lr=0.0,
                 init=str(tmp_path / "base" / "model.safetensors")), progress=False)  # fmt: skip
    tuned, _ = load_model(tmp_path / "ft" / "model.safetensors")
    assert tuned.config == base.config  # architecture and depth normalisation kept
    for (k, a), b in zip(base.state_dict().items(), tuned.state_dict().values(), strict=True):
        if "running" not in k and "num_batches" not in k:
            assert torch.equal(a, b), k
    assert card["training"]["config"]["init"].endswith("model.safetensors")
    ring2 = MicrolensDepthNet(ModelConfig.preset("tiny", rings=2))
    save_model(ring2, tmp_path / "r2.safetensors", {"camera": CAMERA.to_dict(), "rings": 2})
    with pytest.raises(PlenodepthError, match="rings"):
        train(tiny_dataset, tmp_path / "bad",
              _cfg(epochs=1, init=str(tmp_path / "r2.safetensors")), progress=False)  # fmt: skip


def test_safetensors_round_trip_and_checks(tmp_path: Path) -> None:
    net = MicrolensDepthNet(ModelConfig.preset("tiny", target_mean=0.1, target_std=0.5)).eval()
    card = {"camera": CAMERA.to_dict(), "rings": 1, "name": "t"}
    save_model(net, tmp_path / "m.safetensors", card)
    back, back_card = load_model(tmp_path / "m.safetensors")
    x = torch.rand(5, 21, 23, 23)
    with torch.inference_mode():
        assert torch.equal(net(x), back(x))
    assert back.config == net.config
    stacks = (np.random.default_rng(0).random((7, 21, 23, 23)) * 255).astype(np.uint8)
    np.testing.assert_allclose(
        predict_stacks(back, stacks, batch_size=3),
        back.centre_depth(torch.from_numpy(stacks).float() / 255).detach().numpy(),
        rtol=1e-6,
    )
    check_compatible(back_card, CAMERA.with_sensor(256, 256), 1, "cap")
    other = Camera.preset("r12-a")
    with pytest.raises(ModelError, match="trained for camera 'r5-like'"):
        check_compatible(back_card, other, 1, "cap")
    with pytest.raises(ModelError, match="rings=1, not rings=2"):
        check_compatible(back_card, CAMERA, 2, "cap")
    (tmp_path / "m.json").unlink()
    with pytest.raises(ModelError, match="model card missing"):
        load_model(tmp_path / "m.safetensors")


def test_shipped_weights_on_unseen_captures() -> None:
    """The shipped model on three scenes whose seeds no training capture used.

    Stated bound (see docs/results for the held-out figures): pooled over the lenses kept by the
    texture and uncertainty filters of the three scenes (measured: 395 of 609 lenses kept, MARE
    5.3 %, delta1 97.7 %, 0.11x the constant predictor's MARE) it must keep more than 250 lenses,
    stay under 8 % MARE, be within a factor 1.25 of the truth on more than 93 % of them and cut
    the error of the best constant predictor (the training set's median depth) by 4x.
    """
    from plenodepth.metrics import depth_metrics
    from plenodepth.simulate import Scene, render_capture
    from plenodepth.sparse.inference import predict, resolve_model

    # The shipped default for an r5-like capture is the camera's own network.
    _, card = resolve_model(None, camera=CAMERA)
    assert card["name"] == "mdn-r5-like" and card["camera"]["name"] == "r5-like"
    cam = CAMERA.with_sensor(384, 384)
    z, g = [], []
    for seed in (424242, 777, 31337):
        cap = render_capture(Scene.random(seed, cam), cam, samples=8, seed=seed)
        sparse = predict(cap)
        z.append(sparse.z_m[sparse.kept])
        g.append(sparse.gt_at(cap.depth_gt)[sparse.kept])
    zz, gg = np.concatenate(z), np.concatenate(g)
    ours = depth_metrics(zz, gg)
    typical = float(np.exp(card["normalisation"]["target_mean"]))
    constant = depth_metrics(np.full_like(zz, typical), gg)
    assert ours["n"] > 250
    assert ours["mare"] < 0.25 * constant["mare"], (ours["mare"], constant["mare"])
    assert ours["mare"] < 0.08, ours["mare"]
    assert ours["delta1"] > 0.93, ours["delta1"]


def test_distributed_training_with_torchrun(tiny_dataset: Path, tmp_path: Path) -> None:
    """Two CPU processes (gloo) through torchrun, the way users scale training out."""
    import os
    import shutil
    import subprocess

    torchrun = shutil.which("torchrun")
    if torchrun is None:
        pytest.skip("torchrun is not on PATH")
    env = dict(os.environ, OMP_NUM_THREADS="1")
    cmd = [torchrun, "--nproc_per_node=2", "-m", "plenodepth", "train", str(tiny_dataset),
           "--out", str(tmp_path / "ddp"), "--epochs", "2", "--preset", "tiny",
           "--batch-size", "8", "--device", "cpu"]  # fmt: skip
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300,
                          cwd=tmp_path)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert (tmp_path / "ddp" / "model.safetensors").is_file()
    assert len((tmp_path / "ddp" / "metrics.csv").read_text().splitlines()) == 3


def test_cosine_schedule_is_a_function_of_the_epoch() -> None:
    from plenodepth.sparse.train import TrainConfig, epoch_lr

    cfg = TrainConfig(epochs=10, lr=1e-3, lr_schedule="cosine")
    lrs = [epoch_lr(cfg, e) for e in range(10)]
    assert lrs[0] == pytest.approx(1e-3)
    assert lrs[5] == pytest.approx(0.5e-3)
    assert all(np.diff(lrs) < 0)
    assert epoch_lr(TrainConfig(lr=2e-3, lr_schedule="constant"), 7) == 2e-3
    with pytest.raises(Exception, match="unknown lr schedule"):
        epoch_lr(TrainConfig(lr_schedule="step"), 0)


def test_laplace_nll_ignores_masked_pixels_and_calibrates_the_scale() -> None:
    from plenodepth.sparse.losses import laplace_nll

    pred = torch.zeros(2, 1, 5, 5)
    target = torch.full((2, 1, 5, 5), 0.2)
    mask = torch.zeros(2, 1, 5, 5, dtype=torch.bool)
    mask[:, :, :3] = True
    target[~mask] = float("nan")  # masked pixels may hold anything, even NaN
    # For a fixed error e the likelihood e / b + log b is smallest at b = e (Laplace MLE).
    scales = torch.linspace(-4.0, 0.0, 401)
    losses = [float(laplace_nll(pred, torch.full_like(pred, s), target, mask)) for s in scales]
    best = float(scales[int(np.argmin(losses))])
    assert best == pytest.approx(np.log(0.2), abs=0.02)
    assert np.isfinite(losses).all()


def test_uncertainty_channel_extends_a_trained_net_without_changing_depth() -> None:
    from plenodepth.sparse.model import INITIAL_SCALE, with_uncertainty

    torch.manual_seed(0)
    net = MicrolensDepthNet(ModelConfig.preset("tiny", target_mean=0.1, target_std=0.5)).eval()
    wide = with_uncertainty(net).eval()
    assert wide.config.uncertainty and wide.config.out_channels == 2
    x = torch.rand(4, 21, 23, 23)
    with torch.inference_mode():
        torch.testing.assert_close(net(x), wide(x))
        assert wide.forward_normalised(x).shape == (4, 2, 23, 23)
        z, u = wide.centre_prediction(x)
    torch.testing.assert_close(z, net.centre_depth(x))
    # A fresh channel says INITIAL_SCALE everywhere: in log depth, b * std relative error.
    torch.testing.assert_close(u, torch.full_like(u, INITIAL_SCALE * 0.5))
    assert net.centre_prediction(x)[1] is None


def test_laplace_training_filters_by_predicted_uncertainty(
    tiny_dataset: Path, tmp_path: Path
) -> None:
    from plenodepth.sparse.inference import predict_stacks_with_uncertainty, sparse_from_batch
    from plenodepth.stacks import capture_stacks

    card = train(tiny_dataset, tmp_path / "run", _cfg(epochs=2, loss="laplace-nll"),
                 progress=False)  # fmt: skip
    assert card["model"]["uncertainty"] is True and card.selected_on == "val"
    table = card.uncertainty_table
    assert table == card.val_metrics["uncertainty_filter"]
    coverage = [row["coverage"] for row in table]
    assert coverage == sorted(coverage) and 0.0 <= coverage[0] <= coverage[-1] <= 1.0
    net, card = load_model(tmp_path / "run" / "model.safetensors")
    from plenodepth.capture import load_capture
    from plenodepth.stacks.dataset import read_dataset_info

    cap = load_capture(read_dataset_info(tiny_dataset)["captures"][0]["path"])
    batch = capture_stacks(cap, rings=1, size=23)
    z, u = predict_stacks_with_uncertainty(net, batch.stacks)
    assert u is not None and (u > 0).all() and np.isfinite(z).all()
    limit = float(np.median(u))
    sparse = sparse_from_batch(net, card, batch, texture_threshold=0.0, max_uncertainty=limit)
    np.testing.assert_array_equal(sparse.kept, u <= limit)
    np.testing.assert_array_equal(sparse.uncertainty, u)
    assert sparse.to_csv().splitlines()[0] == "x,y,z_m,texture,kept,uncertainty"
    off = sparse_from_batch(net, card, batch, texture_threshold=0.0, max_uncertainty=np.inf)
    assert off.kept.all()
    # Stacks assembled batch by batch into one buffer, or only some rows, give the same
    # numbers as the whole array, and the texture-only run leaves the untextured lenses out.
    z_b, u_b = predict_stacks_with_uncertainty(net, batch, batch_size=3)
    np.testing.assert_array_equal(z_b, z)
    np.testing.assert_array_equal(u_b, u)
    rows = np.array([len(z) - 1, 0, 2])
    z_r, u_r = predict_stacks_with_uncertainty(net, batch, batch_size=2, rows=rows)
    np.testing.assert_array_equal(z_r, z[rows])
    np.testing.assert_array_equal(u_r, u[rows])
    # The accelerator path (crops uploaded once, stacks gathered by torch indexing), on the CPU.
    z_d, u_d = predict_stacks_with_uncertainty(net, batch, batch_size=2, rows=rows,
                                               gather_on_device=True)  # fmt: skip
    np.testing.assert_array_equal(z_d, z[rows])
    np.testing.assert_array_equal(u_d, u[rows])
    u8 = capture_stacks(cap, rings=1, size=23, dtype=np.uint8)
    z_u8, _ = predict_stacks_with_uncertainty(net, u8, gather_on_device=True)
    np.testing.assert_array_equal(z_u8, predict_stacks_with_uncertainty(net, u8.stacks)[0])
    thr = float(np.quantile(batch.texture, 0.4))
    full = sparse_from_batch(net, card, batch, texture_threshold=thr, max_uncertainty=np.inf,
                             textured_only=False)  # fmt: skip
    some = sparse_from_batch(net, card, batch, texture_threshold=thr, max_uncertainty=np.inf)
    textured = batch.texture >= thr
    assert 0 < textured.sum() < len(batch)
    np.testing.assert_array_equal(some.kept, full.kept)
    np.testing.assert_array_equal(some.z_m[textured], full.z_m[textured])
    np.testing.assert_array_equal(some.uncertainty[textured], full.uncertainty[textured])
    assert np.isnan(some.z_m[~textured]).all() and np.isnan(some.uncertainty[~textured]).all()
    # A depth-only fine-tune of an uncertainty model would let that channel go stale.
    with pytest.raises(PlenodepthError, match="laplace-nll"):
        train(tiny_dataset, tmp_path / "ft",
              _cfg(epochs=1, init=str(tmp_path / "run" / "model.safetensors")),
              progress=False)  # fmt: skip


def test_stack_input_norm_ignores_exposure() -> None:
    def encoder_input(cfg: ModelConfig, x: torch.Tensor) -> torch.Tensor:
        # With autograd on, the forward runs the encoder's own modules (inference folds them).
        net = MicrolensDepthNet(cfg).eval()
        seen: list[torch.Tensor] = []
        net.encoder[0].register_forward_pre_hook(lambda _m, a: seen.append(a[0].detach().clone()))
        net(x)
        return seen[0]

    x = torch.rand(3, 21, 23, 23) * 0.5
    norm, plain = ModelConfig.preset("tiny", input_norm="stack"), ModelConfig.preset("tiny")
    a = encoder_input(norm, x)
    torch.testing.assert_close(a.mean(dim=(1, 2, 3)), torch.zeros(3), atol=1e-5, rtol=0)
    # A black-level offset vanishes exactly; a gain only moves it by the spread floor's share.
    torch.testing.assert_close(encoder_input(norm, x + 0.1), a, atol=1e-5, rtol=0)
    spread = x.std(dim=(1, 2, 3)).min()
    assert (encoder_input(norm, 1.5 * x) - a).abs().max() < 0.02 / spread * a.abs().max()
    torch.testing.assert_close(encoder_input(plain, x), x)  # the paper's input, untouched
    with pytest.raises(ValueError, match="input_norm"):
        ModelConfig.preset("tiny", input_norm="batch")


def test_card_filter_is_the_loosest_threshold_reaching_the_delta1_target() -> None:
    from plenodepth.sparse.train import (
        KEPT_COVERAGE_FLOOR,
        calibrated_max_uncertainty,
        uncertainty_table,
    )

    rng = np.random.default_rng(0)
    gt = rng.uniform(0.3, 2.0, 4000)
    u = rng.uniform(0.0, 0.4, 4000)
    for noise in (1.0, 3.0):  # calibrated errors, then errors 3x larger than stated
        z = gt * np.exp(rng.laplace(0.0, noise * u))
        table = uncertainty_table(z, u, gt)
        coverage = [r["coverage"] for r in table]
        assert coverage == sorted(coverage)
        np.testing.assert_allclose(coverage, np.clip(np.array([r["max_uncertainty"] for r in
                                   table]) / 0.4, 0, 1), atol=0.03)  # fmt: skip
        limit = calibrated_max_uncertainty(table)
        chosen = next(r for r in table if r["max_uncertainty"] == limit)
        assert chosen["coverage"] >= KEPT_COVERAGE_FLOOR
        stricter = [r for r in table if r["max_uncertainty"] < limit]
        looser = [r for r in table if r["max_uncertainty"] > limit]
        assert looser and stricter
        if chosen["delta1"] >= 0.95:  # the accuracy rule decided: nothing looser reaches it
            assert all(r["delta1"] < 0.95 for r in looser)
        else:  # the coverage floor decided: every stricter threshold keeps too few
            assert all(r["coverage"] < KEPT_COVERAGE_FLOOR for r in stricter)
    # The poorly calibrated network is the one the floor had to rescue.
    assert chosen["delta1"] < 0.95


def test_uncertainty_filter_keeps_a_minimum_of_the_most_certain_lenses(tmp_path: Path) -> None:
    from plenodepth.capture import load_capture
    from plenodepth.sparse.inference import MIN_KEPT_LENSES, sparse_from_batch
    from plenodepth.sparse.model import with_uncertainty
    from plenodepth.stacks import capture_stacks

    cap = load_capture(_captures(tmp_path, 1, size=(320, 288)) / "cap0")
    batch = capture_stacks(cap, rings=1, size=23)
    torch.manual_seed(0)
    net = with_uncertainty(MicrolensDepthNet(ModelConfig.preset("tiny"))).eval()
    with torch.no_grad():  # make the untrained scale vary from lens to lens
        net.decoder[-1].weight[:, 1].normal_(0.0, 1.0)
    assert len(batch.stacks) > MIN_KEPT_LENSES
    with pytest.warns(UserWarning, match="most certain"):
        sparse = sparse_from_batch(net, {}, batch, texture_threshold=0.0, max_uncertainty=1e-6)
    assert sparse.n_kept == MIN_KEPT_LENSES
    worst_kept = sparse.uncertainty[sparse.kept].max()
    assert np.unique(sparse.uncertainty).size > MIN_KEPT_LENSES
    assert (sparse.uncertainty[~sparse.kept] >= worst_kept).all()


def test_best_epoch_is_chosen_on_val_and_test_is_scored_once(
    tiny_dataset: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Val and test disagree (test's ground truth is val's, tripled): the exported epoch is the
    best on val, the card's threshold comes from val's table and test is evaluated once, after
    the last epoch, with the exported model."""
    import csv

    from plenodepth.sparse import train as train_module
    from plenodepth.stacks import load_split_arrays

    val = load_split_arrays(tiny_dataset, "val")
    test = {**val, "centre_depth": np.asarray(val["centre_depth"]) * 3.0}

    def loader(path: str, split: str) -> dict[str, np.ndarray]:
        return {"train": load_split_arrays(path, "train"), "val": val, "test": test}[split]

    seen: list[str] = []
    evaluate = train_module.evaluate_split

    def spy(model, split, device):  # noqa: ANN001, ANN202
        seen.append(split.name)
        return evaluate(model, split, device)

    monkeypatch.setattr(train_module, "evaluate_split", spy)
    run = tmp_path / "run"
    card = train(tiny_dataset, run, _cfg(epochs=4, loss="laplace-nll", lr=3e-3),
                 progress=False, load_arrays=loader)  # fmt: skip
    assert seen == ["val"] * 4 + ["test"]
    rows = list(csv.DictReader((run / "metrics.csv").open()))
    assert not any("test" in key for key in rows[0])
    # With an uncertainty channel the epoch is chosen on the most certain half of val's lenses.
    val_mare = [float(r["val_certain_half_mare"]) for r in rows]
    best = int(np.argmin(val_mare)) + 1
    assert card.selected_on == "val" and card.val_metrics["epoch"] == best
    assert card.training["exported_epoch"] == best
    assert card.val_metrics["certain_half_mare"] == pytest.approx(min(val_mare))
    assert card.val_metrics["mare"] == pytest.approx(float(rows[best - 1]["val_mare"]))
    from plenodepth.sparse.train import calibrated_max_uncertainty, evaluate_arrays

    table = card.val_metrics["uncertainty_filter"]
    assert card.max_uncertainty == calibrated_max_uncertainty(table)
    net, on_disk = load_model(run / "model.safetensors")
    assert on_disk == card and on_disk.test_metrics is not None
    scored = evaluate_arrays(net, test, torch.device("cpu"))
    assert card.test_metrics["mare"] == pytest.approx(scored["mare"])
    assert card.test_metrics["mare"] != pytest.approx(card.val_metrics["mare"])  # they disagree
    assert card["test_metrics"] == card.test_metrics  # the JSON view reads the same card


def test_old_sets_get_a_val_split_carved_from_train(tiny_dataset: Path, tmp_path: Path) -> None:
    """A set from before the val split: train carves val from train by capture, never test."""
    import json
    import shutil

    old = tmp_path / "old"
    shutil.copytree(tiny_dataset, old)
    meta = json.loads((old / "dataset.json").read_text())
    # Rebuild the train folder of a 2-train-capture set as 0.1.0 wrote it: train = train + val.
    val_ids, train_ids = meta["splits"]["val"]["captures"], meta["splits"]["train"]["captures"]
    from plenodepth.stacks import load_split_arrays

    parts = [load_split_arrays(tiny_dataset, s) for s in ("train", "val")]
    first = "train" if train_ids[0] < val_ids[0] else "val"
    order = parts if first == "train" else parts[::-1]
    offset = 0
    for cap_id in sorted(train_ids + val_ids):
        meta["captures"][cap_id].update(split="train", offset=offset)
        offset += meta["captures"][cap_id]["count"]
    for name in order[0]:
        np.save(old / "train" / f"{name}.npy", np.concatenate([np.asarray(p[name]) for p in order]))
    shutil.rmtree(old / "val")
    meta["splits"] = {"train": {"count": offset, "captures": sorted(train_ids + val_ids)},
                      "test": meta["splits"]["test"]}  # fmt: skip
    (old / "dataset.json").write_text(json.dumps(meta))
    card = train(old, tmp_path / "run", _cfg(epochs=1), progress=False)
    splits = card.training["splits"]
    assert splits["val"]["source"] == "carved from train" and len(splits["val"]["captures"]) == 1
    assert set(splits["val"]["captures"]) <= set(meta["splits"]["train"]["captures"])
    assert set(splits["val"]["captures"]).isdisjoint(splits["train"]["captures"])
    assert splits["test"]["captures"] == meta["splits"]["test"]["captures"]
    assert "carved by capture" in card.training["splits_note"]
    assert card.selected_on == "val" and card.val_metrics["n"] > 0


def test_trainer_augments_with_the_exported_augmentation(
    tiny_dataset: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """One photometric path: the trainer calls plenodepth.stacks.dataset.augment_stacks with
    TrainConfig.augmentation, whose default is Augmentation() (what StackDataset uses)."""
    import plenodepth.stacks.dataset as stacks
    from plenodepth.sparse import train as train_module
    from plenodepth.stacks import StackDataset
    from plenodepth.stacks.dataset import Augmentation

    assert train_module.augment_stacks is stacks.augment_stacks
    assert not hasattr(train_module, "_augment")
    assert TrainConfig().augmentation == Augmentation()
    assert StackDataset(tiny_dataset, "train", augment=True).augmentation == Augmentation()
    calls: list[Augmentation] = []
    real = stacks.augment_stacks

    def spy(x, gen, aug):  # noqa: ANN001, ANN202
        calls.append(aug)
        return real(x, gen, aug)

    monkeypatch.setattr(train_module, "augment_stacks", spy)
    custom = Augmentation(brightness=0.1, contrast=0.1, colour=0.0, noise_std=0.0)
    train(tiny_dataset, tmp_path / "run", _cfg(epochs=2, augmentation=custom, mirror=False),
          progress=False)  # fmt: skip
    assert calls == [custom, custom]  # one batch per epoch on the tiny set
    # The trainer's augment step is augment_stacks itself (mirror off): same draws, same result.
    trainer = train_module.Trainer(tiny_dataset, tmp_path / "t", _cfg(mirror=False),
                                   progress=False)  # fmt: skip
    x, y, m = trainer.gather(np.arange(8))
    got, _, _ = trainer.augment(x, y, m, torch.Generator().manual_seed(3))
    want = real(x, torch.Generator().manual_seed(3), Augmentation())
    assert torch.equal(got, want) and not torch.equal(got, x)


def test_train_cli_defaults_are_the_shipped_recipe(
    tiny_dataset: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """`plenodepth train DATASET --out RUN` with no options trains the shipped recipe: the CLI's
    config is TrainConfig(), its help states it, and the card records the shipped card's."""
    import argparse
    import json

    from plenodepth import cli
    from plenodepth.commands import train as command
    from plenodepth.sparse.card import ModelCard
    from plenodepth.sparse.inference import shipped_model_path

    parser = argparse.ArgumentParser()
    command.add_arguments(parser)
    args = parser.parse_args([str(tiny_dataset), "--out", "x"])
    assert command.config_from_args(args, {"rings": 1}) == TrainConfig()
    d = TrainConfig()
    recipe = (f"--epochs {d.epochs} --batch-size {d.batch_size} --lr {d.lr} --lr-schedule "
              f"{d.lr_schedule} --loss {d.loss} --preset cpu --depth-space {d.model.depth_space} "
              f"--input-norm {d.model.input_norm} --seed {d.seed}")  # fmt: skip
    assert command.RECIPE.startswith(recipe) and d.augment and d.mirror
    assert ModelConfig.preset("cpu", input_norm="stack") == d.model

    monkeypatch.setattr(cli, "COMMANDS", (("train", "plenodepth.commands.train"),))
    run = tmp_path / "run"
    assert cli.main(["train", str(tiny_dataset), "--out", str(run)]) == 0
    card = ModelCard.read(run)
    # The from-scratch recipe is the stage of mdn-r5-like that trained from scratch (later stages
    # and mdn-any fine-tuned it: see their cards).
    shipped = ModelCard.read(shipped_model_path("mdn-r5-like"))
    scratch = [s for s in shipped.training.get("previous_stages", []) if s.get("from_scratch")]
    got = card.training_config
    want = scratch[0]["config"] if scratch else shipped.training_config
    data_dependent = ("target_mean", "target_std")
    for key, value in want.items():
        if key == "model":
            for k, v in value.items():
                assert k in data_dependent or got["model"][k] == v, k
        elif key != "device":  # "auto" in both; the shipped one trained on the CPU
            assert got[key] == value, key
    assert got["device"] == "auto" and got["augmentation"] == json.loads(
        json.dumps(TrainConfig().to_dict()["augmentation"]))
    assert card.selected_on == "val" and card.test_metrics is not None


def test_model_card_reads_the_shipped_card_and_writes_it_back() -> None:
    import json

    from plenodepth.sparse.card import ModelCard
    from plenodepth.sparse.inference import resolve_model, shipped_model_path

    path = shipped_model_path("mdn-r5-like")
    raw = json.loads(path.with_suffix(".json").read_text())
    card = ModelCard.read(path)
    assert card.to_dict() == raw  # nothing lost, nothing added
    assert card.model == ModelConfig.from_dict(raw["model"]) and card.rings == 1
    assert card.max_uncertainty == raw["max_uncertainty"] and card.name == "mdn-r5-like"
    # Its epoch and threshold were chosen on val; test was scored once.
    assert card.selected_on == "val" and card.test_metrics is not None
    assert card.uncertainty_table == raw["val_metrics"]["uncertainty_filter"]
    # A card from before the val split (only test metrics): the test split chose both.
    legacy = {k: v for k, v in raw.items() if k not in ("val_metrics", "selected_on")}
    old = ModelCard.from_dict(legacy, "old.json")
    assert old.selected_on == "test"
    assert old.uncertainty_table == raw["test_metrics"]["uncertainty_filter"]
    assert card["training"]["config"] == card.training_config == raw["training"]["config"]
    assert dict(card) == raw and resolve_model("mdn-r5-like")[1] == card
    partial = ModelCard.coerce({"rings": 1, "texture_threshold": 0.0})
    assert partial.model is None and partial.texture_threshold == 0.0 and partial.name == ""
    with pytest.raises(ModelError, match="model card"):
        ModelCard.from_dict([1], "x.json")  # type: ignore[arg-type]


def test_a_set_with_an_empty_val_split_exports_its_last_epoch(
    tiny_dataset: Path, tmp_path: Path
) -> None:
    from plenodepth.stacks import load_dataset_info

    paths = [c["path"] for c in load_dataset_info(tiny_dataset)["captures"]]
    ds = build_dataset(paths, tmp_path / "ds", BuildConfig(rings=1, test_fraction=0.34,
                       val_fraction=0.0), progress=False)  # fmt: skip
    card = train(ds, tmp_path / "run", _cfg(epochs=2, loss="laplace-nll"), progress=False)
    assert card.selected_on == "last" and card.training["exported_epoch"] == 2
    assert card.val_metrics is None and card.max_uncertainty is None  # inference's default
    assert card.test_metrics is not None and card.test_metrics["n"] > 0


def test_shipped_any_camera_network_on_a_camera_it_never_saw() -> None:
    """mdn-any on a camera inside its envelope that no training run drew (27.7 px columns
    lattice rotated 1.2 degrees, 35 mm f/3.2, its own lens-type layout), three unseen scenes.

    Stated bound (measured in the comments): it is the default for that camera, runs without
    refusal, and over the kept lenses the relative error in virtual depth stays within 1.5x of
    the same network's on r5-like (docs/results, benchmarks/eval_cameras.py)."""
    import math

    from plenodepth.calibration import Calibration
    from plenodepth.grid import MicrolensGrid
    from plenodepth.optics import designed_camera
    from plenodepth.simulate import Scene, render_capture
    from plenodepth.sparse.inference import predict, resolve_model

    cam = designed_camera("unseen-test", (362, 362), 0.0048, 27.7, 35.0, 3.2, 1.2,
                          (2.9, 1.9, 4.6), spacing=1.03)  # fmt: skip
    cx, cy = cam.principal_point_px
    grid = MicrolensGrid.for_camera(cam, reference_px=(cx + 8.6, cy - 4.7), orientation="columns",
                                    rotation_rad=math.radians(1.2), type_map=(2, 0, 1))  # fmt: skip
    calib = Calibration(grid=grid, camera=cam)
    _, card = resolve_model(None, camera=cam, grid=grid)
    assert card.name == "mdn-any" and card.target == "apparent"
    rel, n = [], 0
    for seed in (515151, 626262, 737373):
        cap = render_capture(Scene.random(seed, cam), cam, calib, samples=8, seed=seed)
        sparse = predict(cap)
        g = sparse.gt_at(cap.depth_gt)
        k = sparse.kept & np.isfinite(g)
        v, v_gt = cam.virtual_depth(sparse.z_m[k]), cam.virtual_depth(g[k])
        rel.append(np.abs(v - v_gt) / v_gt)
        n += int(k.sum())
    error = float(np.mean(np.concatenate(rel)))
    assert n > 60, n  # measured: 106 kept lenses, 5.03 % error in virtual depth
    # 1.5x mdn-any's kept-lens error in virtual depth on r5-like held-out captures (4.44 %,
    # benchmarks/eval_cameras.py, docs/results): the bound for unseen cameras.
    assert error < 1.5 * 0.0444, error


def test_epoch_selection_reads_the_most_certain_half() -> None:
    from plenodepth.sparse.train import better_on_val, certain_fraction_mare

    gt = np.array([1.0, 1.0, 1.0, 1.0, np.nan])
    z = np.array([1.1, 1.5, 1.02, 2.0, 1.0])  # errors 10, 50, 2, 100 %; the last has no truth
    unc = np.array([0.2, 0.05, 0.01, 0.9, 0.0])
    # The two most certain valid lenses are 2 (2 %) and 1 (50 %): the lens without truth and
    # the confidently wrong one do not decide what "most certain" is.
    assert certain_fraction_mare(z, unc, gt, 0.5) == pytest.approx(0.26)
    assert better_on_val({"mare": 0.5, "certain_half_mare": 0.1},
                         {"mare": 0.2, "certain_half_mare": 0.2})  # fmt: skip
    # Against a best recorded without the key (older runs): all-lens MARE, like for like.
    assert not better_on_val({"mare": 0.5, "certain_half_mare": 0.1}, {"mare": 0.2})
