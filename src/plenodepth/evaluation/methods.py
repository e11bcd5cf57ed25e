"""Named methods of the evaluation: each is a plain function ``CaptureContext -> Prediction``.

Methods and what they predict
-----------------------------
``random``          uniform depth in [min, max] of the capture's valid ground truth, at every
                    lens with a complete ring-1 flower stack; seeded per capture (it reads the
                    ground-truth range, so it is a floor, not a competitor)
``geometric``       the classical multi-baseline matching baseline, at the lenses its confidence
                    filter keeps (the others count as missing, see ``coverage``)
``network``         the Microlens Depth Network (``network-KEY`` for other weights), at the lenses
                    the texture filter keeps (it skips the others: NaN)
``prior-median``    the relative prior ALONE, scaled to ground truth by the median ratio (needs GT
                    scale, an oracle): the prior's inverse depth ``u`` becomes ``z_rel = 1 / u``
                    (``u <= 0`` is invalid) and ``z = s z_rel`` with ``s = median(gt / z_rel)``
                    over the valid pixels; the unknown shift of a relative disparity is ignored,
                    as in the usual median-scaling protocol for up-to-scale models
``dense-ALIGNER``   our dense pipeline: the network's kept points align the prior in inverse
                    depth with ALIGNER (theil-sen, ransac, huber, sgd-huber, lstsq, local)
``dense-solver``    the dense solver (``predict --dense solver``): the network's points
                    densified by their calibrated uncertainties, edge-aware
                    (:mod:`plenodepth.dense.solver`); ``dense-solver-fused`` with the
                    geometric points fused in; ``dense-solver-shipped`` on the shipped
                    weights' points (when the ``shipped`` model key is evaluated)

Every method reads the stages of :class:`plenodepth.pipeline.Shot`, the same code path as
``plenodepth predict``. Stages shared between methods (demosaicing, stacks, the network, the
natural image, the prior) run once per capture; each prediction's ``seconds`` is the sum of the
(exclusive) times of every stage it needed, so a method's time is what it would cost when run
alone.
"""

from __future__ import annotations

import time
import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, TypeVar

import numpy as np
from numpy.typing import NDArray

from ..capture import Capture
from ..dense.align import ALIGN_METHODS
from ..errors import PlenodepthError
from ..pipeline import Pipeline, PipelineConfig, Shot

T = TypeVar("T")


Kind = Literal["sparse", "dense"]
#: ``baseline``: what our methods must beat; ``oracle``: uses ground truth to fix its scale;
#: ``ours``: the network and everything built on it.
Role = Literal["baseline", "oracle", "ours"]


@dataclass(frozen=True, eq=False)
class Prediction:
    """One method's output on one capture.

    ``kind == "sparse"``: ``depth`` (N,) metres at ``xy`` (N, 2) natural-frame pixels, NaN where
    the method gives no depth (filtered out). ``kind == "dense"``: ``depth`` (H, W) metres, NaN
    invalid, ``xy`` None. ``seconds`` is the method's run time on this capture.
    """

    kind: Kind
    depth: NDArray[np.float32]
    xy: NDArray[np.float64] | None
    seconds: float
    info: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class MethodSettings:
    """What the methods share across captures.

    ``models`` maps a model key to weights (a ``.safetensors`` path, or None for the shipped
    default); key ``"main"`` is "our" network. ``prior`` / ``prior_model`` / ``prior_input_size``
    choose the relative prior as in ``plenodepth predict``.
    """

    models: tuple[tuple[str, str | None], ...] = (("main", None),)
    prior: str = "auto"
    prior_model: str | None = None
    prior_input_size: int = 518
    random_seed: int = 0
    device: str = "cpu"


class SharedResources(Pipeline):
    """The evaluation's :class:`plenodepth.pipeline.Pipeline`: the networks by key and the prior,
    kept across captures (loading is not a per-capture cost), plus the settings."""

    def __init__(self, settings: MethodSettings) -> None:
        config = PipelineConfig(
            prior=settings.prior, prior_model=settings.prior_model,
            prior_input_size=settings.prior_input_size, device=settings.device,
        )  # fmt: skip
        super().__init__(config, models=dict(settings.models))
        self.settings = settings

    def prior(self) -> Any:
        """The prior model (for its name)."""
        return self.prior_model()


def source_of(key: str) -> str:
    """The pipeline's sparse source of model ``key`` (``main`` is ``network``)."""
    return "network" if key == "main" else f"network-{key}"


class CaptureContext(Shot):
    """One capture of the evaluation: the pipeline's :class:`plenodepth.pipeline.Shot` (every
    stage, memoised and timed) plus the capture's ground truth."""

    def __init__(
        self, capture: Capture, gt: NDArray[np.float32], shared: SharedResources, name: str = ""
    ) -> None:
        super().__init__(
            shared, capture, name or (capture.path.name if capture.path is not None else "capture")
        )
        self.gt = gt
        self.shared = shared


@dataclass(frozen=True)
class Method:
    """A named method: ``run(ctx)`` gives its :class:`Prediction` on one capture."""

    name: str
    label: str
    kind: Kind
    role: Role
    run: Callable[[CaptureContext], Prediction]
    note: str = ""


def _timed(ctx: CaptureContext, fn: Callable[[], Prediction]) -> Prediction:
    """Run ``fn`` and charge it its own time plus every shared stage it touched."""
    with ctx.charged() as used:
        t0 = time.perf_counter()
        before = {n: ctx.seconds.get(n, 0.0) for n in ctx.seconds}
        pred = fn()
        wall = time.perf_counter() - t0
    # Own time = wall minus the stages computed during this call (those are counted in cost).
    fresh = sum(s for n, s in ctx.seconds.items() if n not in before)
    seconds = ctx.cost(used) + max(wall - fresh, 0.0)
    return Prediction(pred.kind, pred.depth, pred.xy, round(seconds, 4), pred.info)


def capture_seed(seed: int, name: str) -> list[int]:
    """A per-capture seed that depends on the capture's name, not on the order of the list."""
    return [int(seed), zlib.crc32(name.encode())]


def random_depth(ctx: CaptureContext) -> Prediction:
    """Uniform depth over the valid ground-truth range at every ring-1 lens (seeded)."""
    from ..stacks.crops import stack_lenses

    def run() -> Prediction:
        grid = ctx.capture.grid
        xy = grid.centres[stack_lenses(grid, 1)]
        g = ctx.gt[np.isfinite(ctx.gt) & (ctx.gt > 0)]
        if g.size == 0:
            z = np.full(len(xy), np.nan, np.float32)
            return Prediction("sparse", z, xy, 0.0, {"range_m": None})
        lo, hi = float(g.min()), float(g.max())
        rng = np.random.default_rng(capture_seed(ctx.shared.settings.random_seed, ctx.name))
        z = rng.uniform(lo, hi, len(xy)).astype(np.float32)
        return Prediction("sparse", z, xy, 0.0, {"range_m": [lo, hi]})

    return _timed(ctx, run)


def _sparse_prediction(sparse: Any) -> Prediction:
    z = np.where(sparse.kept, sparse.z_m, np.nan).astype(np.float32)
    info = {"points": len(sparse), "kept": sparse.n_kept}
    return Prediction("sparse", z, np.asarray(sparse.xy, np.float64), 0.0, info)


def geometric_depth(ctx: CaptureContext) -> Prediction:
    return _timed(ctx, lambda: _sparse_prediction(ctx.geometric()))


def network_depth(key: str) -> Callable[[CaptureContext], Prediction]:
    def run(ctx: CaptureContext) -> Prediction:
        return _timed(ctx, lambda: _sparse_prediction(ctx.network(key)))

    return run


def prior_to_depth(inverse: NDArray[np.floating]) -> NDArray[np.float32]:
    """Relative (or metric) inverse depth -> depth up to scale; ``u <= 0`` / NaN -> NaN."""
    u = np.asarray(inverse, dtype=np.float64)
    ok = np.isfinite(u) & (u > 0)
    return np.where(ok, 1.0 / np.where(ok, u, 1.0), np.nan).astype(np.float32)


def median_scale(z_rel: NDArray[np.floating], gt: NDArray[np.floating]) -> float:
    """``median(gt / z_rel)`` over pixels where both are finite and positive (NaN if none)."""
    z = np.asarray(z_rel, dtype=np.float64)
    g = np.asarray(gt, dtype=np.float64)
    ok = np.isfinite(z) & (z > 0) & np.isfinite(g) & (g > 0)
    return float(np.median(g[ok] / z[ok])) if ok.any() else float("nan")


def prior_median(ctx: CaptureContext) -> Prediction:
    """The prior alone, scaled to ground truth by the median ratio (needs GT scale)."""

    def run() -> Prediction:
        z_rel = prior_to_depth(ctx.prior("network"))
        s = median_scale(z_rel, ctx.gt)
        depth = (z_rel * np.float32(s)).astype(np.float32)
        return Prediction("dense", depth, None, 0.0, {"median_scale": s})

    return _timed(ctx, run)


def dense_depth(aligner: str, key: str = "main") -> Callable[[CaptureContext], Prediction]:
    def run(ctx: CaptureContext) -> Prediction:
        def inner() -> Prediction:
            depth, info = ctx.dense(aligner, source_of(key))
            return Prediction("dense", depth, None, 0.0, {"alignment": info})

        return _timed(ctx, inner)

    return run


def solver_depth(
    evidence: str = "sparse", key: str = "main"
) -> Callable[[CaptureContext], Prediction]:
    """The dense solver (``plenodepth predict --dense solver``) on the network's points."""

    def run(ctx: CaptureContext) -> Prediction:
        def inner() -> Prediction:
            solution = ctx.solver(source_of(key), evidence)
            return Prediction("dense", solution.depth, None, 0.0, {"solver": solution.info})

        return _timed(ctx, inner)

    return run


#: Labels of the network rows per model key (benchmark ablations use these keys).
MODEL_LABELS: dict[str, str] = {
    "main": "sparse network (ours)",
    "shipped": "sparse network, shipped weights",
    "rings0": "flower stack rings 0 (single micro-image)",
    "rings2": "flower stack rings 2 (double ring)",
    "parallel-shared": "parallel encoders (shared weights)",
    "parallel-separate": "parallel encoders (separate weights)",
    "weighted-mask": "weighted-mask loss",
    "paper-recipe": "paper's recipe (masked MSE, raw stacks, no uncertainty filter)",
}

ALIGNER_LABELS: dict[str, str] = {
    "theil-sen": "Theil-Sen",
    "ransac": "RANSAC",
    "huber": "Huber",
    "sgd-huber": "SGD-Huber",
    "lstsq": "least squares",
    "local": "local (piecewise Theil-Sen)",
}


def build_methods(
    model_keys: Sequence[str] = ("main",),
    aligners: Sequence[str] = ALIGN_METHODS,
    prior_label: str = "prior",
) -> dict[str, Method]:
    """Every method for these model keys and aligners, by name (see module docs)."""
    methods: dict[str, Method] = {
        "random": Method(
            "random",
            "random depth (uniform over GT range)",
            "sparse",
            "baseline",
            random_depth,
            "reads the ground-truth range",
        ),
        "geometric": Method(
            "geometric", "geometric (classical matching)", "sparse", "baseline", geometric_depth
        ),
    }
    for key in model_keys:
        name = "network" if key == "main" else f"network-{key}"
        label = MODEL_LABELS.get(key, f"sparse network ({key})")
        methods[name] = Method(name, label, "sparse", "ours", network_depth(key))
    if "main" in model_keys:
        methods["prior-median"] = Method(
            "prior-median",
            f"{prior_label} alone, median-scaled (needs GT scale)",
            "dense",
            "oracle",
            prior_median,
            "scale from the ground truth: an oracle, not a competitor",
        )
        for evidence, name, what in (
            ("sparse", "dense-solver", "network points"),
            ("fused", "dense-solver-fused", "network + geometric"),
        ):
            methods[name] = Method(
                name, f"dense solver ({what}, edge-aware, confidence-weighted)", "dense",
                "ours", solver_depth(evidence),
            )  # fmt: skip
        if "shipped" in model_keys:
            # What ``plenodepth predict`` gives a user: the solver on the shipped weights' points
            # (Table I's dense counterpart of ``network-shipped``).
            methods["dense-solver-shipped"] = Method(
                "dense-solver-shipped", "dense solver on the shipped weights' points", "dense",
                "ours", solver_depth("sparse", "shipped"),
            )  # fmt: skip
        for a in aligners:
            if a not in ALIGN_METHODS:
                raise PlenodepthError(
                    f"unknown aligner {a!r}; choose from {', '.join(ALIGN_METHODS)}"
                )
            methods[f"dense-{a}"] = Method(
                f"dense-{a}",
                f"dense, network + {prior_label} + {ALIGNER_LABELS[a]}",
                "dense",
                "ours",
                dense_depth(a),
            )
    return methods


def default_method_names() -> tuple[str, ...]:
    """The methods ``plenodepth evaluate`` runs unless ``--methods`` says otherwise."""
    return tuple(build_methods())


def select_methods(available: dict[str, Method], names: Sequence[str] | None) -> dict[str, Method]:
    """The named subset, in the order given; unknown names are one clear error."""
    if not names:
        return dict(available)
    unknown = [n for n in names if n not in available]
    if unknown:
        raise PlenodepthError(
            f"unknown method(s) {', '.join(unknown)}; choose from {', '.join(available)}"
        )
    return {n: available[n] for n in names}


def describe_path(path: str | None) -> str:
    return "shipped default" if path is None else str(Path(path))
