"""Figures of the evaluation (matplotlib, Agg backend, PNG bytes written atomically).

* :func:`qualitative_png`: natural image, ground truth, prior alone, ours (dense), and the sparse
  network points over the raw, like the paper's Figs. 5-6
* :func:`error_vs_depth_png`: RMSE per ground-truth depth bin of each method, with the camera's
  0.1 px disparity yardstick at one and two micro-image pitches
"""

from __future__ import annotations

import io
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from .protocol import MethodScore


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def _png(fig: Any, dpi: int = 110) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight")
    _plt().close(fig)
    return buf.getvalue()


def _range(gt: np.ndarray) -> tuple[float, float]:
    g = gt[np.isfinite(gt) & (gt > 0)]
    if g.size == 0:
        return 0.3, 2.0
    return float(np.percentile(g, 1)), float(np.percentile(g, 99))


def qualitative_png(q: Mapping[str, Any]) -> bytes:
    """One row of panels for one capture (see module docs); missing parts are left out."""
    import matplotlib

    plt = _plt()
    cmap = matplotlib.colormaps["turbo_r"].with_extremes(bad="black")
    lo, hi = _range(q["gt"])
    panels: list[tuple[str, Any, bool]] = []
    if "natural" in q:
        panels.append(("natural image (synthesised)", q["natural"], False))
    panels.append(("ground truth", q["gt"], True))
    if "prior" in q:
        panels.append(("prior alone (median-scaled to GT)", q["prior"], True))
    if "dense" in q:
        panels.append((f"ours: {q.get('dense_name', 'dense')}", q["dense"], True))
    has_raw = "raw" in q and "sparse_xy" in q
    n = len(panels) + int(has_raw)
    fig, axes = plt.subplots(1, n, figsize=(3.2 * n, 3.6), squeeze=False)
    im = None
    for ax, (title, img, is_depth) in zip(axes[0], panels, strict=False):
        if is_depth:
            im = ax.imshow(
                np.ma.masked_invalid(img), cmap=cmap, vmin=lo, vmax=hi, interpolation="nearest"
            )
        else:
            ax.imshow(img)
        ax.set_title(title, fontsize=9)
        ax.axis("off")
    if has_raw:
        ax = axes[0][-1]
        raw = np.clip(np.asarray(q["raw"], np.float32), 0, 1)
        ax.imshow(raw ** (1 / 2.2))
        ax.scatter(
            q["sparse_xy"][:, 0],
            q["sparse_xy"][:, 1],
            c=q["sparse_z"],
            cmap=cmap,
            vmin=lo,
            vmax=hi,
            s=3,
            edgecolors="none",
        )
        ax.set_title("sparse network points over the raw", fontsize=9)
        ax.axis("off")
    if im is not None:
        fig.colorbar(im, ax=axes[0].tolist(), shrink=0.8, label="depth (m)")
    fig.suptitle(f"capture {q.get('name', '')}", fontsize=10)
    return _png(fig)


def error_vs_depth_png(
    scores: Mapping[str, MethodScore],
    names: Sequence[str],
    yardstick: Sequence[Mapping[str, float]],
    title: str = "RMSE by ground-truth depth",
) -> bytes:
    """RMSE (cm) per depth bin of each named method, log scale, with the 0.1 px yardstick."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7.5, 4.5))
    for n in names:
        s = scores.get(n)
        if s is None:
            continue
        rows = [r for r in s.error_by_depth if r["rmse_cm"] is not None]
        if not rows:
            continue
        z = [0.5 * (r["bin_m"][0] + r["bin_m"][1]) for r in rows]
        style = "--" if s.kind == "dense" else "-"
        ax.plot(z, [r["rmse_cm"] for r in rows], style, marker="o", ms=3, label=s.label)
    if yardstick:
        z = [r["z_m"] for r in yardstick]
        ax.plot(
            z,
            [r["err_1pitch_cm"] for r in yardstick],
            "k:",
            lw=2,
            label="0.1 px disparity error, 1-pitch baseline",
        )
        ax.plot(
            z,
            [r["err_2pitch_cm"] for r in yardstick],
            ":",
            color="grey",
            lw=2,
            label="0.1 px disparity error, 2-pitch baseline",
        )
    ax.set_yscale("log")
    ax.set_xlabel("ground-truth depth (m)")
    ax.set_ylabel("RMSE (cm)")
    ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7, loc="best")
    return _png(fig)


def sparsification_png(
    curves: Mapping[str, Sequence[Mapping[str, float]]],
    title: str = "Error of the most confident lenses",
) -> bytes:
    """MARE (%) against the kept fraction of lenses, one line per confidence measure (rows of
    :func:`plenodepth.metrics.sparsification_curve`)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.5, 4.2))
    for label, rows in curves.items():
        ax.plot([100 * r["fraction"] for r in rows], [100 * r["mare"] for r in rows],
                marker="o", ms=3, label=label)  # fmt: skip
    ax.set_xlabel("lenses kept, most confident first (%)")
    ax.set_ylabel("MARE (%)")
    ax.set_ylim(bottom=0)
    ax.set_title(title)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8, loc="best")
    return _png(fig)
