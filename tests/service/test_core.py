"""The core in-process (no sockets): micro-batching equivalence, deadlines, bounded queues."""

from __future__ import annotations

import asyncio
import threading
from concurrent.futures import ThreadPoolExecutor

import cv2
import numpy as np
import pytest

from service.auth import LOCALIZE, Principal
from service.core import LocalizationCore
from service.errors import FrameDeadlineExceeded, Overloaded
from service.frames import FrameIn, SessionSpec
from service.registry_port import open_registry
from service.settings import ServiceSettings
from service_support import WEST, drive_frames, jpeg, make_bundle
from strm.runtime import Runtime, StreamLocalizer

pytestmark = pytest.mark.service  # the localization core in-process

FLEET = Principal("fleet", frozenset({LOCALIZE}))

NORM = (47.99, 10.99, 48.03, 11.05)
PRIOR = (48.01, 11.01, 0.0)


@pytest.fixture(scope="module")
def registry_root(tmp_path_factory):
    from model_registry import Registry

    work = tmp_path_factory.mktemp("core")
    bundle = make_bundle(work / "west", "west", NORM, WEST, seed=51)
    reg = Registry(work / "registry")
    reg.upload(bundle)
    reg.close()
    return work / "registry", bundle


def make_core(root, **overrides) -> LocalizationCore:
    s = ServiceSettings(registry_root=root, allow_anonymous=True, **overrides)
    core = LocalizationCore(s, lambda cb: open_registry(s, cb))
    core.load()
    return core


def _decoded(rgb):
    return cv2.cvtColor(cv2.imdecode(np.frombuffer(jpeg(rgb), np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


def test_micro_batches_across_sessions_give_the_sequential_fixes(registry_root):
    root, bundle = registry_root
    n_sessions, n_frames = 6, 5
    drives = [drive_frames(n_frames, seed=60 + k) for k in range(n_sessions)]

    async def run():
        core = make_core(root, max_batch=64, max_wait_ms=20)
        try:
            atts = [await core.open(SessionSpec(prior=PRIOR), principal=FLEET) for _ in range(n_sessions)]
            # every session sends all its frames at once, interleaved with the others
            futs = [[None] * n_frames for _ in range(n_sessions)]
            for i in range(n_frames):
                for k, att in enumerate(atts):
                    futs[k][i] = core.submit(att, FrameIn(jpeg(drives[k][i]), 10.0 + 0.5 * i * (k + 1), i))
            outs = [[await f for f in row] for row in futs]
            for att in atts:
                await core.close_attachment(att)
            read = core.metrics.registry.get_sample_value  # frames batched, and how many batches
            count = read("strm_batch_size_sum"), read("strm_batch_size_count")
            return outs, count
        finally:
            await core.close()

    outs, (frames_total, batches) = asyncio.run(run())
    assert frames_total == n_sessions * n_frames and batches < frames_total  # frames really were batched
    for k in range(n_sessions):
        sl = StreamLocalizer(Runtime(bundle))
        want = [sl.push_frame(10.0 + 0.5 * i * (k + 1), _decoded(drives[k][i])) for i in range(n_frames)]
        got = outs[k]
        assert all(o.error is None for o in got)
        assert [o.fill for o in got] == [w.fill for w in want]
        assert np.allclose([[o.fix.lat, o.fix.lon, o.fix.h_acc_m] for o in got], [[w.lat, w.lon, w.h_acc_m] for w in want],
                           atol=1e-6)


def test_streams_go_to_the_least_loaded_worker(registry_root):
    """Attachments spread evenly over the workers, and a worker whose stream ended takes the next one."""
    root, _ = registry_root

    async def run():
        core = make_core(root, inference_workers=3)
        try:
            atts = [await core.open(SessionSpec(prior=PRIOR), principal=FLEET) for _ in range(7)]
            spread = sorted(sum(a.worker == w for a in atts) for w in range(3))
            await core.close_attachment(atts[1])
            again = await core.open(SessionSpec(prior=PRIOR), principal=FLEET)
            out = await core.submit(again, FrameIn(jpeg(drive_frames(1, seed=5)[0]), 10.0, 0))
            return spread, atts[1].worker, again.worker, out
        finally:
            await core.close()

    spread, freed, reused, out = asyncio.run(run())
    assert spread == [2, 2, 3] and reused == freed
    assert out.error is None  # the frame went through that worker


def test_a_stream_with_no_frame_in_flight_moves_to_an_idle_worker_when_its_own_is_busy(registry_root):
    """A frame of a stream with none in flight, whose worker is running a batch, goes to the idle
    worker and is answered while that batch still runs; a frame of a stream with one in flight waits
    behind it on its worker, in order."""
    root, _ = registry_root

    async def run():
        core = make_core(root, inference_workers=2)
        gate = threading.Event()
        real = core.batcher.handle

        def held(batch):  # worker 0 runs its batch until the gate opens
            if threading.current_thread().name == "strm-infer-0":
                gate.wait(20)
            real(batch)

        core.batcher.handle = held
        try:
            data = [jpeg(f) for f in drive_frames(2, seed=7)]
            a = await core.open(SessionSpec(prior=PRIOR), principal=FLEET)
            b = await core.open(SessionSpec(prior=PRIOR), principal=FLEET)
            c = await core.open(SessionSpec(prior=PRIOR), principal=FLEET)
            placed = (a.worker, b.worker, c.worker)
            first = core.submit(a, FrameIn(data[0], 10.0, 0))
            for _ in range(2000):  # until worker 0 has taken a's frame and is held in it
                if core.batcher.in_batch(a):
                    break
                await asyncio.sleep(0.005)
            second = core.submit(a, FrameIn(data[1], 10.5, 1))  # a's first frame is in flight: a stays
            moved = await asyncio.wait_for(core.submit(c, FrameIn(data[0], 10.0, 0)), 15)
            waiting = (first.done(), second.done())
            counts = list(core._attached_per_worker)
            gate.set()
            outs = [await first, await second]
            # c's worker is idle now: its next frame stays there
            again = await core.submit(c, FrameIn(data[1], 10.5, 1))
            for att in (a, b, c):
                await core.close_attachment(att)
            left = list(core._attached_per_worker), [dict(k) for k in core._keys_per_worker]
            return placed, (a.worker, c.worker), moved, waiting, counts, outs, (again, c.worker), left
        finally:
            gate.set()
            await core.close()

    placed, (a_worker, c_worker), moved, waiting, counts, outs, (again, c_after), left = asyncio.run(run())
    assert placed == (0, 1, 0)
    assert moved.error is None and c_worker == 1  # answered while worker 0 was held: it ran on worker 1
    assert waiting == (False, False) and a_worker == 0
    assert counts == [1, 2]
    assert all(o.error is None for o in outs) and [o.sequence for o in outs] == [0, 1]
    assert again.error is None and c_after == 1
    assert left == ([0, 0], [{}, {}])  # the moved stream's counts went with it, and left with it


def test_a_close_cancelled_twice_while_it_lets_go_still_releases_the_lease(registry_root):
    """A stream's call cancelled again while it lets go of its session (a client's cancel, then its
    deadline): the session is still saved and its lease released, so it resumes without waiting for the
    lease to lapse."""
    root, _ = registry_root

    async def run():
        core = make_core(root, session_lease_wait_s=2.0)  # the lease itself lasts 10 s
        saving, go_on = threading.Event(), threading.Event()
        real_save, real_release, released = core.store.save, core.store.release, threading.Event()

        def slow_save(*args):
            saving.set()
            go_on.wait(20)
            return real_save(*args)

        def release(*args):
            real_release(*args)
            released.set()

        try:
            att = await core.open(SessionSpec(prior=PRIOR), principal=FLEET)
            out = await core.submit(att, FrameIn(jpeg(drive_frames(1, seed=7)[0]), 10.0, 1))
            core.store.save, core.store.release = slow_save, release
            # One thread for to_thread: the release is queued behind the save, where a cancel would drop it.
            asyncio.get_running_loop().set_default_executor(ThreadPoolExecutor(1))
            closing = asyncio.ensure_future(core.close_attachment(att))
            while not saving.is_set():
                await asyncio.sleep(0.01)
            closing.cancel()  # cancelled while the save runs ...
            for _ in range(3):
                await asyncio.sleep(0)
            closing.cancel()  # ... and again while it lets go
            await asyncio.gather(closing, return_exceptions=True)
            go_on.set()
            for _ in range(500):  # the save, then the release (if it is still to come)
                if released.is_set():
                    break
                await asyncio.sleep(0.01)
            again = await core.open(SessionSpec(prior=PRIOR), att.session_id, principal=FLEET)
            resumed = again.session_id == att.session_id
            await core.close_attachment(again)
            return out, closing.cancelled(), resumed
        finally:
            go_on.set()
            await core.close()

    out, cancelled, resumed = asyncio.run(run())
    assert out.error is None and cancelled
    assert resumed


def test_while_keys_share_a_key_may_fill_every_worker_but_one():
    assert ServiceSettings(inference_workers=4).shared_inflight_per_principal_limit == 3
    assert ServiceSettings(inference_workers=2).shared_inflight_per_principal_limit == 1
    assert ServiceSettings(inference_workers=1).shared_inflight_per_principal_limit == 1
    assert ServiceSettings(inference_workers=2, shared_inflight_per_principal=2).shared_inflight_per_principal_limit == 2


def test_frame_deadline_and_bounded_queue(registry_root):
    root, _ = registry_root

    async def run():
        core = make_core(root, queue_max_frames=3, max_batch=1, max_inflight_per_principal=10)
        gate = threading.Event()
        real = core.batcher.handle

        def held(batch):  # the worker waits: the queue fills up deterministically
            gate.wait(10)
            real(batch)

        core.batcher.handle = held
        try:
            att = await core.open(SessionSpec(prior=PRIOR), principal=FLEET)
            data = jpeg(drive_frames(1)[0])
            late = core.submit(att, FrameIn(data, 1.0, 1), deadline_s=-1.0)  # already past its deadline
            await asyncio.sleep(0)
            queued = [core.submit(att, FrameIn(data, 2.0 + i, 2 + i)) for i in range(3)]
            overflow = core.submit(att, FrameIn(data, 9.0, 9))
            assert overflow.done()  # answered at once: the queue is full
            with pytest.raises(Overloaded):
                await core.localize(SessionSpec(prior=PRIOR), [FrameIn(data, 1.0)] * 2, principal=FLEET)
            gate.set()
            results = [await late] + [await f for f in queued] + [await overflow]
            await core.close_attachment(att)
            return results
        finally:
            gate.set()
            await core.close()

    late, *queued, overflow = asyncio.run(run())
    assert isinstance(late.error, FrameDeadlineExceeded)
    assert isinstance(overflow.error, Overloaded) and overflow.error.retry_after_s > 0
    assert sum(q.error is None for q in queued) >= 2


def test_health_is_not_serving_until_the_registry_is_loaded(registry_root):
    import grpc
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    from service.auth import Authenticator
    from service.grpc_api import GrpcServer

    root, _ = registry_root
    s = ServiceSettings(registry_root=root, allow_anonymous=True)
    release = threading.Event()

    def slow_registry(cb):
        release.wait(10)
        return open_registry(s, cb)

    async def run():
        core = LocalizationCore(s, slow_registry)
        server = GrpcServer(core, Authenticator([], allow_anonymous=True), "127.0.0.1", 0)
        await server.start()
        await core.start()
        statuses = []
        async with grpc.aio.insecure_channel(f"127.0.0.1:{server.port}") as channel:
            stub = health_pb2_grpc.HealthStub(channel)

            def check():
                return stub.Check(health_pb2.HealthCheckRequest(service="strm.v1.Localizer"), timeout=5)

            statuses.append((await check()).status)
            release.set()
            watch = stub.Watch(health_pb2.HealthCheckRequest(service="strm.v1.Localizer"), timeout=10)
            async for msg in watch:  # a readiness stream, not a sleep
                if msg.status == health_pb2.HealthCheckResponse.SERVING:
                    break
            statuses.append((await check()).status)
            await server.begin_drain()
            statuses.append((await check()).status)
        await server.stop(0.5)
        await core.close()
        return statuses

    S = health_pb2.HealthCheckResponse
    assert asyncio.run(run()) == [S.NOT_SERVING, S.SERVING, S.NOT_SERVING]


@pytest.mark.parametrize("threads", [1, 2])
def test_each_workers_opencv_calls_get_its_inference_threads(registry_root, threads):
    """OpenCV's pool (the tracker's remap, blur, template matching) is sized as onnxruntime's per
    worker, not a thread per core for every worker."""
    root, _ = registry_root
    before = cv2.getNumThreads()
    cv2.setNumThreads(7)
    try:
        s = ServiceSettings(registry_root=root, allow_anonymous=True, inference_threads=threads)
        LocalizationCore(s, lambda cb: open_registry(s, cb))
        assert cv2.getNumThreads() == threads
    finally:
        cv2.setNumThreads(before)
