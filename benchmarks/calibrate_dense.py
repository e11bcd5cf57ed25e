"""The calibration tables of plenodepth.dense.fusion and plenodepth.dense.uncertainty.

Runs the shipped network and the geometric baseline on the calibration captures (random r5-like
scenes, seeds 92000-92011, and Motorcycle RGB-D placements, seeds 94000-94004, 768 x 768, 8 rays
per pixel; eval_dense.py never uses these seeds) and prints ONE JSON line with

* ``network``: mean absolute relative error per decile of the predicted uncertainty (all lenses
  with a depth) at each decile's median: ``NETWORK_PREDICTED`` / ``NETWORK_ERROR``;
* ``geometric``: the same per octile of the matching score (kept lenses):
  ``GEOMETRIC_SCORE`` / ``GEOMETRIC_ERROR``;
* ``dense``: the solver's raw score against the pixel error per decile, made non-decreasing:
  ``SCORE_TABLE`` / ``ERROR_TABLE``.

The numbers in the code are this script's output, rounded. Usage:
``python benchmarks/calibrate_dense.py [--cache DIR] [--stage sparse|dense|all]``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
from _dense_common import capture_for, rel_error  # noqa: E402

from plenodepth.pipeline import Pipeline, PipelineConfig  # noqa: E402

CALIBRATION = [("random", s) for s in range(92000, 92012)]
CALIBRATION += [("rgbd", s) for s in range(94000, 94005)]


def binned(x: np.ndarray, err: np.ndarray, n_bins: int, monotone: bool) -> dict[str, list]:
    qs = np.quantile(x, np.linspace(0, 1, n_bins + 1))
    centres, errors = [], []
    for lo, hi in zip(qs[:-1], qs[1:], strict=True):
        sel = (x >= lo) & (x <= hi)
        centres.append(round(float(np.median(x[sel])), 4))
        errors.append(round(float(err[sel].mean()), 4))
    if monotone:
        errors = list(np.maximum.accumulate(errors))
    return {"x": centres, "mean_error": errors}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--cache", default=None)
    ap.add_argument("--stage", default="all", choices=("sparse", "dense", "all"))
    ap.add_argument("--size", type=int, default=768)
    ap.add_argument("--samples", type=int, default=8)
    args = ap.parse_args()
    pipe = Pipeline(PipelineConfig(prior="guided", device="cpu"))
    net_u, net_e, geo_s, geo_e, score, pix_e = [], [], [], [], [], []
    for kind, seed in CALIBRATION:
        cap = capture_for(kind, seed, args.size, args.samples, args.cache)
        gt = cap.depth_gt
        shot = pipe.shot(cap)
        if args.stage in ("sparse", "all"):
            net = shot.sparse("network")
            g = net.gt_at(gt)
            ok = np.isfinite(net.z_m) & np.isfinite(g) & (g > 0)
            net_u.append(net.uncertainty[ok])
            net_e.append(np.abs(net.z_m[ok] - g[ok]) / g[ok])
            geo = shot.sparse("geometric")
            g = geo.gt_at(gt)
            ok = geo.kept & np.isfinite(geo.z_m) & np.isfinite(g) & (g > 0)
            geo_s.append(geo.score[ok])
            geo_e.append(np.abs(geo.z_m[ok] - g[ok]) / g[ok])
        if args.stage in ("dense", "all"):
            sol = shot.solver("network", "sparse")
            err, ok = rel_error(sol.depth, gt)
            score.append(sol.score[ok])
            pix_e.append(err[ok])
    out: dict[str, object] = {"captures": [f"{k}:{s}" for k, s in CALIBRATION]}
    if net_u:
        out["network"] = binned(np.concatenate(net_u), np.concatenate(net_e), 10, False)
        out["geometric"] = binned(np.concatenate(geo_s), np.concatenate(geo_e), 8, False)
    if score:
        out["dense"] = binned(np.concatenate(score), np.concatenate(pix_e), 10, True)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
