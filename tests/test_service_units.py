"""Unit tests of the service's pieces: images, auth, settings, session state and stores, routing."""

from __future__ import annotations

import struct
import threading
import time
import uuid
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
import redis

from service import images
from service.auth import ADMIN, LOCALIZE, Authenticator, hash_key
from service.errors import PermissionDenied, SessionBusy, Unauthenticated
from service.sessions import MemorySessionStore, RecentFrames, RedisSessionStore, SessionState, check_session_id
from service.settings import ApiKeyConfig, ServiceSettings, load_settings
from service_support import drive_frames, jpeg, png, png_bomb
from model_registry.errors import ValidationFailed
from service.errors import Overloaded, SessionNotFound
from strm.bundle.errors import InvalidFrame
from strm.bundle.manifest import BBox
from strm.runtime.buffer import WindowBuffer

LIMITS = images.Limits(max_bytes=1 << 20, max_width=1024, max_height=1024, max_pixels=1024 * 768)


# ----------------------------------------------------------------------------- images


def test_probe_reads_dimensions_from_headers():
    rgb = drive_frames(1, size=(40, 56))[0]
    for data, enc in ((jpeg(rgb), images.JPEG), (png(rgb), images.PNG)):
        h = images.probe(data, None, LIMITS)
        assert (h.encoding, h.width, h.height) == (enc, 56, 40)
        out = images.decode(data, h)
        assert out.shape == (40, 56, 3) and out.dtype == np.uint8
    assert np.array_equal(images.decode(png(rgb), images.probe(png(rgb), None, LIMITS)), rgb)  # PNG is lossless, RGB order kept
    lossy = images.decode(jpeg(rgb), images.probe(jpeg(rgb), None, LIMITS)).astype(int)
    assert np.abs(lossy - rgb).mean() < 0.5 * np.abs(lossy[..., ::-1] - rgb).mean()  # JPEG: RGB order kept too


def test_a_large_jpeg_is_decoded_reduced_to_what_the_model_and_view_need_and_keeps_its_pixels():
    from service.decoding import decoded_bytes, prepare

    rng = np.random.default_rng(3)
    rgb = cv2.resize(rng.integers(0, 256, (96, 128, 3), dtype=np.uint8), (2048, 1536), interpolation=cv2.INTER_CUBIC)
    data = jpeg(rgb)
    header = images.probe(data, None, images.Limits())
    # Twice the model's input and the 192 px view is all a decode must keep: 2048x1536 -> 1/4 (512x384).
    assert images.jpeg_reduction(header, (192, 192)) == 4
    assert images.decode(data, header, (192, 192)).shape == (384, 512, 3)
    assert decoded_bytes(header, (64, 64)) == 512 * 384 * 3 < decoded_bytes(header)
    # Nothing smaller than twice what is needed, PNG never: those decode whole.
    assert images.jpeg_reduction(header, (600, 600)) == 1
    assert images.jpeg_reduction(images.FrameHeader(images.PNG, 2048, 1536), (64, 64)) == 1
    # The model's input is the full decode's box average within a grey level.
    reduced, view = prepare(data, header, (64, 64))
    whole = cv2.resize(images.decode(data, header), (64, 64), interpolation=cv2.INTER_AREA)
    assert reduced.shape == (64, 64, 3) and max(view.shape[:2]) == 192
    assert np.abs(reduced.astype(int) - whole).max() <= 2 and np.abs(reduced.astype(int) - whole).mean() < 0.5


def test_decompression_bomb_is_refused_from_the_header():
    bomb = png_bomb(30000, 30000)
    assert len(bomb) < 2000
    with pytest.raises(InvalidFrame, match="30000x30000"):
        images.probe(bomb, None, LIMITS)
    # a JPEG whose SOF claims 20000 x 20000
    data = bytearray(jpeg(drive_frames(1, size=(16, 16))[0]))
    i = next(i for i in range(2, len(data) - 9) if data[i] == 0xFF and data[i + 1] in (0xC0, 0xC2))
    struct.pack_into(">HH", data, i + 5, 20000, 20000)
    with pytest.raises(InvalidFrame, match="20000x20000"):
        images.probe(bytes(data), None, LIMITS)


@pytest.mark.parametrize("data,match", [
    (b"", "zero bytes"),
    (b"\xff\xd8\xff\xe0garbage", "corrupt JPEG"),
    (b"hello world", "neither JPEG nor PNG"),
    (b"\x89PNG\r\n\x1a\n\x00\x00", "corrupt PNG"),
])
def test_bad_bytes(data, match):
    with pytest.raises(InvalidFrame, match=match):
        images.probe(data, None, LIMITS)


def test_corrupt_body_fails_at_decode_and_oversize_at_probe():
    good = jpeg(drive_frames(1, size=(32, 32))[0])
    broken = good[:40] + b"\x00" * (len(good) - 40)
    with pytest.raises(InvalidFrame):
        images.decode(broken, images.probe(broken, None, LIMITS))
    with pytest.raises(InvalidFrame, match="limit"):
        images.probe(b"\xff\xd8\xff" + b"\x00" * (2 << 20), None, LIMITS)


def test_raw_rgb_needs_matching_shape():
    rgb = drive_frames(1, size=(8, 10))[0]
    h = images.probe(rgb.tobytes(), images.RAW_RGB, LIMITS, width=10, height=8)
    assert np.array_equal(images.decode(rgb.tobytes(), h), rgb)
    with pytest.raises(InvalidFrame, match="needs 240 bytes"):
        images.probe(rgb.tobytes()[:-3], images.RAW_RGB, LIMITS, width=10, height=8)
    with pytest.raises(InvalidFrame, match="width and height"):
        images.probe(rgb.tobytes(), images.RAW_RGB, LIMITS)


# ----------------------------------------------------------------------------- auth and settings


def test_api_keys_are_hashed_and_scoped():
    auth = Authenticator([ApiKeyConfig(name="a", sha256=hash_key("adm"), scopes=["admin"]),
                          ApiKeyConfig(name="c", sha256=hash_key("cli"), scopes=["localize"])])
    assert auth.authorize("adm", ADMIN).name == "a"
    assert auth.authorize("adm", LOCALIZE).name == "a"  # admin implies localize
    assert auth.authorize("cli", LOCALIZE).name == "c"
    with pytest.raises(PermissionDenied):
        auth.authorize("cli", ADMIN)
    with pytest.raises(Unauthenticated):
        auth.authorize("nope", LOCALIZE)
    with pytest.raises(Unauthenticated):
        auth.authorize(None, LOCALIZE)
    assert Authenticator.key_from_headers({"Authorization": "Bearer xyz"}) == "xyz"
    assert Authenticator.key_from_headers([("x-api-key", "k")]) == "k"
    assert Authenticator.key_from_headers({"authorization": "Basic xyz"}) is None
    assert Authenticator([], allow_anonymous=True).authorize(None, ADMIN).name == "anonymous"


def test_settings_from_env_and_file(tmp_path, monkeypatch):
    cfg = tmp_path / "service.toml"
    cfg.write_text('grpc_port = 6000\nmax_batch = 7\n[[api_keys]]\nname = "f"\nsha256 = "%s"\nscopes = ["admin"]\n'
                   % hash_key("k"))
    monkeypatch.setenv("STRM_MAX_BATCH", "9")
    monkeypatch.setenv("STRM_SESSION_BACKEND", "redis")
    s = load_settings(cfg)
    assert (s.grpc_port, s.max_batch, s.session_backend) == (6000, 9, "redis")  # env wins over the file
    assert s.api_keys[0].scopes == ["admin"]
    monkeypatch.setenv("STRM_CONFIG_FILE", str(cfg))
    assert ServiceSettings().grpc_port == 6000
    with pytest.raises(ValueError):
        ServiceSettings(max_batch=0)
    with pytest.raises(ValueError):
        ApiKeyConfig(sha256="not-a-digest")


def test_inference_workers_default_to_one_per_usable_core(monkeypatch):
    monkeypatch.setattr("os.sched_getaffinity", lambda pid: {0, 1, 2}, raising=False)
    assert ServiceSettings().inference_workers == 3  # the process's cores, not the machine's
    monkeypatch.setenv("STRM_INFERENCE_WORKERS", "1")
    assert ServiceSettings().inference_workers == 1
    with pytest.raises(ValueError):
        ServiceSettings(inference_workers=-1)


# ----------------------------------------------------------------------------- session state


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
    del meta["principal"], meta["answers"]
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


# ----------------------------------------------------------------------------- routing


class _Rec(SimpleNamespace):
    @property
    def ref(self):
        return f"{self.name}@{self.version}"


class _Reg:
    """Two adjacent regions for the Router; the real registry is used end to end."""

    def __init__(self):
        self.recs = {
            "west@1": _Rec(name="west", version=1, retired=False,
                           manifest=SimpleNamespace(region_bbox=BBox(min_lat=0, min_lon=0, max_lat=1, max_lon=1))),
            "east@1": _Rec(name="east", version=1, retired=False,
                           manifest=SimpleNamespace(region_bbox=BBox(min_lat=0, min_lon=1, max_lat=1, max_lon=2))),
        }

    def get(self, ref):
        return self.recs[ref if "@" in ref else f"{ref}@1"]

    def resolve(self, lat, lon):
        return [r for r in self.recs.values() if r.manifest.region_bbox.contains(lat, lon)]

    def list(self, name=None, include_retired=False):
        return list(self.recs.values())

    def resolve_bbox(self, min_lat, min_lon, max_lat, max_lon):
        return [r for r in self.recs.values() if r.manifest.region_bbox.min_lat <= max_lat and min_lat <=
                r.manifest.region_bbox.max_lat and r.manifest.region_bbox.min_lon <= max_lon and min_lon <=
                r.manifest.region_bbox.max_lon]


def test_frames_for_a_handoff_are_kept_only_while_another_region_is_near():
    from service.routing import Router

    router = Router(_Reg(), margin_m=100.0, confirm=3, keep_within_m=2000.0)
    st = SessionState(session_id="sess-keep1", model_ref="west@1")
    fix = lambda lon: SimpleNamespace(lat=0.5, lon=lon)  # noqa: E731
    assert router.keeps_frames(st, fix(0.995))  # 556 m from the east region
    assert not router.keeps_frames(st, fix(0.5))  # 55 km from it
    pinned = SessionState(session_id="sess-keep2", model_ref="west@1", pin="west")
    assert not router.keeps_frames(pinned, fix(0.995))  # a pinned session never hands off
    assert Router(_Reg(), 100.0, 3, keep_within_m=None).keeps_frames(st, fix(0.5))  # None: always


def test_router_hands_off_with_hysteresis():
    from service.routing import Router

    router = Router(_Reg(), margin_m=100.0, confirm=3)
    st = SessionState(session_id="sess-route", model_ref="west@1")
    fix = lambda lon: SimpleNamespace(lat=0.5, lon=lon)  # noqa: E731
    assert router.observe(st, fix(1.0005)) is None  # 55 m outside: within the margin
    assert st.outside == 0
    assert router.observe(st, fix(1.01)) is None and router.observe(st, fix(1.01)) is None
    assert router.observe(st, fix(0.99)) is None and st.outside == 0  # back inside: the count restarts
    assert [router.observe(st, fix(1.01)) for _ in range(3)][-1].ref == "east@1"
    pinned = SessionState(session_id="sess-pinnd", model_ref="west@1", pin="west")
    assert all(router.observe(pinned, fix(1.5)) is None for _ in range(5))
    with pytest.raises(Exception, match="covers the prior"):
        router.pick(SimpleNamespace(model=None, prior=(5.0, 5.0, 0.0)))
    assert router.pick(SimpleNamespace(model=None, prior=(0.5, 1.5, 0.0))).ref == "east@1"
    with pytest.raises(ValidationFailed, match="prior position or a model pin"):
        router.pick(SimpleNamespace(model=None, prior=None))


# ----------------------------------------------------------------------------- batcher


def test_a_worker_waits_for_its_own_streams_only():
    """Two workers: worker 0 serves one stream, worker 1 fifty. A frame of worker 0's stream goes at
    once; waiting max_wait for frames that only ever queue at worker 1 would hold it 30 s."""
    from service.batcher import Batcher
    from service.metrics import Metrics

    handled = []
    done = threading.Event()

    def handle(batch):
        handled.append(list(batch))
        done.set()

    streams = [1, 50]
    batcher = Batcher(handle, lambda worker: streams[worker], Metrics(), workers=2, max_batch=32, max_wait_s=30.0,
                      max_queue=100, retry_after_s=1.0)
    try:
        job = SimpleNamespace(att=SimpleNamespace(worker=0, principal="fleet"), cost=1.0)
        batcher.submit(job)
        assert done.wait(10.0), "the lone stream's frame waited for other workers' streams"
        assert handled == [[job]] and batcher.depth == 0
    finally:
        batcher.stop()


def test_a_worker_does_idle_work_only_while_nothing_is_queued_and_stops_when_there_is_none():
    from service.batcher import Batcher
    from service.metrics import Metrics

    events = []
    lock = threading.Lock()
    units_left = [5]
    first_unit, second_batch = threading.Event(), threading.Event()

    def handle(batch):
        with lock:
            events.append("batch")
        if len([e for e in events if e == "batch"]) == 2:
            second_batch.set()

    def idle(worker):
        assert worker == 0
        with lock:
            if units_left[0] == 0:
                events.append("none")
                return False
            units_left[0] -= 1
            events.append("unit")
        first_unit.set()
        time.sleep(0.01)
        return True

    batcher = Batcher(handle, lambda worker: 1, Metrics(), workers=1, max_batch=8, max_wait_s=0.0, max_queue=100,
                      retry_after_s=1.0, idle=idle)
    try:
        job = lambda: SimpleNamespace(att=SimpleNamespace(worker=0, principal="fleet"), cost=1.0)  # noqa: E731
        time.sleep(0.05)
        assert events == [], "idle work before any frame"
        batcher.submit(job())
        assert first_unit.wait(5.0)
        batcher.submit(job())  # a frame arriving amid idle work is served after the unit in hand
        assert second_batch.wait(5.0)
        time.sleep(0.2)
        with lock:
            seen = list(events)
        # idle units only after a batch; the second frame between units; then units until none is left, and the
        # worker blocks: exactly one "none" after each run of units
        assert seen[0] == "batch" and seen.count("batch") == 2 and seen.count("unit") == 5, seen
        second = seen.index("batch", 1)
        assert 1 <= seen[1:second].count("unit") <= 2 and "none" not in seen[:second], seen
        assert seen[-1] == "none" and seen.count("none") == 1, seen
    finally:
        batcher.stop()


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
    assert list(built._dirty[0].values()) == [a, b]
    built.touched([job(a), job(b)])  # a batch of two streams: the worker is busy, nothing is built ahead
    assert not built._dirty[0]
    built.touched([job(SimpleNamespace(worker=0, stream=False, lost=False))])  # one REST call: no stream to serve again
    assert not built._dirty[0]


# ----------------------------------------------------------------------------- fair queueing by cost


def test_the_fair_queue_charges_each_frame_its_cost_and_keeps_no_credit_for_an_idle_lane():
    from service.batcher import FairQueue

    q = FairQueue()
    for i in range(5):
        q.put("costly", ("costly", i), cost=10.0)
    for i in range(20):
        q.put("cheap", ("cheap", i), cost=1.0)
    served = [q.get(timeout=0) for _ in range(11)]
    # ten cheap frames for one costly one, and each lane in its own order
    assert [who for who, _ in served] == ["cheap"] * 9 + ["costly", "cheap"]
    assert [i for who, i in served if who == "cheap"] == list(range(10))
    while q.get(timeout=0) is not None:  # drain
        pass
    for i in range(3):
        q.put("costly", ("costly", i), cost=10.0)
    assert q.get(timeout=0) == ("costly", 0)
    q.put("late", ("late", 0), cost=1.0)  # idle until now: it starts at the current virtual time
    assert q.get(timeout=0) == ("late", 0)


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


def test_frames_are_counted_from_the_wire_format_and_the_count_stops_past_the_limit():
    from google.protobuf.message import DecodeError

    from service.grpc_api import LOCALIZE_FRAMES_FIELD, occurrences_over
    from strm_protos import localizer_pb2 as lpb

    def raw(n: int) -> bytes:
        return lpb.LocalizeRequest(model="west", prior=lpb.Prior(lat=48.0, lon=11.0, accuracy_m=5.0),
                                   frames=[lpb.Frame(data=b"x" * i, sequence=i + 1) for i in range(n)]).SerializeToString()

    for n in (0, 1, 5, 300):
        for limit in (0, 4, 5, 299, 300):
            assert occurrences_over(raw(n), LOCALIZE_FRAMES_FIELD, limit) == (n > limit), (n, limit)
    with pytest.raises(DecodeError):
        occurrences_over(b"\x0a\xff", LOCALIZE_FRAMES_FIELD, 1)  # a length that never ends
