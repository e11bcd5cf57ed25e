"""``plenodepth calibrate``: calibration.json from a white image or a Raytrix calibration file."""

from __future__ import annotations

import argparse

HELP = "fit the microlens grid to a white image, or import a Raytrix calibration XML"
DESCRIPTION = """\
Write calibration.json: the microlens grid (micro-image centres, pitch, rotation, lens types) and,
with --camera, the metric optics of a camera preset.

  plenodepth calibrate WHITE_IMAGE --out calibration.json [--camera r5-like] [--pitch PX]
  plenodepth calibrate --raytrix FILE.xml --image-size W H --out calibration.json [--camera NAME]
  plenodepth calibrate --optics TARGET... --distances Z... --camera INITIAL --out camera.json
        (--natural-focal-px PX | --mla-pitch-mm P | --fix F|D|B) [--fit-distance-offset]

WHITE_IMAGE is a PNG or TIFF (8/16-bit grey, Bayer mosaic or RGB) of a uniform white scene. The fit
finds the micro-image centres to sub-pixel precision and fits a hexagonal lattice to them; lens
types cannot be seen in a white image, so the default type order is kept. A Raytrix XML carries
the grid and the lens types but no metric optics. Without --camera the optics are left empty
(stages that need metric depth will ask for them). An existing output is kept unless --force.

--optics fits the metric optics F, D, B to capture folders of textured, fronto-parallel plane
targets at known distances (metres along the optical axis, one per target, in the order given;
a folder holding capture folders is taken in sorted order). --camera is the starting guess
(preset or camera JSON). Parallax determines only two combinations of F, D and B, so one more
fact is required: the natural view's focal length (D + B) / s in pixels from a pinhole
calibration of total-focus images (--natural-focal-px, best), the physical MLA pitch
(--mla-pitch-mm, needs it to ~1e-5), or one parameter held at the guess (--fix). The result is
a camera JSON for `plenodepth import --camera`.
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
        "--out",
        help="output file (default: calibration.json; camera.json with --optics)",
    )
    parser.add_argument(
        "--camera",
        metavar="PRESET",
        help="metric optics: a preset (r5-like, r12-a) or a camera JSON",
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
    optics = parser.add_argument_group("metric optics from plane targets (--optics)")
    optics.add_argument(
        "--optics", nargs="+", metavar="TARGET", help="capture folders of plane targets"
    )
    optics.add_argument(
        "--distances", nargs="+", type=float, metavar="Z", help="target distances in metres"
    )
    optics.add_argument(
        "--natural-focal-px", type=float, metavar="PX", help="(D + B) / s from a pinhole fit"
    )
    optics.add_argument(
        "--natural-focal-sigma", type=float, default=0.5, metavar="PX",
        help="uncertainty of --natural-focal-px (default 0.5)",
    )  # fmt: skip
    optics.add_argument(
        "--mla-pitch-mm", type=float, metavar="P", help="physical microlens pitch (mm)"
    )
    optics.add_argument(
        "--fix", nargs="+", choices=("F", "D", "B"), default=(), help="hold at the guess"
    )
    optics.add_argument(
        "--fit-distance-offset", action="store_true",
        help="also fit an unknown offset of the distance reference (needs 3+ distances)",
    )  # fmt: skip
    optics.add_argument(
        "--iterations", type=int, default=4, help="measure/fit passes (default at most 4)"
    )
    parser.add_argument("--force", action="store_true", help="overwrite an existing output")


def run(args: argparse.Namespace) -> int:
    import math
    import time
    from pathlib import Path

    from ..calibration import Calibration, save_calibration
    from ..errors import PlenodepthError
    from ..io import refuse_overwrite

    if args.optics is not None:
        if args.white_image is not None or args.raytrix is not None:
            raise PlenodepthError("--optics fits the optics alone; drop WHITE_IMAGE / --raytrix")
        return _run_optics(args)
    if args.distances is not None:
        raise PlenodepthError("--distances belongs to --optics TARGET...")
    if (args.white_image is None) == (args.raytrix is None):
        raise PlenodepthError("give either a WHITE_IMAGE or --raytrix FILE.xml (exactly one)")
    out = Path(args.out or "calibration.json")
    refuse_overwrite(out, args.force)
    if out.exists() and out.is_dir():
        raise PlenodepthError(f"{out} is a folder; --out must name a file")
    from ..calibration.optics_fit import load_camera

    camera = load_camera(args.camera) if args.camera else None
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
        from ..calibration import calibrate_white_file
        from ..io import read_image

        path = Path(args.white_image)
        result, source = calibrate_white_file(
            read_image(path), path, args.pitch, args.orientation, fit_distortion=args.fit_distortion
        )
        grid = result.grid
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


def _run_optics(args: argparse.Namespace) -> int:
    """``--optics``: fit F, D, B to plane targets and write a camera JSON."""
    import time
    from pathlib import Path

    from ..calibration.optics_fit import calibrate_optics, load_camera, save_camera
    from ..capture import find_captures, load_capture
    from ..errors import PlenodepthError
    from ..io import refuse_overwrite

    out = Path(args.out or "camera.json")
    refuse_overwrite(out, args.force)
    if out.exists() and out.is_dir():
        raise PlenodepthError(f"{out} is a folder; --out must name a file")
    if args.camera is None:
        raise PlenodepthError("--optics needs --camera PRESET|camera.json as the starting guess")
    if args.distances is None:
        raise PlenodepthError("--optics needs --distances Z... (metres, one per target)")
    folders = [p for t in args.optics for p in find_captures(t)]
    if len(folders) != len(args.distances):
        listing = ", ".join(f.name for f in folders)
        raise PlenodepthError(
            f"{len(folders)} targets ({listing}) but {len(args.distances)} distances; give one "
            "distance per target, in this order"
        )
    camera0 = load_camera(args.camera)
    start = time.perf_counter()
    captures = [load_capture(f) for f in folders]
    camera0 = camera0.with_sensor(*captures[0].size)
    fit = calibrate_optics(
        captures, args.distances, camera0, max_iterations=args.iterations,
        fixed=tuple(args.fix), natural_focal_px=args.natural_focal_px,
        natural_focal_sigma_px=args.natural_focal_sigma, mla_pitch_mm=args.mla_pitch_mm,
        grid_pitch_px=captures[0].grid.pitch_px if args.mla_pitch_mm is not None else None,
        fit_distance_offset=args.fit_distance_offset,
    )  # fmt: skip
    save_camera(fit.camera, out, fit)
    cam, sig = fit.camera, fit.sigma
    print(f"plenodepth calibrate: wrote {out} ({len(fit.distances_m)} targets, "
          f"{len(fit.history)} passes, {time.perf_counter() - start:.1f} s)")  # fmt: skip
    for name, value in (("F", cam.focal_length_mm), ("D", cam.mla_distance_mm),
                        ("B", cam.sensor_distance_mm)):  # fmt: skip
        held = " (held)" if name in fit.constraints["fixed"] else f" +- {sig.get(name, 0):.4f}"
        print(f"  {name} = {value:.4f} mm{held}")
    if args.fit_distance_offset:
        print(f"  distance offset {fit.distance_offset_m * 1e3:+.2f} +- {sig['z0'] * 1e3:.2f} mm")
    for z, v, r, e in zip(fit.distances_m, fit.virtual_depths, fit.residuals_px,
                          fit.depth_rel_errors, strict=True):  # fmt: skip
        print(f"  target {z:.3f} m: v {v:.3f}, residual {r:+.4f} px, depth error {e * 100:+.2f} %")
    return 0
