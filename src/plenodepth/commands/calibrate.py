"""``plenodepth calibrate``: calibration.json from a white image or a Raytrix calibration file."""

from __future__ import annotations

import argparse

HELP = "fit the microlens grid to a white image, or import a Raytrix calibration XML"
DESCRIPTION = """\
Write calibration.json: the microlens grid (micro-image centres, pitch, rotation, lens types) and,
with --camera, the metric optics of a camera preset.

  plenodepth calibrate WHITE_IMAGE --out calibration.json [--camera r5-like] [--pitch PX]
  plenodepth calibrate --raytrix FILE.xml --image-size W H --out calibration.json [--camera NAME]

WHITE_IMAGE is a PNG or TIFF (8/16-bit grey, Bayer mosaic or RGB) of a uniform white scene. The fit
finds the micro-image centres to sub-pixel precision and fits a hexagonal lattice to them; lens
types cannot be seen in a white image, so the default type order is kept. A Raytrix XML carries
the grid and the lens types but no metric optics. Without --camera the optics are left empty
(stages that need metric depth will ask for them). An existing output is kept unless --force.
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "white_image",
        nargs="?",
        metavar="WHITE_IMAGE",
        help="white image (PNG/TIFF) to fit the grid to",
    )
    parser.add_argument(
        "--raytrix",
        metavar="FILE.xml",
        help="import a Raytrix <RayCalibData> calibration file instead",
    )
    parser.add_argument(
        "--image-size",
        nargs=2,
        type=int,
        metavar=("W", "H"),
        help="raw image size for --raytrix (default: the camera's sensor size)",
    )
    parser.add_argument(
        "--out", default="calibration.json", help="output file (default: calibration.json)"
    )
    parser.add_argument(
        "--camera", metavar="PRESET", help="camera preset for the metric optics (r5-like, r12-a)"
    )
    parser.add_argument(
        "--pitch",
        type=float,
        metavar="PX",
        help="micro-image pitch hint in pixels (white image only)",
    )
    parser.add_argument(
        "--orientation",
        choices=("rows", "columns"),
        help="lattice orientation hint (white image only)",
    )
    parser.add_argument(
        "--fit-distortion",
        action="store_true",
        help="also fit radial lattice distortion k1, k2 (white image only)",
    )
    parser.add_argument("--force", action="store_true", help="overwrite an existing output")


def run(args: argparse.Namespace) -> int:
    import math
    import time
    from pathlib import Path

    from ..calibration import Calibration, save_calibration
    from ..errors import CalibrationError, PlenodepthError
    from ..io import refuse_overwrite
    from ..optics import Camera

    if (args.white_image is None) == (args.raytrix is None):
        raise PlenodepthError("give either a WHITE_IMAGE or --raytrix FILE.xml (exactly one)")
    out = Path(args.out)
    refuse_overwrite(out, args.force)
    if out.exists() and out.is_dir():
        raise PlenodepthError(f"{out} is a folder; --out must name a file")
    camera = Camera.preset(args.camera) if args.camera else None
    start = time.perf_counter()

    if args.raytrix is not None:
        if args.pitch is not None or args.orientation is not None or args.fit_distortion:
            raise PlenodepthError(
                "--pitch, --orientation and --fit-distortion apply to white images, not --raytrix"
            )
        from ..calibration import read_raytrix_calibration

        if args.image_size is not None:
            size = (int(args.image_size[0]), int(args.image_size[1]))
        elif camera is not None:
            size = camera.sensor_px
        else:
            raise PlenodepthError("--raytrix needs --image-size W H (or --camera for its sensor)")
        raytrix = read_raytrix_calibration(args.raytrix, size)
        grid = raytrix.grid
        source = f"raytrix xml {Path(args.raytrix).name}"
        fit_line = "fit RMS n/a (vendor calibration)"
        n_found = ""
    else:
        if args.image_size is not None:
            raise PlenodepthError("--image-size applies to --raytrix; a white image has its own")
        from ..calibration import calibrate_white_image
        from ..io import read_image

        path = Path(args.white_image)
        image = read_image(path)
        try:
            result = calibrate_white_image(
                image, args.pitch, args.orientation, fit_distortion=args.fit_distortion
            )
        except CalibrationError as exc:
            raise CalibrationError(f"{path}: {exc}") from None
        grid = result.grid
        source = (
            f"white image {path.name} (fit RMS {result.fit_rms_px:.4f} px over "
            f"{result.n_used} of {result.n_detected} micro-images)"
        )
        fit_line = f"fit RMS {result.fit_rms_px:.4f} px"
        n_found = f", {result.n_detected} detected, {result.n_used} used in the fit"

    if camera is not None:
        camera = camera.with_sensor(*grid.image_size)
    save_calibration(Calibration(grid=grid, camera=camera, source=source), out)
    elapsed = time.perf_counter() - start
    w, h = grid.image_size
    print(f"plenodepth calibrate: wrote {out} ({source})")
    print(
        f"  {w}x{h} px, pitch {grid.pitch_px:.4f} px, rotation {grid.rotation_rad:+.3e} rad "
        f"({math.degrees(grid.rotation_rad):+.4f} deg), orientation {grid.orientation}, "
        f"type map {list(grid.type_map)}"
    )
    if grid.has_distortion:
        print(
            f"  radial distortion k1 {grid.distortion[0]:+.4e} px^-2, k2 {grid.distortion[1]:+.4e}"
            " px^-4 about the image centre"
        )
    print(
        f"  {grid.n_lenses} micro-image centres on the image{n_found}; {fit_line}; {elapsed:.2f} s"
    )
    if camera is None:
        print("  camera optics: none (pass --camera PRESET to add metric optics)")
    elif abs(camera.micro_image_pitch_px / grid.pitch_px - 1.0) > 0.02:
        print(
            f"  note: camera {camera.name!r} predicts a pitch of {camera.micro_image_pitch_px:.2f}"
            f" px; the calibrated grid has {grid.pitch_px:.2f} px"
        )
    return 0
