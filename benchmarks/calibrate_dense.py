"""The calibration tables of plenodepth.dense.fusion and plenodepth.dense.uncertainty.

Runs the shipped network and the geometric baseline on the calibration captures (random r5-like
scenes, seeds 92000-92011, and Motorcycle RGB-D placements, seeds 94000-94004, 768 x 768, 8 rays
per pixel; eval_dense.py never uses these seeds) and prints ONE JSON line with

* ``network``: mean absolute relative error per decile of the predicted uncertainty (all lenses
  with a depth) at each decile's median: ``NETWORK_PREDICTED`` / ``NETWORK_ERROR``;
* ``geometric``: the same per octile of the matching score (kept lenses):
  ``GEOMETRIC_SCORE`` / ``GEOMETRIC_ERROR``;
* ``dense``: the solver's raw score against the pixel error per decile, made non-decreasing:
  ``SCORE_TABLE`` / ``ERROR_TABLE``;
* ``breakdown`` (``--stage breakdown`` only): where the solver's error comes from, per set
  (``random``, ``rgbd``). ``where``: pixel share, MARE, mean signed relative error and share of
  the error of pixel classes (distance to the nearest kept lens in pitches, distance to an
  exact depth discontinuity, ground-truth depth, local lightness contrast, the image border,
  gross errors); ``oracles``: the solver's MARE / delta1 / edge MARE when parts of its input are
  replaced by the truth (exact depth at every lens, at the textured or kept lenses only, at
  the kept or the other lenses with the network's values elsewhere; the true error as sigma;
  the simulator's noise-free ``natural.png`` as the guide), and with the network run on every
  lens (the pipeline skips those below the texture threshold).

The numbers in the code are this script's output, rounded. Usage:
``python benchmarks/calibrate_dense.py [--cache DIR] [--stage sparse|dense|all|breakdown]``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
from _dense_common import (  # noqa: E402
    capture_for,
    edge_band,
    every_lens_sparse,
    rel_error,
    solve_points,
)

from plenodepth.dense.fusion import Evidence, evidence  # noqa: E402
from plenodepth.dense.solver import densify  # noqa: E402
from plenodepth.pipeline import Pipeline, PipelineConfig, Shot  # noqa: E402
from plenodepth.sparse_depth import depth_at  # noqa: E402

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


class Tally:
    """Pixel-pooled error sums per named class (``where``) or per oracle run."""

    def __init__(self) -> None:
        self.sums: dict[str, np.ndarray] = {}

    def add(self, name: str, err: np.ndarray, signed: np.ndarray, sel: np.ndarray,
            band: np.ndarray | None = None) -> None:  # fmt: skip
        row = self.sums.setdefault(name, np.zeros(6))
        row[:3] += (np.count_nonzero(sel), err[sel].sum(), signed[sel].sum())
        # delta1: max(d / g, g / d) < 1.25, i.e. -0.2 < (d - g) / g < 0.25.
        row[3] += np.count_nonzero(sel & (signed > -0.2) & (signed < 0.25))
        if band is not None:
            row[4:] += (np.count_nonzero(sel & band), err[sel & band].sum())

    def where(self) -> dict[str, dict[str, float]]:
        n_all, e_all = self.sums["all"][:2]
        return {k: {"share": round(v[0] / n_all, 4), "mare": round(v[1] / max(v[0], 1), 4),
                    "bias": round(v[2] / max(v[0], 1), 4), "error_share": round(v[1] / e_all, 4)}
                for k, v in self.sums.items()}  # fmt: skip

    def oracles(self) -> dict[str, dict[str, float]]:
        return {k: {"mare": round(v[1] / v[0], 4), "delta1": round(v[3] / v[0], 4),
                    "edge_mare": round(v[5] / max(v[4], 1), 4)}
                for k, v in self.sums.items()}  # fmt: skip


def _signed(depth: np.ndarray, gt: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    err, ok = rel_error(depth, gt)
    signed = np.zeros_like(err)
    signed[ok] = (depth[ok] - gt[ok]) / gt[ok]
    return err, signed, ok


def breakdown_capture(shot: Shot, where: Tally, oracles: Tally) -> None:
    """Add one capture to the ``where`` classes and the ``oracles`` runs (see the module notes)."""
    import cv2
    from scipy.spatial import cKDTree

    cap = shot.capture
    gt = cap.depth_gt
    h, w = gt.shape
    pitch = float(cap.grid.pitch_px)
    sparse = shot.sparse("network")
    sol = shot.solver("network", "sparse")
    err, signed, ok = _signed(sol.depth, gt)
    # Pixel classes.
    yy, xx = np.mgrid[0:h, 0:w]
    kept = sparse.kept & np.isfinite(sparse.z_m)
    d_kept = cKDTree(sparse.xy[kept]).query(np.c_[xx.ravel(), yy.ravel()])[0].reshape(h, w)
    d_kept /= pitch
    jump = edge_band(gt, px=0.5)
    d_jump = cv2.distanceTransform((~jump).astype(np.uint8), cv2.DIST_L2, 5)
    light = cv2.cvtColor(shot.natural("network"), cv2.COLOR_RGB2LAB)[..., 0].astype(np.float32)
    k = int(round(pitch / 2)) | 1  # local contrast over about half a lens
    mean = cv2.blur(light, (k, k))
    contrast = np.sqrt(np.maximum(cv2.blur(light * light, (k, k)) - mean * mean, 0.0))
    border = np.ones((h, w), bool)
    b = int(round(2 * pitch))
    border[b:-b, b:-b] = False
    classes = {"all": ok}
    for lo, hi in ((0, 0.5), (0.5, 1), (1, 2), (2, 4), (4, np.inf)):
        classes[f"kept lens {lo}-{hi} pitches"] = ok & (d_kept >= lo) & (d_kept < hi)
    for lo, hi in ((0, 2), (2, 4), (4, 8), (8, np.inf)):
        classes[f"discontinuity {lo}-{hi} px"] = ok & (d_jump >= lo) & (d_jump < hi)
    g = np.where(ok, gt, np.nan)
    for lo, hi in ((0, 0.6), (0.6, 1.0), (1.0, 1.6), (1.6, 2.5), (2.5, np.inf)):
        classes[f"depth {lo}-{hi} m"] = ok & (g >= lo) & (g < hi)
    for lo, hi in ((0, 2), (2, 5), (5, 10), (10, np.inf)):
        classes[f"contrast {lo}-{hi}"] = ok & (contrast >= lo) & (contrast < hi)
    classes["border 2 pitches"] = ok & border
    classes["gross (error > 50 %)"] = ok & (err > 0.5)
    for name, sel in classes.items():
        where.add(name, err, signed, sel)
    # Oracles: the same solver with parts of its input replaced by the truth, at every lens's
    # position (the network run on every lens, the untextured ones included).
    band = edge_band(gt)
    every = every_lens_sparse(shot)
    pts = evidence(every)
    truth = depth_at(gt, pts.xy).astype(np.float64)
    has = np.isfinite(truth) & (truth > 0)
    row = np.flatnonzero(np.isfinite(every.z_m) & (every.z_m > 0))  # evidence rows
    is_kept = every.kept[row]
    is_textured = every.texture[row] >= float(every.info["texture_threshold"])

    def with_truth(where_true: np.ndarray, keep: np.ndarray | None = None,
                   sigma: np.ndarray | None = None) -> Evidence:  # fmt: skip
        sel = has if keep is None else has & keep
        z = np.where(where_true, truth, pts.z_m)
        s = pts.sigma if sigma is None else sigma
        return Evidence(xy=pts.xy[sel], z_m=z[sel], sigma=s[sel], lens_index=pts.lens_index[sel],
                        source=pts.source[sel])  # fmt: skip

    runs = {
        "solver (the pipeline's: textured lenses)": sol.depth,
        "network on every lens": solve_points(shot, pts).depth,
        "exact at every lens": solve_points(shot, with_truth(has)).depth,
        "exact at textured lenses only": solve_points(shot, with_truth(has, is_textured)).depth,
        "exact at kept lenses only": solve_points(shot, with_truth(has, is_kept)).depth,
        "exact at kept, network elsewhere": solve_points(shot, with_truth(is_kept)).depth,
        "network at kept, exact elsewhere": solve_points(shot, with_truth(~is_kept)).depth,
        "true error as sigma": solve_points(shot, with_truth(
            np.zeros(len(pts), bool), sigma=np.maximum(np.abs(pts.z_m - truth) / truth, 0.01)
        )).depth,
    }  # fmt: skip
    if cap.natural is not None:  # the simulator's noise-free total-focus image as the guide
        runs["reference natural image as guide"] = densify(
            cap.natural, pts.xy, pts.z_m, pts.sigma, cap.grid.pitch_px,
            min_inv_depth=1.0 / shot.pipeline.config.max_range_m,
        ).depth  # fmt: skip
    for name, depth in runs.items():
        e, sg, o = _signed(depth, gt)
        oracles.add(name, e, sg, o, band)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--cache", default=None)
    ap.add_argument("--stage", default="all", choices=("sparse", "dense", "all", "breakdown"))
    ap.add_argument("--size", type=int, default=768)
    ap.add_argument("--samples", type=int, default=8)
    args = ap.parse_args()
    pipe = Pipeline(PipelineConfig(prior="guided", device="cpu"))
    net_u, net_e, geo_s, geo_e, score, pix_e = [], [], [], [], [], []
    tallies: dict[str, tuple[Tally, Tally]] = {}
    for kind, seed in CALIBRATION:
        cap = capture_for(kind, seed, args.size, args.samples, args.cache)
        gt = cap.depth_gt
        shot = pipe.shot(cap)
        if args.stage == "breakdown":
            breakdown_capture(shot, *tallies.setdefault(kind, (Tally(), Tally())))
            continue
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
    if tallies:
        out["breakdown"] = {k: {"where": wh.where(), "oracles": orc.oracles()}
                            for k, (wh, orc) in tallies.items()}  # fmt: skip
    print(json.dumps(out))


if __name__ == "__main__":
    main()
