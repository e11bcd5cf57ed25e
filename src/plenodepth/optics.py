"""Thin-lens optics of a focused plenoptic camera (plenoptic 2.0, Raytrix type, Galilean layout).

Symbols (millimetres unless a name says otherwise):

- ``F``: main-lens focal length; ``N``: main-lens f-number (aperture ``A = F / N``);
- ``D``: main lens -> microlens array (MLA) distance; ``B``: MLA -> sensor distance;
- ``p``: microlens pitch; ``f_i``: focal length of microlens type ``i`` (three types);
- ``s``: pixel size; ``z``: object distance along the optical axis (the metric depth).

The main lens images an object at ``z`` to ``b(z) = F z / (z - F)``. Its *virtual depth* is
``v = (b - D) / B``: the distance of that image behind the MLA in units of ``B``. In the Galilean
layout ``b > D``, the microlenses see a virtual object behind them, ``f_i > B`` and ``v > 0``.

Public API works in metres for ``z`` (``*_m`` names) and in pixels for image quantities.
Every method is vectorised over numpy arrays.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .errors import CalibrationError

FloatArray = NDArray[np.float64]

#: Lens-type focus ranges are where a point's blur radius stays within this many pixels.
DEFAULT_FOCUS_BLUR_PX = 1.0
#: Scenes are drawn no farther than the total covering plane: at ``v >= 2`` every point is seen
#: by micro-images of all three lens types (at ``v < 2`` some see it in one lens only, so no
#: parallax exists there). Raytrix files state it as ``<tcp>``.
TOTAL_COVERING_VIRTUAL_DEPTH = 2.0
#: Scenes are drawn no nearer than this virtual depth: past it the one-pitch disparity is below
#: ``mu / 8`` and a lens type must be very weak to focus there (the envelope of issue #15).
SCENE_MAX_VIRTUAL_DEPTH = 8.0


@dataclass(frozen=True)
class Camera:
    """A focused plenoptic camera: thin main lens, three-type MLA and sensor.

    Lengths are in millimetres; ``width_px`` x ``height_px`` is the full sensor.
    """

    name: str
    focal_length_mm: float  # F
    f_number: float  # N
    mla_distance_mm: float  # D, main lens -> MLA
    sensor_distance_mm: float  # B, MLA -> sensor
    pitch_mm: float  # p, microlens pitch
    lens_focal_lengths_mm: tuple[float, float, float]  # f_i of the three lens types
    pixel_size_mm: float  # s
    width_px: int
    height_px: int
    #: Vendor per-type virtual-depth ranges ``((v_min, v_max), ...)`` (Raytrix
    #: ``<lens_type>/<depth_range>``); ``None``: derived from the blur radius (:meth:`focus_range`).
    lens_depth_ranges: tuple[tuple[float, float], ...] | None = None

    def __post_init__(self) -> None:
        positive = {
            "focal_length_mm": self.focal_length_mm,
            "f_number": self.f_number,
            "mla_distance_mm": self.mla_distance_mm,
            "sensor_distance_mm": self.sensor_distance_mm,
            "pitch_mm": self.pitch_mm,
            "pixel_size_mm": self.pixel_size_mm,
        }
        for key, value in positive.items():
            if not np.isfinite(value) or value <= 0:
                raise CalibrationError(f"camera {self.name!r}: {key} must be > 0, got {value}")
        if self.width_px <= 0 or self.height_px <= 0:
            raise CalibrationError(f"camera {self.name!r}: sensor size must be positive")
        if len(self.lens_focal_lengths_mm) != 3:
            raise CalibrationError(f"camera {self.name!r}: need three microlens focal lengths")
        for f_i in self.lens_focal_lengths_mm:
            if f_i <= self.sensor_distance_mm:
                raise CalibrationError(
                    f"camera {self.name!r}: microlens focal length {f_i} mm must exceed "
                    f"B = {self.sensor_distance_mm} mm (Galilean layout)"
                )
        # Coerce tuple-likes (e.g. lists from JSON) so the dataclass stays hashable.
        object.__setattr__(
            self, "lens_focal_lengths_mm", tuple(float(f) for f in self.lens_focal_lengths_mm)
        )
        if self.lens_depth_ranges is not None:
            try:
                ranges = tuple((float(lo), float(hi)) for lo, hi in self.lens_depth_ranges)
            except (TypeError, ValueError):
                raise CalibrationError(
                    f"camera {self.name!r}: lens_depth_ranges must be three [v_min, v_max] pairs"
                ) from None
            if len(ranges) != 3 or not all(0 < lo < hi for lo, hi in ranges):
                raise CalibrationError(
                    f"camera {self.name!r}: lens_depth_ranges must be three [v_min, v_max] "
                    f"pairs with 0 < v_min < v_max, got {self.lens_depth_ranges}"
                )
            object.__setattr__(self, "lens_depth_ranges", ranges)

    # ----------------------------------------------------------------- presets and I/O
    @classmethod
    def preset(cls, name: str) -> Camera:
        """A named camera: ``"r5-like"`` (the default simulated camera), ``"r12-a"`` (a real
        calibrated R12), ``"r29-like"`` or ``"r42-like"`` (real Raytrix geometry, designed
        optics)."""
        key = name.lower()
        if key not in _PRESETS:
            raise CalibrationError(
                f"unknown camera preset {name!r}; choose one of {', '.join(sorted(_PRESETS))}"
            )
        return _PRESETS[key]()

    @staticmethod
    def preset_names() -> tuple[str, ...]:
        return tuple(sorted(_PRESETS))

    def to_dict(self) -> dict[str, Any]:
        data = dataclasses.asdict(self)
        data["lens_focal_lengths_mm"] = list(self.lens_focal_lengths_mm)
        if self.lens_depth_ranges is None:
            del data["lens_depth_ranges"]
        else:
            data["lens_depth_ranges"] = [list(r) for r in self.lens_depth_ranges]
        return data

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Camera:
        """A camera from its :meth:`to_dict` form. A malformed block is a
        :class:`CalibrationError` naming the field (types and physical ranges, see
        :func:`plenodepth.validation.check_camera_dict`)."""
        from .validation import check_camera_dict

        check_camera_dict(data, "camera description", "camera", CalibrationError)
        try:
            return cls(
                name=str(data["name"]),
                focal_length_mm=float(data["focal_length_mm"]),
                f_number=float(data["f_number"]),
                mla_distance_mm=float(data["mla_distance_mm"]),
                sensor_distance_mm=float(data["sensor_distance_mm"]),
                pitch_mm=float(data["pitch_mm"]),
                lens_focal_lengths_mm=tuple(float(f) for f in data["lens_focal_lengths_mm"]),
                pixel_size_mm=float(data["pixel_size_mm"]),
                width_px=int(data["width_px"]),
                height_px=int(data["height_px"]),
                lens_depth_ranges=data.get("lens_depth_ranges"),
            )
        except (TypeError, ValueError) as exc:  # e.g. a bool, or ranges of the wrong shape
            raise CalibrationError(f"camera description is malformed: {exc}") from None

    def with_sensor(self, width_px: int, height_px: int) -> Camera:
        """The same optics on a centred sensor crop (used for fast simulations and tests)."""
        return dataclasses.replace(self, width_px=int(width_px), height_px=int(height_px))

    # ----------------------------------------------------------------- derived constants
    @property
    def sensor_px(self) -> tuple[int, int]:
        """Sensor size ``(W, H)`` in pixels."""
        return (self.width_px, self.height_px)

    @property
    def aperture_mm(self) -> float:
        """Main-lens aperture diameter ``A = F / N``."""
        return self.focal_length_mm / self.f_number

    @property
    def natural_focal_px(self) -> float:
        """Focal length of the natural (total-focus) view in pixels: the main-lens centre sits
        ``D + B`` in front of the sensor, so the natural frame is a pinhole camera with this focal
        length and its principal point at the sensor centre."""
        return (self.mla_distance_mm + self.sensor_distance_mm) / self.pixel_size_mm

    @property
    def principal_point_px(self) -> tuple[float, float]:
        """Optical axis on the sensor, ``(cx, cy)`` in pixels (pixel centres at integers)."""
        return ((self.width_px - 1) / 2.0, (self.height_px - 1) / 2.0)

    @property
    def micro_image_pitch_px(self) -> float:
        """Distance between adjacent micro-image centres, ``mu = p (D + B) / (D s)``.

        Micro-image centres are microlens centres projected through the main-lens centre, hence
        the ``(D + B) / D`` magnification over the physical lens pitch.
        """
        d, b = self.mla_distance_mm, self.sensor_distance_mm
        return self.pitch_mm * (d + b) / (d * self.pixel_size_mm)

    @property
    def micro_image_radius_px(self) -> float:
        """Micro-image radius ``R = (A / 2) B / D`` in pixels: where a pixel is 50 % lit.

        The rim is soft, not a hard edge: a pixel's ray bundle through its microlens covers a disc
        of radius ``(p/2)(1 + D/(v_i B))`` on the main lens, so illumination falls off over about
        ``(p/2)(B/D + 1/v_i)/s`` pixels around ``R`` (2-5 px on the r5-like camera).
        """
        r_mm = 0.5 * self.aperture_mm * self.sensor_distance_mm / self.mla_distance_mm
        return r_mm / self.pixel_size_mm

    @property
    def lens_virtual_depths(self) -> tuple[float, float, float]:
        """Virtual depth each lens type images sharply, ``v_i = f_i / (f_i - B)``."""
        b = self.sensor_distance_mm
        return tuple(float(f / (f - b)) for f in self.lens_focal_lengths_mm)  # type: ignore[return-value]

    # ----------------------------------------------------------------- depth conversions
    def image_distance_mm(self, z_m: ArrayLike) -> FloatArray:
        """Main-lens image distance ``b(z) = F z / (z - F)`` in mm for object distance ``z`` [m]."""
        z = np.asarray(z_m, dtype=np.float64) * 1e3
        f = self.focal_length_mm
        return f * z / (z - f)

    def virtual_depth(self, z_m: ArrayLike) -> FloatArray:
        """Virtual depth ``v = (b(z) - D) / B`` of an object at ``z`` metres."""
        return (self.image_distance_mm(z_m) - self.mla_distance_mm) / self.sensor_distance_mm

    def object_distance(self, v: ArrayLike) -> FloatArray:
        """Metric depth [m] of virtual depth ``v``: ``z = F (D + v B) / (D + v B - F)``.

        This is the thin-lens conversion used for Raytrix virtual depth (libpleno, the stepwise
        calibration family). Virtual depths whose image lies in front of the main-lens focus
        (``D + v B <= F``) have no real object and give NaN.
        """
        b = self.mla_distance_mm + np.asarray(v, dtype=np.float64) * self.sensor_distance_mm
        f = self.focal_length_mm
        with np.errstate(divide="ignore", invalid="ignore"):
            z = np.where(b > f, f * b / (b - f), np.nan)
        return z * 1e-3

    def apparent_virtual_depth(self, z_m: ArrayLike) -> FloatArray:
        """The camera-independent depth a flower stack shows: baseline / disparity of a point at
        ``z`` metres, ``q = v (D + B) / (D + v B)`` (:func:`apparent_from_image_distance`)."""
        b = self.image_distance_mm(z_m)
        return apparent_from_image_distance(b, self.mla_distance_mm, self.sensor_distance_mm)

    def object_distance_from_apparent(self, q: ArrayLike) -> FloatArray:
        """Metric depth [m] of apparent virtual depth ``q`` (inverse of
        :meth:`apparent_virtual_depth`); NaN where no real object has it."""
        qq = np.asarray(q, dtype=np.float64)
        d, bb = self.mla_distance_mm, self.sensor_distance_mm
        with np.errstate(divide="ignore", invalid="ignore"):
            b = image_distance_from_apparent(qq, d, bb)
            f = self.focal_length_mm
            z = np.where((qq > 0) & (qq * bb < d + bb) & (b > f), f * b / (b - f), np.nan)
        return z * 1e-3

    def depth_sensitivity_to_apparent(self, q: ArrayLike) -> FloatArray:
        """``|d ln z / d ln q|``: a relative error ``e`` in apparent virtual depth ``q`` is a
        relative depth error ``e`` times this (first order). From ``b(q)`` and ``z(b)``:
        ``d ln b / d ln q = q B / (D + B - q B)``, ``d ln z / d ln b = -F / (b - F)``."""
        qq = np.asarray(q, dtype=np.float64)
        d, bb, f = self.mla_distance_mm, self.sensor_distance_mm, self.focal_length_mm
        with np.errstate(divide="ignore", invalid="ignore"):
            b = image_distance_from_apparent(qq, d, bb)
            return np.abs(qq * bb / (d + bb - qq * bb) * f / (b - f))

    # ----------------------------------------------------------------- disparity
    def disparity_px(self, v: ArrayLike, baseline_px: ArrayLike) -> FloatArray:
        """Shift between two micro-images of a point at virtual depth ``v``.

        ``baseline_px`` is the distance between the two *micro-image* centres. A virtual point at
        lateral position X seen through a microlens at c lands on the sensor at
        ``c + (X - c) / v``; measured from the micro-image centre ``c (D + B) / D`` that is
        ``X / v - c (1 / v + B / D)``. Between two lenses whose micro-image centres are
        ``d`` apart the image therefore moves by ``d (D + v B) / (v (D + B))`` against the
        baseline: close to the textbook ``d / v`` but exact (1-2 % different at these values).
        """
        d, b = self.mla_distance_mm, self.sensor_distance_mm
        vv = np.asarray(v, dtype=np.float64)
        return np.asarray(baseline_px, dtype=np.float64) * (d + vv * b) / (vv * (d + b))

    def virtual_depth_from_disparity(
        self, disparity_px: ArrayLike, baseline_px: ArrayLike
    ) -> FloatArray:
        """Inverse of :meth:`disparity_px`: ``v = d D / (disp (D + B) - d B)``."""
        d, b = self.mla_distance_mm, self.sensor_distance_mm
        disp = np.asarray(disparity_px, dtype=np.float64)
        base = np.asarray(baseline_px, dtype=np.float64)
        with np.errstate(divide="ignore", invalid="ignore"):
            denom = disp * (d + b) - base * b
            return np.where(denom > 0, base * d / denom, np.nan)

    def depth_error_from_disparity_error(
        self,
        z_m: ArrayLike,
        disparity_error_px: float = 0.1,
        baseline_px: float | None = None,
    ) -> FloatArray:
        """Depth error [m] caused by a disparity error at depth ``z`` (the physical yardstick).

        ``baseline_px`` defaults to one micro-image pitch (adjacent lenses).
        """
        base = self.micro_image_pitch_px if baseline_px is None else float(baseline_px)
        v = self.virtual_depth(z_m)
        disp = self.disparity_px(v, base)
        v_err = self.virtual_depth_from_disparity(disp - disparity_error_px, base)
        return np.abs(self.object_distance(v_err) - np.asarray(z_m, dtype=np.float64))

    # ----------------------------------------------------------------- lens-type focus
    def blur_radius_px(self, v: ArrayLike, lens_type: ArrayLike) -> FloatArray:
        """Defocus blur radius on the sensor, ``(p / 2) |1/v - 1/v_i|``, in pixels."""
        vi = np.asarray(self.lens_virtual_depths)[np.asarray(lens_type, dtype=np.intp)]
        vv = np.asarray(v, dtype=np.float64)
        return 0.5 * self.pitch_mm * np.abs(1.0 / vv - 1.0 / vi) / self.pixel_size_mm

    def focus_range(
        self, lens_type: int, blur_px: float = DEFAULT_FOCUS_BLUR_PX
    ) -> tuple[float, float]:
        """Virtual-depth interval ``(v_min, v_max)`` lens type ``lens_type`` sees sharply.

        The vendor's range when the camera carries one (:attr:`lens_depth_ranges`), else where
        the blur radius is at most ``blur_px`` pixels; ``v_max`` is ``inf`` when the range
        reaches past infinity in virtual-depth terms.
        """
        if self.lens_depth_ranges is not None:
            return self.lens_depth_ranges[int(lens_type)]
        vi = self.lens_virtual_depths[int(lens_type)]
        delta = 2.0 * blur_px * self.pixel_size_mm / self.pitch_mm
        lo_inv, hi_inv = 1.0 / vi - delta, 1.0 / vi + delta
        v_min = 1.0 / hi_inv
        v_max = float("inf") if lo_inv <= 0 else 1.0 / lo_inv
        return (float(v_min), float(v_max))

    def best_lens_type(self, v: ArrayLike) -> NDArray[np.intp]:
        """Lens type with the least blur at virtual depth ``v``."""
        inv = 1.0 / np.asarray(v, dtype=np.float64)[..., None]
        return np.argmin(np.abs(inv - 1.0 / np.asarray(self.lens_virtual_depths)), axis=-1)

    def working_range_m(self, blur_px: float = DEFAULT_FOCUS_BLUR_PX) -> tuple[float, float]:
        """Metric depth range ``(z_near, z_far)`` that at least one lens type sees sharply."""
        ranges = [self.focus_range(t, blur_px) for t in range(3)]
        v_lo = min(r[0] for r in ranges)
        v_hi = max(r[1] for r in ranges)
        z_far = float(self.object_distance(v_lo))
        z_near = float(self.object_distance(v_hi)) if np.isfinite(v_hi) else float("nan")
        return (z_near, z_far)

    def scene_virtual_depth_range(self) -> tuple[float, float]:
        """Virtual depths ``(v_far, v_near)`` a scene for this camera should span by default.

        The union of the lens types' focus ranges, no farther than the total covering plane
        (:data:`TOTAL_COVERING_VIRTUAL_DEPTH`) and no nearer than
        :data:`SCENE_MAX_VIRTUAL_DEPTH`. For r5-like that is v 2-8 (2.0-0.29 m), for r12-a
        v 2-3.70 (0.375-0.353 m: that camera's focus setting leaves a 2 cm working range).
        """
        ranges = [self.focus_range(t) for t in range(3)]
        v_far = max(min(r[0] for r in ranges), TOTAL_COVERING_VIRTUAL_DEPTH)
        v_near = min(max(r[1] for r in ranges), SCENE_MAX_VIRTUAL_DEPTH)
        if not v_near > v_far:
            raise CalibrationError(
                f"camera {self.name!r}: its lens types focus only at v "
                f"{min(r[0] for r in ranges):.2f}-{max(r[1] for r in ranges):.2f}, outside the "
                f"usable {TOTAL_COVERING_VIRTUAL_DEPTH:g}-{SCENE_MAX_VIRTUAL_DEPTH:g}; check the "
                "lens focal lengths, or give the scene depths (--depth-range NEAR FAR)"
            )
        return (float(v_far), float(v_near))

    def scene_depth_range_m(self) -> tuple[float, float]:
        """Metric ``(z_near, z_far)`` of :meth:`scene_virtual_depth_range`."""
        v_far, v_near = self.scene_virtual_depth_range()
        z_near, z_far = (float(self.object_distance(v)) for v in (v_near, v_far))
        if not (np.isfinite(z_near) and np.isfinite(z_far)):
            raise CalibrationError(
                f"camera {self.name!r}: virtual depths {v_far:.2f}-{v_near:.2f} have no real "
                "object in front of the main lens (D + vB <= F); check F, D and B"
            )
        return (z_near, z_far)


def apparent_from_image_distance(b_mm: Any, d_mm: Any, sensor_mm: Any) -> Any:
    """Apparent virtual depth ``q`` of a main-lens image at ``b`` mm: ``(D + B)(b - D) / (B b)``.

    A point at virtual depth ``v = (b - D) / B`` moves by ``d (D + v B) / (v (D + B))`` between
    micro-images whose centres are ``d`` apart (:meth:`Camera.disparity_px`), so a flower
    stack resampled to a canonical pitch shows baseline / disparity ``q = v (D + B) / (D + v B)``
    whatever the camera: the quantity a camera-independent network predicts (``D + v B = b``).
    Plain arithmetic, so it takes numpy arrays and torch tensors alike.
    """
    return (d_mm + sensor_mm) * (b_mm - d_mm) / (sensor_mm * b_mm)


def image_distance_from_apparent(q: Any, d_mm: Any, sensor_mm: Any) -> Any:
    """Inverse of :func:`apparent_from_image_distance`: ``b = D (D + B) / (D + B - q B)``."""
    return d_mm * (d_mm + sensor_mm) / (d_mm + sensor_mm - q * sensor_mm)


def _lens_focal_from_virtual_depth(b_mm: float, v_i: float) -> float:
    """``f_i = B v_i / (v_i - 1)``: the microlens focal length that focuses virtual depth v_i."""
    return b_mm * v_i / (v_i - 1.0)


def _r5_like() -> Camera:
    # A design in the spirit of the Raytrix R5 used by the paper (CMV4000 sensor), not a vendor
    # spec: D is chosen so that z = 2 m sits exactly at v = 2 (the total covering plane).
    f, b = 25.0, 0.337
    z_focus_mm = 2000.0
    d = f * z_focus_mm / (z_focus_mm - f) - 2.0 * b
    return Camera(
        name="r5-like",
        focal_length_mm=f,
        f_number=2.8,
        mla_distance_mm=d,
        sensor_distance_mm=b,
        pitch_mm=0.1275,
        lens_focal_lengths_mm=tuple(
            _lens_focal_from_virtual_depth(b, v) for v in (2.29, 3.20, 5.33)
        ),  # type: ignore[arg-type]
        pixel_size_mm=0.0055,
        width_px=2048,
        height_px=2048,
    )


def _r12_a() -> Camera:
    # The public COMPOTE / libpleno "R12-A" calibration of a Raytrix R12.
    return Camera(
        name="r12-a",
        focal_length_mm=49.885,
        f_number=4.0,
        mla_distance_mm=56.860,
        sensor_distance_mm=0.3371,
        pitch_mm=23.31 * 0.0055 * 56.860 / (56.860 + 0.3371),
        lens_focal_lengths_mm=(0.5827, 0.5240, 0.5606),
        pixel_size_mm=0.0055,
        width_px=4080,
        height_px=3068,
    )


def designed_camera(
    name: str,
    sensor_px: tuple[int, int],
    pixel_mm: float,
    pitch_px: float,
    focal_mm: float,
    f_number: float,
    far_m: float,
    lens_v: tuple[float, float, float] = (2.29, 3.20, 5.33),
    *,
    spacing: float = 1.0,
    lens_depth_ranges: tuple[tuple[float, float], ...] | None = None,
) -> Camera:
    """A camera designed like a Raytrix: micro-images of pitch ``pitch_px`` just touch at the
    working f-number (``R = mu / 2``, so ``B / D = mu s N / F``; ``spacing`` scales that ratio:
    above 1 they are a little apart, below 1 they overlap), the main lens focused so that
    ``far_m`` sits at the total covering plane ``v = 2`` (``D + 2 B`` is its image distance), and
    lens types that focus virtual depths ``lens_v`` (default the r5-like types)."""
    b_img = focal_mm * far_m * 1e3 / (far_m * 1e3 - focal_mm)  # image distance of far_m
    ratio = pitch_px * pixel_mm * f_number / focal_mm * spacing  # B / D
    d = b_img / (1.0 + 2.0 * ratio)  # b_img = D + 2 B
    b = ratio * d
    return Camera(
        name=name,
        focal_length_mm=focal_mm,
        f_number=f_number,
        mla_distance_mm=d,
        sensor_distance_mm=b,
        pitch_mm=pitch_px * pixel_mm * d / (d + b),
        lens_focal_lengths_mm=tuple(_lens_focal_from_virtual_depth(b, v) for v in lens_v),  # type: ignore[arg-type]
        pixel_size_mm=pixel_mm,
        width_px=sensor_px[0],
        height_px=sensor_px[1],
        lens_depth_ranges=lens_depth_ranges,
    )


def _r29_like() -> Camera:
    # The real R29 geometry (KAI-29050 sensor, 6576 x 4384 at 5.5 um; micro-image diameter
    # 38.3738 px in two real R29 calibration files) with a stated design for the optics: a 50 mm
    # f/2.8 lens focused so that 3 m sits at v = 2, B 0.59 mm (its lens types span 0.67-2.9 m).
    return designed_camera("r29-like", (6576, 4384), 0.0055, 38.3738, 50.0, 2.8, 3.0)


def _r42_like() -> Camera:
    # The real R42 sensor size (7716 x 5360, a full-frame-sized 42 MP sensor: 4.5 um pixels
    # assumed) with a stated design: 31 px micro-images, a 35 mm f/2.8 lens focused so that
    # 1.5 m sits at v = 2.
    return designed_camera("r42-like", (7716, 5360), 0.0045, 31.0, 35.0, 2.8, 1.5)


_PRESETS = {"r5-like": _r5_like, "r12-a": _r12_a, "r29-like": _r29_like, "r42-like": _r42_like}
