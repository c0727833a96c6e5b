"""Unit tests of service/ahead.py: which streams a worker builds ahead for."""

from __future__ import annotations

import threading
from types import SimpleNamespace

from service.ahead import AheadBuilder


def job(att):
    return SimpleNamespace(att=att, cost=1.0)


def att(name):
    return SimpleNamespace(worker=0, stream=True, lost=False, session_id=name,
                           state=SimpleNamespace(buffer=None, model_ref=""))


def test_only_a_worker_serving_one_stream_at_a_time_builds_ahead():
    built = AheadBuilder(1, registry=lambda: SimpleNamespace())
    a, b = att("a"), att("b")
    built.touched([job(a), job(a)], 0)
    built.touched([job(b)], 0)
    assert built.pending(0) == [a, b]
    built.touched([job(a), job(b)], 0)  # a batch of two streams: the worker is busy, nothing is built ahead
    assert not built.pending(0)
    built.touched([job(SimpleNamespace(worker=0, stream=False, lost=False))], 0)  # one REST call: no stream to serve again
    assert not built.pending(0)


def test_a_stream_that_moves_is_built_ahead_by_its_new_worker_only():
    built = AheadBuilder(2, registry=lambda: SimpleNamespace())
    a, b = att("a"), att("b")
    built.touched([job(a)], 0)
    assert built.pending(0) == [a]
    assert built.moved(a, 1)
    assert a.worker == 1 and built.pending(0) == [] and built.pending(1) == [a]  # still to build, by worker 1

    # Worker 0 ending a batch of b's that it took before b moved: b is not handed back to worker 0.
    assert built.moved(b, 1)
    built.touched([job(b)], 0)
    assert built.pending(0) == [] and built.pending(1) == [a]

    # While worker 0 builds a prefix (its lock held), a stream of its does not move: the event loop never waits.
    c = att("c")
    held, release = threading.Event(), threading.Event()

    def building():
        with built._locks[0]:
            held.set()
            release.wait(10)

    t = threading.Thread(target=building)
    t.start()
    held.wait(10)
    try:
        assert not built.moved(c, 1) and c.worker == 0
    finally:
        release.set()
        t.join()
    assert built.moved(c, 1) and c.worker == 1
