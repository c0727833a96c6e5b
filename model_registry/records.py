"""What the registry hands out: model records and change events."""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Literal, NamedTuple

from strm.bundle.manifest import BundleManifest

ChangeKind = Literal["upload", "alias", "unalias", "retire", "delete", "resync"]


@dataclass(frozen=True, slots=True, repr=False)
class ModelRecord:
    """One registered version. `created_at` is when it was registered; the export time is
    `manifest.created_at`."""

    name: str
    version: int
    manifest: BundleManifest
    aliases: tuple[str, ...]
    created_at: datetime
    retired: bool
    artifact_dir: Path  # a complete bundle directory, loadable by strm.runtime.Runtime
    manifest_sha256: str

    @property
    def ref(self) -> str:
        return f"{self.name}@{self.version}"

    def __repr__(self) -> str:
        flags = " retired" if self.retired else ""
        return f"ModelRecord({self.ref} aliases={list(self.aliases)}{flags})"

    def summary(self) -> dict:
        """JSON-ready: what `strm models list` and the service's listing show."""
        m = self.manifest
        return {
            "ref": self.ref, "name": self.name, "version": self.version, "aliases": list(self.aliases),
            "retired": self.retired, "created_at": self.created_at.isoformat(), "arch": m.arch,
            "region_bbox": list(m.region_bbox.as_tuple()), "seq_len": m.seq_len,
            "frame_interval_s": m.frame_interval_s, "with_recon": m.with_recon,
            "metrics": m.metrics.model_dump(), "manifest_sha256": self.manifest_sha256,
            "artifact_dir": str(self.artifact_dir),
        }


class ChangeEvent(NamedTuple):
    """A catalog change, for `on_change`. `local` is True in the instance that made it."""

    kind: ChangeKind
    name: str
    version: int | None = None
    alias: str | None = None
    origin: str = ""  # the id of the Registry instance that made the change
    at: float = 0.0  # unix time
    local: bool = True

    def to_json(self) -> str:
        return json.dumps({k: v for k, v in self._asdict().items() if k != "local"})

    @classmethod
    def from_json(cls, data: str | bytes) -> ChangeEvent:
        raw = json.loads(data)
        return cls(kind=raw["kind"], name=raw["name"], version=raw.get("version"), alias=raw.get("alias"),
                   origin=raw.get("origin", ""), at=float(raw.get("at", 0.0)), local=False)


def event(kind: ChangeKind, name: str, origin: str, version: int | None = None, alias: str | None = None) -> ChangeEvent:
    return ChangeEvent(kind, name, version, alias, origin, time.time(), True)
