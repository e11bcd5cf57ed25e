"""The plane-sweep front end against stacks built with an independent (scipy) warp."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from scipy import ndimage

from plenodepth.grid import MicrolensGrid
from plenodepth.optics import Camera
from plenodepth.sparse.checkpoint import load_model, save_model
from plenodepth.sparse.model import MicrolensDepthNet, ModelConfig
from plenodepth.sparse.sweep_features import (
    SweepFrontEnd,
    member_offsets_match,
    sweep_geometry,
)

CAMERA = Camera.preset("r5-like")
GRID = MicrolensGrid.for_camera(CAMERA)


def _stack_of_shifted_texture(offsets: np.ndarray, f_true: float, seed: int = 0) -> np.ndarray:
    """A stack whose member i shows the texture moved by ``o_i f_true`` (what a fronto-parallel
    plane at that disparity factor gives), resampled by scipy, not by the code under test."""
    rng = np.random.default_rng(seed)
    tex = ndimage.gaussian_filter(rng.random((96, 96, 3)), (1.2, 1.2, 0))
    tex = (tex - tex.min()) / (tex.max() - tex.min()) * 0.8 + 0.1  # no exact zeros
    ax = np.arange(23) - 11.0
    yy, xx = np.meshgrid(ax, ax, indexing="ij")
    crops = []
    for o in np.concatenate([np.zeros((1, 2)), offsets]):
        # Member content at local x' is the scene point the centre sees at x' + o f.
        cy, cx = 48 + yy + o[1] * f_true, 48 + xx + o[0] * f_true
        crops += [ndimage.map_coordinates(tex[..., c], [cy, cx], order=1) for c in range(3)]
    return np.stack(crops)[None].astype(np.float32)


@pytest.mark.parametrize("z_m", [0.4, 0.9, 1.8])
def test_cost_is_lowest_at_the_true_disparity(z_m: float) -> None:
    offsets, factors = sweep_geometry(GRID, CAMERA, 1, 48)
    f_true = float(CAMERA.disparity_px(CAMERA.virtual_depth(z_m), 1.0))
    stack = _stack_of_shifted_texture(np.asarray(offsets), f_true)
    cost = SweepFrontEnd(offsets, factors, 23)(torch.from_numpy(stack))[0]  # (K, 23, 23)
    centre_cost = cost[:, 8:15, 8:15].mean(dim=(1, 2)).numpy()
    step = factors[1] - factors[0]
    assert abs(factors[int(np.argmin(centre_cost))] - f_true) <= step * 1.01
    # A clear minimum: far hypotheses cost several times more than the best one.
    assert np.median(centre_cost) > 3 * centre_cost.min()


def test_geometry_and_lattice_check() -> None:
    offsets, factors = sweep_geometry(GRID, CAMERA, 2, 24)
    assert len(offsets) == 18 and len(factors) == 24
    assert np.all(np.diff(factors) > 0)
    near, far = (float(CAMERA.disparity_px(CAMERA.virtual_depth(z), 1.0)) for z in (0.3, 2.0))
    assert factors[0] < near < far < factors[-1] or factors[0] < far < near < factors[-1]
    assert member_offsets_match(GRID, 2, offsets)
    assert not member_offsets_match(GRID.replace(rotation_rad=0.02), 2, offsets)


def test_sweep_model_shapes_and_round_trip(tmp_path: Path) -> None:
    offsets, factors = sweep_geometry(GRID, CAMERA, 1, 24)
    cfg = ModelConfig.preset("tiny", front_end="sweep", sweep_offsets_px=offsets,
                             sweep_factors=factors)  # fmt: skip
    net = MicrolensDepthNet(cfg).eval()
    x = torch.rand(3, 21, 23, 23)
    assert net(x).shape == (3, 1, 23, 23)
    save_model(net, tmp_path / "m.safetensors", {"camera": CAMERA.to_dict(), "rings": 1})
    back, _ = load_model(tmp_path / "m.safetensors")
    assert back.config == cfg
    with torch.inference_mode():
        assert torch.equal(net(x), back(x))
    with pytest.raises(ValueError, match="geometry"):
        MicrolensDepthNet(ModelConfig.preset("tiny", front_end="sweep"))


def test_inference_refuses_a_sweep_model_on_another_lattice() -> None:
    from plenodepth.errors import ModelError
    from plenodepth.sparse.inference import check_compatible

    offsets, factors = sweep_geometry(GRID, CAMERA, 1, 24)
    cfg = ModelConfig.preset("tiny", front_end="sweep", sweep_offsets_px=offsets,
                             sweep_factors=factors)  # fmt: skip
    card = {"rings": 1, "camera": CAMERA.to_dict(), "model": cfg.to_dict()}
    check_compatible(card, CAMERA, 1, "here", GRID)
    with pytest.raises(ModelError, match="lattice"):
        check_compatible(card, CAMERA, 1, "here", GRID.replace(rotation_rad=0.03))
