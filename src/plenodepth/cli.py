"""The ``plenodepth`` command line.

Each sub-command lives in ``plenodepth.commands.<name>`` with ``HELP``, ``add_arguments(parser)``
and ``run(args) -> int``; heavy imports stay inside ``run`` so ``--help`` answers at once.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import os
import sys
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from . import __version__
from .errors import PlenodepthError

#: (command name, module) in the order ``--help`` lists them.
COMMANDS: tuple[tuple[str, str], ...] = (
    ("demo", "plenodepth.commands.demo"),
    ("calibrate", "plenodepth.commands.calibrate"),
    ("import", "plenodepth.commands.import_capture"),
    ("simulate", "plenodepth.commands.simulate"),
    ("stereo-gt", "plenodepth.commands.stereo_gt"),
    ("stacks", "plenodepth.commands.stacks"),
    ("train", "plenodepth.commands.train"),
    ("adapt", "plenodepth.commands.adapt"),
    ("predict", "plenodepth.commands.predict"),
    ("evaluate", "plenodepth.commands.evaluate"),
    ("benchmark", "plenodepth.commands.benchmark"),
)


class _Parser(argparse.ArgumentParser):
    """An argument parser whose errors are one line (usage stays in ``--help``)."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {' '.join(message.split())} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="plenodepth",
        description=(
            "Dense metric depth from one shot of a focused plenoptic (Raytrix-type) camera."
        ),
        epilog="Run 'plenodepth COMMAND --help' for the options of one command.",
    )
    parser.add_argument("--version", action="version", version=f"plenodepth {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, module_name in COMMANDS:
        module = importlib.import_module(module_name)
        p = sub.add_parser(
            name,
            help=module.HELP,
            description=getattr(module, "DESCRIPTION", module.HELP),
            formatter_class=argparse.RawDescriptionHelpFormatter,
        )
        module.add_arguments(p)
        p.set_defaults(_run=module.run)
    return parser


def _calibrate_out(args: argparse.Namespace) -> tuple[Path, str] | None:
    if getattr(args, "check", None):  # a check writes nothing
        return None
    default = "camera.json" if getattr(args, "optics", None) else "calibration.json"
    return Path(args.out or default), "file"


def _train_out(args: argparse.Namespace) -> tuple[Path, str]:
    return Path(args.out), "tree"


#: Where each command writes, and what it writes there: "dir" (an output folder plenodepth
#: owns), "file" or "tree" (a folder that may exist and receives sub-outputs). The output is
#: checked (writable, not under a file, not a device or FIFO) and locked against a second
#: writer before any work starts.
OUTPUTS: dict[str, Callable[[argparse.Namespace], tuple[Path, str] | None]] = {
    "demo": lambda a: (Path(a.out), "dir"),
    "calibrate": _calibrate_out,
    "import": lambda a: (Path(a.out), "dir"),
    "simulate": lambda a: (Path(a.out_dir), "tree"),
    "stereo-gt": lambda a: (Path(a.capture) / "depth_stereo.npy", "file"),
    "stacks": lambda a: (Path(a.out), "dir") if getattr(a, "out", None) else None,
    "train": _train_out,
    # adapt checks the folder's contents itself (--resume, --force, its own work/ state).
    "adapt": lambda a: (Path(a.out), "tree"),
    "predict": lambda a: (Path(a.out), "dir"),
    "evaluate": lambda a: (Path(a.out), "dir"),
    "benchmark": lambda a: (Path(a.out), "dir"),
}


def _guard(args: argparse.Namespace) -> contextlib.AbstractContextManager[Any]:
    """Check the command's output location and hold its lock while the command runs."""
    from .io import check_output, output_lock

    spec = OUTPUTS.get(args.command)
    target = spec(args) if spec is not None else None
    if target is None:
        return contextlib.nullcontext()
    path, kind = target
    force = bool(getattr(args, "force", False))
    exist_ok = bool(getattr(args, "resume", False)) or kind == "tree"
    if args.command == "stereo-gt" and not path.parent.is_dir():
        return contextlib.nullcontext()  # the command says the capture folder is missing
    if args.command != "stereo-gt":  # stereo-gt writes into its capture folder by design
        _refuse_output_over_input(args, path, kind)
    check_output(path, kind, force, exist_ok=exist_ok)
    if os.environ.get("RANK", "0") != "0":  # torchrun: rank 0 writes and holds the lock
        return contextlib.nullcontext()
    return output_lock(path)


#: Attributes that name a command's input files or folders.
_INPUTS = ("capture", "captures", "dataset", "raw", "calibration", "white", "model", "init",
           "xml", "layout", "root", "white_image", "raytrix", "total_focus", "virtual_depth",
           "depth", "textures", "optics")  # fmt: skip


def _refuse_output_over_input(args: argparse.Namespace, out: Path, kind: str) -> None:
    """An output must not be an input, nor a folder holding one (--force would replace it).

    A ``"tree"`` output only adds sub-folders, so there only the same path is refused.
    """
    target = Path(os.path.realpath(out))
    for name in _INPUTS:
        values = getattr(args, name, None)
        for value in values if isinstance(values, list) else [values]:
            if not isinstance(value, str):
                continue
            src = Path(os.path.realpath(value))
            if src == target or (kind != "tree" and target in src.parents):
                raise PlenodepthError(
                    f"{out} would replace the input {value}; choose an output path outside "
                    "the inputs"
                )


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return text if len(text) <= 300 else text[:297] + "..."


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "_run", None):
        parser.print_help()
        return 2
    name = f"plenodepth {args.command}"

    def one_line_warning(message, category, filename, lineno, file=None, line=None):  # noqa: ANN001, ANN202
        print(f"{name}: warning: {_one_line(Warning(message))}", file=sys.stderr)

    try:
        with warnings.catch_warnings(), _guard(args):
            warnings.showwarning = one_line_warning  # a library's warning: one line, no source
            return int(args._run(args) or 0)
    except PlenodepthError as exc:
        print(f"{name}: error: {_one_line(exc)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{name}: interrupted", file=sys.stderr)
        return 130
    except MemoryError:
        print(f"{name}: error: out of memory; the inputs ask for more than this machine has "
              "(check image size, pitch and batch size)", file=sys.stderr)  # fmt: skip
        return 2
    except RecursionError:
        print(f"{name}: error: an input is nested too deeply to read", file=sys.stderr)
        return 2
    except OSError as exc:
        if os.environ.get("PLENODEPTH_DEBUG"):
            raise
        where = f"{exc.filename}: " if getattr(exc, "filename", None) else ""
        print(f"{name}: error: {where}{exc.strerror or _one_line(exc)}", file=sys.stderr)
        return 2
    except Exception as exc:  # a bug, or an input no check caught: still one line
        if os.environ.get("PLENODEPTH_DEBUG"):
            raise
        print(f"{name}: error: unexpected {type(exc).__name__}: {_one_line(exc)} (please "
              "report it; PLENODEPTH_DEBUG=1 shows the traceback)", file=sys.stderr)  # fmt: skip
        return 70


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
