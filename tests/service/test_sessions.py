"""Unit tests of service/sessions.py: a session's state (its bytes, bounds and owner) and the stores that
hold it (in memory and on the shared Redis), with their limits, leases and expiry."""

from __future__ import annotations

import struct
import time
import uuid

import numpy as np
import pytest
import redis

from model_registry.errors import ValidationFailed
from service.errors import Overloaded, SessionBusy, SessionNotFound
from service.sessions import MemorySessionStore, RecentFrames, RedisSessionStore, SessionState, check_session_id
from strm.runtime.buffer import WindowBuffer


def _state(seq_len=4, d=8, n=6) -> SessionState:
    buf = WindowBuffer(seq_len, 1.0, d)
    for i in range(n):
        buf.add(10.0 + i, np.full(d, i, np.float32))
    recent = RecentFrames(3, 0.9, [(12.0, b"a" * 10), (13.0, b"bb")])
    return SessionState(session_id="sess-0001", model_ref="west@1", buffer=buf, recent=recent, frames=n,
                        last_fix=(15.0, 48.0, 11.0, 3.0), prior=(48.0, 11.0, 50.0))


def test_session_state_round_trips_and_is_bounded():
    st = _state()
    back = SessionState.from_bytes(st.to_bytes())
    assert back.model_ref == "west@1" and back.last_fix == st.last_fix and back.prior == st.prior
    assert back.recent.items == st.recent.items
    w0, w1 = st.buffer.window_at(15.0), back.buffer.window_at(15.0)
    assert np.array_equal(w0.mu, w1.mu) and w0.fill == w1.fill == 4
    # bounded: a long stream keeps at most max_entries latents and `capacity` frames
    big = _state(n=500)
    big.recent = RecentFrames(3, 0.9)
    for i in range(100):
        big.recent.offer(float(i), b"x" * 100)
    assert len(big.buffer) <= big.buffer.max_entries and len(big.recent.items) == 3
    assert big.nbytes <= big.buffer.max_nbytes + 3 * (100 + 12) + 1024
    with pytest.raises(ValueError):
        SessionState.from_bytes(st.to_bytes()[:-1])


def test_the_course_the_maps_radius_reads_is_stored_with_the_session():
    from strm.runtime.latent_map import MapTrack

    st = _state()
    assert SessionState.from_bytes(st.to_bytes()).map_track is None
    track = MapTrack(15.0, 48.0, 11.0, 14.0, 47.9999, 11.0, float("nan"))
    st.record_fix(16.0, 48.0001, 11.0, 2.0, 7, map_track=track)
    back = SessionState.from_bytes(st.to_bytes())
    assert MapTrack(*back.map_track)[:6] == track[:6] and np.isnan(back.map_track[6])
    st.record_fix(17.0, 48.0002, 11.0, 2.0, 8, map_track=track._replace(wobble_ms=2.5))
    assert SessionState.from_bytes(st.to_bytes()).map_track[6] == 2.5


def test_recent_frames_keep_about_one_per_interval():
    r = RecentFrames(4, 0.9)
    kept = [r.offer(t, b"f") for t in np.arange(0, 3.01, 0.25)]
    assert sum(kept) == 4 and [t for t, _ in r.items] == [0.0, 1.0, 2.0, 3.0]


def test_session_id_format():
    assert check_session_id("abcDEF12_-")
    for bad in ("short", "../../etc/passwd", "a" * 65, "with space!"):
        with pytest.raises(ValidationFailed):
            check_session_id(bad)


# ----------------------------------------------------------------------------- stores


def test_memory_store_limits_ttl_and_lease():
    now = [0.0]
    store = MemorySessionStore(max_sessions=2, idle_ttl_s=10.0, clock=lambda: now[0])
    store.create(_state(), "o1")
    store.create(SessionState(session_id="sess-0002"), "o2")
    with pytest.raises(Overloaded):
        store.create(SessionState(session_id="sess-0003"), "o3")
    with pytest.raises(SessionBusy):
        store.acquire("sess-0001", "other", wait_s=0.0)  # o1 holds it
    with pytest.raises(SessionBusy):
        store.save(_state(), "other")
    store.release("sess-0001", "o1")
    assert store.acquire("sess-0001", "o4", wait_s=0.0).model_ref == "west@1"
    store.release("sess-0001", "o4")
    store.release("sess-0002", "o2")
    now[0] = 11.0  # idle past the TTL
    with pytest.raises(SessionNotFound):
        store.acquire("sess-0001", "o5", wait_s=0.0)
    assert store.count() == 0


@pytest.fixture
def redis_store(redis_url):  # redis_url: conftest.py's, the shared Redis (or a failure that says it is missing)
    prefix = f"strm-test-{uuid.uuid4().hex[:8]}:"
    client = redis.Redis.from_url(redis_url)
    store = RedisSessionStore(redis_url, prefix, max_sessions=2, idle_ttl_s=5.0, lease_ttl_s=0.3)
    yield store
    for key in client.scan_iter(f"{prefix}*"):
        client.delete(key)
    assert not list(client.scan_iter(f"{prefix}*"))
    store.close()


def test_redis_store_fences_writes_with_the_lease(redis_store):
    store = redis_store
    st = _state()
    store.create(st, "replica-a:1")
    with pytest.raises(ValidationFailed):
        store.create(st, "replica-a:2")  # the id exists
    # another owner cannot take it while the lease is renewed, nor write it
    assert store.renew(st.session_id, "replica-a:1")
    with pytest.raises(SessionBusy):
        store.acquire(st.session_id, "replica-b:1", wait_s=0.05)
    with pytest.raises(SessionBusy):
        store.save(st, "replica-b:1")
    st.frames = 42
    assert store.save(st, "replica-a:1") > 0
    # replica a dies: its lease lapses and b takes the session over with the state as last written
    got = store.acquire(st.session_id, "replica-b:1", wait_s=2.0)
    assert got.frames == 42 and np.array_equal(got.buffer.window_at(15.0).mu, st.buffer.window_at(15.0).mu)
    with pytest.raises(SessionBusy):
        store.save(st, "replica-a:1")  # a zombie a can no longer write
    store.release(st.session_id, "replica-b:1")
    assert store.acquire(st.session_id, "replica-c:1", wait_s=0.0).frames == 42  # released: no wait
    assert store.count() == 1
    store.create(SessionState(session_id="sess-0002"), "x:1")
    with pytest.raises(Overloaded):
        store.create(SessionState(session_id="sess-0003"), "x:2")
    assert store.delete(st.session_id) and store.count() == 1
    with pytest.raises(SessionNotFound):
        store.peek(st.session_id)


def test_session_state_keeps_its_owner_and_a_bounded_set_of_answers():
    st = _state()
    st.principal = "fleet-a"
    for seq in range(1, 11):
        st.remember(seq, {"lat": 48.0 + seq * 1e-6}, capacity=4)
    assert list(st.answers) == [7, 8, 9, 10]  # the newest 4
    back = SessionState.from_bytes(st.to_bytes())
    assert back.principal == "fleet-a" and back.answers == st.answers
    assert back.owned_by("fleet-a") and back.owned_by(None) and not back.owned_by("fleet-b")


def test_a_session_stored_before_owners_is_still_read():
    """STRMSS2 (before owners and stored answers): read, with no owner and no answers."""
    import json

    blob = _state().to_bytes()
    hlen, blen, tlen = struct.unpack_from("<III", blob, 8)
    meta = json.loads(blob[20:20 + hlen])
    del meta["principal"], meta["answers"], meta["map_track"]
    header = json.dumps(meta).encode()
    old = b"STRMSS2\n" + struct.pack("<III", len(header), blen, tlen) + header + blob[20 + hlen:]
    back = SessionState.from_bytes(old)
    assert back.principal is None and back.answers == {} and back.frames == 6
    assert back.owned_by("anyone")  # an unowned legacy session: the first principal to attach claims it


def _owned(sid: str, principal: str) -> SessionState:
    return SessionState(session_id=sid, principal=principal)


@pytest.mark.parametrize("backend", ["memory", "redis"])
def test_stores_hide_another_principals_session_and_count_per_principal(backend, redis_store):
    if backend == "memory":
        store = MemorySessionStore(max_sessions=3, idle_ttl_s=10.0, max_per_principal=2)
    else:
        store = RedisSessionStore("redis://127.0.0.1:6379/0", redis_store.prefix, 3, idle_ttl_s=5.0, lease_ttl_s=0.3,
                                  max_per_principal=2)
    store.create(_owned("sess-a-001", "a"), "o:1")
    store.create(_owned("sess-a-002", "a"), "o:2")
    with pytest.raises(Overloaded, match="max_sessions_per_principal"):
        store.create(_owned("sess-a-003", "a"), "o:3")
    store.create(_owned("sess-b-001", "b"), "o:4")  # b is not locked out by a
    with pytest.raises(Overloaded, match="maximum of 3 sessions"):
        store.create(_owned("sess-c-001", "c"), "o:5")
    store.release("sess-a-001", "o:1")
    for call in (lambda: store.peek("sess-a-001", "b"), lambda: store.acquire("sess-a-001", "o:6", 0.0, "b")):
        with pytest.raises(SessionNotFound, match="unknown or expired"):
            call()
    with pytest.raises(SessionNotFound, match="unknown or expired"):  # held by o:2: still NOT_FOUND, not busy
        store.acquire("sess-a-002", "o:7", 0.0, "b")
    assert store.delete("sess-a-001", "b") is False and store.peek("sess-a-001", "a").principal == "a"
    assert store.acquire("sess-a-001", "o:8", 0.0, "a").principal == "a"
    assert store.peek("sess-b-001", None).principal == "b"  # None: any owner (admin)
    assert [sid for sid, _ in store.list("a")] == ["sess-a-001", "sess-a-002"]
    assert dict(store.list(None)) == {"sess-a-001": "a", "sess-a-002": "a", "sess-b-001": "b"}
    assert store.alive(["sess-a-001", "sess-zzz-01"]) == {"sess-a-001"}
    assert store.delete("sess-a-002", None)  # admin ends any; a may open another now
    store.create(_owned("sess-a-003", "a"), "o:9")
    with pytest.raises(SessionNotFound, match="was ended"):  # deleted while attached
        store.delete("sess-a-001", "a")
        store.save(_owned("sess-a-001", "a"), "o:8")


def test_redis_store_expires_idle_sessions(redis_store):
    store = RedisSessionStore("redis://127.0.0.1:6379/0", redis_store.prefix, 10, idle_ttl_s=0.2, lease_ttl_s=0.1)
    store.create(SessionState(session_id="sess-idle1"), "o:1")
    store.release("sess-idle1", "o:1")
    deadline = time.monotonic() + 5
    while True:  # wait for Redis to expire the key (PX 200 ms)
        try:
            store.peek("sess-idle1")
        except SessionNotFound:
            break
        assert time.monotonic() < deadline
        time.sleep(0.05)
    assert store.count() == 0


@pytest.mark.parametrize("backend", ["memory", "redis"])
def test_both_stores_hand_out_copies_and_keep_only_what_is_saved(backend, redis_store):
    """What a store hands out is never the object a worker changes: a change is seen only once saved,
    by the same serialisation on both backends."""
    if backend == "memory":
        store = MemorySessionStore(max_sessions=3, idle_ttl_s=10.0)
    else:
        store = RedisSessionStore("redis://127.0.0.1:6379/0", redis_store.prefix, 3, idle_ttl_s=5.0, lease_ttl_s=5.0)
    created = _state()
    store.create(created, "o:1")
    created.record_fix(99.0, 1.0, 2.0, 3.0, sequence=7)  # the creator's object: not the stored session
    live = store.acquire(created.session_id, "o:1", 0.0)
    assert live is not created and (live.frames, live.last_fix) == (6, (15.0, 48.0, 11.0, 3.0))
    live.record_fix(16.0, 48.1, 11.1, 2.5, sequence=7)
    live.buffer.add(16.0, np.full(8, 6, np.float32))
    before = store.peek(created.session_id)
    assert before is not live and (before.frames, len(before.buffer)) == (6, len(created.buffer))
    assert store.save(live, "o:1") == len(live.to_bytes())
    after = store.peek(created.session_id)
    assert after is not store.peek(created.session_id)  # each read its own copy
    assert (after.frames, after.last_fix, after.last_sequence) == (7, (16.0, 48.1, 11.1, 2.5), 7)
    assert after.to_bytes() == live.to_bytes()
    after.record_fix(17.0, 0.0, 0.0, 1.0, sequence=8)  # a reader's change goes nowhere
    assert store.peek(created.session_id).frames == 7


def test_an_attachment_publishes_its_snapshot_only_when_its_worker_does():
    from service.frames import Attachment

    state = _state()
    att = Attachment(state, "o:1", worker=0)
    view = att.view
    state.remember(3, {"lat": 1.0}, capacity=4)
    state.record_fix(16.0, 1.0, 2.0, 3.0, sequence=3)
    assert att.view is view and 3 not in att.view.answers  # not yet published
    with pytest.raises(TypeError):
        att.view.answers[4] = {}  # read-only
    att.publish()
    assert att.view.answers[3] == {"lat": 1.0} and 3 not in view.answers
    state.remember(4, {"lat": 2.0}, capacity=4)
    assert 4 not in att.view.answers  # a snapshot: later changes are not in it


def test_an_attachment_keeps_the_first_reason_it_was_lost():
    from service.frames import Attachment

    att = Attachment(_state(), "o:1", worker=0)
    assert not att.lost and att.lost_reason is None
    first = SessionNotFound("ended")
    assert att.lose(first) is first and att.lose(SessionBusy("sess-0001")) is first
    assert att.lost and att.lost_reason is first
