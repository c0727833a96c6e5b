"""schemathesis against the real server's /openapi.json: a bounded run, no 5xx, and every 4xx carries
a JSON body with a non-empty `message` a person can act on.

The server is a real `strm serve` on loopback with one tiny model uploaded, so generated requests
reach the core (sessions, routing, frame decoding) and not only the validation layer. Every call
carries the admin key (which implies `localize`); one more test checks the unauthenticated answers.
"""

from __future__ import annotations

import httpx
import pytest
import schemathesis
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

from service_support import ADMIN_KEY, CLIENT_KEY, OTHER_KEY, WEST, drive_frames, jpeg, make_bundle, pack, strict_json

pytestmark = pytest.mark.e2e  # schemathesis against a live server

NORM = (47.99, 10.99, 48.03, 11.05)
A = {"Authorization": f"Bearer {ADMIN_KEY}"}
EXAMPLES = 25  # per operation; about 14 operations


@pytest.fixture(scope="module")
def server_env():  # of conftest.py's `server`
    return {"STRM_MAX_SESSIONS": "50", "STRM_MAX_UPLOAD_BYTES": str(4 << 20)}


@pytest.fixture(scope="module")
def server(server):
    """conftest.py's `server`, with west@1 (alias production) uploaded."""
    bundle = make_bundle(server.workdir / "west", "west", NORM, WEST, seed=1)
    r = httpx.post(f"{server.rest}/v1/models", headers=A, files={"bundle": ("b.tar.gz", pack(bundle), "application/gzip")},
                   data={"aliases": "production"}, timeout=60)
    assert r.status_code == 201, r.text
    return server


def check_answer(case, response) -> None:
    """The contract every answer must meet, whatever the input."""
    code = response.status_code
    where = f"{case.method} {case.formatted_path} -> {code}: {response.text[:400]}"
    assert code < 500, where
    if 400 <= code < 500:
        ctype = response.headers.get("content-type") or response.headers.get("Content-Type") or ""
        ctype = ctype[0] if isinstance(ctype, list) else ctype  # schemathesis keeps every header as a list
        assert ctype.startswith("application/json"), where
        body = response.json()
        assert isinstance(body.get("message"), str) and len(body["message"].strip()) >= 8, where
        assert body.get("error"), where


def test_openapi_fuzz_no_5xx_and_4xx_explain_themselves(server):
    api = schemathesis.openapi.from_url(f"{server.rest}/openapi.json")
    failures: dict[str, str] = {}
    operations = calls = 0
    for result in api.get_all_operations():
        op = result.ok()
        operations += 1

        @settings(max_examples=EXAMPLES, deadline=None, database=None, derandomize=True,
                  phases=[Phase.explicit, Phase.generate], suppress_health_check=list(HealthCheck))
        @given(op.as_strategy())
        def fuzz(case):
            case.headers = {**(case.headers or {}), **A}
            nonlocal calls
            calls += 1
            response = case.call(timeout=60)
            try:
                check_answer(case, response)
            except AssertionError as exc:
                failures.setdefault(op.label, str(exc))

        fuzz()
    assert operations >= 12 and calls >= 8 * operations, (operations, calls)  # every route, many inputs each
    assert not failures, "\n".join(f"{k}: {v}" for k, v in failures.items())
    assert httpx.get(f"{server.rest}/readyz", timeout=10).status_code == 200  # and the server is still fine


def test_the_checker_catches_a_bare_4xx_and_a_5xx():
    """check_answer must fail on the answers it exists to catch (FastAPI's default bodies, a 500)."""

    class Resp:
        def __init__(self, code, text, ctype="application/json"):
            self.status_code, self.text, self.headers = code, text, {"content-type": ctype}

        def json(self):
            import json

            return json.loads(self.text)

    class Case:
        method, formatted_path = "GET", "/x"

    for bad in (Resp(500, "Internal Server Error", "text/plain"), Resp(404, '{"detail": "Not Found"}'),
                Resp(422, '{"error": "X", "message": ""}')):
        with pytest.raises(AssertionError):
            check_answer(Case(), bad)
    check_answer(Case(), Resp(404, '{"error": "NotFound", "message": "no route /x"}'))


def test_regressions_found_by_fuzzing(server):
    """Inputs the fuzzer found that used to answer 500 or a bare FastAPI body."""
    with httpx.Client(base_url=server.rest, headers=A, timeout=30) as http:
        jpeg = b"\xff\xd8\xff\xe0" + b"\x00" * 32
        r = http.post("/v1/localize", files=[("images", ("a.jpg", jpeg, "image/jpeg"))], data={"timestamps": "redis_prefix"})
        assert r.status_code == 422 and "'redis_prefix' is not a number" in r.json()["message"], r.text
        r = http.post("/v1/sessions", json={"prior": {"lat": 91, "lon": 0}})
        assert r.status_code == 422 and "prior.lat" in r.json()["message"], r.text
        r = http.get("/v1/no-such-route")
        assert r.status_code == 404 and r.json()["message"] == "no route /v1/no-such-route", r.text
        r = http.put("/healthz")
        assert r.status_code == 405 and "PUT is not allowed" in r.json()["message"], r.text
        assert r.headers.get_list("allow") == ["GET"], r.headers  # one Allow, every method of the path
    r = httpx.get(f"{server.rest}/v1/models", timeout=30)
    assert r.status_code == 401 and r.json()["message"], r.text


# ----------------------------------------------------------------------------- cross-tenant


def test_another_keys_session_answers_like_any_unknown_id(server):
    """Whatever another `localize` key sends to a session it does not own -- read, push, delete, its
    tracks -- the answer is the one for an id nobody holds, and the owner's session is untouched."""
    from hypothesis import strategies as st

    from service_support import CLIENT_KEY, OTHER_KEY, drive_frames, jpeg

    mine, theirs = {"Authorization": f"Bearer {CLIENT_KEY}"}, {"Authorization": f"Bearer {OTHER_KEY}"}
    frame = jpeg(drive_frames(1, seed=3)[0])
    with httpx.Client(base_url=server.rest, timeout=30) as http:
        sid = http.post("/v1/sessions", headers=mine, json={"model": "west"}).json()["session_id"]
        assert http.post(f"/v1/sessions/{sid}/frames", headers=mine, files=[("images", ("a.jpg", frame, "image/jpeg"))],
                         data={"timestamps": "5"}).status_code == 200

        def call(method: str, session_id: str, sub: str) -> httpx.Response:
            if method == "POST":
                return http.post(f"/v1/sessions/{session_id}/frames", headers=theirs,
                                 files=[("images", ("a.jpg", frame, "image/jpeg"))], data={"timestamps": "6"})
            return http.request(method, f"/v1/{sub}/{session_id}" + ("/frame.jpg" if sub == "tracks" else ""),
                                headers=theirs)

        @settings(max_examples=30, deadline=None, database=None, derandomize=True,
                  suppress_health_check=[HealthCheck.function_scoped_fixture])
        @given(method=st.sampled_from(["GET", "DELETE", "POST"]), sub=st.sampled_from(["sessions", "tracks"]),
               other_id=st.from_regex(r"\A[A-Za-z0-9_-]{8,64}\Z"))
        def probe(method, sub, other_id):
            if method != "GET":
                sub = "sessions"
            r, unknown = call(method, sid, sub), call(method, other_id, sub)
            assert r.status_code == unknown.status_code == 404, (method, sub, r.text, unknown.text)
            assert r.text.replace(sid, other_id) == unknown.text

        probe()
        info = http.get(f"/v1/sessions/{sid}", headers=mine).json()
        assert info["frames"] == 1 and info["buffer_entries"] == 1  # nothing the other key did reached it
        assert http.delete(f"/v1/sessions/{sid}", headers=mine).status_code == 204


def test_hostile_uploads_are_422_with_their_reason(server, tmp_path):
    """Archives and manifests built to break the upload gate (tests/hostile_bundles.py): each is a 422
    whose reasons say what was wrong, and the server serves on."""
    from hostile_bundles import hostile_uploads

    bundle = make_bundle(tmp_path / "hostile", "hostile", NORM, WEST, seed=3)
    with httpx.Client(base_url=server.rest, headers=A, timeout=60) as http:
        for case in hostile_uploads(bundle, tmp_path):
            r = http.post("/v1/models", files={"bundle": ("b.tar.gz", case.blob, "application/gzip")})
            assert r.status_code == 422, (case.name, r.status_code, r.text[:400])
            body = r.json()
            assert body["error"] == "ValidationFailed" and any(case.words in x for x in body["reasons"]), (case.name, body)
        assert [m["ref"] for m in http.get("/v1/models").json()["models"]] == ["west@1"]
    assert httpx.get(f"{server.rest}/readyz", timeout=10).status_code == 200


# Numbers a form field or a JSON body can carry that are not finite, or overflow to infinity.
NON_FINITE = (st.sampled_from(["nan", "NaN", "-nan", "inf", "-inf", "+inf", "Infinity", "-Infinity", "1e400", "-1e999"])
              | st.builds(lambda sign, digits, e: f"{sign}{digits}e{e}", st.sampled_from(["", "-", "+"]),
                          st.integers(1, 10**6), st.integers(309, 100_000))
              | st.integers(310, 2000).map(lambda n: "9" * n))


@pytest.fixture(scope="module")
def tenant_session(server):
    """A session of the `client` key, with two frames in it, that another key's fuzzing must leave alone."""
    http = httpx.Client(base_url=server.rest, headers={"Authorization": f"Bearer {CLIENT_KEY}"}, timeout=30)
    sid = http.post("/v1/sessions", json={"prior": {"lat": 48.01, "lon": 11.01}}).json()["session_id"]
    frames = [jpeg(f) for f in drive_frames(64, seed=9)]
    r = http.post(f"/v1/sessions/{sid}/frames", files=[("images", ("f.jpg", d, "image/jpeg")) for d in frames[:2]],
                  data={"timestamps": "1,2"})
    assert [x["status"]["code"] for x in r.json()["results"]] == [200, 200]
    return _Tenant(http, sid, frames)


class _Tenant:
    def __init__(self, http, sid, frames):
        self.http, self.sid, self.frames, self.step = http, sid, frames, 3

    def __repr__(self) -> str:  # hypothesis prints the arguments of a failing example
        return f"<session {self.sid} of the client key>"


@settings(max_examples=40, deadline=None, database=None, derandomize=True,
          suppress_health_check=list(HealthCheck))
@given(ts=st.lists(NON_FINITE | st.floats(0, 1e6).map(str), min_size=1, max_size=3),
       lat=st.none() | NON_FINITE, lon=NON_FINITE, acc=st.none() | NON_FINITE)
def test_non_finite_numbers_from_one_key_answer_4xx_and_leave_another_keys_session_alone(server, tenant_session, ts,
                                                                                        lat, lon, acc):
    other = {"Authorization": f"Bearer {OTHER_KEY}"}
    frame = tenant_session.frames[0]
    data = {"timestamps": ",".join(ts), **({"lat": lat, "lon": lon} if lat is not None else {}),
            **({"accuracy_m": acc} if acc is not None else {})}
    with httpx.Client(base_url=server.rest, headers=other, timeout=30) as http:
        r = http.post("/v1/localize", files=[("images", ("f.jpg", frame, "image/jpeg"))] * len(ts), data=data)
        assert r.status_code < 500, r.text
        body = strict_json(r.text)
        if r.status_code == 200:
            for x in body["results"]:
                assert x["status"]["code"] in (200, 400) and (x["t"] is not None or x["status"]["code"] == 400), x
        r = http.get("/v1/regions:resolve", params={"lat": lat or "nan", "lon": lon})
        assert r.status_code == 422 or r.status_code == 200, r.text
        strict_json(r.text)
        r = http.post("/v1/sessions", content=f'{{"prior": {{"lat": {lat or "NaN"}, "lon": {lon}}}}}',
                      headers={"content-type": "application/json"})
        assert r.status_code in (201, 422), r.text
        strict_json(r.text)
    # The other key's session goes on: one more frame, one more fix, all of it finite.
    tenant = tenant_session
    r = tenant.http.post(f"/v1/sessions/{tenant.sid}/frames", data={"timestamps": str(tenant.step)},
                         files=[("images", ("f.jpg", tenant.frames[tenant.step % len(tenant.frames)], "image/jpeg"))])
    assert r.status_code == 200 and strict_json(r.text)["results"][0]["status"]["code"] == 200, r.text
    assert strict_json(tenant.http.get(f"/v1/sessions/{tenant.sid}").text)["last_fix"]["t"] == tenant.step
    tenant.step += 1
