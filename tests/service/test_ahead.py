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
