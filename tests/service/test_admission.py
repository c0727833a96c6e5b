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


class Clock:
    def __init__(self):
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def test_a_backlogged_key_rests_its_slot_for_what_its_frame_cost_while_another_key_streams():
    keys, clock = {"a", "b"}, Clock()

    async def run():
        metrics = Metrics()
        quota = InflightQuota(8, 1.0, metrics, shared_limit=1, keys_streaming=lambda: len(keys), shared_duty=0.25,
                              clock=clock)
        quota.take("a", 1)
        waiting = asyncio.ensure_future(quota.slot("a"))  # a's next frame waits: a is backlogged
        await asyncio.sleep(0)
        clock.now += 0.010
        quota.give("a", 1, 0.010)  # 10 ms in flight at duty 1/4: its slot rests 30 ms
        assert quota.rest_left("a") == (1, pytest.approx(0.030))
        assert metrics.paced_seconds._value.get() == pytest.approx(0.030)
        for _ in range(3):
            await asyncio.sleep(0.005)
            assert not waiting.done()
        clock.now += 0.031
        await asyncio.wait_for(waiting, 1)
        assert quota.rest_left("a") == (0, 0.0)
        # a costlier frame rests longer
        quota.take("a", 1)
        waiting = asyncio.ensure_future(quota.slot("a"))
        await asyncio.sleep(0)
        clock.now += 0.100
        quota.give("a", 1, 0.100)
        assert quota.rest_left("a") == (1, pytest.approx(0.300))
        keys.discard("b")  # alone again: no rest
        await asyncio.wait_for(waiting, 1)
        # frames answered together rest a slot each
        keys.add("b")
        quota.take("a", 3)
        waiting = asyncio.ensure_future(quota.slot("a"))
        await asyncio.sleep(0)
        clock.now += 0.400
        paced = metrics.paced_seconds._value.get()
        quota.give("a", 2, 0.020)
        assert quota.rest_left("a") == (2, pytest.approx(0.060))
        assert metrics.paced_seconds._value.get() - paced == pytest.approx(0.120)
        await asyncio.sleep(0)
        quota.give("a", 1)  # the third, refused before it ran, never took a worker: no rest
        assert quota.rest_left("a") == (2, pytest.approx(0.060))
        clock.now += 0.061
        await asyncio.wait_for(waiting, 1)

    asyncio.run(run())


def test_a_key_that_never_waited_for_a_slot_is_not_paced():
    clock = Clock()

    async def run():
        quota = InflightQuota(8, 1.0, Metrics(), shared_limit=1, keys_streaming=lambda: 2, shared_duty=0.5, clock=clock)
        for _ in range(3):  # lock-step: the next frame is sent after the answer
            await asyncio.wait_for(quota.slot("b"), 1)
            quota.take("b", 1)
            clock.now += 0.020
            quota.give("b", 1, 0.020)
            assert quota.rest_left("b") == (0, 0.0)

    asyncio.run(run())


def test_a_key_alone_is_not_paced_and_duty_one_never_rests():
    keys, clock = {"a"}, Clock()

    async def run():
        for duty, sharing in ((0.5, False), (1.0, True)):
            if sharing:
                keys.add("b")
            quota = InflightQuota(1, 1.0, Metrics(), shared_limit=1, keys_streaming=lambda: len(keys),
                                  shared_duty=duty, clock=clock)
            quota.take("a", 1)
            waiting = asyncio.ensure_future(quota.slot("a"))
            await asyncio.sleep(0)
            clock.now += 0.050
            quota.give("a", 1, 0.050)
            assert quota.rest_left("a") == (0, 0.0)
            await asyncio.wait_for(waiting, 1)

    asyncio.run(run())


@pytest.mark.parametrize("duty", [0.0, -0.5, 1.5, float("nan")])
def test_a_duty_outside_zero_to_one_is_refused(duty):
    from pydantic import ValidationError

    from service.settings import ServiceSettings

    with pytest.raises(ValueError, match="shared_duty"):
        InflightQuota(8, 1.0, Metrics(), shared_duty=duty)
    with pytest.raises(ValidationError, match="shared_duty"):
        ServiceSettings(shared_duty=duty)


def test_keys_that_are_all_backlogged_are_not_paced_until_a_light_key_streams():
    keys, clock = {"a", "b"}, Clock()

    async def run():
        quota = InflightQuota(8, 1.0, Metrics(), shared_limit=1, keys_streaming=lambda: len(keys), shared_duty=0.5,
                              clock=clock)
        quota.take("a", 1)
        quota.take("b", 1)
        waiting = [asyncio.ensure_future(quota.slot(k)) for k in ("a", "b")]  # both floods wait for a slot
        await asyncio.sleep(0)
        clock.now += 0.010
        quota.give("a", 1, 0.010)  # b is backlogged too: resting would leave the workers idle
        assert quota.rest_left("a") == (0, 0.0)
        await asyncio.wait_for(waiting[0], 1)
        keys.add("c")  # a light key streams now (it never waits)
        quota.take("a", 1)
        waiting[0] = asyncio.ensure_future(quota.slot("a"))
        await asyncio.sleep(0)
        clock.now += 0.010
        quota.give("a", 1, 0.010)
        assert quota.rest_left("a") == (1, pytest.approx(0.010))
        clock.now += 0.011
        quota.give("b", 1, 0.031)  # c is light: b is paced too, for its 31 ms in flight
        assert quota.rest_left("b") == (1, pytest.approx(0.031))
        clock.now += 0.032
        await asyncio.wait_for(asyncio.gather(*waiting), 1)

    asyncio.run(run())
