"""Benchmark and accuracy check of the Image Processing Toolkit; prints ONE JSON line.

Timing: all ring-1 flower stacks (23 px) of a 2048 x 2048 r5-like image, uint8 and float32,
snapped ("nearest") and bilinear crops (best of ``--repeat`` runs; the machine's load average
is reported because shared CPUs skew single numbers), plus demosaicing of the full mosaic; and
the canonical-pitch stacks of a 3072 x 3072 r29-like crop (38.37 px micro-images resampled to
23.5 px with anti-aliasing, a similar number of stacks), ``time_s.r29_like_canonical_*``.

Accuracy (skip with ``--no-accuracy``):

- demosaicing: RMSE vs the pre-mosaic truth of a synthetic plenoptic image (fraction of full
  scale), inside the micro-image discs and on their 2 px rims, vignetted and devignetted, for
  discs with gaps (the r5-like radius) and touching discs (seams between cells excluded, as the
  pipeline's mask does, or kept);
- crop centres: snapping's centre error on the r5-like grid, and disparity consistency: every
  micro-image shows the same band-limited pattern about its exact centre (zero disparity), so
  any shift a one-step Lucas-Kanade fit finds between a lens's crop and its ring-1 neighbours'
  is an error of the cropping; plus each crop's RMSE against the pattern sampled exactly (at
  the canonical positions for ``crops_r29_like``, whose RMSE includes the anti-aliasing's
  attenuation of the pattern's finest waves).

Usage: ``python benchmarks/bench_stacks.py [--repeat 5] [--no-accuracy]``
"""

from __future__ import annotations

import argparse
import json
import os
import time
from typing import Any

import numpy as np

from plenodepth.calibration import Calibration
from plenodepth.grid import MicrolensGrid
from plenodepth.optics import Camera
from plenodepth.stacks import demosaic, flower_stacks, stack_lenses, texture_score
from plenodepth.stacks.crops import crop_centre_offsets, stack_scale, to_uint8
from plenodepth.stacks.demosaic import (
    compare_demosaicers,
    lens_labels,
    lens_mask,
    synthetic_plenoptic,
)


def best_of(fn: Any, repeat: int) -> float:
    fn()  # warm-up: page faults, caches, lazy grid tables
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return round(min(times), 4)


def timing(grid: MicrolensGrid, repeat: int) -> dict[str, Any]:
    rng = np.random.default_rng(0)
    w, h = grid.image_size
    image_f = rng.random((h, w, 3), dtype=np.float32)
    image_u8 = to_uint8(image_f)
    out: dict[str, Any] = {}
    for name, image in (("uint8", image_u8), ("float32", image_f)):
        for sampling in ("nearest", "bilinear"):
            out[f"{name}_{sampling}"] = best_of(
                lambda im=image, s=sampling: flower_stacks(im, grid, 1, 23, s), repeat
            )
    stacks, _ = flower_stacks(image_f, grid, 1, 23)
    out["texture_score"] = best_of(lambda: texture_score(stacks), repeat)
    big = Calibration.for_camera(Camera.preset("r29-like"), (3072, 3072)).grid
    image_big = rng.random((3072, 3072, 3), dtype=np.float32)
    out["r29_like_n_stacks"] = int(len(stack_lenses(big, 1)))
    for name, image in (("uint8", to_uint8(image_big)), ("float32", image_big)):
        out[f"r29_like_canonical_{name}"] = best_of(
            lambda im=image: flower_stacks(im, big, 1, 23), repeat
        )
    del image_big
    raw, white, _ = synthetic_plenoptic(grid, 11.1, seed=0)
    lens_labels(grid)  # cached per grid; its one-off cost is reported separately
    out["demosaic_opencv"] = best_of(lambda: demosaic(raw, method="opencv"), max(1, repeat // 2))
    out["demosaic_opencv_devignette"] = best_of(
        lambda: demosaic(raw, white, method="opencv"), max(1, repeat // 2)
    )
    out["demosaic_guided"] = best_of(
        lambda: demosaic(raw, white, method="guided", grid=grid), max(1, repeat // 2)
    )
    return out


def demosaic_accuracy(camera: Camera) -> dict[str, Any]:
    grid = Calibration.for_camera(camera, (512, 512)).grid
    out: dict[str, Any] = {}
    cases = (("gaps", camera.micro_image_radius_px, True), ("touching", 12.5, True),
             ("touching_seams", 12.5, False))  # fmt: skip
    for label, radius, grid_mask in cases:
        raw, white, truth = synthetic_plenoptic(grid, radius, seed=0)
        mask = None if grid_mask else lens_mask(white, None)
        err = compare_demosaicers(raw, white, truth, grid, mask=mask)
        out[label] = {
            domain: {m: {k: round(v[k], 5) for k in ("interior", "rim")} for m, v in r.items()}
            for domain, r in err.items()
        }
    return out


def _pattern(u: np.ndarray, v: np.ndarray, waves: np.ndarray) -> np.ndarray:
    """Band-limited test pattern: a sum of random plane waves (periods >= 4 px)."""
    total = np.zeros(np.broadcast(u, v).shape, dtype=np.float64)
    for fx, fy, phase in waves:
        total += np.cos(2 * np.pi * (fx * u + fy * v) + phase)
    return 0.5 + 0.4 * total / len(waves)


def crop_accuracy(camera: Camera) -> dict[str, Any]:
    full = Calibration.for_camera(camera).grid
    snap = crop_centre_offsets(full.centres, "nearest")
    d_snap = np.hypot(snap[:, 0], snap[:, 1])
    members = full.stack_members(1)[full.stack_inside(23, 1)]
    rel = snap[members[:, 1:]] - snap[members[:, :1]]  # neighbour minus centre offset
    out: dict[str, Any] = {
        "snap_centre_error_px": {"max": round(float(d_snap.max()), 4),
                                 "rms": round(float(np.sqrt(np.mean(d_snap**2))), 4)},
        "snap_relative_shift_px": {
            "max": round(float(np.hypot(rel[..., 0], rel[..., 1]).max()), 4),
            "rms_per_axis": round(float(np.sqrt(np.mean(rel**2))), 4),
        },
    }
    grid = Calibration.for_camera(camera, (512, 512)).grid
    scale = stack_scale(grid.pitch_px)
    rng = np.random.default_rng(1)
    ang = rng.uniform(0, 2 * np.pi, 12)
    freq = rng.uniform(0.03, 0.25, 12)  # cycles / px
    waves = np.stack([freq * np.cos(ang), freq * np.sin(ang), rng.uniform(0, 2 * np.pi, 12)], 1)
    w, h = grid.image_size
    labels = lens_labels(grid)
    ok = labels >= 0
    c = grid.centres[np.where(ok, labels, 0)]
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    image = np.where(ok, _pattern(xs - c[..., 0], ys - c[..., 1], waves), 0.0)
    image = np.repeat(image[..., None], 3, axis=2).astype(np.float32)
    lens_index = stack_lenses(grid, 1)
    members = grid.stack_members(1)[lens_index]
    jj, ii = np.meshgrid(np.arange(23) - 11.0, np.arange(23) - 11.0)
    exact = _pattern(scale * jj, scale * ii, waves)
    disc = jj**2 + ii**2 <= 8.0**2
    for sampling in ("nearest", "bilinear") if scale == 1.0 else ("bilinear",):
        stacks, _ = flower_stacks(image, grid, 1, 23, sampling)  # type: ignore[arg-type]
        crops = stacks[:, 0::3].astype(np.float64)  # (N, 7, S, S) one channel per member
        rmse = np.sqrt(np.mean((crops[..., disc] - exact[disc]) ** 2))
        ref = crops[:, :1]
        gy, gx = np.gradient(ref, axis=(2, 3))
        diff = (crops[:, 1:] - ref)[..., disc]
        gx, gy = gx[..., disc], gy[..., disc]
        a11, a12, a22 = (gx * gx).sum(-1), (gx * gy).sum(-1), (gy * gy).sum(-1)
        b1, b2 = -(gx * diff).sum(-1), -(gy * diff).sum(-1)
        det = a11 * a22 - a12 * a12
        sx = (a22 * b1 - a12 * b2) / det
        sy = (a11 * b2 - a12 * b1) / det
        shift = np.hypot(sx, sy)  # apparent disparity between neighbour crops (truth: 0)
        out[sampling] = {
            "crop_rmse_vs_exact": round(float(rmse), 5),
            "neighbour_shift_px": {"rms": round(float(np.sqrt(np.mean(shift**2))), 4),
                                   "p99": round(float(np.percentile(shift, 99)), 4)},
        }
    out["scale"] = round(scale, 4)
    out["n_stacks_measured"] = int(len(lens_index))
    out["members_checked"] = int(members.size)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--no-accuracy", action="store_true")
    args = parser.parse_args()
    camera = Camera.preset("r5-like")
    grid = Calibration.for_camera(camera).grid
    t0 = time.perf_counter()
    lens_labels(grid)
    labels_s = round(time.perf_counter() - t0, 3)
    result: dict[str, Any] = {
        "bench": "stacks",
        "image": list(grid.image_size),
        "rings": 1,
        "size": 23,
        "n_stacks": int(grid.stack_inside(23, 1).sum()),
        "channels": 21,
        "cpu_count": os.cpu_count(),
        "stat": f"best of {args.repeat}",
        "time_s": timing(grid, args.repeat),
        "lens_labels_once_s": labels_s,
        "load_avg_1min": round(os.getloadavg()[0], 2),
    }
    if not args.no_accuracy:
        result["demosaic_rmse"] = demosaic_accuracy(camera)
        result["crops"] = crop_accuracy(camera)
        result["crops_r29_like"] = crop_accuracy(Camera.preset("r29-like"))
    print(json.dumps(result, separators=(",", ":")))


if __name__ == "__main__":
    main()
