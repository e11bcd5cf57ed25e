"""Depth-accuracy metrics as reported in the paper's tables, plus a Markdown table renderer.

All inputs are depths in METRES; the centimetre-based metrics convert internally.

Which points are scored
-----------------------
A point is *valid ground truth* when ``gt`` is finite and > 0 and the optional boolean ``mask``
is True there. Of those, a point is *scored* only if ``pred`` is also finite and > 0 there.
Valid-gt points whose prediction is NaN/inf/non-positive are NOT silently dropped: they are
excluded from the error metrics (no error can be computed for them) but counted in
``n_missing``, and ``coverage = n / (n + n_missing)`` reports the fraction of valid-gt points
that had a usable prediction. Always read the error metrics together with ``coverage``: a method
that predicts only easy pixels would otherwise look better than one that predicts all of them.

Metric definitions (p, g = prediction, ground truth over the scored points)
---------------------------------------------------------------------------
``mse_cm2``  mean (p - g)^2, p and g in cm
``rmse_cm``  sqrt(mse_cm2)
``mae_cm``   mean |p - g|, in cm
``mare``     mean |p - g| / g (a fraction; tables show it in %)
``msre_cm``  mean (p - g)^2 / g, p and g in cm (so the unit is cm)
``delta{k}`` fraction of points with max(p/g, g/p) < 1.25**k (strict inequality)
``bpr``      bad-point ratio: fraction with |p - g| / g > ``bpr_threshold``. The paper does not
             state its threshold; ours defaults to 0.05, i.e. 5 % relative error.
``rmse_log`` sqrt mean (ln p - ln g)^2
``silog``    scale-invariant log error (Eigen et al., 2014): 100 * sqrt(mean(d^2) - mean(d)^2),
             d = ln p - ln g
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import TypedDict

import numpy as np
import numpy.typing as npt

__all__ = [
    "DEFAULT_BPR_THRESHOLD",
    "EXTRA_KEYS",
    "LOWER_IS_BETTER",
    "METRIC_KEYS",
    "AggregateMetrics",
    "aggregate_metrics",
    "column_header",
    "depth_metrics",
    "format_table",
    "format_value",
]

DEFAULT_BPR_THRESHOLD = 0.05

#: Column order of the paper's tables.
METRIC_KEYS: tuple[str, ...] = (
    "mse_cm2",
    "rmse_cm",
    "mare",
    "msre_cm",
    "delta1",
    "delta2",
    "delta3",
    "bpr",
)

#: Extra metrics computed alongside the paper's (cheap, and common in the depth literature).
EXTRA_KEYS: tuple[str, ...] = ("mae_cm", "rmse_log", "silog")

#: Direction of improvement for every rate/error key ``depth_metrics`` returns.
LOWER_IS_BETTER: Mapping[str, bool] = {
    "mse_cm2": True,
    "rmse_cm": True,
    "mare": True,
    "msre_cm": True,
    "delta1": False,
    "delta2": False,
    "delta3": False,
    "bpr": True,
    "mae_cm": True,
    "rmse_log": True,
    "silog": True,
    "coverage": False,
}

# Keys that are counts, not per-point averages: averaging them over captures means nothing.
_COUNT_KEYS = ("n", "n_missing")
_VALUE_KEYS: tuple[str, ...] = (*METRIC_KEYS, *EXTRA_KEYS)

_M_TO_CM = 100.0
_DELTA_BASE = 1.25

ArrayLike = npt.ArrayLike


def _select(
    pred: ArrayLike, gt: ArrayLike, mask: ArrayLike | None
) -> tuple[np.ndarray, np.ndarray, int]:
    """Return the scored (pred, gt) values as flat float64 arrays and the missing-pred count."""
    p = np.asarray(pred, dtype=np.float64)
    g = np.asarray(gt, dtype=np.float64)
    if p.shape != g.shape:
        raise ValueError(f"pred shape {p.shape} does not match gt shape {g.shape}")
    valid_gt = np.isfinite(g) & (g > 0)
    if mask is not None:
        m = np.asarray(mask)
        if m.dtype != np.bool_:
            # Refuse 0/255 or float masks rather than guess how to threshold them.
            raise TypeError(f"mask must be a boolean array, got dtype {m.dtype}; use e.g. mask > 0")
        if m.shape != g.shape:
            raise ValueError(f"mask shape {m.shape} does not match gt shape {g.shape}")
        valid_gt &= m
    # NaN compares False with > 0, so this single test also rejects NaN predictions.
    valid_pred = np.isfinite(p) & (p > 0)
    scored = valid_gt & valid_pred
    n_missing = int(np.count_nonzero(valid_gt & ~valid_pred))
    return p[scored], g[scored], n_missing


def _metrics_from_points(
    p: np.ndarray, g: np.ndarray, n_missing: int, bpr_threshold: float
) -> dict[str, float]:
    """Compute all metrics from already-selected, strictly positive, finite points."""
    n = int(p.size)
    n_gt = n + n_missing
    out: dict[str, float] = {
        "n": n,
        "n_missing": n_missing,
        "coverage": n / n_gt if n_gt else math.nan,
    }
    if n == 0:
        out.update(dict.fromkeys(_VALUE_KEYS, math.nan))
        return out

    diff_cm = (p - g) * _M_TO_CM
    g_cm = g * _M_TO_CM
    sq_cm2 = diff_cm * diff_cm
    rel = np.abs(p - g) / g
    ratio = np.maximum(p / g, g / p)
    d = np.log(p) - np.log(g)

    mse = float(np.mean(sq_cm2))
    mean_d = float(np.mean(d))
    mean_d2 = float(np.mean(d * d))
    out.update(
        {
            "mse_cm2": mse,
            "rmse_cm": math.sqrt(mse),
            "mare": float(np.mean(rel)),
            "msre_cm": float(np.mean(sq_cm2 / g_cm)),
            # 1.25**k is exact in binary, so the strict boundary is well defined.
            "delta1": float(np.mean(ratio < _DELTA_BASE)),
            "delta2": float(np.mean(ratio < _DELTA_BASE**2)),
            "delta3": float(np.mean(ratio < _DELTA_BASE**3)),
            "bpr": float(np.mean(rel > bpr_threshold)),
            "mae_cm": float(np.mean(np.abs(diff_cm))),
            "rmse_log": math.sqrt(mean_d2),
            # Rounding can make the variance a hair below zero when all d are equal.
            "silog": 100.0 * math.sqrt(max(mean_d2 - mean_d * mean_d, 0.0)),
        }
    )
    return out


def depth_metrics(
    pred: ArrayLike,
    gt: ArrayLike,
    mask: ArrayLike | None = None,
    bpr_threshold: float = DEFAULT_BPR_THRESHOLD,
) -> dict[str, float]:
    """Score one prediction against ground truth (both in metres, any matching shape).

    Returns ``n``, ``n_missing``, ``coverage`` and the metrics in the module docstring. With no
    scored points the metric values are NaN (``n == 0``); this is not an error.
    """
    p, g, n_missing = _select(pred, gt, mask)
    return _metrics_from_points(p, g, n_missing, bpr_threshold)


def sparsification_curve(
    pred: ArrayLike,
    gt: ArrayLike,
    confidence: ArrayLike,
    fractions: Sequence[float] = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0),
) -> list[dict[str, float]]:
    """Metrics of the most confident points at each kept fraction (higher ``confidence`` first).

    Fractions are of the points with a usable prediction and valid ground truth, so methods that
    keep different sets compare at equal coverage: the way to rank confidence measures.
    """
    p, g, c = (np.asarray(a, dtype=np.float64).ravel() for a in (pred, gt, confidence))
    ok = np.isfinite(p) & (p > 0) & np.isfinite(g) & (g > 0) & np.isfinite(c)
    order = np.flatnonzero(ok)[np.argsort(-c[ok], kind="stable")]
    rows = []
    for f in fractions:
        top = order[: max(1, int(round(f * len(order))))] if len(order) else order
        m = _metrics_from_points(p[top], g[top], 0, DEFAULT_BPR_THRESHOLD)
        rows.append({"fraction": float(f), **{k: m[k] for k in ("n", "mare", "rmse_cm",
                                                                "delta1", "bpr")}})  # fmt: skip
    return rows


class AggregateMetrics(TypedDict):
    """Result of :func:`aggregate_metrics`; see its docstring for what each view means."""

    pooled: dict[str, float]
    per_capture_mean: dict[str, float]
    per_capture: list[dict[str, float]]
    n_captures: int
    n_captures_scored: int


def aggregate_metrics(
    preds: Sequence[ArrayLike],
    gts: Sequence[ArrayLike],
    masks: Sequence[ArrayLike | None] | None = None,
    bpr_threshold: float = DEFAULT_BPR_THRESHOLD,
) -> AggregateMetrics:
    """Score several captures, returning both a pooled and a per-capture-mean view.

    Keys of the result:

    * ``"pooled"``: metrics over the union of all captures' points (every point weighs the
      same, so captures with many points dominate); computed from the concatenated points.
    * ``"per_capture_mean"``: mean over captures of each capture's metric (every capture weighs
      the same). Captures with ``n == 0`` are skipped for the error metrics; ``coverage`` is
      averaged over captures with any valid ground truth, so a capture with no usable
      prediction counts as 0 % coverage instead of vanishing. Counts are not averaged;
      ``n`` and ``n_missing`` here are totals over the captures that were averaged.
    * ``"per_capture"``: the list of each capture's ``depth_metrics`` dict.
    * ``"n_captures"``: number of captures given; ``"n_captures_scored"``: those with n > 0.
    """
    if len(preds) != len(gts):
        raise ValueError(f"got {len(preds)} predictions but {len(gts)} ground truths")
    if masks is None:
        masks = [None] * len(gts)
    elif len(masks) != len(gts):
        raise ValueError(f"got {len(masks)} masks but {len(gts)} ground truths")

    ps: list[np.ndarray] = []
    gs: list[np.ndarray] = []
    per_capture: list[dict[str, float]] = []
    total_missing = 0
    for pred, gt, mask in zip(preds, gts, masks, strict=True):
        p, g, n_missing = _select(pred, gt, mask)
        ps.append(p)
        gs.append(g)
        total_missing += n_missing
        per_capture.append(_metrics_from_points(p, g, n_missing, bpr_threshold))

    empty = np.empty(0, dtype=np.float64)
    pooled = _metrics_from_points(
        np.concatenate(ps) if ps else empty,
        np.concatenate(gs) if gs else empty,
        total_missing,
        bpr_threshold,
    )

    scored = [m for m in per_capture if m["n"] > 0]
    with_gt = [m for m in per_capture if m["n"] + m["n_missing"] > 0]
    mean: dict[str, float] = {
        "n": sum(m["n"] for m in scored),
        "n_missing": sum(m["n_missing"] for m in scored),
        "coverage": float(np.mean([m["coverage"] for m in with_gt])) if with_gt else math.nan,
    }
    for key in _VALUE_KEYS:
        mean[key] = float(np.mean([m[key] for m in scored])) if scored else math.nan

    return AggregateMetrics(
        pooled=pooled,
        per_capture_mean=mean,
        per_capture=per_capture,
        n_captures=len(per_capture),
        n_captures_scored=len(scored),
    )


# key -> (column header, scale applied before printing, decimals)
_COLUMNS: dict[str, tuple[str, float, int]] = {
    "mse_cm2": ("MSE (cm²)", 1.0, 2),
    "rmse_cm": ("RMSE (cm)", 1.0, 2),
    "mare": ("MARE (%)", 100.0, 2),
    "msre_cm": ("MSRE (cm)", 1.0, 2),
    "delta1": ("δ<1.25 (%)", 100.0, 2),
    "delta2": ("δ<1.25² (%)", 100.0, 2),
    "delta3": ("δ<1.25³ (%)", 100.0, 2),
    "bpr": ("BPR", 1.0, 4),
    "mae_cm": ("MAE (cm)", 1.0, 2),
    "rmse_log": ("RMSE log", 1.0, 4),
    "silog": ("SILog", 1.0, 2),
    "coverage": ("Coverage (%)", 100.0, 2),
    "n": ("n", 1.0, 0),
    "n_missing": ("n missing", 1.0, 0),
}


def column_header(key: str) -> str:
    """The table header of a metric key (with its unit)."""
    return _COLUMNS.get(key, (key, 1.0, 4))[0]


def format_value(key: str, value: float) -> str:
    """A metric value as the tables print it (MARE/deltas/coverage in %, ``n/a`` for NaN)."""
    _, scale, decimals = _COLUMNS.get(key, (key, 1.0, 4))
    v = round(float(value) * scale, decimals)
    return f"{v:.{decimals}f}" if math.isfinite(v) else "n/a"


def format_table(
    rows: Mapping[str, Mapping[str, float]],
    keys: Sequence[str] = METRIC_KEYS,
    marks: Mapping[str, Mapping[str, str]] | None = None,
) -> str:
    """Render ``{method: metrics}`` as a Markdown table with the best value per column in bold.

    MARE, deltas and coverage are shown in %, BPR as a fraction with 4 decimals. Bests are
    judged on the printed (rounded) values, so ties are all bold; a column is only marked when
    at least two methods have a finite value, and NaN/missing values print as ``n/a``.
    ``marks[method][key]`` is appended to that cell (e.g. a marker that the method loses to a
    baseline there).
    """
    marks = marks or {}
    names = list(rows)
    header = ["Method"] + [_COLUMNS.get(k, (k, 1.0, 4))[0] for k in keys]
    cells: list[list[str]] = [[name.replace("|", r"\|")] for name in names]

    for key in keys:
        _, scale, decimals = _COLUMNS.get(key, (key, 1.0, 4))
        shown: list[float] = []
        for name in names:
            value = rows[name].get(key, math.nan)
            shown.append(round(float(value) * scale, decimals))
        finite = [v for v in shown if math.isfinite(v)]
        best: float | None = None
        if key in LOWER_IS_BETTER and len(finite) >= 2:
            best = min(finite) if LOWER_IS_BETTER[key] else max(finite)
        for name, row, v in zip(names, cells, shown, strict=True):
            if not math.isfinite(v):
                row.append("n/a")
                continue
            text = f"{v:.{decimals}f}"
            text = f"**{text}**" if best is not None and v == best else text
            row.append(text + marks.get(name, {}).get(key, ""))

    lines = [
        "| " + " | ".join(header) + " |",
        "|" + "|".join(["---"] + ["---:"] * len(keys)) + "|",
    ]
    lines += ["| " + " | ".join(row) + " |" for row in cells]
    return "\n".join(lines)
