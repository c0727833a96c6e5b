"""The registry facade: a database of regional STRMs.

    reg = Registry(root)                      # SQLite catalog under root
    rec = reg.upload("bundle.tar.gz", aliases=["production"])
    [best, *fallbacks] = reg.resolve(48.26, 11.67)
    with reg.acquire(best.ref) as runtime:    # strm.runtime.Runtime, held for the inference
        mu = runtime.encode(fpp)

References: "name" is the served version (alias `production` if set, else `latest`),
"name@7" is version 7 (retired or not), "name@canary" is whatever that alias points at.

`resolve` and `resolve_bbox` answer from an in-process tile index over the served version
of each name: retired versions and versions no alias serves are never returned. The index
and the in-memory catalog mirror follow every change: the instance's own synchronously, and
with the Redis catalog every other instance's through pub/sub.
"""

from __future__ import annotations

import builtins
import errno
import logging
import os
import shutil
import threading
import uuid
from collections.abc import Callable, Iterable, Iterator, Sequence
from contextlib import contextmanager
from datetime import UTC, datetime
from pathlib import Path
from typing import Literal

import numpy as np

from model_registry import _faults
from model_registry import versions as V
from model_registry.cache import ModelCache
from model_registry.catalog import Catalog, RedisCatalog, SQLiteCatalog
from model_registry.catalog.redis import DEFAULT_PREFIX
from model_registry.errors import ModelNotFound, StorageFull, ValidationFailed, VersionExists
from model_registry.index import TileIndex
from model_registry.records import ChangeEvent, ModelRecord, event
from model_registry.store import ContentStore, GCReport
from model_registry.validate import UploadLimits, copy_bundle_dir, extract_archive, inspect_staged, receive_stream
from strm.bundle.errors import BundleError, STRMError
from strm.bundle.manifest import GRAPH_FILES, MANIFEST_NAME, BundleManifest, sha256_file, stored_manifest
from strm.runtime import Runtime

log = logging.getLogger(__name__)

ChangeCallback = Callable[[ChangeEvent], None]


def warm_runtime(rt: Runtime) -> None:
    """One inference through each graph on zeros, so the first real request is not the one
    paying for onnxruntime's lazy initialisation."""
    m = rt.manifest
    mu = rt.encode(np.zeros((1, 3, m.fpp.height, m.fpp.width), np.float32))
    window = np.zeros((1, m.seq_len, m.latent_dim), np.float32)
    offsets = np.zeros((1, m.seq_len), np.float32) if rt.slots else None
    out = rt.head(window, offsets)
    if offsets is not None:  # a slots-mode head
        rt.step(window[:, -1], offsets[:, -1], rt.prefix(window[:, :-1], offsets[:, :-1]))
    if m.with_recon:
        rt.decode(out.latent[:, -1])
    del mu


def _now_iso() -> str:
    return datetime.now(UTC).isoformat()


def _raise_if_disk_full(exc: OSError) -> None:
    """ENOSPC / EDQUOT while staging or storing an upload -> StorageFull (the staging is removed after)."""
    if exc.errno in (errno.ENOSPC, errno.EDQUOT):
        raise StorageFull(f"no space left on the registry's disk for this upload ({exc.strerror}); "
                          "nothing was stored") from exc


class Registry:
    def __init__(
        self,
        root: str | os.PathLike,
        catalog: Literal["sqlite", "redis"] | Catalog = "sqlite",
        redis_url: str | None = None,
        cache_budget_bytes: int = 2 << 30,
        on_change: ChangeCallback | None = None,
        *,
        redis_prefix: str = DEFAULT_PREFIX,
        sqlite_path: str | os.PathLike | None = None,
        limits: UploadLimits = UploadLimits(),
        test_inference: bool = True,
        durable: bool = True,
        runtime_threads: int = 0,
        warm_on_switch: bool = True,
        run_timeout_s: float | None = None,
    ):
        self.root = Path(root)
        self.store = ContentStore(self.root, durable=durable)
        self.limits = limits
        self.id = uuid.uuid4().hex[:12]
        self._test_inference = test_inference
        self._runtime_threads = runtime_threads
        self._run_timeout_s = run_timeout_s
        self._warm_on_switch = warm_on_switch
        self._on_change = on_change
        self._lock = threading.RLock()  # guards the mirror below and the index writes
        self._states: dict[str, V.NameState] = {}
        self._records: dict[str, dict[int, ModelRecord]] = {}
        self._manifests: dict[str, BundleManifest] = {}  # manifest sha256 -> parsed
        self.index = TileIndex()
        self.cache = ModelCache(cache_budget_bytes, self._load_runtime)
        self._catalog = self._open_catalog(catalog, redis_url, redis_prefix, sqlite_path)
        # subscribe before the first load, so no change slips between the two
        self._catalog.subscribe(self._on_remote)
        self.refresh()

    def _open_catalog(self, kind: str | Catalog, redis_url: str | None, prefix: str, sqlite_path) -> Catalog:
        if isinstance(kind, Catalog):  # opened by the caller (the tests' catalogs that lag or never listen)
            return kind
        if kind == "sqlite":
            return SQLiteCatalog(Path(sqlite_path) if sqlite_path else self.root / "catalog.sqlite")
        if kind == "redis":
            url = redis_url or os.environ.get("STRM_REDIS_URL", "redis://127.0.0.1:6379/0")
            return RedisCatalog(url, prefix=prefix)
        raise ValueError(f"catalog must be 'sqlite' or 'redis', got {kind!r}")

    # ------------------------------------------------------------------ the mirror

    def _manifest(self, row: V.VersionRow) -> BundleManifest:
        m = self._manifests.get(row.manifest_sha256)
        if m is None:
            m = self._manifests[row.manifest_sha256] = stored_manifest(row.manifest_json)
        return m

    def _build_records(self, state: V.NameState) -> dict[int, ModelRecord]:
        return {
            v: ModelRecord(state.name, v, self._manifest(row), state.aliases_of(v),
                           datetime.fromisoformat(row.created_at), row.retired,
                           self.store.bundle_path(row.manifest_sha256), row.manifest_sha256)
            for v, row in state.versions.items()
        }

    def _served(self, name: str) -> ModelRecord | None:
        state = self._states.get(name)
        version = V.served_version(state) if state else None
        return self._records[name].get(version) if version is not None else None

    def _apply(self, state: V.NameState) -> None:
        """Make `state` this instance's view of its name: mirror, index, cache."""
        name = state.name
        records = self._build_records(state)
        served_v = V.served_version(state)
        new_served = records.get(served_v) if served_v is not None else None
        old_served = self._served(name)
        if (self._warm_on_switch and new_served is not None and old_served is not None
                and new_served.ref != old_served.ref and old_served.ref in self.cache):
            # no downtime: the version that takes over is loaded before the switch
            try:
                self.cache.warm(new_served)
            except STRMError as exc:
                log.error("cannot warm %s before it takes over from %s: %s", new_served.ref, old_served.ref, exc)
        with self._lock:
            current = self._states.get(name)
            if current is not None and state.rev < current.rev:
                return  # an older state than the one applied already (threads raced): keep the newer
            old_records = self._records.get(name, {})
            if state.exists or state.hwm:
                self._states[name], self._records[name] = state, records
            else:
                self._states.pop(name, None)
                self._records.pop(name, None)
            if new_served is None:
                self.index.remove(name)
            else:
                try:
                    self.index.add(name, new_served.manifest.region_bbox.as_tuple(), new_served)
                except ValueError as exc:  # only a catalog written around the upload gate has these
                    self.index.remove(name)
                    log.error("cannot index %s: %s", new_served.ref, exc)
        for v, rec in old_records.items():  # deleted or retired: free the memory
            if v not in records or (records[v].retired and not rec.retired):
                self.cache.discard(rec.ref)
                if v not in records:
                    self._manifests.pop(rec.manifest_sha256, None)

    def refresh(self, name: str | None = None) -> None:
        """Reload from the catalog: one name, or everything."""
        if name is not None:
            self._apply(self._catalog.load(name))
            return
        states = self._catalog.load_all()
        for gone in set(self._states) - set(states):  # the catalog was wiped under us
            self._apply(V.NameState(gone, rev=self._states[gone].rev))
        for state in states.values():
            self._apply(state)

    def _on_remote(self, change: ChangeEvent) -> None:
        if change.origin == self.id:
            return  # our own change, applied when we made it
        if change.kind == "resync":
            self.refresh()
        else:
            self.refresh(change.name)
        self._notify(change)

    def _notify(self, change: ChangeEvent) -> None:
        if self._on_change is None:
            return
        try:
            self._on_change(change)
        except Exception:
            log.exception("on_change listener failed on %s", change)

    def _commit(self, name: str, fn: Callable[[V.NameState], V.NameState], change: ChangeEvent) -> V.NameState:
        state = self._catalog.transact(name, fn, change)
        self._apply(state)
        self._notify(change)
        return state

    # ------------------------------------------------------------------ lookups

    def _state_for(self, ref: V.Ref) -> V.NameState:
        state = self._states.get(ref.name)
        try:
            if state is not None:
                V.lookup(state, ref)
                return state
        except ModelNotFound:
            pass
        # not here (yet): another replica may have just made it; ask the catalog itself
        self.refresh(ref.name)
        state = self._states.get(ref.name)
        if state is None:
            raise ModelNotFound(str(ref))
        return state

    def get(self, ref: str) -> ModelRecord:
        r = V.parse_ref(ref)
        state = self._state_for(r)
        return self._records[r.name][V.lookup(state, r)]

    def list(self, name: str | None = None, include_retired: bool = False) -> list[ModelRecord]:
        with self._lock:
            names = [name] if name is not None else sorted(self._records)
            out = [rec for n in names for _, rec in sorted(self._records.get(n, {}).items())]
        return [rec for rec in out if include_retired or not rec.retired]

    def resolve(self, lat: float, lon: float) -> builtins.list[ModelRecord]:
        """The served models whose region contains the point, most specific first."""
        return self.index.resolve(lat, lon)

    def resolve_bbox(self, min_lat: float, min_lon: float, max_lat: float, max_lon: float) -> builtins.list[ModelRecord]:
        """The served models whose region overlaps the box, most specific first."""
        try:
            return self.index.resolve_bbox(min_lat, min_lon, max_lat, max_lon)
        except ValueError as exc:
            raise ValidationFailed([str(exc)], subject="bbox") from exc

    # ------------------------------------------------------------------ uploads

    def upload(self, bundle_path: str | os.PathLike, aliases: Sequence[str] = ()) -> ModelRecord:
        """Validate and register a bundle (a directory or a .tar.gz). Raises ValidationFailed
        (VersionExists for a taken version) with every reason; the store and catalog are
        then exactly as before."""
        path = Path(bundle_path)
        staging = self.store.staging("upload")
        try:
            files = staging / "bundle"
            files.mkdir()
            if path.is_dir():
                reasons = copy_bundle_dir(path, files, self.limits)
            elif path.is_file():
                reasons = extract_archive(path, files, self.limits)
            else:
                reasons = [f"{path}: no such file or directory"]
            if reasons:
                raise ValidationFailed(reasons, subject=str(path))
            _faults.point("received")
            return self._ingest(files, aliases)
        except OSError as exc:
            _raise_if_disk_full(exc)
            raise
        finally:
            shutil.rmtree(staging, ignore_errors=True)

    def upload_stream(self, chunks: Iterable[bytes], aliases: Sequence[str] = ()) -> ModelRecord:
        """upload() for a .tar.gz arriving in chunks; stops reading past the size limit."""
        staging = self.store.staging("upload")
        try:
            archive = staging / "upload.tar.gz"
            receive_stream(chunks, archive, self.limits.max_upload_bytes)
            _faults.point("received")
            files = staging / "bundle"
            files.mkdir()
            reasons = extract_archive(archive, files, self.limits)
            if reasons:
                raise ValidationFailed(reasons, subject="upload")
            archive.unlink()
            return self._ingest(files, aliases)
        except OSError as exc:
            _raise_if_disk_full(exc)
            raise
        finally:
            shutil.rmtree(staging, ignore_errors=True)

    def _ingest(self, files: Path, aliases: Sequence[str]) -> ModelRecord:
        found = inspect_staged(files, self.limits, self._test_inference)
        reasons = list(found.reasons)
        reasons += [r for a in aliases for r in V.check_alias_name(a)]
        m, sha = found.manifest, found.manifest_sha256  # sha is None only where m is
        conflicts = []
        if m is not None and sha is not None:
            conflicts = V.upload_conflicts(self._catalog.load(m.name), m.version, sha)
        subject = m.ref if m is not None else "bundle"
        if conflicts:
            raise VersionExists(conflicts + reasons, subject=subject)
        if reasons or m is None or sha is None:
            raise ValidationFailed(reasons, subject=subject)
        _faults.point("validated")
        bundle_dir, created = self.store.commit_bundle(files, sha, m.files)
        row = V.VersionRow(m.version, (files / MANIFEST_NAME).read_text(), sha, _now_iso())
        change = event("upload", m.name, self.id, version=m.version)
        try:
            self._commit(m.name, lambda s: V.add_version(s, row, aliases), change)
        except BaseException:
            if created:  # lost a race to a conflicting upload: leave the store as it was
                self.store.remove_bundle(sha)
            raise
        _faults.point("committed")
        return self.get(m.ref)

    # ------------------------------------------------------------------ versions and aliases

    def set_alias(self, name: str, alias: str, version: int) -> ModelRecord:
        """Point `alias` at `name@version`. If that changes what is served, or moves an alias
        whose model is loaded, the new version is loaded and warmed first: a corrupt artifact
        then fails here, and the alias stays where it was."""
        target = self.get(f"{name}@{int(version)}")
        if target.retired:
            raise ValidationFailed([f"{target.ref} is retired and cannot take an alias"], subject=f"alias {alias}")
        state = self._states[name]
        old_v = state.aliases.get(alias)
        serving_alias = alias == V.PRODUCTION or (alias == V.LATEST and V.PRODUCTION not in state.aliases)
        loaded_old = old_v is not None and f"{name}@{old_v}" in self.cache
        if self._warm_on_switch and old_v != target.version and (loaded_old or serving_alias):
            self.cache.warm(target)
        self._commit(name, lambda s: V.set_alias(s, alias, target.version),
                     event("alias", name, self.id, version=target.version, alias=alias))
        return self.get(target.ref)

    def remove_alias(self, name: str, alias: str) -> None:
        self.get(name)  # ModelNotFound for an unknown name
        self._commit(name, lambda s: V.remove_alias(s, alias), event("unalias", name, self.id, alias=alias))

    def retire(self, ref: str) -> ModelRecord:
        """Stop serving a version; it stays listed (include_retired) and loadable by name@version."""
        rec = self.get(ref)
        self._commit(rec.name, lambda s: V.retire(s, rec.version), event("retire", rec.name, self.id, rec.version))
        return self.get(rec.ref)

    def delete(self, ref: str) -> None:
        """Remove a version from the catalog, then its artifacts. Its number is not reused."""
        rec = self.get(ref)
        self._commit(rec.name, lambda s: V.delete(s, rec.version), event("delete", rec.name, self.id, rec.version))
        self.store.remove_bundle(rec.manifest_sha256)

    # ------------------------------------------------------------------ loaded models

    def _load_runtime(self, rec: ModelRecord) -> tuple[Runtime, int]:
        mpath = rec.artifact_dir / MANIFEST_NAME
        if not mpath.is_file():
            raise BundleError(f"{rec.ref}: the artifact {rec.artifact_dir} is missing")
        actual = sha256_file(mpath)
        if actual != rec.manifest_sha256:
            raise BundleError(f"{rec.ref}: {mpath} has sha256 {actual[:12]}..., the catalog recorded "
                              f"{rec.manifest_sha256[:12]}...; refusing a corrupt artifact")
        try:
            rt = Runtime(rec.artifact_dir, verify=True, intra_op_threads=self._runtime_threads,
                         run_timeout_s=self._run_timeout_s)
        except BundleError as exc:
            raise BundleError(f"{rec.ref}: refusing a corrupt artifact: {exc}") from exc
        warm_runtime(rt)
        # What the model holds in memory: its graphs, and its maps as loaded (the ground map's
        # normalised copy is four times its image).
        nbytes = sum((rec.artifact_dir / f).stat().st_size for f in GRAPH_FILES.values())
        nbytes += sum(m.nbytes for m in (rt.latent_map, rt.ground_map) if m is not None)
        return rt, nbytes

    @contextmanager
    def acquire(self, ref: str) -> Iterator[Runtime]:
        """The loaded model, held (never evicted) until the block exits."""
        with self.cache.hold(self.get(ref)) as runtime:
            yield runtime

    def warm(self, ref: str) -> ModelRecord:
        rec = self.get(ref)
        self.cache.warm(rec)
        return rec

    # ------------------------------------------------------------------ housekeeping

    def stats(self) -> dict:
        c = self.cache.stats()
        ix = self.index.stats()
        with self._lock:
            n_versions = sum(len(r) for r in self._records.values())
        return {**c._asdict(), "names": len(self._records), "versions": n_versions, "indexed": ix.regions,
                "index_buckets": ix.buckets, "index_zooms": list(ix.zooms), "catalog": type(self._catalog).__name__}

    def gc(self, max_age_s: float = 3600.0) -> GCReport:
        """Remove staging leftovers and bundles no catalog entry names (older than max_age_s)."""
        live = {row.manifest_sha256 for s in self._catalog.load_all().values() for row in s.versions.values()}
        return self.store.gc(live, max_age_s=max_age_s)

    def close(self) -> None:
        self._catalog.close()
        self.cache.clear()

    def __enter__(self) -> Registry:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
