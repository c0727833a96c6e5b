"""CLI subcommands; each module exposes register(subparsers)."""

from __future__ import annotations

import argparse
import math


def positive_seconds(text: str) -> float:
    """An argparse type: a finite number of seconds above zero (NaN, infinity, 0 and below refused)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of seconds, got {text!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"expected a finite number of seconds above 0, got {text!r}")
    return value


def demo_drives(text: str) -> int:
    """An argparse type for `strm demo --drives`: a whole number of at least 3 (the last drive is the test
    drive, the one before it validation, and at least one is left to train on)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number of drives, got {text!r}") from None
    if value < 3:
        raise argparse.ArgumentTypeError(f"expected at least 3 drives (the last is the test drive, the one before it "
                                         f"validation, and one is left to train on), got {text!r}")
    return value
