"""Stereo ground truth against exact depth on simulated r5-like captures with the Mako-like rig.

Renders ``--captures`` random r5-like scenes (the simulator's scenes, 0.3-2 m) with the default
stereo rig (two 2048 x 2048 Mako G-419C-like cameras, 16 mm lenses, 12 cm baseline, 8 cm above
the plenoptic camera), runs :func:`plenodepth.stereo.stereo_ground_truth` into the full
2048 x 2048 natural frame and compares it with the simulator's exact ``depth_gt``. Only the
exact depth and the stereo pair are rendered (the plenoptic raw image plays no part here).
Prints one JSON line: pooled valid share (of exact-valid pixels), MARE, median relative error,
shares within 1 % / 5 %, per-capture figures, stereo run time (mean seconds per capture, not
counting rendering) and the machine's 1-minute load average (it may be shared).

Usage: python benchmarks/eval_stereo_gt.py [--captures 3] [--seed 0] [--size 2048]
                                           [--samples 2] [--match-scale 1.0]
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np
import torch

from plenodepth.optics import Camera
from plenodepth.simulate.dataset import StereoRig, render_stereo, scene_seed
from plenodepth.simulate.render import depth_ground_truth
from plenodepth.simulate.scene import Scene
from plenodepth.simulate.textures import TextureLibrary
from plenodepth.stereo import StereoConfig, compare_depth, stereo_ground_truth
from plenodepth.stereo.calibration import StereoCalibration, _from_plenodepth


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--captures", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--size", type=int, default=2048, help="plenoptic and stereo size (px)")
    parser.add_argument("--samples", type=int, default=2, help="rays per stereo pixel")
    parser.add_argument("--match-scale", type=float, default=1.0)
    args = parser.parse_args()
    torch.set_num_threads(1)

    cam = Camera.preset("r5-like").with_sensor(args.size, args.size)
    # The rig keeps the Mako's field of view at any size (focal scales with the width).
    rig = StereoRig(size=(args.size, args.size))
    config = StereoConfig(min_depth_m=0.28, max_depth_m=2.5, match_scale=args.match_scale)
    library = TextureLibrary()
    per, depths, refs, times = [], [], [], []
    render_s = 0.0
    for i in range(args.captures):
        s = scene_seed(args.seed, i)
        scene = Scene.random(s, cam, library)
        t0 = time.perf_counter()
        gt = depth_ground_truth(scene, cam)
        pair = render_stereo(scene, rig, samples=args.samples, seed=s, textures=library)
        render_s += time.perf_counter() - t0
        calib: StereoCalibration = _from_plenodepth("simulated rig", pair["calibration"])
        t1 = time.perf_counter()
        res = stereo_ground_truth(pair["left"], pair["right"], calib, cam, config)
        times.append(time.perf_counter() - t1)
        m = compare_depth(res.depth, gt)
        per.append({"seed": s, **{k: round(v, 5) for k, v in m.items()},
                    "seconds": round(times[-1], 2), "timings_s": res.timings})
        depths.append(res.depth)
        refs.append(gt)
    pooled = compare_depth(np.stack(depths), np.stack(refs))
    print(json.dumps({
        "benchmark": "eval_stereo_gt",
        "captures": args.captures, "size": args.size, "samples": args.samples,
        "match_scale": args.match_scale,
        "rig": {"baseline_m": rig.baseline_m, "focal_px": round(rig.focal_px, 1),
                "offset_m": list(rig.offset_m)},
        "valid_share": round(pooled["valid_share"], 4),
        "mare": round(pooled["mare"], 5), "median_rel": round(pooled["median_rel"], 5),
        "within_1pct": round(pooled["within_0.01"], 4),
        "within_5pct": round(pooled["within_0.05"], 4),
        "stereo_s_per_capture": round(float(np.mean(times)), 2),
        "render_s_total": round(render_s, 1),
        "per_capture": per,
        "load_avg_1m": round(os.getloadavg()[0], 2),
    }))


if __name__ == "__main__":
    main()
