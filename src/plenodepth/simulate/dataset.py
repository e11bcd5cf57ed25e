"""Render many captures: per-scene seeds, shards, capture folders, optional stereo pairs.

Scene ``i`` of a dataset with seed ``S`` gets the seed :func:`scene_seed` ``(S, i)``; its scene is
sampled and rendered from that seed alone, so shard ``k/n`` (the ``k``-th of ``n`` contiguous
blocks of scene indices) writes exactly the folders the unsharded run would.

Stereo pair (``stereo/`` inside a capture folder; Capture does not read it yet)::

    stereo/left.png, stereo/right.png   (H, W, 3) uint8 RGB, same exposure and tone curve as
                                        natural.png, noise-free
    stereo/calibration.json             {"format": "plenodepth-stereo", "version": 1,
                                         "units": {"translation": "m", "intrinsics": "px"},
                                         "cameras": {"left"|"right": {"K": 3x3, "distortion":
                                         [k1, k2, p1, p2, k3] (zeros), "R": 3x3, "t": [3],
                                         "size": [W, H]}}}

``R, t`` map plenoptic camera-frame points into that camera (OpenCV convention):
``X_cam = R X_plenoptic + t``; the camera centre is ``-R^T t``.
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray
from tqdm import tqdm

from ..calibration import Calibration, load_calibration
from ..envelope import TRAINING_ENVELOPE, CameraEnvelope
from ..errors import PlenodepthError
from ..io import atomic_write_json, write_png
from ..optics import Camera
from ..stacks.crops import CANONICAL_PITCH_PX
from .cameras import DEFAULT_LENSES
from .render import (
    RenderConfig,
    SceneTracer,
    SensorModel,
    _rng,
    _t,
    _tile_xy,
    _tiles,
    natural_image,
    render_capture,
    torch_threads,
)
from .scene import Scene, rotation_matrix, scene_depth_range
from .textures import TextureLibrary

STEREO_DIR = "stereo"
STEREO_FORMAT = "plenodepth-stereo"
_STREAM_STEREO = 11


#: Scene families :func:`simulate_dataset` can draw from.
SCENE_LAYOUTS = ("random", "planes")
#: ``--camera`` value that draws a new camera per scene from the training envelope.
RANDOM_CAMERA = "random"


def scene_seed(seed: int, index: int) -> int:
    """Deterministic 31-bit seed of scene ``index`` in a dataset with ``seed``."""
    state = np.random.SeedSequence([int(seed), int(index), 0x5EED]).generate_state(1, np.uint32)
    return int(state[0] >> 1)


def parse_shard(text: str) -> tuple[int, int]:
    """``"I/N"`` -> ``(I, N)`` with ``0 <= I < N``, or a clear error."""
    try:
        i_s, n_s = text.split("/")
        i, n = int(i_s), int(n_s)
    except ValueError:
        raise PlenodepthError(f"--shard must look like I/N (e.g. 0/4), got {text!r}") from None
    if n < 1 or not 0 <= i < n:
        raise PlenodepthError(f"--shard {text}: need N >= 1 and 0 <= I < N")
    return i, n


def shard_indices(n_scenes: int, shard: tuple[int, int] | None) -> range:
    """Scene indices of shard ``(i, n)``: the ``i``-th of ``n`` near-equal contiguous blocks."""
    if shard is None:
        return range(n_scenes)
    i, n = shard
    return range(i * n_scenes // n, (i + 1) * n_scenes // n)


# ------------------------------------------------------------------------------ stereo
@dataclass(frozen=True)
class StereoRig:
    """Two pinhole cameras beside the plenoptic camera (Mako G-419C-like, 16 mm lens).

    ``size`` images; the focal length is the Mako's (16 mm / 5.5 um = 2909 px at 2048 px)
    scaled by ``size[0] / 2048`` so the field of view stays the Mako's. The pair is centred
    ``offset_m`` from the plenoptic camera (X, Y, Z), ``baseline_m`` apart along X, each turned
    ``toe_in_deg`` towards the other and ``pitch_deg`` about X.
    """

    size: tuple[int, int] = (2048, 2048)
    baseline_m: float = 0.12
    offset_m: tuple[float, float, float] = (0.0, -0.08, 0.02)
    toe_in_deg: float = 0.5
    pitch_deg: float = 1.0
    focal_mm: float = 16.0
    pixel_mm: float = 0.0055
    reference_width_px: int = 2048

    @property
    def focal_px(self) -> float:
        return self.focal_mm / self.pixel_mm * self.size[0] / self.reference_width_px

    def intrinsics(self) -> NDArray[np.float64]:
        w, h = self.size
        f = self.focal_px
        return np.array([[f, 0.0, (w - 1) / 2.0], [0.0, f, (h - 1) / 2.0], [0.0, 0.0, 1.0]])

    def pose(self, side: str) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """``(R, t)`` of the ``left`` / ``right`` camera: ``X_cam = R X_plenoptic + t``."""
        sign = -1.0 if side == "left" else 1.0
        centre = np.asarray(self.offset_m) + np.array([sign * 0.5 * self.baseline_m, 0.0, 0.0])
        # Camera-to-plenoptic rotation: toe-in about Y (towards the middle), pitch about X.
        r_c2p = rotation_matrix((0, 1, 0), math.radians(-sign * self.toe_in_deg)) @ (
            rotation_matrix((1, 0, 0), math.radians(self.pitch_deg))
        )
        r = r_c2p.T
        return r, -r @ centre

    def calibration_dict(self) -> dict[str, Any]:
        cams = {}
        for side in ("left", "right"):
            r, t = self.pose(side)
            cams[side] = {
                "K": self.intrinsics().tolist(),
                "distortion": [0.0] * 5,
                "R": r.tolist(),
                "t": t.tolist(),
                "size": list(self.size),
            }
        return {
            "format": STEREO_FORMAT,
            "version": 1,
            "units": {"translation": "m", "intrinsics": "px"},
            "convention": "X_cam = R X_plenoptic + t (OpenCV), plenoptic frame of capture.py",
            "rig": dataclasses.asdict(self),
            "cameras": cams,
        }


def render_pinhole(
    scene: Scene,
    k: NDArray[np.float64],
    r: NDArray[np.float64],
    t: NDArray[np.float64],
    size: tuple[int, int],
    samples: int = 4,
    seed: int = 0,
    textures: TextureLibrary | None = None,
    tile_px: int = 256,
) -> NDArray[np.float32]:
    """``(H, W, 3)`` radiance seen by a pinhole camera ``(K, R, t)``, box-filtered per pixel."""
    tracer = SceneTracer(scene, textures)
    w, h = size
    centre = -r.T @ t
    k_inv = np.linalg.inv(k)
    out = np.zeros((h, w, 3), dtype=np.float32)
    with torch_threads(1):
        for ti, (x0, x1, y0, y1) in enumerate(_tiles(w, h, tile_px)):
            rng = _rng(seed, _STREAM_STEREO, ti)
            xy = _tile_xy(x0, x1, y0, y1)
            acc = torch.zeros((len(xy), 3), dtype=torch.float32)
            for _ in range(samples):
                pts = xy + rng.random(xy.shape) - 0.5
                rays = (np.c_[pts, np.ones(len(pts))] @ k_inv.T) @ r  # camera -> plenoptic frame
                # The same lines as (o at Z = 0) + Z (sx, sy, 1), the form tile culling expects
                # (the cameras look forward, d_z > 0).
                slope = rays[:, :2] / rays[:, 2:3]
                start = centre[None, :2] - centre[2] * slope
                o = (
                    _t(start[:, 0], torch.float32),
                    _t(start[:, 1], torch.float32),
                    torch.zeros(len(pts)),
                )
                d = (
                    _t(slope[:, 0], torch.float32),
                    _t(slope[:, 1], torch.float32),
                    torch.ones(len(pts)),
                )
                acc += tracer.radiance(o, d)
            out[y0:y1, x0:x1] = (acc.numpy() / samples).reshape(y1 - y0, x1 - x0, 3)
    return out


def render_stereo(
    scene: Scene,
    rig: StereoRig,
    sensor: SensorModel | None = None,
    samples: int = 4,
    seed: int = 0,
    textures: TextureLibrary | None = None,
) -> dict[str, Any]:
    """Left/right 8-bit images and the rig calibration of a scene."""
    sensor = sensor or SensorModel()
    k = rig.intrinsics()
    images = {}
    for i, side in enumerate(("left", "right")):
        r, t = rig.pose(side)
        radiance = render_pinhole(scene, k, r, t, rig.size, samples, seed * 2 + i, textures)
        images[side] = natural_image(radiance, sensor)
    return {"left": images["left"], "right": images["right"], "calibration": rig.calibration_dict()}


def write_stereo(folder: str | os.PathLike[str], stereo: dict[str, Any]) -> Path:
    """Write ``stereo/{left,right}.png`` and ``stereo/calibration.json`` into a capture folder
    (call after :meth:`Capture.write`; each file is written atomically)."""
    out = Path(folder) / STEREO_DIR
    out.mkdir(parents=True, exist_ok=True)
    write_png(out / "left.png", stereo["left"])
    write_png(out / "right.png", stereo["right"])
    atomic_write_json(out / "calibration.json", stereo["calibration"])
    return out


# ------------------------------------------------------------------------------ datasets
#: How far a calibration's camera block and its grid may disagree on the micro-image pitch.
PITCH_TOLERANCE = 0.01


def _check_crop(what: str, full: tuple[int, int], pitch_px: float, size: Sequence[int]) -> None:
    w, h = (int(v) for v in size)
    if w > full[0] or h > full[1]:
        raise PlenodepthError(
            f"--size {w} {h} is larger than the {what} sensor ({full[0]} x {full[1]}); "
            "use a crop no larger than the sensor"
        )
    least = math.ceil(2 * pitch_px)
    if w < least or h < least:
        raise PlenodepthError(f"--size {w} {h} is too small; use at least {least} x {least} px")


def resolve_camera(camera: str | Camera, size: Sequence[int] | None) -> Camera:
    """The camera preset (or camera) on a centred crop ``size = (W, H)``, validated."""
    cam = Camera.preset(camera) if isinstance(camera, str) else camera
    if size is None:
        return cam
    _check_crop(cam.name, cam.sensor_px, cam.micro_image_pitch_px, size)
    return cam.with_sensor(*(int(v) for v in size))


def resolve_calibration(
    camera: str | os.PathLike[str] | Camera | Calibration, size: Sequence[int] | None = None
) -> Calibration:
    """The calibration a simulation renders, on a centred crop ``size = (W, H)``.

    ``camera`` is a preset name (its nominal grid: unrotated rows, a lens on the optical axis),
    a :class:`Camera` (the same), a :class:`Calibration` or the path of a ``calibration.json``
    holding a camera block: then exactly its grid (pitch, rotation, orientation, reference,
    type map, distortion) on its sensor. The crop keeps every lens where it was relative to the
    optical axis, the sensor centre (:meth:`Calibration.centred_crop`).
    """
    if isinstance(camera, Camera):
        cam = resolve_camera(camera, size)
        return Calibration.for_camera(cam)
    if isinstance(camera, str) and camera.lower() in Camera.preset_names():
        return Calibration.for_camera(resolve_camera(camera, size))
    if isinstance(camera, Calibration):
        calib, where = camera, "calibration"
    else:
        path = Path(camera)
        if not (path.suffix.lower() == ".json" or path.exists()):
            raise PlenodepthError(
                f"--camera {camera}: not a camera preset ({', '.join(Camera.preset_names())}) "
                "nor a calibration.json"
            )
        calib, where = load_calibration(path), str(path)
    cam, grid = calib.require_camera("the simulator", where), calib.grid
    if cam.sensor_px != grid.image_size:
        raise PlenodepthError(
            f"{where}: the camera block's sensor ({cam.width_px} x {cam.height_px}) and the "
            f"grid's image size ({grid.image_size[0]} x {grid.image_size[1]}) differ; they must "
            "describe the same raw images"
        )
    mu = cam.micro_image_pitch_px
    if abs(grid.pitch_px / mu - 1.0) > PITCH_TOLERANCE:
        raise PlenodepthError(
            f"{where}: the grid's micro-image pitch {grid.pitch_px:.3f} px and the camera "
            f"block's p (D + B) / (D s) = {mu:.3f} px differ by more than "
            f"{100 * PITCH_TOLERANCE:g} %: the microlens apertures would not match their "
            "spacing; recompute the camera block from this grid"
        )
    if size is not None:
        _check_crop(cam.name, cam.sensor_px, grid.pitch_px, size)
        calib = calib.centred_crop((int(size[0]), int(size[1])))
    return calib


def simulate_dataset(
    out_dir: str | os.PathLike[str],
    n_scenes: int,
    seed: int = 0,
    *,
    camera: str | os.PathLike[str] | Camera | Calibration | CameraEnvelope = "r5-like",
    size: Sequence[int] | None = None,
    samples: int = 16,
    textures_dir: str | os.PathLike[str] | None = None,
    stereo: bool | StereoRig = False,
    shard: tuple[int, int] | None = None,
    force: bool = False,
    progress: bool = True,
    sensor: SensorModel | None = None,
    config: RenderConfig | None = None,
    layout: str = "random",
    depth_range: Sequence[float] | None = None,
    rgbd: str | os.PathLike[str] | None = None,
) -> list[Path]:
    """Render scenes ``shard_indices(n_scenes, shard)`` into ``out_dir/scene_0000`` ...

    ``camera``: a preset, a :class:`Camera`, a :class:`Calibration` or a ``calibration.json``
    path (:func:`resolve_calibration`); ``size`` renders a centred sensor crop of it with the
    same optics and lens positions. ``"random"`` (:data:`RANDOM_CAMERA`) or a
    :class:`CameraEnvelope` draws a new camera per scene from the scene's seed
    (:func:`plenodepth.simulate.cameras.draw_calibration`, default envelope
    :data:`~plenodepth.envelope.TRAINING_ENVELOPE`); ``size`` then counts canonical (23.5 px)
    pixels: each camera's square crop holds ``min(size) / 23.5`` micro-image pitches across.
    ``layout`` is ``"random"`` (:meth:`Scene.random`, the
    evaluation distribution) or ``"planes"`` (:meth:`Scene.planes`, textured planes over the
    whole depth range, for training). ``depth_range`` ``(near, far)`` metres overrides the
    camera's default scene range (:meth:`Camera.scene_depth_range_m`); each ``scene.json``
    records it and the share of ``depth_gt`` inside it.

    ``rgbd``: a folder of RGB-D pair folders (:mod:`plenodepth.simulate.rgbd`) instead of random
    scenes: scene ``i`` is pair ``i mod n_pairs`` as a depth-displaced surface, placed (crop,
    flip, depth into the range) from the scene's seed; ``scene.json`` gets an ``rgbd`` block.

    Returns the written folders. Existing folders are refused (before any rendering) unless
    ``force``.
    """
    if n_scenes < 1:
        raise PlenodepthError(f"--scenes must be at least 1, got {n_scenes}")
    if layout not in SCENE_LAYOUTS:
        raise PlenodepthError(f"unknown scene layout {layout!r}; use one of {SCENE_LAYOUTS}")
    drawn = camera == RANDOM_CAMERA or isinstance(camera, CameraEnvelope)
    if drawn:
        from .cameras import draw_calibration

        envelope = camera if isinstance(camera, CameraEnvelope) else TRAINING_ENVELOPE
        lenses = DEFAULT_LENSES
        if size is not None:  # --size in canonical (r5-like) pixels: that many lenses across
            lenses = max(3, int(round(min(size) / CANONICAL_PITCH_PX)))

        def calibration_of(s: int) -> Calibration:
            return draw_calibration(s, envelope, lenses)

        calib = calibration_of(scene_seed(seed, 0))
    else:
        fixed = resolve_calibration(camera, size)  # type: ignore[arg-type]

        def calibration_of(s: int) -> Calibration:
            return fixed

        calib = fixed
    cam = calib.require_camera("simulation")
    span = scene_depth_range(cam, depth_range)
    pairs: list[Path] = []
    if drawn and stereo:
        raise PlenodepthError(
            "--stereo with --camera random: the stereo rig is built for one camera's sensor; "
            "render stereo pairs with a fixed --camera"
        )
    if rgbd is not None:
        from .rgbd import find_pairs, read_pair

        if stereo:
            raise PlenodepthError(
                "--stereo with --rgbd: a 2.5D surface seen from the stereo cameras' 6-12 cm "
                "offsets would show large regions no RGB-D pair holds; drop --stereo"
            )
        pairs = find_pairs(rgbd)
        for pair in pairs[:n_scenes]:  # fail now, not after an hour of rendering
            read_pair(pair)
    library = TextureLibrary.from_folder(textures_dir)
    indices = shard_indices(n_scenes, shard)
    out = Path(out_dir)
    folders = [out / f"scene_{i:04d}" for i in indices]
    existing = [p for p in folders if p.exists()]
    if existing and not force:
        raise PlenodepthError(
            f"{existing[0]} already exists ({len(existing)} of {len(folders)} scene folders); "
            "pass --force to overwrite"
        )
    from ..io import check_output

    # Before any rendering: the output tree is writable, and --force replaces only scene
    # folders plenodepth wrote (a folder of the user's is refused, not emptied).
    check_output(out, "tree")
    for folder in existing:
        check_output(folder, "dir", force)
    rig = stereo if isinstance(stereo, StereoRig) else StereoRig(size=cam.sensor_px)
    sample = Scene.planes if layout == "planes" else Scene.random
    written = []
    bar = tqdm(
        list(zip(indices, folders, strict=True)),
        desc="simulate",
        unit="scene",
        disable=not progress,
    )
    for i, folder in bar:
        s = scene_seed(seed, i)
        placement = None
        if drawn:
            calib = calibration_of(s)
            cam = calib.require_camera("simulation")
            span = scene_depth_range(cam, depth_range)
        if pairs:
            from .rgbd import rgbd_scene

            scene, placement = rgbd_scene(pairs[i % len(pairs)], s, cam, span)
        else:
            scene = sample(s, cam, library, depth_range=span)
        capture = render_capture(
            scene, cam, calib, samples, s, sensor=sensor, config=config, textures=library
        )
        info = dict(capture.scene or {})
        info.update(dataset_seed=int(seed), index=int(i))
        if placement is not None:
            info["rgbd"] = placement
        capture = dataclasses.replace(capture, scene=info)
        capture.write(folder, force=force)
        if stereo:
            write_stereo(folder, render_stereo(scene, rig, sensor, 4, s, library))
        written.append(folder)
    return written
