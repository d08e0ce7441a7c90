"""The ``onlinecal`` command line (PRODUCT.md).

Subcommands come from the ``onlinecal.commands`` entry-point group: each
entry point is a function ``register(subparsers)`` that adds its parser and
sets ``func``. The simulator registers ``simulate`` this way, so onlinecal
never imports sim/. Exit status: 0 success, 2 bad input (one line naming the
file and key, never a traceback).
"""

from __future__ import annotations

import argparse
import sys
from importlib.metadata import entry_points

from . import __version__
from .errors import OnlinecalError

__all__ = ["main", "build_parser"]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="onlinecal",
        description="Online kinematic self-calibration from a stereo rig watching a moving object.")
    parser.add_argument("--version", action="version", version=f"onlinecal {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for ep in sorted(entry_points(group="onlinecal.commands"), key=lambda e: e.name):
        ep.load()(sub)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except OnlinecalError as e:
        print(f"onlinecal {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
