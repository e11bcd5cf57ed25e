"""``plenodepth predict``: dense metric depth from one capture."""

from __future__ import annotations

import argparse
from pathlib import Path

from . import _types as T

HELP = "dense metric depth from one plenoptic capture (folder or raw image)"
DESCRIPTION = """\
Run the single-shot pipeline on one capture: flower stacks -> sparse metric depth (network or
geometric) -> texture (and uncertainty) filter -> natural image -> relative prior -> robust
alignment in inverse depth -> dense metric depth.

Writes into OUT_DIR: sparse.csv (x, y, z_m, texture, kept[, uncertainty]), depth.npy (metres),
depth.png (16-bit millimetres), depth_preview.png (colour map with a scale bar),
depth_uncertainty.npy (expected relative error per pixel, --dense solver) and its preview
depth_uncertainty_preview.png,
sparse_preview.png, natural.png, points.ply (coloured point cloud, metres, camera frame) and
report.json (timings, counts, alignment, and the paper's metrics when the capture has ground
truth). Nothing is written if the run fails; an existing OUT_DIR needs --force.

examples:
  plenodepth predict data/scene_0000 --out results/scene_0000
  plenodepth predict raw.png --calibration calibration.json --white white.png --out results/x
  plenodepth predict data/scene_0000 --out r --sparse geometric --prior guided --dense align \
      --align ransac
  plenodepth predict data/scene_0000 --out r --dense-evidence fused --max-dense-uncertainty 0.1
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("capture", help="capture folder, or a raw image with --calibration")
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("--calibration", help="calibration.json for a bare raw image")
    parser.add_argument("--white", help="white image for a bare raw image (devignetting)")
    parser.add_argument(
        "--bit-depth", type=T.bit_depth, default=None, help="bit depth of a bare raw"
    )
    parser.add_argument("--sparse", default="network", choices=("network", "geometric"),
                        help="sparse depth method (geometric needs no weights)")  # fmt: skip
    parser.add_argument("--model", help="network weights (.safetensors) or a shipped network "
                        "(mdn-any, mdn-r5-like); default: the shipped one for the capture's camera")
    parser.add_argument("--texture-threshold", type=T.threshold, default=None,
                        help="texture filter threshold (default: from the model card)")  # fmt: skip
    parser.add_argument("--max-uncertainty", type=T.threshold_or_inf, default=None,
                        help="drop lenses whose predicted relative depth error exceeds this "
                             "(if the net predicts it; default: the card's; inf: off)")  # fmt: skip
    parser.add_argument("--mirror-tta", action="store_true",
                        help="also predict each lens's exact lattice mirror and combine the two "
                             "looks: fewer kept-lens errors, twice the network time "
                             "(axis-aligned lattices only)")  # fmt: skip
    parser.add_argument("--no-consensus", dest="consensus", action="store_false",
                        help="keep each lens's own network reading in sparse.csv instead of "
                             "pooling it with its agreeing neighbours")  # fmt: skip
    parser.add_argument("--prior", default="auto",
                        choices=("auto", "depth-anything", "guided", "onnx"),
                        help="relative depth prior; auto falls back to guided offline; onnx "
                             "runs an exported model (--prior-model FILE.onnx)")  # fmt: skip
    parser.add_argument("--prior-model", help="Hugging Face id or local folder of Depth "
                        "Anything; the .onnx file for --prior onnx")  # fmt: skip
    parser.add_argument("--prior-input-size", type=T.int_range(14, 4096), default=518,
                        help="Depth Anything (or dynamic-size ONNX) input size, shorter side "
                             "(the paper used 1024)")  # fmt: skip
    parser.add_argument("--prior-output", default=None,
                        choices=("relative-inverse", "relative-depth", "metric-depth",
                                 "metric-inverse"),
                        help="what the --prior onnx model outputs (default: its "
                             "plenodepth.output metadata, else relative-inverse)")  # fmt: skip
    parser.add_argument(
        "--align",
        default="theil-sen",
        choices=("theil-sen", "ransac", "huber", "sgd-huber", "lstsq", "local"),
        help="aligner of --dense align (the solver aligns a monocular prior by weighted IRLS)",
    )
    parser.add_argument("--dense", default="solver", choices=("solver", "align"),
                        help="dense stage: solver (confidence-weighted edge-aware densification "
                             "of the sparse points; a monocular prior is aligned first) or "
                             "align (the prior fitted to the kept points)")  # fmt: skip
    parser.add_argument("--dense-evidence", default="sparse", choices=("sparse", "fused"),
                        help="points the solver reads: the --sparse method's, or fused with "
                             "the other method's by their calibrated uncertainties")  # fmt: skip
    parser.add_argument("--max-dense-uncertainty", type=T.threshold_or_inf, default=None,
                        help="mask dense pixels whose expected relative error exceeds this "
                             "(e.g. 0.1; solver only; default: keep all)")  # fmt: skip
    parser.add_argument("--device", type=T.device, default="auto", help="auto, cpu, cuda ...")
    parser.add_argument("--force", action="store_true", help="overwrite an existing OUT_DIR")


def load_input(args: argparse.Namespace):  # noqa: ANN201 - Capture
    """A capture folder, or a bare raw image plus its calibration."""
    from ..calibration import load_calibration
    from ..capture import Capture, check_raw_range, load_capture
    from ..errors import CaptureError
    from ..io import read_image

    path = Path(args.capture)
    if path.is_dir():
        if args.calibration or args.white or args.bit_depth is not None:
            raise CaptureError(
                f"{path}: is a capture folder; --calibration, --white and --bit-depth apply to a "
                "bare raw image (edit the folder's capture.json instead)"
            )
        return load_capture(path)
    if not path.exists():
        raise CaptureError(f"{path}: not found")
    if not args.calibration:
        raise CaptureError(f"{path}: a bare raw image needs --calibration calibration.json")
    calibration = load_calibration(args.calibration)
    raw = read_image(path)
    white = read_image(args.white) if args.white else None
    bits = args.bit_depth or (8 if raw.dtype.itemsize == 1 else 12)
    if raw.dtype.itemsize == 1 and bits > 8:
        raise CaptureError(
            f"{path}: an 8-bit image cannot hold {bits}-bit values; drop --bit-depth"
        )
    fix = "pass the right --bit-depth" if args.bit_depth else "pass --bit-depth (default 12)"
    check_raw_range(raw, bits, str(path), fix)
    return Capture(
        raw=raw, calibration=calibration, white=white, bit_depth=bits,
        bayer_pattern="RGGB" if raw.ndim == 2 else None, path=path.parent,
    )  # fmt: skip


def run(args: argparse.Namespace) -> int:
    from ..io import check_output
    from ..pipeline import PipelineConfig, run_pipeline, write_outputs

    out = Path(args.out)
    check_output(out, "dir", args.force)  # fail before the (long) run, not after it
    # Conflicting options are a user mistake too: say so before reading any input.
    config = PipelineConfig(
        sparse=args.sparse, model=args.model, texture_threshold=args.texture_threshold,
        max_uncertainty=args.max_uncertainty, mirror_tta=args.mirror_tta,
        consensus=args.consensus, prior=args.prior,
        prior_model=args.prior_model,
        prior_input_size=args.prior_input_size, prior_output=args.prior_output,
        align=args.align, device=args.device, dense=args.dense,
        dense_evidence=args.dense_evidence,
        max_dense_uncertainty=_finite(args.max_dense_uncertainty),
    )  # fmt: skip
    if args.dense != "solver" and args.max_dense_uncertainty is not None:
        from ..errors import PlenodepthError

        raise PlenodepthError("--max-dense-uncertainty needs the solver's uncertainty: drop "
                              "--dense align")  # fmt: skip
    capture = load_input(args)
    result = run_pipeline(capture, config)
    for note in result.notes:
        print(f"note: {note}")
    write_outputs(result, capture, out, force=args.force)
    print(format_summary(result))
    print(f"wrote {out}/ (depth.npy, depth.png, depth_preview.png, points.ply, report.json)")
    return 0


def _finite(value: float | None) -> float | None:
    """``inf`` (no limit) as None."""
    return None if value is None or value == float("inf") else value


def format_summary(result) -> str:  # noqa: ANN001 - PipelineResult
    """A short text table: counts, accuracy (when ground truth exists) and stage times."""
    s = result.sparse
    lines = [
        f"sparse ({s.method}): {len(s)} lenses, {s.n_kept} kept by the "
        f"{'texture and uncertainty filters' if s.uncertainty is not None else 'texture filter'}; "
        f"prior: {result.prior_name}; alignment: {result.alignment.get('method')}"
    ]
    if result.metrics:
        lines.append(f"{'':16s} {'MARE %':>8s} {'RMSE cm':>8s} {'delta1 %':>9s} {'points':>9s}")
        for key, label in (("sparse_kept", "sparse (kept)"), ("dense", "dense")):
            m = result.metrics[key]
            lines.append(f"{label:16s} {100 * m['mare']:8.2f} {m['rmse_cm']:8.2f} "
                         f"{100 * m['delta1']:9.1f} {m['n']:9d}")  # fmt: skip
    times = ", ".join(f"{k} {v:.2f}s" for k, v in result.timings.items())
    lines.append(f"times: {times}")
    return "\n".join(lines)
