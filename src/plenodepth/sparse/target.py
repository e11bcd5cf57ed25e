"""What the network predicts, and how it becomes metres: the camera-independent target.

A ``target="metric"`` network predicts depth in metres, which is only right on the camera it
was trained for. A ``target="apparent"`` network predicts the **apparent virtual depth**
``q = v (D + B) / (D + v B)``: the baseline of two members over the disparity the stack shows
between them (:func:`plenodepth.optics.apparent_from_image_distance`). Flower stacks are
resampled to one canonical micro-image pitch (:mod:`plenodepth.stacks.crops`), so a point at
``q`` moves by ``23.5 / q`` stack pixels between ring-1 neighbours on every camera: ``q`` is what
the stack itself measures, and no focal length, focus setting, pixel size or pitch enters it.
Metres then come from the capture's own optics, ``z = F b / (b - F)`` with
``b = D (D + B) / (D + B - q B)`` (:meth:`plenodepth.optics.Camera.object_distance_from_apparent`),
as vendor software turns virtual depth into metres.

Why ``q`` and not the virtual depth ``v``: ``v / q = (D + v B) / (D + B)`` depends on ``B / D``;
over 2,000 cameras drawn from :data:`plenodepth.envelope.TRAINING_ENVELOPE` it is 1.003-1.058 at
``v = 2`` and 1.023-1.41 (median 1.107) at ``v = 8``, so a network trained on ``v`` would have to
learn each camera's ``B / D`` from the image, which it cannot see.

Training sets stay metric (``target.npy`` in metres); the trainer converts each stack's target
with its own capture's optics (:func:`capture_optics`, :func:`metres_to_target`).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from ..calibration import Calibration
from ..optics import Camera, apparent_from_image_distance

#: Columns of :func:`capture_optics`: D, B and F in millimetres.
OPTICS_COLUMNS = ("mla_distance_mm", "sensor_distance_mm", "focal_length_mm")


def capture_optics(calibrations: Sequence[tuple[str, Calibration | None]]) -> np.ndarray:
    """``(n_captures, 3)`` float64 ``[D, B, F]`` mm of each capture (NaN where its calibration
    has no camera block), in the order of the training set's ``captures``."""
    out = np.full((len(calibrations), 3), np.nan)
    for i, (_, calib) in enumerate(calibrations):
        if calib is not None and calib.camera is not None:
            out[i] = [getattr(calib.camera, k) for k in OPTICS_COLUMNS]
    return out


def metres_to_target(z_m: Any, optics: Any, target: str) -> Any:
    """Depth ``z`` [m] as ``target``: itself (``"metric"``) or the apparent virtual depth, with
    ``optics`` ``[..., 3]`` = ``[D, B, F]`` mm broadcast against ``z`` along its leading axis
    (one row per stack). Points at or inside the focal length give NaN. numpy or torch."""
    if target == "metric":
        return z_m
    shape = (-1,) + (1,) * (z_m.ndim - 1)
    d, b, f = (optics[:, k].reshape(shape) for k in range(3))
    z_mm = z_m * 1e3
    image = f * z_mm / (z_mm - f)
    q = apparent_from_image_distance(image, d, b)
    bad = ~(z_mm > f)
    if isinstance(q, torch.Tensor):
        return torch.where(bad, torch.full_like(q, float("nan")), q)
    return np.where(bad, np.nan, q)


def require_optics(camera: Camera | None, where: str, model: str = "") -> Camera:
    """``camera``, or the one-line error for a camera-independent network without optics."""
    if camera is None:
        from ..errors import ModelError

        raise ModelError(
            f"{where}: model {model or '(unnamed)'} predicts apparent virtual depth, which needs "
            "the camera's optics to become metres; give the capture a calibration.json with a "
            "camera block (`plenodepth calibrate --raytrix cal.xml --image-size W H "
            "--focal-length-mm F --f-number N --focus-distance-m Z --out calibration.json`)"
        )
    return camera


def target_to_metres(
    value: np.ndarray, uncertainty: np.ndarray | None, camera: Camera | None, target: str,
    where: str = "capture",
) -> tuple[np.ndarray, np.ndarray | None]:  # fmt: skip
    """Network output (and its relative uncertainty) as metres on ``camera``.

    For an ``"apparent"`` network the relative uncertainty of ``q`` becomes a relative depth
    uncertainty through ``|d ln z / d ln q|`` (:meth:`Camera.depth_sensitivity_to_apparent`).
    """
    if target == "metric":
        return value, uncertainty
    camera = require_optics(camera, where)
    q = np.asarray(value, dtype=np.float64)
    z = camera.object_distance_from_apparent(q).astype(np.float32)
    if uncertainty is None:
        return z, None
    sens = camera.depth_sensitivity_to_apparent(q)
    unc = (np.asarray(uncertainty, dtype=np.float64) * sens).astype(np.float32)
    return z, np.where(np.isfinite(unc), unc, np.inf).astype(np.float32)


def metres_to_camera_target(
    z_m: np.ndarray, uncertainty: np.ndarray, camera: Camera | None, target: str,
    where: str = "capture",
) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """Inverse of :func:`target_to_metres`: depths [m] and their relative uncertainty as the
    network's own quantity on ``camera`` (float64; NaN where no ``q`` exists)."""
    z = np.asarray(z_m, dtype=np.float64)
    unc = np.asarray(uncertainty, dtype=np.float64)
    if target == "metric":
        return z, unc
    camera = require_optics(camera, where)
    with np.errstate(divide="ignore", invalid="ignore"):
        q = camera.apparent_virtual_depth(z)
        return q, unc / camera.depth_sensitivity_to_apparent(q)
