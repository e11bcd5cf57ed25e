"""The camera envelope of camera-independent networks (plenodepth.envelope)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from plenodepth.envelope import (
    TRAINING_ENVELOPE,
    CameraEnvelope,
    envelope_of,
    lattice_angle_deg,
)
from plenodepth.errors import ModelError, PlenodepthError
from plenodepth.grid import MicrolensGrid
from plenodepth.optics import Camera
from plenodepth.simulate.cameras import draw_calibration
from plenodepth.sparse.card import ModelCard
from plenodepth.sparse.inference import check_compatible
from plenodepth.sparse.model import ModelConfig


@pytest.mark.parametrize("name", ["r5-like", "r12-a", "r29-like", "r42-like"])
def test_every_preset_lies_inside_the_training_envelope(name: str) -> None:
    cam = Camera.preset(name)
    assert TRAINING_ENVELOPE.violations(cam, MicrolensGrid.for_camera(cam)) == []


def test_lattice_direction_is_not_folded_by_the_lattice_symmetry() -> None:
    cam = Camera.preset("r5-like")
    grid = MicrolensGrid.for_camera(cam)
    assert lattice_angle_deg(grid) == 0.0
    assert lattice_angle_deg(grid.replace(orientation="columns")) == pytest.approx(30.0)
    # 60 degrees maps the lattice onto itself but relabels the stack members: not the same input.
    turned = grid.replace(rotation_rad=math.radians(60.0))
    assert lattice_angle_deg(turned) == pytest.approx(60.0)
    bad = TRAINING_ENVELOPE.violations(cam, turned)
    assert len(bad) == 1 and "lattice direction 60.00 deg" in bad[0]


def test_violations_name_each_quantity_outside() -> None:
    cam = Camera.preset("r5-like")
    env = CameraEnvelope(pitch_px=(30.0, 42.0), f_number=(3.0, 4.0))
    bad = env.violations(cam, MicrolensGrid.for_camera(cam))
    assert any("micro-image pitch 23.50 px is outside 30-42 px" in b for b in bad)
    assert any("f-number 2.8 is outside 3-4" in b for b in bad)
    assert len(bad) == 2


def test_envelope_round_trips_and_rejects_garbage() -> None:
    env = CameraEnvelope(pitch_px=(20.0, 30.0), lattice_angles_deg=(0.0,))
    assert CameraEnvelope.from_dict(env.to_dict()) == env
    with pytest.raises(PlenodepthError, match="unknown field"):
        CameraEnvelope.from_dict({"pitch": [1, 2]})
    with pytest.raises(PlenodepthError, match="0 < lo <= hi"):
        CameraEnvelope(pitch_px=(30.0, 20.0))


def test_envelope_of_drawn_cameras_holds_them_all() -> None:
    cams = [draw_calibration(s) for s in range(12)]
    env = envelope_of([(c.camera, c.grid) for c in cams])
    for c in cams:
        assert env.violations(c.camera, c.grid) == []
    pitches = [c.grid.pitch_px for c in cams]
    assert env.pitch_px == (min(pitches), max(pitches))
    # ... and is the smallest: a camera just past the largest pitch is outside.
    c = cams[int(np.argmax(pitches))]
    wider = c.grid.replace(pitch_px=1.05 * c.grid.pitch_px)
    assert any("pitch" in b for b in env.violations(c.camera, wider))


def _apparent_card(envelope: CameraEnvelope) -> ModelCard:
    return ModelCard(model=ModelConfig(target="apparent"), rings=1, name="mdn-test",
                     envelope=envelope.to_dict())  # fmt: skip


def test_check_compatible_refuses_only_outside_the_envelope() -> None:
    card = _apparent_card(CameraEnvelope(pitch_px=(18.0, 30.0)))
    r12 = Camera.preset("r12-a")
    check_compatible(card, r12, 1, "cap", MicrolensGrid.for_camera(r12))  # different optics: fine
    r29 = Camera.preset("r29-like")
    with pytest.raises(ModelError) as err:
        check_compatible(card, r29, 1, "cap", MicrolensGrid.for_camera(r29))
    msg = str(err.value)
    assert "cap: camera 'r29-like' lies outside the envelope model mdn-test" in msg
    assert "micro-image pitch 38.37 px is outside 18-30 px" in msg
    assert "plenodepth adapt --camera calibration.json" in msg and "\n" not in msg


def test_check_compatible_needs_optics_for_an_apparent_network() -> None:
    with pytest.raises(ModelError, match="needs the camera's optics"):
        check_compatible(_apparent_card(TRAINING_ENVELOPE), None, 1, "cap")
