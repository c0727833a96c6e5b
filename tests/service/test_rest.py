"""End to end over REST (and a little gRPC on the same process): a real `strm serve` on loopback."""

from __future__ import annotations

import base64

import cv2
import grpc
import httpx
import numpy as np
import pytest

from service.errors import Overloaded, SessionNotFound
from service_support import (
    ADMIN,
    ADMIN_KEY,
    CLIENT,
    CLIENT_KEY,
    OTHER_KEY,
    WEST,
    drive_frames,
    frame_msg,
    grpc_stubs,
    jpeg,
    make_bundle,
    pack,
    png_bomb,
)
from strm_protos import localizer_pb2 as lpb

pytestmark = pytest.mark.e2e  # a live server

NORM = (47.99, 10.99, 48.03, 11.05)
A = {"Authorization": f"Bearer {ADMIN_KEY}"}
C = {"Authorization": f"Bearer {CLIENT_KEY}"}
OTHER_AUTH = {"Authorization": f"Bearer {OTHER_KEY}"}
MAX_SESSIONS = 4


@pytest.fixture(scope="module")
def server_env():  # of conftest.py's `server`
    return {"STRM_MAX_SESSIONS": str(MAX_SESSIONS), "STRM_MAX_SESSIONS_PER_PRINCIPAL": "2",
            "STRM_ADMIN_RESERVED_SESSIONS": "1", "STRM_QUEUE_MAX_FRAMES": "6", "STRM_MAX_MESSAGE_BYTES": str(2 << 20)}


@pytest.fixture(scope="module")
def http(server):
    with httpx.Client(base_url=server.rest, timeout=60) as client:
        yield client


@pytest.fixture(scope="module")
def uploaded(http, tmp_path_factory):
    bundle = make_bundle(tmp_path_factory.mktemp("rest-bundle") / "west", "west", NORM, WEST, seed=4)
    r = http.post("/v1/models", headers=A, files={"bundle": ("../../etc/evil.tar.gz", pack(bundle), "application/gzip")},
                  data={"aliases": "production,stable"})
    assert r.status_code == 201, r.text
    return r.json()


def files_of(frames):
    return [("images", (f"../frame{i}.jpg", data, "image/jpeg")) for i, data in enumerate(frames)]


def test_model_uploaded_over_rest_then_used(http, uploaded):
    assert uploaded["ref"] == "west@1" and {"production", "stable"} <= set(uploaded["aliases"])
    assert uploaded["manifest"]["region_bbox"]["min_lon"] == WEST[1]
    assert [m["ref"] for m in http.get("/v1/models", headers=C).json()["models"]] == ["west@1"]
    assert http.get("/v1/models/west@stable", headers=C).json()["ref"] == "west@1"
    r = http.get("/v1/regions:resolve", params={"lat": 48.01, "lon": 11.01}, headers=C)
    assert [m["ref"] for m in r.json()["models"]] == ["west@1"]
    assert http.get("/v1/regions:resolve", params={"lat": 1.0, "lon": 1.0}, headers=C).json()["models"] == []
    assert http.get("/v1/regions:resolve", params={"lat": 95.0, "lon": 1.0}, headers=C).status_code == 422
    frames = [jpeg(f) for f in drive_frames(1)]
    res = http.post("/v1/localize", headers=C, files=files_of(frames), data={"timestamps": "1.0", "lat": "48.01",
                                                                                "lon": "11.01"})
    assert res.status_code == 200 and res.json()["results"][0]["model"] == "west@1"


def test_rest_localize_sequence_with_gmp(http, uploaded):
    rgbs = drive_frames(5, seed=2)
    frames = [jpeg(f) for f in rgbs]
    r = http.post("/v1/localize", headers=C, files=files_of(frames),
                  data={"timestamps": ["3", "4", "5", "6", "7"], "lat": "48.01", "lon": "11.01", "gmp": "every_n",
                        "gmp_every_n": "2"})
    assert r.status_code == 200, r.text
    res = r.json()["results"]
    assert [x["status"]["code"] for x in res] == [200] * 5
    assert [x["buffer_fill"] for x in res] == [1, 2, 3, 4, 4] and [x["warming"] for x in res] == [True] * 3 + [False] * 2
    assert [x["warming_reason"] for x in res] == [""] * 5  # filling, not too sparse
    assert all(np.isfinite([x["fix"]["lat"], x["fix"]["lon"], x["fix"]["horizontal_accuracy_m"]]).all() for x in res)
    assert [("gmp" in x) for x in res] == [True, False, True, False, True]
    img = cv2.imdecode(np.frombuffer(base64.b64decode(res[2]["gmp"]["data_base64"]), np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (32, 32, 3)


def test_frames_too_sparse_for_the_window_are_told_why_they_stay_warming(http, uploaded):
    frames = [jpeg(f) for f in drive_frames(3, seed=5)]
    r = http.post("/v1/localize", headers=C, files=files_of(frames),
                  data={"timestamps": ["0", "10", "20"], "lat": "48.01", "lon": "11.01"})
    assert r.status_code == 200, r.text
    res = r.json()["results"]
    assert [x["buffer_fill"] for x in res] == [1, 1, 1] and all(x["warming"] for x in res)
    assert res[0]["warming_reason"] == ""  # a first frame is only filling
    assert all("10 s after the previous one" in x["warming_reason"] and "at most 1.5 s apart" in x["warming_reason"]
               for x in res[1:]), res


def test_rest_bad_frames_and_limits(http, uploaded):
    good = jpeg(drive_frames(1)[0])
    r = http.post("/v1/localize", headers=C, files=files_of([good, b"", png_bomb(), good[:100]]),
                  data={"timestamps": "1,2,3,4", "lat": "48.01", "lon": "11.01"})
    assert r.status_code == 200
    codes = [x["status"]["code"] for x in r.json()["results"]]
    assert codes == [200, 400, 400, 400]
    assert r.json()["results"][2]["status"]["error"] == "InvalidFrame"
    r = http.post("/v1/localize", headers=C, files=files_of([good]), data={"timestamps": "1,2"})
    assert r.status_code == 422 and "timestamps" in r.json()["reasons"][0]
    r = http.post("/v1/localize", headers=C, files=files_of([b"\xff\xd8\xff" + b"\x00" * (3 << 20)]),
                  data={"timestamps": "1"})
    assert r.status_code == 413  # past max_message_bytes: refused while streaming the body
    r = http.post("/v1/localize", headers=C, files=files_of([good] * 8), data={"timestamps": ",".join(map(str, range(8))),
                                                                              "lat": "48.01", "lon": "11.01"})
    assert r.status_code == 503 and int(r.headers["Retry-After"]) >= 1  # more frames than the queue holds (6)
    r = http.post("/v1/localize", headers=C, files=files_of([good]), data={"timestamps": "1", "lat": "-33.9", "lon": "151.2"})
    assert r.status_code == 404 and r.json()["error"] == "NoModelForPosition"
    assert (r.json()["lat"], r.json()["lon"]) == (-33.9, 151.2)


def test_sessions_lifecycle(http, uploaded):
    r = http.post("/v1/sessions", headers=C, json={"prior": {"lat": 48.01, "lon": 11.01, "accuracy_m": 20},
                                                   "gmp_policy": {"mode": "on_request"}})
    assert r.status_code == 201, r.text
    sid = r.json()["session_id"]
    assert r.json()["model"] == "west@1" and r.json()["buffer_fill"] == 0
    rgbs = drive_frames(6, seed=6)
    out = []
    for i in range(0, 6, 2):
        r = http.post(f"/v1/sessions/{sid}/frames", headers=C, files=files_of([jpeg(rgbs[i]), jpeg(rgbs[i + 1])]),
                      data={"timestamps": f"{10 + i},{11 + i}", "want_gmp": "true"})
        assert r.status_code == 200, r.text
        out += r.json()["results"]
    assert [x["buffer_fill"] for x in out] == [1, 2, 3, 4, 4, 4]  # the buffer lives on between requests
    assert all("gmp" in x for x in out)
    info = http.get(f"/v1/sessions/{sid}", headers=C).json()
    assert info["frames"] == 6 and info["buffer_fill"] == 4 and not info["warming"]
    assert info["last_fix"]["lat"] == pytest.approx(out[-1]["fix"]["lat"])
    assert 0 < info["state_bytes"] < 20_000
    assert http.delete(f"/v1/sessions/{sid}", headers=C).status_code == 204
    assert http.get(f"/v1/sessions/{sid}", headers=C).status_code == 404
    assert http.post(f"/v1/sessions/{sid}/frames", headers=C, files=files_of([jpeg(rgbs[0])]),
                     data={"timestamps": "1"}).status_code == 404
    assert http.get("/v1/sessions/..%2F..%2Fetc", headers=C).status_code in (404, 422)


def test_rest_push_to_a_session_a_live_stream_holds_is_refused_at_once(http, server, uploaded):
    import queue

    sid = http.post("/v1/sessions", headers=C, json={"model": "west"}).json()["session_id"]
    rgbs = drive_frames(3, seed=8)
    outbox: queue.Queue = queue.Queue()
    outbox.put(lpb.StreamLocalizeRequest(open=lpb.SessionOpen(session_id=sid)))
    outbox.put(lpb.StreamLocalizeRequest(frame=frame_msg(jpeg(rgbs[0]), 1.0, 1)))
    channel, loc, _ = grpc_stubs(server.grpc_target)
    try:
        responses = loc.StreamLocalize(iter(outbox.get, None), metadata=CLIENT, timeout=60)
        assert next(responses).result.status.code == 0  # the stream holds the session now
        r = http.post(f"/v1/sessions/{sid}/frames", headers=C, files=files_of([jpeg(rgbs[1])]), data={"timestamps": "2"})
        assert r.status_code == 409 and "live stream on this server" in r.json()["message"], r.text
        assert "Retry-After" in r.headers
        outbox.put(None)  # the stream ends and lets go of the session
        assert list(responses) == []
    finally:
        channel.close()
    # the refused frame left no trace: the stream's frame and this one make the window
    r = http.post(f"/v1/sessions/{sid}/frames", headers=C, files=files_of([jpeg(rgbs[2])]), data={"timestamps": "2"})
    assert r.status_code == 200 and r.json()["results"][0]["buffer_fill"] == 2, r.text
    assert http.delete(f"/v1/sessions/{sid}", headers=C).status_code == 204


def test_max_sessions_and_the_per_key_quota(http, server, uploaded):
    """max_sessions=4, two a key, one kept for an admin: one key filling its quota (429, its own
    limit) does not lock another out, the others fill the server (503) but for the admin's room."""
    made = []

    def open_until_refused(headers):
        for _ in range(MAX_SESSIONS + 1):
            r = http.post("/v1/sessions", headers=headers, json={"model": "west"})
            if r.status_code in (429, 503):
                assert "Retry-After" in r.headers
                return r.status_code, r.json()["message"]
            assert r.status_code == 201, r.text
            made.append((headers, r.json()["session_id"]))
        raise AssertionError("never refused")

    assert open_until_refused(C) == (429, "the API key 'client' holds its maximum of 2 open sessions "
                                          "(max_sessions_per_principal); delete or let some expire")
    channel, loc, _ = grpc_stubs(server.grpc_target)
    with pytest.raises(grpc.RpcError) as err:  # the same quota over gRPC
        list(loc.StreamLocalize(iter([lpb.StreamLocalizeRequest(open=lpb.SessionOpen(model="west")),
                                      lpb.StreamLocalizeRequest(frame=frame_msg(jpeg(drive_frames(1)[0]), 1.0, 1))]),
                                metadata=CLIENT, timeout=10))
    assert err.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED and "max_sessions_per_principal" in err.value.details()
    before = len(made)
    status, refused = open_until_refused(OTHER_AUTH)
    assert len(made) > before, "the other key was locked out"
    assert status == 503 and "maximum of 3 sessions" in refused  # all but the admin's one
    assert open_until_refused(A) == (503, "the server holds its maximum of 4 sessions")
    with pytest.raises(grpc.RpcError) as err:
        list(loc.StreamLocalize(iter([lpb.StreamLocalizeRequest(open=lpb.SessionOpen(model="west"))]),
                                metadata=ADMIN, timeout=10))
    assert err.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED and "maximum of 4 sessions" in err.value.details()
    channel.close()
    for headers, sid in made:
        assert http.delete(f"/v1/sessions/{sid}", headers=headers).status_code == 204
    r = http.post("/v1/sessions", headers=C, json={"model": "west"})  # room again
    assert r.status_code == 201 and http.delete(f"/v1/sessions/{r.json()['session_id']}", headers=C).status_code == 204


def test_rest_auth_cases(http, uploaded):
    for headers in ({}, {"Authorization": "Bearer nope"}, {"Authorization": "Token " + CLIENT_KEY}):
        r = http.get("/v1/models", headers=headers)
        assert r.status_code == 401 and r.headers["WWW-Authenticate"] == "Bearer"
    assert http.put("/v1/models/west/aliases/canary", headers=C, json={"version": 1}).status_code == 403
    assert http.delete("/v1/models/west@1", headers=C).status_code == 403
    assert http.post("/v1/models", headers=C, files={"bundle": ("b.tar.gz", b"x")}).status_code == 403
    r = http.put("/v1/models/west/aliases/canary", headers=A, json={"version": 1})
    assert r.status_code == 200 and "canary" in r.json()["aliases"]
    r = http.post("/v1/models", headers=A, files={"bundle": ("b.tar.gz", b"not a tarball")})
    assert r.status_code == 422 and r.json()["reasons"]
    assert http.get("/v1/models/nothing-here", headers=C).status_code == 404


def test_ops_endpoints(http, uploaded):
    assert http.get("/healthz").json() == {"status": "ok"}
    assert http.get("/readyz").status_code == 200
    spec = http.get("/openapi.json").json()
    assert {"/v1/localize", "/v1/sessions", "/v1/sessions/{session_id}/frames", "/v1/models", "/v1/regions:resolve"} <= set(spec["paths"])
    text = http.get("/metrics").text
    for name in ("strm_frames_total{code=\"OK\",model=\"west@1\"}", "strm_frame_latency_seconds_bucket",
                 "strm_active_sessions", "strm_batch_size_bucket", "strm_queue_depth", "strm_model_loads_total",
                 "strm_model_evictions_total", "strm_requests_total"):
        assert name in text, name


def test_rest_and_grpc_speak_one_per_frame_status_vocabulary(http, server, uploaded):
    """The same frames over both transports: REST's status carries gRPC's google.rpc code (name and
    number) beside its HTTP status, and both echo the client's sequence numbers."""
    from service_support import frame_msg, grpc_stubs
    from strm_protos import localizer_pb2 as lpb

    good = jpeg(drive_frames(1)[0])
    frames = [good, b"", good]
    r = http.post("/v1/localize", headers=C, files=files_of(frames),
                  data={"timestamps": "1,2,3", "lat": "48.01", "lon": "11.01", "sequences": "7,8,9"})
    assert r.status_code == 200, r.text
    rest = r.json()["results"]
    channel, loc, _ = grpc_stubs(server.grpc_target)
    try:
        out = loc.Localize(lpb.LocalizeRequest(frames=[frame_msg(d, i + 1.0, 7 + i) for i, d in enumerate(frames)],
                                               prior=lpb.Prior(lat=48.01, lon=11.01)), metadata=CLIENT, timeout=60)
    finally:
        channel.close()
    assert [x["status"]["rpc_code"] for x in rest] == [g.status.code for g in out.results] == [0, 3, 0]
    assert [x["status"]["rpc"] for x in rest] == ["OK", "INVALID_ARGUMENT", "OK"]
    assert [x["status"]["code"] for x in rest] == [200, 400, 200]  # and the HTTP status for REST clients
    assert [x["sequence"] for x in rest] == [g.sequence for g in out.results] == [7, 8, 9]
    unnumbered = http.post("/v1/localize", headers=C, files=files_of([good, good]),
                           data={"timestamps": "1,2", "lat": "48.01", "lon": "11.01"}).json()["results"]
    assert [x["sequence"] for x in unnumbered] == [1, 2]  # counted from 1 when the client gives none


def test_one_error_table_serves_both_adapters():
    import grpc

    from service import errors as SE
    from service.grpc_api import status_of
    from service.rest.errors import http_of
    from strm.bundle import errors as E

    for exc in (E.InvalidFrame("x"), SessionNotFound("x"), SE.SessionBusy("s"), SE.ModelUnavailable("m"),
                SE.RequestTooLarge("r"), Overloaded("o", 1.0), ValueError("not ours")):
        codes = SE.codes_of(exc)
        assert status_of(exc) == grpc.StatusCode[codes.rpc] and status_of(exc).value[0] == codes.rpc_code
        assert http_of(exc) == codes.http
    assert SE.codes_of(SE.ModelUnavailable("m")) == ("FAILED_PRECONDITION", 409)  # one answer on both transports


def test_only_ascii_digits_are_numbers_and_track_points_are_positive(http, uploaded):
    frame = jpeg(drive_frames(1)[0])
    r = http.post("/v1/sessions", headers=C, json={"model": "west"})
    assert r.status_code == 201, r.text
    sid = r.json()["session_id"]
    for field, value in (("sequences", "\uff11"), ("timestamps", "\uff11")):  # a fullwidth "1"
        data = {"timestamps": "5", field: value}
        r = http.post(f"/v1/sessions/{sid}/frames", headers=C, files=files_of([frame]), data=data)
        assert r.status_code == 422, (field, r.text)
    assert http.delete(f"/v1/sessions/{sid}", headers=C).status_code == 204
    for points in ("-5", "0"):
        assert http.get("/v1/tracks", headers=C, params={"points": points}).status_code == 422


def test_every_answer_says_not_to_be_framed_sniffed_or_to_load_from_elsewhere(http, uploaded):
    for path, headers in (("/", {}), ("/v1/models", C), ("/v1/models", {}), ("/healthz", {})):
        r = http.get(path, headers=headers)
        assert r.headers["x-frame-options"] == "DENY" and r.headers["x-content-type-options"] == "nosniff", path
        assert "default-src 'self'" in r.headers["content-security-policy"], path


def test_small_things_a_client_meets(http, uploaded):
    """The preview's 404 names what is missing, the page has its icon, and the key tool prints its usage."""
    import subprocess
    import sys

    r = http.get("/v1/models/west@1/preview.png", headers=C)
    assert r.status_code == 404 and r.json()["message"] == "west@1 carries no preview.png"
    icon = http.get("/favicon.ico")
    assert icon.status_code == 200 and icon.headers["content-type"].startswith("image/svg+xml")
    out = subprocess.run([sys.executable, "-m", "service.auth", "--help"], capture_output=True, text=True)
    assert out.returncode == 0 and "STRM_API_KEYS" in out.stdout and "[" not in out.stdout.splitlines()[0]


def test_the_spec_declares_the_keys_and_which_routes_need_one(http):
    spec = http.get("/openapi.json").json()
    schemes = spec["components"]["securitySchemes"]
    assert schemes["bearer"] == {**schemes["bearer"], "type": "http", "scheme": "bearer"}
    assert schemes["apiKey"]["in"] == "header" and schemes["apiKey"]["name"] == "x-api-key"
    paths = spec["paths"]
    assert paths["/v1/localize"]["post"]["security"] == [{"bearer": []}, {"apiKey": []}]
    assert "`admin` scope" in paths["/v1/models"]["post"]["description"]
    assert paths["/healthz"]["get"]["security"] == [] and paths["/metrics"]["get"]["security"] == []
    for path, item in paths.items():
        if path.startswith("/v1/"):
            assert all(op.get("security") for op in item.values() if isinstance(op, dict)), path


# Last in the module: it deletes the model the other tests use.
def test_delete_model_over_rest(http, uploaded):
    bare = http.delete("/v1/models/west", headers=A)  # a bare name would delete whichever version is latest
    assert bare.status_code == 422 and "path.ref" in bare.json()["message"], bare.text
    assert http.get("/v1/models/west@1", headers=C).status_code == 200
    assert http.delete("/v1/models/west@1", headers=A).status_code == 204
    assert http.get("/v1/models/west@1", headers=C).status_code == 404
    r = http.post("/v1/localize", headers=C, files=files_of([jpeg(drive_frames(1)[0])]),
                  data={"timestamps": "1", "lat": "48.01", "lon": "11.01"})
    assert r.status_code == 404

