"""Held-out sparse accuracy per camera: does the network give correct depth on cameras it never saw?

Renders ``--captures`` random scenes per camera, from seeds no training run used (default
93000 + 100 k + i for camera k) and with unseen textures mixed in (scikit-image images that are
not among the simulator's built-in textures: cat, cell, page, text, the Middlebury motorcycle and
blobs, written to a temporary folder and given as ``--textures``), runs the network through the
pipeline's network stage (the code path of ``plenodepth predict``) and prints ONE JSON line per
camera:

- over the kept lenses (texture and uncertainty filters): coverage, metric MARE, delta1, and the
  relative error in **virtual depth** ``|v - v_gt| / v_gt`` (``v = camera.virtual_depth(z)``),
  the camera-fair measure: metric MARE flatters a camera with a short working range (r12-a:
  0.353-0.375 m, where 1 % in ``v`` is 0.1 % in metres);
- the same virtual-depth error over all textured lenses.

Cameras: ``r5-like``, ``r12-a``, ``r29-like``, ``r42-like`` (centred crops holding as many lenses
as ``--size`` canonical pixels) and ``unseen``: a camera inside the training envelope with a pitch,
lattice, optics and lens layout of its own (27.7 px, columns rotated 1.2 degrees, 35 mm f/3.2,
lens types at v 1.9 / 2.9 / 4.6 in a shuffled order), never drawn in training. A camera outside
the model's envelope (or a metric model's camera) is reported as refused, with the reason.

``python benchmarks/eval_cameras.py [--model M] [--captures 4] [--size 768] [--samples 16]
[--cameras r5-like,unseen] [--cache DIR] [--seed 93000] [--mirror-tta]`` (``--cache``: keep the
rendered captures there and reuse them on the next run; ``--seed``: another seed base for a set to
choose settings on, so that the held-out set stays held out; ``--mirror-tta``: mirror test-time
augmentation).
"""

from __future__ import annotations

import argparse
import json
import math
import tempfile
import time
from pathlib import Path

import numpy as np

from plenodepth.calibration import Calibration
from plenodepth.capture import load_capture
from plenodepth.errors import ModelError
from plenodepth.grid import MicrolensGrid
from plenodepth.io import write_png
from plenodepth.metrics import depth_metrics
from plenodepth.optics import Camera, designed_camera
from plenodepth.pipeline import Pipeline, PipelineConfig
from plenodepth.simulate.dataset import simulate_dataset
from plenodepth.stacks.crops import CANONICAL_PITCH_PX

CAMERAS = ("r5-like", "r12-a", "r29-like", "r42-like", "unseen")
SEED = 93000


def unseen_calibration(side_canonical: int) -> Calibration:
    """The ``unseen`` camera (see the module docs) on a crop of ``side_canonical / 23.5``
    pitches."""
    pitch_px = 27.7
    side = int(round(side_canonical * pitch_px / CANONICAL_PITCH_PX))
    # 35 mm f/3.2, 4.8 um pixels, micro-images 3 % apart, 1.2 m at v = 2, lens types shuffled.
    cam = designed_camera("unseen", (side, side), 0.0048, pitch_px, 35.0, 3.2, 1.2,
                          (2.9, 1.9, 4.6), spacing=1.03)  # fmt: skip
    cx, cy = cam.principal_point_px
    grid = MicrolensGrid.for_camera(
        cam, reference_px=(cx + 0.31 * pitch_px, cy - 0.17 * pitch_px),
        rotation_rad=math.radians(1.2), orientation="columns", type_map=(2, 0, 1),
    )  # fmt: skip
    return Calibration(grid=grid, camera=cam, source="eval_cameras unseen camera")


def calibration_for(name: str, side_canonical: int) -> Calibration:
    if name == "unseen":
        return unseen_calibration(side_canonical)
    cam = Camera.preset(name)
    side = int(round(side_canonical * cam.micro_image_pitch_px / CANONICAL_PITCH_PX))
    return Calibration.for_camera(cam, (side, side))


def unseen_textures(folder: Path) -> Path:
    """scikit-image images the simulator's built-in library does not hold, as PNG files."""
    import skimage.data as data

    folder.mkdir(parents=True, exist_ok=True)
    images = {
        "cat": data.cat(), "cell": data.cell(), "page": data.page(), "text": data.text(),
        "motorcycle": data.stereo_motorcycle()[0],
        "blobs": (data.binary_blobs(512, 0.08, rng=3) * 255).astype(np.uint8),
    }  # fmt: skip
    for name, image in images.items():
        if image.ndim == 2:
            image = np.repeat(image[..., None], 3, axis=2)
        write_png(folder / f"{name}.png", np.ascontiguousarray(image[..., :3]))
    return folder


def evaluate_camera(
    name: str, k: int, args: argparse.Namespace, root: Path, textures: Path, pipe: Pipeline
) -> dict[str, object]:
    calib = calibration_for(name, args.size)
    seed = args.seed + 100_000 * k
    folder = root / f"{name}-{args.size}-{args.samples}-{seed}"
    if not (folder / f"scene_{args.captures - 1:04d}").is_dir():
        simulate_dataset(folder, args.captures, seed, camera=calib, samples=args.samples,
                         textures_dir=textures, progress=False, force=True)  # fmt: skip
    cam = calib.require_camera("evaluation")
    out: dict[str, object] = {
        "camera": name, "pitch_px": round(calib.grid.pitch_px, 3), "f_number": cam.f_number,
        "captures": args.captures, "seeds": [seed, seed + args.captures - 1],
        "crop_px": list(cam.sensor_px), "model": args.model or "shipped",
        "mirror_tta": bool(args.mirror_tta),
    }  # fmt: skip
    z, g, kept, textured = [], [], [], []
    t0 = time.perf_counter()
    for i in range(args.captures):
        cap = load_capture(folder / f"scene_{i:04d}")
        try:
            sparse = pipe.shot(cap, str(folder)).network()
        except ModelError as exc:
            out["refused"] = str(exc)
            return out
        z.append(sparse.z_m)
        g.append(sparse.gt_at(cap.depth_gt))
        kept.append(sparse.kept)
        textured.append(sparse.texture >= sparse.info["texture_threshold"])
    out["network_s"] = round(time.perf_counter() - t0, 2)
    zz, gg, kk, tt = (np.concatenate(a) for a in (z, g, kept, textured))
    valid = np.isfinite(gg) & (gg > 0)
    v, v_gt = cam.virtual_depth(zz), cam.virtual_depth(gg)
    rel_v = np.abs(v - v_gt) / np.abs(v_gt)

    def v_error(mask: np.ndarray) -> float | None:
        sel = mask & valid & np.isfinite(rel_v)
        return round(float(np.mean(rel_v[sel])), 5) if sel.any() else None

    m = depth_metrics(zz, gg, mask=kk)
    out["kept"] = {
        "coverage": round(float((kk & valid).sum() / max(valid.sum(), 1)), 4),
        "mare": round(float(m["mare"]), 5), "delta1": round(float(m["delta1"]), 5),
        "v_rel_error": v_error(kk), "n": int((kk & valid).sum()),
    }  # fmt: skip
    out["textured"] = {"v_rel_error": v_error(tt), "n": int((tt & valid).sum())}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", default=None, help="model.safetensors (default: shipped)")
    ap.add_argument("--captures", type=int, default=4)
    ap.add_argument("--size", type=int, default=768, help="crop side in canonical pixels")
    ap.add_argument("--samples", type=int, default=16)
    ap.add_argument("--cameras", default=",".join(CAMERAS))
    ap.add_argument("--cache", default=None, help="folder to keep rendered captures in")
    ap.add_argument("--seed", type=int, default=SEED,
                    help=f"first seed of the first camera (default {SEED}, the held-out set; "
                    "choose settings on another, e.g. 97000)")  # fmt: skip
    ap.add_argument("--mirror-tta", action="store_true",
                    help="mirror test-time augmentation (plenodepth predict --mirror-tta)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(args.cache) if args.cache else Path(tmp)
        textures = unseen_textures(Path(tmp) / "unseen_textures")
        pipe = Pipeline(PipelineConfig(model=args.model, device="cpu",
                                       mirror_tta=args.mirror_tta))  # fmt: skip
        for k, name in enumerate(CAMERAS):
            if name in args.cameras.split(","):
                print(json.dumps(evaluate_camera(name, k, args, root, textures, pipe)), flush=True)


if __name__ == "__main__":
    main()
