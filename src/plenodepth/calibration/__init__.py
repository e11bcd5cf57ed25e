"""Calibration: the project's JSON format, Raytrix XML import and white-image grid fitting."""

from __future__ import annotations

from .json_format import Calibration, load_calibration, save_calibration

__all__ = ["Calibration", "load_calibration", "save_calibration"]
