"""Random focused plenoptic cameras drawn across a :class:`~plenodepth.envelope.CameraEnvelope`.

Training a camera-independent network needs many cameras, not one. :func:`draw_calibration`
draws one (optics, sensor crop and microlens grid) from a seed, designed the way Raytrix cameras
are (see :func:`plenodepth.optics.Camera` presets ``r29-like`` / ``r42-like``):

- micro-image pitch ``mu`` uniform over the envelope's pitch range, pixel size 3.45-5.5 um;
- main lens ``F`` log-uniform over 12-50 mm, f-number ``N`` uniform over the envelope's;
- ``B / D = mu s N / F`` so that micro-images just touch at the working f-number (Raytrix's
  design rule), perturbed by up to 8 % (slightly overlapping or gapped micro-images, as a lens
  stopped down or opened up a little shows);
- the main lens focused so that a far distance of 0.4-6 m sits at the total covering plane
  ``v = 2`` (with ``D + 2B`` its image distance); metric scale does not matter to the network,
  it only keeps the optics plausible;
- three lens types whose in-focus virtual depths follow one of the layouts seen in real files,
  jittered by up to 10 %: the r5-like (2.29, 3.20, 5.33), the R29 files' per-type ranges
  [1, 3], [2.8, 4], [3.8, 100] (harmonic midpoints 1.5, 3.29, 7.32, ranges kept on the camera)
  and the R12 calibration's near-equal types (2.37, 2.51, 2.80); their order in the type map is
  shuffled, since real files number them arbitrarily;
- a ``rows`` or ``columns`` lattice, rotated by up to the envelope's ``max_rotation_deg``, with
  the reference lens at a random sub-pitch offset from the optical axis and a random type map.

The sensor is a crop of ``lenses`` x ``lenses`` micro-image pitches (about the same number of
lenses on every camera), centred on the optical axis.
"""

from __future__ import annotations

import math

import numpy as np

from ..calibration import Calibration
from ..envelope import TRAINING_ENVELOPE, CameraEnvelope
from ..grid import MicrolensGrid
from ..optics import Camera, designed_camera

#: In-focus virtual depths of the three lens types in the layouts of real files (see module).
LENS_LAYOUTS: tuple[tuple[float, float, float], ...] = (
    (2.29, 3.20, 5.33),
    (1.5, 3.29, 7.32),
    (2.37, 2.51, 2.80),
)
#: The vendor ranges of the R29 layout (kept on the drawn camera, which then uses them as its
#: lens types' focus ranges, as a camera read from such a file does).
_R29_RANGES = ((1.0, 3.0), (2.8, 4.0), (3.8, 100.0))
#: Default sensor crop side in micro-image pitches.
DEFAULT_LENSES = 11


def draw_camera(rng: np.random.Generator, envelope: CameraEnvelope = TRAINING_ENVELOPE,
                lenses: int = DEFAULT_LENSES, name: str = "drawn") -> Camera:  # fmt: skip
    """One camera: optics, and a square sensor ``lenses`` micro-image pitches wide (see module)."""
    mu = float(rng.uniform(*envelope.pitch_px))
    pixel_mm = float(rng.uniform(3.45e-3, 5.5e-3))
    focal_mm = float(math.exp(rng.uniform(math.log(12.0), math.log(50.0))))
    f_number = float(rng.uniform(*envelope.f_number))
    spacing = float(rng.uniform(0.92, 1.08))
    far_mm = float(math.exp(rng.uniform(math.log(400.0), math.log(6000.0))))
    far_mm = max(far_mm, 12.0 * focal_mm)  # a far plane well beyond the focal length
    layout = int(rng.integers(len(LENS_LAYOUTS)))
    lo, hi = envelope.lens_virtual_depth
    v_i = np.clip(np.asarray(LENS_LAYOUTS[layout]) * rng.uniform(0.9, 1.1, 3), lo, hi)
    order = rng.permutation(3)
    ranges = tuple(_R29_RANGES[int(k)] for k in order) if layout == 1 else None
    side = int(round(lenses * mu))
    return designed_camera(
        name, (side, side), pixel_mm, mu, focal_mm, f_number, far_mm * 1e-3,
        tuple(float(v) for v in v_i[order]),  # type: ignore[arg-type]
        spacing=spacing, lens_depth_ranges=ranges,
    )  # fmt: skip


def draw_grid(rng: np.random.Generator, camera: Camera,
              envelope: CameraEnvelope = TRAINING_ENVELOPE) -> MicrolensGrid:  # fmt: skip
    """The camera's lattice: orientation, small rotation, sub-pitch offset, type map."""
    angle = float(rng.choice(np.asarray(envelope.lattice_angles_deg)))
    angle += float(rng.uniform(-1.0, 1.0)) * envelope.max_rotation_deg
    orientation = "columns" if abs(angle - 30.0) < 15.0 else "rows"
    rotation = math.radians(angle - (30.0 if orientation == "columns" else 0.0))
    mu = camera.micro_image_pitch_px
    cx, cy = camera.principal_point_px
    dx, dy = rng.uniform(-0.5, 0.5, 2) * mu
    return MicrolensGrid.for_camera(
        camera,
        reference_px=(cx + float(dx), cy + float(dy)),
        rotation_rad=rotation,
        orientation=orientation,
        type_map=tuple(int(t) for t in rng.permutation(3)),
    )


def draw_calibration(seed: int, envelope: CameraEnvelope = TRAINING_ENVELOPE,
                     lenses: int = DEFAULT_LENSES) -> Calibration:  # fmt: skip
    """A random camera and grid of ``envelope`` from ``seed`` alone (same seed, same camera),
    on a sensor crop of ``lenses`` x ``lenses`` micro-image pitches."""
    rng = np.random.default_rng([int(seed), 0x15CA])
    camera = draw_camera(rng, envelope, lenses, name=f"drawn-{int(seed)}")
    grid = draw_grid(rng, camera, envelope)
    source = f"drawn from the camera envelope, seed {seed}"
    return Calibration(grid=grid, camera=camera, source=source)
