"""strm_client: reconnect-and-resume.

1. Against a scripted in-process server that drops the stream (UNAVAILABLE) with frames in flight,
   some processed but unanswered: every frame is answered exactly once, on one session, in order.
2. Against two real `strm serve` replicas sharing Redis: the first is killed (-9) mid-stream and
   the client resumes the same session on the second; the fixes equal one uninterrupted stream.
"""

from __future__ import annotations

import asyncio
import threading
import uuid
from concurrent import futures

import grpc
import numpy as np
import pytest
import redis

from service_support import CLIENT_KEY, WEST, Server, drive_frames, jpeg, make_bundle, offline_fixes
from strm_client import Client, Frame, StreamError
from strm_client._resume import stream_status
from strm_client.aio import AsyncClient
from strm_protos import localizer_pb2 as lpb
from strm_protos import localizer_pb2_grpc as lgrpc

pytestmark = pytest.mark.e2e  # live replicas and in-process gRPC servers

REDIS_URL = "redis://127.0.0.1:6379/0"
NORM = (47.99, 10.99, 48.03, 11.05)


# ----------------------------------------------------------------------------- a scripted server


class Scripted(lgrpc.LocalizerServicer):
    """Answers frame k with lat = k. The first `drops` streams die with UNAVAILABLE after
    `die_after` frames were read, the last of them 'processed' but never answered."""

    def __init__(self, die_after: int = 5, drops: int = 1, unanswered: int = 2):
        self.die_after, self.drops, self.unanswered = die_after, drops, unanswered
        self.opens: list[str] = []
        self.seen: list[list[int]] = []  # sequences received per stream
        self.lock = threading.Lock()

    def StreamLocalize(self, request_iterator, context):
        first = next(request_iterator)
        assert first.HasField("open")
        with self.lock:
            self.opens.append(first.open.session_id)
            n = len(self.opens)
            self.seen.append([])
        sid = first.open.session_id or "sess-" + uuid.uuid4().hex[:8]
        read = 0
        for req in request_iterator:
            seq = req.frame.sequence
            self.seen[-1].append(seq)
            read += 1
            if n <= self.drops and read > self.die_after - self.unanswered:
                if read >= self.die_after:
                    context.abort(grpc.StatusCode.UNAVAILABLE, f"replica going away; resume with session_id={sid}")
                continue  # processed, answer lost with the replica
            r = lpb.FrameResult(session_id=sid, sequence=seq, model="m@1", buffer_fill=1)
            r.fix.lat, r.fix.lon = float(seq), 0.0
            r.capture_time.CopyFrom(req.frame.capture_time)
            yield lpb.StreamLocalizeResponse(result=r)


@pytest.fixture()
def scripted():
    servicer = Scripted()
    server = grpc.server(futures.ThreadPoolExecutor(max_workers=4))
    lgrpc.add_LocalizerServicer_to_server(servicer, server)
    port = server.add_insecure_port("127.0.0.1:0")
    server.start()
    yield servicer, f"127.0.0.1:{port}"
    server.stop(0)


def _frames(n: int):
    return [Frame(1000.0 + i, b"\xff\xd8\xff-not-decoded-by-the-scripted-server") for i in range(n)]


def test_every_frame_answered_once_across_a_dropped_stream(scripted):
    servicer, target = scripted
    events = []
    with Client(target) as client:
        stream = client.stream(iter(_frames(20)), max_inflight=4, on_event=lambda k, info: events.append(info))
        results = list(stream)
    assert [r.sequence for r in results] == list(range(1, 21))
    assert [r.fix.lat for r in results] == [float(i) for i in range(1, 21)]
    assert [r.capture_time for r in results] == pytest.approx([1000.0 + i for i in range(20)])
    assert len({r.session_id for r in results}) == 1
    sid = results[0].session_id
    assert servicer.opens == ["", sid]  # the second stream resumed the first session
    assert stream.reconnects == 1 and events[0]["code"] == "UNAVAILABLE"
    # the unanswered frames were resent first, then the stream went on with new ones
    answered_first = {r.sequence for r in results[:3]}
    lost = [s for s in servicer.seen[0] if s not in answered_first]
    assert lost and servicer.seen[1][:len(lost)] == lost


def test_async_client_resumes_the_same_way(scripted):
    servicer, target = scripted

    async def go():
        async with AsyncClient(target) as client:
            return [r async for r in client.stream(_frames(12), max_inflight=3)]

    results = asyncio.run(go())
    assert [r.sequence for r in results] == list(range(1, 13)), [r.sequence for r in results]
    assert len({r.session_id for r in results}) == 1, {r.session_id for r in results}
    assert len(servicer.opens) == 2 and servicer.opens[1] == results[0].session_id, (servicer.opens, servicer.seen)


def test_a_non_retryable_error_is_raised(scripted):
    servicer, target = scripted
    servicer.drops = 0

    class Refuse(lgrpc.LocalizerServicer):
        def StreamLocalize(self, request_iterator, context):
            context.abort(grpc.StatusCode.PERMISSION_DENIED, "no")

    server = grpc.server(futures.ThreadPoolExecutor(max_workers=2))
    lgrpc.add_LocalizerServicer_to_server(Refuse(), server)
    port = server.add_insecure_port("127.0.0.1:0")
    server.start()
    try:
        with Client(f"127.0.0.1:{port}") as client, pytest.raises(StreamError) as err:
            list(client.stream(iter(_frames(3))))
        assert err.value.code == "PERMISSION_DENIED"
    finally:
        server.stop(0)


def test_only_the_aio_write_race_counts_as_a_dropped_stream():
    # grpc/grpc#36066: a write racing the server's trailers surfaces as INTERNAL from Core
    race = 'UNKNOWN:Error received from peer {grpc_message:"Failed \\"execute_batch\\": (SendMessageOperation,)"}'
    assert stream_status("INTERNAL", "Internal error from Core", race)[0] == "UNAVAILABLE"
    assert stream_status("INTERNAL", "model crashed", "UNKNOWN:Error received from peer")[0] == "INTERNAL"
    assert stream_status("PERMISSION_DENIED", "no", race) == ("PERMISSION_DENIED", "no")


def test_the_async_client_raises_a_servers_internal_error():
    class Broken(lgrpc.LocalizerServicer):
        def StreamLocalize(self, request_iterator, context):
            for _ in request_iterator:  # read to the half-close: no write can race the trailers
                pass
            context.abort(grpc.StatusCode.INTERNAL, "the model crashed")

    server = grpc.server(futures.ThreadPoolExecutor(max_workers=2))
    lgrpc.add_LocalizerServicer_to_server(Broken(), server)
    port = server.add_insecure_port("127.0.0.1:0")
    server.start()

    async def go():
        async with AsyncClient(f"127.0.0.1:{port}") as client:
            return [r async for r in client.stream(_frames(3), reconnect_timeout_s=2.0)]

    try:
        with pytest.raises(StreamError) as err:
            asyncio.run(go())
        assert err.value.code == "INTERNAL" and "the model crashed" in str(err.value)
    finally:
        server.stop(0)


def test_reconnecting_gives_up_after_its_budget():
    with Client("127.0.0.1:9") as client, pytest.raises(StreamError) as err:  # nothing listens on port 9
        list(client.stream(iter(_frames(2)), reconnect_timeout_s=0.5))
    assert err.value.code == "UNAVAILABLE"


# ----------------------------------------------------------------------------- real replicas, kill -9


@pytest.fixture(scope="module")
def replicas(tmp_path_factory):
    """Replicas of one deployment (shared registry directory, shared Redis); `start(name)` adds one."""
    from model_registry import Registry

    work = tmp_path_factory.mktemp("client-replicas")
    bundle = make_bundle(work / "west", "west", NORM, WEST, seed=71)
    reg = Registry(work / "registry")
    reg.upload(bundle)
    reg.close()
    prefix = f"strm-client-test-{uuid.uuid4().hex[:10]}:"
    env = {"STRM_SESSION_BACKEND": "redis", "STRM_REDIS_URL": REDIS_URL, "STRM_REDIS_PREFIX": prefix,
           "STRM_SESSION_LEASE_TTL_S": "1.0", "STRM_SESSION_LEASE_WAIT_S": "2.5"}
    started = []

    def start(name):
        srv = Server(work, work / "registry", env=env, name=name).start()
        started.append(srv)
        return srv

    yield start, bundle
    for srv in started:
        srv.kill()
    r = redis.Redis.from_url(REDIS_URL)
    for key in r.scan_iter(f"{prefix}*"):
        r.delete(key)




def _stream_and_kill(a, b, frames, kill_at, max_inflight):
    events, results = [], []
    with Client([a.grpc_target, b.grpc_target], api_key=CLIENT_KEY) as client:
        stream = client.stream(iter(frames), prior=(48.01, 11.01), max_inflight=max_inflight,
                               on_event=lambda kind, info: events.append(info))
        for r in stream:
            results.append(r)
            if len(results) == kill_at:
                a.kill()  # SIGKILL with frames in flight: no goodbye, the lease just lapses
    n = len(frames)
    assert [r.sequence for r in results] == list(range(1, n + 1)), "every frame answered exactly once, in order"
    assert all(r.ok for r in results), [r.message for r in results if not r.ok]
    assert len({r.session_id for r in results}) == 1, "one session across replicas"
    assert stream.reconnects >= 1 and events[0]["from"] == a.grpc_target and events[-1]["to"] == b.grpc_target
    return results


def test_stream_survives_kill_9_of_its_replica(replicas):
    from service_support import OTHER

    start, bundle = replicas
    a, b = start("a"), start("b")
    n, kill_at, inflight = 24, 9, 6
    frames = [(2000.0 + i, jpeg(rgb)) for i, rgb in enumerate(drive_frames(n, seed=72))]
    results = _stream_and_kill(a, b, frames, kill_at, inflight)
    got = np.array([[r.fix.lat, r.fix.lon] for r in results])
    # Several frames were in flight when a died: those it had processed (and stored) but not answered
    # get their stored answers from b, the rest are processed there for the first time. Every fix is
    # exactly one uninterrupted stream's.
    assert np.allclose(got, offline_fixes(bundle, frames), atol=1e-6)
    assert results[-1].buffer_fill == 4 and not results[kill_at].warming
    # the session moved to b with its owner: another key still cannot resume it there
    channel = grpc.insecure_channel(b.grpc_target)
    try:
        with pytest.raises(grpc.RpcError) as err:
            list(lgrpc.LocalizerStub(channel).StreamLocalize(iter([lpb.StreamLocalizeRequest(open=lpb.SessionOpen(session_id=results[0].session_id))]),
                                    metadata=OTHER, timeout=30))
        assert err.value.code() == grpc.StatusCode.NOT_FOUND
    finally:
        channel.close()


def test_with_one_frame_in_flight_the_resumed_stream_is_bit_exact(replicas):
    start, bundle = replicas
    c, d = start("c"), start("d")
    n, kill_at = 16, 6
    frames = [(4000.0 + i, jpeg(rgb)) for i, rgb in enumerate(drive_frames(n, seed=73))]
    results = _stream_and_kill(c, d, frames, kill_at, max_inflight=1)
    got = np.array([[r.fix.lat, r.fix.lon] for r in results])
    assert np.allclose(got, offline_fixes(bundle, frames), atol=1e-6)
    assert [r.buffer_fill for r in results[kill_at - 1:]] == [4] * (n - kill_at + 1)
