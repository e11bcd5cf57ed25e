"""Training of the Microlens Depth Network: seeded, resumable, single process or DDP.

:func:`train` runs a :class:`Trainer`, whose steps read top to bottom::

    Trainer(...)        load the train / val / test splits, resolve the config (ground truth,
                        depth normalisation, --init), build the network and Adam, restore a
                        checkpoint with resume
    .train()            for each epoch: run_epoch -> validate -> log -> save_best ->
                        save_checkpoint; then test, once
    .run_epoch(e)       the epoch's batches in the order seeded by (seed, e): process_batch
    .process_batch()    gather -> augment (photometric + lattice mirror) -> compute_losses ->
                        Adam step
    .validate()         metrics of the centre-pixel depth on val (picks the best epoch and the
                        card's default max_uncertainty)
    .test()             the exported (best) model on test, scored once, into the model card

Splits: the best epoch and the calibrated uncertainty threshold come from ``val``; ``test`` is
only scored at the end. The best epoch has the lowest val MARE over the most certain half of the
lenses for a network with an uncertainty channel (the lenses a user keeps; a fixed share, so an
epoch cannot win by keeping fewer), else over all lenses (:func:`better_on_val`).
Sets built before the val split existed get one carved out of train by
capture (:func:`plenodepth.stacks.dataset.carve_val`, noted in the card), never out of test. A
set with an empty val split (``stacks build --val-fraction 0``) exports its last epoch.

Reproducibility: the batch order of epoch ``e`` and its augmentation draws come from generators
seeded with ``(seed, e)``, and a checkpoint is written after every epoch, so ``--resume``
continues exactly where an interrupted run stopped (same weights as an uninterrupted run).

Multi-GPU: launch with ``torchrun --nproc_per_node=K -m plenodepth train ...``; every rank takes
its share of each epoch's permutation, gradients are averaged by DistributedDataParallel and
rank 0 validates, tests and writes logs, checkpoints and the model.
"""

from __future__ import annotations

import csv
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
from ..envelope import CameraEnvelope, envelope_of
from ..errors import PlenodepthError
from ..io import atomic_write_json
from ..metrics import METRIC_KEYS, depth_metrics
from ..stacks.dataset import VAL_FRACTION, Augmentation, augment_stacks, carve_val, gather_batch
from .card import MAX_UNCERTAINTY_RULE, ModelCard
from .checkpoint import load_checkpoint, load_model, save_checkpoint, save_model
from .inference import predict_stacks_with_uncertainty
from .losses import UNCERTAINTY_LOSSES, LossName, laplace_nll, masked_loss
from .mirror import mirror_stacks
from .model import (
    MicrolensDepthNet,
    ModelConfig,
    init_output_bias,
    retarget,
    to_target_space,
    with_uncertainty,
)
from .target import capture_optics, metres_to_target

#: Split loader: ``(dataset folder, split name) -> arrays`` (see ``load_split_arrays``).
SplitLoader = Callable[[str, str], dict[str, np.ndarray]]


def shipped_model_config() -> ModelConfig:
    """The architecture of the shipped ``mdn-r5-like`` model: the ``cpu`` preset with
    per-stack input standardisation (normalisation and the uncertainty channel are set by the
    trainer from the data and the loss)."""
    return ModelConfig.preset("cpu", input_norm="stack")


@dataclass(frozen=True)
class TrainConfig:
    """Trainer options. The defaults are the recipe of the shipped ``mdn-r5-like`` model (see
    its card's ``training.config``): 20 epochs, Adam at lr 1e-3 with a cosine decay, batch 128,
    the Laplace NLL in normalised log depth, per-stack input norm, photometric and
    lattice-mirror augmentation. ``plenodepth train`` takes its defaults from here. The paper's
    recipe is ``epochs=125, loss="masked-mse", lr_schedule="constant"`` and
    ``model.input_norm="none"``."""

    epochs: int = 20
    batch_size: int = 128
    lr: float = 1e-3
    seed: int = 0
    loss: LossName = "laplace-nll"
    # Space the loss is computed in: "metres" is the paper's; "model" uses the network's
    # normalised output space (log depth by default), which weighs near and far alike.
    loss_space: str = "model"
    # Photometric augmentation (plenodepth.stacks.dataset.augment_stacks) with these settings.
    augment: bool = True
    augmentation: Augmentation = Augmentation()
    # Exact lattice mirror (MicrolensGrid.stack_mirror) on half of each batch: doubles the
    # geometric variety at no cost; off automatically when the training lattice is rotated.
    mirror: bool = True
    # "constant" is the paper's Adam at ``lr``; "cosine" decays it per epoch to 0 over
    # ``epochs``, which on short CPU schedules converges further (see docs/results).
    lr_schedule: str = "cosine"
    # Fine-tune from this model.safetensors: its architecture and depth normalisation are kept.
    init: str | None = None
    device: str = "auto"
    max_batches_per_epoch: int | None = None
    # Ground truth the dataset must have been built with ("exact" | "stereo"); None: any.
    gt: str | None = None
    # What the network predicts (plenodepth.sparse.target): "metric" or "apparent"; None: the
    # model's (model.target, or the --init model's). Fine-tuning a metric --init with
    # target="apparent" re-maps its last layer (plenodepth.sparse.model.retarget).
    target: str | None = None
    model: ModelConfig = field(default_factory=shipped_model_config)

    def __post_init__(self) -> None:
        if self.lr_schedule not in ("constant", "cosine"):
            raise PlenodepthError(
                f"unknown lr schedule {self.lr_schedule!r}; use constant or cosine"
            )
        if self.target not in (None, "metric", "apparent"):
            raise PlenodepthError(f"--target must be metric or apparent, got {self.target!r}")
        if self.loss_space not in ("model", "metres"):
            raise PlenodepthError(f"loss space must be model or metres, got {self.loss_space!r}")
        if self.loss in UNCERTAINTY_LOSSES and self.loss_space != "model":
            raise PlenodepthError(
                f"--loss {self.loss} is computed in the model's depth space only"
            )

    def to_dict(self) -> dict[str, Any]:
        """JSON form, as recorded in checkpoints and model cards."""
        d = asdict(self)
        d["model"] = self.model.to_dict()
        return d


def epoch_lr(cfg: TrainConfig, epoch: int) -> float:
    """Learning rate of epoch ``epoch`` (0-based) under ``cfg.lr_schedule``."""
    if cfg.lr_schedule == "constant":
        return cfg.lr
    if cfg.lr_schedule == "cosine":
        return 0.5 * cfg.lr * (1.0 + math.cos(math.pi * epoch / max(cfg.epochs, 1)))
    raise PlenodepthError(f"unknown lr schedule {cfg.lr_schedule!r}; use constant or cosine")


def target_stats(centre_depth: np.ndarray, space: str) -> tuple[float, float]:
    """Mean and std of the training depths in the model's depth space (for normalisation)."""
    z = torch.as_tensor(np.asarray(centre_depth, dtype=np.float64))
    z = z[torch.isfinite(z) & (z > 0)]
    if len(z) < 2:
        raise PlenodepthError("training set has fewer than 2 valid ground-truth depths")
    u = to_target_space(z, space)  # type: ignore[arg-type]
    return float(u.mean()), float(u.std().clamp_min(1e-6))


# ---------------------------------------------------------------------------- the splits
class _Rows:
    """Rows ``rows`` (sorted) of an array, indexed lazily like the array itself (a carved split
    of a memory-mapped set is read only where a batch or evaluation touches it)."""

    def __init__(self, base: np.ndarray, rows: np.ndarray) -> None:
        self.base, self.rows = base, rows
        self.shape = (len(rows), *base.shape[1:])
        self.dtype = base.dtype

    def __len__(self) -> int:
        return len(self.rows)

    def __getitem__(self, key: Any) -> np.ndarray:
        return self.base[self.rows[key]]

    def __array__(self, dtype: Any = None, copy: Any = None) -> np.ndarray:
        out = self.base[self.rows]
        return out if dtype is None else out.astype(dtype)


@dataclass(frozen=True)
class Split:
    """One split's arrays (memory maps or row views of them), its capture ids and source."""

    name: str
    arrays: dict[str, Any]
    captures: tuple[int, ...] = ()
    source: str = "dataset"

    def __len__(self) -> int:
        return len(self.arrays["stacks"]) if "stacks" in self.arrays else 0

    def summary(self) -> dict[str, Any]:
        return {"count": len(self), "captures": list(self.captures), "source": self.source}


@dataclass(frozen=True)
class TrainingData:
    """The dataset's description and its three splits; ``note`` says how val was made when the
    set did not store one."""

    info: dict[str, Any]
    train: Split
    val: Split
    test: Split
    note: str | None = None


def load_training_data(
    dataset: str | os.PathLike[str], loader: SplitLoader | None = None
) -> TrainingData:
    """The train / val / test splits of a stack set. A custom ``loader`` is asked for all three
    by name; the default reads the set's own splits, and for a set without a val split (built
    before it existed) carves one out of train by capture (:func:`carve_val`, the build's
    default fraction and split seed) - never out of test."""
    from ..stacks.dataset import load_split_arrays, read_dataset_info

    info = read_dataset_info(dataset)
    path = str(dataset)
    splits = info.get("splits", {})

    def ids(split: str) -> tuple[int, ...]:
        return tuple(int(i) for i in splits.get(split, {}).get("captures", ()))

    if loader is not None:  # its splits need not be the set's: name the captures they hold
        parts = {s: loader(path, s) for s in ("train", "val", "test")}
        train, val, test = (Split(s, a, _capture_ids(a), "loader") for s, a in parts.items())
        return TrainingData(info, train, val, test)
    test = Split("test", load_split_arrays(path, "test"), ids("test"))
    if "val" in splits:
        train = Split("train", load_split_arrays(path, "train"), ids("train"))
        return TrainingData(info, train, Split("val", load_split_arrays(path, "val"), ids("val")),
                            test)  # fmt: skip
    full = load_split_arrays(path, "train")
    seed = int(info.get("split", {}).get("seed", 0))
    keep, val_ids = carve_val(ids("train"), len(info.get("captures", [])), VAL_FRACTION, seed)

    def rows(capture_ids: np.ndarray) -> np.ndarray:
        spans = [np.arange(int(c["offset"]), int(c["offset"]) + int(c["count"]))
                 for c in (info["captures"][int(i)] for i in capture_ids)]  # fmt: skip
        return np.sort(np.concatenate(spans)) if spans else np.zeros(0, dtype=np.intp)

    def view(name: str, capture_ids: np.ndarray) -> Split:
        r = rows(capture_ids)
        return Split(name, {k: _Rows(v, r) for k, v in full.items()},
                     tuple(int(i) for i in capture_ids), "carved from train")  # fmt: skip

    note = (
        f"{dataset}: no val split in dataset.json (built before plenodepth had one); val = "
        f"{len(val_ids)} of the {len(ids('train'))} train captures, carved by capture "
        f"(plenodepth.stacks.dataset.carve_val, fraction {VAL_FRACTION} of all captures, split "
        f"seed {seed}); rebuild with `plenodepth stacks build` to store one"
    )
    return TrainingData(info, view("train", keep), view("val", val_ids), test, note)


def _capture_ids(arrays: dict[str, Any]) -> tuple[int, ...]:
    if "capture_id" not in arrays or len(arrays["capture_id"]) == 0:
        return ()
    return tuple(int(i) for i in np.unique(np.asarray(arrays["capture_id"])))


# ---------------------------------------------------------------------------- evaluation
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
        out["certain_half_mare"] = certain_fraction_mare(pred, unc, gt, SELECTION_COVERAGE)
    return out


#: Share of the lenses (the most certain) whose MARE selects the exported epoch of a network
#: with an uncertainty channel: what a user keeps is its certain lenses, and a fixed share
#: keeps an epoch from winning by keeping fewer.
SELECTION_COVERAGE = 0.5


def certain_fraction_mare(
    z: np.ndarray, uncertainty: np.ndarray, gt: np.ndarray, fraction: float
) -> float:
    """MARE of the ``fraction`` of valid lenses with the lowest predicted uncertainty."""
    valid = np.flatnonzero(np.isfinite(gt) & (gt > 0) & np.isfinite(z))
    if len(valid) == 0:
        return math.nan
    n = max(1, int(round(fraction * len(valid))))
    keep = valid[np.argsort(uncertainty[valid], kind="stable")[:n]]
    return float(np.mean(np.abs(z[keep] - gt[keep]) / gt[keep]))


def better_on_val(val: dict[str, Any], best: dict[str, Any]) -> bool:
    """Whether ``val`` beats ``best``: on the MARE of the most certain half of the lenses
    (:data:`SELECTION_COVERAGE`) when both have it (networks with an uncertainty channel),
    else on the MARE of all lenses (also against a best recorded before the former existed)."""
    key = "certain_half_mare"
    if val.get(key) is None or best.get(key) is None:
        key = "mare"
    return bool(val[key] < best[key])


def evaluate_split(
    model: MicrolensDepthNet, split: Split, device: torch.device
) -> dict[str, Any] | None:
    """:func:`evaluate_arrays` on ``split``; None for an empty split."""
    if len(split) == 0:
        return None
    return evaluate_arrays(model, split.arrays, device)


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


# ---------------------------------------------------------------------------- the trainer
@dataclass(frozen=True)
class _Dist:
    """torchrun's process layout (1 process when not launched by torchrun)."""

    world: int = 1
    rank: int = 0
    local: int = 0

    @classmethod
    def from_env(cls) -> _Dist:
        return cls(int(os.environ.get("WORLD_SIZE", "1")), int(os.environ.get("RANK", "0")),
                   int(os.environ.get("LOCAL_RANK", "0")))  # fmt: skip

    @property
    def distributed(self) -> bool:
        return self.world > 1

    @property
    def main(self) -> bool:
        return self.rank == 0


@dataclass
class TrainState:
    """What a checkpoint restores besides the weights and Adam: the epochs done, the best epoch
    so far (its val metrics) and the per-epoch log."""

    epoch: int = 0  # epochs finished
    best: dict[str, Any] = field(default_factory=lambda: {"mare": math.inf, "epoch": -1})
    history: list[dict[str, Any]] = field(default_factory=list)

    def to_checkpoint(self, cfg: TrainConfig) -> dict[str, Any]:
        # "epoch" is the 0-based index of the last finished epoch (the format of 0.1.0).
        return {"epoch": self.epoch - 1, "best": self.best, "history": self.history,
                "config": cfg.to_dict()}  # fmt: skip

    @classmethod
    def from_checkpoint(cls, state: dict[str, Any]) -> TrainState:
        return cls(int(state["epoch"]) + 1, dict(state["best"]), list(state["history"]))


class _NormalisedForward(torch.nn.Module):
    """Wraps the net so DDP's forward returns the normalised output the loss needs."""

    def __init__(self, net: MicrolensDepthNet) -> None:
        super().__init__()
        self.net = net

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net.forward_normalised(x)


class Trainer:
    """One training run (see the module docs for the order of the steps)."""

    def __init__(
        self,
        dataset: str | os.PathLike[str],
        out_dir: str | os.PathLike[str],
        config: TrainConfig,
        resume: bool = False,
        command: str = "",
        progress: bool = True,
        load_arrays: SplitLoader | None = None,
    ) -> None:
        self.dataset, self.out = dataset, Path(out_dir)
        self.command, self.progress, self.resume = command, progress, resume
        self.dist = _Dist.from_env()
        self.device = self._init_device(config.device)
        self.ckpt_path = self.out / "checkpoints" / "last.safetensors"
        self._prepare_run_folder()
        self.data = load_training_data(dataset, load_arrays)
        if self.data.note and self.dist.main:
            print(f"note: {self.data.note}", file=sys.stderr)
        self.calibrations = training_calibrations(self.data.info)
        self.camera = training_camera(self.data.info, self.calibrations)
        #: [D, B, F] mm of each capture (by capture id): apparent-depth targets need them.
        self.optics = capture_optics(self.calibrations)
        self.config, init_state = self._resolve_config(config)
        cfg = self.config
        self.mirror = training_mirror(self.calibrations, cfg.model.rings) if cfg.mirror else None
        self.net, self.model = self._build_model(init_state)
        self.opt = torch.optim.Adam(self.model.parameters(), lr=cfg.lr)
        self.state = TrainState()
        if resume:
            self.state = TrainState.from_checkpoint(
                load_checkpoint(self.ckpt_path, self.net, self.opt)
            )

    # ------------------------------------------------------------------ set-up
    def _init_device(self, name: str) -> torch.device:
        device = torch.device(resolve_device(name))
        if self.dist.distributed:
            import torch.distributed as dist

            dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
            if device.type == "cuda":
                device = torch.device("cuda", self.dist.local)
                torch.cuda.set_device(device)
        return device

    def _prepare_run_folder(self) -> None:
        if not self.dist.main:
            return
        out = self.out
        if out.exists() and any(out.iterdir()) and not self.resume:
            raise PlenodepthError(f"{out} is not empty; pass --resume to continue the run in it")
        if self.resume and not self.ckpt_path.is_file():
            raise PlenodepthError(f"{self.ckpt_path}: no checkpoint to resume from")
        (out / "checkpoints").mkdir(parents=True, exist_ok=True)

    def _resolve_config(
        self, config: TrainConfig
    ) -> tuple[TrainConfig, dict[str, torch.Tensor] | None]:
        """The run's config: checked against the set, with its ground truth, the depth
        normalisation of the train split (or the --init model's) and the sweep geometry."""
        info, dataset = self.data.info, self.dataset
        if info.get("rings") != config.model.rings:
            raise PlenodepthError(
                f"{dataset}: dataset has rings={info.get('rings')} but the model expects "
                f"rings={config.model.rings}; rebuild with --rings {config.model.rings}"
            )
        source = str(info.get("ground_truth", "exact"))  # sets from before --gt: exact
        if config.gt is not None and config.gt != source:
            raise PlenodepthError(
                f"{dataset}: the set was built with {source} ground truth but --gt {config.gt} "
                f"was asked for; rebuild it with `plenodepth stacks build --gt {config.gt}` or "
                f"pass --gt {source}"
            )
        config = replace(config, gt=source)
        uncertainty = config.loss in UNCERTAINTY_LOSSES
        if config.init:
            init_net, init_card = load_model(config.init)
            if init_net.config.rings != info.get("rings"):
                raise PlenodepthError(
                    f"{config.init}: model reads rings={init_net.config.rings} but {dataset} "
                    f"has rings={info.get('rings')}"
                )
            if uncertainty:
                init_net = with_uncertainty(init_net)
            elif init_net.config.uncertainty:
                raise PlenodepthError(
                    f"{config.init}: the model has an uncertainty channel; fine-tune it with "
                    "--loss laplace-nll so that channel keeps learning"
                )
            target = config.target or init_net.config.target
            if target != init_net.config.target:
                init_net = self._retargeted(init_net, init_card, target)
            return replace(config, model=init_net.config), init_net.state_dict()
        if config.target is not None:
            config = replace(config, model=replace(config.model, target=config.target))  # type: ignore[arg-type]
        mean, std = target_stats(
            self.split_targets(self.data.train, config.model.target), config.model.depth_space
        )
        model = replace(config.model, target_mean=mean, target_std=std, uncertainty=uncertainty)
        if model.front_end == "sweep" and not model.sweep_factors:
            model = _with_sweep_geometry(model, self.calibrations, dataset)
        return replace(config, model=model), None

    def _build_model(
        self, init_state: dict[str, torch.Tensor] | None
    ) -> tuple[MicrolensDepthNet, torch.nn.Module]:
        """The net (what is saved) and the module the loss calls (DDP-wrapped when
        distributed)."""
        torch.manual_seed(self.config.seed)
        net = MicrolensDepthNet(self.config.model)
        init_output_bias(net)
        if init_state is not None:
            net.load_state_dict(init_state)
        net.to(self.device)
        if not self.dist.distributed:
            return net, _NormalisedForward(net)
        from torch.nn.parallel import DistributedDataParallel

        # SyncBatchNorm needs CUDA; on CPU (gloo) every rank keeps its own batch statistics.
        synced = net
        if self.device.type == "cuda":
            synced = torch.nn.SyncBatchNorm.convert_sync_batchnorm(net)
        wrapped = _NormalisedForward(synced).to(self.device)
        ids = [self.dist.local] if self.device.type == "cuda" else None
        return wrapped.net, DistributedDataParallel(wrapped, device_ids=ids)  # type: ignore[return-value]

    def split_targets(self, split: Split, target: str) -> np.ndarray:
        """Centre-lens ground truth of ``split`` as ``target`` (metres, or apparent virtual
        depth through each stack's own capture optics)."""
        z = np.asarray(split.arrays["centre_depth"], dtype=np.float64)
        if target == "metric":
            return z
        self._require_optics(split)
        ids = np.asarray(split.arrays["capture_id"], dtype=np.intp)
        return np.asarray(metres_to_target(z, self.optics[ids], target))

    def _require_optics(self, split: Split) -> None:
        ids = np.unique(np.asarray(split.arrays["capture_id"], dtype=np.intp))
        missing = [int(i) for i in ids if not np.isfinite(self.optics[i]).all()]
        if missing:
            path = self.calibrations[missing[0]][0]
            raise PlenodepthError(
                f"{path}: no calibration.json with a camera block; an apparent-virtual-depth "
                f"network needs every training capture's optics ({len(missing)} captures lack "
                "them); add them, or train a metric network with --target metric"
            )

    def _retargeted(self, net: MicrolensDepthNet, card: ModelCard,
                    target: str) -> MicrolensDepthNet:  # fmt: skip
        """``net`` (from --init) turned to predict ``target``: normalisation from the train
        split, and the last layer re-mapped by the affine map that best expresses the new
        normalised target through the old one (:func:`plenodepth.sparse.model.retarget`).

        A metric network trained on one camera reads a stack's disparity as that camera's
        depth, so its output is ``z_init(q)`` whatever the capture's camera, and ``q`` follows
        from it through the init camera's optics alone: the map is fitted on the network's own
        outputs on train stacks and their ``q`` through the init card's camera. (Other cases,
        or a card without a camera: on the train split's ground truth in both quantities.)"""
        c = net.config
        init_camera = card.camera
        truth = self.split_targets(self.data.train, target)
        if c.target == "metric" and target == "apparent" and isinstance(init_camera, dict):
            from ..optics import Camera

            # Fitted where the network answers: its own depths on (a sample of) the train
            # stacks, which lie in its training camera's range, not the data's.
            rows = np.random.default_rng(0).permutation(len(self.data.train))[:4096]
            stacks = np.asarray(self.data.train.arrays["stacks"][np.sort(rows)])
            z, _ = predict_stacks_with_uncertainty(net, stacks, device=str(self.device))
            z = np.asarray(z, dtype=np.float64)
            pairs = (z, Camera.from_dict(init_camera).apparent_virtual_depth(z))
        else:
            pairs = (self.split_targets(self.data.train, c.target), truth)
        old, new = (to_target_space(torch.as_tensor(np.asarray(a, dtype=np.float64)),
                                    c.depth_space).numpy() for a in pairs)  # fmt: skip
        ok = np.isfinite(old) & np.isfinite(new)
        if ok.sum() < 2:
            raise PlenodepthError(f"{self.dataset}: fewer than 2 valid ground-truth depths")
        # Normalisation of the new target from the data's own values (per-capture optics).
        mean, std = target_stats(truth, c.depth_space)
        t_old = (old[ok] - c.target_mean) / c.target_std
        t_new = (new[ok] - mean) / std
        slope, offset = np.polyfit(t_old, t_new, 1)
        return retarget(net, target, mean, std, float(slope), float(offset))

    # ------------------------------------------------------------------ the loop
    def train(self) -> ModelCard | None:
        """All remaining epochs, then the test split once; the model card (None off rank 0)."""
        for epoch in range(self.state.epoch, self.config.epochs):
            stats = self.run_epoch(epoch)
            if not self.dist.main:
                continue
            val = self.validate()
            self.log(epoch, stats, val)
            self.save_best(epoch, val)
            self.save_checkpoint(epoch)
        if self.dist.distributed:
            import torch.distributed as dist

            dist.destroy_process_group()
        if not self.dist.main:
            return None
        return self.test()

    def n_batches(self) -> int:
        n = len(self.data.train) // (self.config.batch_size * self.dist.world) or 1
        if self.config.max_batches_per_epoch:
            n = min(n, self.config.max_batches_per_epoch)
        return n

    def run_epoch(self, epoch: int) -> dict[str, float]:
        """One epoch of Adam steps; mean loss, stacks/s and seconds."""
        cfg, world, rank = self.config, self.dist.world, self.dist.rank
        for group in self.opt.param_groups:  # a function of the epoch alone: resume is exact
            group["lr"] = epoch_lr(cfg, epoch)
        self.net.train()
        rng = np.random.default_rng([cfg.seed, epoch])
        perm = rng.permutation(len(self.data.train))
        gen = torch.Generator().manual_seed(int(rng.integers(2**62)))
        n_batches, per_rank = self.n_batches(), cfg.batch_size
        t0, seen, running = time.perf_counter(), 0, 0.0
        bar = tqdm(
            range(n_batches), desc=f"epoch {epoch + 1}/{cfg.epochs}", unit="batch",
            disable=not self.progress or not self.dist.main, leave=False, file=sys.stderr,
        )  # fmt: skip
        for b in bar:
            lo = (b * world + rank) * per_rank
            idx = perm[lo : lo + per_rank]
            if len(idx) == 0:
                idx = perm[:per_rank]
            running += self.process_batch(idx, gen)
            seen += len(idx) * world
            bar.set_postfix(loss=f"{running / (b + 1):.4f}",
                            stacks_s=f"{seen / (time.perf_counter() - t0):.0f}")  # fmt: skip
        seconds = time.perf_counter() - t0
        return {"loss": running / n_batches, "stacks_per_s": seen / seconds, "seconds": seconds}

    def process_batch(self, idx: np.ndarray, gen: torch.Generator) -> float:
        """One Adam step on the train stacks ``idx``; the loss."""
        x, y, m = self.gather(idx)
        x, y, m = self.augment(x, y, m, gen)
        loss = self.compute_losses(x, y, m)["loss"]
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()
        return float(loss.item())

    def gather(self, idx: np.ndarray) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Stacks, targets and a mask of the pixels with usable ground truth."""
        b = gather_batch(self.data.train.arrays, idx, self.device)
        y, m = b["target"].float(), b["mask"].bool()
        target = self.net.config.target
        if target != "metric":
            ids = np.asarray(self.data.train.arrays["capture_id"][idx], dtype=np.intp)
            optics = torch.as_tensor(self.optics[ids], dtype=torch.float64, device=y.device)
            y = metres_to_target(y.double(), optics, target).float()
        m &= torch.isfinite(y) & (y > 0)
        return b["stack"], torch.where(m, y, torch.ones_like(y)), m

    def augment(
        self, x: torch.Tensor, y: torch.Tensor, m: torch.Tensor, gen: torch.Generator
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Photometric jitter (:func:`plenodepth.stacks.dataset.augment_stacks`), then the
        lattice mirror on a random half of the batch."""
        if self.config.augment:
            x = augment_stacks(x, gen, self.config.augmentation)
        if self.mirror is not None:
            x, y, m = _mirror(x, y, m, self.mirror, gen)
        return x, y, m

    def compute_losses(
        self, x: torch.Tensor, y: torch.Tensor, m: torch.Tensor
    ) -> dict[str, torch.Tensor]:
        """``{"loss": ...}`` of the batch under ``config.loss`` in ``config.loss_space``."""
        cfg, net = self.config, self.net
        out = self.model(x)  # normalised output, through DDP when distributed
        t = out[:, :1]
        if cfg.loss_space == "metres":
            return {"loss": masked_loss(net.to_depth(t), y, m, cfg.loss)}
        c = net.config
        y_t = (to_target_space(y, c.depth_space) - c.target_mean) / c.target_std
        if cfg.loss in UNCERTAINTY_LOSSES:
            return {"loss": laplace_nll(t, out[:, 1:2], y_t, m)}
        return {"loss": masked_loss(t, y_t, m, cfg.loss)}

    # ------------------------------------------------------------------ val, logs, saving
    def validate(self) -> dict[str, Any] | None:
        """Metrics on val (None when the set has no val stacks)."""
        return self.evaluate(self.net, self.data.val)

    def evaluate(self, net: MicrolensDepthNet, split: Split) -> dict[str, Any] | None:
        """:func:`evaluate_split` with the ground truth in the network's target quantity."""
        if len(split) > 0 and net.config.target != "metric":
            truth = self.split_targets(split, net.config.target)
            split = replace(split, arrays={**split.arrays, "centre_depth": truth})
        return evaluate_split(net, split, self.device)

    def log(self, epoch: int, stats: dict[str, float], val: dict[str, Any] | None) -> None:
        """One row of ``metrics.csv`` (and TensorBoard when installed) and a progress line."""
        v = val or {"mare": math.nan, "rmse_cm": math.nan, "delta1": math.nan}
        row = {
            "epoch": epoch + 1, "train_loss": stats["loss"], "val_mare": v["mare"],
            "val_rmse_cm": v["rmse_cm"], "val_delta1": v["delta1"],
            "val_certain_half_mare": v.get("certain_half_mare", math.nan),
            "stacks_per_s": stats["stacks_per_s"], "epoch_s": stats["seconds"],
        }  # fmt: skip
        self.state.history.append(row)
        _write_metrics(self.out, self.state.history)
        if self.progress:
            print(
                f"epoch {epoch + 1}/{self.config.epochs}: loss {row['train_loss']:.4f}  "
                f"val {metrics_line(v, self.net.config.target)}  "
                f"({row['stacks_per_s']:.0f} stacks/s)",
                file=sys.stderr,
            )

    def save_best(self, epoch: int, val: dict[str, Any] | None) -> None:
        """Export the model with its card when ``epoch`` is the best on val so far (every
        epoch when there is no val split: the last one is exported)."""
        best = self.state.best
        if val is not None and best.get("epoch", -1) >= 1 and not better_on_val(val, best):
            return
        self.state.best = {"mare": math.nan, **(val or {}), "epoch": epoch + 1}
        save_model(self.net, self.out / "model.safetensors", self.write_model_card())

    def save_checkpoint(self, epoch: int) -> None:
        self.state.epoch = epoch + 1
        save_checkpoint(self.ckpt_path, self.net, self.opt, self.state.to_checkpoint(self.config))

    def write_model_card(self, test: dict[str, Any] | None = None) -> ModelCard:
        """The card of the best epoch so far (``test``: its test metrics, once trained)."""
        cfg, info, best = self.config, self.data.info, self.state.best
        has_val = len(self.data.val) > 0
        table = best.get("uncertainty_filter")
        apparent = cfg.model.target == "apparent"
        return ModelCard(
            model=cfg.model,
            camera=None if apparent else self.camera,
            envelope=training_envelope(self.calibrations).to_dict() if apparent else None,
            rings=cfg.model.rings,
            size=cfg.model.size,
            normalisation={
                "input": "uint8 RGB / 255, white-image devignetted as in plenodepth.stacks",
                "depth_space": cfg.model.depth_space,
                "target_mean": cfg.model.target_mean,
                "target_std": cfg.model.target_std,
            },
            training={
                "dataset": str(self.dataset),
                "ground_truth": cfg.gt,
                "dataset_info": {k: info[k] for k in info if k not in ("captures",)},
                "splits": {s.name: s.summary() for s in (self.data.train, self.data.val,
                                                         self.data.test)},
                **({"splits_note": self.data.note} if self.data.note else {}),
                "exported_epoch": best["epoch"],
                "metrics_quantity": METRICS_QUANTITY[cfg.model.target],
                "command": self.command,
                "config": cfg.to_dict(),
                "device": str(self.device),
                "torch": torch.__version__,
            },  # fmt: skip
            selection="val" if has_val else "last",
            val_metrics=best if has_val else None,
            test_metrics=test,
            max_uncertainty=calibrated_max_uncertainty(table) if table else None,
            max_uncertainty_rule=MAX_UNCERTAINTY_RULE if table else None,
        )

    def test(self) -> ModelCard | None:
        """Score the exported model on test, once, and write its test metrics into the card."""
        path = self.out / "model.safetensors"
        if not path.is_file():
            return None
        net, card = load_model(path, device=self.device)
        test = self.evaluate(net, self.data.test)
        card = replace(card, test_metrics=test)
        atomic_write_json(path.with_suffix(".json"), card.to_dict())
        if self.progress and test is not None:
            print(
                f"test (scored once, best val epoch {self.state.best['epoch']}): "
                f"{metrics_line(test, net.config.target)}",
                file=sys.stderr,
            )
        return card


#: What the card's val / test metrics measure, by network target.
METRICS_QUANTITY = {
    "metric": "metric depth (m)",
    "apparent": "apparent virtual depth q (dimensionless; RMSE fields are 100 x q units)",
}


def metrics_line(m: dict[str, Any], target: str = "metric") -> str:
    """``MARE .. %  RMSE .. cm  delta1 .. %`` (metric networks) or ``MARE(q) .. %  delta1 ..
    %`` (apparent-virtual-depth networks, whose errors are in ``q``, not centimetres)."""
    if target == "apparent":
        return f"MARE(q) {100 * m['mare']:.2f} %  delta1(q) {100 * m['delta1']:.1f} %"
    return (f"MARE {100 * m['mare']:.2f} %  RMSE {m['rmse_cm']:.2f} cm  delta1 "
            f"{100 * m['delta1']:.1f} %")  # fmt: skip


def train(
    dataset: str | os.PathLike[str],
    out_dir: str | os.PathLike[str],
    config: TrainConfig,
    resume: bool = False,
    command: str = "",
    progress: bool = True,
    load_arrays: SplitLoader | None = None,
) -> ModelCard | None:
    """Train on a flower-stack dataset (``plenodepth stacks build``) and export the best model.

    Writes into ``out_dir``: ``checkpoints/last.safetensors`` (+ .json), ``metrics.csv``,
    ``model.safetensors`` + ``model.json`` (the best epoch on val, scored once on test). Returns
    the model card (None on torchrun ranks other than 0). ``load_arrays(dataset, split)``
    replaces the set's own train / val / test splits.
    """
    trainer = Trainer(dataset, out_dir, config, resume=resume, command=command,
                      progress=progress, load_arrays=load_arrays)  # fmt: skip
    return trainer.train()


def _mirror(
    x: torch.Tensor,
    y: torch.Tensor,
    m: torch.Tensor,
    mirror: tuple[int, np.ndarray],
    gen: torch.Generator,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Mirror a random half of the batch: flip every crop and reorder the members."""
    dim = -2 if mirror[0] == 0 else -1
    sel = (torch.rand(x.shape[0], generator=gen) < 0.5).to(x.device)
    pick = sel[:, None, None, None]
    flipped = (torch.where(pick, mirror_stacks(x, mirror), x), torch.where(pick, y.flip(dim), y))
    return (*flipped, torch.where(pick, m.flip(dim), m))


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


def training_envelope(calibrations: list[tuple[str, Calibration | None]]) -> CameraEnvelope:
    """The envelope of the training cameras (:func:`plenodepth.envelope.envelope_of`)."""
    found = [(c.camera, c.grid) for _, c in calibrations if c is not None and c.camera is not None]
    if not found:
        raise PlenodepthError("no training capture has camera optics; an envelope needs them")
    return envelope_of(found)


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
