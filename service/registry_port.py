"""What the service needs from the model registry (`model_registry.Registry`), as a Protocol.

The service never indexes tiles or stores bundles itself: routing goes through
`resolve(lat, lon)` and inference through `acquire(ref)` (the registry's ref-counted LRU of
loaded `strm.runtime.Runtime`s).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from contextlib import AbstractContextManager
from typing import Any, Protocol

from strm.bundle.manifest import BundleManifest
from strm.runtime import Runtime


class ModelRecordLike(Protocol):
    """Read-only, as model_registry.ModelRecord (a frozen dataclass) is."""

    @property
    def name(self) -> str: ...
    @property
    def version(self) -> int: ...
    @property
    def manifest(self) -> BundleManifest: ...
    @property
    def aliases(self) -> Any: ...
    @property
    def created_at(self) -> Any: ...
    @property
    def retired(self) -> bool: ...
    @property
    def ref(self) -> str: ...


class RegistryPort(Protocol):
    def get(self, ref: str) -> ModelRecordLike: ...
    def resolve(self, lat: float, lon: float) -> Sequence[ModelRecordLike]: ...
    def resolve_bbox(self, min_lat: float, min_lon: float, max_lat: float, max_lon: float) -> Sequence[ModelRecordLike]: ...
    def list(self, name: str | None = None, include_retired: bool = False) -> Sequence[ModelRecordLike]: ...
    def upload_stream(self, chunks: Iterable[bytes], aliases: Sequence[str] = ()) -> ModelRecordLike: ...
    def set_alias(self, name: str, alias: str, version: int) -> Any: ...
    def delete(self, ref: str) -> Any: ...
    def acquire(self, ref: str) -> AbstractContextManager[Runtime]: ...
    def warm(self, ref: str) -> Any: ...
    def stats(self) -> Any: ...
    def close(self) -> None: ...


def open_registry(settings, on_change=None) -> RegistryPort:
    """The real registry, configured from ServiceSettings."""
    from model_registry import Registry

    return Registry(
        settings.registry_root,
        catalog=settings.registry_catalog,
        redis_url=settings.registry_redis_url or (settings.redis_url if settings.registry_catalog == "redis" else None),
        cache_budget_bytes=settings.model_cache_bytes,
        on_change=on_change,
        runtime_threads=settings.inference_threads,
        run_timeout_s=settings.inference_timeout_ms / 1000.0,
        limits=settings.upload_limits,
    )
