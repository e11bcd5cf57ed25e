"""``plenodepth benchmark``: the paper's whole protocol on simulated data anyone can regenerate.

Steps (each reuses its result from the work folder when the same configuration made it):

1. render ``n_captures`` r5-like captures with a fixed seed (``simulate_dataset``, sharded over
   ``jobs`` processes);
2. build one flower-stack set per ring count (``build_dataset``), split image-wise
   ``n_train / n_test`` with a fixed split seed (the same split for every ring count);
3. train the main network and each ablation with the library's ``train()``. Model selection
   (best epoch) uses a validation set of ``n_val`` captures carved from the TRAINING captures:
   the test captures are never seen before scoring;
4. score every method on the test captures (``evaluate_captures``) and write ``tables.md``,
   ``results.json`` and the figures into ``--out`` atomically.

Seeds never overlap those of the shipped weights' training data (read from their model card,
:func:`shipped_training_seeds`), so the shipped weights are scored as an extra Table I row.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from .. import __version__
from ..dense.align import ALIGN_METHODS
from ..errors import PlenodepthError
from ..io import atomic_write_json, refuse_overwrite

_SIMULATE_ARGS = re.compile(r"--scenes\s+(\d+)\s+--seed\s+(\d+)")


@dataclass(frozen=True)
class Ablation:
    """One network variant of Table II. The defaults are the shipped recipe (Laplace loss with
    its uncertainty filter, per-stack standardisation); ``paper-recipe`` is the paper's."""

    name: str
    rings: int = 1
    parallel_encoders: str = "none"
    loss: str = "laplace-nll"
    input_norm: str = "stack"


ABLATIONS: dict[str, Ablation] = {
    a.name: a
    for a in (
        Ablation("main"),
        Ablation("rings0", rings=0),
        Ablation("rings2", rings=2),
        Ablation("parallel-shared", parallel_encoders="shared"),
        Ablation("parallel-separate", parallel_encoders="separate"),
        Ablation("weighted-mask", loss="weighted-mask"),
        Ablation("paper-recipe", loss="masked-mse", input_norm="none"),
    )
}


@dataclass(frozen=True)
class Schedule:
    """Training schedule of every network in one benchmark (the same for each, for fairness)."""

    epochs: int
    max_batches_per_epoch: int | None
    model_preset: str = "cpu"
    batch_size: int = 128
    lr: float = 1e-3
    seed: int = 0

    def describe(self) -> str:
        per = (
            f"at most {self.max_batches_per_epoch} batches"
            if self.max_batches_per_epoch
            else "every training stack"
        )
        return (
            f"`{self.model_preset}` model preset, {self.epochs} epochs of {per} "
            f"({self.batch_size} stacks per batch), Adam lr {self.lr:g}, seed {self.seed}"
        )


@dataclass(frozen=True)
class BenchmarkPreset:
    """Everything that defines one benchmark run."""

    name: str
    description: str
    n_captures: int
    n_test: int
    size: tuple[int, int]
    samples: int
    seed: int
    schedule: Schedule
    ablations: tuple[str, ...]
    split_seed: int = 0
    n_val: int = 5
    aligners: tuple[str, ...] = ALIGN_METHODS
    camera: str = "r5-like"
    prior: str = "auto"
    jobs: int = 2
    threads_per_job: int = 1
    left_out: tuple[str, ...] = field(default_factory=tuple)

    def __post_init__(self) -> None:
        if not 1 <= self.n_test < self.n_captures:
            raise PlenodepthError(f"preset {self.name}: need 1 <= n_test < n_captures")
        unknown = [a for a in self.ablations if a not in ABLATIONS]
        if unknown or "main" not in self.ablations:
            raise PlenodepthError(
                f"preset {self.name}: ablations must include 'main', unknown: {unknown}"
            )

    @property
    def n_train(self) -> int:
        return self.n_captures - self.n_test

    def render_config(self) -> dict[str, Any]:
        return {
            "camera": self.camera,
            "n_captures": self.n_captures,
            "size": list(self.size),
            "samples": self.samples,
            "seed": self.seed,
            "plenodepth": __version__,
        }


PRESETS: dict[str, BenchmarkPreset] = {
    "mini": BenchmarkPreset(
        name="mini",
        description="smoke test: a few tiny captures, 1 epoch of a tiny model per ablation "
        "(its numbers are NOT a result)",
        n_captures=6,
        n_test=2,
        n_val=1,
        size=(256, 256),
        samples=4,
        seed=7,
        schedule=Schedule(epochs=1, max_batches_per_epoch=4, model_preset="tiny"),
        ablations=tuple(ABLATIONS),
        jobs=1,
    ),
    "lfs-sim": BenchmarkPreset(
        name="lfs-sim",
        description="the paper's LFS protocol on simulated r5-like captures: 59 captures, "
        "image-wise split 49 / 10, 1024 x 1024 centred sensor crops, 16 rays per pixel",
        n_captures=59,
        n_test=10,
        n_val=5,
        size=(1024, 1024),
        samples=16,
        seed=59059,
        schedule=Schedule(epochs=6, max_batches_per_epoch=300, model_preset="cpu"),
        ablations=("main", "rings0", "rings2", "parallel-shared", "weighted-mask", "paper-recipe"),
        jobs=2,
        left_out=(
            "parallel encoders with separate weights (one encoder per micro-image): on this "
            "CPU its first epoch had not finished after 5.5 min on one core, against about "
            "2.5-3 min per epoch for the shared variant, so the six epochs did not fit the "
            "CPU budget; `--preset mini` still trains and scores it end to end",
        ),
    ),
}


def shipped_training_seeds() -> list[tuple[int, int]]:
    """``(dataset seed, scene count)`` of every ``plenodepth simulate`` command in the shipped
    model cards' ``training.data_commands`` (every shipped network, and the data of the networks
    they were fine-tuned from, which their cards repeat)."""
    from ..sparse.card import ModelCard
    from ..sparse.inference import shipped_model_names, shipped_model_path

    cards = [ModelCard.read(shipped_model_path(name)) for name in shipped_model_names()]
    commands = [c for card in cards for c in card.training.get("data_commands", [])]
    found = [m for c in commands for m in _SIMULATE_ARGS.findall(c)]
    return [(int(seed), int(n)) for n, seed in found]


def shipped_scene_seeds() -> set[int]:
    from ..simulate.dataset import scene_seed

    return {scene_seed(s, i) for s, n in shipped_training_seeds() for i in range(n)}


def preset_scene_seeds(preset: BenchmarkPreset) -> set[int]:
    from ..simulate.dataset import scene_seed

    return {scene_seed(preset.seed, i) for i in range(preset.n_captures)}


def _key(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True).encode()).hexdigest()[:10]


def default_work_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "plenodepth" / "benchmark"


# ------------------------------------------------------------------------------ workers
def _pool(jobs: int) -> ProcessPoolExecutor:
    # spawn, not fork: a forked child would inherit torch's thread pools mid-state.
    return ProcessPoolExecutor(max_workers=jobs, mp_context=get_context("spawn"))


def _map(
    fn: Callable[[dict[str, Any]], Any],
    jobs_args: Sequence[dict[str, Any]],
    jobs: int,
    desc: str,
    progress: bool,
) -> list[Any]:
    """``fn`` over the argument dicts, in-process when ``jobs == 1``, else in a spawn pool."""
    bar = tqdm(total=len(jobs_args), desc=desc, unit="job", disable=not progress)
    out: list[Any] = []
    if jobs <= 1 or len(jobs_args) <= 1:
        for a in jobs_args:
            out.append(fn(a))
            bar.update()
    else:
        with _pool(min(jobs, len(jobs_args))) as pool:
            futures = [pool.submit(fn, a) for a in jobs_args]
            for f in futures:
                out.append(f.result())
                bar.update()
    bar.close()
    return out


def _set_threads(n: int | None) -> None:
    if n:
        import torch

        torch.set_num_threads(n)


def _render_shard(a: dict[str, Any]) -> float:
    from ..simulate.dataset import simulate_dataset

    _set_threads(a.get("threads"))
    t0 = time.perf_counter()
    simulate_dataset(
        a["out"],
        a["n"],
        a["seed"],
        camera=a["camera"],
        size=a["size"],
        samples=a["samples"],
        shard=a["shard"],
        force=True,
        progress=a["progress"],
    )
    return time.perf_counter() - t0


def _build(a: dict[str, Any]) -> float:
    from ..stacks.dataset import BuildConfig, build_dataset

    _set_threads(a.get("threads"))
    t0 = time.perf_counter()
    # No stored val split: validation_loader carves the benchmark's own from train.
    cfg = BuildConfig(
        rings=a["rings"], split_seed=a["split_seed"], test_fraction=a["test_fraction"],
        val_fraction=0.0,
    )
    build_dataset(
        a["captures"], a["out"], cfg, force=True, progress=a["progress"], command=a["command"]
    )
    seconds = time.perf_counter() - t0
    atomic_write_json(Path(a["out"]) / "build.json", {"seconds": seconds})
    return seconds


def validation_loader(n_val: int) -> Callable[[str, str], dict[str, np.ndarray]]:
    """Split loader for ``train()``: "train" = the training captures but the last ``n_val``,
    "val" (what ``train()`` selects its best epoch on) = those ``n_val`` training captures,
    "test" = the set's test split (scored once by ``train()``, and by the benchmark itself).

    Captures are stored contiguously, so all are memory-map views, not copies.
    """
    from ..stacks.dataset import load_dataset_info, load_split_arrays

    def load(path: str, split: str) -> dict[str, np.ndarray]:
        if split == "test":
            return load_split_arrays(path, "test")
        arrays = load_split_arrays(path, "train")
        info = load_dataset_info(path)
        train_ids = info["splits"]["train"]["captures"]
        if len(train_ids) <= n_val:
            raise PlenodepthError(
                f"{path}: {len(train_ids)} training captures cannot spare {n_val} for validation"
            )
        first_val = int(info["captures"][train_ids[-n_val]]["offset"])
        sl = slice(first_val, None) if split == "val" else slice(0, first_val)
        return {k: v[sl] for k, v in arrays.items()}

    return load


def _train(a: dict[str, Any]) -> float:
    from ..sparse.model import ModelConfig
    from ..sparse.train import TrainConfig, train

    _set_threads(a.get("threads"))
    t0 = time.perf_counter()
    s, ab = a["schedule"], a["ablation"]
    model = ModelConfig.preset(
        s["model_preset"], rings=ab["rings"], parallel_encoders=ab["parallel_encoders"],
        input_norm=ab["input_norm"],
    )  # fmt: skip
    cfg = TrainConfig(
        epochs=s["epochs"],
        batch_size=s["batch_size"],
        lr=s["lr"],
        seed=s["seed"],
        loss=ab["loss"],
        lr_schedule="constant",  # the benchmark's schedule (TrainConfig's default is cosine)
        device="cpu",
        max_batches_per_epoch=s["max_batches_per_epoch"],
        model=model,
    )
    out = Path(a["out"])
    resume = (out / "checkpoints" / "last.safetensors").is_file()
    if out.exists() and not resume:
        shutil.rmtree(out)  # a run that died before its first checkpoint
    train(
        a["dataset"],
        out,
        cfg,
        resume=resume,
        command=a["command"],
        progress=a["progress"],
        load_arrays=validation_loader(a["n_val"]),
    )
    seconds = time.perf_counter() - t0
    atomic_write_json(out / "done.json", {"key": a["key"], "seconds": seconds})
    return seconds


# ------------------------------------------------------------------------------ the run
def _ensure_captures(p: BenchmarkPreset, work: Path, progress: bool) -> tuple[Path, float, bool]:
    key = _key(p.render_config())
    final = work / f"captures-{key}"
    marker = final / "render.json"
    if marker.is_file():
        made = json.loads(marker.read_text())
        if made.get("config") == p.render_config():
            return final, 0.0, True
    staging = work / f"captures-{key}.partial"
    shutil.rmtree(staging, ignore_errors=True)
    shards = max(1, p.jobs)
    args = [
        {
            "out": str(staging),
            "n": p.n_captures,
            "seed": p.seed,
            "camera": p.camera,
            "size": p.size,
            "samples": p.samples,
            "shard": (k, shards),
            "progress": progress and shards == 1,
            "threads": 1 if shards > 1 else None,
        }
        for k in range(shards)
    ]
    t0 = time.perf_counter()
    _map(_render_shard, args, p.jobs, "render", progress and shards > 1)
    seconds = time.perf_counter() - t0
    atomic_write_json(staging / "render.json", {"config": p.render_config(), "seconds": seconds})
    shutil.rmtree(final, ignore_errors=True)
    os.replace(staging, final)
    return final, seconds, False


def _ensure_datasets(
    p: BenchmarkPreset, captures: Path, work: Path, rings: Sequence[int], progress: bool
) -> tuple[dict[int, Path], dict[int, float]]:
    paths, todo = {}, []
    for r in rings:
        path = work / f"stacks-r{r}-{_key([captures.name, r, p.split_seed, p.n_test])}"
        paths[r] = path
        if not (path / "dataset.json").is_file():
            todo.append(
                {
                    "captures": str(captures),
                    "out": str(path),
                    "rings": r,
                    "split_seed": p.split_seed,
                    "test_fraction": p.n_test / p.n_captures,
                    "progress": progress and p.jobs <= 1,
                    "threads": 1 if p.jobs > 1 else None,
                    "command": f"plenodepth benchmark --preset {p.name} (rings {r})",
                }
            )
    seconds = _map(_build, todo, p.jobs, "stacks", progress and p.jobs > 1)
    return paths, {int(a["rings"]): round(s, 2) for a, s in zip(todo, seconds, strict=True)}


def recorded_seconds(marker: Path) -> float | None:
    """Seconds a reused step took when it was made (from its marker file), if recorded."""
    try:
        return float(json.loads(marker.read_text())["seconds"])
    except (OSError, KeyError, TypeError, ValueError):
        return None


def _ensure_models(
    p: BenchmarkPreset, datasets: dict[int, Path], work: Path, progress: bool
) -> tuple[dict[str, Path], dict[str, float]]:
    models, todo = {}, []
    for name in p.ablations:
        ab = ABLATIONS[name]
        spec = {
            "schedule": asdict(p.schedule),
            "ablation": asdict(ab),
            "n_val": p.n_val,
            "dataset": datasets[ab.rings].name,
        }
        key = _key(spec)
        out = work / f"runs-{p.name}" / f"{name}-{key}"
        models[name] = out / "model.safetensors"
        done = out / "done.json"
        if done.is_file() and json.loads(done.read_text()).get("key") == key:
            continue
        todo.append(
            {
                **spec,
                "key": key,
                "out": str(out),
                "dataset": str(datasets[ab.rings]),
                "progress": progress and p.jobs <= 1,
                "threads": p.threads_per_job if p.jobs > 1 else None,
                "command": f"plenodepth benchmark --preset {p.name} (ablation {name})",
            }
        )
    # Slowest first, so two workers finish together.
    todo.sort(
        key=lambda a: -(a["ablation"]["rings"] + (a["ablation"]["parallel_encoders"] != "none"))
    )
    if len(todo) == 1:  # runs in this process: give it every thread the workers would have had
        todo[0]["threads"] = p.jobs * p.threads_per_job if p.jobs > 1 else None
    seconds = _map(_train, todo, p.jobs, "train", progress and p.jobs > 1)
    names = [Path(a["out"]).name.rsplit("-", 1)[0] for a in todo]
    return models, {n: round(s, 2) for n, s in zip(names, seconds, strict=True)}


def _training_summary(models: dict[str, Path]) -> dict[str, Any]:
    from ..sparse.card import ModelCard

    out = {}
    for name, path in models.items():
        card = ModelCard.read(path) if path.with_suffix(".json").is_file() else ModelCard()
        done = path.parent / "done.json"
        out[name] = {
            "model": str(path),
            "validation_best": card.selection_metrics,
            "config": card.training.get("config"),
            "train_s": json.loads(done.read_text()).get("seconds") if done.is_file() else None,
        }
    return out


def _fmt_s(v: float | None) -> str:
    return "n/a" if v is None else f"{v:.0f} s"


def run_benchmark(
    preset: BenchmarkPreset | str,
    out: str | os.PathLike[str],
    work: str | os.PathLike[str] | None = None,
    force: bool = False,
    progress: bool = True,
    command: str = "",
) -> Path:
    """The whole benchmark (see module docs); returns ``out``."""
    from ..stacks.dataset import load_dataset_info
    from .evaluate import DENSE_FIGURE, SPARSE_FIGURE, tables_markdown
    from .methods import MethodSettings, SharedResources, build_methods
    from .protocol import evaluate_captures
    from .report import hardware, load_average, write_report

    p = PRESETS[preset] if isinstance(preset, str) else preset
    refuse_overwrite(out, force)  # before an hour of work, not after it
    overlap = preset_scene_seeds(p) & shipped_scene_seeds()
    if overlap:
        raise PlenodepthError(
            f"preset {p.name}: scene seeds {sorted(overlap)[:3]} were used to "
            "train the shipped weights; pick another seed"
        )
    work_dir = Path(work) if work is not None else default_work_dir() / p.name
    work_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    load_start = load_average()
    timings: dict[str, Any] = {}

    captures, timings["render_s"], reused = _ensure_captures(p, work_dir, progress)
    timings["render_reused"] = reused
    rings = sorted({ABLATIONS[a].rings for a in p.ablations})
    datasets, timings["build_s"] = _ensure_datasets(p, captures, work_dir, rings, progress)
    models, timings["train_s"] = _ensure_models(p, datasets, work_dir, progress)

    info = load_dataset_info(datasets[1])
    test_paths = [Path(c["path"]) for c in info["captures"] if c["split"] == "test"]
    train_names = [c["name"] for c in info["captures"] if c["split"] == "train"]
    keys = [("main", str(models["main"])), ("shipped", None)]
    keys += [(a, str(models[a])) for a in p.ablations if a != "main"]
    settings = MethodSettings(models=tuple(keys), prior=p.prior, random_seed=p.seed)
    shared = SharedResources(settings)
    methods = build_methods([k for k, _ in keys], p.aligners, shared.prior().name)
    t_eval = time.perf_counter()
    result = evaluate_captures(test_paths, methods, shared, "exact", progress)
    timings["evaluate_s"] = round(time.perf_counter() - t_eval, 2)
    wall = time.perf_counter() - t0
    timings["wall_s"] = round(wall, 1)
    # What every step cost when it was made (reused steps cost ~0 in this run).
    as_made = {
        "render_s": recorded_seconds(captures / "render.json"),
        "build_s": {r: recorded_seconds(d / "build.json") for r, d in datasets.items()},
        "train_s": {n: recorded_seconds(m.parent / "done.json") for n, m in models.items()},
    }
    timings["steps_as_made"] = as_made

    hw = hardware()
    n_stacks = {r: load_dataset_info(d)["splits"] for r, d in datasets.items()}
    preamble = [
        f"Preset **{p.name}**: {p.description}.",
        "",
        f"Command: `{command or f'plenodepth benchmark --preset {p.name}'}`",
        "",
        f"Hardware: {hw}. Load average (1/5/15 min) at start {load_start}, at end "
        f"{load_average()} (the machine is shared).",
        "",
        f"Wall time of this run: **{wall / 60:.1f} min** (render {timings['render_s']:.0f} s"
        f"{' (reused)' if reused else ''}, stacks {sum(timings['build_s'].values()):.0f} s, "
        f"training {sum(timings['train_s'].values()):.0f} s, evaluation "
        f"{timings['evaluate_s']:.0f} s; steps reused from the work folder cost ~0 here). "
        f"Each step as it was first made: render {_fmt_s(as_made['render_s'])} (elapsed, "
        f"{p.jobs} processes), stacks "
        f"{_fmt_s(sum(v or 0.0 for v in as_made['build_s'].values()))} and training "
        f"{_fmt_s(sum(v or 0.0 for v in as_made['train_s'].values()))} (both summed over "
        f"jobs, up to {p.jobs} of which ran at once).",
        "",
        f"Data: {p.n_captures} simulated {p.camera} captures, {p.size[0]} x {p.size[1]} px "
        f"centred sensor crops, {p.samples} rays per pixel, dataset seed {p.seed} (scene seeds "
        "disjoint from the shipped weights' training data); image-wise split "
        f"{p.n_train} / {p.n_test} (split seed {p.split_seed}); ring-1 stacks: "
        f"{n_stacks[1]['train']['count']} train, {n_stacks[1]['test']['count']} test. Ground "
        "truth: the simulator's exact depth (the paper used stereo).",
        "",
        f"Training schedule (CPU, shorter than the paper's 125 epochs on a V100): "
        f"{p.schedule.describe()}, for every network. The best epoch is chosen on {p.n_val} "
        f"validation captures taken from the {p.n_train} training captures (trained on the "
        f"other {p.n_train - p.n_val}); the {p.n_test} test captures are only used for scoring.",
    ]
    if p.left_out:
        preamble += ["", "Left out: " + "; ".join(p.left_out) + "."]
    md = tables_markdown(result, f"Benchmark `{p.name}`: Tables I and II", preamble)
    extra = {
        "preset": asdict(p),
        "command": command,
        "hardware": hw,
        "load_average": {"start": load_start, "end": load_average()},
        "timings": timings,
        "work_dir": str(work_dir),
        "captures_dir": str(captures),
        "datasets": {str(r): str(d) for r, d in datasets.items()},
        "split": {
            "train": train_names,
            "test": [t.name for t in test_paths],
            "validation_for_model_selection": train_names[-p.n_val :],
        },
        "training": _training_summary(models),
    }
    return write_report(out, result, md, extra, SPARSE_FIGURE, DENSE_FIGURE, force=force)
