"""Stereo ground truth: a calibrated stereo pair beside the plenoptic camera -> natural-frame depth.

``calibration`` reads the rig, ``matching`` rectifies and runs SGBM with the paper's clean-up,
``reproject`` splats the coloured point cloud into the natural frame, ``pipeline`` ties them to
capture folders (``plenodepth stereo-gt``).
"""

from .calibration import PinholeCamera, StereoCalibration, load_stereo_calibration
from .config import StereoConfig
from .pipeline import (
    StereoResult,
    compare_depth,
    stereo_ground_truth,
    stereo_ground_truth_for_capture,
    write_stereo_ground_truth,
)

__all__ = [
    "PinholeCamera",
    "StereoCalibration",
    "StereoConfig",
    "StereoResult",
    "compare_depth",
    "load_stereo_calibration",
    "stereo_ground_truth",
    "stereo_ground_truth_for_capture",
    "write_stereo_ground_truth",
]
