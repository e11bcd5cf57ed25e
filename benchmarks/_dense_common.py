"""Shared by eval_dense.py and calibrate_dense.py: held-out captures, edge bands, NN fills."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from plenodepth.capture import Capture, load_capture
from plenodepth.dense.fusion import Evidence
from plenodepth.dense.solver import DenseSolution, densify
from plenodepth.pipeline import Shot
from plenodepth.simulate import Scene, render_capture
from plenodepth.simulate.dataset import resolve_camera
from plenodepth.sparse_depth import SparseDepth


def capture_for(kind: str, seed: int, size: int, samples: int, cache: str | None) -> Capture:
    """A simulated r5-like capture: ``kind`` "random" (Scene.random) or "rgbd" (Middlebury
    Motorcycle, placed by the seed); rendered once into ``cache`` when given."""
    folder = Path(cache) / f"{kind}_{size}_{samples}_{seed}" if cache else None
    if folder is not None and (folder / "capture.json").is_file():
        return load_capture(folder)
    cam = resolve_camera("r5-like", (size, size))
    if kind == "rgbd":
        from plenodepth.simulate.rgbd import motorcycle_pair, rgbd_scene

        pair_root = Path(cache or "/tmp") / "pairs" / "motorcycle"
        if not (pair_root / "calib.json").is_file():
            motorcycle_pair(pair_root)
        scene, _ = rgbd_scene(pair_root, seed, cam)
    else:
        scene = Scene.random(seed, cam)
    cap = render_capture(scene, cam, samples=samples, seed=seed)
    if folder is not None:
        cap.write(folder)
        return load_capture(folder)
    return cap


def edge_band(gt: np.ndarray, px: float = 8.0, rel: float = 0.02) -> np.ndarray:
    """Pixels within ``px`` of an exact depth discontinuity of ``gt``: neighbouring pixels whose
    inverse depths differ by more than ``rel`` of the smaller (a slanted plane changes by far
    less per pixel; NaN neighbours count as a discontinuity too)."""
    import cv2

    inv = np.where(np.isfinite(gt) & (gt > 0), 1.0 / np.where(gt > 0, gt, 1.0), 0.0)
    jump = np.zeros(gt.shape, bool)
    for axis in (0, 1):
        a = inv.take(np.arange(inv.shape[axis] - 1), axis)
        b = inv.take(np.arange(1, inv.shape[axis]), axis)
        j = np.abs(a - b) > rel * np.maximum(np.minimum(a, b), 1e-12)
        sl_a = [slice(None)] * 2
        sl_b = [slice(None)] * 2
        sl_a[axis], sl_b[axis] = slice(None, -1), slice(1, None)
        jump[tuple(sl_a)] |= j
        jump[tuple(sl_b)] |= j
    dist = cv2.distanceTransform((~jump).astype(np.uint8), cv2.DIST_L2, 5)
    return dist <= px


def nn_fill(shape: tuple[int, int], xy: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Nearest-neighbour fill of points over the image (the plain fill the issue compares to)."""
    from scipy.spatial import cKDTree

    h, w = shape
    yy, xx = np.mgrid[0:h, 0:w]
    _, idx = cKDTree(xy).query(np.c_[xx.ravel(), yy.ravel()], workers=2)
    return np.asarray(z)[idx].reshape(h, w).astype(np.float32)


def rel_error(depth: np.ndarray, gt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(|d - g| / g, valid)`` where both are finite and positive (invalid dense pixels count
    as missing, not as errors)."""
    ok = np.isfinite(gt) & (gt > 0) & np.isfinite(depth) & (depth > 0)
    err = np.zeros(gt.shape, np.float64)
    err[ok] = np.abs(depth[ok] - gt[ok]) / gt[ok]
    return err, ok


def every_lens_sparse(shot: Shot) -> SparseDepth:
    """The main network's sparse depth run on *every* lens, the untextured ones included (the
    pipeline skips the lenses below the texture threshold; this is what it gave before), with
    the pipeline's own filters and camera: the kept lenses and their depths are the same."""
    from plenodepth.sparse.inference import sparse_from_batch

    net, card = shot.pipeline.model("main", shot.capture)
    c = shot.pipeline.config
    return sparse_from_batch(
        net, card, shot.stacks(net.config.rings), c.texture_threshold, shot.pipeline.device,
        max_uncertainty=c.max_uncertainty, camera=shot.capture.camera, textured_only=False,
    )  # fmt: skip


def solve_points(shot: Shot, pts: Evidence) -> DenseSolution:
    """The dense solver on ``pts`` with exactly the arguments of the pipeline's solver stage
    (no monocular prior: the benchmarks use the guided prior, which the solver ignores)."""
    return densify(
        shot.natural("network"), pts.xy, pts.z_m, pts.sigma, shot.capture.grid.pitch_px,
        min_inv_depth=1.0 / shot.pipeline.config.max_range_m,
    )  # fmt: skip


def seconds(fn, *args, **kwargs):  # noqa: ANN001, ANN201 - tiny timing helper
    t = time.perf_counter()
    out = fn(*args, **kwargs)
    return out, time.perf_counter() - t
