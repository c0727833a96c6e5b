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
from strm.bundle.errors import STRMError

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
    parser.add_argument("--debug", action="store_true", help="show the traceback of an error instead of one line")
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


# What to do about a service's refusal, by its gRPC status name (and a phrase of its message).
HINTS = (
    ("UNAUTHENTICATED", "", "give an API key: --api-key KEY, or export STRM_API_KEY=KEY"),
    ("INVALID_ARGUMENT", "to choose among", "say where the drive starts (--prior LAT,LON) or which model (--model NAME)"),
    ("UNAVAILABLE", "", "is `strm serve` running at --server? (REST :8080, gRPC :50051)"),
)


def one_line(exc: BaseException) -> str:
    """Any error of a command as one line a person can act on."""
    message = missing_extra_message(exc) if isinstance(exc, ModuleNotFoundError) else remote_error_message(exc)
    if message is not None:
        body = getattr(exc, "body", None)
        rpc = body.get("rpc") if isinstance(body, dict) else None
        hint = next((h for c, phrase, h in HINTS if c == rpc and phrase in message), None)
        return " ".join(message.split()) + (f" ({hint})" if hint else "")
    code = getattr(exc, "code", None)
    code = code() if callable(code) else code  # grpc.RpcError.code() or strm_client's StreamError.code
    name = getattr(code, "name", code) if code is not None else None
    details_of = getattr(exc, "details", None)  # grpc.RpcError.details()
    details = details_of() if callable(details_of) else str(exc)
    text = " ".join(str(details).split()) or type(exc).__name__
    if isinstance(name, str):
        hint = next((h for c, phrase, h in HINTS if c == name and phrase in text), None)
        if name not in text:
            text = f"{name}: {text}"
        return text + (f" ({hint})" if hint else "")
    if isinstance(exc, (OSError, ValueError)):  # our own messages name the file or setting
        return text
    return f"{text} ({type(exc).__name__}; --debug shows the traceback)"


def _let_helper_threads_finish(budget_s: float = 1.0) -> None:
    """A failed call may leave grpc's request thread a moment of work: a daemon thread still running
    Python when the interpreter exits is torn down mid-call (and can abort the process), so give them
    up to budget_s to end."""
    import threading
    import time

    until = time.monotonic() + budget_s
    for thread in threading.enumerate():
        if thread is not threading.current_thread() and thread.daemon:
            thread.join(max(0.0, until - time.monotonic()))


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "handler", None):
        parser.print_help()
        return 2
    try:
        return int(args.handler(args) or 0)
    except KeyboardInterrupt:
        return 130
    except Exception as exc:  # one line that says what to do, not a traceback (--debug: the traceback)
        if args.debug:
            raise
        message = str(exc) if isinstance(exc, STRMError) else one_line(exc)
        print(f"strm {args.command}: error: {message}", file=sys.stderr)
        _let_helper_threads_finish()
        return 1


if __name__ == "__main__":
    sys.exit(main())
