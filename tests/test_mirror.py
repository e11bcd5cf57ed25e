"""plenodepth.sparse.mirror: the exact lattice mirror of flower stacks and mirror test-time
augmentation, checked against stacks cut from the mirrored image and a numpy reimplementation."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch

from plenodepth.grid import MicrolensGrid
from plenodepth.sparse.mirror import combine_mirrored, mirror_for_tta, mirror_stacks


@pytest.mark.parametrize("orientation", ["rows", "columns"])
@pytest.mark.parametrize("rings", [1, 2])
def test_mirror_stacks_equals_the_stacks_of_the_mirrored_image(orientation: str,
                                                               rings: int) -> None:  # fmt: skip
    from plenodepth.stacks import flower_stacks

    w = h = 192
    grid = MicrolensGrid(image_size=(w, h), pitch_px=23.5, reference_px=((w - 1) / 2, (h - 1) / 2),
                         orientation=orientation)  # fmt: skip
    mirror = grid.stack_mirror(rings)
    assert mirror is not None
    axis = mirror[0]
    image = np.random.default_rng(5).random((h, w, 3)).astype(np.float32)
    stacks, idx = flower_stacks(image, grid, rings, 23, "bilinear")
    flipped, fidx = flower_stacks(np.flip(image, axis=axis).copy(), grid, rings, 23, "bilinear")
    # The lens at the mirrored position sees, in the mirrored image, what ours sees.
    xy = grid.centres[idx].copy()
    xy[:, 1 - axis] = (h if axis == 0 else w) - 1 - xy[:, 1 - axis]
    row = {int(j): k for k, j in enumerate(fidx)}
    theirs = flipped[[row[int(j)] for j in grid.nearest_lens(xy)]]
    ours = mirror_stacks(torch.from_numpy(stacks), mirror).numpy()
    np.testing.assert_allclose(ours, theirs, atol=1e-5)
    # The mirror is an involution.
    twice = mirror_stacks(mirror_stacks(torch.from_numpy(stacks), mirror), mirror)
    np.testing.assert_array_equal(twice.numpy(), stacks)


def test_combine_mirrored_is_the_geometric_mean_with_disagreement_in_quadrature() -> None:
    a = torch.tensor([1.0, 2.0, 0.5, 3.0])
    b = torch.tensor([1.0, 2.2, 0.4, 3.0])
    ua = torch.tensor([0.02, 0.05, 0.10, 0.03])
    ub = torch.tensor([0.02, 0.03, 0.10, 0.05])
    value, unc = combine_mirrored(a, ua, b, ub)
    np.testing.assert_allclose(value.numpy(), np.sqrt(a.numpy() * b.numpy()), rtol=1e-6)
    half = 0.5 * np.log(a.numpy() / b.numpy())
    expect = np.sqrt(0.5 * (ua.numpy() ** 2 + ub.numpy() ** 2) + half**2)
    assert unc is not None
    np.testing.assert_allclose(unc.numpy(), expect, rtol=1e-6)
    # Two looks that agree keep their uncertainty; the order of the looks does not matter.
    assert unc[0] == pytest.approx(0.02)
    value2, unc2 = combine_mirrored(b, ub, a, ua)
    torch.testing.assert_close(value2, value)
    assert unc2 is not None
    torch.testing.assert_close(unc2, unc)
    # A network without an uncertainty channel gives none.
    assert combine_mirrored(a, None, b, None)[1] is None


def test_mirror_tta_prediction_matches_a_numpy_reimplementation() -> None:
    from plenodepth.optics import Camera
    from plenodepth.simulate import Scene, render_capture
    from plenodepth.sparse.inference import predict, predict_stacks_with_uncertainty, resolve_model
    from plenodepth.stacks import capture_stacks

    cam = Camera.preset("r5-like").with_sensor(160, 160)
    cap = render_capture(Scene.slanted_plane(0.8, tilt_x_deg=20.0), cam, samples=2, seed=4)
    # The network's own readings: no neighbour consensus.
    plain = predict(cap, textured_only=False, max_uncertainty=np.inf, consensus=False)
    tta = predict(cap, textured_only=False, max_uncertainty=np.inf, mirror_tta=True,
                  consensus=False)  # fmt: skip
    assert tta.info["mirror_tta"] and "mirror_tta" not in plain.info
    net, _ = resolve_model(None, camera=cap.camera, grid=cap.grid)
    batch = capture_stacks(cap, rings=net.config.rings, size=net.config.size)
    x = batch.stacks
    axis, source = cap.grid.stack_mirror(net.config.rings)
    n, c, s, _ = x.shape
    xm = np.flip(x.reshape(n, c // 3, 3, s, s)[:, source], axis=-2 if axis == 0 else -1)
    z1, u1 = predict_stacks_with_uncertainty(net, x)
    z2, u2 = predict_stacks_with_uncertainty(net, np.ascontiguousarray(xm).reshape(x.shape))
    assert u1 is not None and u2 is not None
    # The second look differs (else the test proves nothing), and the combination is exact.
    assert np.abs(np.log(z1 / z2)).max() > 1e-3
    np.testing.assert_allclose(plain.z_m, z1, rtol=1e-5)
    np.testing.assert_allclose(tta.z_m, np.sqrt(z1 * z2), rtol=1e-5)
    expect = np.sqrt(0.5 * (u1**2 + u2**2) + (0.5 * np.log(z1 / z2)) ** 2)
    # SparseDepth carries the metric uncertainty: for a metric network it is the network's.
    np.testing.assert_allclose(tta.uncertainty, expect, rtol=1e-4)
    # The pipeline's network stage (plenodepth predict --mirror-tta) is the same computation.
    from plenodepth.pipeline import Pipeline, PipelineConfig

    staged = Pipeline(PipelineConfig(mirror_tta=True, device="cpu")).shot(cap).lens_readings()
    textured = np.isfinite(staged.z_m)
    assert staged.info["mirror_tta"] and textured.any()
    np.testing.assert_allclose(staged.z_m[textured], tta.z_m[textured], rtol=1e-6)


def test_a_rotated_lattice_gets_no_mirror_and_a_warning() -> None:
    grid = MicrolensGrid(image_size=(96, 96), pitch_px=23.5, reference_px=(47.5, 47.5),
                         rotation_rad=0.01)  # fmt: skip
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert mirror_for_tta(grid, 1) is None
    assert len(caught) == 1 and "rotated by 0.57 degrees" in str(caught[0].message)
    straight = grid.replace(rotation_rad=0.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # an axis-aligned lattice gets its mirror, silently
        got = mirror_for_tta(straight, 1)
    expect = straight.stack_mirror(1)
    assert got is not None and expect is not None
    assert got[0] == expect[0] and np.array_equal(got[1], expect[1])


def test_mirror_tta_with_the_geometric_matcher_is_refused_in_one_line(
    tmp_path, capsys  # noqa: ANN001
) -> None:
    from plenodepth.cli import main
    from plenodepth.errors import PlenodepthError
    from plenodepth.pipeline import PipelineConfig

    with pytest.raises(PlenodepthError, match="--mirror-tta .* needs --sparse network"):
        PipelineConfig(sparse="geometric", mirror_tta=True)
    out = tmp_path / "out"
    assert main(["predict", str(tmp_path / "nowhere"), "--out", str(out), "--sparse",
                 "geometric", "--mirror-tta"]) != 0  # fmt: skip
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--mirror-tta" in err[0] and "--sparse network" in err[0]
    assert not out.exists()
