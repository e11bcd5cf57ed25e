"""The ``plenodepth`` command line.

Each sub-command lives in ``plenodepth.commands.<name>`` with ``HELP``, ``add_arguments(parser)``
and ``run(args) -> int``; heavy imports stay inside ``run`` so ``--help`` answers at once.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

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
    ("predict", "plenodepth.commands.predict"),
    ("evaluate", "plenodepth.commands.evaluate"),
    ("benchmark", "plenodepth.commands.benchmark"),
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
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


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "_run", None):
        parser.print_help()
        return 2
    try:
        return int(args._run(args) or 0)
    except PlenodepthError as exc:
        print(f"plenodepth {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"plenodepth {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
