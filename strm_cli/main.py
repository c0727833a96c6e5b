"""The `strm` command line.

Each subcommand lives in its own module under `strm_cli.commands` and exposes
`register(subparsers)`. Modules import their heavy dependencies (torch, rasterio, ...)
inside the handler, so `strm --help` stays fast and torch-free, and a command whose extra
is not installed says which one to install (`missing_extra_message`).
"""

from __future__ import annotations

import argparse
import importlib
import sys

from strm import __version__
from strm.errors import STRMError

# One line per command module; order is the order shown in --help.
COMMAND_MODULES = [
    "strm_cli.commands.smoke",
    "strm_cli.commands.export",
    "strm_cli.commands.simulate",
    "strm_cli.commands.dataset",
    "strm_cli.commands.train",
    "strm_cli.commands.tune",
    "strm_cli.commands.place",
    "strm_cli.commands.evaluate",
    "strm_cli.commands.serve",
    "strm_cli.commands.models",
    "strm_cli.commands.stream",
    "strm_cli.commands.localize",
    "strm_cli.commands.demo",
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


def remote_error_message(exc: BaseException) -> str | None:
    """A service's error answer (`strm_client.rest.RestError`) as one clear message, else None.

    strm_client is not imported here: if a command never loaded it, no RestError can occur.
    """
    rest = sys.modules.get("strm_client.rest")
    if rest is None or not isinstance(exc, rest.RestError):
        return None
    from http import HTTPStatus

    try:
        phrase = HTTPStatus(exc.status).phrase
    except ValueError:
        phrase = "error"
    body = exc.body
    if isinstance(body, dict):
        kind = body.get("error")
        text = str(body.get("message") or body.get("detail") or "")
        reasons = [str(r) for r in body.get("reasons") or ()]
        joined = "; ".join(reasons)
        if reasons and text.endswith(joined):  # "bundle failed validation: a; b" -> one reason a line
            text = text[: len(text) - len(joined)].rstrip(": ")
    else:
        kind, text, reasons = None, str(body or "").strip()[:500], []
    head = f"the service answered {exc.status} {phrase}" + (f" ({kind})" if kind else "")
    return head + (f": {text}" if text else "") + "".join(f"\n  - {r}" for r in reasons)


# Optional dependencies by import name -> the extra of the `strm` distribution that installs them.
# The serving install (the base dependencies) has none of them; `train` includes `data`.
EXTRAS = {
    "torch": "train",
    "matplotlib": "data",
    "rasterio": "data",
    "h5py": "data",
    "pynmea2": "data",
    "gpxpy": "data",
    "tqdm": "data",
    "safetensors": "data",
    "ray": "tune",
    "optuna": "tune",
    "yaml": "tune",
}


def missing_extra_message(exc: ImportError) -> str | None:
    """For an import of an optional dependency that is not installed: which extra to install, else None."""
    name = (getattr(exc, "name", None) or "").partition(".")[0]
    extra = EXTRAS.get(name)
    if not isinstance(exc, ModuleNotFoundError) or extra is None:
        return None
    more = " (it includes the 'data' extra)" if extra == "train" else ""
    return f"this command needs {name}, which is not installed: pip install 'strm[{extra}]'{more}"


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
    except Exception as exc:  # a missing extra, or a server's error: one line, not a traceback
        message = missing_extra_message(exc) if isinstance(exc, ModuleNotFoundError) else remote_error_message(exc)
        if message is None:
            raise
        print(f"strm {args.command}: error: {message}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
