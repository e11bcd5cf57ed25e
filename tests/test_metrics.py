"""Depth metrics against values worked out by hand (arithmetic written next to each number)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from plenodepth.metrics import (
    LOWER_IS_BETTER,
    METRIC_KEYS,
    aggregate_metrics,
    depth_metrics,
    format_table,
)

# The worked example: gt = [1, 2, 4] m, pred = [1.1, 2, 3] m.
#   in cm: g = [100, 200, 400], p = [110, 200, 300], p - g = [10, 0, -100]
#   (p-g)^2 = [100, 0, 10000]            -> mse  = 10100 / 3 = 3366.667 cm^2
#   rmse = sqrt(3366.667)                = 58.022984 cm
#   |p-g| = [10, 0, 100]                 -> mae  = 110 / 3 = 36.667 cm
#   |p-g|/g = [0.1, 0, 0.25]             -> mare = 0.35 / 3 = 0.116667
#   (p-g)^2/g = [1, 0, 25] cm            -> msre = 26 / 3 = 8.666667 cm
#   max(p/g, g/p) = [1.1, 1, 1.3333]     -> delta1 = 2/3, delta2 = delta3 = 1
#   rel > 0.05: [yes, no, yes]           -> bpr = 2/3
#   d = ln p - ln g = [0.0953102, 0, -0.2876821]
#   d^2 = [0.0090840, 0, 0.0827610]      -> mean 0.0306150, rmse_log = 0.1749714
#   mean d = -0.0641240, its square 0.0041119
#   silog = 100 * sqrt(0.0306150 - 0.0041119) = 100 * 0.1627978 = 16.27978
GT = np.array([1.0, 2.0, 4.0])
PRED = np.array([1.1, 2.0, 3.0])
HAND = {
    "mse_cm2": 10100 / 3,
    "rmse_cm": 58.022984,
    "mae_cm": 110 / 3,
    "mare": 0.35 / 3,
    "msre_cm": 26 / 3,
    "delta1": 2 / 3,
    "delta2": 1.0,
    "delta3": 1.0,
    "bpr": 2 / 3,
    "rmse_log": 0.1749714,
    "silog": 16.27978,
}


def assert_hand(m: dict[str, float], hand: dict[str, float] = HAND) -> None:
    for key, value in hand.items():
        # 1e-6 relative covers the 7-digit hand rounding of the log-based values.
        assert m[key] == pytest.approx(value, rel=1e-6), key


def test_every_metric_matches_hand_values() -> None:
    m = depth_metrics(PRED, GT)
    assert m["n"] == 3
    assert m["n_missing"] == 0
    assert m["coverage"] == 1.0
    assert_hand(m)


def test_bpr_threshold_is_a_parameter() -> None:
    # rel = [0.1, 0, 0.25]; only 0.25 exceeds 0.2 -> 1/3
    assert depth_metrics(PRED, GT, bpr_threshold=0.2)["bpr"] == pytest.approx(1 / 3)


def test_delta_boundary_is_strict() -> None:
    # ratios: 5/4 = 1.25, 5/4 = 1.25 (under-prediction), 1.0/0.8 = 1.25, 6.25/4 = 1.5625;
    # all exactly representable, and 1.25**2 = 1.5625, 1.25**3 = 1.953125 are too.
    gt = np.array([4.0, 5.0, 0.8, 4.0])
    pred = np.array([5.0, 4.0, 1.0, 6.25])
    m = depth_metrics(pred, gt)
    assert m["delta1"] == 0.0  # ratio == 1.25 is NOT < 1.25
    assert m["delta2"] == 0.75  # the three 1.25s are < 1.5625; 1.5625 itself is not
    assert m["delta3"] == 1.0


def test_masked_pixels_are_ignored() -> None:
    gt = np.array([1.0, 2.0, 4.0, 3.0])
    pred = np.array([1.1, 2.0, 3.0, 300.0])  # the last one would wreck every metric
    mask = np.array([True, True, True, False])
    m = depth_metrics(pred, gt, mask)
    assert m["n"] == 3
    assert m["n_missing"] == 0
    assert_hand(m)


def test_mask_must_be_boolean() -> None:
    with pytest.raises(TypeError, match="boolean"):
        depth_metrics(PRED, GT, np.array([1, 1, 0], dtype=np.uint8))


def test_invalid_ground_truth_is_ignored_not_missing() -> None:
    gt = np.array([1.0, np.nan, 2.0, np.inf, 0.0, 4.0, -1.0])
    pred = np.array([1.1, 5.0, 2.0, 5.0, 5.0, 3.0, np.nan])
    m = depth_metrics(pred, gt)
    assert m["n"] == 3
    assert m["n_missing"] == 0  # the NaN pred sits on invalid gt, so it is not "missing"
    assert_hand(m)


def test_missing_predictions_are_counted() -> None:
    # 3 good points + 4 valid-gt points whose prediction is NaN, 0, negative or inf.
    gt = np.array([1.0, 2.0, 4.0, 1.0, 1.0, 1.0, 1.0])
    pred = np.array([1.1, 2.0, 3.0, np.nan, 0.0, -2.0, np.inf])
    m = depth_metrics(pred, gt)
    assert m["n"] == 3
    assert m["n_missing"] == 4
    assert m["coverage"] == pytest.approx(3 / 7)
    assert_hand(m)


def test_dense_2d_maps() -> None:
    gt = np.array([[1.0, 2.0], [4.0, np.nan]])
    pred = np.array([[1.1, 2.0], [3.0, 7.0]])
    m = depth_metrics(pred, gt)
    assert m["n"] == 3
    assert_hand(m)


def test_shape_mismatch_raises() -> None:
    with pytest.raises(ValueError, match="shape"):
        depth_metrics(np.ones(3), np.ones((3, 1)))
    with pytest.raises(ValueError, match="mask shape"):
        depth_metrics(np.ones(3), np.ones(3), np.ones(4, dtype=bool))


def test_no_valid_points_gives_nans() -> None:
    m = depth_metrics(np.ones(3), np.full(3, np.nan))
    assert m["n"] == 0
    assert m["n_missing"] == 0
    assert math.isnan(m["coverage"])
    for key in (*METRIC_KEYS, "mae_cm", "rmse_log", "silog"):
        assert math.isnan(m[key]), key

    # Valid gt but no usable prediction: still n == 0, yet coverage is a real 0.
    m = depth_metrics(np.full(2, np.nan), np.ones(2))
    assert (m["n"], m["n_missing"], m["coverage"]) == (0, 2, 0.0)
    assert math.isnan(m["rmse_cm"])


def test_perfect_prediction() -> None:
    m = depth_metrics(GT, GT)
    assert m["mse_cm2"] == 0.0
    assert m["silog"] == 0.0
    assert m["delta1"] == 1.0
    assert m["bpr"] == 0.0


def test_pooled_and_per_capture_mean_differ() -> None:
    # A: one point, 10 cm off on 1 m.  B: three perfect points.
    # C: no valid gt at all.             D: one valid gt point, prediction missing.
    preds = [np.array([1.1]), np.ones(3), np.ones(2), np.array([np.nan])]
    gts = [np.array([1.0]), np.ones(3), np.full(2, np.nan), np.array([2.0])]
    r = aggregate_metrics(preds, gts)
    assert r["n_captures"] == 4
    assert r["n_captures_scored"] == 2

    pooled = r["pooled"]
    # 4 scored points, squared errors [100, 0, 0, 0] cm^2
    assert pooled["n"] == 4
    assert pooled["n_missing"] == 1
    assert pooled["coverage"] == pytest.approx(4 / 5)
    assert pooled["mse_cm2"] == pytest.approx(100 / 4)  # 25
    assert pooled["rmse_cm"] == pytest.approx(5.0)  # sqrt(25)
    assert pooled["mare"] == pytest.approx(0.1 / 4)  # 0.025
    assert pooled["bpr"] == pytest.approx(1 / 4)

    mean = r["per_capture_mean"]
    # A: mse 100, rmse 10, mare 0.1, bpr 1.  B: all 0.  C, D skipped (n == 0).
    assert mean["mse_cm2"] == pytest.approx((100 + 0) / 2)  # 50
    assert mean["rmse_cm"] == pytest.approx((10 + 0) / 2)  # 5: equals pooled only by chance
    assert mean["mare"] == pytest.approx((0.1 + 0) / 2)  # 0.05
    assert mean["bpr"] == pytest.approx((1 + 0) / 2)  # 0.5
    # coverage averages A, B, D (D has valid gt): (1 + 1 + 0) / 3
    assert mean["coverage"] == pytest.approx(2 / 3)

    assert [c["n"] for c in r["per_capture"]] == [1, 3, 0, 0]


def test_pooled_equals_metrics_of_concatenation() -> None:
    rng = np.random.default_rng(0)
    gts = [rng.uniform(0.5, 3.0, size=s) for s in ((4, 5), (7,), (2, 3))]
    preds = [g * rng.uniform(0.8, 1.3, size=g.shape) for g in gts]
    masks = [None, rng.random(7) > 0.3, np.ones((2, 3), dtype=bool)]
    r = aggregate_metrics(preds, gts, masks)
    flat_mask = np.concatenate([np.ones(20, dtype=bool), masks[1], np.ones(6, dtype=bool)])
    ref = depth_metrics(
        np.concatenate([p.ravel() for p in preds]),
        np.concatenate([g.ravel() for g in gts]),
        flat_mask,
    )
    for key, value in ref.items():
        assert r["pooled"][key] == pytest.approx(value), key


def test_aggregate_length_mismatch_raises() -> None:
    with pytest.raises(ValueError, match="ground truths"):
        aggregate_metrics([np.ones(2)], [np.ones(2), np.ones(2)])
    with pytest.raises(ValueError, match="masks"):
        aggregate_metrics([np.ones(2)], [np.ones(2)], [None, None])


def test_aggregate_of_nothing_is_nan() -> None:
    r = aggregate_metrics([], [])
    assert r["n_captures"] == 0
    assert r["pooled"]["n"] == 0
    assert math.isnan(r["pooled"]["mse_cm2"])
    assert math.isnan(r["per_capture_mean"]["mse_cm2"])


def test_metric_keys_follow_paper_order() -> None:
    assert METRIC_KEYS == (
        "mse_cm2",
        "rmse_cm",
        "mare",
        "msre_cm",
        "delta1",
        "delta2",
        "delta3",
        "bpr",
    )
    assert all(k in LOWER_IS_BETTER for k in METRIC_KEYS)
    assert not LOWER_IS_BETTER["delta1"]
    assert LOWER_IS_BETTER["bpr"]


def test_format_table_bolds_best_and_prints_percent() -> None:
    rows = {
        "ours": {
            "mse_cm2": 1.234,
            "rmse_cm": 1.111,
            "mare": 0.01234,
            "msre_cm": 0.5,
            "delta1": 0.987,
            "delta2": 0.999,
            "delta3": 1.0,
            "bpr": 0.12346,
        },
        "baseline": {
            "mse_cm2": 5.0,
            "rmse_cm": 2.236,
            "mare": 0.05,
            "msre_cm": 0.25,
            "delta1": 0.9,
            "delta2": 0.95,
            "delta3": 1.0,
            "bpr": 0.5,
        },
    }
    lines = format_table(rows).splitlines()
    assert len(lines) == 4
    assert lines[0].startswith("| Method | MSE")
    assert "MARE (%)" in lines[0]
    cells_ours = [c.strip() for c in lines[2].strip("|").split("|")]
    cells_base = [c.strip() for c in lines[3].strip("|").split("|")]
    assert cells_ours == [
        "ours",
        "**1.23**",
        "**1.11**",
        "**1.23**",
        "0.50",
        "**98.70**",
        "**99.90**",
        "**100.00**",
        "**0.1235**",
    ]
    # MSRE is lower for the baseline; delta3 ties at 100 % so both are bold.
    assert cells_base == [
        "baseline",
        "5.00",
        "2.24",
        "5.00",
        "**0.25**",
        "90.00",
        "95.00",
        "**100.00**",
        "0.5000",
    ]


def test_format_table_nan_and_single_row() -> None:
    nan_row = depth_metrics(np.ones(1), np.full(1, np.nan))
    table = format_table({"a|b": nan_row})
    assert "a\\|b" in table  # the pipe would otherwise split the cell
    assert "n/a" in table
    assert "**" not in table

    one = format_table({"only": depth_metrics(PRED, GT)}, keys=("rmse_cm", "mare"))
    assert one.splitlines()[2] == "| only | 58.02 | 11.67 |"  # 0.116667 -> 11.67 %


def test_sparsification_curve_keeps_the_most_confident_points() -> None:
    from plenodepth.metrics import sparsification_curve

    gt = np.ones(10)
    pred = gt * (1 + np.arange(10) / 10)  # relative errors 0.0, 0.1, ..., 0.9
    pred[3] = np.nan  # no prediction: never ranked
    conf = -np.arange(10.0)  # the most confident points are the most accurate
    rows = sparsification_curve(pred, gt, conf, fractions=(1 / 3, 1.0))
    assert rows[0]["n"] == 3 and rows[0]["mare"] == pytest.approx(0.1)  # 0, 0.1, 0.2
    assert rows[1]["n"] == 9 and rows[1]["mare"] == pytest.approx((4.5 - 0.3) / 9)
    flipped = sparsification_curve(pred, gt, -conf, fractions=(1 / 3,))
    assert flipped[0]["mare"] == pytest.approx(0.8)  # 0.9, 0.8, 0.7
