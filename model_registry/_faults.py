"""Named crash points on the upload path, for tests that `kill -9` a process at each one.

Production code calls `point(stage)`, a no-op unless a test process installed a hook.
"""

from __future__ import annotations

from collections.abc import Callable

_hook: Callable[[str], None] | None = None

STAGES = ("streaming", "received", "validated", "objects", "bundle", "committed")


def set_hook(hook: Callable[[str], None] | None) -> None:
    global _hook
    _hook = hook


def point(stage: str) -> None:
    if _hook is not None:
        _hook(stage)
