"""Versions and aliases of one name, as a pure value and pure transitions.

Both catalog backends store exactly a `NameState` per name and apply changes as
`old state -> new state` inside one transaction (SQLite `BEGIN IMMEDIATE`, Redis
`WATCH`/`MULTI`). Every rule (immutability, monotonic versions, `latest`, what retiring
does to aliases) lives here once, so the backends cannot disagree.

Rules:
- `(name, version)` is immutable. A new version must be above the name's high-water mark,
  the highest version it ever had, so a deleted version number is never reused.
- `latest` moves to each new upload. It can be moved by hand (a rollback); retiring or
  deleting its version moves it to the highest version still live.
- Any other alias (`production`, `canary`, ...) is set by hand; retiring or deleting its
  version removes it.
- The served version of a name is `production` if set, else `latest`.
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from types import MappingProxyType
from typing import NamedTuple

from model_registry.errors import ModelNotFound, ValidationFailed, VersionExists

LATEST = "latest"
PRODUCTION = "production"
# Aliases are slugs that are not all digits, so "name@7" is always a version.
# A slug that is never all digits (that would read as a version); no look-ahead, so that the OpenAPI
# schema (and pydantic's regex engine) can carry the same pattern.
ALIAS_PATTERN = r"^(?:[a-z][a-z0-9_-]*|[0-9][a-z0-9_-]*[a-z_-][a-z0-9_-]*)$"
ALIAS_MAX_LENGTH = 63
_ALIAS = re.compile(ALIAS_PATTERN)


class VersionRow(NamedTuple):
    """One registered version as the catalog stores it."""

    version: int
    manifest_json: str  # the bundle's manifest.json, byte for byte (utf-8)
    manifest_sha256: str  # names the bundle directory in the store
    created_at: str  # when it was registered, ISO 8601 UTC
    retired: bool = False


class Ref(NamedTuple):
    name: str
    version: int | None = None  # exactly one of version / alias, or neither (= served version)
    alias: str | None = None

    def __str__(self) -> str:
        if self.version is not None:
            return f"{self.name}@{self.version}"
        return f"{self.name}@{self.alias}" if self.alias else self.name


@dataclass(frozen=True)
class NameState:
    name: str
    hwm: int = 0  # highest version ever registered under this name
    rev: int = 0  # bumped by every committed change: orders states seen out of order
    versions: Mapping[int, VersionRow] = field(default_factory=dict)
    aliases: Mapping[str, int] = field(default_factory=dict)

    def __post_init__(self) -> None:
        # read-only views: a state is shared between threads and must never change in place
        object.__setattr__(self, "versions", MappingProxyType(dict(self.versions)))
        object.__setattr__(self, "aliases", MappingProxyType(dict(self.aliases)))

    @property
    def exists(self) -> bool:
        return bool(self.versions)

    def live_versions(self) -> list[int]:
        return sorted(v for v, row in self.versions.items() if not row.retired)

    def aliases_of(self, version: int) -> tuple[str, ...]:
        return tuple(sorted(a for a, v in self.aliases.items() if v == version))


def parse_ref(ref: str) -> Ref:
    """"name", "name@7" or "name@production"."""
    name, sep, tail = ref.partition("@")
    if not name or (sep and not tail):
        raise ModelNotFound(ref, f"bad model reference {ref!r}: use NAME, NAME@VERSION or NAME@ALIAS")
    if not sep:
        return Ref(name)
    if tail.isdigit():
        return Ref(name, version=int(tail))
    return Ref(name, alias=tail)


def check_alias_name(alias: str) -> list[str]:
    if not _ALIAS.match(alias) or len(alias) > ALIAS_MAX_LENGTH:
        return [f"alias {alias!r} must be a slug (lowercase letters, digits, '-', '_') and not all digits"]
    return []


def served_version(state: NameState) -> int | None:
    """The version `resolve` and a bare "name" give: production if set, else latest."""
    return state.aliases.get(PRODUCTION, state.aliases.get(LATEST))


def lookup(state: NameState, ref: Ref) -> int:
    """The version a reference names in this state; raises ModelNotFound."""
    if ref.version is not None:
        version: int | None = ref.version if ref.version in state.versions else None
    elif ref.alias is not None:
        version = state.aliases.get(ref.alias)
    else:
        version = served_version(state)
    if version is None:
        raise ModelNotFound(str(ref))
    return version


def upload_conflicts(state: NameState, version: int, manifest_sha256: str) -> list[str]:
    """Why `version` may not be added; [] when it may (or is the identical bundle again)."""
    row = state.versions.get(version)
    if row is not None:
        if row.manifest_sha256 == manifest_sha256:
            return []  # the same bundle again: the upload is idempotent
        return [f"{state.name}@{version} already exists with different content; versions are immutable"]
    if version <= state.hwm:
        return [f"version {version} of {state.name!r} must be above {state.hwm}, the highest it has had; "
                "version numbers are never reused"]
    return []


def add_version(state: NameState, row: VersionRow, aliases: Sequence[str] = ()) -> NameState:
    """Register `row` and point `latest` and `aliases` at it."""
    conflicts = upload_conflicts(state, row.version, row.manifest_sha256)
    bad_aliases = [r for a in aliases for r in check_alias_name(a)]
    if conflicts:
        raise VersionExists(conflicts + bad_aliases, subject=f"{state.name}@{row.version}")
    if bad_aliases:
        raise ValidationFailed(bad_aliases, subject=f"{state.name}@{row.version}")
    existing = state.versions.get(row.version)
    versions = dict(state.versions)
    if existing is None:
        versions[row.version] = row
    elif existing.retired:
        raise VersionExists([f"{state.name}@{row.version} is retired"], subject=f"{state.name}@{row.version}")
    new_aliases = dict(state.aliases)
    if existing is None:
        new_aliases[LATEST] = row.version
    new_aliases.update({a: row.version for a in aliases})
    return replace(state, hwm=max(state.hwm, row.version), versions=versions, aliases=new_aliases)


def set_alias(state: NameState, alias: str, version: int) -> NameState:
    reasons = check_alias_name(alias)
    row = state.versions.get(version)
    if row is None:
        raise ModelNotFound(f"{state.name}@{version}")
    if row.retired:
        reasons.append(f"{state.name}@{version} is retired and cannot take an alias")
    if reasons:
        raise ValidationFailed(reasons, subject=f"alias {state.name}@{alias}")
    return replace(state, aliases={**state.aliases, alias: version})


def remove_alias(state: NameState, alias: str) -> NameState:
    if alias == LATEST:
        raise ValidationFailed([f"{LATEST!r} cannot be removed, only moved"], subject=f"alias {state.name}@{alias}")
    if alias not in state.aliases:
        raise ModelNotFound(f"{state.name}@{alias}")
    return replace(state, aliases={a: v for a, v in state.aliases.items() if a != alias})


def _drop_aliases_of(state: NameState, version: int) -> dict[str, int]:
    """Aliases once `version` stops being live: its aliases go, `latest` falls back."""
    aliases = {a: v for a, v in state.aliases.items() if v != version}
    if state.aliases.get(LATEST) == version:
        live = [v for v in state.live_versions() if v != version]
        if live:
            aliases[LATEST] = live[-1]
    return aliases


def retire(state: NameState, version: int) -> NameState:
    row = state.versions.get(version)
    if row is None:
        raise ModelNotFound(f"{state.name}@{version}")
    if row.retired:
        return state
    versions = {**state.versions, version: row._replace(retired=True)}
    return replace(state, versions=versions, aliases=_drop_aliases_of(state, version))


def delete(state: NameState, version: int) -> NameState:
    if version not in state.versions:
        raise ModelNotFound(f"{state.name}@{version}")
    versions = {v: r for v, r in state.versions.items() if v != version}
    return replace(state, versions=versions, aliases=_drop_aliases_of(state, version))
