"""Dense uncertainty: the solver's raw score -> expected absolute relative error per pixel.

:func:`plenodepth.dense.solver.densify` computes, per pixel, a raw score
``hypot(spread, sigma_points) / sqrt(evidence)``: ``spread`` is the weighted RMS relative
residual of the points the smoother averages there (large across depth jumps and where points
disagree), ``sigma_points`` the weighted mean calibrated error of those points, and
``evidence`` (0-1) the smoothed point weight arriving at the pixel relative to the median at the
points themselves (small far from any point: the textureless areas where the map is a guess).

Calibration
-----------
:data:`SCORE_TABLE` / :data:`ERROR_TABLE` map the score to the expected absolute relative error
by linear interpolation in log score (constant beyond the ends). They were measured by
``python benchmarks/calibrate_dense.py`` on the 17 calibration captures of
:mod:`plenodepth.dense.fusion` (none used by the evaluation): every valid pixel binned by
deciles of its score, each entry the bin's mean absolute relative error against the exact
``depth_gt``, made non-decreasing. The raw score came out close to calibrated already (0.056 ->
0.032 measured, 0.16 -> 0.15, 0.96 -> 0.36: it overstates the error only where almost no
evidence arrives, where errors saturate). ``benchmarks/eval_dense.py`` checks the calibration on
held-out captures (predicted against measured mean error per decile).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

#: Raw score (bin medians) and the mean absolute relative error measured in each bin.
SCORE_TABLE = (0.056, 0.061, 0.068, 0.077, 0.092, 0.116, 0.158, 0.219, 0.360, 0.965)
ERROR_TABLE = (0.032, 0.036, 0.050, 0.062, 0.080, 0.103, 0.148, 0.193, 0.243, 0.362)


def calibrate_score(score: NDArray[np.floating]) -> NDArray[np.float32]:
    """Expected absolute relative error of each pixel from the solver's raw score."""
    s = np.asarray(score, np.float64)
    out = np.interp(np.log(np.maximum(np.nan_to_num(s, nan=1e3), 1e-6)),
                    np.log(SCORE_TABLE), ERROR_TABLE)  # fmt: skip
    return out.astype(np.float32)


def mask_uncertain(
    depth: NDArray[np.float32], uncertainty: NDArray[np.float32], max_uncertainty: float | None
) -> NDArray[np.float32]:
    """``depth`` with NaN where the expected relative error exceeds ``max_uncertainty``."""
    if max_uncertainty is None or not np.isfinite(max_uncertainty):
        return depth
    return np.where(uncertainty <= max_uncertainty, depth, np.nan).astype(np.float32)
