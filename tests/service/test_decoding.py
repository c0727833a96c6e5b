"""Unit tests of service/decoding.py's decode stage: a stream's order and each principal's bytes in decode."""

from __future__ import annotations

from types import SimpleNamespace

import pytest

pytestmark = pytest.mark.service  # the decode stage on an event loop


def test_the_decode_stage_keeps_a_streams_order_and_holds_a_key_to_its_decoded_bytes():
    import asyncio

    import numpy as np

    from service import images
    from service.decoding import DecodeStage

    def admitted(att, loop, rgb_size: int, seq: int):
        data = images.encode(np.full((rgb_size, rgb_size, 3), seq * 20, np.uint8), images.JPEG)
        header = images.probe(data, images.JPEG, images.Limits(1 << 24, 4096, 4096, 1 << 24))
        return SimpleNamespace(att=att, frame=SimpleNamespace(data=data, sequence=seq), header=header,
                               deadline=float("inf"), future=loop.create_future(), loop=loop,
                               with_rgb=lambda rgb, view, s=seq: ("decoded", s, rgb.shape))

    async def run():
        loop = asyncio.get_running_loop()
        queued, failed = [], []
        stage = DecodeStage(2, 1, bytes_per_principal=3 * 600 * 600, max_bytes=1 << 30,
                            enqueue=queued.append, fail=lambda job, exc: failed.append(exc))
        a, b = SimpleNamespace(principal="a"), SimpleNamespace(principal="b")
        jobs = [admitted(a, loop, 1200, 1), admitted(a, loop, 16, 2), admitted(b, loop, 16, 3)]
        for job in jobs:
            stage.submit(job)
        for _ in range(200):  # a's second frame waits: a's first holds all of a's room
            await asyncio.sleep(0.01)
            if len(queued) == 2:
                break
        assert sorted(q[1] for q in queued) == [1, 3]  # b's frame was not held behind a's
        jobs[0].future.set_result("answered")  # a's first frame answered: its bytes are free again
        for _ in range(200):
            await asyncio.sleep(0.01)
            if len(queued) == 3:
                break
        assert queued[2][1] == 2 and not failed
        assert next(q[2] for q in queued if q[1] == 1) == (1200, 1200, 3)  # no model size known: kept whole
        stage.close()

    asyncio.run(run())


def test_decoding_threads_run_at_the_nice_value_they_are_given():
    import os
    import sys
    import threading

    from service.decoding import DecodeStage

    if not sys.platform.startswith("linux"):
        pytest.skip("a thread's own nice value is Linux's")
    base = os.getpriority(os.PRIO_PROCESS, 0)
    for nice in (5, 19):
        stage = DecodeStage(1, 1, 1 << 20, 1 << 30, enqueue=lambda job: None, fail=lambda job, exc: None, nice=nice)
        try:
            seen = stage.pool.submit(lambda: os.getpriority(os.PRIO_PROCESS, threading.get_native_id())).result(10)
        finally:
            stage.close()
        # a process already nicer than asked (a test run under `nice`) cannot be made less nice unprivileged
        assert seen == nice or seen == base > nice
