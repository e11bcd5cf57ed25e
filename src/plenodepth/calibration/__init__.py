"""Calibration: the project's JSON format, Raytrix XML import and white-image grid fitting."""

from __future__ import annotations

from .json_format import Calibration, load_calibration, save_calibration
from .raytrix import RaytrixCalibration, read_raytrix_calibration, read_raytrix_xml
from .white import (
    WhiteCalibration,
    calibrate_white_file,
    calibrate_white_image,
    estimate_lattice,
    synthetic_white_image,
    white_image_grid,
)

__all__ = [
    "Calibration",
    "RaytrixCalibration",
    "WhiteCalibration",
    "calibrate_white_file",
    "calibrate_white_image",
    "estimate_lattice",
    "load_calibration",
    "read_raytrix_calibration",
    "read_raytrix_xml",
    "save_calibration",
    "synthetic_white_image",
    "white_image_grid",
]
