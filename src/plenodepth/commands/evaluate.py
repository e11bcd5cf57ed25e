"""``plenodepth evaluate``: the paper's tables on any set of capture folders with ground truth."""

from __future__ import annotations

import argparse

from . import _types as T

HELP = "score every method on capture folders with ground truth (Tables I and II)"
DESCRIPTION = """\
Run the named methods on every capture folder under CAPTURES_DIR and score them against the
captures' ground truth: sparse methods at their own points, dense ones at every valid pixel;
pooled over all points and as the mean of per-capture values, both labelled.

Methods: random (uniform over the ground-truth range, seeded), geometric, network (--model, or
the shipped weights), prior-median (the prior alone, scaled to ground truth by the median
ratio: needs GT scale, an oracle), dense-theil-sen, dense-ransac, dense-huber, dense-sgd-huber,
dense-lstsq, dense-local.

Writes into OUT_DIR: tables.md (Table I, Table II aligners, run times; every loss to a baseline
marked and listed), results.json (every metric, per capture too, and timings) and figures/
(qualitative.png, error_vs_depth_sparse.png, error_vs_depth_dense.png). Nothing is written if
the run fails; an existing OUT_DIR needs --force.

examples:
  plenodepth evaluate data/test_captures --out results/eval
  plenodepth evaluate data/rig --gt stereo --model run/model.safetensors --out results/rig
  plenodepth evaluate data/test_captures --methods geometric network dense-theil-sen --out r
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from ..capture import GT_SOURCES

    parser.add_argument("captures", help="a capture folder, or a folder of capture folders")
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("--model", help="network weights (.safetensors) or a shipped network "
                        "(mdn-any, mdn-r5-like); default: the shipped one for the capture's camera")
    parser.add_argument(
        "--gt",
        default="exact",
        choices=GT_SOURCES,
        help="ground truth: exact (depth_gt.npy) or stereo (depth_stereo.npy)",
    )
    parser.add_argument(
        "--methods", nargs="+", metavar="METHOD", help="methods to run (default: all, see above)"
    )
    parser.add_argument(
        "--prior",
        default="auto",
        choices=("auto", "depth-anything", "guided"),
        help="relative prior; auto falls back to guided offline",
    )
    parser.add_argument("--prior-model", help="Hugging Face id or local folder of Depth Anything")
    parser.add_argument("--seed", type=T.seed, default=0, help="seed of the random baseline")
    parser.add_argument("--force", action="store_true", help="overwrite an existing OUT_DIR")


def run(args: argparse.Namespace) -> int:
    from ..evaluation.evaluate import evaluate_folder

    if args.model is not None:
        from pathlib import Path

        from ..sparse.checkpoint import load_model

        if Path(args.model).exists():
            load_model(args.model)  # a broken model fails now, not after the first captures
    out = evaluate_folder(
        args.captures,
        args.out,
        model=args.model,
        gt_source=args.gt,
        methods=args.methods,
        prior=args.prior,
        prior_model=args.prior_model,
        seed=args.seed,
        force=args.force,
    )
    print(f"wrote {out}/ (tables.md, results.json, figures/)")
    return 0
