"""The `strm` command line.

Each subcommand lives in its own module under `strm.commands` and exposes
`register(subparsers)`. Modules import their heavy dependencies (torch, rasterio, ...)
inside the handler, so `strm --help` stays fast and torch-free.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from strm import __version__
from strm.errors import STRMError

# One line per command module; order is the order shown in --help.
COMMAND_MODULES = [
    "strm.commands.smoke",
    "strm.commands.export",
    "strm.commands.simulate",
    "strm.commands.dataset",
    "strm.commands.train",
    "strm.commands.evaluate",
    "strm.commands.serve",
    "strm.commands.models",
    "strm.commands.stream",
    "strm.commands.localize",
    "strm.commands.demo",
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="strm",
        description="Spatial Temporal Reasoning Models: vision-only localisation service and toolkit.",
    )
    parser.add_argument("--version", action="version", version=f"strm {__version__}")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for module_name in COMMAND_MODULES:
        importlib.import_module(module_name).register(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "handler", None):
        parser.print_help()
        return 2
    try:
        return int(args.handler(args) or 0)
    except STRMError as exc:
        print(f"strm {args.command}: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
