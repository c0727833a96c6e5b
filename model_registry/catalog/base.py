"""The interface both catalog backends implement."""

from __future__ import annotations

import json
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import replace

from model_registry.records import ChangeEvent
from model_registry.versions import NameState, VersionRow

EventCallback = Callable[[ChangeEvent], None]
Transition = Callable[[NameState], NameState]


def next_state(old: NameState, fn: Transition) -> NameState:
    """fn's new state, one revision on."""
    return replace(fn(old), rev=old.rev + 1)


def row_to_json(row: VersionRow) -> str:
    return json.dumps(row._asdict(), separators=(",", ":"))


def row_from_json(data: str) -> VersionRow:
    raw = json.loads(data)
    return VersionRow(int(raw["version"]), raw["manifest_json"], raw["manifest_sha256"], raw["created_at"],
                      bool(raw.get("retired", False)))


class Catalog(ABC):
    """Source of truth for versions and aliases. Thread-safe."""

    @abstractmethod
    def load(self, name: str) -> NameState: ...

    @abstractmethod
    def load_all(self) -> dict[str, NameState]: ...

    @abstractmethod
    def transact(self, name: str, fn: Transition, change: ChangeEvent) -> NameState:
        """Apply `fn` to the current state of `name` atomically and return the new state.
        Whatever `fn` raises propagates and nothing is written."""

    def subscribe(self, callback: EventCallback) -> None:  # noqa: B027 - optional: a local catalog has no one else
        """Call `callback` for changes made elsewhere (kind "resync": reload everything)."""

    def close(self) -> None:  # noqa: B027 - optional: nothing to release by default
        pass
