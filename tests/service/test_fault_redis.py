"""Fault: the session store (Redis) crashes mid-stream and comes back.

A private redis-server on its own free loopback port (never the shared one), with an fsync'ed
append-only file so a restart keeps what it acknowledged. While it is down the service answers
UNAVAILABLE / 503 naming the session store -- per frame, then for the stream, for new sessions
over gRPC and REST -- and once it is back the service recovers by itself: the client library
resumes the same session and every frame gets exactly one fix, equal to an uninterrupted stream.
(A replica killed mid-stream: tests/clients/test_resume.py::test_stream_survives_kill_9_of_its_replica.)
"""

from __future__ import annotations

import shutil
import socket
import subprocess
import threading
import time
import uuid

import cv2
import grpc
import httpx
import numpy as np
import pytest
import redis

from service_support import (
    CLIENT,
    CLIENT_KEY,
    OTHER,
    OTHER_KEY,
    WEST,
    Server,
    bright,
    drive_frames,
    jpeg,
    make_bundle,
    poison_encoder,
    strict_json,
)
from strm_protos import localizer_pb2 as lpb
from strm_protos import localizer_pb2_grpc

NORM = (47.99, 10.99, 48.03, 11.05)
C = dict(CLIENT)
STORE_DOWN = "session store (Redis) is unavailable"

pytestmark = [pytest.mark.e2e,  # a live server and a Redis it restarts
              pytest.mark.skipif(shutil.which("redis-server") is None, reason="needs redis-server")]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class RedisProc:
    """redis-server on a private port and directory; kill() is a crash (SIGKILL), start() a restart."""

    def __init__(self, workdir):
        self.dir, self.port, self.proc = workdir, free_port(), None

    def start(self, timeout: float = 20.0) -> RedisProc:
        self.proc = subprocess.Popen(
            ["redis-server", "--bind", "127.0.0.1", "--port", str(self.port), "--dir", str(self.dir), "--save", "",
             "--appendonly", "yes", "--appendfsync", "always", "--daemonize", "no"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        client = redis.Redis(port=self.port, socket_connect_timeout=1)
        deadline = time.monotonic() + timeout
        while True:
            try:
                if client.ping():
                    return self
            except redis.exceptions.RedisError:
                pass
            if self.proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"redis-server on port {self.port} did not start")
            time.sleep(0.02)

    def kill(self) -> None:
        if self.proc and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()

    @property
    def url(self) -> str:
        return f"redis://127.0.0.1:{self.port}/0"


@pytest.fixture()
def stack(tmp_path):
    from model_registry import Registry

    bundle = make_bundle(tmp_path / "west", "west", NORM, WEST, seed=81)
    reg = Registry(tmp_path / "registry")
    reg.upload(bundle)
    reg.close()
    (tmp_path / "redis").mkdir()
    rp = RedisProc(tmp_path / "redis").start()
    env = {"STRM_SESSION_BACKEND": "redis", "STRM_REDIS_URL": rp.url, "STRM_REDIS_PREFIX": f"fault-{uuid.uuid4().hex[:8]}:",
           "STRM_SESSION_LEASE_TTL_S": "1.0", "STRM_SESSION_LEASE_WAIT_S": "2.5"}
    srv = Server(tmp_path, tmp_path / "registry", env=env).start()
    yield srv, rp, bundle
    try:
        report = srv.stop()
        assert report["torch_imported"] is False
    finally:
        rp.kill()


def while_down(srv: Server) -> dict:
    """What a new caller sees while the store is down."""
    seen = {}
    r = httpx.post(f"{srv.rest}/v1/sessions", headers=C, json={"prior": {"lat": 48.01, "lon": 11.01}}, timeout=30)
    seen["rest"] = (r.status_code, r.json().get("message", ""), r.headers.get("retry-after"))
    with grpc.insecure_channel(srv.grpc_target) as ch:
        stub = localizer_pb2_grpc.LocalizerStub(ch)
        opening = lpb.StreamLocalizeRequest(open=lpb.SessionOpen(prior=lpb.Prior(lat=48.01, lon=11.01)))
        try:
            list(stub.StreamLocalize(iter([opening]), metadata=CLIENT, timeout=30))
            seen["grpc"] = ("OK", "")
        except grpc.RpcError as exc:
            seen["grpc"] = (exc.code().name, exc.details())
    seen["ready"] = httpx.get(f"{srv.rest}/readyz", timeout=10).status_code  # the process itself stays up
    return seen


def test_redis_restart_mid_stream_unavailable_then_recovers_by_itself(stack):
    from strm.runtime import Runtime, StreamLocalizer
    from strm_client import Client

    srv, rp, bundle = stack
    n, crash_at = 24, 8
    frames = [(3000.0 + i, jpeg(rgb)) for i, rgb in enumerate(drive_frames(n, seed=82))]
    events, results, seen = [], [], {}

    def outage():
        try:
            seen.update(while_down(srv))
        finally:
            rp.start()  # the same port and append-only file: the store comes back with what it acknowledged

    restarter = None
    with Client(srv.grpc_target, api_key=CLIENT_KEY) as client:
        # Several frames in flight: one the server processed and stored but could not answer gets the
        # stored answer when it is resent (the session keeps its answers by sequence number).
        stream = client.stream(iter(frames), prior=(48.01, 11.01), max_inflight=6,
                               on_event=lambda kind, info: events.append((kind, info)))
        for r in stream:
            results.append(r)
            if len(results) == crash_at:
                rp.kill()  # frames in flight
                restarter = threading.Thread(target=outage)
                restarter.start()
    restarter.join(60)

    # while it was down: clear answers, no 5xx, no UNKNOWN
    assert seen["rest"][0] == 503 and STORE_DOWN in seen["rest"][1] and seen["rest"][2], seen
    assert seen["grpc"][0] == "UNAVAILABLE" and STORE_DOWN in seen["grpc"][1], seen
    assert seen["ready"] == 200
    codes = [info["code"] for kind, info in events if kind == "reconnect"]
    assert codes and set(codes) == {"UNAVAILABLE"}, events
    assert any(STORE_DOWN in info["details"] for _, info in events), events
    # the stream resumed on its session: one fix per frame, none lost, none twice, equal to an uninterrupted stream
    assert [r.sequence for r in results] == list(range(1, n + 1))
    assert all(r.ok for r in results), [(r.sequence, r.code, r.message) for r in results if not r.ok]
    assert len({r.session_id for r in results}) == 1 and stream.reconnects >= 1
    sl = StreamLocalizer(Runtime(bundle))
    want = [sl.push_frame(t, cv2.cvtColor(cv2.imdecode(np.frombuffer(d, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB))
            for t, d in frames]
    assert np.allclose([[r.fix.lat, r.fix.lon] for r in results], [[f.lat, f.lon] for f in want], atol=1e-6)
    assert [r.buffer_fill for r in results] == [min(4, i + 1) for i in range(n)]
    # and new sessions work again, without restarting the service
    r = httpx.post(f"{srv.rest}/v1/sessions", headers=C, json={"prior": {"lat": 48.01, "lon": 11.01}}, timeout=30)
    assert r.status_code == 201, r.text
    info = httpx.get(f"{srv.rest}/v1/sessions/{results[0].session_id}", headers=C, timeout=30).json()
    # A save that Redis applied but whose reply the crash cut off is answered UNAVAILABLE and resent: the
    # resent frames get their stored answers, so no frame was processed twice.
    assert info["frames"] == n and info["last_fix"]["t"] == frames[-1][0], info
    # the owner came back with the session (the append-only file): another key still gets 404 / NOT_FOUND
    sid = results[0].session_id
    assert httpx.get(f"{srv.rest}/v1/sessions/{sid}", headers=dict(OTHER), timeout=30).status_code == 404
    with grpc.insecure_channel(srv.grpc_target) as ch:
        stub = localizer_pb2_grpc.LocalizerStub(ch)
        with pytest.raises(grpc.RpcError) as err:
            list(stub.StreamLocalize(iter([lpb.StreamLocalizeRequest(open=lpb.SessionOpen(session_id=sid))]),
                                     metadata=OTHER, timeout=30))
        assert err.value.code() == grpc.StatusCode.NOT_FOUND


def test_a_model_fault_in_one_keys_session_poisons_no_stored_session(tmp_path):
    """Fault: `other`'s pinned model gives NaN on some frames. Those frames fail (naming the model);
    nothing non-finite reaches Redis: its session resumes on a second replica and localises, and the
    `client` key's session beside it is untouched."""
    from model_registry import Registry

    reg = Registry(tmp_path / "registry")
    reg.upload(make_bundle(tmp_path / "west", "west", NORM, WEST, seed=81))
    reg.upload(poison_encoder(make_bundle(tmp_path / "nanenc", "nanenc", NORM, WEST, seed=81), float("nan")))
    reg.close()
    (tmp_path / "redis").mkdir()
    rp = RedisProc(tmp_path / "redis").start()
    env = {"STRM_SESSION_BACKEND": "redis", "STRM_REDIS_URL": rp.url, "STRM_REDIS_PREFIX": f"fault-{uuid.uuid4().hex[:8]}:"}
    one = Server(tmp_path, tmp_path / "registry", env=env, name="one").start()
    two = Server(tmp_path, tmp_path / "registry", env=env, name="two").start()
    rgbs = drive_frames(10, seed=12)

    def files(idx, poisoned=()):
        return [("images", (f"{i}.jpg", jpeg(bright(rgbs[i]) if i in poisoned else rgbs[i]), "image/jpeg"))
                for i in idx]

    def stamps(idx):
        return {"timestamps": ",".join(str(i + 1) for i in idx)}

    try:
        b = httpx.Client(headers={"Authorization": f"Bearer {OTHER_KEY}"}, timeout=60)
        a = httpx.Client(headers={"Authorization": f"Bearer {CLIENT_KEY}"}, timeout=60)
        b_sid = b.post(f"{one.rest}/v1/sessions", json={"model": "nanenc"}).json()["session_id"]
        a_sid = a.post(f"{one.rest}/v1/sessions", json={"model": "west"}).json()["session_id"]
        r = b.post(f"{one.rest}/v1/sessions/{b_sid}/frames", files=files(range(5), poisoned=(2, 3)), data=stamps(range(5)))
        results = strict_json(r.text)["results"]
        assert [x["status"]["code"] for x in results] == [200, 200, 500, 500, 200]
        assert all(x["status"]["model"] == "nanenc@1" for x in results[2:4])
        r = a.post(f"{one.rest}/v1/sessions/{a_sid}/frames", files=files(range(5)), data=stamps(range(5)))
        assert [x["status"]["code"] for x in strict_json(r.text)["results"]] == [200] * 5
        # The second replica reads both sessions from Redis: finite, and they go on.
        for client, sid, model in ((b, b_sid, "nanenc@1"), (a, a_sid, "west@1")):
            info = strict_json(client.get(f"{two.rest}/v1/sessions/{sid}").text)
            assert info["model"] == model and info["last_fix"]["t"] == 5.0
            r = client.post(f"{two.rest}/v1/sessions/{sid}/frames", files=files(range(5, 10)), data=stamps(range(5, 10)))
            assert [x["status"]["code"] for x in strict_json(r.text)["results"]] == [200] * 5
        assert b.get(f"{two.rest}/v1/sessions/{b_sid}").json()["frames"] == 8  # the two failed frames left no trace
    finally:
        for srv in (one, two):
            srv.stop()
        rp.kill()
