"""Training of the Microlens Depth Network: seeded, resumable, single process or DDP.

Reproducibility: the batch order of epoch ``e`` and its augmentation noise come from generators
seeded with ``(seed, e)``, and a checkpoint is written after every epoch, so ``--resume``
continues exactly where an interrupted run stopped (same weights as an uninterrupted run).

Multi-GPU: launch with ``torchrun --nproc_per_node=K -m plenodepth train ...``; every rank takes
its share of each epoch's permutation, gradients are averaged by DistributedDataParallel and
rank 0 writes logs and checkpoints.
"""

from __future__ import annotations

import csv
import json
import math
import os
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from ..calibration import Calibration
from ..device import resolve_device
from ..errors import PlenodepthError
from ..metrics import METRIC_KEYS, depth_metrics
from ..stacks.dataset import gather_batch
from .checkpoint import load_checkpoint, load_model, save_checkpoint, save_model
from .inference import predict_stacks_with_uncertainty
from .losses import UNCERTAINTY_LOSSES, LossName, laplace_nll, masked_loss
from .model import (
    MicrolensDepthNet,
    ModelConfig,
    init_output_bias,
    to_target_space,
    with_uncertainty,
)


@dataclass(frozen=True)
class TrainConfig:
    """Trainer options (the paper: Adam, lr 1e-3, batch 128, 125 epochs)."""

    epochs: int = 125
    batch_size: int = 128
    lr: float = 1e-3
    seed: int = 0
    loss: LossName = "masked-mse"
    # Space the loss is computed in: "metres" is the paper's; "model" uses the network's
    # normalised output space (log depth by default), which weighs near and far alike.
    loss_space: str = "model"
    augment: bool = True
    # Exact lattice mirror (MicrolensGrid.stack_mirror) on half of each batch: doubles the
    # geometric variety at no cost; off automatically when the training lattice is rotated.
    mirror: bool = True
    # "constant" is the paper's Adam at ``lr``; "cosine" decays it per epoch to 0 over
    # ``epochs``, which on short CPU schedules converges further (see docs/results).
    lr_schedule: str = "constant"
    # Fine-tune from this model.safetensors: its architecture and depth normalisation are kept.
    init: str | None = None
    device: str = "auto"
    max_batches_per_epoch: int | None = None
    # Ground truth the dataset must have been built with ("exact" | "stereo"); None: any.
    gt: str | None = None
    model: ModelConfig = field(default_factory=ModelConfig)


def epoch_lr(cfg: TrainConfig, epoch: int) -> float:
    """Learning rate of epoch ``epoch`` (0-based) under ``cfg.lr_schedule``."""
    if cfg.lr_schedule == "constant":
        return cfg.lr
    if cfg.lr_schedule == "cosine":
        return 0.5 * cfg.lr * (1.0 + math.cos(math.pi * epoch / max(cfg.epochs, 1)))
    raise PlenodepthError(f"unknown lr schedule {cfg.lr_schedule!r}; use constant or cosine")


def _dist_info() -> tuple[int, int, int]:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    return world, rank, local


def target_stats(centre_depth: np.ndarray, space: str) -> tuple[float, float]:
    """Mean and std of the training depths in the model's depth space (for normalisation)."""
    z = torch.as_tensor(np.asarray(centre_depth, dtype=np.float64))
    z = z[torch.isfinite(z) & (z > 0)]
    if len(z) < 2:
        raise PlenodepthError("training set has fewer than 2 valid ground-truth depths")
    u = to_target_space(z, space)  # type: ignore[arg-type]
    return float(u.mean()), float(u.std().clamp_min(1e-6))


def _batch(
    arrays: dict[str, np.ndarray], idx: np.ndarray, device: torch.device
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Stacks, targets and a mask of the pixels with usable ground truth."""
    b = gather_batch(arrays, idx, device)
    y, m = b["target"].float(), b["mask"].bool()
    m &= torch.isfinite(y) & (y > 0)
    return b["stack"], torch.where(m, y, torch.ones_like(y)), m


def _augment(x: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
    """Photometric jitter that keeps geometry (and so the neighbour order) intact."""
    n = x.shape[0]
    gain = 1 + 0.25 * (torch.rand(n, 1, 1, 1, generator=gen) * 2 - 1)
    colour = 1 + 0.08 * (torch.rand(n, 3, 1, 1, generator=gen) * 2 - 1)
    colour = colour.repeat(1, x.shape[1] // 3, 1, 1)
    noise = 0.01 * torch.rand(n, 1, 1, 1, generator=gen) * torch.randn(x.shape, generator=gen)
    return (x * (gain * colour).to(x.device) + noise.to(x.device)).clamp_(0, 1)


def _mirror(
    x: torch.Tensor,
    y: torch.Tensor,
    m: torch.Tensor,
    mirror: tuple[int, np.ndarray],
    gen: torch.Generator,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Mirror a random half of the batch: flip every crop and reorder the members."""
    axis, source = mirror
    dim = -2 if axis == 0 else -1
    sel = (torch.rand(x.shape[0], generator=gen) < 0.5).to(x.device)
    n, c, s, _ = x.shape
    xm = x.view(n, c // 3, 3, s, s)[:, torch.as_tensor(source)].flip(dim).reshape(n, c, s, s)
    pick = sel[:, None, None, None]
    flipped = (torch.where(pick, xm, x), torch.where(pick, y.flip(dim), y))
    return (*flipped, torch.where(pick, m.flip(dim), m))


def _loss(
    model: torch.nn.Module,
    net: MicrolensDepthNet,
    x: torch.Tensor,
    y: torch.Tensor,
    m: torch.Tensor,
    cfg: TrainConfig,
) -> torch.Tensor:
    out = model(x)  # normalised output, through DDP when distributed
    t = out[:, :1]
    if cfg.loss_space == "metres":
        return masked_loss(net.to_depth(t), y, m, cfg.loss)
    c = net.config
    y_t = (to_target_space(y, c.depth_space) - c.target_mean) / c.target_std
    if cfg.loss in UNCERTAINTY_LOSSES:
        return laplace_nll(t, out[:, 1:2], y_t, m)
    return masked_loss(t, y_t, m, cfg.loss)


class _NormalisedForward(torch.nn.Module):
    """Wraps the net so DDP's forward returns the normalised output the loss needs."""

    def __init__(self, net: MicrolensDepthNet) -> None:
        super().__init__()
        self.net = net

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net.forward_normalised(x)


def evaluate_arrays(
    model: MicrolensDepthNet,
    arrays: dict[str, np.ndarray],
    device: torch.device,
    batch_size: int = 1024,
) -> dict[str, float]:
    """The paper's metrics of the centre-pixel depth on a split (plus the point count) and,
    for a network with an uncertainty channel, ``uncertainty_filter``: coverage and metrics of
    the lenses kept at each threshold of :data:`UNCERTAINTY_TABLE_THRESHOLDS`."""
    pred, unc = predict_stacks_with_uncertainty(
        model, arrays["stacks"], batch_size=batch_size, device=str(device)
    )
    gt = np.asarray(arrays["centre_depth"])
    m = depth_metrics(pred, gt)
    out: dict[str, Any] = {key: m[key] for key in ("n", *METRIC_KEYS)}
    if unc is not None:
        out["uncertainty_filter"] = uncertainty_table(pred, unc, gt)
    return out


#: Relative-uncertainty thresholds the model card reports validation coverage and error at.
UNCERTAINTY_TABLE_THRESHOLDS = (0.03, 0.05, 0.075, 0.1, 0.15, 0.2, 0.3)


#: Validation delta1 the default uncertainty filter of a model card aims for.
KEPT_DELTA1_TARGET = 0.95
#: ... but the default never keeps less than this share of the validation lenses: the dense
#: stage needs points, and a weak network would otherwise keep almost nothing.
KEPT_COVERAGE_FLOOR = 0.4


def calibrated_max_uncertainty(table: list[dict[str, float]]) -> float:
    """The model card's default filter from validation rows of :func:`uncertainty_table`: the
    loosest threshold whose kept lenses reach :data:`KEPT_DELTA1_TARGET`, loosened where needed
    until at least :data:`KEPT_COVERAGE_FLOOR` of the lenses are kept (the loosest threshold
    of the table if none keeps that many)."""
    from .inference import DEFAULT_MAX_UNCERTAINTY

    if not table:
        return DEFAULT_MAX_UNCERTAINTY
    rows = sorted(table, key=lambda r: r["max_uncertainty"])
    good = [r["max_uncertainty"] for r in rows
            if r["coverage"] > 0 and np.isfinite(r["delta1"])
            and r["delta1"] >= KEPT_DELTA1_TARGET]  # fmt: skip
    enough = [r["max_uncertainty"] for r in rows if r["coverage"] >= KEPT_COVERAGE_FLOOR]
    floor = enough[0] if enough else rows[-1]["max_uncertainty"]
    return float(max(max(good, default=0.0), floor))


def uncertainty_table(
    z: np.ndarray, uncertainty: np.ndarray, gt: np.ndarray
) -> list[dict[str, float]]:
    """Coverage, MARE and delta1 of the points with ``uncertainty <= threshold``."""
    valid = np.isfinite(gt) & (gt > 0)
    rows = []
    for thr in UNCERTAINTY_TABLE_THRESHOLDS:
        keep = valid & (uncertainty <= thr)
        m = depth_metrics(z, gt, mask=keep)  # NaN metrics where nothing is kept
        rows.append({
            "max_uncertainty": thr,
            "coverage": float(keep.sum() / max(valid.sum(), 1)),
            "mare": m["mare"],
            "delta1": m["delta1"],
        })  # fmt: skip
    return rows


def train(
    dataset: str | os.PathLike[str],
    out_dir: str | os.PathLike[str],
    config: TrainConfig,
    resume: bool = False,
    command: str = "",
    progress: bool = True,
    load_arrays: Callable[[str, str], dict[str, np.ndarray]] | None = None,
) -> dict[str, Any]:
    """Train on a flower-stack dataset (``plenodepth stacks build``) and export the best model.

    Writes into ``out_dir``: ``checkpoints/last.safetensors`` (+ .json), ``metrics.csv``,
    ``model.safetensors`` + ``model.json`` (the best epoch by validation MARE). Returns the
    model card.
    """
    from ..stacks.dataset import load_split_arrays, read_dataset_info

    loader = load_arrays or load_split_arrays
    out = Path(out_dir)
    world, rank, local = _dist_info()
    distributed = world > 1
    device = torch.device(resolve_device(config.device))
    if distributed:
        import torch.distributed as dist

        backend = "nccl" if device.type == "cuda" else "gloo"
        dist.init_process_group(backend)
        if device.type == "cuda":
            device = torch.device("cuda", local)
            torch.cuda.set_device(device)
    ckpt_path = out / "checkpoints" / "last.safetensors"
    if rank == 0:
        if out.exists() and any(out.iterdir()) and not resume:
            raise PlenodepthError(f"{out} is not empty; pass --resume to continue the run in it")
        if resume and not ckpt_path.is_file():
            raise PlenodepthError(f"{ckpt_path}: no checkpoint to resume from")
        (out / "checkpoints").mkdir(parents=True, exist_ok=True)

    if config.loss in UNCERTAINTY_LOSSES and config.loss_space != "model":
        raise PlenodepthError(f"--loss {config.loss} is computed in the model's depth space only")
    info = read_dataset_info(dataset)
    train_arr = loader(str(dataset), "train")
    test_arr = loader(str(dataset), "test")
    if info.get("rings") != config.model.rings:
        raise PlenodepthError(
            f"{dataset}: dataset has rings={info.get('rings')} but the model expects "
            f"rings={config.model.rings}; rebuild with --rings {config.model.rings}"
        )
    # Sets built before --gt existed used the exact depth.
    source = str(info.get("ground_truth", "exact"))
    if config.gt is not None and config.gt != source:
        raise PlenodepthError(
            f"{dataset}: the set was built with {source} ground truth but --gt {config.gt} was "
            f"asked for; rebuild it with `plenodepth stacks build --gt {config.gt}` or pass "
            f"--gt {source}"
        )
    config = replace(config, gt=source)
    calibrations = training_calibrations(info)
    camera = training_camera(info, calibrations)  # read once: the card is rewritten each epoch
    mirror = training_mirror(calibrations, config.model.rings) if config.mirror else None
    init_state = None
    if config.init:
        init_net, _ = load_model(config.init)
        if init_net.config.rings != info.get("rings"):
            raise PlenodepthError(
                f"{config.init}: model reads rings={init_net.config.rings} but {dataset} has "
                f"rings={info.get('rings')}"
            )
        if config.loss in UNCERTAINTY_LOSSES:
            init_net = with_uncertainty(init_net)
        elif init_net.config.uncertainty:
            raise PlenodepthError(
                f"{config.init}: the model has an uncertainty channel; fine-tune it with "
                "--loss laplace-nll so that channel keeps learning"
            )
        cfg = replace(config, model=init_net.config)
        init_state = init_net.state_dict()
    else:
        mean, std = target_stats(train_arr["centre_depth"], config.model.depth_space)
        cfg = replace(config, model=replace(
            config.model, target_mean=mean, target_std=std,
            uncertainty=config.loss in UNCERTAINTY_LOSSES,
        ))  # fmt: skip
        if cfg.model.front_end == "sweep" and not cfg.model.sweep_factors:
            cfg = replace(cfg, model=_with_sweep_geometry(cfg.model, calibrations, dataset))

    torch.manual_seed(cfg.seed)
    net = MicrolensDepthNet(cfg.model)
    init_output_bias(net)
    if init_state is not None:
        net.load_state_dict(init_state)
    net.to(device)
    model: torch.nn.Module = _NormalisedForward(net)
    if distributed:
        from torch.nn.parallel import DistributedDataParallel

        # SyncBatchNorm needs CUDA; on CPU (gloo) every rank keeps its own batch statistics.
        synced = net
        if device.type == "cuda":
            synced = torch.nn.SyncBatchNorm.convert_sync_batchnorm(net)
        model = _NormalisedForward(synced)
        net = model.net  # type: ignore[assignment]
        model = DistributedDataParallel(
            model.to(device), device_ids=[local] if device.type == "cuda" else None
        )
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)

    history: list[dict[str, Any]] = []
    start_epoch, best = 0, {"mare": math.inf, "epoch": -1}
    if resume:
        state = load_checkpoint(ckpt_path, net, opt)
        start_epoch, best, history = state["epoch"] + 1, state["best"], state["history"]

    n_train = len(train_arr["stacks"])
    per_rank = cfg.batch_size
    n_batches = n_train // (per_rank * world) or 1
    if cfg.max_batches_per_epoch:
        n_batches = min(n_batches, cfg.max_batches_per_epoch)
    for epoch in range(start_epoch, cfg.epochs):
        for group in opt.param_groups:  # a function of the epoch alone, so resume is exact
            group["lr"] = epoch_lr(cfg, epoch)
        net.train()
        rng = np.random.default_rng([cfg.seed, epoch])
        perm = rng.permutation(n_train)
        gen = torch.Generator().manual_seed(int(rng.integers(2**62)))
        t0, seen, running = time.perf_counter(), 0, 0.0
        bar = tqdm(
            range(n_batches), desc=f"epoch {epoch + 1}/{cfg.epochs}", unit="batch",
            disable=not progress or rank != 0, leave=False, file=sys.stderr,
        )  # fmt: skip
        for b in bar:
            lo = (b * world + rank) * per_rank
            idx = perm[lo : lo + per_rank]
            if len(idx) == 0:
                idx = perm[:per_rank]
            x, y, m = _batch(train_arr, idx, device)
            if cfg.augment:
                x = _augment(x, gen)
            if mirror is not None:
                x, y, m = _mirror(x, y, m, mirror, gen)
            loss = _loss(model, net, x, y, m, cfg)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            seen += len(idx) * world
            running += loss.item()
            bar.set_postfix(loss=f"{running / (b + 1):.4f}",
                            stacks_s=f"{seen / (time.perf_counter() - t0):.0f}")  # fmt: skip
        train_time = time.perf_counter() - t0
        if rank != 0:
            continue
        val = evaluate_arrays(net, test_arr, device)
        row = {
            "epoch": epoch + 1, "train_loss": running / n_batches, "val_mare": val["mare"],
            "val_rmse_cm": val["rmse_cm"], "val_delta1": val["delta1"],
            "stacks_per_s": seen / train_time, "epoch_s": train_time,
        }  # fmt: skip
        history.append(row)
        if val["mare"] < best["mare"]:
            best = {"mare": val["mare"], "epoch": epoch + 1, **val}
            card = _card(cfg, info, camera, dataset, command, best)
            if "uncertainty_filter" in val:
                card["max_uncertainty"] = calibrated_max_uncertainty(val["uncertainty_filter"])
            save_model(net, out / "model.safetensors", card)
        _write_metrics(out, history)
        save_checkpoint(ckpt_path, net, opt, {"epoch": epoch, "best": best, "history": history,
                                               "config": _config_dict(cfg)})  # fmt: skip
        if progress:
            print(
                f"epoch {epoch + 1}/{cfg.epochs}: loss {row['train_loss']:.4f}  "
                f"val MARE {100 * val['mare']:.2f} %  RMSE {val['rmse_cm']:.2f} cm  "
                f"delta1 {100 * val['delta1']:.1f} %  ({row['stacks_per_s']:.0f} stacks/s)",
                file=sys.stderr,
            )
    if distributed:
        import torch.distributed as dist

        dist.destroy_process_group()
    if rank != 0:
        return {}
    card = json.loads((out / "model.json").read_text()) if (out / "model.json").exists() else {}
    return card


def _config_dict(cfg: TrainConfig) -> dict[str, Any]:
    d = asdict(cfg)
    d["model"] = cfg.model.to_dict()
    return d


def training_calibrations(info: dict[str, Any]) -> list[tuple[str, Calibration | None]]:
    """``(path, calibration or None)`` of every training capture, each file read once."""
    from ..calibration import load_calibration
    from ..errors import CalibrationError

    out: list[tuple[str, Calibration | None]] = []
    for cap in info.get("captures", []):
        path = str(cap.get("path", "?"))
        try:
            out.append((path, load_calibration(Path(cap["path"]) / "calibration.json")))
        except (CalibrationError, KeyError):
            out.append((path, None))
    return out


def _with_sweep_geometry(
    model: ModelConfig, calibrations: list[tuple[str, Calibration | None]], dataset: Any
) -> ModelConfig:
    """Fill a sweep front end's member offsets and hypotheses from the training lattice."""
    from .sweep_features import member_offsets_match, sweep_geometry

    geometry = None
    for path, calib in calibrations:
        if calib is None or calib.camera is None:
            continue
        if geometry is None:
            geometry = sweep_geometry(calib.grid, calib.camera, model.rings, model.sweep_hypotheses)
        elif not member_offsets_match(calib.grid, model.rings, geometry[0]):
            raise PlenodepthError(
                f"{path}: its microlens lattice differs from the other training captures'; "
                "a sweep front end needs one lattice (train separate models)"
            )
    if geometry is None:
        raise PlenodepthError(
            f"{dataset}: no training capture with a calibration.json holding the camera optics; "
            "the sweep front end needs them"
        )
    return replace(model, sweep_offsets_px=geometry[0], sweep_factors=geometry[1])


def training_mirror(
    calibrations: list[tuple[str, Calibration | None]], rings: int
) -> tuple[int, np.ndarray] | None:
    """The stack mirror shared by every training capture's lattice, or None if any lacks one."""
    found: set[tuple[int, tuple[int, ...]]] = set()
    for _, calib in calibrations:
        if calib is None:
            return None  # lattice unknown: never guess a mirror
        mirror = calib.grid.stack_mirror(rings)
        if mirror is None:
            return None
        found.add((mirror[0], tuple(int(i) for i in mirror[1])))
    if len(found) != 1:
        return None
    axis, source = found.pop()
    return axis, np.asarray(source, dtype=np.intp)


def training_camera(
    info: dict[str, Any], calibrations: list[tuple[str, Calibration | None]]
) -> dict[str, Any] | None:
    """Optics of the training captures (from the first capture's calibration, else the preset)."""
    from ..optics import Camera

    for _, calib in calibrations:
        if calib is not None and calib.camera is not None:
            return calib.camera.to_dict()
    name = info.get("camera")
    if isinstance(name, str) and name in Camera.preset_names():
        return Camera.preset(name).to_dict()
    return None


def _card(
    cfg: TrainConfig,
    info: dict[str, Any],
    camera: dict[str, Any] | None,
    dataset: Any,
    command: str,
    best: dict[str, Any],
) -> dict[str, Any]:
    return {
        "camera": camera,
        "rings": cfg.model.rings,
        "size": cfg.model.size,
        "normalisation": {
            "input": "uint8 RGB / 255, white-image devignetted as in plenodepth.stacks",
            "depth_space": cfg.model.depth_space,
            "target_mean": cfg.model.target_mean,
            "target_std": cfg.model.target_std,
        },
        "training": {
            "dataset": str(dataset),
            "ground_truth": cfg.gt,
            "dataset_info": {k: info[k] for k in info if k not in ("captures",)},
            "command": command,
            "config": _config_dict(cfg),
            "device": resolve_device(cfg.device),
            "torch": torch.__version__,
        },
        "test_metrics": best,
    }


def _write_metrics(out: Path, history: list[dict[str, Any]]) -> None:
    tmp = out / ".metrics.csv.tmp"
    with tmp.open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(history[0]))
        writer.writeheader()
        writer.writerows(history)
    os.replace(tmp, out / "metrics.csv")
    try:  # TensorBoard is optional: log when it is installed
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        return
    with SummaryWriter(str(out / "tensorboard"), purge_step=history[-1]["epoch"]) as tb:
        for k, v in history[-1].items():
            if k != "epoch":
                tb.add_scalar(k, v, history[-1]["epoch"])

