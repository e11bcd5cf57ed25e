"""``plenodepth train``: train the Microlens Depth Network on a flower-stack dataset."""

from __future__ import annotations

import argparse
import shlex
import sys

from . import _types as T

HELP = "train the Microlens Depth Network on a flower-stack dataset"

#: The defaults of ``plenodepth train``, as the help states them: the shipped ``mdn-r5-like``
#: recipe, which is ``TrainConfig()`` (tests check that the two agree).
RECIPE = (
    "--epochs 20 --batch-size 128 --lr 0.001 --lr-schedule cosine --loss laplace-nll "
    "--preset cpu --depth-space log --input-norm stack --seed 0, photometric and lattice-mirror "
    "augmentation"
)

DESCRIPTION = f"""\
Train the Microlens Depth Network (encoder - MLP bottleneck - decoder) on a dataset made by
`plenodepth stacks build`. With no options it trains the recipe of the shipped mdn-r5-like
model:
  {RECIPE}
(the paper's is --epochs 125 --lr-schedule constant --loss masked-mse --input-norm none).
After every epoch the network is scored on the val split and a checkpoint is written (continue
with --resume); the best val epoch (lowest MARE of the most certain half of the val lenses,
or of all of them for a network without uncertainty) is exported as RUN_DIR/model.safetensors
with its model card
RUN_DIR/model.json, whose default uncertainty filter is calibrated on val. The test split is
scored once, at the end, with the exported model. Sets built before the val split existed get
one carved out of train by capture (never out of test); the run says so.

Multi-GPU: torchrun --nproc_per_node=4 -m plenodepth.cli train DATASET --out RUN_DIR

examples:
  plenodepth train data/stacks --out runs/mdn
  plenodepth train data/stacks --out runs/mdn --resume
  plenodepth train data/stacks --out runs/paper --epochs 125 --lr-schedule constant \\
      --loss masked-mse --input-norm none
"""

#: Options that are TrainConfig fields: (option dest, TrainConfig field). Their argparse
#: default is None ("the recipe's"), so the only defaults are TrainConfig's.
_CONFIG_OPTIONS = (
    ("epochs", "epochs"), ("batch_size", "batch_size"), ("lr", "lr"), ("seed", "seed"),
    ("loss", "loss"), ("lr_schedule", "lr_schedule"), ("device", "device"),
    ("max_batches", "max_batches_per_epoch"), ("gt", "gt"), ("init", "init"),
    ("target", "target"),
)  # fmt: skip
_MODEL_OPTIONS = ("depth_space", "parallel_encoders", "front_end", "input_norm")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("dataset", help="dataset folder from `plenodepth stacks build`")
    parser.add_argument("--out", required=True, help="run folder (checkpoints, logs, model)")
    parser.add_argument("--epochs", type=T.epochs, help="epochs (recipe: 20; paper: 125)")
    parser.add_argument("--batch-size", type=T.batch_size, help="stacks per batch (128)")
    parser.add_argument("--lr", type=T.learning_rate, help="Adam learning rate (0.001)")
    parser.add_argument("--seed", type=T.seed, help="random seed (0)")
    parser.add_argument(
        "--target", choices=("metric", "apparent"),
        help="what the network predicts: apparent virtual depth (camera-independent: runs on "
             "any camera of the training envelope) or metric depth (the training camera only); "
             "default: the recipe's, or the --init model's",
    )  # fmt: skip
    parser.add_argument(
        "--preset", choices=("cpu", "paper", "tiny"), help="network widths (cpu)"
    )
    parser.add_argument(
        "--loss", choices=("masked-mse", "weighted-mask", "huber", "laplace-nll"),
        help="laplace-nll (the recipe's) adds an uncertainty channel the sparse filter uses; "
             "masked-mse is the paper's",
    )  # fmt: skip
    parser.add_argument(
        "--depth-space", choices=("log", "inverse", "metres"),
        help="what the network regresses internally (log; outputs are always metres)",
    )  # fmt: skip
    parser.add_argument(
        "--parallel-encoders", choices=("none", "shared", "separate"),
        help="ablation: one encoder per microlens, fused in the bottleneck (none)",
    )  # fmt: skip
    parser.add_argument(
        "--rings", type=int, choices=(0, 1, 2), default=None, help="default: the dataset's rings"
    )
    parser.add_argument("--input-norm", choices=("none", "stack"),
                        help="stack (the recipe's): standardise each stack before the encoder; "
                             "none: the paper's input")  # fmt: skip
    parser.add_argument("--no-augment", action="store_true", help="disable photometric jitter")
    parser.add_argument("--front-end", choices=("none", "sweep"),
                        help="sweep: add a fixed plane-sweep cost volume to the input "
                             "(beyond the paper; default none)")  # fmt: skip
    parser.add_argument(
        "--init",
        metavar="MODEL",
        help="fine-tune from this model.safetensors (keeps its architecture)",
    )
    parser.add_argument("--no-mirror", action="store_true",
                        help="disable the exact lattice-mirror augmentation")  # fmt: skip
    parser.add_argument("--lr-schedule", choices=("constant", "cosine"),
                        help="cosine decay over --epochs (the recipe's) or constant (the "
                             "paper's)")  # fmt: skip
    parser.add_argument("--device", type=T.device, help="auto (default), cpu, cuda, cuda:1 ...")
    parser.add_argument("--max-batches", type=T.positive_int, help="cap batches per epoch")
    parser.add_argument("--resume", action="store_true", help="continue an interrupted run")
    parser.add_argument(
        "--gt", choices=("exact", "stereo"),
        help="ground truth the dataset must have been built with (default: whatever it has); "
             "recorded in the model card",
    )  # fmt: skip


def config_from_args(args: argparse.Namespace, info: dict):  # noqa: ANN201 - TrainConfig
    """``TrainConfig()`` (the shipped recipe) with the options given on the command line."""
    from dataclasses import replace

    from ..sparse.model import ModelConfig
    from ..sparse.train import TrainConfig

    base = TrainConfig()
    model = base.model
    if args.preset is not None:
        preset = ModelConfig.preset(args.preset)
        model = replace(model, widths=preset.widths, mlp_hidden=preset.mlp_hidden)
    rings = args.rings if args.rings is not None else int(info["rings"])
    model_options = {k: getattr(args, k) for k in _MODEL_OPTIONS if getattr(args, k) is not None}
    model = replace(model, rings=rings, **model_options)
    options = {f: getattr(args, a) for a, f in _CONFIG_OPTIONS if getattr(args, a) is not None}
    if args.no_augment:
        options["augment"] = False
    if args.no_mirror:
        options["mirror"] = False
    return replace(base, model=model, **options)


def check_dataset_info(dataset: str) -> dict:
    """``dataset.json``, schema-checked (the fields training reads), or a one-line error."""
    from pathlib import Path

    from ..errors import PlenodepthError
    from ..stacks.dataset import load_dataset_info
    from ..validation import check_dict, check_int, read_json

    where = str(Path(dataset) / "dataset.json")
    hint = "; rebuild it with `plenodepth stacks build`"
    read_json(where, PlenodepthError, what="stack set description", hint=hint)  # one-line parse
    info = load_dataset_info(dataset)
    check_int(info.get("rings"), where, "rings", 0, 2)
    check_int(info.get("size"), where, "size", 3, 255)
    check_int(info.get("channels"), where, "channels", 1, 4096)
    splits = check_dict(info.get("splits"), where, "splits")
    captures = info.get("captures")
    if not isinstance(captures, list) or not all(isinstance(c, dict) for c in captures):
        raise PlenodepthError(f'{where}: "captures" must be a list of objects{hint}')
    for split in ("train", "val", "test"):
        if split == "val" and "val" not in splits:
            continue  # sets from before the val split: the trainer carves one from train
        entry = check_dict(splits.get(split), where, f"splits.{split}")
        check_int(entry.get("count"), where, f"splits.{split}.count", 0)
        ids = entry.get("captures")
        if not isinstance(ids, list):
            raise PlenodepthError(f'{where}: "splits.{split}.captures" must be a list{hint}')
        for i in ids:
            check_int(i, where, f"splits.{split}.captures", 0, max(len(captures) - 1, 0))
    if splits["train"]["count"] < 1:
        raise PlenodepthError(f"{where}: the train split holds no stacks{hint}")
    return info


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from ..sparse.train import train

    info = check_dataset_info(args.dataset)
    if args.init:
        from ..sparse.checkpoint import load_model

        load_model(args.init)  # a bad --init fails now, before the run folder exists
    cfg = config_from_args(args, info)
    command = "plenodepth " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    out = Path(args.out)
    stale = out / "checkpoints"
    if not args.resume and stale.is_dir() and [p.name for p in out.iterdir()] == ["checkpoints"]:
        if not any(stale.iterdir()):  # left by a run that failed before its first checkpoint
            stale.rmdir()
    before = _snapshot(out)
    try:
        card = train(args.dataset, args.out, cfg, resume=args.resume, command=command)
    except BaseException:
        _clean_failed_run(out, before)
        raise
    if card is not None:
        print(_summary(card, args.out))
    return 0


def _summary(card, out: str) -> str:  # noqa: ANN001 - a ModelCard
    """One line: the exported epoch, how it was chosen, its val and test metrics."""

    from ..sparse.train import metrics_line

    def metrics(m: dict | None) -> str:
        return metrics_line(m, card.target) if m else "n/a"

    epoch = card.training.get("exported_epoch")
    how = "best val epoch" if card.selected_on == "val" else "last epoch (no val split)"
    return (f"{how} {epoch}: val {metrics(card.val_metrics)}; test (scored once) "
            f"{metrics(card.test_metrics)}  -> {out}/model.safetensors")  # fmt: skip


def _snapshot(out):  # noqa: ANN001, ANN202 - Path -> set of entries, or None if absent
    if not out.exists():
        return None
    return {p.relative_to(out) for p in out.rglob("*")}


def _clean_failed_run(out, before) -> None:  # noqa: ANN001 - Path, snapshot
    """After a failed run: keep a resumable state, else remove what this run created.

    A run that wrote a checkpoint can be continued with ``--resume``; one that died before its
    first checkpoint leaves nothing of its own behind, so a plain rerun works.
    """
    import os
    import shutil

    if os.environ.get("RANK", "0") != "0" or not out.exists():
        return
    last = out / "checkpoints" / "last.json"
    if last.is_file() and (out / "checkpoints" / "last.safetensors").is_file():
        return  # resumable
    if before is None:
        shutil.rmtree(out, ignore_errors=True)
        return
    created = sorted(
        (p for p in out.rglob("*") if p.relative_to(out) not in before),
        key=lambda p: len(p.parts),
        reverse=True,
    )
    for p in created:
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p, ignore_errors=True)
        else:
            p.unlink(missing_ok=True)
