"""``plenodepth adapt``: fine-tune the Microlens Depth Network to one camera."""

from __future__ import annotations

import argparse
import shlex
import sys

from . import _types as T

HELP = "fine-tune the depth network to your camera from its calibration.json (simulated data)"
DESCRIPTION = """\
Adapt a Microlens Depth Network to one camera, from its calibration.json alone (it needs the
camera block: make one with `plenodepth calibrate --raytrix cal.xml --image-size W H
--focal-length-mm F --f-number N --focus-distance-m Z --out calibration.json`). Five steps,
each with a progress bar:

  1 simulate  --captures training captures of exactly that camera (its grid and optics, a
              centred --size crop; a quarter of them textured planes, the rest random scenes)
              and --held-back captures from another seed, never trained on
  2 stacks    the flower-stack set, train / val split by capture
  3 train     fine-tune --model (default: the shipped network) to predict apparent virtual
              depth (camera-independent, metres from the capture's optics): cosine schedule,
              --lr 3e-4, --epochs 8; the best val epoch is kept and the card's uncertainty
              filter is calibrated on the val captures of this camera
  4 evaluate  the base and the adapted model on the same held-back captures, through the code
              path of `plenodepth predict`: kept-lens relative error in virtual depth
              |v - v_gt| / v_gt, metric MARE, delta1 and coverage, printed side by side
  5 export    MODEL_DIR/model.safetensors + model.json (the card, with an "adapted" block:
              base, camera, captures, seeds, wall time, held-back scores)

Everything else stays in MODEL_DIR/work. An interrupted run continues with --resume (finished
captures, the stack set and the last training checkpoint are kept; the options must be the
same); --force starts over. Use the result with `plenodepth predict CAPTURE --model
MODEL_DIR/model.safetensors`.

The defaults take about 12 minutes on 2 busy CPU cores (3 rendering, 9 training); with
--captures 64 about 7, a little less accurate.

examples:
  plenodepth adapt --camera calibration.json --out models/my-camera
  plenodepth adapt --camera calibration.json --out models/my-camera --resume
  plenodepth adapt --camera calibration.json --out m --captures 64 --epochs 6   # quicker
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from ..adapt import DEFAULT_CROP_PX, AdaptConfig

    d = AdaptConfig()
    parser.add_argument("--camera", required=True, metavar="calibration.json",
                        help="the camera's calibration.json with a camera block (or a capture "
                             "folder holding one, or a camera preset)")  # fmt: skip
    parser.add_argument("--out", required=True, metavar="MODEL_DIR",
                        help="output folder: model.safetensors, model.json and work/")
    parser.add_argument("--model", metavar="BASE",
                        help="model to fine-tune (.safetensors or run folder; default: shipped)")
    parser.add_argument("--captures", type=T.int_range(2, 100_000), default=d.captures,
                        help=f"training captures, train + val (default {d.captures})")
    parser.add_argument("--held-back", type=T.int_range(1, 100_000), default=d.held_back,
                        help=f"held-back captures to score on (default {d.held_back})")
    parser.add_argument("--size", type=T.size_px, nargs=2, metavar=("W", "H"),
                        help=f"centred sensor crop to render (default {DEFAULT_CROP_PX} x "
                             f"{DEFAULT_CROP_PX}, clipped to the sensor)")  # fmt: skip
    parser.add_argument("--samples", type=T.int_range(1, 4096), default=d.samples,
                        help=f"rays per raw pixel (default {d.samples})")
    parser.add_argument("--epochs", type=T.epochs, default=d.epochs,
                        help=f"fine-tuning epochs (default {d.epochs})")
    parser.add_argument("--lr", type=T.learning_rate, default=d.lr,
                        help=f"Adam learning rate, cosine decay (default {d.lr:g})")
    parser.add_argument("--batch-size", type=T.batch_size, default=d.batch_size,
                        help=f"stacks per batch (default {d.batch_size})")
    parser.add_argument("--seed", type=T.seed, default=d.seed,
                        help="seed of the scenes, split and training (default 0)")
    parser.add_argument("--device", type=T.device, default=d.device,
                        help="auto (default), cpu, cuda, cuda:1 ...")
    parser.add_argument("--threads", type=T.int_range(1, 1024),
                        help="torch threads for training (default: half the cores, at most "
                             "8; one on 2 cores)")  # fmt: skip
    parser.add_argument("--resume", action="store_true",
                        help="continue an interrupted run in MODEL_DIR")
    parser.add_argument("--force", action="store_true",
                        help="start over: replace what an earlier adapt wrote in MODEL_DIR")


def run(args: argparse.Namespace) -> int:
    from ..adapt import AdaptConfig, adapt
    from ..errors import PlenodepthError

    if args.resume and args.force:
        raise PlenodepthError("--resume continues a run and --force starts over: give one")
    config = AdaptConfig(
        captures=args.captures, held_back=args.held_back,
        size=tuple(args.size) if args.size else None, samples=args.samples,
        epochs=args.epochs, lr=args.lr, batch_size=args.batch_size, seed=args.seed,
        device=args.device, threads=args.threads,
    )  # fmt: skip
    command = "plenodepth " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    result = adapt(args.camera, args.out, config, base=args.model, resume=args.resume,
                   force=args.force, command=command)  # fmt: skip
    print(result.summary())
    skipped = f"; skipped (already done): {', '.join(result.skipped)}" if result.skipped else ""
    print(f"plenodepth adapt: wrote {result.model} (+ model.json) in {result.wall_s:.0f} s of "
          f"work{skipped}")  # fmt: skip
    return 0
