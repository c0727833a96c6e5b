"""Catalog backends: where (name, version) -> bundle, aliases and retirement are recorded.

Both store one `NameState` per name and change it only through `transact(name, fn, event)`,
which applies the pure transition `fn` atomically. `SQLiteCatalog` is the embedded default
for one node; `RedisCatalog` is shared by replicas and announces every change on pub/sub.
"""

from model_registry.catalog.base import Catalog, EventCallback
from model_registry.catalog.redis import RedisCatalog
from model_registry.catalog.sqlite import SQLiteCatalog

__all__ = ["Catalog", "EventCallback", "RedisCatalog", "SQLiteCatalog"]
