"""Bounded resources, through real sockets on a real `strm serve` (issue 14: items 3, 4, 5, 6, 8).

Sizes and memory are asserted; times are only reported (printed), never asserted.
"""

from __future__ import annotations

import functools
import select
import socket
import struct
import time
from pathlib import Path

import cv2
import grpc
import httpx
import numpy as np
import pytest

from service_support import (
    ADMIN_KEY,
    CLIENT,
    CLIENT_KEY,
    OTHER_KEY,
    WEST,
    Server,
    bright,
    drive_frames,
    frame_msg,
    grpc_stubs,
    jpeg,
    make_bundle,
    pack,
    png,
    poison_encoder,
    strict_json,
)
from strm_protos import localizer_pb2 as lpb
from strm_protos import model_registry_pb2 as rpb

pytestmark = pytest.mark.e2e  # live servers

NORM = (47.99, 10.99, 48.03, 11.05)
A = {"Authorization": f"Bearer {ADMIN_KEY}"}
C = {"Authorization": f"Bearer {CLIENT_KEY}"}

GIB = 1 << 30
MIB = 1 << 20


def body_chunks(total: int, chunk: int = 64 << 10):
    block = b"\0" * chunk
    for start in range(0, total, chunk):
        yield block[: min(chunk, total - start)]


def push_body(port: int, head: bytes, chunks) -> tuple[int, bytes]:
    """Send the head, then the body from `chunks` while the server reads it; stop when it answers,
    closes or stops reading. -> (body bytes the socket took, the answer)."""
    sock = socket.create_connection(("127.0.0.1", port))
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 64 << 10)  # little buffering on our side
    sock.sendall(head)
    sock.setblocking(False)
    sent, answer, pending = 0, b"", b""
    try:
        while True:
            readable, writable, _ = select.select([sock], [sock], [], 3.0)
            if readable:
                try:
                    data = sock.recv(65536)
                except ConnectionResetError:
                    data = b""
                if not data:
                    break
                answer += data
                continue
            if not writable:
                break  # the server stopped reading
            if not pending:
                pending = next(chunks, b"")
                if not pending:
                    break
            try:
                n = sock.send(pending)
            except BlockingIOError:
                continue
            except (BrokenPipeError, ConnectionResetError):
                break
            sent += n
            pending = pending[n:]
    finally:
        sock.close()
    return sent, answer


@pytest.fixture(scope="module")
def server_env():  # of conftest.py's `server`
    return {"STRM_MAX_UPLOAD_BYTES": str(4 * GIB)}


# ----------------------------------------------------------------------------- item 4: the key before the body


@pytest.mark.parametrize("path, key, status", [
    ("/v1/models", None, 401),  # the upload route: its limit is 4 GiB here, so only the key check can stop it
    ("/v1/models", CLIENT_KEY, 403),  # a localize key on an admin route
    ("/v1/localize", None, 401),
    ("/v1/localize:video", None, 401),
    ("/v1/sessions/0123456789abcdef0123456789abcdef/frames", None, 401),
], ids=lambda v: "localize-key" if v == CLIENT_KEY else None)  # the key is random: every xdist worker must see one id
def test_a_1_gib_body_without_the_right_key_is_refused_before_it_is_read(server, path, key, status):
    head = (f"POST {path} HTTP/1.1\r\nhost: strm\r\ncontent-type: multipart/form-data; boundary=xyz\r\n"
            f"content-length: {GIB}\r\n" + (f"authorization: Bearer {key}\r\n" if key else "") + "\r\n").encode()
    t0 = time.monotonic()
    sent, answer = push_body(server.ports["rest"], head, body_chunks(GIB))
    print(f"{path}: {sent} body bytes taken before the answer, {time.monotonic() - t0:.3f} s")
    assert answer.startswith(f"HTTP/1.1 {status} ".encode()), answer[:200]
    assert b"connection: close" in answer.lower()
    assert sent < MIB


def test_a_chunked_body_without_a_key_is_refused_before_it_is_read(server):
    head = (b"POST /v1/models HTTP/1.1\r\nhost: strm\r\ncontent-type: multipart/form-data; boundary=xyz\r\n"
            b"transfer-encoding: chunked\r\n\r\n")
    chunks = (b"%x\r\n" % len(c) + c + b"\r\n" for c in body_chunks(GIB))
    sent, answer = push_body(server.ports["rest"], head, chunks)
    assert answer.startswith(b"HTTP/1.1 401 "), answer[:200]
    assert sent < MIB


def test_a_chunked_body_over_the_limit_gets_413_and_is_read_no_further(server):
    """With the right key, a chunked body (no Content-Length) is counted as it streams: past the limit it is
    answered 413 at once and nothing more is read (a form parser would otherwise say 400 after reading on)."""
    head = (b"POST /v1/sessions/0123456789abcdef0123456789abcdef/frames HTTP/1.1\r\nhost: strm\r\n"
            b"content-type: multipart/form-data; boundary=xyz\r\n" + f"authorization: Bearer {CLIENT_KEY}\r\n".encode()
            + b"transfer-encoding: chunked\r\n\r\n")
    chunks = (b"%x\r\n" % len(c) + c + b"\r\n" for c in body_chunks(GIB))
    sent, answer = push_body(server.ports["rest"], head, chunks)
    assert answer.startswith(b"HTTP/1.1 413 "), answer[:200]
    assert sent < 64 * MIB


def test_grpc_streams_without_the_right_key_end_before_their_messages_are_read(server):
    """The servicer never reads such a stream. What the client gets to send first is bounded by
    HTTP/2 flow control (the server's window, grown by BDP probing, plus the client's own buffers):
    a few hundred KiB on an idle box, a few MiB on a busy one, never the GiB."""
    channel, loc, reg = grpc_stubs(server.grpc_target)
    try:
        for metadata, code in (((), grpc.StatusCode.UNAUTHENTICATED), (CLIENT, grpc.StatusCode.PERMISSION_DENIED)):
            taken = [0]

            def upload():
                yield rpb.UploadModelRequest(metadata=rpb.UploadModelMetadata())
                for chunk in body_chunks(GIB):
                    taken[0] += len(chunk)
                    yield rpb.UploadModelRequest(chunk=chunk)

            with pytest.raises(grpc.RpcError) as err:
                reg.UploadModel(upload(), metadata=metadata, timeout=60)
            assert err.value.code() == code
            print(f"UploadModel {code.name}: {taken[0]} bytes taken from the generator")
            assert taken[0] < 16 * MIB

        taken = [0]

        def stream():
            yield lpb.StreamLocalizeRequest(open=lpb.SessionOpen())
            for i, chunk in enumerate(body_chunks(GIB)):
                taken[0] += len(chunk)
                yield lpb.StreamLocalizeRequest(frame=lpb.Frame(data=chunk, sequence=i))

        with pytest.raises(grpc.RpcError) as err:
            list(loc.StreamLocalize(stream(), timeout=60))
        assert err.value.code() == grpc.StatusCode.UNAUTHENTICATED
        assert taken[0] < 16 * MIB
    finally:
        channel.close()


def test_a_client_that_sends_its_whole_body_before_reading_still_gets_the_401(server):
    """The refused connection lingers (reads and drops a little) instead of resetting the client mid-send."""
    for path in ("/v1/models", "/v1/localize"):
        r = httpx.post(f"{server.rest}{path}", files={"bundle": ("b.tar.gz", b"\0" * (200 << 10))}, timeout=30)
        assert r.status_code == 401 and r.json()["error"] == "Unauthenticated"


def test_routes_without_a_key_still_answer(server):
    assert httpx.get(f"{server.rest}/readyz").status_code == 200
    assert httpx.get(f"{server.rest}/healthz").status_code == 200
    assert httpx.get(f"{server.rest}/v1/models").status_code == 401
    assert httpx.get(f"{server.rest}/v1/no-such-route").status_code == 404


# ----------------------------------------------------------------------------- item 5: NaN and infinity


@pytest.fixture(scope="module")
def models(server, tmp_path_factory):
    """west@1 (a sound model), nanenc@1 (encoder NaN on bright frames), hugehead@1 (its head overflows on them)."""
    root = tmp_path_factory.mktemp("limits-bundles")
    bundles = {"west": make_bundle(root / "west", "west", NORM, WEST, seed=4),
               "nanenc": poison_encoder(make_bundle(root / "nanenc", "nanenc", NORM, WEST, seed=4), float("nan")),
               "hugehead": poison_encoder(make_bundle(root / "hugehead", "hugehead", NORM, WEST, seed=4), 3e38)}
    for bundle in bundles.values():
        r = httpx.post(f"{server.rest}/v1/models", headers=A, timeout=120,
                       files={"bundle": ("b.tar.gz", pack(bundle), "application/gzip")})
        assert r.status_code == 201, r.text
    return bundles


def files_of(frames):
    return [("images", (f"frame{i}.jpg", data, "image/jpeg")) for i, data in enumerate(frames)]


@pytest.mark.parametrize("value", ["nan", "NaN", "inf", "-inf", "1e400", "-1e400"])
def test_rest_timestamps_that_are_not_finite_get_a_per_frame_400(server, models, value):
    frames = [jpeg(f) for f in drive_frames(3)]
    r = httpx.post(f"{server.rest}/v1/localize", headers=C, files=files_of(frames), timeout=60,
                   data={"timestamps": f"1.0,{value},3.0", "model": "west"})
    assert r.status_code == 200, r.text
    results = strict_json(r.text)["results"]
    bad = [x for x in results if x["status"]["code"] != 200]
    assert len(bad) == 1 and bad[0]["status"]["code"] == 400 and bad[0]["t"] is None
    assert "timestamp" in bad[0]["status"]["message"] and bad[0]["status"]["error"] == "InvalidFrame"
    assert sorted(x["t"] for x in results if x["status"]["code"] == 200) == [1.0, 3.0]


@pytest.mark.parametrize("field, value", [("lat", "nan"), ("lon", "inf"), ("accuracy_m", "-inf"), ("lat", "1e400")])
def test_rest_a_prior_that_is_not_finite_is_refused_naming_the_field(server, models, field, value):
    data = {"timestamps": "1.0", "lat": "48.01", "lon": "11.01", field: value}
    r = httpx.post(f"{server.rest}/v1/localize", headers=C, files=files_of([jpeg(drive_frames(1)[0])]), data=data,
                   timeout=60)
    assert r.status_code == 422, r.text
    message = strict_json(r.text)["message"]  # names the form field (schema range) or the prior's (core check)
    assert f"body.{field}:" in message or f"prior.{field}" in message, message


@pytest.mark.parametrize("body", ['{"prior": {"lat": NaN, "lon": 11.01}}', '{"prior": {"lat": 48.01, "lon": Infinity}}',
                                  '{"prior": {"lat": 48.01, "lon": 11.01, "accuracy_m": 1e400}}'])
def test_rest_json_bodies_with_nan_or_infinity_are_refused(server, models, body):
    r = httpx.post(f"{server.rest}/v1/sessions", headers={**C, "content-type": "application/json"}, content=body)
    assert r.status_code == 422, r.text
    strict_json(r.text)


@pytest.mark.parametrize("lat, lon", [("nan", "11.0"), ("48.0", "inf"), ("1e400", "11.0")])
def test_rest_query_floats_that_are_not_finite_are_refused(server, models, lat, lon):
    r = httpx.get(f"{server.rest}/v1/regions:resolve", headers=C, params={"lat": lat, "lon": lon})
    assert r.status_code == 422, r.text
    strict_json(r.text)


def test_grpc_priors_and_positions_that_are_not_finite_are_invalid_argument(server, models):
    channel, loc, reg = grpc_stubs(server.grpc_target)
    try:
        for lat, lon, acc in ((float("nan"), 11.0, 0.0), (48.0, float("inf"), 0.0), (48.0, 11.0, float("-inf"))):
            with pytest.raises(grpc.RpcError) as err:
                loc.Localize(lpb.LocalizeRequest(prior=lpb.Prior(lat=lat, lon=lon, accuracy_m=acc),
                                                 frames=[frame_msg(jpeg(drive_frames(1)[0]), 1.0, 0)]),
                             metadata=CLIENT, timeout=30)
            assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "prior." in err.value.details()
            with pytest.raises(grpc.RpcError) as err:
                list(loc.StreamLocalize(iter([lpb.StreamLocalizeRequest(open=lpb.SessionOpen(
                    prior=lpb.Prior(lat=lat, lon=lon, accuracy_m=acc)))]), metadata=CLIENT, timeout=30))
            assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT
        with pytest.raises(grpc.RpcError) as err:
            reg.ResolveRegion(rpb.ResolveRegionRequest(lat=float("nan"), lon=11.0), metadata=CLIENT, timeout=30)
        assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    finally:
        channel.close()


def sequence(n: int = 8, poisoned=(3,)):
    """(t, jpeg) of a drive with bright frames at the `poisoned` indices."""
    rgbs = drive_frames(n, seed=7)
    return [(float(i + 1), jpeg(bright(rgb) if i in poisoned else rgb)) for i, rgb in enumerate(rgbs)]


@pytest.mark.parametrize("model, stage", [("nanenc", "encoder"), ("hugehead", "head")])
def test_rest_a_model_that_gives_nan_fails_only_those_frames_and_poisons_nothing(server, models, model, stage):
    frames = sequence()
    http = httpx.Client(base_url=server.rest, headers=C, timeout=60)
    r = http.post("/v1/sessions", json={"model": model, "gmp_policy": {"mode": "every_n"}})
    assert r.status_code == 201, r.text
    sid = r.json()["session_id"]
    r = http.post(f"/v1/sessions/{sid}/frames", files=files_of([d for _, d in frames]),
                  data={"timestamps": ",".join(str(t) for t, _ in frames)})
    assert r.status_code == 200, r.text
    results = strict_json(r.text)["results"]
    codes = [x["status"]["code"] for x in results]
    assert codes[:3] == [200, 200, 200] and codes[3] == 500
    failed = results[3]["status"]
    assert failed["error"] == "ModelOutputNotFinite" and failed["model"] == f"{model}@1" and failed["stage"] == stage
    assert model in failed["message"] and "fix" not in results[3]
    if stage == "encoder":  # the NaN never reached the buffer: the very next frame localises again
        assert codes[4:] == [200] * 4
    else:  # the head's overflow lasts while the frame is in the window (seq_len 4), then the stream recovers
        assert codes[4:] == [500, 500, 500, 200]
    for x in results:
        if "fix" in x:
            assert np.isfinite([x["fix"]["lat"], x["fix"]["lon"], x["fix"]["horizontal_accuracy_m"]]).all()
    # The session, the tracks and a clean model still answer, for this client and others.
    session = strict_json(http.get(f"/v1/sessions/{sid}").text)
    assert session["last_fix"] is not None and np.isfinite(list(session["last_fix"].values())).all()
    assert http.get("/v1/tracks").status_code == 200 and strict_json(http.get("/v1/tracks").text)
    gmp = http.get(f"/v1/tracks/{sid}/gmp.png")
    assert gmp.status_code == 200
    r = http.post("/v1/localize", files=files_of([d for _, d in frames[:2]]), data={"timestamps": "1,2", "model": "west"})
    assert [x["status"]["code"] for x in strict_json(r.text)["results"]] == [200, 200]
    assert http.delete(f"/v1/sessions/{sid}").status_code == 204
    assert strict_json(http.get("/v1/tracks").text) is not None


def test_grpc_a_model_that_gives_nan_is_a_per_frame_internal_error_never_a_nan_fix(server, models):
    channel, loc, _ = grpc_stubs(server.grpc_target)
    try:
        frames = sequence()

        def requests():
            yield lpb.StreamLocalizeRequest(open=lpb.SessionOpen(model="nanenc"))
            for i, (t, data) in enumerate(frames):
                yield lpb.StreamLocalizeRequest(frame=frame_msg(data, t, i))

        results = [r.result for r in loc.StreamLocalize(requests(), metadata=CLIENT, timeout=60)]
        codes = [r.status.code for r in results]
        assert codes == [0, 0, 0, grpc.StatusCode.INTERNAL.value[0], 0, 0, 0, 0]
        assert "nanenc@1" in results[3].status.message and "encoder" in results[3].status.message
        assert all(np.isfinite([r.fix.lat, r.fix.lon, r.fix.horizontal_accuracy_m]).all() for r in results)
        unary = loc.Localize(lpb.LocalizeRequest(model="hugehead", frames=[frame_msg(d, t, i) for i, (t, d) in
                                                                          enumerate(frames[:5])]),
                             metadata=CLIENT, timeout=60)
        assert [r.status.code for r in unary.results][3:] == [grpc.StatusCode.INTERNAL.value[0]] * 2
        assert all(np.isfinite([r.fix.lat, r.fix.lon]).all() for r in unary.results)
    finally:
        channel.close()


# ----------------------------------------------------------------------------- item 3: /v1/localize:video


def write_video(path: Path, frames, fourcc: str, fps: float = 2.0) -> Path:
    h, w = frames[0].shape[:2]
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), fps, (w, h))
    assert out.isOpened()
    for rgb in frames:
        out.write(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    out.release()
    return path


def mjpg_avi(path: Path, jpegs: list[bytes], width: int, height: int, fps: int = 1) -> Path:
    """A minimal AVI of MJPG frames that declares width x height whatever its JPEGs hold."""
    def chunk(fourcc: bytes, data: bytes) -> bytes:
        return fourcc + struct.pack("<I", len(data)) + data + (b"\0" if len(data) % 2 else b"")

    def listing(kind: bytes, data: bytes) -> bytes:
        return b"LIST" + struct.pack("<I", len(data) + 4) + kind + data

    n, biggest = len(jpegs), max(len(j) for j in jpegs)
    avih = struct.pack("<10I4x4x4x4x", 1_000_000 // fps, biggest * fps, 0, 0x10, n, 0, 1, biggest, width, height)
    strh = b"vidsMJPG" + struct.pack("<IHHIIIIIIIIhhhh", 0, 0, 0, 0, 1, fps, 0, n, biggest, 0xFFFFFFFF, 0,
                                      0, 0, width, height)
    strf = struct.pack("<IiiHH4sIiiII", 40, width, height, 1, 24, b"MJPG", width * height * 3, 0, 0, 0, 0)
    hdrl = listing(b"hdrl", chunk(b"avih", avih) + listing(b"strl", chunk(b"strh", strh) + chunk(b"strf", strf)))
    movi, index, offset = b"", b"", 4
    for jpg in jpegs:
        piece = chunk(b"00dc", jpg)
        index += b"00dc" + struct.pack("<III", 0x10, offset, len(jpg))
        movi += piece
        offset += len(piece)
    body = b"AVI " + hdrl + listing(b"movi", movi) + chunk(b"idx1", index)
    path.write_bytes(b"RIFF" + struct.pack("<I", len(body)) + body)
    return path


@pytest.fixture(scope="module")
def huge_avi(tmp_path_factory) -> Path:
    """Six 8000x8000 MJPG frames (a flat grey compresses to about 2.3 MB)."""
    frame = np.full((8000, 8000, 3), 90, np.uint8)
    return write_video(tmp_path_factory.mktemp("video") / "huge.avi", [frame] * 6, "MJPG", fps=1.0)


def rss_bytes(pid: int) -> int:
    status = Path(f"/proc/{pid}/status").read_text()
    return int(next(line.split()[1] for line in status.splitlines() if line.startswith("VmRSS:"))) * 1024


def peak_rss_bytes(pid: int) -> int:
    status = Path(f"/proc/{pid}/status").read_text()
    return int(next(line.split()[1] for line in status.splitlines() if line.startswith("VmHWM:"))) * 1024


def post_video(server, path: Path, **data) -> httpx.Response:
    with path.open("rb") as f:
        return httpx.post(f"{server.rest}/v1/localize:video", headers=C, timeout=120, data={"model": "west", **data},
                          files={"video": (path.name, f, "video/x-msvideo")})


def test_a_small_video_is_sampled_and_localised(server, models, tmp_path):
    rgbs = drive_frames(12, seed=83)
    for fourcc, name in (("MJPG", "v.avi"), ("mp4v", "v.mp4")):
        r = post_video(server, write_video(tmp_path / name, rgbs, fourcc, fps=2.0), interval_s="1.0")
        assert r.status_code == 200, r.text
        results = strict_json(r.text)["results"]
        assert [x["t"] for x in results] == [float(i) for i in range(6)] and all(x["status"]["code"] == 200 for x in results)


@pytest.mark.parametrize("liar", [False, True], ids=["declared-8000x8000", "declared-64x48"])
def test_an_avi_of_8000x8000_mjpg_frames_is_refused_without_decoding_them(server, models, huge_avi, tmp_path, liar):
    video = huge_avi
    if liar:  # declares 64x48, and so does its first frame: only each later frame's own JPEG header tells
        big = jpeg(np.full((8000, 8000, 3), 90, np.uint8))
        video = mjpg_avi(tmp_path / "liar.avi", [jpeg(drive_frames(1)[0])] + [big] * 5, 64, 48)
    pid = server.ports["pid"]
    post_video(server, write_video(tmp_path / "warm.avi", drive_frames(2), "MJPG"))  # the code paths are loaded
    before = rss_bytes(pid)
    Path(f"/proc/{pid}/clear_refs").write_text("5")  # restart the peak (VmHWM) from now
    t0 = time.monotonic()
    r = post_video(server, video)
    elapsed = time.monotonic() - t0
    grown, peak = rss_bytes(pid) - before, peak_rss_bytes(pid) - before
    print(f"{video.name}: {r.status_code} in {elapsed:.3f} s, RSS {grown / MIB:+.1f} MiB, peak {peak / MIB:+.1f} MiB")
    assert r.status_code == 400, r.text
    assert "8000x8000" in strict_json(r.text)["message"]
    assert grown < 100 * MIB and peak < 100 * MIB


def test_a_video_over_the_pixel_budget_is_refused(tmp_path_factory, models):
    work = tmp_path_factory.mktemp("video-budget")
    rgbs = drive_frames(12, seed=83)  # 64x48: 3072 pixels a frame
    video = write_video(work / "v.avi", rgbs, "MJPG", fps=2.0)
    srv = Server(work, work / "registry", env={"STRM_MAX_REQUEST_PIXELS": str(5 * 3072),
                                               "STRM_MAX_VIDEO_BYTES": str(len(video.read_bytes()) + 100)}).start()
    try:
        r = httpx.post(f"{srv.rest}/v1/models", headers=A, timeout=120,
                       files={"bundle": ("b.tar.gz", pack(models["west"]), "application/gzip")})
        assert r.status_code == 201, r.text
        ok = post_video(srv, video, interval_s="2.5")  # 3 frames kept
        assert ok.status_code == 200 and len(ok.json()["results"]) == 3
        over = post_video(srv, video, interval_s="1.0")  # 6 frames kept
        assert over.status_code == 413 and "max_request_pixels" in over.json()["message"], over.text
        big = write_video(work / "big.avi", drive_frames(40, seed=1), "MJPG")
        assert post_video(srv, big).status_code == 413
    finally:
        srv.stop()


# ----------------------------------------------------------------------------- item 8: slow clients


@pytest.fixture(scope="module")
def impatient(start_module_server):
    """A server with one-second header, keep-alive and handshake timeouts."""
    return start_module_server(env={"STRM_HTTP_HEADER_TIMEOUT_S": "1", "STRM_HTTP_KEEPALIVE_TIMEOUT_S": "1",
                                    "STRM_GRPC_HANDSHAKE_TIMEOUT_S": "1"}, name="impatient")


def dribble(socks: list[socket.socket], payload: bytes, gap_s: float = 0.1, give_up_s: float = 60.0) -> list[str]:
    """Send `payload` one byte per gap_s on every socket, never finishing it, until the server closes
    each one (or give_up_s passes: then the ones still open are reported "open")."""
    state = ["open"] * len(socks)
    for s in socks:
        s.setblocking(False)
    start, i = time.monotonic(), 0
    while "open" in state and time.monotonic() - start < give_up_s:
        for k, s in enumerate(socks):
            if state[k] != "open":
                continue
            try:
                s.send(payload[i % len(payload): i % len(payload) + 1])
                while s.recv(4096):  # a gRPC server says why (GOAWAY) before it closes
                    pass
                state[k] = "closed"
            except BlockingIOError:
                pass
            except OSError:
                state[k] = "closed"
        i += 1
        time.sleep(gap_s)
    return state


def test_rest_slowloris_connections_are_closed(impatient):
    socks = [socket.create_connection(("127.0.0.1", impatient.ports["rest"])) for _ in range(20)]
    t0 = time.monotonic()
    head = b"GET /healthz HTTP/1.1\r\nhost: strm\r\nx-padding: " + b"a" * 10_000
    assert dribble(socks, head) == ["closed"] * 20
    print(f"20 slowloris connections closed after {time.monotonic() - t0:.2f} s")
    assert httpx.get(f"{impatient.rest}/healthz").status_code == 200  # and the server still serves


def test_rest_a_silent_connection_and_an_idle_keep_alive_connection_are_closed(impatient):
    silent = socket.create_connection(("127.0.0.1", impatient.ports["rest"]))
    silent.settimeout(30)
    assert silent.recv(1) == b""  # never sent a byte: closed by the header timeout
    idle = socket.create_connection(("127.0.0.1", impatient.ports["rest"]))
    idle.sendall(b"GET /healthz HTTP/1.1\r\nhost: strm\r\n\r\n")
    idle.settimeout(30)
    answer = b""
    while chunk := idle.recv(4096):
        answer += chunk
    assert answer.startswith(b"HTTP/1.1 200 ")  # answered, then closed once idle for the keep-alive timeout


def test_grpc_a_connection_that_never_finishes_its_handshake_is_closed(impatient):
    socks = [socket.create_connection(("127.0.0.1", impatient.ports["grpc"])) for _ in range(5)]
    assert dribble(socks, b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n" + b"\0" * 1000) == ["closed"] * 5
    channel, loc, reg = grpc_stubs(impatient.grpc_target)
    try:
        assert reg.ListModels(rpb.ListModelsRequest(), metadata=CLIENT, timeout=30).models is not None
    finally:
        channel.close()


# ----------------------------------------------------------------------------- item 6: compute


@functools.cache
def big_frame(seed: int = 0) -> bytes:
    """A real 4096x3072 JPEG (the largest frame allowed) that compresses to about half a megabyte:
    cheap to send, about a tenth of a second to decode."""
    x = np.linspace(0, 255, 4096, dtype=np.float32)
    img = np.broadcast_to(x[None, :, None], (3072, 4096, 3)).astype(np.uint8).copy()
    img[seed % 64::64] = 0
    return jpeg(img, quality=80)


@pytest.fixture(scope="module")
def busy(start_module_server, models):
    """Small batches, a 2 s frame deadline, a 30-frame queue of which one key may hold 20."""
    srv = start_module_server(env={"STRM_MAX_BATCH": "2", "STRM_FRAME_DEADLINE_MS": "2000", "STRM_QUEUE_MAX_FRAMES": "30",
                                   "STRM_MAX_INFLIGHT_PER_PRINCIPAL": "20", "STRM_RETRY_AFTER_S": "60"}, name="busy")
    r = httpx.post(f"{srv.rest}/v1/models", headers=A, timeout=120,
                   files={"bundle": ("b.tar.gz", pack(models["west"]), "application/gzip")})
    assert r.status_code == 201, r.text
    return srv


def big_png_frame(seed: int = 0) -> bytes:
    """big_frame as a PNG: no reduced decode for it (a JPEG's DCT scaling), a full 4096x3072 decode."""
    x = np.linspace(0, 255, 4096, dtype=np.float32)
    img = np.broadcast_to(x[None, :, None], (3072, 4096, 3)).astype(np.uint8).copy()
    img[seed % 64::64] = 0
    return png(img)


def flood(server, keys: list[str], frames: int = 10, make=big_frame) -> list:
    """One /v1/localize call of `frames` big frames (`make(i)`) per key in `keys`, all at once; -> their
    futures (status, json)."""
    from concurrent.futures import ThreadPoolExecutor

    data = [make(i) for i in range(frames)]
    pool = ThreadPoolExecutor(len(keys))

    def call(key):
        r = httpx.post(f"{server.rest}/v1/localize", headers={"Authorization": f"Bearer {key}"}, timeout=120,
                       files=files_of(data), data={"timestamps": ",".join(str(i + 1) for i in range(frames))})
        return r.status_code, r.json()

    futures = [pool.submit(call, key) for key in keys]
    pool.shutdown(wait=False)
    return futures


def wait_queued(server, at_least: int) -> dict:
    """Poll /readyz until at_least frames are queued (a condition, not a sleep); -> the last answer."""
    for _ in range(2000):
        ready = httpx.get(f"{server.rest}/readyz").json()
        if ready["capacity"]["queued_frames"] >= at_least:
            return ready
        time.sleep(0.005)
    raise AssertionError(f"the flood never queued {at_least} frames: {ready}")


def test_a_request_over_the_pixel_budget_is_refused_from_the_headers(server, models):
    bomb_claims = [big_frame()] * 11  # 11 x 4096 x 3072 > 128 Mi pixels
    r = httpx.post(f"{server.rest}/v1/localize", headers=C, files=files_of(bomb_claims), timeout=60,
                   data={"timestamps": ",".join(str(i) for i in range(11)), "model": "west"})
    assert r.status_code == 413 and "max_request_pixels" in r.json()["message"], r.text
    channel, loc, _ = grpc_stubs(server.grpc_target)
    try:
        with pytest.raises(grpc.RpcError) as err:
            loc.Localize(lpb.LocalizeRequest(model="west", frames=[frame_msg(d, i + 1.0, i) for i, d in
                                                                   enumerate(bomb_claims)]), metadata=CLIENT, timeout=60)
        assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "max_request_pixels" in err.value.details()
    finally:
        channel.close()
    ten = httpx.post(f"{server.rest}/v1/localize", headers=C, files=files_of(bomb_claims[:10]), timeout=120,
                     data={"timestamps": ",".join(str(i + 1) for i in range(10)), "model": "west"})
    assert ten.status_code == 200 and all(x["status"]["code"] == 200 for x in ten.json()["results"])


def test_one_key_flooding_does_not_starve_another(busy):
    b_requests = flood(busy, [OTHER_KEY] * 2, make=big_png_frame)  # 20 frames: all of its share, seconds of decoding
    wait_queued(busy, 15)
    t0 = time.monotonic()
    r = httpx.post(f"{busy.rest}/v1/localize", headers=C, files=files_of([jpeg(drive_frames(1)[0])]), timeout=60,
                   data={"timestamps": "1.0"})
    waited = time.monotonic() - t0
    # B, with frames still queued, cannot queue another 20: that is its whole share.
    over_share = httpx.post(f"{busy.rest}/v1/localize", headers={"Authorization": f"Bearer {OTHER_KEY}"},
                            files=files_of([jpeg(drive_frames(1)[0])] * 20), timeout=60,
                            data={"timestamps": ",".join(str(i + 1) for i in range(20))})
    b_codes = [code for f in b_requests for code in [x["status"]["code"] for x in f.result()[1]["results"]]]
    print(f"A's frame answered in {waited:.3f} s while B had {len(b_codes)} frames in flight "
          f"({b_codes.count(504)} of them past their deadline)")
    assert r.status_code == 200, r.text
    assert r.json()["results"][0]["status"]["code"] == 200, r.json()
    assert over_share.status_code == 429 and "max_inflight_per_principal" in over_share.json()["message"]
    # And over gRPC, while B floods again.
    b_requests = flood(busy, [OTHER_KEY] * 2, make=big_png_frame)
    wait_queued(busy, 15)
    channel, loc, _ = grpc_stubs(busy.grpc_target)
    try:
        out = loc.Localize(lpb.LocalizeRequest(frames=[frame_msg(jpeg(drive_frames(1)[0]), 1.0, 0)]), metadata=CLIENT,
                           timeout=60)
        assert out.results[0].status.code == 0, out.results[0].status.message
    finally:
        channel.close()
    [f.result() for f in b_requests]


def test_readyz_and_the_metrics_say_when_the_service_is_at_capacity(busy):
    idle = httpx.get(f"{busy.rest}/readyz").json()
    assert idle["status"] == "ready" and idle["capacity"]["max_queued_frames"] == 30
    data = [big_frame(i) for i in range(10)]  # a third key's 10 more do not fit the 30-frame queue
    # 30 frames, each key within its quota of 20; PNGs, which hold the queue for their full decode
    futures = flood(busy, [OTHER_KEY, CLIENT_KEY, OTHER_KEY], make=big_png_frame)
    wait_queued(busy, 22)
    r = httpx.post(f"{busy.rest}/v1/localize", headers={"Authorization": f"Bearer {ADMIN_KEY}"}, timeout=120,
                   files=files_of(data), data={"timestamps": ",".join(str(i + 1) for i in range(10))})
    assert r.status_code == 503 and "inference queue cannot take" in r.json()["message"], r.text
    [f.result() for f in futures]
    ready = httpx.get(f"{busy.rest}/readyz")
    assert ready.status_code == 200 and ready.json()["at_capacity"] is True  # for retry_after_s after a refusal
    metrics = httpx.get(f"{busy.rest}/metrics").text
    assert "strm_at_capacity 1.0" in metrics and 'strm_refused_frames_total{reason="queue_full"}' in metrics
