"""Dense priors: Depth Anything through the user's code path (tiny random checkpoints saved to
disk), its offline errors, the weight-free guided prior's accuracy, and the factory."""

from __future__ import annotations

import json
import time
import warnings
from pathlib import Path

import numpy as np
import pytest

from plenodepth.dense import priors
from plenodepth.dense.priors import (
    DepthAnythingPrior,
    GuidedPrior,
    PriorFallbackWarning,
    RelativeDepthPrior,
    make_prior,
)
from plenodepth.errors import ModelError

NOT_CACHED = "plenodepth-test/not-a-cached-model"

# --------------------------------------------------------------------------------------------
# Tiny Depth Anything checkpoints
# --------------------------------------------------------------------------------------------


def _save_tiny_depth_anything(folder: Path, depth_type: str = "relative") -> Path:
    """A randomly initialised Depth Anything with a 4-layer, 32-wide DINOv2, saved like a hub
    checkpoint (config.json, model.safetensors, preprocessor_config.json)."""
    torch = pytest.importorskip("torch")
    transformers = pytest.importorskip("transformers")

    backbone = transformers.Dinov2Config(
        hidden_size=32,
        num_hidden_layers=4,
        num_attention_heads=2,
        intermediate_size=64,
        patch_size=14,
        image_size=70,
        out_features=["stage1", "stage2", "stage3", "stage4"],
        reshape_hidden_states=False,
    )
    config = transformers.DepthAnythingConfig(
        backbone_config=backbone,
        patch_size=14,
        reassemble_hidden_size=32,
        neck_hidden_sizes=[8, 16, 32, 32],
        fusion_hidden_size=16,
        head_hidden_size=8,
        depth_estimation_type=depth_type,
        max_depth=20 if depth_type == "metric" else 1,
    )
    torch.manual_seed(0)
    model = transformers.DepthAnythingForDepthEstimation(config)
    model.save_pretrained(folder)
    # The processor the real checkpoints ship (its JSON names DPTImageProcessor).
    processor = transformers.DPTImageProcessor(
        size={"height": 518, "width": 518},
        keep_aspect_ratio=True,
        ensure_multiple_of=14,
        do_pad=False,
        resample=3,
        image_mean=[0.485, 0.456, 0.406],
        image_std=[0.229, 0.224, 0.225],
    )
    processor.save_pretrained(folder)
    return folder


@pytest.fixture(scope="module")
def tiny_relative(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _save_tiny_depth_anything(tmp_path_factory.mktemp("da") / "tiny-relative")


@pytest.fixture(scope="module")
def tiny_metric(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _save_tiny_depth_anything(tmp_path_factory.mktemp("da") / "tiny-metric", "metric")


def _image(h: int = 90, w: int = 120, seed: int = 0) -> np.ndarray:
    return (np.random.default_rng(seed).random((h, w, 3)) * 255).astype(np.uint8)


def test_depth_anything_from_local_folder(tiny_relative: Path) -> None:
    assert (tiny_relative / "model.safetensors").exists()
    prior = DepthAnythingPrior(model=str(tiny_relative), input_size=56, device="cpu")
    assert isinstance(prior, RelativeDepthPrior)
    assert prior.name == "depth-anything"
    assert prior.is_metric_inverse is False
    out = prior.predict(_image())
    assert out.shape == (90, 120)
    assert out.dtype == np.float32
    assert np.all(np.isfinite(out))
    # Shorter side 56; longer side 120 * 56 / 90 = 74.7, to the nearest multiple of 14.
    assert prior.last_network_size == (56, 70)


def test_input_size_sets_network_resolution(tiny_relative: Path) -> None:
    seen: list[tuple[int, ...]] = []
    prior = DepthAnythingPrior(model=str(tiny_relative), input_size=70, device="cpu")
    prior._model.register_forward_pre_hook(
        lambda _m, args, kwargs: seen.append(tuple(kwargs["pixel_values"].shape)),
        with_kwargs=True,
    )
    out = prior.predict(_image())
    assert seen == [(1, 3, 70, 98)]
    assert out.shape == (90, 120)
    assert prior.network_size(90, 120) == (70, 98)
    # Portrait input, and an input_size that is not a multiple of 14 (rounded to 56).
    assert DepthAnythingPrior(model=str(tiny_relative), input_size=60).network_size(200, 100) == (
        112,
        56,
    )
    prior.predict(_image(100, 60))
    assert seen[-1] == (1, 3, 112, 70)


def test_metric_checkpoint_returns_inverse_depth(tiny_metric: Path) -> None:
    prior = DepthAnythingPrior(model=str(tiny_metric), input_size=56, device="cpu")
    assert prior.is_metric_inverse is True
    out = prior.predict(_image())
    assert out.shape == (90, 120) and out.dtype == np.float32
    assert np.all(np.isfinite(out))
    # The metric head gives depth in (0, max_depth = 20 m), so 1/depth is above 1/20.
    assert np.all(out >= 1.0 / 20.0 - 1e-6)


def test_metric_detected_from_the_model_id(tiny_relative: Path, tmp_path: Path) -> None:
    folder = tmp_path / "Depth-Anything-V2-Metric-Indoor-Tiny-hf"
    folder.mkdir()
    for item in tiny_relative.iterdir():
        (folder / item.name).write_bytes(item.read_bytes())
    assert DepthAnythingPrior(model=str(folder), input_size=28).is_metric_inverse is True
    assert DepthAnythingPrior(model=str(folder), metric=False).is_metric_inverse is False


def _assert_one_line_with_command(err: ModelError, model_id: str) -> None:
    message = str(err)
    assert "\n" not in message
    assert f"hf download {model_id}" in message
    assert "--prior-model" in message


def test_missing_local_folder_raises_model_error(tmp_path: Path) -> None:
    with pytest.raises(ModelError) as info:
        DepthAnythingPrior(model=str(tmp_path / "no-such-folder"))
    assert "does not exist" in str(info.value)
    _assert_one_line_with_command(info.value, priors.DEFAULT_MODEL)


def test_folder_without_weights_raises_model_error(tiny_relative: Path, tmp_path: Path) -> None:
    (tmp_path / "config.json").write_text((tiny_relative / "config.json").read_text())
    with pytest.raises(ModelError) as info:
        DepthAnythingPrior(model=str(tmp_path))
    _assert_one_line_with_command(info.value, priors.DEFAULT_MODEL)


def test_hub_id_offline_fails_fast_with_download_command(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    start = time.perf_counter()
    with pytest.raises(ModelError) as info:
        DepthAnythingPrior(model=NOT_CACHED)
    assert time.perf_counter() - start < 5.0
    assert "HF_HUB_OFFLINE" in str(info.value)
    _assert_one_line_with_command(info.value, NOT_CACHED)


def test_unreachable_hub_fails_without_retries(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("HF_HUB_OFFLINE", raising=False)
    monkeypatch.delenv("TRANSFORMERS_OFFLINE", raising=False)
    calls: list[float] = []

    def unreachable(timeout_s: float) -> str:
        calls.append(timeout_s)
        return "cannot reach the Hugging Face Hub (test)"

    monkeypatch.setattr(priors, "_hub_reachable", unreachable)
    with pytest.raises(ModelError) as info:
        DepthAnythingPrior(model=NOT_CACHED, local_files_only=False)
    assert calls == [priors.HUB_PROBE_TIMEOUT_S]
    assert "cannot reach" in str(info.value)
    _assert_one_line_with_command(info.value, NOT_CACHED)


# --------------------------------------------------------------------------------------------
# Guided prior
# --------------------------------------------------------------------------------------------


def _hex_points(h: int, w: int, spacing: float) -> np.ndarray:
    """Microlens-like sample positions: a slightly rotated hexagonal grid, on pixel centres."""
    n = int(max(h, w) / spacing) + 4
    i, j = np.meshgrid(np.arange(-n, n), np.arange(-n, n), indexing="ij")
    x = j * spacing + (i % 2) * spacing / 2.0
    y = i * spacing * np.sqrt(3.0) / 2.0
    c, s = np.cos(0.02), np.sin(0.02)
    pts = np.rint(np.column_stack([(c * x - s * y).ravel() + 5.0, (s * x + c * y).ravel() + 7.0]))
    keep = (pts[:, 0] >= 0) & (pts[:, 0] <= w - 1) & (pts[:, 1] >= 0) & (pts[:, 1] <= h - 1)
    return pts[keep]


def _two_slanted_planes(h: int, w: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Image, depth (m) and distance to the edge (px): two slanted planes meeting at a slanted
    colour edge with a depth jump (0.8-1.0 m against 1.7-2.4 m), mildly textured."""
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    signed = (xx - 0.45 * w) * np.cos(0.3) + (yy - 0.5 * h) * np.sin(0.3)
    left = signed < 0
    inv_left = 1.0 / 0.8 + 0.4 * xx / w - 0.3 * yy / h
    inv_right = 1.0 / 2.0 - 0.15 * xx / w + 0.2 * yy / h
    depth = 1.0 / np.where(left, inv_left, inv_right)
    rng = np.random.default_rng(1)
    image = np.where(left[..., None], [170.0, 90.0, 60.0], [60.0, 120.0, 190.0])
    image = np.clip(image + rng.normal(0.0, 6.0, image.shape), 0, 255).astype(np.uint8)
    return image, depth, np.abs(signed)


def _relative_errors(
    prior: GuidedPrior, spacing: float, noise: float = 0.0, outliers: float = 0.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    h, w = 320, 384
    image, depth, edge_dist = _two_slanted_planes(h, w)
    pts = _hex_points(h, w, spacing)
    z = depth[pts[:, 1].astype(int), pts[:, 0].astype(int)]
    rng = np.random.default_rng(2)
    z = z * (1.0 + noise * rng.standard_normal(z.size))
    bad = rng.random(z.size) < outliers
    z[bad] *= rng.uniform(0.5, 2.0, int(bad.sum()))
    inv = prior.predict(image, pts, z)
    assert inv.shape == (h, w) and inv.dtype == np.float32
    assert np.all(np.isfinite(inv)) and np.all(inv > 0)
    rel = np.abs(1.0 / inv - depth) / depth
    return rel, edge_dist >= 2 * spacing, inv


@pytest.mark.parametrize("spacing", [23.0, 10.0])
def test_guided_reproduces_piecewise_planar_depth(spacing: float) -> None:
    prior = GuidedPrior()
    assert isinstance(prior, RelativeDepthPrior)
    assert prior.is_metric_inverse is True and prior.name == "guided"
    rel, away, _ = _relative_errors(prior, spacing)
    assert np.median(rel[away]) < 0.01
    assert np.percentile(rel[away], 95) < 0.03


def test_guided_resists_noise_and_outliers() -> None:
    rel, away, _ = _relative_errors(GuidedPrior(), 23.0, noise=0.01, outliers=0.05)
    assert np.median(rel[away]) < 0.01
    assert np.percentile(rel[away], 95) < 0.03


def test_guided_aligns_to_near_identity() -> None:
    from plenodepth.dense.align import fit_inverse_depth

    h, w = 320, 384
    image, depth, _ = _two_slanted_planes(h, w)
    pts = _hex_points(h, w, 23.0)
    z = depth[pts[:, 1].astype(int), pts[:, 0].astype(int)]
    inv = GuidedPrior().predict(image, pts, z)
    fit = fit_inverse_depth(inv[pts[:, 1].astype(int), pts[:, 0].astype(int)], 1.0 / z)
    assert fit.slope == pytest.approx(1.0, abs=0.01)
    assert fit.intercept == pytest.approx(0.0, abs=0.01)


def test_guided_input_checks() -> None:
    image = _image(40, 50)
    prior = GuidedPrior()
    with pytest.raises(ValueError, match="sparse_xy"):
        prior.predict(image)
    with pytest.raises(ValueError, match="shape"):
        prior.predict(image, np.zeros((4, 3)), np.ones(4))
    pts = np.array([[1.0, 1.0], [40.0, 5.0], [10.0, 30.0], [25.0, 20.0], [99.0, 5.0]])
    z = np.array([1.0, 1.0, np.nan, -2.0, 1.0])  # NaN, z <= 0 and off-image points are dropped
    with pytest.raises(ValueError, match="at least 3"):
        prior.predict(image, pts, z)
    z[2:4] = 1.0
    out = prior.predict(image, pts, z)
    assert out.shape == (40, 50)
    np.testing.assert_allclose(out, 1.0, rtol=1e-3)


# --------------------------------------------------------------------------------------------
# Factory
# --------------------------------------------------------------------------------------------


def test_make_prior_names(tiny_relative: Path) -> None:
    assert isinstance(make_prior("guided", sigma_color=8.0), GuidedPrior)
    da = make_prior("depth-anything", model=str(tiny_relative), input_size=28)
    assert isinstance(da, DepthAnythingPrior)
    with pytest.raises(ValueError, match="unknown prior"):
        make_prior("midas")
    with pytest.raises(TypeError, match="unknown option"):
        make_prior("auto", colour=3)


def test_make_prior_auto_uses_cached_weights(tiny_relative: Path) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error", PriorFallbackWarning)
        prior = make_prior("auto", model=str(tiny_relative), input_size=28, smoothness=2.0)
    assert isinstance(prior, DepthAnythingPrior)


def test_make_prior_auto_falls_back_offline(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    with pytest.warns(PriorFallbackWarning, match="hf download") as record:
        prior = make_prior("auto", model=NOT_CACHED, smoothness=2.0)
    assert isinstance(prior, GuidedPrior) and prior.smoothness == 2.0
    assert len(record) == 1 and "\n" not in str(record[0].message)


def test_make_prior_auto_never_touches_the_network(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("HF_HUB_OFFLINE", raising=False)
    monkeypatch.delenv("TRANSFORMERS_OFFLINE", raising=False)

    def probe(timeout_s: float) -> None:
        raise AssertionError("make_prior('auto') must not probe the network")

    monkeypatch.setattr(priors, "_hub_reachable", probe)
    with pytest.warns(PriorFallbackWarning):
        assert isinstance(make_prior("auto", model=NOT_CACHED), GuidedPrior)


def test_saved_processor_matches_the_real_checkpoints(tiny_relative: Path) -> None:
    config = json.loads((tiny_relative / "preprocessor_config.json").read_text())
    assert config["image_processor_type"] == "DPTImageProcessor"
    assert config["ensure_multiple_of"] == 14 and config["keep_aspect_ratio"] is True
