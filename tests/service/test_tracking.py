"""A tracked bundle as served: the client's prior reaches the tracker on both transports, a bad one
is refused for its frame only, and every fix says whether the tracker is lost."""

from __future__ import annotations

import math

import cv2
import httpx
import numpy as np
import pytest

from service_support import CLIENT, CLIENT_KEY, Server, frame_msg, grpc_stubs, jpeg
from strm.runtime import Runtime, StreamLocalizer
from strm.runtime.tracker import Prior
from strm_protos import localizer_pb2 as lpb

pytestmark = pytest.mark.e2e  # a live server


def _decoded(rgb):
    return cv2.cvtColor(cv2.imdecode(np.frombuffer(jpeg(rgb), np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


@pytest.fixture(scope="module")
def served(tracked, tmp_path_factory):
    from model_registry import Registry

    world, _, bundle = tracked
    root = tmp_path_factory.mktemp("served-tracker")
    reg = Registry(root / "registry")
    reg.upload(bundle)
    reg.close()
    server = Server(root, root / "registry", name="tracker")
    server.start()
    yield world, bundle, server
    server.stop()


def _drive(world, n: int):
    from strm.data.drive import iter_frames, load_drive

    drive = load_drive(world / "drives" / "drive_002")
    idx = np.arange(0, 5 * n, 5)
    rgbs = [rgb for _, rgb in iter_frames(drive.video, idx)]
    times = [float(t) for t in drive.frame_times[idx]]
    lat = np.interp(times, drive.rtk.t, drive.rtk.lat)
    lon = np.interp(times, drive.rtk.t, drive.rtk.lon)
    return rgbs, times, lat, lon


def test_a_frames_prior_reaches_the_tracker_and_a_bad_one_is_refused_alone(served):
    world, bundle, server = served
    rgbs, times, lat, lon = _drive(world, 12)
    priors = [Prior(float(a) + 8e-5, float(b), 10.0) if i % 3 == 0 else None for i, (a, b) in enumerate(zip(lat, lon))]
    channel, loc, _ = grpc_stubs(server.grpc_target)

    def gen():
        yield lpb.StreamLocalizeRequest(open=lpb.SessionOpen())
        for i, (rgb, t) in enumerate(zip(rgbs, times)):
            msg = frame_msg(jpeg(rgb), t, i + 1)
            if priors[i] is not None:
                msg.prior.CopyFrom(lpb.Prior(lat=priors[i].lat, lon=priors[i].lon, accuracy_m=priors[i].accuracy_m))
            yield lpb.StreamLocalizeRequest(frame=msg)
            if i == 4:  # one frame whose prior is not a place: refused, and the stream goes on
                bad = frame_msg(jpeg(rgb), t + 0.5, 100)
                bad.prior.CopyFrom(lpb.Prior(lat=math.nan, lon=11.0, accuracy_m=5.0))
                yield lpb.StreamLocalizeRequest(frame=bad)

    try:
        out = [r.result for r in loc.StreamLocalize(gen(), metadata=CLIENT, timeout=120)]
    finally:
        channel.close()
    refused = [r for r in out if r.sequence == 100]
    assert len(refused) == 1 and refused[0].status.code == 3 and "prior.lat" in refused[0].status.message
    answered = [r for r in out if r.sequence != 100]
    assert all(r.status.code == 0 for r in answered), [r.status for r in answered]
    sl = StreamLocalizer(Runtime(bundle))
    want = [sl.push_frame(t, _decoded(rgb), prior=p) for rgb, t, p in zip(rgbs, times, priors)]
    got = np.array([[r.fix.lat, r.fix.lon, r.fix.horizontal_accuracy_m] for r in answered])
    assert np.allclose(got, [[f.lat, f.lon, f.h_acc_m] for f in want], atol=1e-6)
    assert [r.fix.lost for r in answered] == [f.lost for f in want]
    assert answered[0].fix.lost  # a cold start is lost until it has followed a few frames
    # The prior changed the fixes: without it, the same frames are tracked otherwise.
    alone = StreamLocalizer(Runtime(bundle))
    without = [alone.push_frame(t, _decoded(rgb)) for rgb, t in zip(rgbs, times)]
    assert any(abs(a.lat - b.lat) > 1e-9 for a, b in zip(want, without))


def test_rest_frames_take_a_prior_and_say_whether_the_tracker_is_lost(served):
    world, bundle, server = served
    rgbs, times, lat, lon = _drive(world, 6)
    headers = {"authorization": f"Bearer {CLIENT_KEY}"}
    with httpx.Client(base_url=server.rest, headers=headers, timeout=120) as http:
        sid = http.post("/v1/sessions", json={}).json()["session_id"]
        files = [("images", (f"{i}.jpg", jpeg(rgb), "image/jpeg")) for i, rgb in enumerate(rgbs)]
        data = {"timestamps": ",".join(f"{t:.6f}" for t in times), "lat": str(lat[0]), "lon": str(lon[0]),
                "accuracy_m": "10"}
        results = http.post(f"/v1/sessions/{sid}/frames", files=files, data=data).json()["results"]
        half = http.post(f"/v1/sessions/{sid}/frames", files=files[:1],
                         data={"timestamps": f"{times[-1] + 1:.6f}", "lat": str(lat[0])})
    assert half.status_code == 422 and "lat and lon" in half.text
    sl = StreamLocalizer(Runtime(bundle))
    prior = Prior(float(lat[0]), float(lon[0]), 10.0)
    want = [sl.push_frame(t, _decoded(rgb), prior=prior) for rgb, t in zip(rgbs, times)]
    assert [r["fix"]["lost"] for r in results] == [f.lost for f in want]
    assert np.allclose([[r["fix"]["lat"], r["fix"]["lon"]] for r in results], [[f.lat, f.lon] for f in want], atol=1e-6)
