"""Progress bars: tqdm, drawn only on a terminal (a log file gets the summary lines, not redraws)."""

from __future__ import annotations

from typing import Any


def progress_bar(iterable: Any = None, *, enabled: bool = True, **kwargs: Any):
    """tqdm over `iterable`; `enabled=False` hides it, and so does a stderr that is not a TTY."""
    from tqdm import tqdm

    return tqdm(iterable, disable=None if enabled else True, **kwargs)
