"""Single shot: capture -> sparse metric depth -> natural image -> prior -> dense metric depth.

One stage graph serves every caller. A :class:`Pipeline` owns what outlives a shot (the loaded
networks and their cards, the prior model); :meth:`Pipeline.shot` gives a :class:`Shot`, the
memoised, timed stages of one capture::

    demosaic -> stacks(rings) -> sparse: network(key) | geometric
             -> natural(source) -> prior(source) -> dense(aligner, source)

Each stage runs once per shot; asking for it again returns the memo. ``Shot.seconds`` holds each
stage's *exclusive* time (nested stages are charged under their own names), so the evaluation can
charge a method exactly the stages it needed. ``plenodepth predict`` and ``demo``
(:meth:`Pipeline.run`), and ``evaluate`` and ``benchmark`` (:mod:`plenodepth.evaluation.methods`)
all request their outputs from a shot: nothing else writes out the stage sequence, so the
benchmark scores the code path that ``predict`` runs.
"""

from __future__ import annotations

import json
import os
import time
import warnings
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
from numpy.typing import NDArray

from .capture import Capture
from .colour import linear_to_srgb8
from .dense.align import ALIGN_METHODS, sample_bilinear
from .device import resolve_device
from .errors import PlenodepthError
from .io import json_default
from .sparse_depth import SparseDepth

T = TypeVar("T")

SPARSE_METHODS = ("network", "geometric")
PRIORS = ("auto", "depth-anything", "guided", "onnx")
#: Dense stages: ``solver`` (confidence-weighted edge-aware densification of the sparse points,
#: a real prior aligned first, :mod:`plenodepth.dense.solver`) or ``align`` (the paper's: the
#: prior aligned to the kept points, nothing else).
DENSE_METHODS = ("solver", "align")
#: Evidence the solver reads: the sparse method's own points, or those fused with the other
#: method's (:func:`plenodepth.dense.fusion.fuse`).
DENSE_EVIDENCE = ("sparse", "fused")


@dataclass(frozen=True)
class PipelineConfig:
    """Options of :func:`run_pipeline` (the flags of ``plenodepth predict``)."""

    sparse: str = "network"
    model: str | None = None
    texture_threshold: float | None = None
    # Relative-uncertainty limit for networks that predict it (None: the model card's default).
    max_uncertainty: float | None = None
    #: Also predict each flower stack's exact lattice mirror and combine the two looks
    #: (:mod:`plenodepth.sparse.mirror`): more accurate kept lenses, twice the network time.
    mirror_tta: bool = False
    #: Pool each lens's depth with its agreeing neighbours (:mod:`plenodepth.sparse.consensus`;
    #: networks that predict their uncertainty only).
    consensus: bool = True
    prior: str = "auto"
    prior_model: str | None = None
    prior_input_size: int = 518
    # --prior onnx: what the model outputs (None: its metadata, else relative inverse depth).
    prior_output: str | None = None
    align: str = "theil-sen"
    max_range_m: float = 100.0
    device: str = "auto"
    dense: str = "solver"
    dense_evidence: str = "sparse"
    #: Mask dense pixels whose expected relative error exceeds this (None: keep all).
    max_dense_uncertainty: float | None = None

    def __post_init__(self) -> None:
        for name, value, allowed in (
            ("sparse", self.sparse, SPARSE_METHODS),
            ("prior", self.prior, PRIORS),
            ("align", self.align, ALIGN_METHODS),
            ("dense", self.dense, DENSE_METHODS),
            ("dense-evidence", self.dense_evidence, DENSE_EVIDENCE),
        ):
            if value not in allowed:
                raise PlenodepthError(f"--{name} {value!r}: choose one of {', '.join(allowed)}")
        if self.prior_output is not None and self.prior != "onnx":
            raise PlenodepthError("--prior-output describes an ONNX model: add --prior onnx")
        m = self.max_dense_uncertainty
        if m is not None and not m > 0:
            raise PlenodepthError(f"--max-dense-uncertainty {m}: give a positive relative error")
        if self.mirror_tta and self.sparse != "network":
            raise PlenodepthError(
                f"--mirror-tta mirrors the network's flower stacks: it needs --sparse network, "
                f"not --sparse {self.sparse}"
            )


@dataclass(frozen=True, eq=False)
class PipelineResult:
    """Everything one shot produced, with per-stage timings in seconds."""

    sparse: SparseDepth
    natural: NDArray[np.uint8]
    prior: NDArray[np.float32]
    prior_name: str
    depth: NDArray[np.float32]
    alignment: dict[str, Any]
    timings: dict[str, float]
    metrics: dict[str, Any] | None = None
    notes: list[str] = field(default_factory=list)
    #: The demosaiced, devignetted raw every stage read (reuse it instead of demosaicing again).
    image: NDArray[np.float32] | None = None
    #: (H, W) expected absolute relative error of ``depth`` (dense solver only).
    uncertainty: NDArray[np.float32] | None = None


@contextmanager
def _noting(notes: list[str]) -> Iterator[None]:
    """Turn the warnings raised inside into ``notes`` of the run (shown to the user)."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        yield
    notes += [str(w.message) for w in caught]


def natural_stage(
    capture: Capture, image: NDArray[np.float32], sparse: SparseDepth, device: str = "cpu"
) -> NDArray[np.uint8]:
    """Total-focus image from the raw, patch sizes from the sparse virtual depths."""
    from .dense.natural import fill_virtual_depth, render_natural

    camera = capture.calibration.require_camera("natural-image synthesis")
    grid = capture.grid
    v = np.full(grid.n_lenses, np.nan)
    ok = sparse.kept & np.isfinite(sparse.z_m) & (sparse.z_m > 0)
    v[sparse.lens_index[ok]] = camera.virtual_depth(sparse.z_m[ok])
    v = fill_virtual_depth(grid, v, np.isfinite(v))
    v = np.clip(v, 1.05, 50.0)  # k(v) must stay a demagnification
    return linear_to_srgb8(render_natural(image, grid, camera, v, device=device))


def align_stage(
    prior: NDArray[np.float32], sparse: SparseDepth, config: PipelineConfig
) -> tuple[NDArray[np.float32], dict[str, Any]]:
    """Fit ``1/z = m prior + b`` at the kept sparse points and apply it to the whole map."""
    from .dense import align

    sel = sparse.selected()
    sel_ok = np.isfinite(sel.z_m) & (sel.z_m > 0)
    xy, z = sel.xy[sel_ok], sel.z_m[sel_ok].astype(np.float64)
    _require_sparse_points(sparse)
    p = sample_bilinear(prior, xy)
    finite = np.isfinite(p)
    p, inv, xy = p[finite], 1.0 / z[finite], xy[finite]
    min_inv = 1.0 / config.max_range_m
    if config.align == "local":
        depth, valid, fit = align.align_local(prior, xy, inv, min_inv_depth=min_inv)
        info = {"method": "local", "global_slope": fit.slope, "global_intercept": fit.intercept,
                "n_points": int(len(inv))}  # fmt: skip
    else:
        fit = align.fit_inverse_depth(p, inv, config.align)
        depth, valid = align.apply_alignment(prior, fit.slope, fit.intercept, min_inv)
        info = asdict(fit)
    info["invalid_pixels"] = int(np.count_nonzero(~valid))
    return np.where(valid, depth, np.nan).astype(np.float32), info


def _require_sparse_points(sparse: SparseDepth) -> None:
    """At least 3 kept sparse points with a finite, positive depth (prior and alignment)."""
    sel = sparse.selected()
    n = int(np.count_nonzero(np.isfinite(sel.z_m) & (sel.z_m > 0)))
    if n < 3:
        raise PlenodepthError(
            f"only {n} sparse points passed the texture filter with a finite depth; lower "
            "--texture-threshold, check the capture's exposure or the model's weights"
        )


#: Report names of the shot's stages (``report.json`` ``timings_s``).
_REPORT_NAMES = (("demosaic", "demosaic"), ("stacks:", "stacks"), ("network:", "sparse"),
                 ("geometric", "sparse"), ("natural:", "natural"), ("prior:", "prior"),
                 ("dense:", "align"), ("solver:", "dense"))  # fmt: skip


class Pipeline:
    """What outlives a shot: the configuration, the loaded networks and the prior model.

    ``models`` maps a model key to weights (a ``.safetensors`` path, or None for the shipped
    default); key ``"main"`` is ``config.model``. Load once, then run many shots::

        pipe = Pipeline(PipelineConfig(prior="guided"))
        result = pipe.run(load_capture("CAPTURE"))
    """

    def __init__(
        self,
        config: PipelineConfig | None = None,
        models: dict[str, str | None] | None = None,
    ) -> None:
        self.config = config or PipelineConfig()
        self.models: dict[str, str | None] = {"main": self.config.model, **(models or {})}
        self.device = resolve_device(self.config.device)
        self._nets: dict[str, tuple[Any, dict[str, Any]]] = {}
        self._prior: Any = None
        #: Warnings raised while loading (e.g. the prior's fallback), for the user.
        self.notes: list[str] = []
        #: Seconds spent loading networks and the prior (not a per-shot cost).
        self.load_seconds: dict[str, float] = {}

    def model(
        self, key: str = "main", capture: Capture | None = None
    ) -> tuple[Any, dict[str, Any]]:
        """The network and model card of ``key`` (loaded on first use). A key without weights
        (the default) takes the shipped network for ``capture``'s camera
        (:func:`plenodepth.sparse.inference.default_model_path`)."""
        if key not in self.models:
            raise PlenodepthError(f"no weights given for model {key!r}")
        spec = self.models[key]
        if spec is None:
            from .sparse.inference import default_model_path

            camera, grid = (None, None) if capture is None else (capture.camera, capture.grid)
            spec = str(default_model_path(camera, grid))
        cache = f"{key}:{spec}"
        if cache not in self._nets:
            from .sparse.inference import resolve_model

            t = time.perf_counter()
            self._nets[cache] = resolve_model(spec, device=self.device)
            self.load_seconds[f"model:{key}"] = round(time.perf_counter() - t, 4)
        return self._nets[cache]

    def prior_model(self) -> Any:
        """The dense prior (:func:`plenodepth.dense.priors.make_prior`), loaded on first use."""
        if self._prior is None:
            from .dense.priors import make_prior

            c = self.config
            options: dict[str, Any] = {}
            if c.prior in ("auto", "depth-anything", "onnx"):
                options.update(input_size=c.prior_input_size, device=c.device)
                if c.prior_model:
                    options["model"] = c.prior_model
            if c.prior == "onnx" and c.prior_output:
                options["output"] = c.prior_output
            t = time.perf_counter()
            with _noting(self.notes):
                self._prior = make_prior(c.prior, **options)
            self.load_seconds["prior"] = round(time.perf_counter() - t, 4)
        return self._prior

    def shot(self, capture: Capture, name: str = "") -> Shot:
        """The stage graph of one capture."""
        return Shot(self, capture, name)

    def run(self, capture: Capture) -> PipelineResult:
        """Dense metric depth of one capture (metrics included when it has ground truth)."""
        t0 = time.perf_counter()
        notes: list[str] = []
        source = "geometric" if self.config.sparse == "geometric" else "network"
        shot = self.shot(capture)
        with _noting(notes):
            if source == "network":
                self.model("main", capture)
            sparse = shot.sparse(source)
            _require_sparse_points(sparse)  # before the prior, which needs them too
            self.prior_model()
            uncertainty = None
            if self.config.dense == "solver":
                solution = shot.solver(source, self.config.dense_evidence)
                depth, uncertainty, alignment = solution.depth, solution.uncertainty, solution.info
                if self.config.max_dense_uncertainty is not None:
                    from .dense.uncertainty import mask_uncertain

                    depth = mask_uncertain(depth, uncertainty, self.config.max_dense_uncertainty)
            else:
                depth, alignment = shot.dense(self.config.align, source)
        timings = shot.report_timings()
        if source == "network":
            timings = {"load_model": self.load_seconds.get("model:main", 0.0), **timings}
        timings["total"] = round(time.perf_counter() - t0, 4)
        metrics = evaluate_result(capture, sparse, depth) if capture.depth_gt is not None else None
        prior = shot.prior(source) if self.config.dense == "align" or uses_prior(self) else None
        return PipelineResult(
            sparse=sparse, natural=shot.natural(source),
            prior=prior if prior is not None else np.zeros((0, 0), np.float32),
            prior_name=self.prior_model().name, depth=depth, alignment=alignment,
            timings=timings, metrics=metrics, notes=self.notes + notes, image=shot.image(),
            uncertainty=uncertainty,
        )  # fmt: skip


class Shot:
    """One capture's memoised, timed stages (see the module notes).

    Sparse sources are ``"network"`` (the main model), ``"network-KEY"`` (model ``KEY`` of the
    pipeline) and ``"geometric"``; the natural image, the prior and the dense map are computed
    from the points of one source.
    """

    def __init__(self, pipeline: Pipeline, capture: Capture, name: str = "") -> None:
        self.pipeline = pipeline
        self.capture = capture
        self.name = name or (str(capture.path) if capture.path is not None else "capture")
        self._cache: dict[str, Any] = {}
        self._deps: dict[str, set[str]] = {}
        #: Exclusive seconds of each stage computed so far.
        self.seconds: dict[str, float] = {}
        self._traces: list[set[str]] = []
        self._child_time: list[float] = []

    # ---------------------------------------------------------------- memo and timing
    def stage(self, name: str, fn: Callable[[], T]) -> T:
        """``fn()`` computed once per shot; its time is charged to every caller that uses it."""
        if name in self._cache:
            for trace in self._traces:
                trace.add(name)
                trace.update(self._deps[name])
            return self._cache[name]
        for trace in self._traces:
            trace.add(name)
        own: set[str] = set()
        self._traces.append(own)
        self._child_time.append(0.0)
        t0 = time.perf_counter()
        try:
            value = fn()
        finally:
            total = time.perf_counter() - t0
            child = self._child_time.pop()
            self._traces.pop()
        # Exclusive time: nested stages are charged under their own names.
        self.seconds[name] = total - child
        if self._child_time:
            self._child_time[-1] += total
        self._deps[name] = own
        self._cache[name] = value
        return value

    @contextmanager
    def charged(self) -> Iterator[set[str]]:
        """Collect the names of the stages used inside the block."""
        used: set[str] = set()
        self._traces.append(used)
        try:
            yield used
        finally:
            self._traces.remove(used)

    def cost(self, used: set[str]) -> float:
        """Seconds of the named stages."""
        return float(sum(self.seconds.get(n, 0.0) for n in used))

    def report_timings(self) -> dict[str, float]:
        """Exclusive stage times under the report's names (demosaic, stacks, sparse, ...)."""
        out: dict[str, float] = {}
        for stage, seconds in self.seconds.items():
            label = next((r for prefix, r in _REPORT_NAMES if stage.startswith(prefix)), stage)
            out[label] = round(out.get(label, 0.0) + seconds, 4)
        return out

    # ---------------------------------------------------------------- stages
    def image(self) -> NDArray[np.float32]:
        """The demosaiced, devignetted raw every stage reads."""
        from .stacks import demosaic_capture

        device = self.pipeline.device
        return self.stage("demosaic", lambda: demosaic_capture(self.capture, device=device))

    def stacks(self, rings: int) -> Any:
        """Every complete flower stack of ``rings`` rings (a ``plenodepth.stacks.StackBatch``)."""
        from .stacks import capture_stacks

        def run() -> Any:
            return capture_stacks(self.capture, rings=rings, image=self.image())

        return self.stage(f"stacks:r{rings}", run)

    def lens_readings(self, key: str = "main") -> SparseDepth:
        """Each lens's own network reading with model ``key`` (texture and uncertainty filters
        as configured), before the neighbour consensus: the dense solver's evidence."""
        from .sparse.inference import check_compatible, sparse_from_batch
        from .sparse.mirror import mirror_for_tta

        def run() -> SparseDepth:
            net, card = self.pipeline.model(key, self.capture)
            check_compatible(card, self.capture.camera, net.config.rings, self.name,
                             self.capture.grid)  # fmt: skip
            batch = self.stacks(net.config.rings)
            c = self.pipeline.config
            mirror = None
            if c.mirror_tta:
                with _noting(self.pipeline.notes):
                    mirror = mirror_for_tta(self.capture.grid, net.config.rings)
            # Only the textured lenses go through the network (sparse_from_batch's default).
            return sparse_from_batch(
                net, card, batch, c.texture_threshold, self.pipeline.device,
                max_uncertainty=c.max_uncertainty, camera=self.capture.camera, mirror=mirror,
            )  # fmt: skip

        return self.stage(f"network:{key}", run)

    def network(self, key: str = "main") -> SparseDepth:
        """The network's sparse depth with model ``key``: the lens readings pooled with their
        agreeing neighbours (:mod:`plenodepth.sparse.consensus`) unless the configuration turns
        that off."""
        readings = self.lens_readings(key)
        if not self.pipeline.config.consensus:
            return readings
        from .sparse.consensus import neighbour_consensus

        return self.stage(
            f"consensus:{key}",
            lambda: neighbour_consensus(readings, self.capture.grid, camera=self.capture.camera),
        )

    def geometric(self) -> SparseDepth:
        """The classical matching baseline's sparse depth."""
        from .geometric import geometric_sparse_depth

        return self.stage(
            "geometric", lambda: geometric_sparse_depth(self.capture, image=self.image())
        )

    def sparse(self, source: str = "network") -> SparseDepth:
        """Sparse depth of a source: ``network``, ``network-KEY`` or ``geometric``."""
        key = _network_key(source)
        return self.geometric() if key is None else self.network(key)

    def readings(self, source: str = "network") -> SparseDepth:
        """Per-lens evidence of a source for the dense solver: a network's lens readings before
        the neighbour consensus (the solver pools over the image itself, edge-aware; pooled
        evidence measured 0.25-0.4 points of MARE worse there), the geometric matcher's depths."""
        key = _network_key(source)
        return self.geometric() if key is None else self.lens_readings(key)

    def natural(self, source: str = "network") -> NDArray[np.uint8]:
        """Total-focus image, patch sizes from the source's per-lens readings (before the
        neighbour consensus, like the solver's evidence: the dense map does not depend on it)."""
        return self.stage(
            f"natural:{source}",
            lambda: natural_stage(self.capture, self.image(), self.readings(source),
                                  self.pipeline.device),
        )

    def prior(self, source: str = "network") -> NDArray[np.float32]:
        """The prior's inverse depth on the natural image (guided: densified from ``source``)."""

        def run() -> NDArray[np.float32]:
            natural = self.natural(source)
            sel = self.sparse(source).selected()
            model = self.pipeline.prior_model()
            return np.asarray(model.predict(natural, sel.xy, sel.z_m), dtype=np.float32)

        return self.stage(f"prior:{source}", run)

    def dense(
        self, aligner: str | None = None, source: str = "network"
    ) -> tuple[NDArray[np.float32], dict[str, Any]]:
        """Dense metric depth: the prior aligned to the source's kept points by ``aligner``
        (default: the configuration's)."""
        aligner = aligner or self.pipeline.config.align
        c = self.pipeline.config
        return self.stage(
            f"dense:{source}:{aligner}",
            lambda: align_stage(self.prior(source), self.sparse(source), replace(c, align=aligner)),
        )

    def solver(self, source: str = "network", evidence: str = "sparse") -> Any:
        """Dense depth and uncertainty by the solver (a
        :class:`plenodepth.dense.solver.DenseSolution`) from the source's points."""
        return self.stage(f"solver:{source}:{evidence}",
                          lambda: solver_stage(self, source, evidence))  # fmt: skip


def _network_key(source: str) -> str | None:
    """Model key of a sparse source (``network``: ``main``; ``network-KEY``), None for
    ``geometric``."""
    if source == "geometric":
        return None
    if source == "network":
        return "main"
    if source.startswith("network-"):
        return source.removeprefix("network-")
    raise PlenodepthError(f"unknown sparse source {source!r}")


def uses_prior(pipeline: Pipeline) -> bool:
    """Whether the dense solver reads the prior: only a monocular model (the guided prior is
    built from the very points the solver densifies, so it adds nothing to them)."""
    return not getattr(pipeline.prior_model(), "is_point_derived", False)


def solver_stage(shot: Shot, source: str, evidence: str) -> Any:
    """The dense solver on one source's points (fused with the other method's if asked)."""
    from .dense.fusion import evidence as points_of
    from .dense.fusion import fuse
    from .dense.solver import densify

    sparse = shot.readings(source)
    _require_sparse_points(sparse)
    pts = points_of(sparse)
    if evidence == "fused":
        other = shot.readings("network" if source == "geometric" else "geometric")
        pts = fuse(pts, points_of(other))
    prior = shot.prior(source) if uses_prior(shot.pipeline) else None
    solution = densify(
        shot.natural(source), pts.xy, pts.z_m, pts.sigma, shot.capture.grid.pitch_px,
        prior=prior, min_inv_depth=1.0 / shot.pipeline.config.max_range_m,
    )  # fmt: skip
    solution.info.update(method="solver", evidence=evidence, **pts.info())
    return solution


def run_pipeline(capture: Capture, config: PipelineConfig | None = None) -> PipelineResult:
    """The single-shot pipeline on one capture: ``Pipeline(config).run(capture)``."""
    return Pipeline(config).run(capture)


def evaluate_result(
    capture: Capture, sparse: SparseDepth, depth: NDArray[np.float32]
) -> dict[str, Any]:
    """The paper's metrics for the sparse points (all and kept) and the dense map."""
    from .metrics import depth_metrics

    gt = capture.depth_gt
    assert gt is not None
    gt_pts = sparse.gt_at(gt)
    return {
        "sparse_all": depth_metrics(sparse.z_m, gt_pts),
        "sparse_kept": depth_metrics(sparse.z_m, gt_pts, mask=sparse.kept),
        "dense": depth_metrics(depth, gt),
    }


def write_outputs(
    result: PipelineResult,
    capture: Capture,
    out_dir: str | os.PathLike[str],
    force: bool = False,
    extra_report: dict[str, Any] | None = None,
) -> Path:
    """Write the result files into ``out_dir`` atomically (all or nothing)."""
    from .io import (
        atomic_save_npy,
        atomic_write_bytes,
        atomic_write_json,
        staged_output_dir,
        write_png,
    )
    from .outputs import (
        depth_range,
        ply_bytes,
        point_cloud,
        preview_png,
        uncertainty_preview_png,
        write_depth_png,
    )

    camera = capture.camera
    out = Path(out_dir)
    with staged_output_dir(out, force=force) as tmp:
        atomic_write_bytes(tmp / "sparse.csv", result.sparse.to_csv().encode())
        atomic_save_npy(tmp / "depth.npy", result.depth)
        write_depth_png(tmp / "depth.png", result.depth)
        vr = depth_range(result.depth)
        atomic_write_bytes(tmp / "depth_preview.png",
                           preview_png(result.depth, "dense metric depth", vr))  # fmt: skip
        sel = result.sparse.selected()
        blank = np.full(result.depth.shape, np.nan, np.float32)
        atomic_write_bytes(tmp / "sparse_preview.png",
                           preview_png(blank, "sparse metric depth (kept lenses)", vr,
                                       points=(sel.xy, sel.z_m)))  # fmt: skip
        write_png(tmp / "natural.png", result.natural)
        if result.uncertainty is not None:
            atomic_save_npy(tmp / "depth_uncertainty.npy", result.uncertainty.astype(np.float32))
            atomic_write_bytes(tmp / "depth_uncertainty_preview.png",
                               uncertainty_preview_png(result.uncertainty))  # fmt: skip
        if camera is not None:
            pts, cols = point_cloud(result.depth, result.natural, camera.natural_focal_px,
                                    camera.principal_point_px)  # fmt: skip
            atomic_write_bytes(tmp / "points.ply", ply_bytes(pts, cols))
        report = {
            "capture": str(capture.path) if capture.path else None,
            "size": list(capture.size),
            "timings_s": result.timings,
            "counts": {
                "sparse_points": len(result.sparse),
                "kept": result.sparse.n_kept,
                "valid_dense_pixels": int(np.count_nonzero(np.isfinite(result.depth))),
            },
            "sparse_method": result.sparse.method,
            "sparse_info": result.sparse.info,
            "prior": result.prior_name,
            "alignment": result.alignment,
            "metrics": result.metrics,
            "notes": result.notes,
        }
        report.update(extra_report or {})
        atomic_write_json(tmp / "report.json", json.loads(json.dumps(report, default=json_default)))
    return out
