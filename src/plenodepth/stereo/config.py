"""Options of the stereo ground-truth pipeline (one frozen dataclass, validated on creation)."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any, Literal

from ..errors import PlenodepthError

SgbmMode = Literal["sgbm", "3way", "hh4"]


@dataclass(frozen=True)
class StereoConfig:
    """How stereo depth is matched, cleaned and reprojected (defaults: the simulated Mako rig).

    Depths outside ``[min_depth_m, max_depth_m]`` are not searched (they set the disparity range,
    so they bound the run time). Matching runs on the rectified pair resized by ``match_scale``
    (0.5 quarters the work and halves the disparity range; depth noise grows about 2x).
    """

    min_depth_m: float = 0.25
    max_depth_m: float = 5.0
    match_scale: float = 1.0
    block_size: int = 5
    uniqueness_ratio: int = 10
    pre_filter_cap: int = 31
    mode: SgbmMode = "sgbm"
    # Clean-up (the paper: consistency checks, gradient filters, speckle removal).
    lr_max_diff_px: float = 1.0  # left-right consistency, in matching-scale pixels
    speckle_window_px: int = 100  # connected blobs smaller than this (area, px) are removed
    speckle_range_px: float = 1.0  # disparity step that separates blobs
    hole_occluder_px: int = 32  # unmatched holes up to this radius occlude what lies behind
    edge_gap_px: int = 8  # vertical gaps at depth edges up to this long get the nearer side
    min_gradient: float = 1.5  # mean |grad| of the 8-bit grey image in the block, DN/px
    rectify_alpha: float = 0.0  # cv2.stereoRectify: 0 keeps only valid pixels
    # Reprojection into the natural frame.
    fov_guard: bool = True  # invalidate rays that leave the stereo view before they end
    use_right_view: bool = True  # also splat the right-reference cloud (fills left occlusions)
    footprint_margin: float = 1.1  # splat half-width = margin * max(0.5, magnification / 2)
    crack_tolerance: float = 0.03  # relative depth step that marks a see-through crack
    fill_holes: bool = True
    fill_tolerance: float = 0.01  # fill a hole only if its neighbours agree within this

    def __post_init__(self) -> None:
        if not 0 < self.min_depth_m < self.max_depth_m:
            raise PlenodepthError(
                f"stereo depth range must satisfy 0 < min < max, got {self.min_depth_m} .. "
                f"{self.max_depth_m} m"
            )
        if not 0.1 <= self.match_scale <= 1.0:
            raise PlenodepthError(f"match scale must be in [0.1, 1], got {self.match_scale}")
        if self.block_size < 1 or self.block_size % 2 == 0:
            raise PlenodepthError(f"SGBM block size must be odd and >= 1, got {self.block_size}")
        if self.mode not in ("sgbm", "3way", "hh4"):
            raise PlenodepthError(f"SGBM mode must be sgbm, 3way or hh4, got {self.mode!r}")
        if self.lr_max_diff_px < 0 or self.speckle_range_px < 0 or self.min_gradient < 0:
            raise PlenodepthError("stereo clean-up thresholds must be >= 0")
        if self.edge_gap_px < 0:
            raise PlenodepthError(f"edge gap must be >= 0 px, got {self.edge_gap_px}")
        if self.footprint_margin < 1.0:
            raise PlenodepthError("footprint margin must be >= 1 (smaller leaves cracks)")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)
