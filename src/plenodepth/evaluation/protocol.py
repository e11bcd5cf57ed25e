"""Score named methods over capture folders: the paper's protocol, pooled and per capture.

Sparse methods are scored at their own points against the natural-frame ground truth read at
the lens centres (nearest pixel, :func:`plenodepth.sparse_depth.depth_at`, as
``SparseDepth.gt_at``); points a method filtered out count as missing (``coverage``). Dense
methods are scored at every pixel with valid ground truth. Both views of
:func:`plenodepth.metrics.aggregate_metrics` are kept: pooled over all points, and the mean of
the per-capture values.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from tqdm import tqdm

from ..capture import ground_truth, load_capture
from ..metrics import AggregateMetrics, aggregate_metrics
from ..sparse_depth import depth_at
from .methods import CaptureContext, Method, SharedResources

#: Ground-truth depth bins (m) of the error-versus-depth plot; the simulator's scenes span
#: 0.3-2 m.
DEPTH_BINS_M: tuple[float, ...] = (0.3, 0.4, 0.5, 0.65, 0.8, 1.0, 1.2, 1.5, 2.0, 2.5)


@dataclass(frozen=True)
class MethodScore:
    """Scores of one method over all captures."""

    name: str
    label: str
    kind: str
    role: str
    note: str
    metrics: AggregateMetrics
    seconds: list[float]
    error_by_depth: list[dict[str, Any]]

    @property
    def seconds_mean(self) -> float:
        return float(np.mean(self.seconds)) if self.seconds else float("nan")


@dataclass(frozen=True, eq=False)
class EvaluationResult:
    """Everything :func:`evaluate_captures` measured (``qualitative``: arrays for the figure)."""

    captures: list[str]
    gt_source: str
    scores: dict[str, MethodScore]
    prior_name: str
    yardstick: list[dict[str, float]]
    notes: list[str] = field(default_factory=list)
    qualitative: dict[str, Any] | None = None
    stage_seconds: dict[str, float] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        """JSON-ready summary (no arrays)."""
        return {
            "captures": self.captures,
            "gt_source": self.gt_source,
            "prior": self.prior_name,
            "notes": self.notes,
            "yardstick_0p1px": self.yardstick,
            "stage_seconds_total": self.stage_seconds,
            "methods": {
                name: {
                    "label": s.label,
                    "kind": s.kind,
                    "role": s.role,
                    "note": s.note,
                    "pooled": s.metrics["pooled"],
                    "per_capture_mean": s.metrics["per_capture_mean"],
                    "per_capture": [
                        {"capture": c, **m}
                        for c, m in zip(self.captures, s.metrics["per_capture"], strict=True)
                    ],
                    "seconds_per_capture": s.seconds,
                    "seconds_mean": s.seconds_mean,
                    "error_by_depth": s.error_by_depth,
                }
                for name, s in self.scores.items()
            },
        }


def score_points(pred: Any, gt: NDArray[np.float32]) -> tuple[NDArray, NDArray]:
    """Flat ``(pred, gt)`` arrays to score: sparse at its points, dense at every pixel."""
    if pred.kind == "sparse":
        return np.asarray(pred.depth, np.float32), depth_at(gt, pred.xy)
    if pred.depth.shape != gt.shape:
        raise ValueError(f"dense prediction {pred.depth.shape} does not match gt {gt.shape}")
    return np.asarray(pred.depth, np.float32).ravel(), gt.ravel()


def error_by_depth(
    p: NDArray, g: NDArray, edges: Sequence[float] = DEPTH_BINS_M
) -> list[dict[str, Any]]:
    """RMSE and MAE (cm) of the scored points binned by ground-truth depth."""
    ok = np.isfinite(p) & (p > 0) & np.isfinite(g) & (g > 0)
    p, g = p[ok].astype(np.float64), g[ok].astype(np.float64)
    idx = np.digitize(g, edges) - 1
    rows = []
    for b in range(len(edges) - 1):
        sel = idx == b
        n = int(np.count_nonzero(sel))
        err = (p[sel] - g[sel]) * 100.0
        rows.append(
            {
                "bin_m": [edges[b], edges[b + 1]],
                "n": n,
                "rmse_cm": float(np.sqrt(np.mean(err * err))) if n else None,
                "mae_cm": float(np.mean(np.abs(err))) if n else None,
            }
        )
    return rows


def yardstick(camera: Any, edges: Sequence[float] = DEPTH_BINS_M) -> list[dict[str, float]]:
    """Depth error of a 0.1 px disparity error at one and two micro-image pitches."""
    if camera is None:
        return []
    z = np.linspace(edges[0], edges[-1], 50)
    one = camera.depth_error_from_disparity_error(z, 0.1)
    two = camera.depth_error_from_disparity_error(z, 0.1, 2 * camera.micro_image_pitch_px)
    return [
        {"z_m": float(a), "err_1pitch_cm": float(b * 100), "err_2pitch_cm": float(c * 100)}
        for a, b, c in zip(z, one, two, strict=True)
    ]


def evaluate_captures(
    paths: Sequence[str | os.PathLike[str]],
    methods: Mapping[str, Method],
    shared: SharedResources,
    gt_source: str = "exact",
    progress: bool = True,
    qualitative_index: int = 0,
) -> EvaluationResult:
    """Run every method on every capture and score it (see module docs)."""
    per: dict[str, dict[str, list[Any]]] = {n: {"p": [], "g": [], "s": []} for n in methods}
    names: list[str] = []
    stage_seconds: dict[str, float] = {}
    qualitative: dict[str, Any] | None = None
    camera = None
    bar = tqdm(list(paths), desc="evaluate", unit="capture", disable=not progress)
    for i, path in enumerate(bar):
        capture = load_capture(path)
        gt = ground_truth(capture, gt_source)
        camera = camera or capture.camera
        ctx = CaptureContext(capture, gt, shared, Path(path).name)
        names.append(ctx.name)
        preds = {}
        for name, method in methods.items():
            bar.set_postfix_str(f"{ctx.name} {name}")
            pred = method.run(ctx)
            p, g = score_points(pred, gt)
            per[name]["p"].append(p)
            per[name]["g"].append(g)
            per[name]["s"].append(pred.seconds)
            preds[name] = pred
        for k, v in ctx.seconds.items():
            stage_seconds[k] = round(stage_seconds.get(k, 0.0) + v, 4)
        if i == qualitative_index:
            qualitative = _qualitative(ctx, preds)
        del ctx, preds, capture
    scores = {}
    for name, method in methods.items():
        d = per[name]
        agg = aggregate_metrics(d["p"], d["g"])
        binned = error_by_depth(np.concatenate(d["p"]), np.concatenate(d["g"])) if d["p"] else []
        scores[name] = MethodScore(
            name=name,
            label=method.label,
            kind=method.kind,
            role=method.role,
            note=method.note,
            metrics=agg,
            seconds=[round(s, 4) for s in d["s"]],
            error_by_depth=binned,
        )
    prior_name = getattr(shared._prior, "name", "") if shared._prior is not None else ""
    return EvaluationResult(
        captures=names,
        gt_source=gt_source,
        scores=scores,
        prior_name=prior_name,
        yardstick=yardstick(camera),
        notes=list(dict.fromkeys(shared.notes)),
        qualitative=qualitative,
        stage_seconds=stage_seconds,
    )


def _qualitative(ctx: CaptureContext, preds: Mapping[str, Any]) -> dict[str, Any]:
    """Arrays of one capture for the qualitative figure (only what was computed anyway)."""
    q: dict[str, Any] = {"name": ctx.name, "gt": ctx.gt}
    if "demosaic" in ctx._cache:
        q["raw"] = ctx.image()
    if "natural:network" in ctx._cache:
        q["natural"] = ctx.natural("network")
    elif ctx.capture.natural is not None:
        q["natural"] = ctx.capture.natural
    if "prior-median" in preds:
        q["prior"] = preds["prior-median"].depth
    dense = next(
        (n for n in ("dense-solver", "dense-theil-sen", *preds)
         if n.startswith("dense-") and n in preds), None,
    )  # fmt: skip
    if dense is not None:
        q["dense"] = preds[dense].depth
        q["dense_name"] = dense
    if "network" in preds:
        p = preds["network"]
        ok = np.isfinite(p.depth)
        q["sparse_xy"], q["sparse_z"] = p.xy[ok], p.depth[ok]
    return q
