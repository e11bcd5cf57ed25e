"""Microlens Depth Network inference speed: stacks per second on this machine.

Prints ONE JSON line: for each preset, stacks/s at the best of several batch sizes (inference
mode, float32, the shipped model's widths for "cpu", "shipped" the shipped weights themselves
(per-stack input standardisation and the uncertainty channel included), and "cpu+sweep" with the
plane-sweep front end), parameters, MFLOPs per stack and the paper's
V100 figure (84,650 stacks in 10.54 min = 134 stacks/s) for scale.
Usage: ``python benchmarks/bench_sparse.py [--stacks 8192] [--threads N] [--device cpu|cuda]``.
"""

from __future__ import annotations

import argparse
import json
import time

import torch

from plenodepth.grid import MicrolensGrid
from plenodepth.optics import Camera
from plenodepth.sparse.inference import resolve_model
from plenodepth.sparse.model import MicrolensDepthNet, ModelConfig, describe
from plenodepth.sparse.sweep_features import sweep_geometry

PAPER_STACKS_PER_S = 84650 / (10.54 * 60)


def stacks_per_s(net: MicrolensDepthNet, x: torch.Tensor, batch: int, repeats: int = 3) -> float:
    best = float("inf")
    with torch.inference_mode():
        net.centre_prediction(x[:batch])  # warm-up (oneDNN picks kernels per shape)
        for _ in range(repeats):
            if x.is_cuda:
                torch.cuda.synchronize()
            t = time.perf_counter()
            for s in range(0, len(x), batch):
                net.centre_prediction(x[s : s + batch])  # depth and, if any, uncertainty
            if x.is_cuda:
                torch.cuda.synchronize()
            best = min(best, time.perf_counter() - t)
    return len(x) / best


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--stacks", type=int, default=8192)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    out: dict[str, object] = {"device": args.device, "threads": torch.get_num_threads(),
                              "paper_v100_stacks_per_s": round(PAPER_STACKS_PER_S, 1)}  # fmt: skip
    x = torch.rand(args.stacks, 21, 23, 23, device=args.device)
    grid = MicrolensGrid.for_camera(Camera.preset("r5-like"))
    offsets, factors = sweep_geometry(grid, Camera.preset("r5-like"), 1, 24)
    configs = {
        "cpu": ModelConfig.preset("cpu"),
        "shipped": resolve_model(None)[0].config,
        "paper": ModelConfig.preset("paper"),
        # The plane-sweep front end (beyond the paper) on the cpu widths.
        "cpu+sweep": ModelConfig.preset("cpu", front_end="sweep", sweep_offsets_px=offsets,
                                        sweep_factors=factors),
    }  # fmt: skip
    for preset, config in configs.items():
        net = MicrolensDepthNet(config).eval().to(args.device)
        rates = {b: stacks_per_s(net, x, b) for b in (256, 1024, 4096)}
        best_batch = max(rates, key=rates.get)
        d = describe(net)
        out[preset] = {
            "stacks_per_s": round(rates[best_batch], 1),
            "batch": best_batch,
            "parameters": d["parameters"],
            "mflops_per_stack": d["mflops_per_stack"],
        }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
