"""Hexagonal microlens grid: the parametric model of the micro-image centres on the sensor.

Coordinates
-----------
Pixel coordinates are ``(x, y)``: x to the right, y down, origin at the centre of the top-left
pixel. Every lens has *axial* coordinates ``(a0, a1)`` on the two lattice base vectors ``e0`` and
``e1`` (60 degrees apart, both of length ``pitch_px``)::

    centre(a0, a1) = reference_px + R(rotation) (a0 e0 + a1 e1)      (then radial distortion)

``orientation="rows"``: ``e0 = (1, 0)``, ``e1 = (1/2, sqrt(3)/2)`` - lattice rows run along x
(Raytrix R5 / R12 style). ``orientation="columns"``: ``e0 = (sqrt(3)/2, 1/2)``, ``e1 = (0, 1)`` -
columns run along y. The *offset* (row, column) coordinates of the ``rows`` lattice are
``row = a1``, ``col = a0 + floor(a1 / 2)``: odd rows are shifted by half a pitch along +e0.

Neighbour order
---------------
Ring 1 (distance 1 pitch, 6 lenses) in axial offsets ``(1,0), (0,1), (-1,1), (-1,0), (0,-1),
(1,-1)``: angles ``theta0 + k 60 deg`` where angles are ``atan2(dy, dx)`` in image coordinates
(so with y down they turn clockwise on screen) and ``theta0`` is the rotation (``rows``) or the
rotation + 30 deg (``columns``). Ring 2 (the next 12: distances sqrt(3) and 2 pitches) in angle
order ``theta0 + k 30 deg``, starting with ``(2, 0)``. The order is fixed so that flower-stack
channel ``k`` means the same direction for every lens.

Lens types
----------
The three microlens types form interleaved sub-lattices spaced sqrt(3) pitches apart:
``type = type_map[(a0 - a1) mod 3]``. Any valid 3-type hexagonal MLA is one of the six
permutations ``type_map``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .errors import CalibrationError
from .optics import Camera

Orientation = Literal["rows", "columns"]

SQRT3 = float(np.sqrt(3.0))

#: Axial offsets of ring 1, in the documented angular order.
RING1_OFFSETS = np.array([(1, 0), (0, 1), (-1, 1), (-1, 0), (0, -1), (1, -1)], dtype=np.int64)
#: Axial offsets of ring 2 (distances sqrt(3) and 2), in angular order from 0 deg by 30 deg.
RING2_OFFSETS = np.array(
    [
        (2, 0), (1, 1), (0, 2), (-1, 2), (-2, 2), (-2, 1),
        (-2, 0), (-1, -1), (0, -2), (1, -2), (2, -2), (2, -1),
    ],
    dtype=np.int64,
)  # fmt: skip
RING_OFFSETS = {1: RING1_OFFSETS, 2: RING2_OFFSETS}


def stack_offsets(rings: int) -> NDArray[np.int64]:
    """Axial offsets ``(M, 2)`` of a flower stack's members in stack order: the centre
    ``(0, 0)``, then ring 1, then ring 2 (as :meth:`MicrolensGrid.stack_members`)."""
    if rings not in (0, 1, 2):
        raise ValueError(f"rings must be 0, 1 or 2, got {rings}")
    return np.concatenate(
        [np.zeros((1, 2), dtype=np.int64)] + [RING_OFFSETS[r] for r in range(1, rings + 1)]
    )


def axial_to_offset(axial: ArrayLike) -> NDArray[np.int64]:
    """Axial ``(a0, a1)`` -> offset ``(row, col)`` of the rows lattice (odd rows shifted +1/2)."""
    a = np.asarray(axial, dtype=np.int64)
    row = a[..., 1]
    col = a[..., 0] + np.floor_divide(row, 2)
    return np.stack([row, col], axis=-1)


def offset_to_axial(offset: ArrayLike) -> NDArray[np.int64]:
    """Offset ``(row, col)`` -> axial ``(a0, a1)``; inverse of :func:`axial_to_offset`."""
    o = np.asarray(offset, dtype=np.int64)
    row, col = o[..., 0], o[..., 1]
    return np.stack([col - np.floor_divide(row, 2), row], axis=-1)


def _times_2x2(points: NDArray[np.float64], m: NDArray[np.float64]) -> NDArray[np.float64]:
    """``points @ m`` for ``(..., 2)`` points and a 2 x 2 matrix, written out: numpy's matmul
    with an inner dimension of 2 runs about 10x slower than these four multiply-adds (measured
    on 4 M points: 2.2 s against 0.23 s), and every pixel of a full-sensor image goes through
    here."""
    x, y = points[..., 0], points[..., 1]
    return np.stack([x * m[0, 0] + y * m[1, 0], x * m[0, 1] + y * m[1, 1]], axis=-1)


def hex_round(frac_axial: ArrayLike) -> NDArray[np.int64]:
    """Nearest lattice point of fractional axial coordinates (cube-coordinate rounding).

    Exact for the hexagonal (triangular) lattice with base vectors 60 degrees apart: the result is
    the lattice point whose Voronoi cell (a hexagon) contains the input.
    """
    f = np.asarray(frac_axial, dtype=np.float64)
    rq, rs = hex_round_axes(f[..., 0], f[..., 1])
    return np.stack([rq, rs], axis=-1).astype(np.int64)


def hex_round_axes(
    q: NDArray[np.float64], s: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """:func:`hex_round` on separate axial arrays ``a0 = q``, ``a1 = s``; the rounded
    coordinates as floats (whole numbers), for callers that index with them directly."""
    # Cube coordinates (q, r, s) with q + r + s = 0: round each, fix the one that moved most.
    r = -q - s
    rq, rr, rs = np.round(q), np.round(r), np.round(s)
    dq, dr, ds = np.abs(rq - q), np.abs(rr - r), np.abs(rs - s)
    fix_q = (dq > dr) & (dq > ds)
    fix_s = ~fix_q & (ds > dr)
    rq = np.where(fix_q, -rr - rs, rq)
    rs = np.where(fix_s, -rq - rr, rs)
    return rq, rs


def _plain(value: Any) -> Any:
    """numpy scalars and arrays as Python numbers and lists (for the range checks)."""
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, tuple | list):
        return [_plain(v) for v in value]
    return value


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


@dataclass(frozen=True)
class MicrolensGrid:
    """Parametric hexagonal grid of micro-image centres on an image of ``image_size = (W, H)``.

    ``pitch_px`` is the micro-image pitch (distance between adjacent micro-image centres),
    ``reference_px`` the ``(x, y)`` centre of the lens with axial coordinates (0, 0).
    ``distortion`` holds radial coefficients ``(k1, k2)`` acting on the radius in pixels about
    ``distortion_centre_px`` (default: the image centre):
    ``x_d = c + (x - c)(1 + k1 r^2 + k2 r^4)``.
    ``lens_border_px`` is the rim of each micro-image to ignore (vignetting, cross-talk).
    """

    image_size: tuple[int, int]
    pitch_px: float
    reference_px: tuple[float, float]
    rotation_rad: float = 0.0
    orientation: Orientation = "rows"
    type_map: tuple[int, int, int] = (0, 1, 2)
    distortion: tuple[float, float] = (0.0, 0.0)
    distortion_centre_px: tuple[float, float] | None = None
    lens_border_px: float = 0.0
    _cache: dict[str, Any] = field(
        default_factory=dict, init=False, repr=False, compare=False, hash=False
    )

    def __post_init__(self) -> None:
        # Physical ranges, checked here so that every reader (calibration.json, Raytrix XML,
        # the white-image fit, code) is protected at once; see plenodepth.validation.
        from . import validation as v

        e = CalibrationError
        w, h = v.check_image_size(_plain(self.image_size), "", "grid.image_size", e)
        pitch = v.check_pitch_px(_plain(self.pitch_px), "", "grid.pitch_px", e)
        if self.orientation not in ("rows", "columns"):
            raise CalibrationError(
                f"grid orientation must be 'rows' or 'columns', got {self.orientation!r}"
            )
        types = _plain(self.type_map)
        if (
            not isinstance(types, list | tuple)
            or len(types) != 3
            or any(isinstance(t, bool) or not isinstance(t, int) for t in types)
            or sorted(types) != [0, 1, 2]
        ):
            raise CalibrationError(f"type_map must be a permutation of (0, 1, 2): {self.type_map}")
        bound = 10.0 * max(w, h)  # a reference lens far off the image is a broken file
        ref = v.check_vector(_plain(self.reference_px), "", "grid.reference_px", 2, e, bound)
        rot = v.check_rotation_rad(_plain(self.rotation_rad), "", "grid.rotation_rad", e)
        dist = v.check_vector(_plain(self.distortion), "", "grid.distortion", 2, e)
        v.check_distortion(dist, (w, h), "", "grid.distortion", e)
        border = v.check_lens_border_px(
            _plain(self.lens_border_px), pitch, "", "grid.lens_border_px", e
        )
        object.__setattr__(self, "image_size", (w, h))
        object.__setattr__(self, "pitch_px", pitch)
        object.__setattr__(self, "rotation_rad", rot)
        object.__setattr__(self, "reference_px", ref)
        object.__setattr__(self, "type_map", tuple(int(t) for t in types))
        object.__setattr__(self, "distortion", dist)
        object.__setattr__(self, "lens_border_px", border)
        if self.distortion_centre_px is not None:
            c = v.check_vector(
                _plain(self.distortion_centre_px), "", "grid.distortion_centre_px", 2, e, bound
            )
            object.__setattr__(self, "distortion_centre_px", c)

    # ----------------------------------------------------------------- construction
    @classmethod
    def for_camera(
        cls, camera: Camera, image_size: tuple[int, int] | None = None, **overrides: Any
    ) -> MicrolensGrid:
        """The camera's nominal grid: unrotated, ``rows`` lattice, a lens on the optical axis.

        ``image_size`` selects a centred sensor crop (the optical axis stays at its centre).
        """
        w, h = image_size if image_size is not None else camera.sensor_px
        params: dict[str, Any] = {
            "image_size": (int(w), int(h)),
            "pitch_px": camera.micro_image_pitch_px,
            "reference_px": ((w - 1) / 2.0, (h - 1) / 2.0),
        }
        params.update(overrides)
        return cls(**params)

    def centred_crop(self, image_size: tuple[int, int]) -> MicrolensGrid:
        """The same lenses on a centred ``W x H`` crop of the image.

        The reference point and an explicit distortion centre move by the crop offset
        ``((W0 - W) / 2, (H0 - H) / 2)`` (a half pixel where the sizes differ by an odd number),
        so every lens keeps its position relative to the image centre, the optical axis of the
        camera models in this package. A default distortion centre (the image centre) stays the
        image centre. Lens types follow the lenses (the reference lens is the same lens).
        """
        w, h = (int(v) for v in image_size)
        w0, h0 = self.image_size
        if not (0 < w <= w0 and 0 < h <= h0):
            raise CalibrationError(
                f"a centred crop must be 1..{w0} x 1..{h0} px of this {w0} x {h0} grid, "
                f"got {w} x {h}"
            )
        ox, oy = 0.5 * (w0 - w), 0.5 * (h0 - h)
        centre = self.distortion_centre_px
        return self.replace(
            image_size=(w, h),
            reference_px=(self.reference_px[0] - ox, self.reference_px[1] - oy),
            distortion_centre_px=None if centre is None else (centre[0] - ox, centre[1] - oy),
        )

    def replace(self, **changes: Any) -> MicrolensGrid:
        """A copy with some parameters changed (derived arrays are recomputed)."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        return {
            "image_size": list(self.image_size),
            "pitch_px": self.pitch_px,
            "reference_px": list(self.reference_px),
            "rotation_rad": self.rotation_rad,
            "orientation": self.orientation,
            "type_map": list(self.type_map),
            "distortion": list(self.distortion),
            "distortion_centre_px": (
                None if self.distortion_centre_px is None else list(self.distortion_centre_px)
            ),
            "lens_border_px": self.lens_border_px,
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> MicrolensGrid:
        """The grid of a ``"grid"`` block; every field is type- and range-checked."""
        if not isinstance(data, dict):
            raise CalibrationError(
                f'"grid" is {_short(data)}; it must be an object with image_size, pitch_px and '
                "reference_px (write it with `plenodepth calibrate`)"
            )
        missing = [k for k in ("image_size", "pitch_px", "reference_px") if k not in data]
        if missing:
            raise CalibrationError(
                f'"grid" lacks {", ".join(missing)}; re-create the file with `plenodepth calibrate`'
            )
        orientation = data.get("orientation", "rows")
        if orientation not in ("rows", "columns"):
            raise CalibrationError(
                f'"grid.orientation" is {_short(orientation)}; use "rows" or "columns"'
            )
        return cls(
            image_size=data["image_size"],
            pitch_px=data["pitch_px"],
            reference_px=data["reference_px"],
            rotation_rad=data.get("rotation_rad", 0.0),
            orientation=orientation,
            type_map=data.get("type_map", (0, 1, 2)),
            distortion=data.get("distortion", (0.0, 0.0)),
            distortion_centre_px=data.get("distortion_centre_px"),
            lens_border_px=data.get("lens_border_px", 0.0),
        )

    # ----------------------------------------------------------------- lattice geometry
    @property
    def basis(self) -> NDArray[np.float64]:
        """Rotated base vectors as rows ``[[e0x, e0y], [e1x, e1y]]`` in pixels."""
        theta0 = self.rotation_rad + (np.pi / 6.0 if self.orientation == "columns" else 0.0)
        angles = np.array([theta0, theta0 + np.pi / 3.0])
        return self.pitch_px * np.stack([np.cos(angles), np.sin(angles)], axis=1)

    @property
    def _distortion_centre(self) -> NDArray[np.float64]:
        if self.distortion_centre_px is not None:
            return np.asarray(self.distortion_centre_px)
        w, h = self.image_size
        return np.array([(w - 1) / 2.0, (h - 1) / 2.0])

    @property
    def has_distortion(self) -> bool:
        return any(k != 0.0 for k in self.distortion)

    def _distort(self, xy: NDArray[np.float64]) -> NDArray[np.float64]:
        if not self.has_distortion:
            return xy
        c = self._distortion_centre
        d = xy - c
        r2 = np.sum(d * d, axis=-1, keepdims=True)
        k1, k2 = self.distortion
        return c + d * (1.0 + k1 * r2 + k2 * r2 * r2)

    def _undistort(self, xy: NDArray[np.float64], iterations: int = 8) -> NDArray[np.float64]:
        if not self.has_distortion:
            return xy
        c = self._distortion_centre
        target = xy - c
        d = target.copy()
        k1, k2 = self.distortion
        for _ in range(iterations):  # fixed point; distortion is small, converges in a few steps
            r2 = np.sum(d * d, axis=-1, keepdims=True)
            d = target / (1.0 + k1 * r2 + k2 * r2 * r2)
        return c + d

    def axial_to_xy(self, axial: ArrayLike) -> NDArray[np.float64]:
        """Pixel position of (possibly fractional) axial coordinates, distortion applied."""
        a = np.asarray(axial, dtype=np.float64)
        xy = np.asarray(self.reference_px) + _times_2x2(a, self.basis)
        return self._distort(xy)

    def xy_to_axial(self, xy: ArrayLike) -> NDArray[np.float64]:
        """Fractional axial coordinates of pixel positions (inverse of :meth:`axial_to_xy`)."""
        p = self._undistort(np.asarray(xy, dtype=np.float64)) - np.asarray(self.reference_px)
        return _times_2x2(p, np.linalg.inv(self.basis))

    def nearest_lens(self, xy: ArrayLike) -> NDArray[np.intp]:
        """Index of the lens whose micro-image cell contains each pixel position, -1 if none."""
        axial = hex_round(self.xy_to_axial(xy))
        return self.index_of(axial)

    # ----------------------------------------------------------------- lens enumeration
    def _lattice(self) -> dict[str, Any]:
        cache = self._cache
        if "axial" in cache:
            return cache
        w, h = self.image_size
        corners = np.array([[-0.5, -0.5], [w - 0.5, -0.5], [-0.5, h - 0.5], [w - 0.5, h - 0.5]])
        frac = self.xy_to_axial(corners)
        lo = np.floor(frac.min(axis=0)).astype(np.int64) - 2
        hi = np.ceil(frac.max(axis=0)).astype(np.int64) + 2
        a0, a1 = np.meshgrid(
            np.arange(lo[0], hi[0] + 1), np.arange(lo[1], hi[1] + 1), indexing="xy"
        )
        axial = np.stack([a0.ravel(), a1.ravel()], axis=1)
        xy = self.axial_to_xy(axial)
        inside = (
            (xy[:, 0] >= -0.5) & (xy[:, 0] <= w - 0.5) & (xy[:, 1] >= -0.5) & (xy[:, 1] <= h - 0.5)
        )
        axial, xy = axial[inside], xy[inside]
        # Row-major order (by offset row, then x) so lens indices read like the image.
        order = np.lexsort((xy[:, 0], axial[:, 1]))
        axial, xy = axial[order], xy[order]
        table = np.full((hi[1] - lo[1] + 1, hi[0] - lo[0] + 1), -1, dtype=np.intp)
        table[axial[:, 1] - lo[1], axial[:, 0] - lo[0]] = np.arange(len(axial))
        cache.update(axial=axial, xy=xy, table=table, lo=lo)
        return cache

    @property
    def axial(self) -> NDArray[np.int64]:
        """``(N, 2)`` axial coordinates of every lens whose centre lies on the image."""
        return self._lattice()["axial"]

    @property
    def centres(self) -> NDArray[np.float64]:
        """``(N, 2)`` float ``(x, y)`` pixel positions of the micro-image centres."""
        return self._lattice()["xy"]

    @property
    def offset(self) -> NDArray[np.int64]:
        """``(N, 2)`` offset ``(row, col)`` coordinates (for the ``rows`` lattice convention)."""
        return axial_to_offset(self.axial)

    def __len__(self) -> int:
        return len(self.axial)

    @property
    def n_lenses(self) -> int:
        return len(self.axial)

    @cached_property
    def types(self) -> NDArray[np.int64]:
        """``(N,)`` lens type 0..2 of every lens."""
        a = self.axial
        return np.asarray(self.type_map, dtype=np.int64)[np.mod(a[:, 0] - a[:, 1], 3)]

    def index_of(self, axial: ArrayLike) -> NDArray[np.intp]:
        """Lens index of integer axial coordinates, ``-1`` where no such lens is on the image."""
        cache = self._lattice()
        a = np.asarray(axial, dtype=np.int64)
        table, lo = cache["table"], cache["lo"]
        r = a[..., 1] - lo[1]
        c = a[..., 0] - lo[0]
        ok = (r >= 0) & (r < table.shape[0]) & (c >= 0) & (c < table.shape[1])
        out = np.full(a.shape[:-1], -1, dtype=np.intp)
        out[ok] = table[r[ok], c[ok]]
        return out

    def neighbours(self, ring: int = 1) -> NDArray[np.intp]:
        """``(N, K)`` indices of ring ``ring`` around each lens (K = 6 for ring 1, 12 for ring 2),
        in the documented angular order; ``-1`` where that neighbour is off the image."""
        if ring not in RING_OFFSETS:
            raise ValueError(f"ring must be 1 or 2, got {ring}")
        key = f"ring{ring}"
        if key not in self._cache:
            self._cache[key] = self.index_of(self.axial[:, None, :] + RING_OFFSETS[ring][None])
        return self._cache[key]

    def stack_members(self, rings: int = 1) -> NDArray[np.intp]:
        """``(N, 1 + 6 [+ 12])`` lens indices of each lens's flower stack: itself, then ring 1,
        then ring 2 (``rings = 0, 1, 2``); ``-1`` where a member is off the image."""
        if rings not in (0, 1, 2):
            raise ValueError(f"rings must be 0, 1 or 2, got {rings}")
        cols = [np.arange(self.n_lenses, dtype=np.intp)[:, None]]
        cols += [self.neighbours(r) for r in range(1, rings + 1)]
        return np.concatenate(cols, axis=1)

    def stack_mirror(self, rings: int = 1) -> tuple[int, NDArray[np.intp]] | None:
        """An image-axis mirror that maps every flower stack onto a valid flower stack.

        Returns ``(axis, source)``: flipping each member crop along image ``axis`` (0 = rows,
        i.e. y -> -y; 1 = columns, x -> -x) and taking member ``source[j]`` as member ``j``
        gives the stack the same lattice would record of the mirrored scene, with every lens
        type in place (the mirror keeps ``(a0 - a1) mod 3`` of each member's offset, so focus
        cues stay consistent). It exists for an axis-aligned lattice ("rows": the y mirror,
        "columns": the x mirror) and is ``None`` for a rotated one, where no pixel-exact mirror
        exists. Used as an exact data augmentation in training.
        """
        offsets = stack_offsets(rings)
        dirs = offsets @ self.basis
        rel_type = (offsets[:, 0] - offsets[:, 1]) % 3
        for axis in (0, 1):
            flip = np.array([1.0, -1.0]) if axis == 0 else np.array([-1.0, 1.0])
            dist = np.linalg.norm((dirs * flip)[:, None, :] - dirs[None, :, :], axis=2)
            source = np.argmin(dist, axis=1)
            exact = np.all(dist[np.arange(len(dirs)), source] < 1e-6 * self.pitch_px)
            if exact and np.array_equal(rel_type[source], rel_type):
                return axis, source.astype(np.intp)
        return None

    # ----------------------------------------------------------------- masks
    def crop_inside(self, size: int) -> NDArray[np.bool_]:
        """Lenses whose ``size`` x ``size`` crop centred on the micro-image centre lies wholly
        inside the image (sub-pixel centres included, so bilinear sampling stays in bounds)."""
        half = (size - 1) / 2.0
        w, h = self.image_size
        x, y = self.centres[:, 0], self.centres[:, 1]
        return (x - half >= 0) & (x + half <= w - 1) & (y - half >= 0) & (y + half <= h - 1)

    def stack_inside(self, size: int = 23, rings: int = 1) -> NDArray[np.bool_]:
        """Lenses whose whole flower stack (every member's crop) lies inside the image."""
        members = self.stack_members(rings)
        ok = self.crop_inside(size)
        present = members >= 0
        member_ok = np.where(present, ok[np.where(present, members, 0)], False)
        return np.all(member_ok, axis=1)
