"""Dense solver, evidence fusion and the dense uncertainty map (small synthetic images)."""

from __future__ import annotations

import numpy as np
import pytest

from plenodepth.dense.fusion import Evidence, calibrated_sigma, evidence, fuse
from plenodepth.dense.solver import SolverConfig, densify, weighted_line_fit
from plenodepth.dense.uncertainty import calibrate_score, mask_uncertain
from plenodepth.sparse_depth import SparseDepth

PITCH = 12.0  # at the solver's working pitch: the tests run at full resolution


def hex_points(h: int, w: int, pitch: float = PITCH) -> np.ndarray:
    """Lens-like hexagonal lattice of points inside an h x w image."""
    rows = np.arange(pitch / 2, h - 1, pitch * np.sqrt(3) / 2)
    pts = [(x + (i % 2) * pitch / 2, y) for i, y in enumerate(rows)
           for x in np.arange(pitch / 2, w - 1 - pitch / 2, pitch)]  # fmt: skip
    return np.asarray(pts, np.float64)


def textured(h: int, w: int, seed: int = 0) -> np.ndarray:
    """Photo-like texture: noise blurred over a couple of pixels, full contrast."""
    import cv2

    rng = np.random.default_rng(seed)
    noise = cv2.GaussianBlur(rng.uniform(0, 1, (h, w, 3)).astype(np.float32), (0, 0), 1.5)
    lo, hi = noise.min(), noise.max()
    return (60 + 140 * (noise - lo) / (hi - lo)).astype(np.uint8)


def two_planes(xy: np.ndarray, w: int) -> np.ndarray:
    """Left half a slanted plane near 0.5 m, right half a plane near 1.5 m (inverse depth
    linear in pixels on each)."""
    inv = np.where(xy[:, 0] < w / 2, 2.0 + 0.002 * xy[:, 1], 0.667 + 0.001 * xy[:, 0])
    return 1.0 / inv


def truth_two_planes(h: int, w: int) -> np.ndarray:
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    return two_planes(np.c_[xx.ravel(), yy.ravel()], w).reshape(h, w)


def test_step_edge_between_two_planes_stays_sharp() -> None:
    h, w = 72, 96
    img = textured(h, w)
    img[:, w // 2 :] = img[:, w // 2 :] // 2 + 100  # a colour edge where the depth jumps
    xy = hex_points(h, w)
    z = two_planes(xy, w)
    sol = densify(img, xy, z, np.full(len(z), 0.03), PITCH)
    gt = truth_two_planes(h, w)
    err = np.abs(sol.depth - gt) / gt
    # Beyond 3/4 of a lens pitch from the jump both planes are within 3 %.
    away = np.abs(np.arange(w) - (w / 2 - 0.5)) > 0.75 * PITCH
    assert np.nanmax(err[:, away]) < 0.03
    # Each row crosses the jump within a few pixels, never a lens pitch: no halo. (The solver
    # discounts the near side's lenses next to a jump, which look fattened in real captures;
    # on exact points that moves the edge by up to 2/3 of a pitch.)
    blurred = np.count_nonzero(err > 0.05, axis=1)
    assert np.median(blurred) <= 4 and blurred.max() <= 8


def test_jump_without_a_colour_edge_is_kept_from_the_evidence() -> None:
    h, w = 72, 96
    img = textured(h, w)  # one texture across the jump: only the points know about it
    xy = hex_points(h, w)
    z = two_planes(xy, w)
    sol = densify(img, xy, z, np.full(len(z), 0.03), PITCH)
    gt = truth_two_planes(h, w)
    err = np.abs(sol.depth - gt) / gt
    # Beyond 3/4 of a lens pitch from the jump both planes are within 3 %.
    away = np.abs(np.arange(w) - (w / 2 - 0.5)) > 0.75 * PITCH
    assert np.nanmax(err[:, away]) < 0.03
    # The in-between band is narrower than a lens pitch in every row.
    blurred = np.count_nonzero(err > 0.05, axis=1)
    assert np.median(blurred) <= 4 and blurred.max() < PITCH


def test_texture_edges_are_not_copied_into_a_flat_surface() -> None:
    h, w = 64, 80
    img = np.full((h, w, 3), 90, np.uint8)
    img[:, ::10] = 240  # strong stripes on one fronto-parallel plane
    img[20:40, 30:50] = (20, 200, 30)
    xy = hex_points(h, w)
    rng = np.random.default_rng(1)
    z = 0.8 * (1 + 0.01 * rng.standard_normal(len(xy)))  # 1 % noise on the points
    sol = densify(img, xy, z, np.full(len(z), 0.01), PITCH)
    rel = sol.depth / 0.8 - 1
    assert np.nanmax(np.abs(rel)) < 0.03  # three times the points' noise
    # No step at the stripes: across a stripe the depth changes by well under the noise.
    steps = np.mean(np.abs(np.diff(sol.depth, axis=1)), axis=0) / 0.8
    stripe = np.zeros(w - 1, bool)
    stripe[9::10] = stripe[10::10] = True  # the differences that straddle a stripe edge
    assert steps[stripe].mean() < 0.005  # half the noise of the points


def test_uncertainty_weighting_ignores_a_cluster_of_bad_points() -> None:
    h, w = 72, 96
    img = textured(h, w, seed=2)
    xy = hex_points(h, w)
    z = np.full(len(xy), 1.0)
    sigma = np.full(len(xy), 0.03)
    bad = np.hypot(xy[:, 0] - 48, xy[:, 1] - 36) < 20  # a cluster of confident-looking lenses
    assert bad.sum() >= 8
    z[bad] = 0.6  # 40 % too near
    sigma[bad] = 0.4  # ... but their calibrated error says so
    sol = densify(img, xy, z, sigma, PITCH)
    yy, xx = np.mgrid[0:h, 0:w]
    disc = np.hypot(xx - 48, yy - 36) < 20
    assert np.mean(np.abs(sol.depth[disc] - 1.0)) < 0.03
    assert np.mean(np.abs(sol.depth - 1.0) > 0.05) < 0.05  # only right at the bad lenses
    # Without the weights the cluster would pull the middle far off.
    flat = densify(img, xy, z, np.full(len(xy), 0.03), PITCH)
    assert abs(flat.depth[36, 48] - 1.0) > 0.2


def test_isolated_outlier_does_not_spread() -> None:
    h, w = 60, 72
    xy = hex_points(h, w)
    z = np.full(len(xy), 1.0)
    i = int(np.argmin(np.hypot(xy[:, 0] - 36, xy[:, 1] - 30)))
    z[i] = 0.5
    sol = densify(textured(h, w, 3), xy, z, np.full(len(xy), 0.05), PITCH)
    assert abs(sol.depth[30, 36] - 1.0) < 0.05


def test_prior_is_aligned_and_only_the_residual_is_filled() -> None:
    h, w = 64, 64
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    inv_true = 1.0 + 0.01 * xx  # a slanted plane
    prior = (3.0 * inv_true - 0.5).astype(np.float32)  # relative: unknown scale and shift
    xy = hex_points(h, w)[::3]  # sparse points
    z = 1.0 / (1.0 + 0.01 * xy[:, 0])
    sol = densify(textured(h, w, 4), xy, z, np.full(len(z), 0.02), PITCH, prior=prior)
    np.testing.assert_allclose(sol.depth, 1.0 / inv_true, rtol=2e-3)
    assert sol.info["prior_alignment"]["slope"] == pytest.approx(1 / 3, rel=1e-3)


def test_weighted_line_fit_is_robust() -> None:
    rng = np.random.default_rng(0)
    x = rng.uniform(0, 1, 200)
    y = 2.0 * x + 0.5
    y[:30] += 5.0
    m, b = weighted_line_fit(x, y, np.ones_like(x))
    assert m == pytest.approx(2.0, abs=0.05) and b == pytest.approx(0.5, abs=0.05)


def test_uncertainty_map_grows_away_from_the_evidence() -> None:
    h, w = 64, 128
    xy = hex_points(h, w)
    xy = xy[xy[:, 0] < 40]  # points only on the left
    sol = densify(textured(h, w, 5), xy, np.full(len(xy), 1.0), np.full(len(xy), 0.03), PITCH)
    assert sol.uncertainty.shape == (h, w) and sol.uncertainty.dtype == np.float32
    assert np.nanmean(sol.uncertainty[:, :30]) < np.nanmean(sol.uncertainty[:, 100:])
    masked = mask_uncertain(sol.depth, sol.uncertainty, 0.1)
    assert np.isfinite(masked[:, :30]).all() and np.isnan(masked).any()
    assert mask_uncertain(sol.depth, sol.uncertainty, None) is sol.depth
    assert np.all(np.diff(calibrate_score(np.array([0.01, 0.1, 0.5, 5.0]))) >= 0)


def test_solver_input_errors() -> None:
    img = textured(16, 16)
    with pytest.raises(ValueError, match="at least 3"):
        densify(img, np.zeros((2, 2)), np.ones(2), np.ones(2), PITCH)
    with pytest.raises(ValueError, match="uint8"):
        densify(img.astype(np.float32), np.zeros((3, 2)), np.ones(3), np.ones(3), PITCH)
    with pytest.raises(ValueError, match="positive"):
        SolverConfig(smoothness=0.0)


def _evidence(lens: list[int], z: list[float], sigma: list[float], code: int) -> Evidence:
    n = len(lens)
    return Evidence(xy=np.zeros((n, 2)), z_m=np.asarray(z, float), sigma=np.asarray(sigma, float),
                    lens_index=np.asarray(lens), source=np.full(n, code, np.uint8))  # fmt: skip


def test_fusion_by_calibrated_uncertainties() -> None:
    net = _evidence([0, 1, 2], [1.0, 1.0, 1.0], [0.05, 0.05, 0.05], 1)
    geo = _evidence([0, 1, 5], [1.02, 1.5, 2.0], [0.05, 0.05, 0.1], 2)
    out = fuse(net, geo)
    # Lens 0 agrees: inverse-variance mean in inverse depth, smaller sigma.
    assert out.source[0] == 3 and out.sigma[0] == pytest.approx(0.05 / np.sqrt(2))
    assert 1.0 < out.z_m[0] < 1.02
    # Lens 1 disagrees by a third in inverse depth: the network value, its sigma raised.
    assert out.z_m[1] == 1.0 and out.sigma[1] == pytest.approx(1 / 3, rel=1e-6)
    # Lens 2 only the network measured, lens 5 only the geometric method.
    assert out.sigma[2] == 0.05 and 5 in out.lens_index and len(out) == 4


def test_calibrated_sigma_from_each_method() -> None:
    n = 3
    base = {"xy": np.zeros((n, 2)), "z_m": np.ones(n, np.float32),
            "texture": np.ones(n, np.float32), "kept": np.array([True, True, False]),
            "lens_index": np.arange(n)}  # fmt: skip
    net = SparseDepth(**base, uncertainty=np.array([0.01, 0.1, 0.9], np.float32))
    s = calibrated_sigma(net)
    assert np.all(np.diff(s) > 0) and s[0] > 0.01  # heavy tails: mean above the scale
    assert len(evidence(net)) == 3  # a predicted uncertainty: every lens, weighted
    geo = SparseDepth(**base, score=np.array([0.6, 0.3, 0.1], np.float32), method="geometric")
    assert len(evidence(geo)) == 2 and np.all(np.diff(calibrated_sigma(geo)) > 0)


def test_lenses_without_a_depth_are_left_out_and_filled_from_their_neighbours() -> None:
    # The network skips lenses below the texture threshold: their depth and uncertainty are
    # NaN. Evidence must leave them out (not weight them as a guess), and the solver must fill
    # their area from the lenses around it: here a slanted plane, exact at the other lenses.
    h, w = 72, 96
    xy = hex_points(h, w)
    inv = 1.0 + 0.004 * xy[:, 0] + 0.002 * xy[:, 1]
    flat = np.hypot(xy[:, 0] - 48, xy[:, 1] - 36) < 18  # a textureless patch, 2-3 lenses wide
    assert flat.sum() >= 6
    z = np.where(flat, np.nan, 1.0 / inv).astype(np.float32)
    unc = np.where(flat, np.nan, 0.02).astype(np.float32)
    texture = np.where(flat, 0.0, 1.0).astype(np.float32)
    sparse = SparseDepth(xy=xy, z_m=z, texture=texture, kept=~flat, lens_index=np.arange(len(z)),
                         method="network", uncertainty=unc)  # fmt: skip
    ev = evidence(sparse)
    assert len(ev) == int((~flat).sum()) and not np.isin(ev.lens_index, np.flatnonzero(flat)).any()
    assert np.all(np.isfinite(ev.sigma)) and np.all(np.isfinite(ev.z_m))
    img = np.full((h, w, 3), 128, np.uint8)  # no image edge to stop the fill
    sol = densify(img, ev.xy, ev.z_m, ev.sigma, PITCH)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    truth = 1.0 / (1.0 + 0.004 * xx + 0.002 * yy)
    hole = np.hypot(xx - 48, yy - 36) < 12
    assert np.nanmax(np.abs(sol.depth[hole] / truth[hole] - 1)) < 0.03


def test_an_area_far_from_every_point_gets_the_nearest_evidence_and_a_high_uncertainty() -> None:
    # A textureless area many lenses wide whose lenses carry no depth (the network skips lenses
    # below the texture threshold): no point reaches it through the smoother or the few-pitch
    # fallback. It must still get the depth of the nearest evidence (here the only depth there
    # is), not the clip bound, and the uncertainty map must call it the least certain area.
    h, w = 48, 480  # 40 pitches wide
    img = np.full((h, w, 3), 128, np.uint8)
    img[:, :40] = textured(h, 40, seed=6)
    xy = hex_points(h, w)
    xy = xy[xy[:, 0] < 40]  # points only in the first ~3 pitches
    sol = densify(img, xy, np.full(len(xy), 1.0), np.full(len(xy), 0.03), PITCH)
    far = sol.depth[:, 300:]  # over 20 pitches from the nearest point
    np.testing.assert_allclose(far, 1.0, rtol=0.01)
    assert np.nanmin(sol.uncertainty[:, 300:]) >= np.nanmax(sol.uncertainty[:, :30])
    assert np.nanmin(sol.uncertainty[:, 300:]) == pytest.approx(calibrate_score(np.array([1e6]))[0])
