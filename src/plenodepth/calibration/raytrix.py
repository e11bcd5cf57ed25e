"""Import a Raytrix calibration file (``<RayCalibData version="1.0">``) as a :class:`MicrolensGrid`.

Fields and how they are read
----------------------------
Raytrix stores the lattice in its own axes: x to the right, **y up**, origin at the image centre.

- ``offset{x,y}`` (px): the lens nearest the image centre, relative to the centre, so on the sensor
  it sits at ``((W-1)/2 + x, (H-1)/2 - y)``. Public readers agree on the y flip (PlenopticToolbox2.0
  ``imgIO.MLACalibration`` stores ``(-y, x)`` as ``(row, col)``; the TUM/Karlsruhe
  ``MicroLensGrid::readInGrid`` uses ``-offset.y + (H/2 - 0.5)``; TLCT ``raytrix::Layout`` uses
  ``H/2 - y``). We take it as where that lens is *seen*, so with distortion the grid's
  ``reference_px`` is its undistorted position.
- ``diameter`` (px): the micro-image pitch.
- ``rotation`` (rad): counter-clockwise in the y-up axes (PlenopticToolbox2.0 ``lens_grid``:
  "rotation angle of the grid, counter-clockwise"; ``MicroLensGrid::createGrid`` maps a lattice
  vector ``(X, Y)`` to ``(X cos - Y sin, -(X sin + Y cos))`` in image axes). In image axes with y
  down the same rotation is clockwise, i.e. ``-rotation`` in :class:`MicrolensGrid`'s convention.
- ``lens_base_x``, ``lens_base_y`` (lens units, y up): two lattice base vectors, e.g. ``(1, 0)`` and
  ``(0.5, -0.866)``. Files of one camera may store both negated, ``(-1, 0)`` and ``(-0.5, 0.866)``:
  the same lattice. The grid's ``orientation`` and ``rotation_rad`` come from the lattice angle
  modulo 60 degrees, so both forms give the same grid.
- ``lens_type id=i {offset{x,y}}`` (lens units): where a lens of type ``i`` sits relative to the
  centre lens, read here as coordinates **on the base vectors**: ``x * lens_base_x + y *
  lens_base_y``. That is the reading under which the negated-base files (whose type offsets are
  negated too) describe the same lens types, which they must. Public readers differ here:
  PlenopticToolbox2.0 feeds ``int(offset)`` straight into its own axial type formula, TLCT takes
  ``round(x + y)`` as a column shift along image x; for the common files with ``lens_base_x =
  (1, 0)`` and offsets ``(0, 0), (1, 0), (-1, 0)`` TLCT's reading and ours agree (type 1 to the
  right of the centre lens). The three offsets must fall on the three sub-lattices (spaced
  sqrt(3) pitches); they set :attr:`MicrolensGrid.type_map`.
- ``lens_type/depth_range{min,max}`` (virtual depth), ``tcp`` (virtual depth of the total covering
  plane), ``lens_border`` (px), ``sub_grid_base`` (lens units): kept in
  :class:`RaytrixCalibration`.
- ``distortion type="radial"``: ``function`` ``constant`` (none) or ``Brown`` with ``parameter
  count=N`` text ``"k1;k2"`` and ``offset{x,y}``. None of the public readers we checked applies
  this block, and we found no public statement of its units. We assume the Brown model of the grid
  itself: radius in **pixels** about the image centre plus ``offset`` (px, y up, flipped like the
  lens offset), ``x_d = c + (x - c)(1 + k1 r^2 + k2 r^4)`` mapping ideal lattice positions to
  observed ones, so ``k1`` [px^-2] and ``k2`` [px^-4] carry over unchanged. Only two coefficients
  are supported; a file with more non-zero ones is rejected rather than silently truncated.

Files come from users, so they are parsed with ``defusedxml`` with DTDs forbidden (a calibration
file never needs one): entity bombs and external entities are refused.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from xml.etree.ElementTree import Element, ParseError

import defusedxml
import defusedxml.ElementTree as safe_et
import numpy as np
from numpy.typing import NDArray

from ..errors import CalibrationError
from ..grid import MicrolensGrid, Orientation

__all__ = ["RaytrixCalibration", "read_raytrix_calibration", "read_raytrix_xml"]

#: Largest file we parse (real files are ~3 kB); guards against memory exhaustion.
_MAX_BYTES = 1 << 20
#: How far (lens units) a base vector may be from unit length / a lens-type offset from a lens.
_TOL = 2e-3


@dataclass(frozen=True)
class RaytrixCalibration:
    """A Raytrix calibration: the grid plus the vendor fields the grid does not hold.

    ``depth_ranges[i] = (v_min, v_max)`` is the virtual-depth range of lens type ``i``; ``tcp`` the
    virtual depth of the total covering plane; ``lens_border`` (px) the rim to ignore;
    ``sub_grid_base`` (lens units, Raytrix y-up axes) as stored.
    """

    grid: MicrolensGrid
    tcp: float
    lens_border: float
    depth_ranges: tuple[tuple[float, float], ...]
    sub_grid_base: tuple[float, float]


class _Reader:
    """Typed access to the XML tree; every error names the file and the tag."""

    def __init__(self, path: Path, root: Element) -> None:
        self.path = path
        self.root = root

    def fail(self, message: str) -> CalibrationError:
        return CalibrationError(f"{self.path}: {message}")

    def element(self, parent: Element, tag: str, where: str = "") -> Element:
        name = f"{where}/{tag}" if where else tag
        found = parent.findall(tag)
        if not found:
            raise self.fail(f"missing <{name}> (not a complete Raytrix calibration file)")
        if len(found) > 1:
            raise self.fail(f"<{name}> appears {len(found)} times")
        return found[0]

    def number(self, parent: Element, tag: str, where: str = "") -> float:
        el = self.element(parent, tag, where)
        text = (el.text or "").strip()
        try:
            value = float(text)
        except ValueError:
            value = math.nan
        if not math.isfinite(value):
            name = f"{where}/{tag}" if where else tag
            raise self.fail(f"<{name}> must be a finite number, got {text!r}")
        return value

    def pair(
        self, parent: Element, tag: str, keys: tuple[str, str] = ("x", "y"), where: str = ""
    ) -> tuple[float, float]:
        el = self.element(parent, tag, where)
        name = f"{where}/{tag}" if where else tag
        return (self.number(el, keys[0], name), self.number(el, keys[1], name))


def _parse(path: Path) -> Element:
    if not path.is_file():
        raise CalibrationError(f"{path}: Raytrix calibration file not found")
    size = path.stat().st_size
    if size > _MAX_BYTES:
        raise CalibrationError(f"{path}: {size} bytes is far too large for a Raytrix calibration")
    data = path.read_bytes()
    try:
        root = safe_et.fromstring(data, forbid_dtd=True)
    except defusedxml.DefusedXmlException as exc:
        raise CalibrationError(
            f"{path}: refusing to parse: the XML declares a DTD or entities ({type(exc).__name__}),"
            " which a Raytrix calibration never needs (possible entity-expansion or external-"
            "entity attack)"
        ) from None
    except (ParseError, ValueError) as exc:
        raise CalibrationError(f"{path}: not well-formed XML ({exc})") from None
    if root.tag != "RayCalibData":
        raise CalibrationError(
            f"{path}: root element is <{root.tag}>, expected <RayCalibData> (a Raytrix "
            "calibration file)"
        )
    version = root.get("version", "1.0")
    if not version.startswith("1."):
        raise CalibrationError(
            f'{path}: <RayCalibData version="{version}"> is not supported (reads version 1.x)'
        )
    return root


def _to_image(v: tuple[float, float], pitch: float, rotation: float) -> NDArray[np.float64]:
    """A y-up lattice vector in lens units -> image pixels (y down), rotation applied."""
    c, s = math.cos(rotation), math.sin(rotation)
    x, y = v
    # Rotate counter-clockwise in y-up axes, then flip y (see module docstring).
    return pitch * np.array([c * x - s * y, -(s * x + c * y)])


def _grid_angles(
    base_x: tuple[float, float], base_y: tuple[float, float], pitch: float, rotation: float
) -> tuple[Orientation, float]:
    """Orientation and grid rotation of the lattice spanned by the file's base vectors."""
    bx, by = np.asarray(base_x), np.asarray(base_y)
    # All ring-1 vectors (in the file's lens units); two of bx +- by are not unit length.
    cands = [v for v in (bx, by, bx + by, bx - by) if abs(np.linalg.norm(v) - 1.0) < 10 * _TOL]
    cands += [-v for v in cands]
    img = [_to_image((float(v[0]), float(v[1])), pitch, rotation) for v in cands]
    angles = np.array([math.atan2(v[1], v[0]) for v in img])
    # Ring-1 directions repeat every 60 degrees: within 15 degrees of x the lattice has rows,
    # otherwise columns (e0 at 30 degrees). Measure the rotation on the ring-1 vector nearest the
    # grid's e0 itself, so that negated base vectors (exact negations) give bit-identical grids.
    third = math.pi / 3.0
    psi = (float(angles[0]) + math.pi / 12.0) % third - math.pi / 12.0
    orientation: Orientation = "rows" if psi < math.pi / 12.0 else "columns"
    base = 0.0 if orientation == "rows" else math.pi / 6.0
    nearest = int(np.argmin(np.abs(angles - base)))
    return orientation, float(angles[nearest]) - base


def read_raytrix_calibration(
    path: str | os.PathLike[str], image_size: tuple[int, int]
) -> RaytrixCalibration:
    """Read a Raytrix ``<RayCalibData version="1.0">`` file for an image of ``(W, H)`` pixels.

    Raises :class:`CalibrationError` naming the file (and the tag) when the file is missing, not
    XML, hostile (DTD / entities), not a RayCalibData file, or has a missing or malformed field.
    """
    path = Path(path)
    try:
        w, h = (int(v) for v in image_size)
    except (TypeError, ValueError):
        raise CalibrationError(
            f"image size must be two integers (W, H), got {image_size!r}"
        ) from None
    if w <= 0 or h <= 0:
        raise CalibrationError(f"image size must be positive, got {w} x {h}")
    root = _parse(path)
    rd = _Reader(path, root)

    offset = rd.pair(root, "offset")
    pitch = rd.number(root, "diameter")
    rotation = rd.number(root, "rotation")
    lens_border = rd.number(root, "lens_border")
    tcp = rd.number(root, "tcp")
    base_x = rd.pair(root, "lens_base_x")
    base_y = rd.pair(root, "lens_base_y")
    sub_grid = rd.pair(root, "sub_grid_base")
    if pitch < 2.0:
        raise rd.fail(f"<diameter> must be at least 2 px, got {pitch}")

    # The base vectors must be unit vectors 60 or 120 degrees apart (a hexagonal lattice).
    bxv, byv = np.asarray(base_x), np.asarray(base_y)
    if (
        abs(np.linalg.norm(bxv) - 1.0) > _TOL
        or abs(np.linalg.norm(byv) - 1.0) > _TOL
        or abs(abs(float(bxv @ byv)) - 0.5) > _TOL
    ):
        raise rd.fail(
            f"<lens_base_x> {base_x} and <lens_base_y> {base_y} are not unit vectors 60 degrees "
            "apart (not a hexagonal lattice)"
        )
    bx_img = _to_image(base_x, pitch, rotation)
    by_img = _to_image(base_y, pitch, rotation)
    orientation, grid_rotation = _grid_angles(base_x, base_y, pitch, rotation)

    distortion, dist_offset = _read_distortion(rd, root)
    centre = np.array([(w - 1) / 2.0, (h - 1) / 2.0])
    dist_centre = (float(centre[0] + dist_offset[0]), float(centre[1] - dist_offset[1]))
    seen = centre + np.array([offset[0], -offset[1]])
    grid = MicrolensGrid(
        image_size=(w, h),
        pitch_px=pitch,
        reference_px=(float(seen[0]), float(seen[1])),
        rotation_rad=grid_rotation,
        orientation=orientation,
        distortion=distortion,
        distortion_centre_px=dist_centre if any(distortion) else None,
        lens_border_px=lens_border,
    )
    if grid.has_distortion:
        # With the reference at the seen position, xy_to_axial(seen) is the (small) step from
        # there to the undistorted position, in lattice units.
        step = grid.xy_to_axial(seen[None, :]) @ grid.basis
        ref = seen + step[0]
        grid = grid.replace(reference_px=(float(ref[0]), float(ref[1])))

    inv_basis = np.linalg.inv(grid.basis)
    # Both file base vectors must be lattice vectors of the grid we built (a self-check).
    for name, v in (("lens_base_x", bx_img), ("lens_base_y", by_img)):
        frac = v @ inv_basis
        if np.abs(frac - np.round(frac)).max() > _TOL:
            raise rd.fail(f"<{name}> is not a vector of the hexagonal lattice")

    type_map, depth_ranges = _read_lens_types(rd, root, bx_img, by_img, inv_basis)
    grid = grid.replace(type_map=type_map)
    if grid.n_lenses == 0:
        raise rd.fail(f"no micro-image centre falls on a {w} x {h} image; check --image-size")
    return RaytrixCalibration(
        grid=grid,
        tcp=tcp,
        lens_border=lens_border,
        depth_ranges=depth_ranges,
        sub_grid_base=sub_grid,
    )


def read_raytrix_xml(path: str | os.PathLike[str], image_size: tuple[int, int]) -> MicrolensGrid:
    """The :class:`MicrolensGrid` of a Raytrix calibration file (see
    :func:`read_raytrix_calibration` for the vendor fields it drops)."""
    return read_raytrix_calibration(path, image_size).grid


def _read_distortion(rd: _Reader, root: Element) -> tuple[tuple[float, float], tuple[float, float]]:
    """``((k1, k2), (offset_x, offset_y))``; no distortion block means none."""
    found = root.findall("distortion")
    if not found:
        return (0.0, 0.0), (0.0, 0.0)
    if len(found) > 1:
        raise rd.fail("<distortion> appears more than once")
    el = found[0]
    kind = el.get("type", "radial")
    if kind != "radial":
        raise rd.fail(f'<distortion type="{kind}"> is not supported (only "radial")')
    function_el = rd.element(el, "function", "distortion")
    function = (function_el.text or "").strip().lower()
    off = rd.pair(el, "offset", where="distortion") if el.find("offset") is not None else (0.0, 0.0)
    if function in ("constant", "none", ""):
        return (0.0, 0.0), off
    if function != "brown":
        raise rd.fail(
            f"<distortion/function> {function_el.text!r} is not supported (constant or Brown)"
        )
    param = rd.element(el, "parameter", "distortion")
    text = (param.text or "").strip()
    try:
        values = [float(t) for t in text.replace(",", ";").split(";") if t.strip()]
    except ValueError:
        raise rd.fail(
            f"<distortion/parameter> must be numbers separated by ';', got {text!r}"
        ) from None
    if not all(math.isfinite(v) for v in values):
        raise rd.fail(f"<distortion/parameter> must be finite numbers, got {text!r}")
    count = param.get("count")
    if count is not None:
        try:
            n = int(count)
        except ValueError:
            raise rd.fail(f'<distortion/parameter count="{count}"> is not an integer') from None
        if n != len(values):
            raise rd.fail(f'<distortion/parameter count="{n}"> but {len(values)} values given')
    if any(v != 0.0 for v in values[2:]):
        raise rd.fail(
            "<distortion/parameter>: only k1 and k2 are supported, got "
            f"{len(values)} non-zero coefficients"
        )
    k = (values + [0.0, 0.0])[:2]
    return (k[0], k[1]), off


def _read_lens_types(
    rd: _Reader,
    root: Element,
    bx_img: NDArray[np.float64],
    by_img: NDArray[np.float64],
    inv_basis: NDArray[np.float64],
) -> tuple[tuple[int, int, int], tuple[tuple[float, float], ...]]:
    """``type_map`` and per-type depth ranges from the ``<lens_type id=i>`` blocks."""
    blocks: dict[int, Any] = {}
    for el in root.findall("lens_type"):
        raw = el.get("id")
        try:
            ident = int(raw) if raw is not None else -1
        except ValueError:
            ident = -1
        if ident < 0 or ident in blocks:
            raise rd.fail(f"<lens_type id={raw!r}> must have a unique integer id 0, 1, 2")
        blocks[ident] = el
    if sorted(blocks) not in ([0], [0, 1, 2]):
        raise rd.fail(
            f"expected <lens_type> ids 0, 1, 2 (or a single id 0), found {sorted(blocks) or 'none'}"
        )
    depth_ranges: list[tuple[float, float]] = []
    residues: dict[int, int] = {}
    for ident in sorted(blocks):
        el = blocks[ident]
        where = f'lens_type id="{ident}"'
        ox, oy = rd.pair(el, "offset", where=where)
        lo, hi = rd.pair(el, "depth_range", keys=("min", "max"), where=where)
        if not lo <= hi:
            raise rd.fail(f"<{where}/depth_range> has min {lo} > max {hi}")
        depth_ranges.append((lo, hi))
        frac = (ox * bx_img + oy * by_img) @ inv_basis
        axial = np.round(frac)
        if np.abs(frac - axial).max() > _TOL:
            raise rd.fail(f"<{where}/offset> ({ox}, {oy}) is not the position of a lens")
        residues[ident] = int(np.mod(axial[0] - axial[1], 3))
    if len(blocks) == 1:
        return (0, 1, 2), tuple(depth_ranges)
    if sorted(residues.values()) != [0, 1, 2]:
        raise rd.fail(
            "the three <lens_type> offsets do not lie on three different sub-lattices "
            f"(sub-lattice of each type: {residues})"
        )
    type_map = [0, 0, 0]
    for ident, residue in residues.items():
        type_map[residue] = ident
    return (type_map[0], type_map[1], type_map[2]), tuple(depth_ranges)
