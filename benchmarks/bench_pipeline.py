"""Per-stage times of the single-shot pipeline on one simulated r5-like capture.

Prints ONE JSON line: the capture size, the render time, and ``report["timings_s"]`` of
``run_pipeline`` (demosaic + stacks, sparse network, natural image, prior, alignment, total) for
the shipped model with the guided prior (no weights needed).
Usage: ``python benchmarks/bench_pipeline.py [--size 2048 2048] [--samples 16] [--seed 7]``.
"""

from __future__ import annotations

import argparse
import json
import time

from plenodepth.pipeline import PipelineConfig, run_pipeline
from plenodepth.simulate import Scene, render_capture
from plenodepth.simulate.dataset import resolve_camera


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--size", type=int, nargs=2, default=(2048, 2048))
    ap.add_argument("--samples", type=int, default=16)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--prior", default="guided")
    args = ap.parse_args()
    cam = resolve_camera("r5-like", args.size)
    t = time.perf_counter()
    capture = render_capture(Scene.random(args.seed, cam), cam, samples=args.samples,
                             seed=args.seed)  # fmt: skip
    render_s = time.perf_counter() - t
    result = run_pipeline(capture, PipelineConfig(prior=args.prior, device="cpu"))
    m = result.metrics or {}
    print(json.dumps({
        "size": list(args.size), "render_s": round(render_s, 2), "timings_s": result.timings,
        "lenses": len(result.sparse), "kept": result.sparse.n_kept,
        "sparse_mare": m.get("sparse_kept", {}).get("mare"),
        "dense_mare": m.get("dense", {}).get("mare"),
    }))  # fmt: skip


if __name__ == "__main__":
    main()
