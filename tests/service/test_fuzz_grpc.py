"""gRPC with bad input: malformed and oversized messages, wrong message order, hostile field values.

One real `strm serve` with small limits (1 MiB messages, 256 KiB frames, 4 MiB uploads). Every bad
call must end with a definite status and a message that says what was wrong -- never UNKNOWN (an
unhandled exception in a servicer), never a hang -- and the server must keep serving good streams.
"""

from __future__ import annotations

import math

import grpc
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from service_support import (
    ADMIN,
    CLIENT,
    OTHER,
    WEST,
    drive_frames,
    frame_msg,
    jpeg,
    make_bundle,
    pack,
    png_bomb,
    upload_grpc,
)
from strm_protos import localizer_pb2 as lpb
from strm_protos import model_registry_pb2 as rpb

pytestmark = pytest.mark.e2e  # a live server

NORM = (47.99, 10.99, 48.03, 11.05)
PRIOR = lpb.Prior(lat=48.01, lon=11.01)
MAX_MESSAGE = 1 << 20
MAX_FRAME = 256 << 10
MAX_UPLOAD = 4 << 20
SC = grpc.StatusCode
FUZZ = settings(max_examples=40, deadline=None, database=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])


@pytest.fixture(scope="module")
def server_env():  # of conftest.py's `server`
    return {"STRM_MAX_MESSAGE_BYTES": str(MAX_MESSAGE), "STRM_MAX_FRAME_BYTES": str(MAX_FRAME),
            "STRM_MAX_UPLOAD_BYTES": str(MAX_UPLOAD), "STRM_MAX_FRAMES_PER_REQUEST": "8", "STRM_MAX_SESSIONS": "1000"}


@pytest.fixture(scope="module")
def channel(server, tmp_path_factory):
    ch = grpc.insecure_channel(server.grpc_target, options=[("grpc.max_send_message_length", 64 << 20),
                                                            ("grpc.max_receive_message_length", 64 << 20)])
    from strm_protos import model_registry_pb2_grpc

    bundle = make_bundle(tmp_path_factory.mktemp("fuzz-grpc-bundle") / "west", "west", NORM, WEST, seed=2)
    upload_grpc(model_registry_pb2_grpc.ModelRegistryStub(ch), pack(bundle), aliases=["production"])
    yield ch
    ch.close()


@pytest.fixture(scope="module")
def loc(channel):
    from strm_protos import localizer_pb2_grpc

    return localizer_pb2_grpc.LocalizerStub(channel)


@pytest.fixture(scope="module")
def reg(channel):
    from strm_protos import model_registry_pb2_grpc

    return model_registry_pb2_grpc.ModelRegistryStub(channel)


GOOD = [jpeg(f) for f in drive_frames(3, seed=5)]


def run_stream(loc, requests, timeout=30):
    """-> (results, status code, details); the call's own status, never an exception."""
    out = []
    try:
        for resp in loc.StreamLocalize(iter(requests), metadata=CLIENT, timeout=timeout):
            out.append(resp.result)
    except grpc.RpcError as exc:
        return out, exc.code(), exc.details() or ""
    return out, SC.OK, ""


def assert_still_serving(loc):
    reqs = [lpb.StreamLocalizeRequest(open=lpb.SessionOpen(prior=PRIOR))]
    reqs += [lpb.StreamLocalizeRequest(frame=frame_msg(d, 100.0 + i, i)) for i, d in enumerate(GOOD)]
    out, code, details = run_stream(loc, reqs)
    assert code == SC.OK and [r.status.code for r in out] == [0, 0, 0], (code, details)


# ----------------------------------------------------------------------------- message order


def test_frames_before_the_opening_message(loc):
    out, code, details = run_stream(loc, [lpb.StreamLocalizeRequest(frame=frame_msg(GOOD[0], 1.0, 1))])
    assert (out, code) == ([], SC.INVALID_ARGUMENT) and "first message of a stream must be `open`" in details
    out, code, details = run_stream(loc, [lpb.StreamLocalizeRequest()])  # neither open nor frame
    assert code == SC.INVALID_ARGUMENT and "`open`" in details


def test_two_opening_messages_the_second_is_refused_and_the_stream_goes_on(loc):
    o = lpb.StreamLocalizeRequest(open=lpb.SessionOpen(prior=PRIOR))
    reqs = [o, lpb.StreamLocalizeRequest(frame=frame_msg(GOOD[0], 1.0, 1)), o,
            lpb.StreamLocalizeRequest(frame=frame_msg(GOOD[1], 2.0, 2)), lpb.StreamLocalizeRequest(),
            lpb.StreamLocalizeRequest(frame=frame_msg(GOOD[2], 3.0, 3))]
    out, code, details = run_stream(loc, reqs)
    assert code == SC.OK, details
    assert [r.status.code for r in out] == [0, SC.INVALID_ARGUMENT.value[0], 0, SC.INVALID_ARGUMENT.value[0], 0]
    assert "only the first message of a stream may be `open`" in out[1].status.message
    assert len({r.session_id for r in out}) == 1 and [r.buffer_fill for r in out if r.status.code == 0] == [1, 2, 3]


def test_empty_streams(loc):
    assert run_stream(loc, []) == ([], SC.OK, "")
    assert run_stream(loc, [lpb.StreamLocalizeRequest(open=lpb.SessionOpen(prior=PRIOR))]) == ([], SC.OK, "")


def test_upload_message_order_and_empty_uploads(reg):
    def call(reqs):
        try:
            reg.UploadModel(iter(reqs), metadata=ADMIN, timeout=30)
        except grpc.RpcError as exc:
            return exc.code(), exc.details() or ""
        return SC.OK, ""

    meta = rpb.UploadModelRequest(metadata=rpb.UploadModelMetadata())
    for reqs in ([], [meta], [meta, meta], [rpb.UploadModelRequest()], [rpb.UploadModelRequest(chunk=b"\x1f\x8b" + b"x" * 100)],
                 [rpb.UploadModelRequest(chunk=b"not a tarball"), meta]):
        code, details = call(reqs)
        assert code == SC.INVALID_ARGUMENT and len(details) > 10, (reqs[:1], code, details)


# ----------------------------------------------------------------------------- malformed bytes


def raw_call(channel, method: str, payloads: list[bytes], streaming_in: bool, timeout=20):
    """Send bytes that need not be valid protobuf; -> status code."""
    if streaming_in:
        call = channel.stream_stream(method, request_serializer=None, response_deserializer=None)
        try:
            list(call(iter(payloads), metadata=ADMIN, timeout=timeout))
        except grpc.RpcError as exc:
            return exc.code(), exc.details() or ""
        return SC.OK, ""
    call = channel.unary_unary(method, request_serializer=None, response_deserializer=None)
    try:
        call(payloads[0], metadata=ADMIN, timeout=timeout)
    except grpc.RpcError as exc:
        return exc.code(), exc.details() or ""
    return SC.OK, ""


def test_bytes_that_are_not_protobuf(channel, loc):
    bad = b"\xff\xff\xff\xff\xff\xff\xff\xff\xff\xff\x01"  # a varint that never ends
    for method, streaming in (("/strm.v1.Localizer/StreamLocalize", True), ("/strm.v1.Localizer/Localize", False),
                              ("/strm.v1.ModelRegistry/UploadModel", True), ("/strm.v1.ModelRegistry/GetModel", False)):
        code, details = raw_call(channel, method, [bad], streaming)
        # grpc's own answer to an undecodable request (as in every gRPC implementation), not a crash or a hang
        assert code in (SC.INTERNAL, SC.INVALID_ARGUMENT), (method, code, details)
        assert "deserializ" in details.lower() or "not valid protobuf" in details, (method, code, details)
    # garbage after good frames: those are answered, then the stream ends INVALID_ARGUMENT (not OK, not UNKNOWN)
    opening = lpb.StreamLocalizeRequest(open=lpb.SessionOpen(prior=PRIOR)).SerializeToString()
    frame = lpb.StreamLocalizeRequest(frame=frame_msg(GOOD[0], 1.0, 7)).SerializeToString()
    call = channel.stream_stream("/strm.v1.Localizer/StreamLocalize", request_serializer=None,
                                 response_deserializer=lpb.StreamLocalizeResponse.FromString)
    got = []
    with pytest.raises(grpc.RpcError) as err:
        for resp in call(iter([opening, frame, bad, frame]), metadata=CLIENT, timeout=20):
            got.append(resp.result)
    assert err.value.code() == SC.INVALID_ARGUMENT and "not valid protobuf" in err.value.details()
    assert [(r.sequence, r.status.code) for r in got] == [(7, 0)]
    assert_still_serving(loc)


@FUZZ
@given(st.lists(st.binary(max_size=200), min_size=1, max_size=4))
def test_arbitrary_bytes_on_the_stream(channel, loc, payloads):
    ok_first = True
    try:
        first = lpb.StreamLocalizeRequest.FromString(payloads[0])
        ok_first = first.HasField("open")
    except Exception:
        ok_first = False
    code, details = raw_call(channel, "/strm.v1.Localizer/StreamLocalize", payloads, True)
    assert code not in (SC.UNKNOWN, SC.DEADLINE_EXCEEDED), (code, details)
    if not ok_first:
        assert code != SC.OK, details


# ----------------------------------------------------------------------------- hostile field values


@FUZZ
@given(st.integers(-2**63, 2**63 - 1), st.integers(-2**31, 2**31 - 1), st.integers(0, 2**64 - 1),
       st.sampled_from([0, 1, 2, 3, 99]), st.integers(0, 2**32 - 1), st.integers(0, 2**32 - 1))
def test_frame_fields_any_values(loc, seconds, nanos, sequence, encoding, width, height):
    f = lpb.Frame(data=GOOD[0], sequence=sequence, encoding=encoding, width=width, height=height)
    f.capture_time.seconds, f.capture_time.nanos = seconds, nanos
    out, code, details = run_stream(loc, [lpb.StreamLocalizeRequest(open=lpb.SessionOpen(prior=PRIOR)),
                                          lpb.StreamLocalizeRequest(frame=f)])
    assert code == SC.OK, details
    assert len(out) == 1 and out[0].sequence == sequence
    assert out[0].status.code == 0 or len(out[0].status.message) > 10


@FUZZ
@given(st.floats() | st.sampled_from([math.nan, math.inf, -math.inf, 91.0, -1e308]),
       st.floats() | st.sampled_from([math.nan, math.inf, 181.0]), st.floats(), st.text(max_size=40),
       st.integers(0, 2**32 - 1), st.sampled_from([0, 1, 2, 3, 77]), st.sampled_from([0, 1, 2, 55]))
def test_open_fields_any_values(loc, lat, lon, acc, model, every_n, mode, enc):
    o = lpb.SessionOpen(prior=lpb.Prior(lat=lat, lon=lon, accuracy_m=acc), model=model, image_encoding=enc,
                        gmp_policy=lpb.GmpPolicy(mode=mode, every_n=every_n))
    out, code, details = run_stream(loc, [lpb.StreamLocalizeRequest(open=o),
                                          lpb.StreamLocalizeRequest(frame=frame_msg(GOOD[0], 5.0, 1))])
    assert code in (SC.OK, SC.INVALID_ARGUMENT, SC.NOT_FOUND), (code, details)
    if code != SC.OK:
        assert len(details) > 10 and not out
    else:
        assert len(out) == 1


# ----------------------------------------------------------------------------- oversized


def test_oversized_messages(loc, reg):
    # a message past the transport limit: grpc refuses it before the servicer sees it
    big = lpb.StreamLocalizeRequest(frame=frame_msg(b"\xff\xd8\xff" + b"\x00" * (MAX_MESSAGE + 10), 1.0, 1))
    out, code, details = run_stream(loc, [lpb.StreamLocalizeRequest(open=lpb.SessionOpen(prior=PRIOR)), big])
    assert code == SC.RESOURCE_EXHAUSTED and not out, (code, details)
    # a frame under the message limit but over the frame limit: a per-frame error, the stream goes on
    fat = frame_msg(b"\xff\xd8\xff" + b"\x00" * MAX_FRAME, 1.0, 1)
    out, code, details = run_stream(loc, [lpb.StreamLocalizeRequest(open=lpb.SessionOpen(prior=PRIOR)),
                                          lpb.StreamLocalizeRequest(frame=fat),
                                          lpb.StreamLocalizeRequest(frame=frame_msg(GOOD[0], 2.0, 2))])
    assert code == SC.OK and [r.status.code for r in out] == [SC.INVALID_ARGUMENT.value[0], 0]
    assert f"the limit is {MAX_FRAME}" in out[0].status.message
    # unary: too many frames in one request
    with pytest.raises(grpc.RpcError) as err:
        loc.Localize(lpb.LocalizeRequest(prior=PRIOR, frames=[frame_msg(GOOD[0], float(i), i) for i in range(9)]),
                     metadata=CLIENT, timeout=30)
    assert err.value.code() == SC.INVALID_ARGUMENT and "at most 8" in err.value.details()
    # an upload past max_upload_bytes, in chunks each under the message limit
    chunks = [rpb.UploadModelRequest(metadata=rpb.UploadModelMetadata())]
    chunks += [rpb.UploadModelRequest(chunk=b"\x00" * (512 << 10)) for _ in range(MAX_UPLOAD // (512 << 10) + 1)]
    with pytest.raises(grpc.RpcError) as err:
        reg.UploadModel(iter(chunks), metadata=ADMIN, timeout=30)
    assert err.value.code() == SC.INVALID_ARGUMENT and f"upload exceeds {MAX_UPLOAD} bytes" in err.value.details()
    # one chunk past the transport limit
    with pytest.raises(grpc.RpcError) as err:
        reg.UploadModel(iter([rpb.UploadModelRequest(chunk=b"\x00" * (MAX_MESSAGE + 1))]), metadata=ADMIN, timeout=30)
    assert err.value.code() == SC.RESOURCE_EXHAUSTED
    assert_still_serving(loc)


# ----------------------------------------------------------------------------- cross-tenant


@pytest.fixture(scope="module")
def owned_session(loc):
    reqs = [lpb.StreamLocalizeRequest(open=lpb.SessionOpen(prior=PRIOR)),
            lpb.StreamLocalizeRequest(frame=frame_msg(GOOD[0], 100.0, 1))]
    out, code, _ = run_stream(loc, reqs)
    assert code == SC.OK and out[0].status.code == 0
    return out[0].session_id


@FUZZ
@given(session_id=st.one_of(st.just("OWNED"), st.text(max_size=80), st.from_regex(r"\A[A-Za-z0-9_-]{8,64}\Z")))
def test_another_key_resuming_any_session_id_never_gets_in(loc, owned_session, session_id):
    """Another key's resume of the owner's session, or of any id at all: NOT_FOUND (or INVALID_ARGUMENT for an
    ill-formed id), never a stream, never ABORTED (which would say the session exists and is busy)."""
    from service_support import OTHER

    sid = owned_session if session_id == "OWNED" else session_id
    reqs = [lpb.StreamLocalizeRequest(open=lpb.SessionOpen(session_id=sid)),
            lpb.StreamLocalizeRequest(frame=frame_msg(GOOD[1], 101.0, 2))]
    try:
        out = [r.result for r in loc.StreamLocalize(iter(reqs), metadata=OTHER, timeout=30)]
        code = SC.OK
    except grpc.RpcError as exc:
        out, code = [], exc.code()
    if not sid:  # no id: a new session of the other key's own
        assert code == SC.OK and out[0].status.code == 0 and out[0].session_id != owned_session
    else:
        assert code in (SC.NOT_FOUND, SC.INVALID_ARGUMENT) and out == [], (sid, code)
    # the owner still resumes its session (nothing above took or ended it)
    own = [lpb.StreamLocalizeRequest(open=lpb.SessionOpen(session_id=owned_session))]
    got, code, details = run_stream(loc, own)
    assert code == SC.OK, details


def test_hostile_uploads_are_invalid_argument_with_their_reason(reg, loc, tmp_path):
    """Archives and manifests built to break the upload gate (tests/hostile_bundles.py): each ends
    INVALID_ARGUMENT with the reason in its details, never UNKNOWN, and the server streams on."""
    from hostile_bundles import hostile_uploads

    bundle = make_bundle(tmp_path / "hostile", "hostile", NORM, WEST, seed=3)
    for case in hostile_uploads(bundle, tmp_path):
        with pytest.raises(grpc.RpcError) as err:
            upload_grpc(reg, case.blob)
        assert err.value.code() == SC.INVALID_ARGUMENT and case.words in err.value.details(), \
            (case.name, err.value.code(), err.value.details()[:400])
    assert [m.ref for m in reg.ListModels(rpb.ListModelsRequest(), metadata=CLIENT, timeout=30).models] == ["west@1"]
    out, code, _ = run_stream(loc, [lpb.StreamLocalizeRequest(open=lpb.SessionOpen(prior=PRIOR))]
                              + [lpb.StreamLocalizeRequest(frame=frame_msg(d, 10.0 + i, i)) for i, d in enumerate(GOOD)])
    assert code == SC.OK and [r.status.code for r in out] == [0, 0, 0]


# ----------------------------------------------------------------------------- another tenant's hostile calls


class LiveStream:
    """The `client` key's stream, kept open across calls: send() one frame, get its result back."""

    def __init__(self, loc):
        import queue
        import threading

        self._out: queue.Queue = queue.Queue()
        self._results: queue.Queue = queue.Queue()

        def requests():
            yield lpb.StreamLocalizeRequest(open=lpb.SessionOpen(prior=PRIOR))
            while (item := self._out.get()) is not None:
                yield item

        def run():
            try:
                for resp in loc.StreamLocalize(requests(), metadata=CLIENT, timeout=600):
                    self._results.put(resp.result)
            except grpc.RpcError as exc:
                self._results.put(exc)

        self._thread = threading.Thread(target=run, daemon=True)
        self._thread.start()
        self.sequence = 0

    def send(self, data: bytes):
        self.sequence += 1
        self._out.put(lpb.StreamLocalizeRequest(frame=frame_msg(data, float(self.sequence), self.sequence)))
        return self._results.get(timeout=120)

    def close(self) -> None:
        self._out.put(None)
        self._thread.join(timeout=60)


ATTACKS = st.sampled_from(["nan_prior", "inf_prior", "bomb_frames", "over_budget", "no_key", "nan_resolve"])


@pytest.fixture(scope="module")
def live(loc):
    stream = LiveStream(loc)
    yield stream
    stream.close()


@settings(max_examples=12, deadline=None, database=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(st.lists(ATTACKS, min_size=1, max_size=4))
def test_another_keys_hostile_calls_leave_a_live_stream_alone(loc, reg, live, attacks):
    for attack in attacks:
        if attack in ("nan_prior", "inf_prior"):
            bad = math.nan if attack == "nan_prior" else math.inf
            opening = lpb.StreamLocalizeRequest(open=lpb.SessionOpen(prior=lpb.Prior(lat=bad, lon=11.01)))
            try:
                list(loc.StreamLocalize(iter([opening]), metadata=OTHER, timeout=30))
                raise AssertionError("a non-finite prior opened a stream")
            except grpc.RpcError as exc:
                assert exc.code() == SC.INVALID_ARGUMENT and "prior.lat" in exc.details()
        elif attack == "bomb_frames":  # tiny PNGs whose headers claim 30000x30000: refused per frame, never decoded
            out = loc.Localize(lpb.LocalizeRequest(prior=PRIOR, frames=[frame_msg(png_bomb(), float(i), i)
                                                                        for i in range(8)]), metadata=OTHER, timeout=30)
            assert [r.status.code for r in out.results] == [SC.INVALID_ARGUMENT.value[0]] * 8
        elif attack == "over_budget":  # more pixels than one request may hold (the limits here: 8 frames)
            with pytest.raises(grpc.RpcError) as err:
                loc.Localize(lpb.LocalizeRequest(prior=PRIOR, frames=[frame_msg(GOOD[0], float(i), i) for i in range(9)]),
                             metadata=OTHER, timeout=30)
            assert err.value.code() == SC.INVALID_ARGUMENT
        elif attack == "no_key":
            with pytest.raises(grpc.RpcError) as err:
                loc.Localize(lpb.LocalizeRequest(prior=PRIOR, frames=[frame_msg(GOOD[0], 1.0, 0)]), timeout=30)
            assert err.value.code() == SC.UNAUTHENTICATED
        else:
            with pytest.raises(grpc.RpcError) as err:
                reg.ResolveRegion(rpb.ResolveRegionRequest(lat=math.nan, lon=math.inf), metadata=OTHER, timeout=30)
            assert err.value.code() == SC.INVALID_ARGUMENT
    result = live.send(GOOD[live.sequence % len(GOOD)])
    assert not isinstance(result, Exception), result
    assert result.status.code == 0 and math.isfinite(result.fix.lat) and result.sequence == live.sequence
