"""Cost of the sparse stage's options on one full shot: the network alone, with mirror
test-time augmentation, and the neighbour consensus.

Renders (or reads from ``--cache``) a 2048 x 2048 r5-like capture, then times, fastest of
``--repeats`` runs each in the same process: the network stage (``Shot.lens_readings``: stacks
already built), the same with ``mirror_tta``, and ``neighbour_consensus`` on its output. Prints
ONE JSON line with the seconds, the TTA / plain ratio and the textured lens count.
Usage: ``python benchmarks/bench_sparse_options.py [--size 2048] [--repeats 3] [--cache DIR]``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from plenodepth.capture import load_capture
from plenodepth.pipeline import Pipeline, PipelineConfig
from plenodepth.simulate import Scene, render_capture
from plenodepth.simulate.dataset import resolve_camera
from plenodepth.sparse.consensus import neighbour_consensus


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--size", type=int, default=2048)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seed", type=int, default=95000)
    ap.add_argument("--cache", default=None, help="folder to keep the rendered capture in")
    args = ap.parse_args()
    folder = Path(args.cache) / f"r5_{args.size}_{args.seed}" if args.cache else None
    if folder is not None and (folder / "capture.json").is_file():
        cap = load_capture(folder)
    else:
        cam = resolve_camera("r5-like", (args.size, args.size))
        cap = render_capture(Scene.random(args.seed, cam), cam, samples=2, seed=args.seed)
        if folder is not None:
            cap.write(folder)
    out: dict[str, object] = {"size": args.size, "threads": torch.get_num_threads()}
    times: dict[bool, float] = {}
    for tta in (False, True):
        pipe = Pipeline(PipelineConfig(mirror_tta=tta, device="cpu"))
        best = float("inf")
        for _ in range(args.repeats):
            shot = pipe.shot(cap)
            shot.stacks(pipe.model("main", cap)[0].config.rings)  # not timed: the same for both
            t = time.perf_counter()
            readings = shot.lens_readings()
            best = min(best, time.perf_counter() - t)
        times[tta] = best
        out["network_tta_s" if tta else "network_s"] = round(best, 4)
    t_best = float("inf")
    for _ in range(args.repeats):
        t = time.perf_counter()
        neighbour_consensus(readings, cap.grid, camera=cap.camera)
        t_best = min(t_best, time.perf_counter() - t)
    out["consensus_s"] = round(t_best, 4)
    out["textured_lenses"] = int(np.isfinite(readings.z_m).sum())
    out["tta_ratio"] = round(times[True] / times[False], 3)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
