"""Full-sensor single shot: per-stage and total wall time of ``run_pipeline``, against a baseline.

Runs the same capture through this tree and through a baseline commit (default 35ebf2b, the
state before the speed work) checked out in a git worktree, alternating the two ``--repeats``
times in fresh processes so that both see the same machine load, and keeps each stage's fastest
time. Prints ONE JSON line: per-stage seconds for both, the total ratio, and the dense and
sparse MARE of both (the speed work must not change the numbers).

``python benchmarks/bench_pipeline.py [--capture DIR] [--size 2048 2048] [--baseline REV]
[--repeats 2] [--prior guided] [--dense align|solver]``. Without ``--capture`` it renders one
r5-like scene of ``--size`` (8 samples per pixel) into a temporary folder first.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

#: Runs in a fresh interpreter, so that imports are timed like a user's first shot.
#: torch and OpenCV are imported first and timed apart: the baseline imports torch with the
#: pipeline module, this tree only inside the shot, so charging the import to whichever imports
#: it would compare import orders, not shots. ``process_s`` adds it back for both.
CHILD = r"""
import json, sys, time
tt = time.perf_counter()
import cv2, numpy, torch
t0 = time.perf_counter()
from plenodepth.capture import load_capture
from plenodepth.pipeline import PipelineConfig, run_pipeline
from plenodepth.metrics import depth_metrics
cap = load_capture(sys.argv[1])
t1 = time.perf_counter()
res = run_pipeline(cap, PipelineConfig(prior=sys.argv[2], device="cpu", **json.loads(sys.argv[3])))
t2 = time.perf_counter()
sp = res.sparse
g = sp.gt_at(cap.depth_gt)
out = {"timings": res.timings, "import_torch_s": t0 - tt, "import_and_load_s": t1 - t0,
       "shot_s": t2 - t1, "process_s": t2 - tt,
       "dense_mare": depth_metrics(res.depth, cap.depth_gt)["mare"],
       "sparse_mare": depth_metrics(sp.z_m, g, mask=sp.kept)["mare"]}
print("RESULT " + json.dumps(out))
"""


def _worktree(rev: str) -> Path:
    """A detached worktree of ``rev`` under the temp folder (reused across runs)."""
    sha = subprocess.run(
        ["git", "-C", str(REPO), "rev-parse", "--short", rev],
        check=True, capture_output=True, text=True,
    ).stdout.strip()  # fmt: skip
    path = Path(tempfile.gettempdir()) / f"plenodepth-{sha}"
    if not (path / "src" / "plenodepth").is_dir():
        subprocess.run(
            ["git", "-C", str(REPO), "worktree", "add", "--detach", str(path), sha],
            check=True, capture_output=True,
        )  # fmt: skip
    return path


def _run(
    src: Path, capture: Path, prior: str, extra: dict[str, str] | None = None
) -> dict[str, object]:
    env = dict(os.environ, PYTHONPATH=str(src))
    done = subprocess.run(
        [sys.executable, "-c", CHILD, str(capture), prior, json.dumps(extra or {})],
        check=True, capture_output=True, text=True, env=env,
    )  # fmt: skip
    line = next(x for x in done.stdout.splitlines() if x.startswith("RESULT "))
    return json.loads(line[len("RESULT ") :])


def _render(size: tuple[int, int], folder: Path) -> Path:
    from plenodepth.simulate import Scene, render_capture
    from plenodepth.simulate.dataset import resolve_camera

    cam = resolve_camera("r5-like", size)
    seed = 92000  # a held-out seed (training used < 90000)
    cap = render_capture(Scene.random(seed, cam), cam, samples=8, seed=seed)
    cap.write(folder)
    return folder


def _fastest(runs: list[dict[str, object]]) -> dict[str, object]:
    stages: dict[str, float] = {}
    for r in runs:
        for k, v in r["timings"].items():  # type: ignore[union-attr]
            stages[k] = min(stages.get(k, float("inf")), float(v))
    return {
        "stages_s": stages,
        "shot_s": min(float(r["shot_s"]) for r in runs),  # type: ignore[arg-type]
        "process_s": min(float(r["process_s"]) for r in runs),  # type: ignore[arg-type]
        "dense_mare": runs[0]["dense_mare"],
        "sparse_mare": runs[0]["sparse_mare"],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--capture", type=Path, help="capture folder (default: render one)")
    ap.add_argument("--size", type=int, nargs=2, default=(2048, 2048))
    ap.add_argument("--baseline", default="35ebf2b", help="baseline commit (default 35ebf2b)")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--prior", default="guided")
    ap.add_argument(
        "--dense", default=None, choices=("align", "solver"),
        help="this tree's dense method (default: its own default); the baseline predates "
        "the choice and always aligns the prior (align: the same computation as the baseline)",
    )  # fmt: skip
    args = ap.parse_args()
    extra = {"dense": args.dense} if args.dense else {}
    with tempfile.TemporaryDirectory() as tmp:
        capture = args.capture or _render(tuple(args.size), Path(tmp) / "capture")
        base_src = _worktree(args.baseline) / "src"
        runs: dict[str, list[dict[str, object]]] = {"baseline": [], "current": []}
        for _ in range(args.repeats):
            runs["baseline"].append(_run(base_src, capture, args.prior))
            runs["current"].append(_run(REPO / "src", capture, args.prior, extra))
        base, cur = _fastest(runs["baseline"]), _fastest(runs["current"])
    print(json.dumps({
        "bench": "pipeline", "capture": str(args.capture or f"r5-like {args.size}"),
        "prior": args.prior, "dense": args.dense or "default", "repeats": args.repeats,
        "cpu_count": os.cpu_count(),
        "baseline_rev": args.baseline, "baseline": base, "current": cur,
        "speedup_shot": float(base["shot_s"]) / float(cur["shot_s"]),  # type: ignore[arg-type]
        "speedup_process": float(base["process_s"]) / float(cur["process_s"]),  # type: ignore[arg-type]
    }))  # fmt: skip


if __name__ == "__main__":
    main()
