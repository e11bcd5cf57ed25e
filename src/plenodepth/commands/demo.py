"""``plenodepth demo``: the main job on the embedded default camera."""

from __future__ import annotations

import argparse

HELP = "simulate one r5-like capture and run the single-shot pipeline on it"
DESCRIPTION = """\
Simulate one capture of the default r5-like camera with a fixed seed, run the single-shot
pipeline on it (flower stacks -> Microlens Depth Network -> natural image -> relative prior ->
Theil-Sen alignment -> dense metric depth) and compare with the simulator's exact ground truth.

Not every stage has landed yet: the command says which stages it can run today.
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", default="demo_out", help="output folder (default: demo_out)")


def run(args: argparse.Namespace) -> int:
    from ..calibration import Calibration
    from ..optics import Camera

    camera = Camera.preset("r5-like")
    calib = Calibration.for_camera(camera)
    grid = calib.grid
    z = [0.3, 0.5, 1.0, 2.0]
    print("plenodepth demo: default camera 'r5-like'")
    print(
        f"  sensor {camera.width_px}x{camera.height_px} px, micro-image pitch "
        f"{camera.micro_image_pitch_px:.2f} px, {grid.n_lenses} micro-images, "
        f"{int(grid.stack_inside(23, 1).sum())} complete flower stacks"
    )
    for zi, vi in zip(z, camera.virtual_depth(z), strict=True):
        err = float(camera.depth_error_from_disparity_error(zi)) * 1e3
        print(f"  z = {zi:4.1f} m  ->  virtual depth {vi:5.2f}, 0.1 px disparity = {err:5.1f} mm")
    print("Stages available in this build: optics, microlens grid, calibration.")
    print("Planned: simulate -> flower stacks -> sparse network -> natural image -> prior -> "
          f"alignment -> dense depth written to {args.out}/")
    return 0
