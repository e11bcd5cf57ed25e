"""``plenodepth evaluate``: the paper's tables on any folder of captures with ground truth."""

from __future__ import annotations

import os
import shlex
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from ..capture import find_captures
from ..errors import PlenodepthError
from ..io import refuse_overwrite
from .methods import (
    ALIGN_METHODS,
    MethodSettings,
    SharedResources,
    build_methods,
    describe_path,
    select_methods,
)
from .protocol import evaluate_captures
from .report import figure_lines, hardware, load_average, write_report
from .tables import legend, table_section, timing_table

#: Table I: the baselines, our sparse network and our dense stages. ``dense-solver`` is what
#: ``predict`` ships (``--dense solver``); ``dense-theil-sen`` is the paper's dense pipeline
#: (``--dense align``), kept beside it so that the table shows what the solver changed;
#: ``dense-solver-shipped`` is the solver on the shipped weights' points (the benchmark only).
TABLE1 = (
    "random",
    "geometric",
    "network",
    "network-shipped",
    "prior-median",
    "dense-solver",
    "dense-theil-sen",
    "dense-solver-shipped",
)
SPARSE_ABLATIONS = (
    "network",
    "network-rings0",
    "network-rings2",
    "network-parallel-shared",
    "network-parallel-separate",
    "network-weighted-mask",
    "network-paper-recipe",
)
DENSE_ABLATIONS = tuple(f"dense-{a}" for a in ALIGN_METHODS)
SPARSE_FIGURE = ("random", "geometric", "network", "network-shipped", *SPARSE_ABLATIONS[1:])
DENSE_FIGURE = ("prior-median", *DENSE_ABLATIONS)


def tables_markdown(result, title: str, preamble: Sequence[str]) -> str:  # noqa: ANN001
    """Table I, Table II (what of it was run), timings and figure links as one Markdown page."""
    lines = [f"# {title}", "", *preamble, "", *legend(result), ""]
    lines += table_section(result, "Table I: our methods against the baselines", TABLE1)
    t2 = [n for n in (*SPARSE_ABLATIONS, *DENSE_ABLATIONS) if n in result.scores]
    if t2:
        lines += table_section(
            result,
            "Table II: ablations",
            [n for n in SPARSE_ABLATIONS if n in result.scores]
            + [n for n in DENSE_ABLATIONS if n in result.scores],
            "Sparse rows: Microlens Depth Network variants (flower-stack rings, parallel "
            "encoders, weighted-mask loss, the paper's recipe against ours), each trained "
            "with the same schedule. Dense rows: "
            "the same network points and prior, aligned with each regressor. Losses to the "
            "oracle are not listed here (see Table I).",
            oracle_losses=False,
        )
    lines += [
        "## Run times",
        "",
        "Seconds per test capture on this machine; stages shared by several methods "
        "(stacks, network, natural image, prior) are charged in full to each.",
        "",
        timing_table(result),
        "",
    ]
    lines += figure_lines(result, SPARSE_FIGURE, DENSE_FIGURE)
    if result.notes:
        lines += ["## Notes", "", *[f"- {n}" for n in result.notes], ""]
    return "\n".join(lines)


def check_ground_truth(paths: Sequence[Path], gt_source: str) -> None:
    """Fail before any work when a capture lacks the requested ground truth."""
    from ..capture import DEPTH_GT, DEPTH_STEREO, GT_SOURCES

    if gt_source not in GT_SOURCES:
        raise PlenodepthError(f"--gt {gt_source!r}: choose one of {', '.join(GT_SOURCES)}")
    name = DEPTH_GT if gt_source == "exact" else DEPTH_STEREO
    missing = [p for p in paths if not (Path(p) / name).is_file()]
    if missing:
        hint = (
            "run `plenodepth stereo-gt` on the captures first"
            if gt_source == "stereo"
            else "simulated captures carry it; for real captures use --gt stereo"
        )
        raise PlenodepthError(
            f"{Path(missing[0]) / name}: missing ({gt_source} ground truth, "
            f"{len(missing)} of {len(paths)} captures); {hint}"
        )


def evaluate_folder(
    captures: str | os.PathLike[str],
    out: str | os.PathLike[str],
    model: str | None = None,
    gt_source: str = "exact",
    methods: Sequence[str] | None = None,
    prior: str = "auto",
    prior_model: str | None = None,
    seed: int = 0,
    force: bool = False,
    progress: bool = True,
) -> Path:
    """Score the methods on every capture folder under ``captures``; write tables and figures."""
    t0 = time.perf_counter()
    refuse_overwrite(out, force)  # before any long work
    paths = find_captures(captures)
    check_ground_truth(paths, gt_source)
    if model is not None and not Path(model).is_file():
        raise PlenodepthError(f"{model}: weights not found; pass a .safetensors file to --model")
    settings = MethodSettings(
        models=(("main", model),), prior=prior, prior_model=prior_model, random_seed=seed
    )
    shared = SharedResources(settings)
    available = build_methods(("main",), ALIGN_METHODS, shared.prior().name)
    chosen = select_methods(available, methods)
    result = evaluate_captures(paths, chosen, shared, gt_source, progress)
    wall = time.perf_counter() - t0
    command = "plenodepth " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    preamble = [
        f"Command: `{command}`",
        "",
        f"{len(paths)} captures from `{captures}`, ground truth `{gt_source}`, network weights: "
        f"{describe_path(model)}, prior: {result.prior_name}.",
        "",
        f"Hardware: {hardware()}; wall time {wall:.1f} s.",
    ]
    md = tables_markdown(result, "Evaluation", preamble)
    extra = {
        "command": command,
        "captures_dir": str(captures),
        "model": describe_path(model),
        "hardware": hardware(),
        "load_average": load_average(),
        "wall_s": round(wall, 2),
    }
    return write_report(out, result, md, extra, SPARSE_FIGURE, DENSE_FIGURE, force=force)
