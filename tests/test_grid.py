"""Hexagonal microlens grid: counts, coordinates, rings, lens types, masks."""

from __future__ import annotations

import numpy as np
import pytest

from plenodepth.grid import (
    MicrolensGrid,
    axial_to_offset,
    hex_round,
    offset_to_axial,
)
from plenodepth.optics import Camera


@pytest.fixture(scope="module")
def r5_grid() -> MicrolensGrid:
    return MicrolensGrid.for_camera(Camera.preset("r5-like"))


def test_full_sensor_counts(r5_grid: MicrolensGrid) -> None:
    w, h = r5_grid.image_size
    mu = r5_grid.pitch_px
    # Lattice density: one lens per sqrt(3)/2 mu^2 of sensor area.
    expected = w * h / (np.sqrt(3) / 2 * mu**2)
    assert abs(r5_grid.n_lenses - expected) / expected < 0.01
    assert r5_grid.centres.shape == (r5_grid.n_lenses, 2)
    c = r5_grid.centres
    assert c.min() >= -0.5 and c[:, 0].max() <= w - 0.5 and c[:, 1].max() <= h - 0.5
    # A lens sits on the optical axis.
    assert np.min(np.linalg.norm(c - [(w - 1) / 2, (h - 1) / 2], axis=1)) < 1e-9
    inside = r5_grid.stack_inside(23, 1)
    assert 7800 < inside.sum() < 8700  # ~ the paper's 8,465 complete flower stacks


def test_ring_distances_and_angles(r5_grid: MicrolensGrid) -> None:
    mu = r5_grid.pitch_px
    for ring, dists in ((1, [1.0] * 6), (2, [2, np.sqrt(3)] * 6)):
        nb = r5_grid.neighbours(ring)
        i = r5_grid.n_lenses // 2
        d = r5_grid.centres[nb[i]] - r5_grid.centres[i]
        np.testing.assert_allclose(np.linalg.norm(d, axis=1) / mu, dists, atol=1e-9)
        ang = np.degrees(np.arctan2(d[:, 1], d[:, 0])) % 360
        step = 60 if ring == 1 else 30
        np.testing.assert_allclose(ang, np.arange(len(ang)) * step, atol=1e-6)


def test_columns_orientation_and_rotation() -> None:
    g = MicrolensGrid(
        image_size=(300, 200), pitch_px=20.0, reference_px=(150, 100),
        rotation_rad=np.radians(0.7), orientation="columns",
    )  # fmt: skip
    i = g.index_of(np.array([0, 0]))
    d = g.centres[g.neighbours(1)[i]] - g.centres[i]
    ang = np.degrees(np.arctan2(d[:, 1], d[:, 0])) % 360
    np.testing.assert_allclose(ang, 30 + 0.7 + 60 * np.arange(6), atol=1e-6)


def test_neighbour_symmetry(r5_grid: MicrolensGrid) -> None:
    for ring in (1, 2):
        nb = r5_grid.neighbours(ring)
        i, k = np.nonzero(nb >= 0)
        j = nb[i, k]
        # The opposite direction (k + K/2) of j points back at i.
        back = nb[j, (k + nb.shape[1] // 2) % nb.shape[1]]
        np.testing.assert_array_equal(back, i)


def test_missing_neighbours_at_border(r5_grid: MicrolensGrid) -> None:
    nb = r5_grid.neighbours(1)
    corner = np.argmin(r5_grid.centres.sum(axis=1))
    assert (nb[corner] == -1).any()
    assert not r5_grid.stack_inside(23, 1)[corner]


def test_lens_types_are_sqrt3_sublattices(r5_grid: MicrolensGrid) -> None:
    types = r5_grid.types
    assert np.all(np.bincount(types) > 0.32 * r5_grid.n_lenses)
    nb = r5_grid.neighbours(1)
    ok = nb >= 0
    # No ring-1 neighbour shares a lens's type ...
    assert not np.any((types[np.where(ok, nb, 0)] == types[:, None]) & ok)
    # ... and the nearest same-type lenses are sqrt(3) pitches away.
    nb2 = r5_grid.neighbours(2)
    i = r5_grid.n_lenses // 2
    same = nb2[i][types[nb2[i]] == types[i]]
    d = np.linalg.norm(r5_grid.centres[same] - r5_grid.centres[i], axis=1) / r5_grid.pitch_px
    np.testing.assert_allclose(d, np.sqrt(3), atol=1e-9)
    assert len(same) == 6


def test_type_map_permutes_types(r5_grid: MicrolensGrid) -> None:
    g = r5_grid.replace(type_map=(2, 0, 1))
    np.testing.assert_array_equal(g.types, np.array([2, 0, 1])[r5_grid.types])


def test_coordinate_conversions_round_trip() -> None:
    rng = np.random.default_rng(0)
    a = rng.integers(-50, 50, size=(1000, 2))
    np.testing.assert_array_equal(offset_to_axial(axial_to_offset(a)), a)
    off = axial_to_offset(np.array([[0, 1], [0, 2], [0, -1]]))
    np.testing.assert_array_equal(off, [[1, 0], [2, 1], [-1, -1]])


def test_offset_rows_are_straight(r5_grid: MicrolensGrid) -> None:
    off = r5_grid.offset
    row0 = r5_grid.centres[off[:, 0] == 0]
    assert np.ptp(row0[:, 1]) < 1e-9
    odd = r5_grid.centres[off[:, 0] == 1]
    # Odd rows are shifted by half a pitch: col c of row 1 sits mu/2 right of col c of row 0.
    c0 = dict(zip(off[off[:, 0] == 0, 1], row0[:, 0], strict=True))
    c1 = dict(zip(off[off[:, 0] == 1, 1], odd[:, 0], strict=True))
    common = sorted(set(c0) & set(c1))
    np.testing.assert_allclose([c1[c] - c0[c] for c in common], r5_grid.pitch_px / 2, atol=1e-9)


def test_nearest_lens_and_hex_round(r5_grid: MicrolensGrid) -> None:
    rng = np.random.default_rng(1)
    xy = rng.uniform(100, 1900, size=(5000, 2))
    idx = r5_grid.nearest_lens(xy)
    d_assigned = np.linalg.norm(r5_grid.centres[idx] - xy, axis=1)
    # Brute force over all lenses as the reference.
    from scipy.spatial import cKDTree

    d_true, _ = cKDTree(r5_grid.centres).query(xy)
    np.testing.assert_allclose(d_assigned, d_true, atol=1e-9)
    np.testing.assert_array_equal(hex_round(np.array([[0.2, 0.2], [0.7, -0.2]])), [[0, 0], [1, 0]])


def test_distortion_round_trip() -> None:
    g = MicrolensGrid(image_size=(400, 300), pitch_px=20.0, reference_px=(200, 150),
                      distortion=(2e-7, 1e-13))  # fmt: skip
    g0 = g.replace(distortion=(0.0, 0.0))
    assert not np.allclose(g.axial_to_xy([[5, 5]]), g0.axial_to_xy([[5, 5]]))
    a = np.array([[3.0, -2.0], [7.5, 1.25]])
    np.testing.assert_allclose(g.xy_to_axial(g.axial_to_xy(a)), a, atol=1e-8)


def test_crop_masks(r5_grid: MicrolensGrid) -> None:
    ok = r5_grid.crop_inside(23)
    c = r5_grid.centres
    w, h = r5_grid.image_size
    assert np.all(c[ok] >= 11) and np.all(c[ok, 0] <= w - 12) and np.all(c[ok, 1] <= h - 12)
    assert r5_grid.stack_inside(23, 2).sum() < r5_grid.stack_inside(23, 1).sum() < ok.sum()
    members = r5_grid.stack_members(2)
    assert members.shape == (r5_grid.n_lenses, 19)
    assert np.all(ok[members[r5_grid.stack_inside(23, 2)]])


def test_round_trip_dict_and_validation() -> None:
    g = MicrolensGrid(image_size=(640, 480), pitch_px=23.31, reference_px=(320.1, 240.2),
                      rotation_rad=1.5e-5, type_map=(1, 2, 0), lens_border_px=1.0)  # fmt: skip
    assert MicrolensGrid.from_dict(g.to_dict()) == g
    from plenodepth.errors import CalibrationError

    with pytest.raises(CalibrationError):
        MicrolensGrid(image_size=(10, 10), pitch_px=1.0, reference_px=(0, 0))
    with pytest.raises(CalibrationError):
        MicrolensGrid(image_size=(10, 10), pitch_px=5.0, reference_px=(0, 0), type_map=(0, 0, 1))


def test_whole_r12_sensor() -> None:
    g = MicrolensGrid.for_camera(Camera.preset("r12-a"))
    # 176 x 152 micro-images on the published R12-A calibration.
    assert abs(g.n_lenses - 176 * 152) / (176 * 152) < 0.01
    assert g.stack_inside(23, 2).sum() > 0.9 * g.n_lenses


@pytest.mark.parametrize("orientation", ["rows", "columns"])
@pytest.mark.parametrize("rings", [1, 2])
def test_stack_mirror_matches_stacks_of_the_mirrored_image(orientation: str, rings: int) -> None:
    from plenodepth.stacks import flower_stacks

    w = h = 192
    grid = MicrolensGrid(image_size=(w, h), pitch_px=23.5, reference_px=((w - 1) / 2, (h - 1) / 2),
                         orientation=orientation)  # fmt: skip
    mirror = grid.stack_mirror(rings)
    assert mirror is not None
    axis, source = mirror
    image = np.random.default_rng(3).random((h, w, 3)).astype(np.float32)
    stacks, idx = flower_stacks(image, grid, rings, 23, "bilinear")
    flipped, fidx = flower_stacks(np.flip(image, axis=axis).copy(), grid, rings, 23, "bilinear")
    # The lens that sees the mirrored position, and its own type: the mirror keeps types.
    xy = grid.centres[idx].copy()
    xy[:, 1 - axis] = (h if axis == 0 else w) - 1 - xy[:, 1 - axis]
    mirrored_lens = grid.nearest_lens(xy)
    assert np.array_equal(grid.types[mirrored_lens], grid.types[idx])
    row = {int(j): k for k, j in enumerate(fidx)}
    assert all(int(j) in row for j in mirrored_lens)
    k = len(source)
    ours = stacks.reshape(len(idx), k, 3, 23, 23)[:, source]
    ours = np.flip(ours, axis=-2 if axis == 0 else -1)
    theirs = flipped.reshape(len(fidx), k, 3, 23, 23)[[row[int(j)] for j in mirrored_lens]]
    np.testing.assert_allclose(ours, theirs, atol=1e-5)
    # A rotated lattice has no pixel-exact mirror.
    assert grid.replace(rotation_rad=0.01).stack_mirror(rings) is None
