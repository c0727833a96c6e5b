"""Reading sessions over REST while frames stream into them, on the memory store and on Redis.

A session's state is its worker's; what anyone else reads is a state it was stored in after some
batch. So every `GET /v1/sessions/{id}` taken while frames stream in must be one consistent
snapshot: `frames` fixes so far, and `last_fix` exactly the fix answered to the frame that made the
`frames`-th one, never a state torn between two batches (a count from one, a fix from another) or
one that goes back in time.
"""

from __future__ import annotations

import queue
import threading
import time

import httpx
import numpy as np
import pytest

from service_support import CLIENT, KEYS, WEST, drive_frames, frame_msg, grpc_stubs, jpeg, make_bundle
from strm_protos import localizer_pb2 as lpb

pytestmark = pytest.mark.e2e  # live servers, one on Redis

NORM = (47.99, 10.99, 48.03, 11.05)
SESSIONS = 4
FRAMES = 120


@pytest.fixture(scope="module", params=["memory", "redis"])
def live(request, tmp_path_factory, redis_namespace, start_module_server):
    from model_registry import Registry

    work = tmp_path_factory.mktemp(f"reads-{request.param}")
    reg = Registry(work / "registry")
    reg.upload(make_bundle(work / "west", "west", NORM, WEST, seed=43))
    reg.close()
    env = {"STRM_MAX_BATCH": "8"}
    if request.param == "redis":
        env |= {"STRM_SESSION_BACKEND": "redis", "STRM_REDIS_URL": "redis://127.0.0.1:6379/0",
                "STRM_REDIS_PREFIX": redis_namespace("strm-reads")}
    return start_module_server(work, env=env, name=request.param)


def _stream(target: str, session_id: str, frames: list[bytes], answers: dict, errors: list) -> None:
    """Every frame of the session in flight at once (so that batches hold several of its frames), then
    each answer by its sequence number."""
    channel, loc, _ = grpc_stubs(target)
    try:
        requests: queue.Queue = queue.Queue()
        requests.put(lpb.StreamLocalizeRequest(open=lpb.SessionOpen(session_id=session_id)))
        for i, data in enumerate(frames):
            requests.put(lpb.StreamLocalizeRequest(frame=frame_msg(data, 100.0 + i, i + 1)))
        replies = loc.StreamLocalize(iter(requests.get, None), metadata=CLIENT, timeout=120)
        for _ in frames:
            r = next(replies).result
            if r.status.code != 0:
                errors.append((r.sequence, r.status.message))
            answers[r.sequence] = (r.fix.lat, r.fix.lon, r.fix.horizontal_accuracy_m)
        requests.put(None)
    except Exception as exc:  # reported by the test, which then fails
        errors.append(("stream", repr(exc)))
    finally:
        channel.close()


def _read(rest: str, session_ids: list[str], reads: dict, stop: threading.Event) -> None:
    """Read every session in turn until stopped, each read in this reader's own list (one reader's reads
    follow each other; two readers' may finish in either order)."""
    headers = KEYS.headers(KEYS.client)
    with httpx.Client(base_url=rest, headers=headers, timeout=30) as http:
        while not stop.is_set():
            for sid in session_ids:
                r = http.get(f"/v1/sessions/{sid}")
                reads[sid].append((r.status_code, r.json()))


def test_every_read_of_a_streaming_session_is_a_snapshot_it_was_stored_in(live):
    rgbs = drive_frames(FRAMES, seed=44)
    frames = [jpeg(rgb) for rgb in rgbs]
    headers = KEYS.headers(KEYS.client)
    opened = [httpx.post(f"{live.rest}/v1/sessions", headers=headers, json={"prior": {"lat": 48.01, "lon": 11.01}})
              for _ in range(SESSIONS)]
    assert all(r.status_code == 201 for r in opened), [r.text for r in opened]
    sids = [r.json()["session_id"] for r in opened]
    answers = {sid: {} for sid in sids}
    per_reader: list[dict[str, list]] = [{sid: [] for sid in sids} for _ in range(2)]
    errors: list = []
    stop = threading.Event()
    readers = [threading.Thread(target=_read, args=(live.rest, sids, reads, stop)) for reads in per_reader]
    for t in readers:
        t.start()
    time.sleep(0.2)
    streams = [threading.Thread(target=_stream, args=(live.grpc_target, sid, frames, answers[sid], errors))
               for sid in sids]
    for t in streams:
        t.start()
    for t in streams:
        t.join(180)
    stop.set()
    for t in readers:
        t.join(60)
    assert not errors, errors[:5]
    for sid in sids:  # and once more, now that every answer is out (each only once its state was stored)
        r = httpx.get(f"{live.rest}/v1/sessions/{sid}", headers=headers)
        for reads in per_reader:
            reads[sid].append((r.status_code, r.json()))

    mid_stream = 0
    for sid, reads in ((sid, reads) for sid in sids for reads in per_reader):
        assert sorted(answers[sid]) == list(range(1, FRAMES + 1))
        # each frame's fix as answered: every frame makes one (frames in order, sequence i + 1)
        fix_of = {seq: np.array(a) for seq, a in answers[sid].items()}
        seen = -1
        for status, body in reads[sid]:
            assert status == 200, body
            n = body["frames"]
            assert 0 <= n <= FRAMES and n >= seen, (n, seen)  # never back in time, as one reader reads it
            seen = n
            if n == 0:
                assert body["last_fix"] is None
                continue
            mid_stream += n < FRAMES
            last = body["last_fix"]
            got = np.array([last["lat"], last["lon"], last["horizontal_accuracy_m"]])
            # the n-th fix is the answer to sequence n: a torn state would pair a count with another fix
            assert np.allclose(got, fix_of[n], rtol=0, atol=1e-9), (sid, n, got, fix_of[n])
            assert abs(last["t"] - (100.0 + n - 1)) < 1e-9, (sid, n, last["t"])
        assert seen == FRAMES  # the last read (after the stream) holds every fix
    # the reads must have caught the sessions while frames were streaming in, or they prove nothing
    assert mid_stream >= SESSIONS, mid_stream
