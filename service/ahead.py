"""Work for an idle inference worker: each slots-mode stream's next prefix, built beforehand.

A slots-mode head rebuilds its prefix over every slot when the grid advances (once per interval),
on the frame that crosses: at batch one, three times the cost of a step. The next cell's slots but
its newest are known an interval earlier, so a worker with nothing queued builds their prefix then
(strm.runtime.stream.build_ahead, one prefix call), and the crossing frame pays one step call for
the new slot. A worker whose batches hold several streams builds nothing ahead: it is rarely idle,
a unit of idle work would hold up its next batch, and its crossings batch their prefixes as before.

Only the worker that serves a stream touches its buffer here, and a stream is forgotten (under that
worker's lock) before its session can be attached anywhere else, or moves to another worker (`moved`).
"""

from __future__ import annotations

import logging
import threading
from collections import OrderedDict
from collections.abc import Callable

from service.frames import Admitted, Attachment
from service.registry_port import RegistryPort
from strm.bundle.errors import STRMError
from strm.runtime.slots import SlotBuffer
from strm.runtime.stream import build_ahead

log = logging.getLogger("strm.service")


class AheadBuilder:
    def __init__(self, workers: int, registry: Callable[[], RegistryPort | None]):
        self._registry = registry
        # per worker, the streams whose buffers changed since their next prefix was last complete
        self._dirty: list[OrderedDict[int, Attachment]] = [OrderedDict() for _ in range(workers)]
        self._locks = [threading.Lock() for _ in range(workers)]

    def touched(self, batch: list[Admitted], worker: int) -> None:
        """The stream of a batch `worker` just ran (on its thread). Only a batch of one stream's frames
        counts: a worker whose batches hold several streams has no idle time to give, and its crossings
        batch their prefixes anyway, so it stops building ahead."""
        if not batch:
            return
        att = batch[0].att
        with self._locks[worker]:
            dirty = self._dirty[worker]
            if any(job.att is not att for job in batch):
                dirty.clear()
            elif att.stream and not att.lost and att.worker == worker:  # not moved away since (`moved`)
                dirty[id(att)] = att

    def pending(self, worker: int) -> list[Attachment]:
        """The streams `worker` would build ahead for, in the order it would (a copy)."""
        with self._locks[worker]:
            return list(self._dirty[worker].values())

    def moved(self, att: Attachment, worker: int) -> bool:
        """Send the stream's frames to `worker` from now on (it has none in flight): once this returns
        True, its old worker's idle work no longer touches its buffer; the prefix built ahead for it is
        kept. False, and nothing changes, while the old worker is building a prefix: the caller (the
        event loop) must not wait for that."""
        old = att.worker
        lock = self._locks[old]
        if not lock.acquire(blocking=False):
            return False
        try:
            was = self._dirty[old].pop(id(att), None)
            att.worker = worker
        finally:
            lock.release()
        if was is not None:
            with self._locks[worker]:
                self._dirty[worker][id(att)] = att
        return True

    def detached(self, att: Attachment) -> None:
        """The stream ended: once this returns, no idle work touches its buffer, and the prefix built
        ahead for it (as large as its cache) is let go."""
        with self._locks[att.worker]:
            self._dirty[att.worker].pop(id(att), None)
            if isinstance(att.state.buffer, SlotBuffer):
                att.state.buffer.drop_ahead()

    def work(self, worker: int) -> bool:
        """One stream's next prefix; False when there is nothing left to build."""
        registry = self._registry()
        if registry is None:
            return False
        with self._locks[worker]:
            dirty = self._dirty[worker]
            while dirty:
                key, att = next(iter(dirty.items()))
                state = att.state
                try:
                    if state.buffer is not None and state.model_ref:
                        with registry.acquire(state.model_ref) as runtime:
                            if build_ahead(runtime, state.buffer):
                                return True
                except STRMError as exc:  # the model left the registry: its next frame will say so
                    log.debug("no prefix ahead for session %s: %s", att.session_id, exc)
                dirty.pop(key, None)
            return False
