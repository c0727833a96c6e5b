"""service/admission.py's in-flight quota: a key's streams hold a smaller share while other keys stream."""

from __future__ import annotations

import asyncio

import pytest

from service.admission import InflightQuota
from service.metrics import Metrics

pytestmark = pytest.mark.service


def test_a_keys_streams_hold_their_shared_limit_while_another_key_streams():
    keys = {"a"}

    async def run():
        quota = InflightQuota(8, 1.0, Metrics(), shared_limit=2, keys_streaming=lambda: len(keys))
        for _ in range(8):  # alone, the whole quota
            await asyncio.wait_for(quota.slot("a"), 1)
            quota.take("a", 1)
        keys.add("b")  # b streams now: a waits until it holds fewer than 2
        waiting = asyncio.ensure_future(quota.slot("a"))
        for _ in range(6):
            await asyncio.sleep(0)
            assert not waiting.done()
            quota.give("a", 1)
        await asyncio.sleep(0)
        assert not waiting.done()  # 2 held: still a full share
        quota.give("a", 1)
        await asyncio.wait_for(waiting, 1)  # 1 held: one more may go
        await asyncio.wait_for(quota.slot("b"), 1)  # b has its own share
        keys.discard("b")
        quota.take("a", 1)
        quota.take("a", 1)
        await asyncio.wait_for(quota.slot("a"), 1)  # alone again: the whole quota
        assert quota.stream_limit() == 8

    asyncio.run(run())


def test_the_shared_limit_never_exceeds_the_keys_quota():
    quota = InflightQuota(3, 1.0, Metrics(), shared_limit=10, keys_streaming=lambda: 2)
    assert quota.stream_limit() == 3
    assert InflightQuota(3, 1.0, Metrics()).stream_limit() == 3
