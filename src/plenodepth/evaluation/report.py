"""Write an evaluation's outputs into one folder, atomically: tables.md, results.json, figures/."""

from __future__ import annotations

import json
import os
import platform
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from ..io import (
    atomic_write_bytes,
    atomic_write_json,
    atomic_write_text,
    json_default,
    staged_output_dir,
)
from .figures import error_vs_depth_png, qualitative_png
from .protocol import EvaluationResult

FIGURES = "figures"


def hardware() -> str:
    """One line naming the machine the numbers were measured on."""
    import torch

    gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "no GPU"
    cpu = platform.processor() or platform.machine()
    return (
        f"{os.cpu_count()}-core {platform.machine()} CPU ({cpu}), {gpu}, "
        f"{platform.system()} {platform.release()}, Python {platform.python_version()}, "
        f"torch {torch.__version__}"
    )


def load_average() -> list[float] | None:
    try:
        return [round(v, 2) for v in os.getloadavg()]
    except OSError:  # not on every platform
        return None




def write_report(
    out: str | os.PathLike[str],
    result: EvaluationResult,
    markdown: str,
    extra_json: dict[str, Any] | None = None,
    sparse_names: Sequence[str] = (),
    dense_names: Sequence[str] = (),
    force: bool = False,
) -> Path:
    """``tables.md``, ``results.json`` and the figures (PNG), all or nothing."""
    out = Path(out)
    with staged_output_dir(out, force=force) as tmp:
        (tmp / FIGURES).mkdir()
        if result.qualitative is not None:
            atomic_write_bytes(
                tmp / FIGURES / "qualitative.png", qualitative_png(result.qualitative)
            )
        for name, names in (("sparse", sparse_names), ("dense", dense_names)):
            if any(n in result.scores for n in names):
                png = error_vs_depth_png(
                    result.scores,
                    names,
                    result.yardstick,
                    f"{name} methods: RMSE by ground-truth depth",
                )
                atomic_write_bytes(tmp / FIGURES / f"error_vs_depth_{name}.png", png)
        data = {**(extra_json or {}), "evaluation": result.to_json()}
        atomic_write_json(tmp / "results.json", json.loads(json.dumps(data, default=json_default)))
        atomic_write_text(tmp / "tables.md", markdown)
    return out


def figure_lines(
    result: EvaluationResult, sparse_names: Sequence[str], dense_names: Sequence[str]
) -> list[str]:
    """Markdown links to the figures :func:`write_report` writes."""
    lines = ["## Figures", ""]
    if result.qualitative is not None:
        lines.append(
            f"- [qualitative]({FIGURES}/qualitative.png): natural image, ground truth, "
            "prior alone, ours, and the sparse points over the raw "
            f"(capture {result.qualitative.get('name')})"
        )
    for name, names in (("sparse", sparse_names), ("dense", dense_names)):
        if any(n in result.scores for n in names):
            lines.append(
                f"- [error vs depth, {name}]({FIGURES}/error_vs_depth_{name}.png): "
                "RMSE per ground-truth depth bin with the 0.1 px disparity yardstick"
            )
    return [*lines, ""]
