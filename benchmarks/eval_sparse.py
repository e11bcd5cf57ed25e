"""Held-out sparse accuracy: the shipped network and the geometric baseline on fresh captures.

Renders ``--captures`` r5-like scenes with seeds never used for training (``--seed``, default
90000 + i), runs both sparse methods, and prints ONE JSON line with pooled metrics over the
texture-filtered lenses (and over all lenses), plus RMSE binned by ground-truth depth next to the
camera's 0.1 px disparity yardstick. For a network with an uncertainty channel it also prints the
coverage / accuracy curve over uncertainty thresholds, and both methods at matched coverage (the
network's most certain lenses, as many as the geometric filter keeps). Usage:
``python benchmarks/eval_sparse.py [--captures 6] [--size 512 512] [--samples 16] [--model M]``
(``--model``: a ``model.safetensors`` to score instead of the shipped weights; ``--figure PNG``:
MARE against the kept fraction of lenses for each method's confidence, the network's predicted
uncertainty or texture and the geometric matcher's score).
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from plenodepth.evaluation.figures import sparsification_png
from plenodepth.geometric import geometric_sparse_depth
from plenodepth.io import atomic_write_bytes
from plenodepth.metrics import depth_metrics, sparsification_curve
from plenodepth.simulate import Scene, render_capture
from plenodepth.simulate.dataset import resolve_camera
from plenodepth.sparse.inference import predict, resolve_model
from plenodepth.sparse.train import uncertainty_table

BINS_M = (0.3, 0.5, 0.8, 1.2, 2.0)
KEYS = ("n", "mare", "rmse_cm", "delta1", "bpr")


def binned_rmse(z: np.ndarray, g: np.ndarray) -> list[dict[str, float]]:
    rows = []
    for lo, hi in zip(BINS_M[:-1], BINS_M[1:], strict=True):
        sel = (g >= lo) & (g < hi) & np.isfinite(z)
        rmse = float(np.sqrt(np.mean((z[sel] - g[sel]) ** 2)) * 100) if sel.any() else None
        rows.append({"bin_m": [lo, hi], "n": int(sel.sum()), "rmse_cm": rmse})
    return rows


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--captures", type=int, default=6)
    ap.add_argument("--size", type=int, nargs=2, default=(512, 512))
    ap.add_argument("--samples", type=int, default=16)
    ap.add_argument("--seed", type=int, default=90000)
    ap.add_argument("--model", default=None, help="model.safetensors (default: shipped)")
    ap.add_argument("--figure", default=None, help="write the sparsification plot here (PNG)")
    args = ap.parse_args()
    cam = resolve_camera("r5-like", args.size)
    # The shipped default for this camera (mdn-r5-like), as predict and the pipeline choose it.
    model = resolve_model(args.model, camera=cam)
    pooled: dict[str, dict[str, list[np.ndarray]]] = {}
    for i in range(args.captures):
        seed = args.seed + i
        cap = render_capture(Scene.random(seed, cam), cam, samples=args.samples, seed=seed)
        # The kept rows score what predict gives (textured lenses, pooled by the neighbour
        # consensus); the "every lens" rows and the curves score the network's own reading of
        # every lens, the untextured ones too (the same kept lenses either way).
        geometric = geometric_sparse_depth(cap)
        methods = (
            ("network", predict(cap, model), predict(cap, model, textured_only=False,
                                                     consensus=False)),
            ("geometric", geometric, geometric),
        )  # fmt: skip
        for name, product, sparse in methods:
            g = sparse.gt_at(cap.depth_gt)
            d = pooled.setdefault(name, {"z": [], "zk": [], "g": [], "k": [], "u": [], "t": [],
                                         "c": []})  # fmt: skip
            d["z"].append(sparse.z_m)
            d["zk"].append(product.z_m)
            d["g"].append(g)
            d["k"].append(sparse.kept)
            d["t"].append(sparse.texture >= sparse.info.get("texture_threshold", 0.0))
            if sparse.uncertainty is not None:
                d["u"].append(sparse.uncertainty)
            # Confidence used to rank the lenses: predicted uncertainty, else the score.
            conf = sparse.score if sparse.uncertainty is None else -sparse.uncertainty
            d["c"].append(conf if conf is not None else sparse.texture)
    out: dict[str, object] = {
        "captures": args.captures, "size": list(args.size), "samples": args.samples,
        "seeds": [args.seed, args.seed + args.captures - 1], "model": args.model or "shipped",
    }  # fmt: skip
    for name, d in pooled.items():
        z, zk, g, k = (np.concatenate(d[c]) for c in ("z", "zk", "g", "k"))
        kept = depth_metrics(zk, g, mask=k)
        every = depth_metrics(z, g)
        out[name] = {
            "kept": {key: kept[key] for key in KEYS},
            "all": {key: every[key] for key in KEYS},
            "kept_fraction": float(np.mean(k)),
            "rmse_by_depth_kept": binned_rmse(zk[k], g[k]),
            "sparsification": sparsification_curve(z, g, np.concatenate(d["c"])),
        }
    net, geo = pooled["network"], pooled["geometric"]
    if net["u"]:
        z, g, u = (np.concatenate(net[c]) for c in ("z", "g", "u"))
        # The texture filter applies at every threshold: lenses it drops never count as kept.
        textured_u = np.where(np.concatenate(net["t"]), u, np.inf)
        out["network"]["uncertainty_curve"] = uncertainty_table(z, textured_u, g)
        # Matched coverage: the network's most certain lenses, as many as geometric keeps.
        share = float(np.mean(np.concatenate(geo["k"])))
        matched = sparsification_curve(z, g, -u, fractions=(share,))[0]
        out["network"]["matched_to_geometric_coverage"] = {key: matched[key] for key in KEYS}
    out["yardstick_0p1px_cm"] = [
        {"z_m": z, "err_cm": float(cam.depth_error_from_disparity_error(z) * 100)}
        for z in (0.4, 0.65, 1.0, 1.6)
    ]
    if args.figure:
        curves = {
            f"{name} ({'predicted uncertainty' if pooled[name]['u'] else 'score'})":
                out[name]["sparsification"]  # type: ignore[index]
            for name in pooled
        }  # fmt: skip
        atomic_write_bytes(args.figure, sparsification_png(curves))
    print(json.dumps(out))


if __name__ == "__main__":
    main()
