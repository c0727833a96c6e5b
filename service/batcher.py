"""The micro-batcher: per-worker fair queues, and worker threads that hand whole batches to one callable.

Frames of one attachment (a stream, or one REST call: a session has one at a time, under its lease)
go to its worker (`Attachment.worker`, which changes only while none of its frames is in flight:
LocalizationCore._rehome) and keep their arrival order, so a batch that holds several frames of one
session gives exactly the fixes of one-at-a-time processing. What one principal may hold of the
queue is bounded before its frames get here (service.admission.InflightQuota).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable

from service.errors import Overloaded
from service.frames import Admitted
from service.metrics import Metrics

log = logging.getLogger("strm.service")

STOP = object()


class FairQueue:
    """One worker's queue: a FIFO lane per principal, served in fair-queueing order by each frame's
    cost (service.frames.Admitted.cost: what its model's inference takes). A frame's tag is where its
    principal's work would end were the worker shared equally: the later of now (the virtual time)
    and its lane's last tag, plus its cost; the smallest tag goes first. So a principal whose frames
    cost ten times as much gets a tenth as many through, a principal with 500 frames queued and one
    with a single frame take turns, and a lane that was idle starts at now, with no saved credit.
    A session's frames are all in one lane, so they keep their order."""

    def __init__(self):
        self._lanes: dict[str, deque] = {}  # principal -> deque of (tag, item)
        self._last: dict[str, float] = {}  # principal -> its newest tag (while its lane is not empty)
        self._now = 0.0  # the virtual time: the tag of the frame served last
        self._cond = threading.Condition()
        self._stopped = False

    def put(self, principal: str, item, cost: float = 1.0) -> None:
        with self._cond:
            tag = max(self._now, self._last.get(principal, 0.0)) + max(0.0, cost)
            self._last[principal] = tag
            self._lanes.setdefault(principal, deque()).append((tag, item))
            self._cond.notify()

    def get_from(self, principal: str):
        """The next item of `principal`'s lane, if one is queued (never waits)."""
        with self._cond:
            lane = self._lanes.get(principal)
            if not lane:
                return None
            tag, item = lane.popleft()
            self._now = max(self._now, tag)
            if not lane:
                del self._lanes[principal], self._last[principal]
            return item

    @property
    def empty(self) -> bool:
        return not self._lanes

    def stop(self) -> None:
        """What is queued is still handed out; then get() returns STOP."""
        with self._cond:
            self._stopped = True
            self._cond.notify_all()

    def get(self, timeout: float | None = None):
        """The next item in turn; None when `timeout` passes first; STOP once stopped and empty."""
        with self._cond:
            if not self._cond.wait_for(lambda: self._lanes or self._stopped, timeout):
                return None
            if not self._lanes:
                return STOP
            principal = min(self._lanes, key=lambda p: self._lanes[p][0][0])
            lane = self._lanes[principal]
            tag, item = lane.popleft()
            self._now = max(self._now, tag)
            if not lane:
                del self._lanes[principal], self._last[principal]
            return item


class Batcher:
    """Each worker thread takes up to max_batch frames, waiting at most max_wait for more while other
    streams of its own are active (`active_streams(worker)`), and passes the batch to `handle`, which
    answers every frame of it: the service.pipeline.FramePipeline, a plain attribute that its owner
    sets once there is a pipeline (before any frame is admitted)."""

    def __init__(self, handle: Callable[[list[Admitted]], None] | None, active_streams: Callable[[int], int], metrics: Metrics,
                 workers: int, max_batch: int, max_wait_s: float, max_queue: int, retry_after_s: float,
                 idle: Callable[[int], bool] | None = None, keys_on: Callable[[int], int] | None = None,
                 shared_max_batch: int | None = None):
        self.handle = handle
        # How many API keys have streams on a worker; while more than one, batches follow shared_max_batch.
        self.keys_on = keys_on
        self.shared_max_batch = shared_max_batch or max_batch
        # One short unit of work for a worker with nothing queued (service.ahead); True: there may be more.
        self.idle = idle
        self.active_streams = active_streams
        self.metrics = metrics
        self.max_batch = max_batch
        self.max_wait_s = max_wait_s
        self.max_queue = max_queue
        self.retry_after_s = retry_after_s
        # Set by the owner: whether a stage before the queue is over its budget (service.decoding).
        self.busy: Callable[[], bool] | None = None
        self._queues = [FairQueue() for _ in range(workers)]
        self._running = [False] * workers  # each worker's: whether it is running a batch (read anywhere)
        self._serving: list[frozenset[int]] = [frozenset()] * workers  # ids of the attachments in its batch
        self._local = threading.local()  # .worker on each worker's own thread
        metrics.queue_capacity.set(max_queue)
        metrics.at_capacity.set_function(lambda: 1.0 if self.at_capacity else 0.0)
        self._depth = 0
        self._refused_at = -math.inf
        self._lock = threading.Lock()
        self._threads = [
            threading.Thread(target=self._run, args=(i, q), name=f"strm-infer-{i}", daemon=True)
            for i, q in enumerate(self._queues)
        ]
        for t in self._threads:
            t.start()

    @property
    def depth(self) -> int:
        return self._depth

    @property
    def at_capacity(self) -> bool:
        """The queue is full, turned frames away for lack of room within the last retry_after_s, or the
        decoding before it is over its budget."""
        recently = time.monotonic() - self._refused_at < self.retry_after_s
        return self._depth >= self.max_queue or recently or bool(self.busy and self.busy())

    def _refuse(self, reason: str, message: str, n: int = 1) -> Overloaded:
        if reason == "queue_full":
            self._refused_at = time.monotonic()
        self.metrics.refused_frames.labels(reason).inc(n)
        return Overloaded(message, self.retry_after_s)

    def admit(self, n: int) -> None:
        """Refuse a request of n frames up front when the queue cannot take them (REST / unary)."""
        if self._depth + n > self.max_queue:
            raise self._refuse("queue_full", f"the inference queue cannot take {n} more frames ({self._depth} of "
                               f"{self.max_queue} queued)", n)

    def reserve(self) -> None:
        """Count one frame against the queue from its admission (it may still be decoding), or refuse it."""
        with self._lock:
            if self._depth >= self.max_queue:
                raise self._refuse("queue_full", f"the inference queue is full ({self.max_queue} frames)")
            self._depth += 1
        self.metrics.queue_depth.set(self._depth)

    def unreserve(self) -> None:
        """A reserved frame that never reached the queue (answered while it was decoded)."""
        self._release(1)

    def idle_workers(self) -> list[int]:
        """The workers running no batch with nothing queued, as of now: a hint (it may change at once; a
        worker counts as running from taking a batch's first frame until its after-batch work is done)."""
        return [w for w, q in enumerate(self._queues) if not self._running[w] and q.empty]

    def in_batch(self, att) -> bool:
        """Whether a batch now running holds a frame of `att` (its future may be resolved or cancelled
        while the batch still runs: only the batch's end lets go of the attachment's state)."""
        return any(id(att) in serving for serving in self._serving)

    def current_worker(self) -> int | None:
        """The worker whose thread calls this (None on any other thread)."""
        return getattr(self._local, "worker", None)

    def put(self, job: Admitted) -> None:
        """A reserved frame, into its worker's queue."""
        self._queues[job.att.worker].put(job.att.principal, job, job.cost)

    def submit(self, job: Admitted) -> None:
        self.reserve()
        self.put(job)

    def _taken(self, batch: list[Admitted]) -> None:
        self._release(len(batch))

    def _release(self, n: int) -> None:
        with self._lock:
            self._depth -= n
        self.metrics.queue_depth.set(self._depth)

    def stop(self) -> None:
        for q in self._queues:
            q.stop()
        for t in self._threads:
            t.join(timeout=10)

    def _next_batch(self, worker: int, first: Admitted, q: FairQueue) -> list[Admitted]:
        batch = [first]
        if self.keys_on is not None and self.keys_on(worker) > 1:
            # Keys share this worker: a batch is one key's frames, a few, as queued now. Another key's frame
            # (first in fair order once it comes) then waits behind one short batch, not a full one
            # that also holds the others' frames: a key's cost stays its own.
            principal = first.att.principal
            while len(batch) < min(self.max_batch, self.shared_max_batch):
                item = q.get_from(principal)
                if item is None:
                    break
                batch.append(item)
            return batch
        until = time.monotonic() + self.max_wait_s
        while len(batch) < self.max_batch:
            item = q.get(timeout=0)
            if item is None:
                # Wait only while more of this worker's streams are active than this batch serves: the
                # other workers' streams never come into this queue.
                sessions = len({id(j.att) for j in batch})
                left = until - time.monotonic()
                if left <= 0 or self.active_streams(worker) <= sessions:
                    break
                item = q.get(timeout=left)
                if item is None:
                    break
            if item is STOP:
                break
            batch.append(item)
        return batch

    def _run(self, worker: int, q: FairQueue) -> None:
        self._local.worker = worker
        idle_work = False
        while True:
            first = q.get(timeout=0 if idle_work else None)
            if first is None:  # nothing queued: a unit of idle work, then look again
                idle_work = self._idle(worker)
                continue
            if first is STOP:
                return
            self._running[worker] = True
            batch = self._next_batch(worker, first, q)
            self._serving[worker] = frozenset(id(job.att) for job in batch)
            self._taken(batch)
            self.metrics.batch_size.observe(len(batch))
            try:
                assert self.handle is not None, "frames reach a worker only once its owner has set handle"
                self.handle(batch)
            except Exception:  # `handle` answers its frames itself; this only keeps the worker alive
                log.exception("inference batch failed")
            finally:
                self._serving[worker] = frozenset()
                self._running[worker] = False
            idle_work = self.idle is not None

    def _idle(self, worker: int) -> bool:
        if self.idle is None:
            return False
        try:
            return self.idle(worker)
        except Exception:  # idle work is an optimisation: never a reason for a worker to stop
            log.exception("idle work failed")
            return False
