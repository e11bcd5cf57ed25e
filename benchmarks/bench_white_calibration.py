"""White-image grid fit on an R12-size (4080 x 3068) rendered white image: accuracy and time.

Renders a white image of a known grid (pitch 23.31 px, discs of radius 10.9 px, cos^4 vignetting to
30 % in the corners, Gaussian noise 2 % of full scale, 16-bit) and prints one JSON line: fit time
(best and median of ``--repeats`` runs; rendering is not timed), pitch and rotation error, RMS and
max error of every lens centre of the fitted grid against the truth, RMS of the detections, the
fit's own residual RMS and lens counts.

    python benchmarks/bench_white_calibration.py [--cat-eye 4] [--k1 2e-9 --fit-distortion]
        [--repeats 3] [--threads 2]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time

import numpy as np


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--width", type=int, default=4080)
    parser.add_argument("--height", type=int, default=3068)
    parser.add_argument("--pitch", type=float, default=23.31)
    parser.add_argument("--radius", type=float, default=10.9)
    parser.add_argument("--rotation", type=float, default=-1.5e-5, help="grid rotation (rad)")
    parser.add_argument("--orientation", choices=("rows", "columns"), default="rows")
    parser.add_argument("--vignetting", type=float, default=0.7)
    parser.add_argument("--noise", type=float, default=0.02)
    parser.add_argument("--cat-eye", type=float, default=0.0, help="cat's-eye cut (px, corners)")
    parser.add_argument("--k1", type=float, default=0.0, help="truth radial distortion (px^-2)")
    parser.add_argument("--fit-distortion", action="store_true", help="fit k1, k2 as well")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=None, help="cv2 threads (default: all)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    import cv2

    from plenodepth.calibration import calibrate_white_image, synthetic_white_image
    from plenodepth.grid import MicrolensGrid, hex_round

    if args.threads is not None:
        cv2.setNumThreads(args.threads)
    w, h = args.width, args.height
    truth = MicrolensGrid(
        image_size=(w, h),
        pitch_px=args.pitch,
        reference_px=((w - 1) / 2 - 3.42, (h - 1) / 2 - 6.08),
        rotation_rad=args.rotation,
        orientation=args.orientation,
        distortion=(args.k1, 0.0),
    )
    t0 = time.perf_counter()
    img = synthetic_white_image(
        truth, args.radius, args.vignetting, args.noise, args.seed, cat_eye=args.cat_eye
    )
    image = np.round(img * 65535).astype(np.uint16)
    render_s = time.perf_counter() - t0

    times = []
    for _ in range(max(1, args.repeats)):
        t0 = time.perf_counter()
        res = calibrate_white_image(image, fit_distortion=args.fit_distortion)
        times.append(time.perf_counter() - t0)
    fit = res.grid
    origin = hex_round(truth.xy_to_axial(np.asarray(fit.reference_px)[None]))[0]
    centre_err = np.linalg.norm(fit.axial_to_xy(truth.axial - origin) - truth.centres, axis=1)
    true_axial = hex_round(truth.xy_to_axial(res.detections))
    det_err = np.linalg.norm(res.detections - truth.axial_to_xy(true_axial), axis=1)
    print(
        json.dumps(
            {
                "bench": "white_calibration",
                "image": [w, h],
                "pitch_px": args.pitch,
                "rotation_rad": args.rotation,
                "orientation": args.orientation,
                "vignetting": args.vignetting,
                "noise_sigma": args.noise,
                "cat_eye_px": args.cat_eye,
                "k1_truth": args.k1,
                "fit_distortion": args.fit_distortion,
                "k1_fit": res.grid.distortion[0],
                "fit_s_best": round(min(times), 3),
                "fit_s_median": round(statistics.median(times), 3),
                "render_s": round(render_s, 2),
                "pitch_error_px": fit.pitch_px - truth.pitch_px,
                "rotation_error_rad": fit.rotation_rad - truth.rotation_rad,
                "orientation_ok": fit.orientation == truth.orientation,
                "centre_rms_px": float(np.sqrt(np.mean(centre_err**2))),
                "centre_max_px": float(centre_err.max()),
                "detection_rms_px": float(np.sqrt(np.mean(det_err[res.inliers] ** 2))),
                "fit_rms_px": res.fit_rms_px,
                "lenses_truth": truth.n_lenses,
                "lenses_detected": res.n_detected,
                "lenses_used": res.n_used,
                "cpu_count": os.cpu_count(),
                "cv2_threads": cv2.getNumThreads(),
                "machine": platform.machine(),
            }
        )
    )


if __name__ == "__main__":
    main()
