"""The loaded-model cache: an LRU of strm.runtime.Runtime objects under a memory budget.

- A model is held (pinned) for the length of an inference; a held model is never evicted,
  so the budget can be overrun while everything is held. Eviction resumes on release.
- A miss loads outside the lock; concurrent misses on the same model share one load.
- The size of a model is the size of its graph files: onnxruntime keeps the initializers,
  which are nearly all of a graph's bytes, in memory once. It is an estimate, not a
  measurement (arenas and activations come on top).
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Callable, Iterator
from concurrent.futures import Future
from contextlib import contextmanager
from typing import NamedTuple

from model_registry.records import ModelRecord
from strm.runtime import Runtime

Loader = Callable[[ModelRecord], tuple[Runtime, int]]  # -> (runtime, estimated bytes)


class _Slot:
    __slots__ = ("ref", "runtime", "nbytes", "pins", "doomed")

    def __init__(self, ref: str, runtime: Runtime, nbytes: int):
        self.ref, self.runtime, self.nbytes = ref, runtime, nbytes
        self.pins = 0
        self.doomed = False  # drop on the last release (the version was deleted or retired)


class CacheStats(NamedTuple):
    loads: int
    load_failures: int
    hits: int
    misses: int
    evictions: int
    bytes: int
    budget_bytes: int
    models: int
    pinned: int


class ModelCache:
    def __init__(self, budget_bytes: int, loader: Loader):
        self.budget_bytes = int(budget_bytes)
        self._loader = loader
        self._slots: OrderedDict[str, _Slot] = OrderedDict()  # least recently used first
        self._loading: dict[str, Future] = {}
        self._lock = threading.Lock()
        self._bytes = 0
        self._loads = self._load_failures = self._hits = self._misses = self._evictions = 0

    # -- public

    @contextmanager
    def hold(self, record: ModelRecord) -> Iterator[Runtime]:
        slot = self._checkout(record, pin=True)
        try:
            yield slot.runtime
        finally:
            self._release(slot)

    def warm(self, record: ModelRecord) -> None:
        """Load (if needed) without holding: it becomes the most recently used."""
        self._checkout(record, pin=False)

    def __contains__(self, ref: str) -> bool:
        return ref in self._slots

    def refs(self) -> list[str]:
        with self._lock:
            return list(self._slots)

    def discard(self, ref: str) -> None:
        """Drop a model now, or at its last release if it is held."""
        with self._lock:
            slot = self._slots.get(ref)
            if slot is None:
                return
            if slot.pins:
                slot.doomed = True
            else:
                self._drop_locked(slot)

    def clear(self) -> None:
        with self._lock:
            for slot in list(self._slots.values()):
                if slot.pins:
                    slot.doomed = True
                else:
                    self._drop_locked(slot)

    def stats(self) -> CacheStats:
        with self._lock:
            return CacheStats(self._loads, self._load_failures, self._hits, self._misses, self._evictions,
                              self._bytes, self.budget_bytes, len(self._slots),
                              sum(1 for s in self._slots.values() if s.pins))

    # -- internals

    def _checkout(self, record: ModelRecord, pin: bool) -> _Slot:
        ref = record.ref
        while True:
            with self._lock:
                slot = self._slots.get(ref)
                if slot is not None:
                    self._hits += 1
                    self._slots.move_to_end(ref)
                    slot.pins += pin
                    return slot
                future = self._loading.get(ref)
                owner = future is None
                if future is None:
                    self._misses += 1
                    future = self._loading[ref] = Future()
            if owner:
                return self._load(record, future, pin)
            future.result()  # the owner's load: raise its error, or go round and pin the slot

    def _load(self, record: ModelRecord, future: Future, pin: bool) -> _Slot:
        ref = record.ref
        try:
            runtime, nbytes = self._loader(record)
        except BaseException as exc:
            with self._lock:
                self._load_failures += 1
                del self._loading[ref]
            future.set_exception(exc)
            raise
        with self._lock:
            slot = _Slot(ref, runtime, nbytes)
            slot.pins = int(pin)
            self._slots[ref] = slot
            self._bytes += nbytes
            self._loads += 1
            del self._loading[ref]
            self._evict_locked(keep=slot)
        future.set_result(None)
        return slot

    def _release(self, slot: _Slot) -> None:
        with self._lock:
            slot.pins -= 1
            if slot.pins == 0 and slot.doomed and self._slots.get(slot.ref) is slot:
                self._drop_locked(slot)
            self._evict_locked()

    def _evict_locked(self, keep: _Slot | None = None) -> None:
        """Evict idle models, least recently used first, until within budget."""
        if self._bytes <= self.budget_bytes:
            return
        for slot in list(self._slots.values()):
            if self._bytes <= self.budget_bytes:
                break
            if slot.pins == 0 and slot is not keep:
                self._drop_locked(slot)
                self._evictions += 1

    def _drop_locked(self, slot: _Slot) -> None:
        del self._slots[slot.ref]
        self._bytes -= slot.nbytes
