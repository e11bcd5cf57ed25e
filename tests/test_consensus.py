"""plenodepth.sparse.consensus: neighbour pooling of the lens depths, against analytic surfaces."""

from __future__ import annotations

import numpy as np
import pytest

from plenodepth.grid import MicrolensGrid
from plenodepth.sparse.consensus import ConsensusConfig, hex_disc_offsets, neighbour_consensus
from plenodepth.sparse_depth import SparseDepth


def _grid(orientation: str = "rows") -> MicrolensGrid:
    return MicrolensGrid(image_size=(480, 440), pitch_px=23.5, reference_px=(239.5, 219.5),
                         orientation=orientation)  # fmt: skip


def _sparse(grid: MicrolensGrid, z: np.ndarray, sigma: float | np.ndarray = 0.02) -> SparseDepth:
    n = grid.n_lenses
    return SparseDepth(
        xy=grid.centres.copy(), z_m=z.astype(np.float32), texture=np.ones(n, np.float32),
        kept=np.ones(n, bool), lens_index=np.arange(n),
        uncertainty=np.broadcast_to(np.float32(sigma), (n,)).astype(np.float32),
    )  # fmt: skip


def _interior(grid: MicrolensGrid, radius: int) -> np.ndarray:
    """Lenses whose whole hexagonal disc of ``radius`` is on the image."""
    sites = grid.axial[:, None, :] + hex_disc_offsets(radius)[None]
    return np.all(grid.index_of(sites) >= 0, axis=1)


def test_hex_disc_offsets_are_the_rings_around_a_lens() -> None:
    for radius, count in ((1, 6), (2, 18), (3, 36)):
        off = hex_disc_offsets(radius)
        assert len(off) == count == len({tuple(o) for o in off})
        assert not np.any(np.all(off == 0, axis=1))
    # The first ring is the grid's own ring 1 (any order).
    grid = _grid()
    assert {tuple(o) for o in hex_disc_offsets(1)} == {tuple(o) for o in
                                                       grid.axial[grid.neighbours(1)[100]]
                                                       - grid.axial[100]}  # fmt: skip


@pytest.mark.parametrize("orientation", ["rows", "columns"])
def test_a_slanted_plane_is_kept_exactly_and_its_noise_is_averaged_down(orientation: str) -> None:
    grid = _grid(orientation)
    x, y = grid.centres[:, 0], grid.centres[:, 1]
    # A slanted plane is affine in inverse depth over the image: 0.8 m to about 1.3 m.
    inv = 1.0 / 0.8 - 0.0012 * x + 0.0006 * y
    z_true = 1.0 / inv
    inner = _interior(grid, 2)
    exact = neighbour_consensus(_sparse(grid, z_true), grid)
    np.testing.assert_allclose(exact.z_m[inner], z_true[inner], rtol=2e-6)
    # 2 % independent noise per lens: pooling 19 agreeing lenses cuts the error about 4x (the
    # ideal mean of 19: 0.23x; the gate around the lens's own reading costs a little).
    rng = np.random.default_rng(0)
    noisy = z_true * np.exp(rng.normal(0.0, 0.02, len(z_true)))
    pooled = neighbour_consensus(_sparse(grid, noisy), grid)
    before = np.mean(np.abs(noisy[inner] - z_true[inner]) / z_true[inner])
    after = np.mean(np.abs(pooled.z_m[inner] - z_true[inner]) / z_true[inner])
    assert after < 0.4 * before
    assert pooled.info["consensus"] == {"radius": 2, "agreement": 3.0, "iterations": 2}
    # The filter and the uncertainty stay the lens's own.
    np.testing.assert_array_equal(pooled.kept, np.ones(grid.n_lenses, bool))
    np.testing.assert_array_equal(pooled.uncertainty, _sparse(grid, noisy).uncertainty)


def test_a_depth_step_stays_sharp_and_a_wrong_lens_is_not_spread() -> None:
    grid = _grid()
    x = grid.centres[:, 0]
    near = x < 240.0
    z = np.where(near, 0.6, 0.9)  # a 50 % jump between neighbouring lenses
    rng = np.random.default_rng(1)
    noisy = z * np.exp(rng.normal(0.0, 0.01, len(z)))
    pooled = neighbour_consensus(_sparse(grid, noisy), grid)
    err = np.abs(pooled.z_m - z) / z
    # Every lens keeps its own side, right up to the step (no mixing across it).
    assert err.max() < 0.03
    # One grossly wrong lens (far from all its neighbours) keeps its own value and counts for
    # its neighbours as a lens without a depth: it agrees with none of them.
    bad = int(np.flatnonzero(~near & _interior(grid, 2))[5])
    spoiled, missing = noisy.copy(), noisy.copy()
    spoiled[bad], missing[bad] = 2.0, np.nan
    out = neighbour_consensus(_sparse(grid, spoiled), grid)
    assert out.z_m[bad] == pytest.approx(2.0)
    without = neighbour_consensus(_sparse(grid, missing), grid)
    np.testing.assert_allclose(np.delete(out.z_m, bad), np.delete(without.z_m, bad), rtol=1e-6)


def test_missing_depths_and_methods_without_uncertainty() -> None:
    grid = _grid()
    z = np.full(grid.n_lenses, 1.0)
    z[::3] = np.nan  # untextured lenses: the network did not run
    pooled = neighbour_consensus(_sparse(grid, z), grid)
    assert np.isnan(pooled.z_m[::3]).all()
    np.testing.assert_allclose(pooled.z_m[1::3], 1.0, rtol=1e-6)
    # The geometric matcher predicts no uncertainty: nothing to weigh by, returned as it is.
    plain = _sparse(grid, z)
    geometric = SparseDepth(xy=plain.xy, z_m=plain.z_m, texture=plain.texture, kept=plain.kept,
                            lens_index=plain.lens_index)  # fmt: skip
    assert neighbour_consensus(geometric, grid) is geometric
    # A sparse depth of some lenses only (rows are not lens indices) pools by lens index.
    rows = np.arange(0, grid.n_lenses, 2)
    sub = SparseDepth(xy=plain.xy[rows], z_m=plain.z_m[rows], texture=plain.texture[rows],
                      kept=plain.kept[rows], lens_index=rows,
                      uncertainty=plain.uncertainty[rows])  # fmt: skip
    assert len(neighbour_consensus(sub, grid)) == len(rows)


def test_config_checks() -> None:
    with pytest.raises(ValueError, match="radius"):
        ConsensusConfig(radius=0)
    with pytest.raises(ValueError, match="agreement"):
        ConsensusConfig(agreement=0.0)
    with pytest.raises(ValueError, match="iterations"):
        ConsensusConfig(iterations=0)


def test_a_camera_independent_networks_readings_are_pooled_in_virtual_depth() -> None:
    from dataclasses import replace

    from plenodepth.optics import Camera

    cam = Camera.preset("r12-a")
    grid = _grid()
    near = grid.centres[:, 0] < 240.0
    # Two surfaces 19 % apart in virtual depth and 1.5 % apart in metres on this camera.
    v = np.where(near, 2.1, 2.5)
    z = cam.object_distance(v)
    assert abs(z[near][0] / z[~near][0] - 1.0) < 0.016
    q = cam.apparent_virtual_depth(z)
    rng = np.random.default_rng(2)
    q_noisy = q * np.exp(rng.normal(0.0, 0.02, len(q)))
    z_noisy = cam.object_distance_from_apparent(q_noisy)
    # The network's 2 % in q is a far smaller relative error in metres (its metric uncertainty).
    sigma_m = 0.02 * cam.depth_sensitivity_to_apparent(q_noisy)
    readings = replace(_sparse(grid, z_noisy, sigma_m), info={"target": "apparent"})
    pooled = neighbour_consensus(readings, grid, camera=cam)
    v_err = np.abs(cam.virtual_depth(pooled.z_m) - v) / v
    assert v_err.max() < 0.04  # each lens stays on its own surface
    inner = _interior(grid, 2)
    before = np.abs(cam.virtual_depth(z_noisy) - v) / v
    assert v_err[inner].mean() < 0.4 * before[inner].mean()
    # Pooled in metres with the metric uncertainty (0.16 % here, floored at MIN_SIGMA), the two
    # surfaces would mix at the step.
    metric = neighbour_consensus(replace(readings, info={}), grid)
    metric_err = np.abs(cam.virtual_depth(metric.z_m) - v) / v
    assert metric_err.max() > 0.06 and metric_err[inner].mean() > 2.0 * v_err[inner].mean()
    with pytest.raises(ValueError, match="needs the camera"):
        neighbour_consensus(readings, grid)


def test_predict_writes_pooled_or_own_readings(tmp_path) -> None:  # noqa: ANN001
    from plenodepth.cli import main
    from plenodepth.optics import Camera
    from plenodepth.simulate import Scene, render_capture

    cam = Camera.preset("r5-like").with_sensor(192, 176)
    render_capture(Scene.slanted_plane(0.7, tilt_x_deg=25.0), cam, samples=2, seed=5).write(
        tmp_path / "cap"
    )
    args = ["predict", str(tmp_path / "cap"), "--prior", "guided", "--device", "cpu"]
    assert main([*args, "--out", str(tmp_path / "pooled")]) == 0
    assert main([*args, "--out", str(tmp_path / "own"), "--no-consensus"]) == 0
    pooled = np.genfromtxt(tmp_path / "pooled" / "sparse.csv", delimiter=",", names=True)
    own = np.genfromtxt(tmp_path / "own" / "sparse.csv", delimiter=",", names=True)
    np.testing.assert_array_equal(pooled["kept"], own["kept"])
    differ = np.isfinite(own["z_m"]) & (np.abs(pooled["z_m"] - own["z_m"]) > 1e-6)
    assert differ.any()
    # The dense map reads the lens readings either way.
    np.testing.assert_array_equal(np.load(tmp_path / "pooled" / "depth.npy"),
                                  np.load(tmp_path / "own" / "depth.npy"))  # fmt: skip
