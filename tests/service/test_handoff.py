"""A session handed off between two adjacent regional models, over gRPC on a real server.

Untrained tiny models answer near-constant normalised coordinates, so each bundle's
normalisation box is chosen (in its manifest) to put its answers where the test needs them:
the west model's fixes land in the east region, the east model's stay there.
"""

from __future__ import annotations

import json
import shutil

import cv2
import httpx
import numpy as np
import pytest

from service_support import CLIENT, EAST, WEST, drive_frames, frame_msg, grpc_stubs, jpeg, make_bundle
from strm.runtime import Runtime, StreamLocalizer
from strm_protos import localizer_pb2 as lpb

pytestmark = pytest.mark.e2e  # live servers

TARGET = ((EAST[0] + EAST[2]) / 2, (EAST[1] + EAST[3]) / 2)  # centre of the east region
SPAN = 0.002  # degrees: the norm box is small, so the answers stay near TARGET


def _decoded(rgb):
    return cv2.cvtColor(cv2.imdecode(np.frombuffer(jpeg(rgb), np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


def aimed_bundle(base, dest, name, region, rgbs):
    """A copy of `base` whose norm box maps its answers on this drive around TARGET."""
    sl = StreamLocalizer(Runtime(base))
    norm = np.array([sl.push_frame(float(i), _decoded(f)).norm for i, f in enumerate(rgbs)])
    c = norm.mean(axis=0)
    shutil.copytree(base, dest)
    m = json.loads((dest / "manifest.json").read_text())
    lo = (TARGET[0] - c[0] * SPAN, TARGET[1] - c[1] * SPAN)
    m.update(name=name, region_bbox=dict(zip(("min_lat", "min_lon", "max_lat", "max_lon"), region)),
             norm_bbox={"min_lat": lo[0], "min_lon": lo[1], "max_lat": lo[0] + SPAN, "max_lon": lo[1] + SPAN})
    (dest / "manifest.json").write_text(json.dumps(m))
    return dest


@pytest.fixture(scope="module")
def setup(tmp_path_factory, start_module_server):
    from model_registry import Registry

    work = tmp_path_factory.mktemp("handoff")
    rgbs = drive_frames(8, seed=21)
    west = aimed_bundle(make_bundle(work / "b1", "base", (48, 11, 48.1, 11.1), WEST, seed=31), work / "west", "west", WEST, rgbs)
    east = aimed_bundle(make_bundle(work / "b2", "base", (48, 11, 48.1, 11.1), EAST, seed=32), work / "east", "east", EAST, rgbs)
    reg = Registry(work / "registry")
    reg.upload(west)
    reg.upload(east)
    reg.close()
    srv = start_module_server(work, env={"STRM_HANDOFF_CONFIRM_FIXES": "3", "STRM_HANDOFF_MARGIN_M": "25"})
    return srv, rgbs, east


def test_handoff_between_adjacent_regions(setup):
    srv, rgbs, east = setup
    channel, loc, _ = grpc_stubs(srv.grpc_target)
    prior = lpb.Prior(lat=48.01, lon=11.01)  # in the west region

    def gen():
        yield lpb.StreamLocalizeRequest(open=lpb.SessionOpen(prior=prior))
        for i, f in enumerate(rgbs):
            yield lpb.StreamLocalizeRequest(frame=frame_msg(jpeg(f), 100.0 + i, i))

    out = [r.result for r in loc.StreamLocalize(gen(), metadata=CLIENT, timeout=60)]
    channel.close()
    assert all(r.status.code == 0 for r in out)
    models = [r.model for r in out]
    # west's fixes are ~700 m east of its border: three outside fixes (hysteresis), then the handoff
    assert models == ["west@1"] * 3 + ["east@1"] * 5
    assert [r.HasField("handoff") for r in out] == [False, False, True] + [False] * 5
    h = out[2].handoff
    assert (h.from_model, h.to_model, h.reencoded_frames) == ("west@1", "east@1", 3)
    # the east model starts from the three re-encoded frames, not from an empty buffer
    assert [r.buffer_fill for r in out] == [1, 2, 3, 4, 4, 4, 4, 4] and not out[3].warming
    for r in out:
        assert EAST[0] < r.fix.lat < EAST[2] and EAST[1] < r.fix.lon < EAST[3]
    # no flapping back: every east fix is inside east
    # and the east fixes come from the east graphs over the (downscaled, re-encoded) recent frames
    sl = StreamLocalizer(Runtime(east))
    for i in range(3):
        sl.push_frame(100.0 + i, _decoded(_decoded(rgbs[i])))  # the kept frames went through JPEG once more
    want = sl.push_frame(103.0, _decoded(rgbs[3]))
    assert abs(out[3].fix.lat - want.lat) < 2e-5 and abs(out[3].fix.lon - want.lon) < 2e-5
    metrics = httpx.get(f"{srv.rest}/metrics").text
    assert 'strm_handoffs_total{from_model="west@1",to_model="east@1"} 1.0' in metrics
