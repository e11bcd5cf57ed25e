"""The camera envelope: the range of focused plenoptic cameras a camera-independent network knows.

A network that predicts a camera-independent quantity from canonical-pitch flower stacks (see
:mod:`plenodepth.sparse.target`) still only knows the cameras it was trained on: their
micro-image pitch (how much a canonical stack was resampled, and how sharp it is), f-number
(micro-image size and depth of field), the lattice angle (the directions in which the stack's
members show parallax), the virtual depths its scenes spanned, and the virtual depths its lens
types focus (the defocus pattern over a stack). :class:`CameraEnvelope` states those ranges. The
trainer writes the envelope of its training cameras into the model card, the simulator draws
training cameras from one (:func:`plenodepth.simulate.cameras.draw_calibration`), and inference
refuses a camera outside the card's envelope with the quantity that falls outside
(:meth:`CameraEnvelope.violations`).

Quantities the network cannot see are deliberately not part of the envelope: the main-lens
focal length and focus distance, and the pixel size, only set the metric scale, which comes from
the capture's own optics (:class:`plenodepth.optics.Camera`) after the network.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any

from .errors import PlenodepthError
from .grid import MicrolensGrid
from .optics import Camera

Range = tuple[float, float]


def lattice_angle_deg(grid: MicrolensGrid) -> float:
    """Direction of the lattice's first basis vector in degrees, in (-180, 180]: 0 for an
    unrotated ``rows`` lattice, 30 for ``columns``.

    Deliberately not folded modulo the lattice's 60-degree symmetry: a flower stack lists its
    members in lattice (axial) order, so a lattice turned by 60 degrees shows the network the
    same image with its members in other channels, which it was not trained on.
    """
    theta = math.degrees(grid.rotation_rad) + (30.0 if grid.orientation == "columns" else 0.0)
    folded = (theta + 180.0) % 360.0 - 180.0
    return 180.0 if folded == -180.0 else folded


def _angle_off(a: float, b: float) -> float:
    """Absolute difference of two directions in degrees (at most 180)."""
    return abs((a - b + 180.0) % 360.0 - 180.0)


def _in(value: float, lo_hi: Range, rtol: float) -> bool:
    lo, hi = lo_hi
    pad = rtol * max(abs(lo), abs(hi))
    return lo - pad <= value <= hi + pad


@dataclass(frozen=True)
class CameraEnvelope:
    """Ranges of the cameras a network was trained on (see the module docs).

    ``lattice_angles_deg`` lists the lattice directions (:func:`lattice_angle_deg`) trained
    around, ``max_rotation_deg`` how far from one of them a camera's may lie.
    ``scene_virtual_depth`` is the virtual-depth span of the training scenes (far, near);
    ``lens_virtual_depth`` the span of the lens types' in-focus virtual depths ``v_i``.
    """

    pitch_px: Range = (18.0, 42.0)
    f_number: Range = (2.0, 4.0)
    lattice_angles_deg: tuple[float, ...] = (0.0, 30.0)
    max_rotation_deg: float = 2.0
    scene_virtual_depth: Range = (2.0, 8.0)
    lens_virtual_depth: Range = (1.3, 8.5)
    #: Relative slack on the range checks (a camera 1 % past a bound is still inside).
    rtol: float = 0.01

    def __post_init__(self) -> None:
        for name in ("pitch_px", "f_number", "scene_virtual_depth", "lens_virtual_depth"):
            lo, hi = (float(x) for x in getattr(self, name))
            if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo <= hi):
                raise PlenodepthError(f"camera envelope: {name} must be 0 < lo <= hi, got {lo, hi}")
            object.__setattr__(self, name, (lo, hi))
        angles = tuple(float(a) for a in self.lattice_angles_deg)
        if not angles:
            raise PlenodepthError("camera envelope: lattice_angles_deg is empty")
        object.__setattr__(self, "lattice_angles_deg", angles)
        if not 0 <= float(self.max_rotation_deg) < 30:
            raise PlenodepthError("camera envelope: max_rotation_deg must be in [0, 30)")
        if not 0 <= float(self.rtol) <= 0.5:
            raise PlenodepthError(f"camera envelope: rtol must be in [0, 0.5], got {self.rtol}")

    # ------------------------------------------------------------------ checking
    def violations(self, camera: Camera, grid: MicrolensGrid | None = None) -> list[str]:
        """What about ``camera`` (and its ``grid``) lies outside the envelope, one phrase each;
        empty when it is inside."""
        out = []
        pitch = grid.pitch_px if grid is not None else camera.micro_image_pitch_px
        if not _in(pitch, self.pitch_px, self.rtol):
            out.append(f"micro-image pitch {pitch:.2f} px is outside {_fmt(self.pitch_px)} px")
        if not _in(camera.f_number, self.f_number, self.rtol):
            out.append(f"f-number {camera.f_number:g} is outside {_fmt(self.f_number)}")
        for t, v_i in enumerate(camera.lens_virtual_depths):
            if not _in(v_i, self.lens_virtual_depth, self.rtol):
                out.append(
                    f"lens type {t} focuses at virtual depth {v_i:.2f}, outside "
                    f"{_fmt(self.lens_virtual_depth)}"
                )
        if grid is not None:
            angle = lattice_angle_deg(grid)
            off = min(_angle_off(angle, a) for a in self.lattice_angles_deg)
            if off > self.max_rotation_deg:
                out.append(
                    f"lattice direction {angle:.2f} deg is {off:.2f} deg from the trained "
                    f"{', '.join(f'{a:g}' for a in self.lattice_angles_deg)} deg (at most "
                    f"{self.max_rotation_deg:g})"
                )
        try:
            v_far, v_near = camera.scene_virtual_depth_range()
        except PlenodepthError:
            v_far = v_near = float("nan")
        lo, hi = self.scene_virtual_depth
        if not (v_near > lo and v_far < hi):  # also false for NaN
            out.append(
                f"its lens types focus virtual depths {v_far:.2f}-{v_near:.2f}, which do not "
                f"overlap the trained {_fmt(self.scene_virtual_depth)}"
            )
        return out

    def contains(self, camera: Camera, grid: MicrolensGrid | None = None) -> bool:
        return not self.violations(camera, grid)

    # ------------------------------------------------------------------ I/O
    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], where: str = "envelope") -> CameraEnvelope:
        if not isinstance(data, Mapping):
            raise PlenodepthError(f"{where}: expected a JSON object, got {type(data).__name__}")
        known = set(cls.__dataclass_fields__)
        unknown = sorted(set(data) - known)
        if unknown:
            raise PlenodepthError(f"{where}: unknown field(s) {', '.join(unknown)}")
        try:
            kw: dict[str, Any] = {}
            for k, v in data.items():
                kw[k] = tuple(float(x) for x in v) if isinstance(v, list | tuple) else float(v)
            return cls(**kw)
        except (TypeError, ValueError) as exc:
            raise PlenodepthError(f"{where}: malformed camera envelope ({exc})") from None


def envelope_of(
    cameras: Sequence[tuple[Camera, MicrolensGrid]], rotation_margin_deg: float = 0.25
) -> CameraEnvelope:
    """The smallest envelope holding every ``(camera, grid)``: ranges of pitch, f-number, lens
    types' ``v_i`` and scene virtual depths; the lattice angles present (0 and/or 30 degrees,
    whichever each grid lies nearer) and the largest rotation from them, plus a small margin."""
    pitch = [g.pitch_px for _, g in cameras]
    f_number = [c.f_number for c, _ in cameras]
    v_i = [v for c, _ in cameras for v in c.lens_virtual_depths]
    scene = [c.scene_virtual_depth_range() for c, _ in cameras]
    angles = [lattice_angle_deg(g) for _, g in cameras]
    bases = sorted({min((0.0, 30.0), key=lambda b: _angle_off(a, b)) for a in angles})
    off = max(min(_angle_off(a, b) for b in bases) for a in angles)
    return CameraEnvelope(
        pitch_px=(min(pitch), max(pitch)),
        f_number=(min(f_number), max(f_number)),
        lattice_angles_deg=tuple(bases),
        max_rotation_deg=min(off + rotation_margin_deg, 29.0),
        scene_virtual_depth=(min(s[0] for s in scene), max(s[1] for s in scene)),
        lens_virtual_depth=(min(v_i), max(v_i)),
    )


def _fmt(r: Range) -> str:
    return f"{r[0]:g}-{r[1]:g}"


#: The envelope the shipped camera-independent network is trained across (issue #15): pitches
#: of the R5 (23.5 px) to the R29 (38.4 px) and beyond, f/2-f/4, rows and columns lattices with
#: small rotations, scenes over the usable virtual depths 2-8, and lens types from the real
#: files' layouts (v_i from ~1.4 for a [1, 3] type to ~7.5 for a [3.8, 100] type).
TRAINING_ENVELOPE = CameraEnvelope()
