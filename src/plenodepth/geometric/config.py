"""Configuration, result type and small helpers of the geometric baseline."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..grid import MicrolensGrid
from ..optics import Camera

#: Rec. 601 luma weights (as :data:`plenodepth.stacks.crops.LUMA`).
LUMA = np.array([0.299, 0.587, 0.114], dtype=np.float32)


@dataclass(frozen=True)
class GeometricConfig:
    """Settings of the geometric baseline (defaults tuned on the r5-like camera, 0.3-2 m).

    Search: virtual depths ``v_min..v_max`` uniform in ``1/v`` with ``n_hypotheses`` values;
    neighbours up to ``rings`` (1 or 2); disc radius ``R - lens_border - rim_margin_px``;
    ``defocus_correction`` models where blurred pixels really look (:mod:`.defocus`); turn it
    off for images that follow the chief-ray mapping exactly (e.g. :mod:`.synthetic`).

    Filter (``kept``), all must hold: ``texture >= min_texture``, ``curvature >= min_curvature``,
    ``uniqueness <= max_uniqueness``, ``cost <= max_cost``, at least ``min_pairs`` neighbour pairs
    saw the minimum, and the minimum is not on the first or last hypothesis. The defaults sit
    between what uniform / 5 %-contrast planes give (texture ~0.006, cost ~0.94, uniqueness ~0.98)
    and what weakly textured surfaces still matched to a few percent give (texture >= 0.015,
    cost <= 0.3, uniqueness <= 0.5).
    """

    v_min: float = 1.6
    v_max: float = 12.0
    n_hypotheses: int = 32
    rings: int = 2
    rim_margin_px: float = 1.5
    defocus_correction: bool = True
    max_rim_shift_px: float = 0.5
    min_sample_weight: float = 0.05
    min_overlap_px: float = 24.0
    sharp_blur_px: float = 1.5
    noise_floor: float = 0.003
    uniqueness_separation_px: float = 1.0
    refine_window: int = 2
    # torch intra-op threads during the sweep; its operations are small, and on a busy 2-core
    # machine a thread pool stalled 10x (0 keeps torch's own setting).
    num_threads: int = 1
    # Output lenses: those whose flower stack of this size / rings lies inside the image.
    output_size: int = 23
    output_rings: int = 1
    # Filter thresholds and score references.
    min_texture: float = 0.012
    min_curvature: float = 0.02
    max_uniqueness: float = 0.6
    max_cost: float = 0.35
    min_pairs: int = 2
    texture_ref: float = 0.05
    curvature_ref: float = 0.1

    def __post_init__(self) -> None:
        if not 1.0 < self.v_min < self.v_max:
            raise ValueError(f"need 1 < v_min < v_max, got {self.v_min}, {self.v_max}")
        if self.n_hypotheses < 5:
            raise ValueError(f"n_hypotheses must be at least 5, got {self.n_hypotheses}")
        if self.rings not in (1, 2):
            raise ValueError(f"rings must be 1 or 2, got {self.rings}")
        if self.refine_window < 1:
            raise ValueError(f"refine_window must be >= 1, got {self.refine_window}")
        if self.max_rim_shift_px <= 0 or self.min_overlap_px < 3:
            raise ValueError("max_rim_shift_px must be > 0 and min_overlap_px >= 3")


@dataclass(frozen=True, eq=False)
class VirtualDepthResult:
    """Per-lens virtual depth and its confidence, for the lenses ``lens_index`` of the grid.

    ``v`` is NaN where no estimate exists (``valid`` False). ``disparity_px`` is the matching
    shift at a one-pitch baseline, ``cost`` the parabola's minimum (``1 - ZNCC``), ``costs`` the
    cost volume ``(N, H)`` over ``v_hypotheses`` (NaN where no pair saw a hypothesis), ``pairs``
    the neighbour pairs that saw the minimum, ``timings`` seconds per stage.
    """

    lens_index: NDArray[np.intp]
    v: NDArray[np.float64]
    disparity_px: NDArray[np.float64]
    cost: NDArray[np.float32]
    curvature: NDArray[np.float32]
    uniqueness: NDArray[np.float32]
    texture: NDArray[np.float32]
    pairs: NDArray[np.int32]
    valid: NDArray[np.bool_]
    kept: NDArray[np.bool_]
    score: NDArray[np.float32]
    v_hypotheses: NDArray[np.float64]
    costs: NDArray[np.float32]
    timings: dict[str, float] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.v)


# ------------------------------------------------------------------------------ helpers
def luminance(image: NDArray[Any]) -> NDArray[np.float32]:
    """``(H, W)`` float32 luma of an ``(H, W, 3)`` RGB image (an ``(H, W)`` image passes)."""
    if image.ndim == 2:
        return np.ascontiguousarray(image, dtype=np.float32)
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"expected an (H, W) or (H, W, 3) image, got shape {image.shape}")
    return np.einsum("hwc,c->hw", image.astype(np.float32, copy=False), LUMA)


def valid_radius_px(camera: Camera, grid: MicrolensGrid, config: GeometricConfig) -> float:
    """Radius of the micro-image disc used for matching (never past half a pitch)."""
    r = camera.micro_image_radius_px - grid.lens_border_px - config.rim_margin_px
    r = min(r, 0.5 * grid.pitch_px - 0.5)
    if r < 2.0:
        raise ValueError(f"usable micro-image radius is only {r:.2f} px; lower rim_margin_px")
    return float(r)


def k_of_v(camera: Camera, v: Any) -> NDArray[np.float64]:
    """Disparity per pixel of baseline, ``k(v) = (D + v B) / (v (D + B))``."""
    return camera.disparity_px(v, 1.0)


def v_of_k(camera: Camera, k: Any) -> NDArray[np.float64]:
    """Inverse of :func:`k_of_v` (NaN where ``k <= B / (D + B)``, beyond infinity)."""
    return camera.virtual_depth_from_disparity(k, 1.0)


def hypotheses(camera: Camera, config: GeometricConfig) -> NDArray[np.float64]:
    """Hypotheses as ``k`` values, uniform in ``1/v`` (increasing ``k``: far to near)."""
    k_lo = float(k_of_v(camera, config.v_max))
    k_hi = float(k_of_v(camera, config.v_min))
    return np.linspace(k_lo, k_hi, config.n_hypotheses)
