"""Sessions shared through Redis: a stream resumes on a second replica after the first is killed (-9).

Two real `strm serve` processes share one registry directory and one Redis (a unique key
prefix per run, removed afterwards).
"""

from __future__ import annotations

import queue
import uuid

import cv2
import grpc
import numpy as np
import pytest
import redis

from service_support import CLIENT, OTHER, WEST, Server, drive_frames, frame_msg, grpc_stubs, jpeg, make_bundle
from strm.runtime import Runtime, StreamLocalizer
from strm_protos import localizer_pb2 as lpb

pytestmark = pytest.mark.e2e  # live replicas on Redis

REDIS_URL = "redis://127.0.0.1:6379/0"
NORM = (47.99, 10.99, 48.03, 11.05)


@pytest.fixture(scope="module")
def replicas(tmp_path_factory, redis_namespace, start_module_server):
    from model_registry import Registry

    work = tmp_path_factory.mktemp("redis-replicas")
    bundle = make_bundle(work / "west", "west", NORM, WEST, seed=41)
    reg = Registry(work / "registry")
    reg.upload(bundle)
    reg.close()
    prefix = redis_namespace("strm-test")  # its keys are removed (and checked gone) after the module
    env = {"STRM_SESSION_BACKEND": "redis", "STRM_REDIS_URL": REDIS_URL, "STRM_REDIS_PREFIX": prefix,
           "STRM_SESSION_LEASE_TTL_S": "2.0", "STRM_SESSION_LEASE_WAIT_S": "3.0"}
    a = start_module_server(work, env=env, name="a")
    b = start_module_server(work, env=env, name="b")
    yield a, b, bundle, prefix
    a.kill()
    b.stop()


class OpenStream:
    """A stream whose frames are fed one at a time, so it can be left open (and its server killed)."""

    def __init__(self, target: str, opening):
        self.channel, loc, _ = grpc_stubs(target)
        self.q: queue.Queue = queue.Queue()
        self.q.put(lpb.StreamLocalizeRequest(open=opening))
        self.responses = loc.StreamLocalize(iter(self.q.get, None), metadata=CLIENT, timeout=60)

    def send(self, data: bytes, t: float, seq: int):
        self.q.put(lpb.StreamLocalizeRequest(frame=frame_msg(data, t, seq)))
        return next(self.responses).result

    def send_all(self, frames):
        """Every (data, t, seq) at once, several in flight, then their answers."""
        for data, t, seq in frames:
            self.q.put(lpb.StreamLocalizeRequest(frame=frame_msg(data, t, seq)))
        return [next(self.responses).result for _ in frames]

    def close(self):
        self.q.put(None)
        self.channel.close()


def _decoded(rgb):
    return cv2.cvtColor(cv2.imdecode(np.frombuffer(jpeg(rgb), np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


def test_resume_on_another_replica_after_kill(replicas):
    a, b, bundle, prefix = replicas
    rgbs = drive_frames(8, seed=42)
    times = [500.0 + i for i in range(8)]
    on_a = OpenStream(a.grpc_target, lpb.SessionOpen(prior=lpb.Prior(lat=48.01, lon=11.01)))
    first = on_a.send_all([(jpeg(rgbs[i]), times[i], i + 1) for i in range(5)])  # 5 in flight
    sid = first[0].session_id
    assert [r.buffer_fill for r in first] == [1, 2, 3, 4, 4]
    assert redis.Redis.from_url(REDIS_URL).exists(f"{prefix}session:{sid}")

    # while a holds the stream (and renews its lease), b refuses to take the session over
    channel, loc, _ = grpc_stubs(b.grpc_target)
    with pytest.raises(grpc.RpcError) as err:
        list(loc.StreamLocalize(iter([lpb.StreamLocalizeRequest(open=lpb.SessionOpen(session_id=sid)),
                                      lpb.StreamLocalizeRequest(frame=frame_msg(jpeg(rgbs[5]), times[5], 5))]),
                                metadata=CLIENT, timeout=20))
    assert err.value.code() == grpc.StatusCode.ABORTED
    # ... and to another key the session does not exist at all, on b too (the owner is in Redis)
    with pytest.raises(grpc.RpcError) as err:
        list(loc.StreamLocalize(iter([lpb.StreamLocalizeRequest(open=lpb.SessionOpen(session_id=sid))]),
                                metadata=OTHER, timeout=20))
    assert err.value.code() == grpc.StatusCode.NOT_FOUND

    a.kill()  # SIGKILL, with the stream open: no goodbye, the lease just lapses
    with pytest.raises(grpc.RpcError):
        on_a.send(jpeg(rgbs[5]), times[5], 5)
    on_a.close()

    on_b = OpenStream(b.grpc_target, lpb.SessionOpen(session_id=sid))
    # 4 and 5 again, as if their answers had died with a, then 6..8: several in flight
    out = on_b.send_all([(jpeg(rgbs[i]), times[i], i + 1) for i in range(3, 8)])
    on_b.close()
    channel.close()
    resent, rest = out[:2], out[2:]
    assert [(r.sequence, r.fix.lat, r.fix.lon) for r in resent] == [(r.sequence, r.fix.lat, r.fix.lon) for r in first[3:]]
    assert all(r.status.code == 0 and r.session_id == sid for r in rest)
    assert [r.buffer_fill for r in rest] == [4, 4, 4] and not rest[0].warming  # the buffer came through intact
    # and the fixes are exactly those of one uninterrupted stream
    sl = StreamLocalizer(Runtime(bundle))
    want = [sl.push_frame(t, _decoded(f)) for f, t in zip(rgbs, times)]
    got = [[r.fix.lat, r.fix.lon] for r in first + rest]
    assert np.allclose(got, [[f.lat, f.lon] for f in want], atol=1e-6)


def test_sigterm_drains_streams_and_hands_sessions_over(replicas, tmp_path, start_server):
    _, b, bundle, prefix = replicas
    c = start_server(tmp_path, b.env["STRM_REGISTRY_ROOT"], env={k: v for k, v in b.env.items() if k.startswith("STRM_")
                                                                 and k not in ("STRM_REST_PORT", "STRM_GRPC_PORT")}, name="c")
    rgbs = drive_frames(5, seed=43)
    on_c = OpenStream(c.grpc_target, lpb.SessionOpen(prior=lpb.Prior(lat=48.01, lon=11.01)))
    first = [on_c.send(jpeg(rgbs[i]), 50.0 + i, i) for i in range(3)]
    sid = first[0].session_id
    c.proc.send_signal(15)  # SIGTERM
    with pytest.raises(grpc.RpcError) as err:
        next(on_c.responses)
    assert err.value.code() == grpc.StatusCode.UNAVAILABLE and f"session_id={sid}" in err.value.details()
    on_c.close()
    report = c.stop()
    assert c.proc.returncode == 0 and report["stopped"] and report["torch_imported"] is False
    r = redis.Redis.from_url(REDIS_URL)
    assert r.exists(f"{prefix}session:{sid}") and not r.exists(f"{prefix}lease:{sid}")  # saved, lease released
    on_b = OpenStream(b.grpc_target, lpb.SessionOpen(session_id=sid))
    nxt = on_b.send(jpeg(rgbs[3]), 53.0, 3)
    on_b.close()
    assert nxt.status.code == 0 and nxt.buffer_fill == 4


def test_a_tracked_stream_resumes_on_another_replica_with_its_tracker(tracked, tmp_path):
    """The tracker's particles travel with the session through Redis: a stream moved to another
    replica mid-drive gets exactly the fixes of one uninterrupted stream."""
    from model_registry import Registry
    from strm.data.drive import iter_frames, load_drive

    world, _, bundle = tracked
    reg = Registry(tmp_path / "registry")
    reg.upload(bundle)
    reg.close()
    prefix = f"strm-test-{uuid.uuid4().hex[:10]}:"
    env = {"STRM_SESSION_BACKEND": "redis", "STRM_REDIS_URL": REDIS_URL, "STRM_REDIS_PREFIX": prefix}
    a = Server(tmp_path, tmp_path / "registry", env=env, name="ta")
    b = Server(tmp_path, tmp_path / "registry", env=env, name="tb")
    a.start()
    b.start()
    try:
        drive = load_drive(world / "drives" / "drive_002")
        idx = np.arange(0, 5 * 16, 5)
        rgbs = [rgb for _, rgb in iter_frames(drive.video, idx)]
        times = [float(t) for t in drive.frame_times[idx]]
        opening = lpb.SessionOpen(prior=lpb.Prior(lat=float(drive.rtk.lat[0]), lon=float(drive.rtk.lon[0])))
        on_a = OpenStream(a.grpc_target, opening)
        first = on_a.send_all([(jpeg(rgbs[i]), times[i], i + 1) for i in range(8)])  # 8 in flight
        on_a.close()
        sid = first[0].session_id
        # Say the answers to 6..8 were lost with the connection: the client resends those frames to
        # another replica, then goes on. They get their stored answers; processing them a second time
        # would move the tracker's particles twice, and every later fix would differ.
        on_b = OpenStream(b.grpc_target, lpb.SessionOpen(session_id=sid))
        out = on_b.send_all([(jpeg(rgbs[i]), times[i], i + 1) for i in range(5, 16)])
        on_b.close()
        resent, rest = out[:3], out[3:]
        assert [(r.sequence, r.fix.lat, r.fix.lon) for r in resent] == [(r.sequence, r.fix.lat, r.fix.lon) for r in first[5:]]
        assert all(r.status.code == 0 for r in first + rest), [r.status for r in first + rest]
        sl = StreamLocalizer(Runtime(bundle))
        want = [sl.push_frame(t, _decoded(f)) for f, t in zip(rgbs, times)]
        assert sl.tracker_state is not None and want[-1].untracked is not None  # the tracker made these fixes
        got = [[r.fix.lat, r.fix.lon, r.fix.horizontal_accuracy_m] for r in first + rest]
        assert np.allclose(got, [[f.lat, f.lon, f.h_acc_m] for f in want], atol=1e-6)
    finally:
        a.stop()
        b.stop()
        client = redis.Redis.from_url(REDIS_URL)
        for key in client.scan_iter(f"{prefix}*"):
            client.delete(key)
