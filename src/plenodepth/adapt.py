"""Adapt a Microlens Depth Network to one camera: ``plenodepth adapt`` (issue #15, item 4).

:func:`adapt` turns a ``calibration.json`` with a camera block into a model for exactly that
camera, in five resumable steps::

    1 simulate   N training captures of the camera (its grid and optics, centred crops): a
                 share in the planes layout, the rest random scenes; plus M held-back random
                 captures from another seed, never trained on
    2 stacks     the flower-stack set of the training captures, train / val split by capture
    3 train      fine-tune the base model (TrainConfig(init=base, target="apparent"), a short
                 cosine schedule at a low learning rate); the trainer picks the best val epoch
                 and calibrates the card's max_uncertainty on the val captures of this camera
    4 evaluate   the base and the adapted model on the same held-back captures, through the
                 pipeline's network stage (the code path of ``plenodepth predict``): kept-lens
                 relative error in virtual depth, metric MARE, delta1, coverage
    5 export     MODEL_DIR/model.safetensors + model.json: the trainer's card with an
                 ``adapted`` block (base, camera, captures, seeds, wall time, held-back scores)

The result is always camera-independent (apparent virtual depth: a metric base is re-mapped by
the trainer), so its card carries an envelope (that of this camera) instead of a camera identity.

``MODEL_DIR`` layout::

    model.safetensors, model.json    the adapted network and its card
    .plenodepth-manifest.json        what adapt wrote (``--force`` replaces only that)
    work/adapt.json                  the run's settings and per-step seconds (the resume state)
    work/captures/random/scene_*     training captures, random layout
    work/captures/planes/scene_*     training captures, planes layout
    work/held_back/scene_*           held-back captures (another seed)
    work/stacks/                     the flower-stack set
    work/run/                        the fine-tuning run (checkpoints, metrics.csv, model)

Resume (``resume=True``): every step skips what is complete - capture folders already written
(each is written atomically), the stack set (built atomically), the training run (continued
from its last checkpoint) - and the settings must be those the run started with. Step seconds
add up across sessions into the card's ``adapted.wall_s``.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import json
import math
import os
import shutil
import sys
import time
import warnings
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from .errors import PlenodepthError

if TYPE_CHECKING:  # the module stays light: `plenodepth adapt --help` reads its defaults
    import numpy as np

    from .calibration import Calibration
    from .optics import Camera

#: The manifest plenodepth writes into its outputs (:data:`plenodepth.io.MANIFEST`).
MANIFEST = ".plenodepth-manifest.json"

STATE_FORMAT = "plenodepth-adapt"
STATE_VERSION = 1
#: Default centred crop (pixels): one capture renders in a few seconds at 8 rays per pixel on a
#: 2-core machine (about 5 s), and holds about 20 x 20 micro-images on a 23.5 px camera.
DEFAULT_CROP_PX = 512
#: Scene-dataset seeds are ``SEED_BASE + 3 * seed + k`` (k = 0 random training scenes, 1 planes,
#: 2 held back): away from the shipped model's (100, 500, 700, 7000) and the camera benchmark's
#: (93000 + 100000 k).
SEED_BASE = 61_000
STEPS = ("simulate", "stacks", "train", "evaluate", "export")

# Folders inside MODEL_DIR.
WORK = "work"
STATE = "adapt.json"
_RANDOM, _PLANES, _HELD = "captures/random", "captures/planes", "held_back"
_STACKS, _RUN = "stacks", "run"
#: AdaptConfig fields that do not change what a run computes: a resume may change them.
_RUNTIME = ("device", "threads")


@dataclass(frozen=True)
class AdaptConfig:
    """Options of :func:`adapt` (the flags of ``plenodepth adapt``)."""

    #: Training captures (train + val) of the camera, and held-back captures to score on.
    #: 128 (about 43k training stacks at the default crop) took 12.4 min on 2 busy cores from
    #: mdn-any and beat 64 (6.7 min) at every coverage on eval_cameras' held-out r12-a captures
    #: (virtual-depth error at 50 / 63 % of the lenses: 3.71 / 4.84 % against 4.11 / 4.97 %);
    #: with 64 the fine-tune over-fits after 6 epochs (train loss still falling, val flat).
    captures: int = 128
    held_back: int = 6
    #: Share of the training captures in the planes layout (textured planes over the range).
    planes_fraction: float = 0.25
    #: Centred sensor crop ``(W, H)`` rendered; None: :data:`DEFAULT_CROP_PX` square, clipped
    #: to the sensor.
    size: tuple[int, int] | None = None
    samples: int = 8
    epochs: int = 8
    lr: float = 3e-4
    batch_size: int = 128
    #: Share of the training captures that form the val split (epoch choice, uncertainty
    #: threshold).
    val_fraction: float = 0.2
    seed: int = 0
    device: str = "auto"
    max_batches_per_epoch: int | None = None
    #: torch threads of training and evaluation; None: :func:`default_threads`. Rendering
    #: always runs on one (the renderer's choice).
    threads: int | None = None

    def __post_init__(self) -> None:
        if self.captures < 2:
            raise PlenodepthError(
                f"--captures must be at least 2 (train and val), got {self.captures}"
            )
        if self.held_back < 1:
            raise PlenodepthError(f"--held-back must be at least 1, got {self.held_back}")
        if not 0.0 <= self.planes_fraction <= 1.0:
            raise PlenodepthError(f"planes fraction must be in [0, 1], got {self.planes_fraction}")
        if not 0.0 < self.val_fraction < 1.0:
            raise PlenodepthError(f"val fraction must be in (0, 1), got {self.val_fraction}")
        if self.size is not None:
            w, h = (int(v) for v in self.size)
            if w < 1 or h < 1:
                raise PlenodepthError(f"--size must be positive, got {w} x {h}")
            object.__setattr__(self, "size", (w, h))
        for name in ("samples", "epochs", "batch_size"):
            if int(getattr(self, name)) < 1:
                raise PlenodepthError(f"--{name.replace('_', '-')} must be at least 1")
        if not (math.isfinite(self.lr) and self.lr > 0):
            raise PlenodepthError(f"--lr must be positive, got {self.lr}")
        if self.seed < 0:
            raise PlenodepthError(f"--seed must be non-negative, got {self.seed}")
        if self.threads is not None and self.threads < 1:
            raise PlenodepthError(f"--threads must be at least 1, got {self.threads}")

    @property
    def n_planes(self) -> int:
        """Training captures in the planes layout (the rest are random scenes)."""
        return min(int(math.floor(self.captures * self.planes_fraction + 0.5)), self.captures)

    @property
    def seeds(self) -> dict[str, int]:
        """Dataset seeds of the random training scenes, the planes and the held-back scenes."""
        base = SEED_BASE + 3 * int(self.seed)
        return {"random": base, "planes": base + 1, "held_back": base + 2}

    def crop(self, camera: Camera) -> tuple[int, int]:
        """The crop rendered for ``camera``: :attr:`size`, or the default clipped to its
        sensor; a crop larger than the sensor is refused."""
        w0, h0 = camera.sensor_px
        if self.size is None:
            return min(DEFAULT_CROP_PX, w0), min(DEFAULT_CROP_PX, h0)
        w, h = self.size
        if w > w0 or h > h0:
            raise PlenodepthError(
                f"--size {w} {h} is larger than the camera's sensor ({w0} x {h0}); give a "
                "crop inside it"
            )
        return w, h

    @property
    def torch_threads(self) -> int:
        return self.threads if self.threads is not None else default_threads()

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["size"] = None if self.size is None else list(self.size)
        return d


def default_threads() -> int:
    """Torch threads for training: half the cores, at most 8, and one on a 2-core machine,
    where a second thread that other processes deschedule stalls every op at a barrier (the
    shipped model's fine-tuning on 2 busy cores ran at 26-49 stacks/s on two threads)."""
    return max(1, min((os.cpu_count() or 1) // 2, 8))


@dataclass(frozen=True)
class AdaptResult:
    """What :func:`adapt` produced."""

    model: Path
    card: Any  # plenodepth.sparse.card.ModelCard
    #: Held-back scores: ``{"base": {...}, "adapted": {...}}`` (see :func:`score_held_back`).
    held_back: dict[str, Any]
    #: Seconds each step took, summed over every session of the run.
    seconds: dict[str, float]
    #: Steps that were already complete when this call started (resume).
    skipped: tuple[str, ...] = ()
    notes: list[str] = field(default_factory=list)

    @property
    def wall_s(self) -> float:
        return float(sum(self.seconds.values()))

    def summary(self) -> str:
        """The base and the adapted model on the held-back captures, side by side."""
        return format_comparison(self.held_back, self.card.extra.get("adapted", {}))


# ---------------------------------------------------------------------------- inputs
def resolve_camera(camera: str | os.PathLike[str] | Calibration) -> tuple[Calibration, str]:
    """The calibration to adapt to and how to name its source. ``camera`` is a
    ``calibration.json`` (or a capture folder holding one), a camera preset or a
    :class:`Calibration`; it must have a camera block (metric optics)."""
    from .calibration import Calibration, load_calibration
    from .optics import Camera

    if isinstance(camera, Calibration):
        calib, where = camera, "calibration"
    elif isinstance(camera, str) and camera.lower() in Camera.preset_names():
        return Calibration.for_camera(Camera.preset(camera)), camera.lower()
    else:
        path = Path(camera)
        if path.is_dir():
            path = path / "calibration.json"
        calib, where = load_calibration(path), str(path)
    calib.require_camera("adapt", where)
    return calib, where


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _base_model(base: str | os.PathLike[str] | None) -> tuple[Path, Any, Any]:
    """``(path, net, card)`` of the base model (None: the shipped default)."""
    from .sparse.inference import default_model_path, resolve_model

    path = default_model_path() if base is None else Path(base)
    if path.is_dir():
        path = path / "model.safetensors"
    net, card = resolve_model(None if base is None else path)
    return path.resolve(), net, card


# ---------------------------------------------------------------------------- run state
class _Run:
    """MODEL_DIR, its work folder and the resume state (``work/adapt.json``)."""

    def __init__(self, out: Path, settings: dict[str, Any], resume: bool, force: bool) -> None:
        self.out, self.work = out, out / WORK
        self.state_path = self.work / STATE
        self.settings = settings
        #: Steps this session found complete and skipped.
        self.skipped: list[str] = []
        self.state = self._open(resume, force)

    def _open(self, resume: bool, force: bool) -> dict[str, Any]:
        from .io import read_manifest

        out = self.out
        if out.exists() and not out.is_dir():
            raise PlenodepthError(f"{out} exists and is not a folder; choose another output path")
        busy = out.is_dir() and any(out.iterdir())
        ours = read_manifest(out) is not None or self.state_path.is_file()
        if busy and force:
            if not ours:
                raise PlenodepthError(
                    f"{out} holds files plenodepth did not write (no {MANIFEST}); --force "
                    "replaces only plenodepth outputs: choose another output path"
                )
            self._remove_own()
        elif busy and not resume:
            if self.state_path.is_file():
                raise PlenodepthError(
                    f"{out} holds an adapt run; pass --resume to continue it or --force to "
                    "start over"
                )
            raise PlenodepthError(f"{out} already exists; choose another output path")
        elif busy and not self.state_path.is_file():
            raise PlenodepthError(
                f"{out} holds no adapt run to resume ({self.state_path} is missing); choose "
                "another output path"
            )
        if resume and self.state_path.is_file():
            state = self._read_state()
            self._check_settings(state.get("settings", {}))
            state["sessions"] = int(state.get("sessions", 0)) + 1
        else:
            state = {"format": STATE_FORMAT, "version": STATE_VERSION,
                     "settings": self.settings, "seconds": {}, "sessions": 1}  # fmt: skip
        self.work.mkdir(parents=True, exist_ok=True)
        for tmp in sorted(self.work.rglob(".*.partial")):  # staging left by a killed session
            shutil.rmtree(tmp, ignore_errors=True)
        self._write_manifest([f"{WORK}/{STATE}"])
        self.save(state)
        return state

    def _read_state(self) -> dict[str, Any]:
        from .validation import read_json

        state = read_json(self.state_path, PlenodepthError, what="adapt state",
                          hint="; start over with --force")  # fmt: skip
        if not isinstance(state, dict) or state.get("format") != STATE_FORMAT:
            raise PlenodepthError(
                f"{self.state_path}: not a plenodepth adapt state; start over with --force"
            )
        return state

    def _check_settings(self, old: dict[str, Any]) -> None:
        """A resumed run must have the settings it started with (its captures, stacks and
        checkpoint were made with them)."""
        fix = "resume with the options it started with, or pass --force to start over"
        for key in sorted(set(old) | set(self.settings)):
            a, b = old.get(key), self.settings.get(key)
            if a == b:
                continue
            if key == "config" and isinstance(a, dict) and isinstance(b, dict):
                name = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))[0]
                raise PlenodepthError(
                    f"{self.state_path}: this run was started with --{name.replace('_', '-')} "
                    f"{_short(a.get(name))}, not {_short(b.get(name))}; {fix}"
                )
            what = {"calibration": "another camera calibration", "crop_px": "another crop",
                    "base_sha256": "another base model"}.get(key, f"another {key}")  # fmt: skip
            raise PlenodepthError(f"{self.state_path}: this run was started with {what}; {fix}")

    def _remove_own(self) -> None:
        """--force: remove what adapt writes (work/, the model, the manifest), nothing else."""
        shutil.rmtree(self.work, ignore_errors=True)
        for name in ("model.safetensors", "model.json", MANIFEST):
            with contextlib.suppress(FileNotFoundError):
                (self.out / name).unlink()

    def save(self, state: dict[str, Any] | None = None) -> None:
        from .io import atomic_write_json

        if state is not None:
            self.state = state
        atomic_write_json(self.state_path, self.state)

    def add_seconds(self, step: str, seconds: float) -> None:
        s = self.state.setdefault("seconds", {})
        s[step] = round(float(s.get(step, 0.0)) + seconds, 3)
        self.save()

    def done(self, step: str) -> bool:
        return step in self.state.get("done", [])

    def mark_done(self, step: str) -> None:
        done = self.state.setdefault("done", [])
        if step not in done:
            done.append(step)
        self.save()

    @contextlib.contextmanager
    def timed(self, step: str) -> Iterator[None]:
        """Charge the step's seconds to the state, also when interrupted."""
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.add_seconds(step, time.perf_counter() - t0)

    def _write_manifest(self, files: list[str]) -> None:
        from . import __version__
        from .io import MANIFEST_FORMAT, atomic_write_json

        atomic_write_json(self.out / MANIFEST, {
            "format": MANIFEST_FORMAT, "version": 1,
            "created_by": f"plenodepth {__version__} adapt", "files": sorted(files),
        })  # fmt: skip

    def write_manifest(self) -> None:
        files = [p.relative_to(self.out).as_posix() for p in self.out.rglob("*")
                 if p.is_file() and not p.is_symlink() and p.name != MANIFEST
                 and (p.parent == self.out and p.name.startswith("model.")
                      or self.work in p.parents)]  # fmt: skip
        self._write_manifest(files)


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


# ---------------------------------------------------------------------------- steps
@contextlib.contextmanager
def _torch_threads(n: int) -> Iterator[None]:
    from .simulate.render import torch_threads

    with torch_threads(n):
        yield


def _say(progress: bool, text: str) -> None:
    if progress:
        print(text, file=sys.stderr, flush=True)


def _scene_jobs(root: Path, config: AdaptConfig) -> list[tuple[Path, int, int, str, int]]:
    """``(folder root, n, dataset seed, layout, index)`` of every capture adapt renders."""
    seeds = config.seeds
    n_random = config.captures - config.n_planes
    jobs = [(root / _RANDOM, n_random, seeds["random"], "random", i) for i in range(n_random)]
    jobs += [(root / _PLANES, config.n_planes, seeds["planes"], "planes", i)
             for i in range(config.n_planes)]  # fmt: skip
    jobs += [(root / _HELD, config.held_back, seeds["held_back"], "random", i)
             for i in range(config.held_back)]  # fmt: skip
    return jobs


def _folder(job: tuple[Path, int, int, str, int]) -> Path:
    return job[0] / f"scene_{job[4]:04d}"


def simulate_step(
    run: _Run, calib: Calibration, config: AdaptConfig, progress: bool
) -> tuple[list[Path], list[Path]]:
    """Render the captures that are not there yet; the (training, held-back) folders."""
    from tqdm import tqdm

    from .simulate.dataset import simulate_dataset

    jobs = _scene_jobs(run.work, config)
    todo = [j for j in jobs if not (_folder(j) / "capture.json").is_file()]
    if not todo:
        run.skipped.append("simulate")
    for j in todo:  # a half-written folder (killed mid-write) is not a capture: render it again
        if _folder(j).exists():
            shutil.rmtree(_folder(j))
    bar = tqdm(total=len(jobs), initial=len(jobs) - len(todo), desc="adapt simulate",
               unit="capture", disable=not progress, file=sys.stderr)  # fmt: skip
    with run.timed("simulate"), bar:
        for root, n, seed, layout, i in todo:
            bar.set_postfix_str(f"{root.name}/scene_{i:04d}")
            simulate_dataset(root, n, seed, camera=calib, samples=config.samples,
                             layout=layout, shard=(i, n), progress=False)  # fmt: skip
            bar.update(1)
    run.mark_done("simulate")
    folders = [_folder(j) for j in jobs]
    return folders[: config.captures], folders[config.captures :]


def stacks_step(
    run: _Run, train_folders: Sequence[Path], rings: int, size: int, config: AdaptConfig,
    progress: bool,
) -> Path:
    """The stack set of the training captures (train / val by capture, no test split: the
    held-back captures are the test)."""
    from .stacks.dataset import BuildConfig, build_dataset

    out = run.work / _STACKS
    if (out / "dataset.json").is_file():
        run.skipped.append("stacks")
        run.mark_done("stacks")
        return out
    if out.exists():  # not a finished set (build_dataset writes it in one rename)
        shutil.rmtree(out)
    cfg = BuildConfig(rings=rings, size=size, split_seed=int(config.seed), test_fraction=0.0,
                      val_fraction=config.val_fraction)  # fmt: skip
    with run.timed("stacks"):
        build_dataset(list(train_folders), out, cfg, progress=progress,
                      command="plenodepth adapt (stacks step)")  # fmt: skip
    run.mark_done("stacks")
    return out


def train_config(base_path: Path, config: AdaptConfig) -> Any:
    """The fine-tuning recipe: TrainConfig(init=base, target="apparent"), cosine, low lr."""
    from .sparse.train import TrainConfig

    return TrainConfig(
        epochs=config.epochs, batch_size=config.batch_size, lr=config.lr, seed=int(config.seed),
        lr_schedule="cosine", init=str(base_path), target="apparent", device=config.device,
        max_batches_per_epoch=config.max_batches_per_epoch,
    )  # fmt: skip


def train_step(
    run: _Run, dataset: Path, base_path: Path, config: AdaptConfig, command: str, progress: bool
) -> Path:
    """Fine-tune (continuing from the last checkpoint of an interrupted session)."""
    from .sparse.train import train

    out = run.work / _RUN
    model = out / "model.safetensors"
    if run.done("train") and model.is_file():
        run.skipped.append("train")
        return model
    resume = (out / "checkpoints" / "last.safetensors").is_file() and (
        out / "checkpoints" / "last.json"
    ).is_file()
    if not resume and out.exists():  # died before its first checkpoint: start it afresh
        shutil.rmtree(out)
    if resume:
        with contextlib.suppress(OSError, ValueError, KeyError, TypeError):
            meta = json.loads((out / "checkpoints" / "last.json").read_text(encoding="utf-8"))
            done = int(meta["trainer"]["epoch"]) + 1
            _say(progress, f"continuing the training run after epoch {done}/{config.epochs}")
    with run.timed("train"), _torch_threads(config.torch_threads):
        train(dataset, out, train_config(base_path, config), resume=resume, command=command,
              progress=progress)  # fmt: skip
    if not model.is_file():
        raise PlenodepthError(f"{out}: training exported no model")
    run.mark_done("train")
    return model


# ---------------------------------------------------------------------------- evaluation
def score_lenses(
    camera: Camera, z: np.ndarray, gt: np.ndarray, kept: np.ndarray
) -> dict[str, Any]:
    """Kept-lens scores of sparse depths ``z`` against ``gt`` (metres, one per lens):
    ``v_rel_error`` (mean ``|v - v_gt| / v_gt``, ``v = camera.virtual_depth(z)``), metric
    ``mare``, ``delta1`` and ``rmse_cm``, and ``coverage`` (kept lenses with ground truth over
    all lenses with ground truth). The definitions of ``benchmarks/eval_cameras.py``."""
    import numpy as np

    from .metrics import depth_metrics

    z, gt = np.asarray(z, np.float64), np.asarray(gt, np.float64)
    kept = np.asarray(kept, bool)
    valid = np.isfinite(gt) & (gt > 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        v, v_gt = camera.virtual_depth(z), camera.virtual_depth(gt)
        rel_v = np.abs(v - v_gt) / np.abs(v_gt)
    sel = kept & valid & np.isfinite(rel_v)
    m = depth_metrics(z, gt, mask=kept)
    return {
        "v_rel_error": float(np.mean(rel_v[sel])) if sel.any() else math.nan,
        "mare": float(m["mare"]), "delta1": float(m["delta1"]), "rmse_cm": float(m["rmse_cm"]),
        "coverage": float((kept & valid).sum() / max(int(valid.sum()), 1)),
        "kept": int((kept & valid).sum()), "lenses": int(valid.sum()),
    }  # fmt: skip


def score_held_back(
    folders: Sequence[Path],
    models: dict[str, str | os.PathLike[str] | None],
    device: str = "auto",
    progress: bool = True,
) -> dict[str, Any]:
    """Each model (name -> weights, None: shipped) on the same captures, through the pipeline's
    network stage (``plenodepth predict``'s code path: the card's texture and uncertainty
    filters, the capture's optics). Per model: the pooled :func:`score_lenses` of every
    capture's lenses, per-capture scores, or ``refused`` with the reason when the model does not
    run on this camera."""
    import numpy as np
    from tqdm import tqdm

    from .capture import load_capture
    from .errors import ModelError
    from .pipeline import Pipeline, PipelineConfig

    pipe = Pipeline(PipelineConfig(device=device, prior="guided"),
                    models={k: None if v is None else str(v) for k, v in models.items()})
    pooled: dict[str, list[tuple[np.ndarray, np.ndarray, np.ndarray]]] = {k: [] for k in models}
    per: dict[str, list[dict[str, Any]]] = {k: [] for k in models}
    refused: dict[str, str] = {}
    notes: dict[str, list[str]] = {k: [] for k in models}
    camera = None
    for folder in tqdm(list(folders), desc="adapt evaluate", unit="capture",
                       disable=not progress, file=sys.stderr):  # fmt: skip
        cap = load_capture(folder)
        camera = cap.camera
        if camera is None or cap.depth_gt is None:
            raise PlenodepthError(
                f"{folder}: scoring needs the capture's optics (a calibration.json camera "
                "block) and its ground truth (depth_gt.npy)"
            )
        shot = pipe.shot(cap, str(folder))
        for key in models:
            if key in refused:
                continue
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                try:
                    sparse = shot.network(key)
                except ModelError as exc:
                    refused[key] = " ".join(str(exc).split())
                    continue
            notes[key] += [f"{folder.name}: {w.message}" for w in caught]
            gt = sparse.gt_at(cap.depth_gt)
            pooled[key].append((sparse.z_m, gt, sparse.kept))
            per[key].append({"capture": folder.name,
                             **score_lenses(camera, sparse.z_m, gt, sparse.kept)})  # fmt: skip
    out: dict[str, Any] = {}
    for key in models:
        if key in refused:
            out[key] = {"refused": refused[key]}
            continue
        z, g, k = (np.concatenate([p[i] for p in pooled[key]]) for i in range(3))
        assert camera is not None
        out[key] = {**score_lenses(camera, z, g, k), "captures": per[key],
                    **({"notes": notes[key]} if notes[key] else {})}  # fmt: skip
    return out


def format_comparison(held_back: dict[str, Any], adapted: dict[str, Any] | None = None) -> str:
    """The held-back table: one row per measure, one column per model."""
    adapted = adapted or {}
    names = list(held_back)
    rows = [("v rel. error (kept)", "v_rel_error", True), ("metric MARE (kept)", "mare", True),
            ("delta1 (kept)", "delta1", True), ("coverage", "coverage", True),
            ("kept lenses", "kept", False)]  # fmt: skip
    crop = adapted.get("crop_px")
    head = (f"held-back captures: {len(adapted.get('held_back', {}).get('captures', []))} of "
            f"camera {adapted.get('camera', '?')}"
            + (f" ({crop[0]}x{crop[1]} crop)" if crop else ""))  # fmt: skip
    label = {"base": f"base ({adapted.get('base', {}).get('name') or 'model'})",
             "adapted": "adapted"}  # fmt: skip
    width = max(14, *(len(label.get(n, n)) + 2 for n in names))
    lines = [head, f"{'':22s}" + "".join(f"{label.get(n, n):>{width}s}" for n in names)]
    for text, key, pct in rows:
        cells = []
        for n in names:
            s = held_back[n]
            if "refused" in s:
                cells.append(f"{'refused':>{width}s}")
                continue
            v = s.get(key, math.nan)
            cell = f"{100 * v:.2f} %" if pct else f"{int(v)}"
            cells.append(f"{cell if v == v else 'n/a':>{width}s}")
        lines.append(f"{text:22s}" + "".join(cells))
    for n in names:
        if "refused" in held_back[n]:
            lines.append(f"{label.get(n, n)} refused: {held_back[n]['refused']}")
    (base, cov_b), (new, cov_a) = ((held_back.get(k, {}).get("v_rel_error", math.nan),
                                     held_back.get(k, {}).get("coverage", math.nan))
                                    for k in ("base", "adapted"))  # fmt: skip
    if base < new and cov_b >= cov_a:  # the base dominates (False when either is NaN/refused)
        lines.append(
            f"note: the base model reads these held-back captures better (virtual-depth error "
            f"{100 * base:.2f} % against {100 * new:.2f} %, at {100 * cov_b:.0f} % coverage "
            f"against {100 * cov_a:.0f} %): keep using it for this camera, or adapt with more "
            "--captures"
        )
    return "\n".join(lines)


# ---------------------------------------------------------------------------- adapt
def adapt(
    camera: str | os.PathLike[str] | Calibration,
    out: str | os.PathLike[str],
    config: AdaptConfig | None = None,
    base: str | os.PathLike[str] | None = None,
    resume: bool = False,
    force: bool = False,
    progress: bool = True,
    command: str = "",
) -> AdaptResult:
    """Fine-tune ``base`` (None: the shipped model) to ``camera`` into ``out`` (see the module
    docs); the adapted model, its card and the held-back comparison."""
    from .simulate.dataset import resolve_calibration

    config = config or AdaptConfig()
    out = Path(out)
    calib, where = resolve_camera(camera)
    cam = calib.camera
    assert cam is not None
    crop = config.crop(cam)
    rendered = resolve_calibration(calib, crop)  # the checks of `simulate --camera` (pitch ...)
    base_path, base_net, base_card = _base_model(base)
    if out.resolve() in base_path.parents:
        raise PlenodepthError(
            f"the base model {base_path} lies inside {out}; choose another output path"
        )
    settings = json.loads(json.dumps({  # as the state file will hold it (lists, not tuples)
        "config": {k: v for k, v in config.to_dict().items() if k not in _RUNTIME},
        "crop_px": list(crop),
        "calibration": calib.to_dict(),
        "base_sha256": _sha256(base_path),
    }))  # fmt: skip
    run = _Run(out, settings, resume, force)
    say = functools.partial(_say, progress)
    say(f"adapt: camera {cam.name} ({where}), {crop[0]}x{crop[1]} crop, base "
        f"{base_card.name or base_path.name} ({base_card.target} depth) -> {out}")  # fmt: skip
    try:
        say(f"[1/5] simulate {config.captures} training captures ({config.n_planes} planes) and "
            f"{config.held_back} held back, {config.samples} rays per pixel")  # fmt: skip
        train_folders, held_folders = simulate_step(run, rendered, config, progress)
        say("[2/5] stacks" + (" (done)" if run.done("stacks") else ""))
        rings, size = base_net.config.rings, base_net.config.size
        dataset = stacks_step(run, train_folders, rings, size, config, progress)
        say(f"[3/5] fine-tune: {config.epochs} epochs, lr {config.lr:g} cosine, apparent "
            "virtual depth" + (" (done)" if run.done("train") else ""))  # fmt: skip
        model_path = train_step(run, dataset, base_path, config, command, progress)
        say(f"[4/5] evaluate the base and the adapted model on {config.held_back} held-back "
            "captures")  # fmt: skip
        with run.timed("evaluate"), _torch_threads(config.torch_threads):
            models = {"base": base_path, "adapted": model_path}
            held = score_held_back(held_folders, models, config.device, progress)
        say("[5/5] export")
        card = _export(run, model_path, base_path, base_card, cam.name, where, crop, config,
                       held, held_folders, command)  # fmt: skip
    except KeyboardInterrupt:
        say(f"adapt: interrupted; continue with --resume (it keeps the finished captures, the "
            f"stack set and the last training checkpoint in {run.work})")  # fmt: skip
        raise
    return AdaptResult(model=out / "model.safetensors", card=card, held_back=held,
                       seconds=dict(run.state["seconds"]), skipped=tuple(run.skipped))  # fmt: skip


def _export(
    run: _Run, model_path: Path, base_path: Path, base_card: Any, camera_name: str, where: str,
    crop: tuple[int, int], config: AdaptConfig, held: dict[str, Any],
    held_folders: Sequence[Path], command: str,
) -> Any:
    """MODEL_DIR/model.safetensors + model.json: the trainer's card, named for the camera,
    with the ``adapted`` block; then the manifest."""
    from . import __version__
    from .io import atomic_write_bytes, atomic_write_json
    from .sparse.card import ModelCard

    out = run.out
    card = ModelCard.read(model_path)
    seconds = {k: round(float(v), 1) for k, v in run.state.get("seconds", {}).items()}
    block = {
        "base": {"path": str(base_path), "name": base_card.name or None,
                 "target": base_card.target, "sha256": run.settings["base_sha256"]},
        "camera": camera_name,
        "calibration": where,
        "crop_px": list(crop),
        "samples": config.samples,
        "captures": {"random": config.captures - config.n_planes, "planes": config.n_planes,
                     "held_back": config.held_back,
                     "splits": {k: v.get("captures") for k, v in
                                card.training.get("splits", {}).items()}},
        "seeds": config.seeds,
        "epochs": config.epochs,
        "lr": config.lr,
        "config": config.to_dict(),
        "wall_s": round(sum(seconds.values()), 1),
        "step_seconds": seconds,
        "sessions": int(run.state.get("sessions", 1)),
        "held_back": {"captures": [p.relative_to(out).as_posix() for p in held_folders],
                      "seed": config.seeds["held_back"], **held},
        "command": command,
        "plenodepth": __version__,
    }  # fmt: skip
    name = f"mdn-adapted-{camera_name}" if camera_name else "mdn-adapted"
    card = replace(card, name=name, extra={**card.extra, "adapted": block})
    atomic_write_bytes(out / "model.safetensors", model_path.read_bytes())
    atomic_write_json(out / "model.json", card.to_dict())
    run.mark_done("export")
    run.write_manifest()
    return card
