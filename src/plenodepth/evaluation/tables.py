"""Table I / Table II in Markdown, both views labelled, losses to baselines marked and spelled out.

Markers in a cell of one of our rows: ``†`` the row is worse there than a baseline (random or
geometric); ``‡`` it is worse than the prior scaled with ground truth (an oracle that no
single-shot method can use). Below each table a plain-language list names every such loss.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from ..metrics import LOWER_IS_BETTER, METRIC_KEYS, column_header, format_table, format_value
from .protocol import EvaluationResult, MethodScore

#: Columns of both tables: the paper's metrics plus coverage (sparse methods differ in it).
TABLE_KEYS: tuple[str, ...] = (*METRIC_KEYS, "coverage")

VIEWS: dict[str, str] = {
    "pooled": "pooled over all scored points of the test captures",
    "per_capture_mean": "mean of the per-capture values",
}

BASELINE_MARK = "†"
ORACLE_MARK = "‡"


def _worse(key: str, ours: float, other: float) -> bool:
    if not (math.isfinite(ours) and math.isfinite(other)):
        return False
    # Compare the printed values: a difference the table cannot show is not a loss.
    a, b = float(format_value(key, ours)), float(format_value(key, other))
    return a > b if LOWER_IS_BETTER[key] else a < b


def find_losses(
    scores: dict[str, MethodScore], names: Sequence[str], view: str
) -> dict[str, dict[str, list[str]]]:
    """``{our method: {metric: [baseline names it loses to]}}`` over the paper's metrics."""
    others = [s for s in scores.values() if s.role in ("baseline", "oracle")]
    out: dict[str, dict[str, list[str]]] = {}
    for name in names:
        s = scores.get(name)
        if s is None or s.role != "ours":
            continue
        m = s.metrics[view]  # type: ignore[literal-required]
        for key in METRIC_KEYS:
            lost = [o.name for o in others if _worse(key, m[key], o.metrics[view][key])]  # type: ignore[literal-required]
            if lost:
                out.setdefault(name, {})[key] = lost
    return out


def table(result: EvaluationResult, names: Sequence[str], view: str) -> str:
    """One Markdown table of ``names`` (those present) in ``view``, with loss markers."""
    present = [n for n in names if n in result.scores]
    rows, marks = {}, {}
    losses = find_losses(result.scores, present, view)
    for n in present:
        s = result.scores[n]
        rows[s.label] = s.metrics[view]  # type: ignore[literal-required]
        cell: dict[str, str] = {}
        for key, lost in losses.get(n, {}).items():
            roles = {result.scores[o].role for o in lost}
            cell[key] = (BASELINE_MARK if "baseline" in roles else "") + (
                ORACLE_MARK if "oracle" in roles else ""
            )
        marks[s.label] = cell
    return format_table(rows, TABLE_KEYS, marks)


def loss_lines(
    result: EvaluationResult, names: Sequence[str], view: str, oracle: bool = True
) -> list[str]:
    """One plain-language line per our method that loses: to whom, on what, by how much."""
    lines = []
    for name, per_key in find_losses(result.scores, names, view).items():
        s = result.scores[name]
        by_other: dict[str, list[str]] = {}
        for key, lost in per_key.items():
            for o in lost:
                if oracle or result.scores[o].role != "oracle":
                    by_other.setdefault(o, []).append(key)
        parts = []
        for o, keys in by_other.items():
            other = result.scores[o]
            what = ", ".join(
                f"{column_header(k)} {format_value(k, s.metrics[view][k])} vs "  # type: ignore[literal-required]
                f"{format_value(k, other.metrics[view][k])}"  # type: ignore[literal-required]
                for k in keys
            )
            who = f"the oracle *{other.label}*" if other.role == "oracle" else f"*{other.label}*"
            parts.append(f"{who} on {what}")
        if parts:
            lines.append(f"- **{s.label}** is worse than " + "; than ".join(parts) + ".")
    return lines


def table_section(
    result: EvaluationResult,
    title: str,
    names: Sequence[str],
    intro: str = "",
    oracle_losses: bool = True,
) -> list[str]:
    """A table in both views, each followed by its list of losses."""
    out = [f"## {title}", ""]
    if intro:
        out += [intro, ""]
    for view, words in VIEWS.items():
        out += [f"### {title.split(':')[0]}, {words}", "", table(result, names, view), ""]
        lost = loss_lines(result, names, view, oracle_losses)
        if lost:
            out += ["Where our methods lose (this view):", "", *lost, ""]
        else:
            out += ["Our methods beat every baseline on every metric in this view.", ""]
    return out


def legend(result: EvaluationResult) -> list[str]:
    prior = result.prior_name or "prior"
    lines = [
        "Legend: **bold** best in the column; "
        f"{BASELINE_MARK} our method is worse there than a baseline (random or geometric); "
        f"{ORACLE_MARK} worse than the prior scaled with ground truth (an oracle). MSE cm², "
        "RMSE cm, MARE %, MSRE cm, δ (strict `max(p/g, g/p) < 1.25^k`) %, BPR = share of points "
        "with relative error > 5 %, coverage = share of valid-ground-truth points the method "
        "gave a depth for. Sparse rows are scored at their own (kept) lens centres, dense rows "
        "at every pixel with valid ground truth, so sparse and dense rows are not over the "
        "same points.",
    ]
    if prior == "guided":
        lines += [
            "",
            "The prior is the **guided prior** (Depth Anything weights are not available "
            "offline): an edge-aware densification of the network's own sparse points, not a "
            "monocular model. Its 'alone, median-scaled' row therefore already contains the "
            "network's metric information; it is not the paper's Depth Anything row. For the "
            "same reason the aligners of Table II barely differ: the guided prior already "
            "passes through the points they are fitted to.",
        ]
    return lines


def timing_table(result: EvaluationResult, names: Sequence[str] | None = None) -> str:
    """Mean seconds per capture of each method (shared stages counted for every method)."""
    rows = ["| Method | s / capture (mean) | s total |", "|---|---:|---:|"]
    for n, s in result.scores.items():
        if names is not None and n not in names:
            continue
        rows.append(f"| {s.label} | {s.seconds_mean:.3f} | {sum(s.seconds):.2f} |")
    return "\n".join(rows)
