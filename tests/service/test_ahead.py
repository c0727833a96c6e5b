"""Unit tests of service/ahead.py: which streams a worker builds ahead for."""

from __future__ import annotations

from types import SimpleNamespace


def test_only_a_worker_serving_one_stream_at_a_time_builds_ahead():
    from service.ahead import AheadBuilder

    def job(att):
        return SimpleNamespace(att=att, cost=1.0)

    def att(name):
        return SimpleNamespace(worker=0, stream=True, lost=False, session_id=name,
                               state=SimpleNamespace(buffer=None, model_ref=""))

    built = AheadBuilder(1, registry=lambda: SimpleNamespace())
    a, b = att("a"), att("b")
    built.touched([job(a), job(a)])
    built.touched([job(b)])
    assert built.pending(0) == [a, b]
    built.touched([job(a), job(b)])  # a batch of two streams: the worker is busy, nothing is built ahead
    assert not built.pending(0)
    built.touched([job(SimpleNamespace(worker=0, stream=False, lost=False))])  # one REST call: no stream to serve again
    assert not built.pending(0)


def test_a_stream_that_moves_is_built_ahead_by_its_new_worker_only():
    from service.ahead import AheadBuilder

    def job(att):
        return SimpleNamespace(att=att, cost=1.0)

    a = SimpleNamespace(worker=0, stream=True, lost=False, session_id="a", state=SimpleNamespace(buffer=None, model_ref=""))
    built = AheadBuilder(2, registry=lambda: SimpleNamespace())
    built.touched([job(a)])
    assert built.pending(0) == [a]
    built.moved(a, 1)
    assert a.worker == 1 and built.pending(0) == [] and built.pending(1) == [a]  # still to build, by worker 1

    # worker 0 finishing a batch it took before the move: its touch must not hand a back to worker 0
    stale = SimpleNamespace(worker=0, stream=True, lost=False, session_id="b", state=SimpleNamespace(buffer=None, model_ref=""))
    real_lock = built._locks[0]

    class MovesOnEnter:
        def __enter__(self):
            real_lock.acquire()
            stale.worker = 1  # the event loop moved it just before worker 0 took the lock
            return self

        def __exit__(self, *exc):
            real_lock.release()

    built._locks[0] = MovesOnEnter()
    built.touched([job(stale)])
    built._locks[0] = real_lock
    assert built.pending(0) == []
