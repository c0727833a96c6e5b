"""Unit tests of service/batcher.py: the per-worker batcher, its idle work, and the fair queue by cost."""

from __future__ import annotations

import threading
import time
from types import SimpleNamespace

import pytest

pytestmark = pytest.mark.service  # the batcher's worker threads


def test_a_worker_waits_for_its_own_streams_only():
    """Two workers: worker 0 serves one stream, worker 1 fifty. A frame of worker 0's stream goes at
    once; waiting max_wait for frames that only ever queue at worker 1 would hold it 30 s."""
    from service.batcher import Batcher
    from service.metrics import Metrics

    handled = []
    done = threading.Event()

    def handle(batch):
        handled.append(list(batch))
        done.set()

    streams = [1, 50]
    batcher = Batcher(handle, lambda worker: streams[worker], Metrics(), workers=2, max_batch=32, max_wait_s=30.0,
                      max_queue=100, retry_after_s=1.0)
    try:
        job = SimpleNamespace(att=SimpleNamespace(worker=0, principal="fleet"), cost=1.0)
        batcher.submit(job)
        assert done.wait(10.0), "the lone stream's frame waited for other workers' streams"
        assert handled == [[job]] and batcher.depth == 0
    finally:
        batcher.stop()


def test_a_worker_does_idle_work_only_while_nothing_is_queued_and_stops_when_there_is_none():
    from service.batcher import Batcher
    from service.metrics import Metrics

    events = []
    lock = threading.Lock()
    units_left = [5]
    first_unit, second_batch = threading.Event(), threading.Event()

    def handle(batch):
        with lock:
            events.append("batch")
        if len([e for e in events if e == "batch"]) == 2:
            second_batch.set()

    def idle(worker):
        assert worker == 0
        with lock:
            if units_left[0] == 0:
                events.append("none")
                return False
            units_left[0] -= 1
            events.append("unit")
        first_unit.set()
        time.sleep(0.01)
        return True

    batcher = Batcher(handle, lambda worker: 1, Metrics(), workers=1, max_batch=8, max_wait_s=0.0, max_queue=100,
                      retry_after_s=1.0, idle=idle)
    try:

        def job():
            return SimpleNamespace(att=SimpleNamespace(worker=0, principal="fleet"), cost=1.0)

        time.sleep(0.05)
        assert events == [], "idle work before any frame"
        batcher.submit(job())
        assert first_unit.wait(5.0)
        batcher.submit(job())  # a frame arriving amid idle work is served after the unit in hand
        assert second_batch.wait(5.0)
        time.sleep(0.2)
        with lock:
            seen = list(events)
        # idle units only after a batch; the second frame between units; then units until none is left, and the
        # worker blocks: exactly one "none" after each run of units
        assert seen[0] == "batch" and seen.count("batch") == 2 and seen.count("unit") == 5, seen
        second = seen.index("batch", 1)
        assert 1 <= seen[1:second].count("unit") <= 2 and "none" not in seen[:second], seen
        assert seen[-1] == "none" and seen.count("none") == 1, seen
    finally:
        batcher.stop()


def test_the_fair_queue_charges_each_frame_its_cost_and_keeps_no_credit_for_an_idle_lane():
    from service.batcher import FairQueue

    q = FairQueue()
    for i in range(5):
        q.put("costly", ("costly", i), cost=10.0)
    for i in range(20):
        q.put("cheap", ("cheap", i), cost=1.0)
    served = [q.get(timeout=0) for _ in range(11)]
    # ten cheap frames for one costly one, and each lane in its own order
    assert [who for who, _ in served] == ["cheap"] * 9 + ["costly", "cheap"]
    assert [i for who, i in served if who == "cheap"] == list(range(10))
    while q.get(timeout=0) is not None:  # drain
        pass
    for i in range(3):
        q.put("costly", ("costly", i), cost=10.0)
    assert q.get(timeout=0) == ("costly", 0)
    q.put("late", ("late", 0), cost=1.0)  # idle until now: it starts at the current virtual time
    assert q.get(timeout=0) == ("late", 0)


def test_keys_sharing_a_worker_get_short_batches_of_their_own_frames():
    """Two keys stream on one worker: each batch holds one key's frames, at most shared_max_batch, so
    the other key's frame (first in fair order when it comes) waits behind one short batch. With one
    key alone on the worker, batches fill up to max_batch as before."""
    from service.batcher import Batcher
    from service.metrics import Metrics

    handled: list[list] = []
    release = threading.Event()
    started = threading.Event()

    def handle(batch):
        handled.append([job.att.principal for job in batch])
        started.set()
        release.wait(10.0)

    keys = [2]
    batcher = Batcher(handle, lambda worker: 3, Metrics(), workers=1, max_batch=32, max_wait_s=0.0, max_queue=100,
                      retry_after_s=1.0, keys_on=lambda worker: keys[0], shared_max_batch=3)

    def job(who):
        return SimpleNamespace(att=SimpleNamespace(worker=0, principal=who), cost=1.0)

    try:
        batcher.submit(job("a"))  # held in handle: the worker is busy while the rest queue
        assert started.wait(5.0)
        for _ in range(7):
            batcher.submit(job("a"))
        batcher.submit(job("b"))
        release.set()
        deadline = time.monotonic() + 10.0
        while sum(map(len, handled)) < 9 and time.monotonic() < deadline:
            time.sleep(0.01)
        # b's frame ties with a's next (fair tags: a's lane was served up to now) and comes after one short batch
        assert handled == [["a"], ["a", "a", "a"], ["b"], ["a", "a", "a"], ["a"]]
        handled.clear()
        keys[0] = 1  # one key alone: a full batch again
        release.clear()
        started.clear()
        batcher.submit(job("a"))
        assert started.wait(5.0)
        for _ in range(7):
            batcher.submit(job("a"))
        release.set()
        deadline = time.monotonic() + 10.0
        while sum(map(len, handled)) < 8 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert handled == [["a"], ["a"] * 7]
    finally:
        release.set()
        batcher.stop()
