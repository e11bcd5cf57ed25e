"""``plenodepth simulate``: render synthetic captures with exact ground truth."""

from __future__ import annotations

import argparse

from . import _types as T
from ._types import seed

HELP = "render synthetic plenoptic captures (raw, white, natural image, exact depth)"
DESCRIPTION = """\
Render N random scenes (textured planes, boxes and spheres in front of a wall) through a
physically based model of a focused plenoptic camera and write one capture folder per scene:
OUT_DIR/scene_0000, scene_0001, ... Each holds raw.png (12-bit RGGB mosaic with shot and read
noise), white.png, natural.png, raw_rgb.png, depth_gt.npy, raw_depth_gt.npy, calibration.json
(the grid and optics the render used), capture.json and scene.json (the scene, its seed, its
depth range and the share of depth_gt inside it).

--camera is a preset (r5-like, r12-a, r29-like, r42-like: nominal grid) or a calibration.json
with a camera block: then exactly that camera, its grid (pitch, rotation, rows/columns,
reference lens, lens types, distortion), sensor and optics. --size W H renders a centred sensor
crop with the same optics; every lens stays where it was relative to the optical axis (the
sensor centre), and scenes fill the crop's field of view. --camera random draws a new camera
per scene from its seed, across the envelope the shipped any-camera network is trained on
(pitch 18-42 px, f/2-f/4, 12-50 mm lenses, rows or columns lattices rotated up to 2 degrees,
lens types laid out as in real files; plenodepth.simulate.cameras); --size then counts
canonical 23.5 px pixels, so every camera's crop holds about the same number of lenses.

Scene depths follow the camera: by default the range its lens types focus, no farther than the
total covering plane (v = 2) and no nearer than v = 8 (r5-like 0.292-2 m, r12-a 0.353-0.375 m,
r29-like 0.67-2.91 m, r42-like 0.42-1.50 m); --depth-range NEAR FAR (metres) overrides. The wall
lies in the far part of the range, objects in between; half the random scenes hold one element
just outside it (a foreground patch nearer, or background beyond, 2-8 % of the view), as real
scenes do; --layout planes stays inside the range.

--rgbd DIR renders real RGB-D pairs instead: DIR holds one folder per pair, each with rgb.png
and depth.npy (float32 metres, 0 or NaN where invalid) or disparity.npy/disparity.png with
calib.json ({"focal_px": ..., "baseline_m": ..., "doffs": 0}). Scene i shows pair i mod
n_pairs as a depth-displaced textured surface with sharp occlusion edges, its inverse depth
mapped affinely into the depth range, cropped/flipped per seed; depth holes are filled from the
background side. plenodepth.simulate.rgbd.motorcycle_pair(DIR/motorcycle) writes the Middlebury
2014 Motorcycle pair that ships with scikit-image.

Scene i is rendered from a seed derived from (--seed, i) alone, so --shard I/N runs on several
machines write exactly the folders one run would. --textures DIR adds your own PNG/JPEG
photographs to the built-in scikit-image photographs and procedural textures.
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("out_dir", metavar="OUT_DIR", help="output folder")
    parser.add_argument(
        "--scenes", type=T.int_range(1, 1_000_000), default=1, help="number of scenes (default 1)"
    )
    parser.add_argument("--seed", type=seed, default=0, help="dataset seed (default 0)")
    parser.add_argument("--camera", default="r5-like", metavar="PRESET|calibration.json|random",
                        help="camera preset (r5-like, r12-a, r29-like, r42-like; default "
                             "r5-like), a calibration.json with optics, or random: a new "
                             "camera per scene from the training envelope")  # fmt: skip
    parser.add_argument(
        "--size",
        type=T.size_px,
        nargs=2,
        metavar=("W", "H"),
        help="render a centred W x H sensor crop (default: full sensor)",
    )
    parser.add_argument(
        "--depth-range",
        type=float,
        nargs=2,
        metavar=("NEAR", "FAR"),
        help="scene depth range in metres (default: the camera's, see above)",
    )
    parser.add_argument(
        "--samples", type=T.int_range(1, 4096), default=16, help="rays per raw pixel (default 16)"
    )
    parser.add_argument("--textures", metavar="DIR", help="folder of extra texture images")
    parser.add_argument("--layout", default="random", choices=("random", "planes"),
                        help="scene family: random objects (default) or textured planes over "
                             "the whole depth range (training data)")  # fmt: skip
    parser.add_argument(
        "--rgbd",
        metavar="DIR",
        help="render RGB-D pair folders (rgb.png + depth.npy, or disparity "
        "+ calib.json) as depth-displaced surfaces, not random scenes",
    )
    parser.add_argument(
        "--stereo", action="store_true", help="also render a stereo pair into each folder's stereo/"
    )
    parser.add_argument("--shard", metavar="I/N", help="render only the I-th of N blocks")
    parser.add_argument("--force", action="store_true", help="overwrite existing scene folders")


def run(args: argparse.Namespace) -> int:
    import time

    from ..errors import PlenodepthError
    from ..simulate.dataset import parse_shard, shard_indices, simulate_dataset

    if args.samples < 1:
        raise PlenodepthError(f"--samples must be at least 1, got {args.samples}")
    if args.rgbd is not None and args.layout != "random":
        raise PlenodepthError("--rgbd replaces --layout; give one of them")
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
        depth_range=args.depth_range,
        rgbd=args.rgbd,
    )
    span = shard_indices(args.scenes, shard)
    size = f"{args.size[0]}x{args.size[1]}" if args.size else "full sensor"
    which = f" (scenes {span.start}-{span.stop - 1} of {args.scenes})" if shard else ""
    if args.rgbd is not None:
        which += f" from the RGB-D pairs in {args.rgbd}"
    print(
        f"plenodepth simulate: wrote {len(written)} captures{which} to {args.out_dir} "
        f"({args.camera}, {size}, {args.samples} spp) in {time.perf_counter() - start:.1f} s; "
        + _range_summary(written)
    )
    return 0


def _range_summary(folders: list) -> str:
    """``depth_gt`` inside the scenes' depth range, from the scene.json files just written."""
    import json

    shares, span = [], None
    for folder in folders:
        info = json.loads((folder / "scene.json").read_text(encoding="utf-8"))
        span = info["depth_range_m"]
        shares.append(info["depth_in_range_fraction"])
    if span is None:
        return "no scenes"
    return (
        f"depth_gt in {span[0]:.3f}-{span[1]:.3f} m: {100 * sum(shares) / len(shares):.1f} % "
        f"of pixels (least {100 * min(shares):.1f} %)"
    )
