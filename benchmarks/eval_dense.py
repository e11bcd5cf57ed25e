"""Held-out dense accuracy: today's dense stage against the dense solver, on fresh captures.

Renders ``--captures`` random r5-like scenes (seeds ``--seed`` + i, default 91000 + i) and
``--rgbd`` placements of the Middlebury Motorcycle RGB-D pair (seeds ``--rgbd-seed`` + i,
default 93000 + i), none used to choose or calibrate anything (the calibration captures are
92000-92011 and 94000-94004, see calibrate_dense.py), runs the shipped network and prints ONE
JSON line: one block per set (``random``, ``rgbd``) and one for the timing, pooled over pixels:

* ``sparse_kept``: MARE / delta1 of the kept lenses and their coverage (share of lenses);
  ``geometric_kept``: the same for the geometric baseline (Table I's competitor);
* ``nn_fill``: a nearest-neighbour fill of the kept lenses (no image guidance);
* ``current``: today's dense stage (guided prior + Theil-Sen, ``--dense align``);
* ``solver`` / ``solver_fused``: the dense solver on the network's points / fused with the
  geometric points (``--dense solver [--dense-evidence fused]``);
* ``solver_every_lens``: the solver on the network run on every lens, the ones below the texture
  threshold included (the pipeline skips those; ``solver_points`` counts both point sets);
* per method ``mare``, ``delta1``, ``edge_mare`` (pixels within 8 px of an exact depth
  discontinuity of depth_gt), ``coverage`` (share of valid GT pixels with a depth);
* ``uncertainty``: the solver's predicted expected error against the measured mean error per
  decile of the prediction, and MARE / coverage when pixels above a limit are masked
  (``--max-dense-uncertainty``);
* ``timing``: the dense stage on one ``--timing-size`` capture (default 2048 x 2048), today's
  (guided prior + alignment) and the solver's, measured in the same process and run.

Usage: ``python benchmarks/eval_dense.py [--captures 6] [--rgbd 3] [--size 768]
[--samples 8] [--cache DIR]`` (``--cache`` keeps the renders for re-runs).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
from _dense_common import (  # noqa: E402
    capture_for,
    edge_band,
    every_lens_sparse,
    nn_fill,
    rel_error,
    solve_points,
)

from plenodepth.dense.fusion import evidence  # noqa: E402
from plenodepth.metrics import depth_metrics  # noqa: E402
from plenodepth.pipeline import Pipeline, PipelineConfig  # noqa: E402

METHODS = ("nn_fill", "current", "solver", "solver_every_lens", "solver_fused")
LIMITS = (0.05, 0.1, 0.15, 0.2, 0.3)


class Pool:
    """Pixel-pooled sums of one method."""

    def __init__(self) -> None:
        self.err = 0.0
        self.n = 0
        self.good = 0
        self.valid_gt = 0
        self.edge_err = 0.0
        self.edge_n = 0
        self.per_capture: list[float] = []

    def add(self, depth: np.ndarray, gt: np.ndarray, band: np.ndarray) -> float:
        err, ok = rel_error(depth, gt)
        ratio = np.maximum(depth[ok] / gt[ok], gt[ok] / depth[ok])
        self.err += float(err[ok].sum())
        self.n += int(ok.sum())
        self.good += int(np.count_nonzero(ratio < 1.25))
        self.valid_gt += int(np.count_nonzero(np.isfinite(gt) & (gt > 0)))
        self.edge_err += float(err[ok & band].sum())
        self.edge_n += int(np.count_nonzero(ok & band))
        mare = float(err[ok].mean())
        self.per_capture.append(round(mare, 4))
        return mare

    def result(self) -> dict[str, object]:
        return {
            "mare": round(self.err / max(self.n, 1), 4),
            "delta1": round(self.good / max(self.n, 1), 4),
            "edge_mare": round(self.edge_err / max(self.edge_n, 1), 4),
            "coverage": round(self.n / max(self.valid_gt, 1), 4),
            "per_capture": self.per_capture,
        }


def evaluate_set(kind: str, seeds: list[int], args: argparse.Namespace) -> dict[str, object]:
    pipe = Pipeline(PipelineConfig(prior="guided", device="cpu"))
    pools = {m: Pool() for m in METHODS}
    zs, gs, geo_z, geo_g = [], [], [], []
    lens_total = lens_kept = geo_kept = points_all = points_textured = 0
    pred_unc, meas_err = [], []
    band_share = []
    for seed in seeds:
        cap = capture_for(kind, seed, args.size, args.samples, args.cache)
        gt = cap.depth_gt
        band = edge_band(gt)
        band_share.append(float(band.mean()))
        shot = pipe.shot(cap)
        sparse = shot.sparse("network")
        sel = sparse.selected()
        zs.append(sel.z_m)
        gs.append(sel.gt_at(gt))
        lens_total += len(sparse)
        lens_kept += sparse.n_kept
        pools["nn_fill"].add(nn_fill(gt.shape, sel.xy, sel.z_m), gt, band)
        pools["current"].add(shot.dense("theil-sen", "network")[0], gt, band)
        sol = shot.solver("network", "sparse")
        pools["solver"].add(sol.depth, gt, band)
        pools["solver_fused"].add(shot.solver("network", "fused").depth, gt, band)
        # The network run on every lens, the untextured ones included (what the pipeline did
        # before it skipped them): the solver on those points, for comparison.
        every = evidence(every_lens_sparse(shot))
        pools["solver_every_lens"].add(solve_points(shot, every).depth, gt, band)
        points_all += len(every)
        points_textured += len(evidence(sparse))
        geo = shot.sparse("geometric").selected()
        geo_z.append(geo.z_m)
        geo_g.append(geo.gt_at(gt))
        geo_kept += len(geo)
        err, ok = rel_error(sol.depth, gt)
        ok &= np.isfinite(sol.uncertainty)
        pred_unc.append(sol.uncertainty[ok])
        meas_err.append(err[ok])
    kept = depth_metrics(np.concatenate(zs), np.concatenate(gs))
    out: dict[str, object] = {
        "set": kind, "seeds": [seeds[0], seeds[-1]], "size": args.size, "samples": args.samples,
        "sparse_kept": {"mare": round(kept["mare"], 4), "delta1": round(kept["delta1"], 4),
                        "coverage": round(lens_kept / max(lens_total, 1), 4)},
        "edge_band_share": round(float(np.mean(band_share)), 4),
        "solver_points": {"every_lens": points_all, "textured": points_textured},
    }  # fmt: skip
    geo_m = depth_metrics(np.concatenate(geo_z), np.concatenate(geo_g))
    out["geometric_kept"] = {"mare": round(geo_m["mare"], 4), "delta1": round(geo_m["delta1"], 4),
                             "coverage": round(geo_kept / max(lens_total, 1), 4)}  # fmt: skip
    out.update({m: pools[m].result() for m in METHODS})
    out["uncertainty"] = uncertainty_check(np.concatenate(pred_unc), np.concatenate(meas_err))
    res: dict = out  # the method blocks, untyped
    s, c, n = res["solver"]["mare"], res["current"]["mare"], res["nn_fill"]["mare"]
    out["targets"] = {
        "solver_over_sparse": round(s / res["sparse_kept"]["mare"], 3),
        "solver_vs_nn_gain": round(1 - s / n, 3),
        "solver_vs_current_gain": round(1 - s / c, 3),
        "edge_solver_over_current": round(
            res["solver"]["edge_mare"] / res["current"]["edge_mare"], 3
        ),
        "every_lens_over_textured": round(res["solver_every_lens"]["mare"] / s, 3),
    }
    return out


def uncertainty_check(pred: np.ndarray, err: np.ndarray) -> dict[str, object]:
    """Predicted against measured mean error per decile, and masking at fixed limits."""
    qs = np.quantile(pred, np.linspace(0, 1, 11))
    bins = []
    for lo, hi in zip(qs[:-1], qs[1:], strict=True):
        sel = (pred >= lo) & (pred <= hi)
        if sel.any():
            bins.append([round(float(pred[sel].mean()), 4), round(float(err[sel].mean()), 4)])
    masked = []
    for limit in LIMITS:
        sel = pred <= limit
        mare = round(float(err[sel].mean()), 4) if sel.any() else None
        masked.append({"max": limit, "coverage": round(float(sel.mean()), 4), "mare": mare})
    return {"predicted_vs_measured": bins, "masked": masked}


def timing(args: argparse.Namespace) -> dict[str, object]:
    """Today's dense stage and the solver on one large capture, in the same process."""
    import cv2

    cap = capture_for("random", args.timing_seed, args.timing_size, 2, args.cache)
    pipe = Pipeline(PipelineConfig(prior="guided", device="cpu"))
    shot = pipe.shot(cap)
    shot.natural("network")  # shared input of both, not timed here
    t = time.perf_counter()
    shot.dense("theil-sen", "network")
    today = time.perf_counter() - t
    t = time.perf_counter()
    shot.solver("network", "sparse")
    solver = time.perf_counter() - t
    return {
        "set": "timing", "size": args.timing_size, "cpu_count": os.cpu_count(),
        "opencv_threads": cv2.getNumThreads(), "current_s": round(today, 3),
        "current_stages_s": {k: round(v, 3) for k, v in shot.seconds.items()
                             if k.startswith(("prior:", "dense:"))},
        "solver_s": round(solver, 3), "solver_info": shot.solver("network", "sparse").info,
    }  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--captures", type=int, default=6)
    ap.add_argument("--seed", type=int, default=91000)
    ap.add_argument("--rgbd", type=int, default=3)
    ap.add_argument("--rgbd-seed", type=int, default=93000)
    ap.add_argument("--size", type=int, default=768)
    ap.add_argument("--samples", type=int, default=8)
    ap.add_argument("--timing-size", type=int, default=2048)
    ap.add_argument("--timing-seed", type=int, default=95000)
    ap.add_argument("--no-timing", action="store_true")
    ap.add_argument("--cache", default=None, help="folder to keep the rendered captures in")
    args = ap.parse_args()
    out: dict[str, object] = {"model": "shipped", "camera": "r5-like"}
    if args.captures:
        out["random"] = evaluate_set("random", [args.seed + i for i in range(args.captures)], args)
    if args.rgbd:
        out["rgbd"] = evaluate_set("rgbd", [args.rgbd_seed + i for i in range(args.rgbd)], args)
    if not args.no_timing:
        out["timing"] = timing(args)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
