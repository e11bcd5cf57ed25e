"""Configuration, result type and small helpers of the geometric baseline."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..colour import LUMA
from ..errors import CalibrationError
from ..grid import MicrolensGrid
from ..optics import SCENE_MAX_VIRTUAL_DEPTH, TOTAL_COVERING_VIRTUAL_DEPTH, Camera

#: The search reaches this factor farther than the scene's far virtual depth and ...
FAR_SEARCH_FACTOR = 1.25
#: ... this factor nearer than its near one (r5-like: v 2-8 -> 1.6-12), so that a minimum at
#: the scene's limits still has a hypothesis either side.
NEAR_SEARCH_FACTOR = 1.5


@dataclass(frozen=True)
class GeometricConfig:
    """Settings of the geometric baseline (tuned on the r5-like camera, 0.3-2 m).

    Camera independence: settings named ``*_px`` are **canonical pixels**, pixels of a
    micro-image at the canonical pitch of the flower stacks
    (:data:`plenodepth.stacks.CANONICAL_PITCH_PX`, 23.5 px, the r5-like camera's); on a camera
    of pitch ``mu`` they are multiplied by ``mu / 23.5`` (:func:`px_scale`; exactly 1 for
    r5-like), and ``min_overlap_px`` (an area) by its square. Blur, rim falloff, defocus shifts
    and disparities all scale with the pitch for the same virtual depth, so the method then
    behaves the same in virtual depth on every camera. ``noise_floor`` is an intensity.

    Search: virtual depths ``v_min..v_max`` uniform in ``1/v`` with ``n_hypotheses`` values;
    ``None`` (default) takes them from the camera's scene range
    (:meth:`Camera.scene_virtual_depth_range`, ``v_far / 1.25`` to ``v_near * 1.5``:
    1.6-12 for r5-like, 1.63-11.1 for r29-like), :func:`search_range`. Neighbours up to
    ``rings`` (1 or 2, lattice offsets on the grid's own basis, so ``rows``/``columns`` and
    rotations need nothing special). Disc radius ``R - lens_border - rim_margin_px``, and no
    farther out than where neighbouring micro-images' light reaches ``max_crosstalk`` of the
    lens's own (:func:`valid_radius_px`). ``defocus_correction`` models where blurred pixels
    really look (:mod:`.defocus`); turn it off for images that follow the chief-ray mapping
    exactly (e.g. :mod:`.synthetic`).

    Filter (``kept``), all must hold: ``texture >= min_texture``, ``curvature >= min_curvature``,
    ``uniqueness <= max_uniqueness``, ``cost <= max_cost``, at least ``min_pairs`` neighbour pairs
    saw the minimum, and the minimum is not on the first or last hypothesis. The defaults sit
    between what uniform / 5 %-contrast planes give (texture ~0.006, cost ~0.94, uniqueness ~0.98)
    and what weakly textured surfaces still matched to a few percent give (texture >= 0.015,
    cost <= 0.3, uniqueness <= 0.5). ``texture`` is the flower-stack texture score of the
    canonical-pitch centre crop, the learned method's.
    """

    v_min: float | None = None
    v_max: float | None = None
    n_hypotheses: int = 32
    rings: int = 2
    rim_margin_px: float = 1.5
    max_crosstalk: float = 0.35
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
    # Output lenses: those whose flower stack of this size (canonical px) / rings lies inside
    # the image, as the learned method's (plenodepth.stacks.stack_lenses).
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
        for name in ("v_min", "v_max"):
            value = getattr(self, name)
            if value is not None and not value > 1.0:
                raise ValueError(f"{name} must be > 1, got {value}")
        if self.v_min is not None and self.v_max is not None and not self.v_min < self.v_max:
            raise ValueError(f"need 1 < v_min < v_max, got {self.v_min}, {self.v_max}")
        if self.n_hypotheses < 5:
            raise ValueError(f"n_hypotheses must be at least 5, got {self.n_hypotheses}")
        if self.rings not in (1, 2):
            raise ValueError(f"rings must be 1 or 2, got {self.rings}")
        if self.refine_window < 1:
            raise ValueError(f"refine_window must be >= 1, got {self.refine_window}")
        if self.max_rim_shift_px <= 0 or self.min_overlap_px < 3:
            raise ValueError("max_rim_shift_px must be > 0 and min_overlap_px >= 3")
        if not self.max_crosstalk > 0:
            raise ValueError(f"max_crosstalk must be > 0, got {self.max_crosstalk}")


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


def px_scale(grid: MicrolensGrid) -> float:
    """Pixels per canonical pixel on this grid, ``mu / 23.5`` (exactly 1.0 for pitches the
    flower stacks crop natively, :func:`plenodepth.stacks.crops.stack_scale`)."""
    from ..stacks.crops import stack_scale

    return stack_scale(grid.pitch_px)


def valid_radius_px(camera: Camera, grid: MicrolensGrid, config: GeometricConfig) -> float:
    """Radius [px] of the micro-image disc used for matching.

    ``R - lens_border - rim_margin``, but never past :func:`crosstalk_radius_px` (designs whose
    micro-images touch, like r29-like at f/2.8, get light from the neighbours' soft rims well
    inside ``R``) nor past half a pitch. For r5-like that is 9.6 px (its crosstalk radius,
    10.1 px, does not bind), for r29-like 16.1 px (R - 1.5 canonical px would be 16.7 px).
    """
    r = camera.micro_image_radius_px - grid.lens_border_px - config.rim_margin_px * px_scale(grid)
    r = min(r, crosstalk_radius_px(camera, grid.pitch_px, config.max_crosstalk))
    r = min(r, 0.5 * grid.pitch_px - 0.5)
    if r < 2.0:
        raise ValueError(f"usable micro-image radius is only {r:.2f} px; lower rim_margin_px")
    return float(r)


def crosstalk_radius_px(camera: Camera, pitch_px: float, max_ratio: float) -> float:
    """Largest radius [px] out to which the light a pixel gets from the nearest neighbouring
    micro-image stays within ``max_ratio`` of its own lens's (worst lens types both ways).

    Light per (pixel, lens) is :func:`.defocus.lit_fraction` of the pixel's ray footprint; a
    neighbour one pitch away reaches ``R + rim`` px from its own centre. The default ratio 0.35
    lies just above what r5-like discs tolerate without measurable bias: 0.24 at the nominal
    9.6 px disc, 0.32 at the 9.9 px disc the optics fit uses (white-image radius 11.4 px), where
    its plane targets give B to 0.1 %. Tighter (0.25) binds there and biased that fit by 1.1 %;
    on r29-like 0.35 cuts the disc from 16.7 to 16.1 px and the high-v bias of rendered planes
    from +2.6 % to +0.9 % (v 7; 0.25, 15.2 px: +0.5 %).
    """
    from .defocus import lit_fraction

    r = np.linspace(0.0, 0.5 * pitch_px, int(np.ceil(50 * pitch_px)) + 1)
    own = np.min([lit_fraction(camera, r, t) for t in range(3)], axis=0)
    other = np.max([lit_fraction(camera, pitch_px - r, t) for t in range(3)], axis=0)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(own > 0, other / own, np.inf)
    over = np.flatnonzero(ratio > max_ratio)
    return float(r[-1] if len(over) == 0 else r[max(over[0] - 1, 0)])


def k_of_v(camera: Camera, v: Any) -> NDArray[np.float64]:
    """Disparity per pixel of baseline, ``k(v) = (D + v B) / (v (D + B))``."""
    return camera.disparity_px(v, 1.0)


def v_of_k(camera: Camera, k: Any) -> NDArray[np.float64]:
    """Inverse of :func:`k_of_v` (NaN where ``k <= B / (D + B)``, beyond infinity)."""
    return camera.virtual_depth_from_disparity(k, 1.0)


def search_range(camera: Camera, config: GeometricConfig) -> tuple[float, float]:
    """``(v_min, v_max)`` of the hypotheses: the config's, else the camera's scene range
    widened by :data:`FAR_SEARCH_FACTOR` / :data:`NEAR_SEARCH_FACTOR` (the total covering
    plane to :data:`~plenodepth.optics.SCENE_MAX_VIRTUAL_DEPTH` where the camera's lens types
    give no usable range)."""
    try:
        v_far, v_near = camera.scene_virtual_depth_range()
    except CalibrationError:
        v_far, v_near = TOTAL_COVERING_VIRTUAL_DEPTH, SCENE_MAX_VIRTUAL_DEPTH
    v_min = config.v_min if config.v_min is not None else v_far / FAR_SEARCH_FACTOR
    v_max = config.v_max if config.v_max is not None else v_near * NEAR_SEARCH_FACTOR
    if not 1.0 < v_min < v_max:
        raise ValueError(f"search range v {v_min:g}-{v_max:g} is empty; set v_min < v_max")
    return float(v_min), float(v_max)


def hypotheses(camera: Camera, config: GeometricConfig) -> NDArray[np.float64]:
    """Hypotheses as ``k`` values, uniform in ``1/v`` (increasing ``k``: far to near) over
    :func:`search_range`."""
    v_min, v_max = search_range(camera, config)
    k_lo = float(k_of_v(camera, v_max))
    k_hi = float(k_of_v(camera, v_min))
    return np.linspace(k_lo, k_hi, config.n_hypotheses)
