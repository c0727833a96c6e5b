"""A database of regional STRMs: bundles, versions, validation, storage, tile index, cache.

    from model_registry import Registry, ModelRecord
    reg = Registry("/srv/strm-registry")                       # SQLite catalog
    reg = Registry(root, catalog="redis", redis_url=url)      # shared by replicas

Dependencies point one way: strm <- model_registry <- service. The bundle manifest itself
is `strm.bundle.manifest.BundleManifest`; see docs/bundle-format.md.
"""

from pathlib import Path

from model_registry.cache import CacheStats, ModelCache
from model_registry.errors import ModelNotFound, ValidationFailed, VersionExists
from model_registry.index import TileIndex
from model_registry.records import ChangeEvent, ModelRecord
from model_registry.registry import Registry
from model_registry.store import ContentStore, GCReport
from model_registry.validate import UploadLimits
from model_registry.versions import LATEST, PRODUCTION, parse_ref
from strm.bundle.errors import BundleError
from strm.bundle.manifest import BundleManifest

# The one default registry location: `strm models` and `strm serve` both use it (or STRM_REGISTRY_ROOT).
DEFAULT_REGISTRY_ROOT = Path(".strm-registry")

__all__ = [
    "DEFAULT_REGISTRY_ROOT", "LATEST", "PRODUCTION", "BundleError", "BundleManifest", "CacheStats", "ChangeEvent",
    "ContentStore", "GCReport",
    "ModelCache", "ModelNotFound", "ModelRecord", "Registry", "TileIndex", "UploadLimits",
    "ValidationFailed", "VersionExists", "parse_ref",
]
