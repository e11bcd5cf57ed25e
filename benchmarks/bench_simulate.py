"""Simulator timings: one r5-like capture at 256 x 256 and at the full 2048 x 2048 sensor.

Prints ONE JSON line: per size the wall time of ``render_capture`` (raw + white + natural +
ground truth, white-image cache cold), the raw tracing alone, the traced rays per second and
the tracer's torch thread count (see ``render.torch_threads``).

Usage: ``python benchmarks/bench_simulate.py [--samples 16] [--sizes 256 2048]``.
"""

from __future__ import annotations

import argparse
import json
import os
import time

from plenodepth.calibration import Calibration
from plenodepth.optics import Camera
from plenodepth.simulate import RenderConfig, Scene, render_capture, render_raw_irradiance
from plenodepth.simulate import render as render_module


def bench(size: int, samples: int, seed: int = 0) -> dict[str, float]:
    cam = Camera.preset("r5-like").with_sensor(size, size)
    calib = Calibration.for_camera(cam)
    scene = Scene.random(seed, cam)
    config = RenderConfig(samples=samples)
    render_module._white_irradiance.cache_clear()
    t0 = time.perf_counter()
    render_capture(scene, cam, calib, samples=samples, seed=seed, config=config)
    t_capture = time.perf_counter() - t0
    t0 = time.perf_counter()
    render_raw_irradiance(scene, cam, calib.grid, samples, seed, config)
    t_raw = time.perf_counter() - t0
    rays = size * size * samples
    return {
        "capture_s": round(t_capture, 3),
        "raw_trace_s": round(t_raw, 3),
        "raw_rays_per_s": round(rays / t_raw),
        "primitives": len(scene.primitives),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=16)
    parser.add_argument("--sizes", type=int, nargs="+", default=[256, 2048])
    args = parser.parse_args()
    # Warm up imports, texture caches and torch kernels so the first size is not penalised.
    bench(64, 2)
    result: dict[str, object] = {
        "benchmark": "simulate",
        "camera": "r5-like",
        "samples": args.samples,
        "render_threads": RenderConfig().threads,
        "cpus": os.cpu_count(),
    }
    for size in args.sizes:
        result[f"{size}x{size}"] = bench(size, args.samples)
    print(json.dumps(result))


if __name__ == "__main__":
    main()
