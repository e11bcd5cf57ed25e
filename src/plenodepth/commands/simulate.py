"""``plenodepth simulate``: render synthetic captures with exact ground truth."""

from __future__ import annotations

import argparse

HELP = "render synthetic plenoptic captures (raw, white, natural image, exact depth)"
DESCRIPTION = """\
Render N random scenes (textured planes, boxes and spheres in front of a wall, 0.3-2 m) through
a physically based model of a focused plenoptic camera and write one capture folder per scene:
OUT_DIR/scene_0000, scene_0001, ... Each holds raw.png (12-bit RGGB mosaic with shot and read
noise), white.png, natural.png, raw_rgb.png, depth_gt.npy, raw_depth_gt.npy, calibration.json,
capture.json and scene.json (the scene and its seed).

Scene i is rendered from a seed derived from (--seed, i) alone, so --shard I/N runs on several
machines write exactly the folders one run would. --size W H renders a centred sensor crop with
the same optics (fast tests). --textures DIR adds your own PNG/JPEG photographs to the
built-in scikit-image photographs and procedural textures.
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("out_dir", metavar="OUT_DIR", help="output folder")
    parser.add_argument("--scenes", type=int, default=1, help="number of scenes (default 1)")
    parser.add_argument("--seed", type=int, default=0, help="dataset seed (default 0)")
    parser.add_argument("--camera", default="r5-like", help="camera preset (default r5-like)")
    parser.add_argument("--size", type=int, nargs=2, metavar=("W", "H"),
                        help="render a centred W x H sensor crop (default: full sensor)")
    parser.add_argument("--samples", type=int, default=16,
                        help="rays per raw pixel (default 16)")
    parser.add_argument("--textures", metavar="DIR", help="folder of extra texture images")
    parser.add_argument("--layout", default="random", choices=("random", "planes"),
                        help="scene family: random objects (default) or textured planes over "
                             "the whole depth range (training data)")  # fmt: skip
    parser.add_argument("--stereo", action="store_true",
                        help="also render a stereo pair into each folder's stereo/")
    parser.add_argument("--shard", metavar="I/N", help="render only the I-th of N blocks")
    parser.add_argument("--force", action="store_true", help="overwrite existing scene folders")


def run(args: argparse.Namespace) -> int:
    import time

    from ..errors import PlenodepthError
    from ..simulate.dataset import parse_shard, shard_indices, simulate_dataset

    if args.samples < 1:
        raise PlenodepthError(f"--samples must be at least 1, got {args.samples}")
    shard = parse_shard(args.shard) if args.shard else None
    start = time.perf_counter()
    written = simulate_dataset(
        args.out_dir,
        args.scenes,
        args.seed,
        camera=args.camera,
        size=args.size,
        samples=args.samples,
        textures_dir=args.textures,
        stereo=args.stereo,
        layout=args.layout,
        shard=shard,
        force=args.force,
    )
    span = shard_indices(args.scenes, shard)
    size = f"{args.size[0]}x{args.size[1]}" if args.size else "full sensor"
    which = f" (scenes {span.start}-{span.stop - 1} of {args.scenes})" if shard else ""
    print(
        f"plenodepth simulate: wrote {len(written)} captures{which} to {args.out_dir} "
        f"({args.camera}, {size}, {args.samples} spp) in {time.perf_counter() - start:.1f} s"
    )
    return 0
