"""SQLite catalog: the embedded default, for one node.

Each change runs in one `BEGIN IMMEDIATE` transaction (read the name's state, apply the
transition, write the difference), so concurrent writers, threads or processes, serialise
and a killed process leaves the last committed state. SQLite has no pub/sub: changes reach
other `Registry` instances on the same file by `Registry.refresh()`. Do not put this file on
a network filesystem; replicas share the Redis catalog instead.
"""

from __future__ import annotations

import sqlite3
import threading
from pathlib import Path

from model_registry.catalog.base import Catalog, Transition, next_state
from model_registry.records import ChangeEvent
from model_registry.versions import NameState, VersionRow

_SCHEMA = """
CREATE TABLE IF NOT EXISTS names (
    name TEXT PRIMARY KEY,
    hwm INTEGER NOT NULL,                    -- highest version ever registered
    rev INTEGER NOT NULL DEFAULT 0           -- bumped by every change
);
CREATE TABLE IF NOT EXISTS versions (
    name TEXT NOT NULL REFERENCES names(name),
    version INTEGER NOT NULL,
    manifest_json TEXT NOT NULL,
    manifest_sha256 TEXT NOT NULL,
    created_at TEXT NOT NULL,
    retired INTEGER NOT NULL DEFAULT 0,
    PRIMARY KEY (name, version)
);
CREATE TABLE IF NOT EXISTS aliases (
    name TEXT NOT NULL REFERENCES names(name),
    alias TEXT NOT NULL,
    version INTEGER NOT NULL,
    PRIMARY KEY (name, alias),
    FOREIGN KEY (name, version) REFERENCES versions(name, version)
);
"""


class SQLiteCatalog(Catalog):

    def __init__(self, path: str | Path):
        self.path = Path(path)
        # autocommit mode: transactions are explicit BEGIN IMMEDIATE ... COMMIT
        self._db = sqlite3.connect(self.path, isolation_level=None, check_same_thread=False, timeout=30.0)
        self._lock = threading.Lock()
        with self._lock:
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute("PRAGMA synchronous=FULL")
            self._db.execute("PRAGMA foreign_keys=ON")
            self._db.executescript(_SCHEMA)

    def _load(self, name: str) -> NameState:
        db = self._db
        head = db.execute("SELECT hwm, rev FROM names WHERE name = ?", (name,)).fetchone()
        if head is None:
            return NameState(name)
        versions = {
            r[0]: VersionRow(r[0], r[1], r[2], r[3], bool(r[4]))
            for r in db.execute("SELECT version, manifest_json, manifest_sha256, created_at, retired "
                                "FROM versions WHERE name = ?", (name,))
        }
        aliases = dict(db.execute("SELECT alias, version FROM aliases WHERE name = ?", (name,)).fetchall())
        return NameState(name, head[0], head[1], versions, aliases)

    def load(self, name: str) -> NameState:
        with self._lock:
            return self._load(name)

    def load_all(self) -> dict[str, NameState]:
        with self._lock:
            names = [r[0] for r in self._db.execute("SELECT name FROM names ORDER BY name")]
            return {n: self._load(n) for n in names}

    def transact(self, name: str, fn: Transition, change: ChangeEvent) -> NameState:
        with self._lock:
            db = self._db
            db.execute("BEGIN IMMEDIATE")
            try:
                old = self._load(name)
                new = next_state(old, fn)
                self._write(old, new)
                db.execute("COMMIT")
            except BaseException:
                db.execute("ROLLBACK")
                raise
            return new

    def _write(self, old: NameState, new: NameState) -> None:
        db, name = self._db, new.name
        db.execute("INSERT INTO names(name, hwm, rev) VALUES (?, ?, ?) "
                   "ON CONFLICT(name) DO UPDATE SET hwm = excluded.hwm, rev = excluded.rev", (name, new.hwm, new.rev))
        # aliases first: they reference versions
        db.execute("DELETE FROM aliases WHERE name = ?", (name,))
        for version in set(old.versions) - set(new.versions):
            db.execute("DELETE FROM versions WHERE name = ? AND version = ?", (name, version))
        for version, row in new.versions.items():
            if old.versions.get(version) != row:
                db.execute("INSERT OR REPLACE INTO versions(name, version, manifest_json, manifest_sha256, created_at, "
                           "retired) VALUES (?, ?, ?, ?, ?, ?)",
                           (name, version, row.manifest_json, row.manifest_sha256, row.created_at, int(row.retired)))
        db.executemany("INSERT INTO aliases(name, alias, version) VALUES (?, ?, ?)",
                       [(name, a, v) for a, v in new.aliases.items()])

    def close(self) -> None:
        with self._lock:
            self._db.close()
