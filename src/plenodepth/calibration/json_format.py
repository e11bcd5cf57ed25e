"""The project's calibration file, ``calibration.json``: camera optics plus microlens grid.

Human-readable and versioned::

    {
      "format": "plenodepth-calibration", "version": 1,
      "units": {"optics": "mm", "grid": "px", "angles": "rad"},
      "camera": {"name": ..., "focal_length_mm": ..., ...} | null,
      "grid": {"image_size": [W, H], "pitch_px": ..., "reference_px": [x, y],
               "rotation_rad": ..., "orientation": "rows", "type_map": [0, 1, 2],
               "distortion": [k1, k2], "distortion_centre_px": null, "lens_border_px": 0.0},
      "source": "where it came from",
      "vendor": {...} | absent
    }

``vendor`` keeps what a vendor file said that the grid does not apply, for the record: for a
Raytrix XML its ``distortion`` block (``{"model": "Brown", "coefficients": [k1, k2],
"centre_px": [x, y], "applied": false, "note": ...}``), the per-type ``depth_range`` list, ``tcp``
and ``lens_border``.

``camera`` is null when only the grid is known (e.g. a vendor XML, which carries no metric model);
stages that need metric optics then say so. Floats are written with ``repr`` precision, so
``load(save(c)) == c`` exactly.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..errors import CalibrationError
from ..grid import MicrolensGrid
from ..io import atomic_write_json
from ..optics import Camera
from ..validation import check_version, read_json

FORMAT_NAME = "plenodepth-calibration"
FORMAT_VERSION = 1


@dataclass(frozen=True)
class Calibration:
    """Everything needed to interpret a raw image: optics (may be unknown) and grid."""

    grid: MicrolensGrid
    camera: Camera | None = None
    source: str = ""
    #: Vendor fields kept for the record (see the module notes); JSON types only.
    vendor: dict[str, Any] | None = None

    @classmethod
    def for_camera(
        cls, camera: Camera, image_size: tuple[int, int] | None = None
    ) -> Calibration:
        """Nominal calibration of a camera preset, on the full sensor or a centred crop."""
        size = image_size if image_size is not None else camera.sensor_px
        cam = camera.with_sensor(*size)
        return cls(grid=MicrolensGrid.for_camera(cam), camera=cam, source=f"nominal {camera.name}")

    def centred_crop(self, image_size: tuple[int, int]) -> Calibration:
        """This calibration on a centred ``W x H`` crop of its images: the grid moves by the
        crop offset (:meth:`MicrolensGrid.centred_crop`), the camera keeps its optics on the
        smaller sensor, ``source`` says so. The vendor block is kept as it was (full-frame
        coordinates, for the record). The full size returns ``self``."""
        w, h = (int(v) for v in image_size)
        if (w, h) == self.grid.image_size:
            return self
        w0, h0 = self.grid.image_size
        camera = None if self.camera is None else self.camera.with_sensor(w, h)
        note = (f"centred {w}x{h} crop of {w0}x{h0} (offset {0.5 * (w0 - w):g}, "
                f"{0.5 * (h0 - h):g} px)")  # fmt: skip
        return dataclasses.replace(
            self,
            grid=self.grid.centred_crop((w, h)),
            camera=camera,
            source=f"{self.source}; {note}" if self.source else note,
        )

    def require_camera(self, what: str, where: str | None = None) -> Camera:
        """The optics, or a clear one-line error (naming the file ``where``, if given) saying
        that ``what`` needs them and how to add them."""
        if self.camera is None:
            head = f"{where}: " if where else ""
            raise CalibrationError(
                f"{head}{what} needs the camera's metric optics (F, D, B): no camera block; add "
                "it with `plenodepth calibrate --raytrix cal.xml --image-size W H "
                "--focal-length-mm F --f-number N --focus-distance-m Z --out calibration.json`"
            )
        return self.camera

    def to_dict(self) -> dict[str, Any]:
        data = {
            "format": FORMAT_NAME,
            "version": FORMAT_VERSION,
            "units": {"optics": "mm", "grid": "px", "angles": "rad"},
            "camera": None if self.camera is None else self.camera.to_dict(),
            "grid": self.grid.to_dict(),
            "source": self.source,
        }
        if self.vendor is not None:
            data["vendor"] = self.vendor
        return data

    @classmethod
    def from_dict(cls, data: dict[str, Any], where: str = "calibration") -> Calibration:
        if not isinstance(data, dict) or data.get("format") != FORMAT_NAME:
            raise CalibrationError(
                f"{where}: not a plenodepth calibration (missing \"format\": \"{FORMAT_NAME}\"); "
                "create one with `plenodepth calibrate`"
            )
        check_version(data.get("version"), where, FORMAT_VERSION, "calibration format",
                      CalibrationError)  # fmt: skip
        try:
            grid = MicrolensGrid.from_dict(data["grid"])
            camera = None if data.get("camera") is None else Camera.from_dict(data["camera"])
        except KeyError as exc:
            raise CalibrationError(f"{where}: missing {exc} block") from None
        except CalibrationError as exc:
            raise CalibrationError(f"{where}: {exc}") from None
        vendor = data.get("vendor")
        if vendor is not None and not isinstance(vendor, dict):
            raise CalibrationError(f"{where}: \"vendor\" must be an object, got {vendor!r:.40}")
        return cls(grid=grid, camera=camera, source=str(data.get("source", "")), vendor=vendor)


def save_calibration(calibration: Calibration, path: str | os.PathLike[str]) -> None:
    """Write ``calibration.json`` atomically."""
    atomic_write_json(path, calibration.to_dict())


def load_calibration(path: str | os.PathLike[str]) -> Calibration:
    """Read ``calibration.json``; errors name the file and what is wrong."""
    path = Path(path)
    if not path.is_file():
        raise CalibrationError(
            f"{path}: calibration file not found; create it with `plenodepth calibrate`"
        )
    data = read_json(path, CalibrationError, what="calibration file")
    return Calibration.from_dict(data, where=str(path))
