"""End to end over gRPC: a real `strm serve` process on loopback, a tiny model uploaded over gRPC."""

from __future__ import annotations

import re

import cv2
import grpc
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc

from service_support import (
    ADMIN,
    CLIENT,
    WEST,
    drive_frames,
    frame_msg,
    grpc_stubs,
    jpeg,
    make_bundle,
    pack,
    png_bomb,
    upload_grpc,
)
from strm.runtime import Runtime, StreamLocalizer
from strm_protos import localizer_pb2 as lpb
from strm_protos import model_registry_pb2 as rpb

pytestmark = pytest.mark.e2e  # a live server

NORM = (47.99, 10.99, 48.03, 11.05)
PRIOR = lpb.Prior(lat=48.01, lon=11.01, accuracy_m=30.0)


@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    return make_bundle(tmp_path_factory.mktemp("grpc-bundle") / "west", "west", NORM, WEST, seed=3)


@pytest.fixture(scope="module")
def stubs(server):  # server: conftest.py's, a `strm serve` on the default settings
    channel, loc, reg = grpc_stubs(server.grpc_target)
    yield loc, reg
    channel.close()


@pytest.fixture(scope="module")
def uploaded(stubs, bundle):
    _, reg = stubs
    return upload_grpc(reg, pack(bundle), aliases=["production"])


def stream(loc, open_msg, frames, metadata=CLIENT):
    def gen():
        yield lpb.StreamLocalizeRequest(open=open_msg)
        for f in frames:
            yield lpb.StreamLocalizeRequest(frame=f)
    return [r.result for r in loc.StreamLocalize(gen(), metadata=metadata, timeout=60)]


def expected_fixes(bundle, rgbs, times):
    """The same frames through strm.runtime directly, one at a time (what `strm evaluate` does)."""
    sl = StreamLocalizer(Runtime(bundle))
    return [sl.push_frame(t, cv2.cvtColor(cv2.imdecode(np.frombuffer(jpeg(f), np.uint8), cv2.IMREAD_COLOR),
                                          cv2.COLOR_BGR2RGB)) for f, t in zip(rgbs, times)]


def test_upload_over_grpc_then_used(stubs, uploaded):
    loc, reg = stubs
    m = uploaded.model
    assert (m.name, m.version, m.ref) == ("west", 1, "west@1") and "production" in m.aliases
    assert (m.region.min_lon, m.region.max_lon) == (WEST[1], WEST[3]) and m.seq_len == 4
    assert [x.ref for x in reg.ListModels(rpb.ListModelsRequest(), metadata=CLIENT).models] == ["west@1"]
    assert reg.GetModel(rpb.GetModelRequest(ref="west@production"), metadata=CLIENT).model.ref == "west@1"
    assert [x.ref for x in reg.ResolveRegion(rpb.ResolveRegionRequest(lat=48.01, lon=11.01), metadata=CLIENT).models] == ["west@1"]
    assert list(reg.ResolveRegion(rpb.ResolveRegionRequest(lat=10.0, lon=10.0), metadata=CLIENT).models) == []
    out = stream(loc, lpb.SessionOpen(prior=PRIOR), [frame_msg(jpeg(drive_frames(1)[0]), 5.0, 1)])
    assert out[0].status.code == 0 and out[0].model == "west@1"


def test_simulated_drive_streams_fixes_and_gmp_images(stubs, uploaded, bundle):
    loc, _ = stubs
    rgbs = drive_frames(12, seed=5)
    times = [1000.0 + i for i in range(12)]
    opening = lpb.SessionOpen(prior=PRIOR, gmp_policy=lpb.GmpPolicy(mode=lpb.GMP_MODE_EVERY_N, every_n=3),
                              image_encoding=lpb.IMAGE_ENCODING_JPEG)
    out = stream(loc, opening, [frame_msg(jpeg(f), t, 100 + i) for i, (f, t) in enumerate(zip(rgbs, times))])
    assert [r.sequence for r in out] == list(range(100, 112))  # one response per frame, in order
    assert all(r.status.code == 0 for r in out)
    assert len({r.session_id for r in out}) == 1 and out[0].session_id
    assert [r.buffer_fill for r in out] == [1, 2, 3] + [4] * 9
    assert [r.warming for r in out] == [True] * 3 + [False] * 9
    assert all(r.model == "west@1" and r.server_latency.ToNanoseconds() > 0 for r in out)
    want = expected_fixes(bundle, rgbs, times)
    got = np.array([[r.fix.lat, r.fix.lon, r.fix.horizontal_accuracy_m] for r in out])
    assert np.allclose(got, [[f.lat, f.lon, f.h_acc_m] for f in want], rtol=0, atol=1e-6)
    assert np.allclose([[r.fix.normalized.lat, r.fix.normalized.lon] for r in out], [f.norm for f in want], atol=1e-5)
    with_gmp = [i for i, r in enumerate(out) if r.gmp.data]
    assert with_gmp == [0, 3, 6, 9]
    g = out[3].gmp
    img = cv2.imdecode(np.frombuffer(g.data, np.uint8), cv2.IMREAD_COLOR)
    assert g.format == lpb.GMP_FORMAT_PNG and img.shape == (32, 32, 3) and (g.width, g.height) == (32, 32)
    expected = StreamLocalizer(Runtime(bundle)).gmp(want[3])
    assert np.abs(cv2.cvtColor(img, cv2.COLOR_BGR2RGB).astype(int) - expected).max() <= 1


def test_bad_frames_get_invalid_argument_and_the_stream_goes_on(stubs, uploaded):
    loc, _ = stubs
    good = [jpeg(f) for f in drive_frames(3, seed=8)]
    corrupt = good[0][:200] + b"\x00\x13" * 300  # a JPEG header, then garbage
    frames = [
        frame_msg(good[0], 10.0, 1),
        frame_msg(corrupt, 11.0, 2),
        frame_msg(b"", 12.0, 3),
        frame_msg(png_bomb(30000, 30000), 13.0, 4),
        frame_msg(b"\x01\x02\x03", 14.0, 5, encoding=lpb.IMAGE_ENCODING_RAW_RGB, width=1, height=2),
        frame_msg(good[1], 11.0, 6),
        frame_msg(good[2], 12.0, 7),
    ]
    out = stream(loc, lpb.SessionOpen(prior=PRIOR), frames)
    codes = [r.status.code for r in out]
    assert codes == [0, 3, 3, 3, 3, 0, 0]  # 3 = INVALID_ARGUMENT
    assert "zero bytes" in out[2].status.message and "30000x30000" in out[3].status.message
    assert not out[1].HasField("fix") and out[1].session_id == out[0].session_id
    assert [r.buffer_fill for r in out if r.status.code == 0] == [1, 2, 3]  # bad frames never reached the buffer


def test_gmp_on_request_and_raw_rgb(stubs, uploaded):
    loc, _ = stubs
    rgbs = drive_frames(3, seed=9)
    opening = lpb.SessionOpen(prior=PRIOR, gmp_policy=lpb.GmpPolicy(mode=lpb.GMP_MODE_ON_REQUEST, format=lpb.GMP_FORMAT_JPEG))
    frames = [frame_msg(f.tobytes(), 20.0 + i, i, encoding=lpb.IMAGE_ENCODING_RAW_RGB, width=64, height=48,
                        want_gmp=(i == 1)) for i, f in enumerate(rgbs)]
    out = stream(loc, opening, frames)
    assert [r.status.code for r in out] == [0, 0, 0]
    assert [bool(r.gmp.data) for r in out] == [False, True, False]
    assert out[1].gmp.format == lpb.GMP_FORMAT_JPEG and out[1].gmp.data[:3] == b"\xff\xd8\xff"


def test_unary_localize_sorts_by_capture_time(stubs, uploaded, bundle):
    loc, _ = stubs
    rgbs = drive_frames(4, seed=11)
    times = [50.0, 51.0, 52.0, 53.0]
    order = [2, 0, 3, 1]
    req = lpb.LocalizeRequest(prior=PRIOR, frames=[frame_msg(jpeg(rgbs[i]), times[i], i) for i in order])
    res = loc.Localize(req, metadata=CLIENT, timeout=30).results
    assert [r.sequence for r in res] == [0, 1, 2, 3]
    want = expected_fixes(bundle, rgbs, times)
    assert np.allclose([[r.fix.lat, r.fix.lon] for r in res], [[f.lat, f.lon] for f in want], atol=1e-6)


def test_routing_errors_name_the_position(stubs, uploaded):
    loc, _ = stubs
    frames = [frame_msg(jpeg(drive_frames(1)[0]), 1.0, 1)]
    with pytest.raises(grpc.RpcError) as err:
        stream(loc, lpb.SessionOpen(prior=lpb.Prior(lat=-33.9, lon=151.2)), frames)
    assert err.value.code() == grpc.StatusCode.NOT_FOUND and "lat=-33.900000 lon=151.200000" in err.value.details()
    with pytest.raises(grpc.RpcError) as err:
        stream(loc, lpb.SessionOpen(model="nowhere@3"), frames)
    assert err.value.code() == grpc.StatusCode.NOT_FOUND
    with pytest.raises(grpc.RpcError) as err:
        stream(loc, lpb.SessionOpen(session_id="no-such-session-1"), frames)
    assert err.value.code() == grpc.StatusCode.NOT_FOUND
    with pytest.raises(grpc.RpcError) as err:
        stream(loc, lpb.SessionOpen(session_id="../../etc/passwd"), frames)
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    with pytest.raises(grpc.RpcError) as err:
        list(loc.StreamLocalize(iter([lpb.StreamLocalizeRequest(frame=frames[0])]), metadata=CLIENT, timeout=10))
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT  # the first message must open


def test_resume_same_replica_keeps_the_buffer(stubs, uploaded):
    loc, _ = stubs
    rgbs = drive_frames(5, seed=12)
    first = stream(loc, lpb.SessionOpen(prior=PRIOR), [frame_msg(jpeg(f), 70.0 + i, i) for i, f in enumerate(rgbs[:3])])
    sid = first[0].session_id
    again = stream(loc, lpb.SessionOpen(session_id=sid), [frame_msg(jpeg(rgbs[3]), 73.0, 3)])
    assert again[0].session_id == sid and again[0].buffer_fill == 4 and not again[0].warming


def test_auth_cases(stubs, uploaded, bundle):
    loc, reg = stubs
    frames = [frame_msg(jpeg(drive_frames(1)[0]), 1.0, 1)]
    for metadata in ((), (("authorization", "Bearer wrong"),), (("authorization", "Basic abc"),)):
        with pytest.raises(grpc.RpcError) as err:
            stream(loc, lpb.SessionOpen(prior=PRIOR), frames, metadata=metadata)
        assert err.value.code() == grpc.StatusCode.UNAUTHENTICATED
        with pytest.raises(grpc.RpcError) as err:
            reg.ListModels(rpb.ListModelsRequest(), metadata=metadata)
        assert err.value.code() == grpc.StatusCode.UNAUTHENTICATED
    # a client key may localise and read the catalog, not change it
    assert stream(loc, lpb.SessionOpen(prior=PRIOR), frames, metadata=(("x-api-key", CLIENT[0][1][7:]),))[0].status.code == 0
    for call in (lambda: upload_grpc(reg, pack(bundle), metadata=CLIENT),
                 lambda: reg.SetAlias(rpb.SetAliasRequest(name="west", alias="canary", version=1), metadata=CLIENT),
                 lambda: reg.DeleteModel(rpb.DeleteModelRequest(ref="west@1"), metadata=CLIENT)):
        with pytest.raises(grpc.RpcError) as err:
            call()
        assert err.value.code() == grpc.StatusCode.PERMISSION_DENIED
    assert reg.SetAlias(rpb.SetAliasRequest(name="west", alias="canary", version=1), metadata=ADMIN).model.ref == "west@1"
    with pytest.raises(grpc.RpcError) as err:
        upload_grpc(reg, b"not a tarball", metadata=ADMIN)
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT


def test_health_and_reflection(server, uploaded):
    channel = grpc.insecure_channel(server.grpc_target)
    try:
        h = health_pb2_grpc.HealthStub(channel)
        for name in ("", "strm.v1.Localizer", "strm.v1.ModelRegistry"):
            assert h.Check(health_pb2.HealthCheckRequest(service=name), timeout=5).status == health_pb2.HealthCheckResponse.SERVING
        r = reflection_pb2_grpc.ServerReflectionStub(channel)
        resp = next(r.ServerReflectionInfo(iter([reflection_pb2.ServerReflectionRequest(list_services="")]), timeout=5))
        names = {s.name for s in resp.list_services_response.service}
        assert {"strm.v1.Localizer", "strm.v1.ModelRegistry", "grpc.health.v1.Health",
                "grpc.reflection.v1.ServerReflection", "grpc.reflection.v1alpha.ServerReflection"} <= names
        # v1, as newer grpcurl, Postman and grpcui ask first; the descriptors carry the comments and json names
        from google.protobuf import descriptor_pb2

        v1 = channel.stream_stream("/grpc.reflection.v1.ServerReflection/ServerReflectionInfo",
                                   request_serializer=reflection_pb2.ServerReflectionRequest.SerializeToString,
                                   response_deserializer=reflection_pb2.ServerReflectionResponse.FromString)
        resp = next(v1(iter([reflection_pb2.ServerReflectionRequest(file_containing_symbol="strm.v1.Localizer")]),
                       timeout=5))
        files = {f.name: f for f in map(descriptor_pb2.FileDescriptorProto.FromString,
                                        resp.file_descriptor_response.file_descriptor_proto)}
        assert {"strm/v1/localizer.proto", "google/protobuf/timestamp.proto"} <= set(files)
        localizer = files["strm/v1/localizer.proto"]
        comments = " ".join(loc.leading_comments for loc in localizer.source_code_info.location)
        assert "Localizer turns first-person camera frames into positions" in comments
        frame = next(m for m in localizer.message_type if m.name == "Frame")
        assert next(f for f in frame.field if f.name == "capture_time").json_name == "captureTime"
        missing = next(v1(iter([reflection_pb2.ServerReflectionRequest(file_containing_symbol="no.Such")]), timeout=5))
        assert missing.error_response.error_code == grpc.StatusCode.NOT_FOUND.value[0]
    finally:
        channel.close()


def test_capture_times_are_echoed_exactly(stubs, uploaded):
    from google.protobuf import timestamp_pb2

    loc, _ = stubs
    data = [jpeg(f) for f in drive_frames(3, seed=41)]
    stamps = [timestamp_pb2.Timestamp(seconds=1765880000 + i, nanos=n)
              for i, n in enumerate((497_838_000, 1, 999_999_999))]  # a float round trip would change each
    frames = [lpb.Frame(data=d, capture_time=ts, sequence=i + 1) for i, (d, ts) in enumerate(zip(data, stamps))]
    streamed = stream(loc, lpb.SessionOpen(prior=lpb.Prior(lat=48.01, lon=11.01)), frames)
    unary = loc.Localize(lpb.LocalizeRequest(frames=frames, model="west"), metadata=CLIENT, timeout=60).results
    for results in (streamed, unary):
        assert [r.status.code for r in results] == [0, 0, 0]
        assert [(r.capture_time.seconds, r.capture_time.nanos) for r in results] == \
            [(ts.seconds, ts.nanos) for ts in stamps]


def test_recorded_and_server_clock_frames_are_not_mixed(stubs, uploaded):
    loc, _ = stubs
    data = [jpeg(f) for f in drive_frames(3, seed=42)]
    frames = [frame_msg(data[0], 2000.0, 1), lpb.Frame(data=data[1], sequence=2), frame_msg(data[2], 2001.0, 3)]
    results = stream(loc, lpb.SessionOpen(prior=lpb.Prior(lat=48.01, lon=11.01)), frames)
    assert [r.status.code for r in results] == [0, 3, 0]  # the stream goes on after the refused frame
    assert "capture_time is unset" in results[1].status.message and "every frame" in results[1].status.message
    with pytest.raises(grpc.RpcError) as err:
        loc.Localize(lpb.LocalizeRequest(frames=frames, model="west"), metadata=CLIENT, timeout=60)
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "capture_time" in err.value.details()
    untimed = [lpb.Frame(data=d, sequence=i + 1) for i, d in enumerate(data)]  # all on the server's clock: fine
    assert [r.status.code for r in stream(loc, lpb.SessionOpen(prior=lpb.Prior(lat=48.01, lon=11.01)), untimed)] == [0] * 3


def test_a_localize_of_a_million_empty_frames_is_refused_at_once_and_others_are_served(stubs, uploaded, server):
    """A 2 MB message of a million empty frames: refused as too many from its wire format, after reading
    one frame past the limit, never parsed; meanwhile the REST health check answers."""
    import threading
    import time

    import httpx

    loc, _ = stubs
    request = lpb.LocalizeRequest(frames=[lpb.Frame() for _ in range(1_000_000)], model="west")
    latencies = []

    def probe():
        for _ in range(20):
            start = time.perf_counter()
            httpx.get(f"{server.rest}/healthz", timeout=10)
            latencies.append(time.perf_counter() - start)

    prober = threading.Thread(target=probe)
    prober.start()
    with pytest.raises(grpc.RpcError) as err:
        loc.Localize(request, metadata=CLIENT, timeout=60)
    prober.join()
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "at most" in err.value.details()
    assert re.search(r"more than (\d+) frames; at most \1 per request", err.value.details()), err.value.details()
    assert len(latencies) == 20


def test_a_delete_names_a_version_or_an_alias(stubs, uploaded):
    _, reg = stubs
    with pytest.raises(grpc.RpcError) as err:
        reg.DeleteModel(rpb.DeleteModelRequest(ref="west"), metadata=ADMIN)
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "names no version" in err.value.details()
    assert [m.ref for m in reg.ListModels(rpb.ListModelsRequest(), metadata=CLIENT).models] == ["west@1"]


def test_out_of_range_numbers_and_unknown_enums_are_refused(stubs, uploaded):
    """nanos outside [0, 1e9), a uint64 sequence sent as -1, an encoding this server does not know: each
    refused for its frame, and the stream goes on; an unknown enum in `open` refuses the stream."""
    loc, _ = stubs
    data = jpeg(drive_frames(1, seed=5)[0])
    bad_nanos = frame_msg(data, 3000.0, 1)
    bad_nanos.capture_time.nanos = 1_500_000_000
    minus_one = frame_msg(data, 3001.0, (1 << 64) - 1)
    unknown = frame_msg(data, 3002.0, 3)
    unknown.encoding = 7
    good = frame_msg(data, 3003.0, 4)
    results = stream(loc, lpb.SessionOpen(model="west"), [bad_nanos, minus_one, unknown, good])
    assert [r.status.code for r in results] == [3, 3, 3, 0], [r.status for r in results]
    assert "nanos" in results[0].status.message and "sequence" in results[1].status.message
    assert "encoding 7" in results[2].status.message
    assert results[0].capture_time.seconds == 3000  # a refused frame's capture time is echoed too
    with pytest.raises(grpc.RpcError) as err:
        stream(loc, lpb.SessionOpen(model="west", gmp_policy=lpb.GmpPolicy(mode=9)), [good])
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "gmp_policy.mode" in err.value.details()


def test_a_sequence_resent_while_its_first_copy_is_in_flight_is_answered_once(stubs, uploaded):
    """Processed twice, a frame would move the session twice and get two different fixes: the copy sent
    while the first is in flight is refused (ABORTED), and the first copy's answer is the one."""
    loc, _ = stubs
    data = [jpeg(f) for f in drive_frames(3, seed=9)]
    frames = [frame_msg(data[0], 4000.0, 1), frame_msg(data[1], 4001.0, 2), frame_msg(data[1], 4001.0, 2),
              frame_msg(data[2], 4002.0, 3)]
    results = stream(loc, lpb.SessionOpen(model="west"), frames)
    assert [r.sequence for r in results] == [1, 2, 2, 3]
    codes = [r.status.code for r in results]
    # The copy is refused when the first is still in flight; had the first been answered already, the copy
    # gets its stored answer. Either way one fix, never two different ones.
    fixes = {(r.fix.lat, r.fix.lon) for r in results if r.sequence == 2 and r.status.code == 0}
    assert len(fixes) == 1 and codes[0] == codes[3] == 0
    assert codes[2] in (0, 10), codes
    if codes[2] == 10:
        assert "in flight" in results[2].status.message


def test_one_mistake_gets_one_code_on_both_transports(stubs, uploaded, server):
    """INVALID_ARGUMENT over gRPC where REST answers 422, for each of these."""
    import httpx

    loc, reg = stubs
    rest = httpx.Client(base_url=server.rest, timeout=60)
    admin, client = dict([ADMIN[0]]), dict([CLIENT[0]])
    frame = jpeg(drive_frames(1, seed=7)[0])
    cases = [
        (lambda: reg.SetAlias(rpb.SetAliasRequest(name="west", alias="zero", version=0), metadata=ADMIN),
         lambda: rest.put("/v1/models/west/aliases/zero", headers=admin, json={"version": 0}), "version"),
        (lambda: loc.Localize(lpb.LocalizeRequest(model="west"), metadata=CLIENT, timeout=30),
         lambda: rest.post("/v1/localize", headers=client, data={"timestamps": "1", "model": "west"}), "frames"),
        (lambda: loc.Localize(lpb.LocalizeRequest(frames=[frame_msg(frame, 1.0, 1)], prior=lpb.Prior(lat=48.01)),
                              metadata=CLIENT, timeout=30),
         lambda: rest.post("/v1/localize", headers=client, files=[("images", ("f.jpg", frame, "image/jpeg"))],
                           data={"timestamps": "1", "lat": "48.01"}), "lat"),
        (lambda: reg.GetModel(rpb.GetModelRequest(ref=""), metadata=CLIENT), None, "ref"),
    ]
    try:
        for call, rest_call, word in cases:
            with pytest.raises(grpc.RpcError) as err:
                call()
            assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT, (word, err.value.details())
            assert word in err.value.details(), (word, err.value.details())
            if rest_call is not None:
                assert rest_call().status_code == 422, word
    finally:
        rest.close()


def test_frames_too_sparse_for_the_window_are_told_why_they_stay_warming(stubs, uploaded):
    loc, _ = stubs
    rgbs = drive_frames(3, seed=12)
    req = lpb.LocalizeRequest(prior=PRIOR, frames=[frame_msg(jpeg(rgb), 100.0 + 10 * i, i) for i, rgb in enumerate(rgbs)])
    res = loc.Localize(req, metadata=CLIENT, timeout=30).results
    assert [r.buffer_fill for r in res] == [1, 1, 1] and all(r.warming for r in res)
    assert res[0].warming_reason == "" and all("at most 1.5 s apart" in r.warming_reason for r in res[1:])
    dense = lpb.LocalizeRequest(prior=PRIOR, frames=[frame_msg(jpeg(rgb), 200.0 + i, i) for i, rgb in enumerate(rgbs)])
    assert [r.warming_reason for r in loc.Localize(dense, metadata=CLIENT, timeout=30).results] == [""] * 3


def test_a_stream_the_client_cancels_with_frames_in_flight_lets_go_of_its_session(stubs, uploaded, server):
    """Cancelled mid-stream, the call waits for its frames and lets go of its session (its attachment
    and lease): the replica's attached sessions go back to none, and the session resumes."""
    import threading

    import httpx

    loc, _ = stubs
    data = [jpeg(f) for f in drive_frames(7, seed=21)]
    hold = threading.Event()

    def gen():
        yield lpb.StreamLocalizeRequest(open=lpb.SessionOpen(model="west"))
        for i, d in enumerate(data[:6]):
            yield lpb.StreamLocalizeRequest(frame=frame_msg(d, 5000.0 + i, i + 1))
        hold.wait(60)  # the client's side stays open: only the cancel ends the call

    def attached() -> float:
        text = httpx.get(f"{server.rest}/metrics", timeout=30).text
        return float(re.search(r"^strm_active_sessions (\S+)$", text, re.M)[1])

    call = loc.StreamLocalize(gen(), metadata=CLIENT, timeout=60)
    try:
        first = next(call).result
        assert first.status.code == 0 and attached() == 1
        call.cancel()
        for _ in range(600):
            if attached() == 0:
                break
            threading.Event().wait(0.05)
        assert attached() == 0
    finally:
        hold.set()
    again = stream(loc, lpb.SessionOpen(session_id=first.session_id, model="west"), [frame_msg(data[6], 5010.0, 100)])
    assert again[0].status.code == 0 and again[0].session_id == first.session_id
