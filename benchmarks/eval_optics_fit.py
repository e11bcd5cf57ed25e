"""Metric optics calibration on rendered r5-like plane targets: recovered F, D, B and time.

Renders textured fronto-parallel planes at known distances (centred sensor crops of the r5-like
camera), then runs :func:`plenodepth.calibration.optics_fit.calibrate_optics` from an initial
camera with F, D, B perturbed by ``--perturb`` (F and B up, D down), the natural view's focal
length from the true camera standing in for a pinhole calibration. Prints one JSON line:
recovered F, D, B with % errors and 1-sigma, per-target depth errors, passes, times.

    python benchmarks/eval_optics_fit.py [--size 384] [--samples 4]
        [--distances 0.3 0.45 0.7 1.0 1.4 2.0] [--perturb 0.1] [--constraint natural|pitch]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import time

import numpy as np
import torch


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=int, default=384)
    parser.add_argument("--samples", type=int, default=4)
    parser.add_argument("--distances", type=float, nargs="+",
                        default=[0.3, 0.45, 0.7, 1.0, 1.4, 2.0])  # fmt: skip
    parser.add_argument("--perturb", type=float, default=0.1)
    parser.add_argument("--constraint", choices=("natural", "pitch"), default="natural")
    parser.add_argument("--iterations", type=int, default=6)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(1)

    import plenodepth.simulate as sim
    from plenodepth.calibration.optics_fit import calibrate_optics
    from plenodepth.optics import Camera

    truth = Camera.preset("r5-like").with_sensor(args.size, args.size)
    t0 = time.perf_counter()
    caps = []
    for i, z in enumerate(args.distances):
        span = 0.006 * z * float(truth.virtual_depth(z))
        tex = sim.TextureSpec("noise", seed=5, span_m=span, offset=(0.37 * i + args.seed, 0.21 * i))
        scene = sim.Scene.plane(z, tex)
        caps.append(sim.render_capture(scene, truth, samples=args.samples, seed=i + args.seed))
    t_render = time.perf_counter() - t0

    p = args.perturb
    start = dataclasses.replace(
        truth, focal_length_mm=truth.focal_length_mm * (1 + p),
        mla_distance_mm=truth.mla_distance_mm * (1 - p),
        sensor_distance_mm=truth.sensor_distance_mm * (1 + p),
    )  # fmt: skip
    if args.constraint == "natural":
        constraint = {"natural_focal_px": truth.natural_focal_px}
    else:
        constraint = {"mla_pitch_mm": truth.pitch_mm, "grid_pitch_px": caps[0].grid.pitch_px}
    t0 = time.perf_counter()
    fit = calibrate_optics(caps, args.distances, start, max_iterations=args.iterations,
                           **constraint)  # fmt: skip
    t_fit = time.perf_counter() - t0
    err = fit.relative_errors(truth)
    cam = fit.camera
    print(json.dumps({
        "benchmark": "optics_fit",
        "camera": "r5-like", "size": args.size, "samples": args.samples,
        "n_targets": len(args.distances), "distances_m": args.distances,
        "perturb": p, "constraint": args.constraint,
        "F_mm": round(cam.focal_length_mm, 5), "D_mm": round(cam.mla_distance_mm, 5),
        "B_mm": round(cam.sensor_distance_mm, 6),
        "F_err_pct": round(100 * err["F"], 4), "D_err_pct": round(100 * err["D"], 4),
        "B_err_pct": round(100 * err["B"], 4),
        "sigma_mm": {k: round(v, 6) for k, v in fit.sigma.items()},
        "depth_err_pct": [round(100 * e, 3) for e in fit.depth_rel_errors],
        "rms_px": round(fit.rms_px, 5), "passes": len(fit.history),
        "B_err_pct_per_pass": [
            round(100 * (h["B_mm"] / truth.sensor_distance_mm - 1), 4) for h in fit.history
        ],
        "render_s": round(t_render, 2), "fit_s": round(t_fit, 2),
        "machine": f"{platform.machine()} {os.cpu_count()} CPUs",
    }))  # fmt: skip


if __name__ == "__main__":
    np.seterr(all="ignore")
    main()
