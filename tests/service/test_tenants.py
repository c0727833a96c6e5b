"""Tenant isolation and per-key quotas, end to end: real `strm serve` processes, REST and gRPC over
loopback, on both session backends (memory and a real Redis).

Two ordinary `localize` keys (CLIENT_KEY and OTHER_KEY) and an `admin` key. A session belongs to
the key that opened it: to the other key it answers exactly like an id that does not exist, on
read, push, resume and delete, even while its owner streams; admin may read and end any. The
operator routes show a key only its own sessions, and frames and GMPs go with the session. A
resent sequence number gets the stored answer (exactly once). Each key has its own quota of open
sessions and of frames in flight, so one key cannot lock another out. A stream that only opens
and then sends nothing is closed by the idle timeout with a status that says so.
"""

from __future__ import annotations

import queue
import time
import uuid

import grpc
import httpx
import pytest
import redis

from service_support import (
    ADMIN_KEY,
    CLIENT,
    CLIENT_KEY,
    OTHER,
    OTHER_KEY,
    WEST,
    Server,
    drive_frames,
    frame_msg,
    grpc_stubs,
    jpeg,
    make_bundle,
)
from strm_protos import localizer_pb2 as lpb

pytestmark = pytest.mark.e2e  # live servers on memory and Redis stores

REDIS_URL = "redis://127.0.0.1:6379/0"
NORM = (47.99, 10.99, 48.03, 11.05)
H = {"client": {"Authorization": f"Bearer {CLIENT_KEY}"}, "other": {"Authorization": f"Bearer {OTHER_KEY}"},
     "admin": {"Authorization": f"Bearer {ADMIN_KEY}"}}
UNKNOWN = "no-such-session-" + uuid.uuid4().hex[:12]  # a well-formed id nobody holds
PRIOR = {"prior": {"lat": 48.01, "lon": 11.01}}


def _start(request, name: str, **env) -> Server:
    """A server with west@1 on the session backend request.param (srv.backend); a Redis one gets a key prefix of
    its own (srv.prefix), whose keys conftest.py's `redis_namespace` removes after the module."""
    from model_registry import Registry

    backend = request.param
    work = request.getfixturevalue("tmp_path_factory").mktemp(f"tenants-{name}-{backend}")
    reg = Registry(work / "registry")
    reg.upload(make_bundle(work / "west", "west", NORM, WEST, seed=91))
    reg.close()
    prefix = None
    settings = {f"STRM_{k.upper()}": str(v) for k, v in env.items()}
    if backend == "redis":
        prefix = request.getfixturevalue("redis_namespace")("strm-tenants")
        settings.update({"STRM_SESSION_BACKEND": "redis", "STRM_REDIS_URL": REDIS_URL, "STRM_REDIS_PREFIX": prefix})
    srv = request.getfixturevalue("start_module_server")(work, env=settings, name=f"{name}-{backend}")
    srv.backend, srv.prefix = backend, prefix
    return srv


@pytest.fixture(scope="module", params=["memory", "redis"])
def server(request):
    srv = _start(request, "main", max_frames_per_request=8, max_inflight_per_principal=4)
    yield srv
    srv.stop()


@pytest.fixture(scope="module", params=["memory", "redis"])
def short_ttl(request):
    """Sessions expire 3 s after their last use; at most 4 sessions, each key 2 of them, none kept for an admin."""
    srv = _start(request, "ttl", session_idle_ttl_s=3.0, max_sessions=4, max_sessions_per_principal=2,
                 admin_reserved_sessions=0)
    yield srv
    srv.stop()


def _frames(n: int, seed: int, t0: float = 10.0) -> list[tuple[float, bytes]]:
    return [(t0 + i, jpeg(rgb)) for i, rgb in enumerate(drive_frames(n, seed=seed))]


def _files(frames) -> list:
    return [("images", (f"f{i}.jpg", data, "image/jpeg")) for i, (_, data) in enumerate(frames)]


def _push(http, who: str, sid: str, frames, sequences=None) -> httpx.Response:
    data = {"timestamps": ",".join(str(t) for t, _ in frames)}
    if sequences is not None:
        data["sequences"] = ",".join(str(s) for s in sequences)
    return http.post(f"/v1/sessions/{sid}/frames", headers=H[who], files=_files(frames), data=data)


def _open(http, who: str) -> str:
    r = http.post("/v1/sessions", headers=H[who], json=PRIOR)
    assert r.status_code == 201, r.text
    return r.json()["session_id"]


class Stream:
    """A StreamLocalize fed one message at a time, so it can stay open while others probe its session."""

    def __init__(self, target: str, metadata, opening: lpb.SessionOpen, timeout: float = 60):
        self.channel, loc, _ = grpc_stubs(target)
        self.q: queue.Queue = queue.Queue()
        self.q.put(lpb.StreamLocalizeRequest(open=opening))
        self.responses = loc.StreamLocalize(iter(self.q.get, None), metadata=metadata, timeout=timeout)

    def send(self, t: float, data: bytes, seq: int):
        self.q.put(lpb.StreamLocalizeRequest(frame=frame_msg(data, t, seq)))
        return next(self.responses).result

    def close(self) -> list:
        self.q.put(None)
        rest = list(self.responses)
        self.channel.close()
        return rest


def _resume_error(target: str, metadata, sid: str) -> grpc.RpcError:
    channel, loc, _ = grpc_stubs(target)
    try:
        data = jpeg(drive_frames(1, seed=99)[0])
        with pytest.raises(grpc.RpcError) as err:
            list(loc.StreamLocalize(iter([lpb.StreamLocalizeRequest(open=lpb.SessionOpen(session_id=sid)),
                                          lpb.StreamLocalizeRequest(frame=frame_msg(data, 99.0, 1))]),
                                    metadata=metadata, timeout=30))
        return err.value
    finally:
        channel.close()


def _same_as_unknown(r: httpx.Response, unknown: httpx.Response, sid: str) -> None:
    """The answer for another key's session is the answer for an id nobody holds, byte for byte (but the id)."""
    assert r.status_code == unknown.status_code == 404, r.text
    assert r.text.replace(sid, UNKNOWN) == unknown.text


# ----------------------------------------------------------------------------- ownership


def test_another_key_gets_not_found_like_an_unknown_id(server):
    with httpx.Client(base_url=server.rest, timeout=60) as http:
        sid = _open(http, "client")
        assert _push(http, "client", sid, _frames(2, seed=92)).status_code == 200
        frames = _frames(1, seed=93, t0=20.0)
        for method, path in (("GET", ""), ("DELETE", "")):
            _same_as_unknown(http.request(method, f"/v1/sessions/{sid}{path}", headers=H["other"]),
                             http.request(method, f"/v1/sessions/{UNKNOWN}{path}", headers=H["other"]), sid)
        _same_as_unknown(_push(http, "other", sid, frames), _push(http, "other", UNKNOWN, frames), sid)
        # gRPC resume with the other key's session id: NOT_FOUND, the same words as for an unknown id
        theirs, unknown = _resume_error(server.grpc_target, OTHER, sid), _resume_error(server.grpc_target, OTHER, UNKNOWN)
        assert theirs.code() == unknown.code() == grpc.StatusCode.NOT_FOUND
        assert theirs.details().replace(sid, UNKNOWN) == unknown.details()
        # none of it touched the owner's session
        info = http.get(f"/v1/sessions/{sid}", headers=H["client"]).json()
        assert info["frames"] == 2 and info["buffer_entries"] == 2
        # admin may read and end any session
        assert http.get(f"/v1/sessions/{sid}", headers=H["admin"]).json()["frames"] == 2
        assert http.delete(f"/v1/sessions/{sid}", headers=H["admin"]).status_code == 204
        assert http.get(f"/v1/sessions/{sid}", headers=H["client"]).status_code == 404


def test_another_key_cannot_touch_a_session_while_its_owner_streams(server):
    frames = _frames(4, seed=94)
    mine = Stream(server.grpc_target, CLIENT, lpb.SessionOpen(prior=lpb.Prior(lat=48.01, lon=11.01)))
    try:
        first = mine.send(*frames[0], 1)
        sid = first.session_id
        assert first.status.code == 0
        with httpx.Client(base_url=server.rest, timeout=60) as http:
            # not 409 "in use by a live stream": that would say the session exists
            _same_as_unknown(_push(http, "other", sid, frames[1:2]), _push(http, "other", UNKNOWN, frames[1:2]), sid)
            _same_as_unknown(http.delete(f"/v1/sessions/{sid}", headers=H["other"]),
                             http.delete(f"/v1/sessions/{UNKNOWN}", headers=H["other"]), sid)
            # not ABORTED after waiting for the lease: NOT_FOUND, at once
            assert _resume_error(server.grpc_target, OTHER, sid).code() == grpc.StatusCode.NOT_FOUND
        rest = [mine.send(*frames[i], i + 1) for i in range(1, 4)]
        assert [r.status.code for r in rest] == [0, 0, 0] and [r.buffer_fill for r in rest] == [2, 3, 4]
    finally:
        assert mine.close() == []


def test_a_key_lists_its_own_sessions_and_admin_lists_all(server):
    with httpx.Client(base_url=server.rest, timeout=60) as http:
        mine, theirs = _open(http, "client"), _open(http, "other")

        def listed(who):
            r = http.get("/v1/sessions", headers=H[who], params={"limit": 1000})
            assert r.status_code == 200, r.text
            return r.json()["sessions"]

        assert mine in {x["session_id"] for x in listed("client")} and theirs not in {x["session_id"] for x in listed("client")}
        assert theirs in {x["session_id"] for x in listed("other")} and mine not in {x["session_id"] for x in listed("other")}
        everyone = {x["session_id"]: x["principal"] for x in listed("admin")}
        assert everyone[mine] == "client" and everyone[theirs] == "other"
        assert http.delete(f"/v1/sessions/{mine}", headers=H["client"]).status_code == 204
        assert http.delete(f"/v1/sessions/{theirs}", headers=H["admin"]).status_code == 204  # admin ends any
        assert not {mine, theirs} & {x["session_id"] for x in listed("admin")}


def test_admin_ends_a_session_while_its_owner_streams(server):
    frames = _frames(3, seed=102)
    s = Stream(server.grpc_target, CLIENT, lpb.SessionOpen(prior=lpb.Prior(lat=48.01, lon=11.01)))
    try:
        sid = s.send(*frames[0], 1).session_id
        with httpx.Client(base_url=server.rest, timeout=60) as http:
            assert http.delete(f"/v1/sessions/{sid}", headers=H["admin"]).status_code == 204
        # the stream learns it at its next frame (or lease renewal): NOT_FOUND, saying the session was ended
        s.q.put(lpb.StreamLocalizeRequest(frame=frame_msg(frames[1][1], frames[1][0], 2)))
        with pytest.raises(grpc.RpcError) as err:
            for resp in s.responses:
                assert resp.result.status.code == grpc.StatusCode.NOT_FOUND.value[0]
        assert err.value.code() == grpc.StatusCode.NOT_FOUND and "was ended" in err.value.details()
    finally:
        s.q.put(None)
        s.channel.close()


def test_tracks_show_a_key_only_its_own_sessions_and_go_with_the_session(server):
    with httpx.Client(base_url=server.rest, timeout=60) as http:
        sids = {}
        for who, md, seed in (("client", CLIENT, 95), ("other", OTHER, 96)):
            s = Stream(server.grpc_target, md, lpb.SessionOpen(prior=lpb.Prior(lat=48.01, lon=11.01)))
            sids[who] = [s.send(t, d, i + 1) for i, (t, d) in enumerate(_frames(3, seed=seed))][0].session_id
            s.close()

        def listed(who):
            r = http.get("/v1/tracks", headers=H[who])
            assert r.status_code == 200, r.text
            return {s["session_id"] for s in r.json()["sessions"]}

        assert sids["client"] in listed("client") and sids["other"] not in listed("client")
        assert sids["other"] in listed("other") and sids["client"] not in listed("other")
        assert {sids["client"], sids["other"]} <= listed("admin")
        for image in ("frame.jpg", "gmp.png"):
            assert http.get(f"/v1/tracks/{sids['client']}/{image}", headers=H["client"]).status_code == 200
            theirs = http.get(f"/v1/tracks/{sids['client']}/{image}", headers=H["other"])
            unknown = http.get(f"/v1/tracks/{UNKNOWN}/{image}", headers=H["other"])
            _same_as_unknown(theirs, unknown, sids["client"])
        assert http.get(f"/v1/tracks/{sids['other']}/frame.jpg", headers=H["admin"]).status_code == 200
        # deleted: its frames and GMPs are gone, for everyone
        assert http.delete(f"/v1/sessions/{sids['client']}", headers=H["client"]).status_code == 204
        for who in ("client", "admin"):
            assert sids["client"] not in listed(who)
            for image in ("frame.jpg", "gmp.png"):
                assert http.get(f"/v1/tracks/{sids['client']}/{image}", headers=H[who]).status_code == 404
        if server.backend == "redis":
            # ended where this replica did not see it (expired in Redis, or deleted through another replica)
            redis.Redis.from_url(REDIS_URL).delete(f"{server.prefix}session:{sids['other']}")
            assert http.get(f"/v1/tracks/{sids['other']}/frame.jpg", headers=H["other"]).status_code == 404
            assert sids["other"] not in listed("admin")


# ----------------------------------------------------------------------------- exactly once


def _fix(r: dict) -> dict:
    return {k: r[k] for k in ("sequence", "t", "model", "buffer_fill", "warming", "fix")}


def test_a_resent_sequence_gets_the_stored_answer_over_rest(server):
    frames = _frames(4, seed=97)  # (4: the key's in-flight quota on this server)
    with httpx.Client(base_url=server.rest, timeout=60) as http:
        sid = _open(http, "client")
        first = _push(http, "client", sid, frames[:3], sequences=[1, 2, 3]).json()["results"]
        # 2 and 3 again (as after a lost reply), then 4: 2 and 3 are answered from the session
        again = _push(http, "client", sid, frames[1:], sequences=[2, 3, 4]).json()["results"]
        assert [_fix(r) for r in again[:2]] == [_fix(r) for r in first[1:]]
        assert http.get(f"/v1/sessions/{sid}", headers=H["client"]).json()["frames"] == 4  # not 6
        # and the whole is one uninterrupted stream
        ref = _open(http, "client")
        want = _push(http, "client", ref, frames, sequences=[1, 2, 3, 4]).json()["results"]
        assert [_fix(r) for r in first + again[2:]] == [_fix(r) for r in want]
        r = _push(http, "client", ref, frames[:1], sequences=["0"])
        assert r.status_code == 422 and "sequence" in r.json()["message"]
        for s in (sid, ref):
            http.delete(f"/v1/sessions/{s}", headers=H["client"])


def _result(r) -> tuple:
    return (r.sequence, r.status.code, r.model, r.buffer_fill, r.warming, r.fix.lat, r.fix.lon,
            r.fix.horizontal_accuracy_m)


def test_a_resent_sequence_gets_the_stored_answer_over_grpc(server):
    frames = _frames(6, seed=98)
    opening = lpb.SessionOpen(prior=lpb.Prior(lat=48.01, lon=11.01))
    s = Stream(server.grpc_target, CLIENT, opening)
    first = [s.send(t, d, i + 1) for i, (t, d) in enumerate(frames[:4])]
    s.close()
    sid = first[0].session_id
    # resume and resend 3 and 4 (answered, but say the answers were lost), then 5 and 6
    s = Stream(server.grpc_target, CLIENT, lpb.SessionOpen(session_id=sid))
    again = [s.send(*frames[i], i + 1) for i in range(2, 6)]
    s.close()
    assert [_result(r) for r in again[:2]] == [_result(r) for r in first[2:]]
    s = Stream(server.grpc_target, CLIENT, opening)
    want = [s.send(t, d, i + 1) for i, (t, d) in enumerate(frames)]
    s.close()
    assert [_result(r) for r in first + again[2:]] == [_result(r) for r in want]
    with httpx.Client(base_url=server.rest, timeout=60) as http:
        assert http.get(f"/v1/sessions/{sid}", headers=H["client"]).json()["frames"] == 6


# ----------------------------------------------------------------------------- quotas and the idle timeout


def test_frames_in_flight_are_bounded_per_key(server):
    """max_inflight_per_principal=4: a request of 5 frames is refused, naming the quota, on both adapters;
    a stream is slowed to the quota instead (every frame answered); the other key is not affected."""
    frames = _frames(8, seed=100)
    with httpx.Client(base_url=server.rest, timeout=60) as http:
        r = http.post("/v1/localize", headers=H["client"], files=_files(frames[:5]),
                      data={"timestamps": ",".join(str(t) for t, _ in frames[:5]), **{"lat": "48.01", "lon": "11.01"}})
        assert r.status_code == 429 and "max_inflight_per_principal" in r.json()["message"], r.text
        assert "Retry-After" in r.headers
        r = http.post("/v1/localize", headers=H["other"], files=_files(frames[:4]),
                      data={"timestamps": ",".join(str(t) for t, _ in frames[:4]), "lat": "48.01", "lon": "11.01"})
        assert r.status_code == 200 and all(x["status"]["code"] == 200 for x in r.json()["results"]), r.text
    channel, loc, _ = grpc_stubs(server.grpc_target)
    try:
        with pytest.raises(grpc.RpcError) as err:
            loc.Localize(lpb.LocalizeRequest(frames=[frame_msg(d, t, i + 1) for i, (t, d) in enumerate(frames[:5])],
                                             prior=lpb.Prior(lat=48.01, lon=11.01)), metadata=CLIENT, timeout=30)
        assert err.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
        assert "max_inflight_per_principal" in err.value.details()
        # a stream sends all 8 at once (stream_max_inflight is 8): backpressure, not refusals
        msgs = [lpb.StreamLocalizeRequest(open=lpb.SessionOpen(prior=lpb.Prior(lat=48.01, lon=11.01)))]
        msgs += [lpb.StreamLocalizeRequest(frame=frame_msg(d, t, i + 1)) for i, (t, d) in enumerate(frames)]
        out = [m.result for m in loc.StreamLocalize(iter(msgs), metadata=CLIENT, timeout=60)]
        assert [r.sequence for r in out] == list(range(1, 9)) and all(r.status.code == 0 for r in out), out
    finally:
        channel.close()


def test_one_key_at_its_session_quota_does_not_lock_out_another(short_ttl):
    with httpx.Client(base_url=short_ttl.rest, timeout=60) as http:
        mine = [_open(http, "client"), _open(http, "client")]
        r = http.post("/v1/sessions", headers=H["client"], json=PRIOR)
        assert r.status_code == 429 and "max_sessions_per_principal" in r.json()["message"], r.text
        theirs = _open(http, "other")  # the other key still gets a session
        # the same over gRPC: the full key is refused, the other opens a stream
        channel, loc, _ = grpc_stubs(short_ttl.grpc_target)
        try:
            opening = lpb.StreamLocalizeRequest(open=lpb.SessionOpen(prior=lpb.Prior(lat=48.01, lon=11.01)))
            frame = lpb.StreamLocalizeRequest(frame=frame_msg(jpeg(drive_frames(1, seed=103)[0]), 1.0, 1))
            with pytest.raises(grpc.RpcError) as err:
                list(loc.StreamLocalize(iter([opening, frame]), metadata=CLIENT, timeout=30))
            assert err.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
            assert "max_sessions_per_principal" in err.value.details()
            out = [m.result for m in loc.StreamLocalize(iter([opening, frame]), metadata=OTHER, timeout=30)]
            assert out[0].status.code == 0
        finally:
            channel.close()
        assert http.delete(f"/v1/sessions/{out[0].session_id}", headers=H["other"]).status_code == 204
        for who, sid in [("client", s) for s in mine] + [("other", theirs)]:
            assert http.delete(f"/v1/sessions/{sid}", headers=H[who]).status_code == 204


@pytest.fixture(scope="module", params=["memory", "redis"])
def crowded(request):
    """At most 10 sessions, each key as many as it likes: only the admin's reserve is left to the admin."""
    srv = _start(request, "crowded", max_sessions=10, max_sessions_per_principal=10)
    yield srv
    srv.stop()


def test_keys_that_take_every_session_they_may_leave_the_admin_its_reserve(crowded):
    """Two keys filling the server between them never lock out an admin: the last 1 % (at least one
    session) is for a key with the admin scope."""
    with httpx.Client(base_url=crowded.rest, timeout=60) as http:
        held = [("client" if i % 2 else "other", _open(http, "client" if i % 2 else "other")) for i in range(9)]
        r = http.post("/v1/sessions", headers=H["client"], json=PRIOR)
        assert r.status_code == 503 and "maximum of 9 sessions" in r.json()["message"], r.text
        admin = _open(http, "admin")
        for who, sid in held + [("admin", admin)]:
            assert http.delete(f"/v1/sessions/{sid}", headers=H[who]).status_code == 204


def test_the_default_quotas_leave_room_for_other_keys():
    from service.settings import ServiceSettings

    s = ServiceSettings(max_sessions=10_000)
    assert s.sessions_per_principal == 1000  # two keys at their quota hold a fifth of the slots
    assert s.session_limit_for({"localize"}) == 9_900 and s.session_limit_for({"admin"}) == 10_000


def test_a_stream_that_only_opens_is_closed_by_the_idle_timeout(short_ttl):
    s = Stream(short_ttl.grpc_target, CLIENT, lpb.SessionOpen(prior=lpb.Prior(lat=48.01, lon=11.01)))
    try:
        with pytest.raises(grpc.RpcError) as err:
            next(s.responses)  # nothing sent after `open`: the server ends the stream
        assert err.value.code() == grpc.StatusCode.DEADLINE_EXCEEDED
        assert "idle timeout" in err.value.details() and "session_idle_ttl_s" in err.value.details()
    finally:
        s.q.put(None)
        s.channel.close()


def test_frames_and_gmps_expire_with_the_session(short_ttl):
    with httpx.Client(base_url=short_ttl.rest, timeout=60) as http:
        s = Stream(short_ttl.grpc_target, CLIENT, lpb.SessionOpen(prior=lpb.Prior(lat=48.01, lon=11.01)))
        sid = [s.send(t, d, i + 1) for i, (t, d) in enumerate(_frames(2, seed=101))][0].session_id
        s.close()
        assert http.get(f"/v1/tracks/{sid}/frame.jpg", headers=H["client"]).status_code == 200
        deadline = time.monotonic() + 60
        while http.get(f"/v1/sessions/{sid}", headers=H["client"]).status_code != 404:  # the idle TTL ends it
            assert time.monotonic() < deadline, "the session never expired"
            time.sleep(0.5)
        for image in ("frame.jpg", "gmp.png"):
            assert http.get(f"/v1/tracks/{sid}/{image}", headers=H["client"]).status_code == 404
            assert http.get(f"/v1/tracks/{sid}/{image}", headers=H["admin"]).status_code == 404
        assert sid not in {x["session_id"] for x in http.get("/v1/tracks", headers=H["admin"]).json()["sessions"]}
