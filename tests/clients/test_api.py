"""strm_client against a real `strm serve`: upload, registry calls, unary localize, REST (sync and
asyncio), and the `strm stream` / `strm localize` commands built on it."""

from __future__ import annotations

import asyncio
import json
import subprocess
import sys

import cv2
import grpc
import numpy as np
import pytest

from service_support import ADMIN_KEY, CLIENT_KEY, REPO, WEST, Server, drive_frames, jpeg, make_bundle, offline_fixes
from strm_client import Client, FrameResult, Model, RestClient, RestError, code_of
from strm_client.aio import AsyncClient
from strm_client.rest import AsyncRestClient

pytestmark = pytest.mark.e2e  # live servers

NORM = (47.99, 10.99, 48.03, 11.05)


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    work = tmp_path_factory.mktemp("client-api")
    bundle = make_bundle(work / "west", "west", NORM, WEST, seed=91)
    srv = Server(work, work / "registry").start()
    yield srv, bundle, work
    srv.stop()




@pytest.fixture(scope="module")
def uploaded(served):
    srv, bundle, _ = served
    with Client(srv.grpc_target, api_key=ADMIN_KEY) as admin:
        model = admin.upload_model(bundle, aliases=["production"])
    return model


def test_upload_and_registry_calls_are_typed(served, uploaded):
    srv, bundle, _ = served
    assert isinstance(uploaded, Model) and uploaded.ref == "west@1" and "production" in uploaded.aliases
    assert uploaded.region.min_lat == pytest.approx(WEST[0]) and uploaded.seq_len == 4
    with Client(srv.grpc_target, api_key=CLIENT_KEY) as client:
        assert [m.ref for m in client.list_models()] == ["west@1"]
        assert client.get_model("west@production").ref == "west@1"
        assert [m.ref for m in client.resolve(48.01, 11.01)] == ["west@1"]
        assert client.resolve(10.0, 10.0) == []
    with Client(srv.grpc_target, api_key=CLIENT_KEY) as client, pytest.raises(Exception) as err:
        client.upload_model(bundle)  # the localize scope cannot upload
    assert "PERMISSION_DENIED" in str(err.value)


def test_unary_and_rest_localize_match_offline_stream_mode(served, uploaded):
    srv, bundle, _ = served
    frames = [(100.0 + i, jpeg(rgb)) for i, rgb in enumerate(drive_frames(6, seed=92))]
    want = offline_fixes(bundle, frames)
    with Client(srv.grpc_target, api_key=CLIENT_KEY) as client:
        unary = client.localize(frames, prior=(48.01, 11.01))
    assert all(isinstance(r, FrameResult) and r.ok for r in unary)
    assert np.allclose([[r.fix.lat, r.fix.lon] for r in unary], want, atol=1e-6)
    with RestClient(srv.rest, api_key=CLIENT_KEY) as rest:
        results = rest.localize([d for _, d in frames], [t for t, _ in frames], prior=(48.01, 11.01))
        assert np.allclose([[r.fix.lat, r.fix.lon] for r in results], want, atol=1e-6)
        assert results[-1].buffer_fill == 4 and results[0].model == "west@1"
        sess = rest.create_session(prior=(48.01, 11.01))
        pushed = rest.push_frames(sess["session_id"], [d for _, d in frames[:3]], [t for t, _ in frames[:3]])
        pushed += rest.push_frames(sess["session_id"], [d for _, d in frames[3:]], [t for t, _ in frames[3:]])
        assert np.allclose([[r.fix.lat, r.fix.lon] for r in pushed], want, atol=1e-6)
        assert any(t["session_id"] == sess["session_id"] for t in rest.tracks()["sessions"])
        with pytest.raises(RestError) as err:
            rest.localize([frames[0][1]], [0.0], prior=(10.0, 10.0))
        assert err.value.status == 404 and err.value.body["error"] == "NoModelForPosition"

    async def go():
        async with AsyncRestClient(srv.rest, api_key=CLIENT_KEY) as arest:
            return await arest.localize([d for _, d in frames], [t for t, _ in frames])

    assert np.allclose([[r.fix.lat, r.fix.lon] for r in asyncio.run(go())], want, atol=1e-6)


def test_async_stream_matches_offline(served, uploaded):
    srv, bundle, _ = served
    frames = [(200.0 + i, jpeg(rgb)) for i, rgb in enumerate(drive_frames(10, seed=93))]

    async def gen():
        for f in frames:
            yield f

    async def go():
        async with AsyncClient(srv.grpc_target, api_key=CLIENT_KEY) as client:
            return [r async for r in client.stream(gen(), prior=(48.01, 11.01), gmp="every_n", gmp_every_n=5)]

    results = asyncio.run(go())
    assert [r.sequence for r in results] == list(range(1, 11))
    assert np.allclose([[r.fix.lat, r.fix.lon] for r in results], offline_fixes(bundle, frames), atol=1e-6)
    assert [r.gmp is not None for r in results] == [i % 5 == 0 for i in range(10)]
    assert results[0].gmp.to_rgb().shape == (results[0].gmp.height, results[0].gmp.width, 3)


def _video(path, n=16, fps=2.0):
    rgbs = drive_frames(n, seed=94)
    h, w = rgbs[0].shape[:2]
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    for rgb in rgbs:
        out.write(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    out.release()
    return path


def test_strm_stream_writes_gpx_and_geojson(served, uploaded, tmp_path):
    import gpxpy

    srv, _, _ = served
    video = _video(tmp_path / "drive.mp4")
    out = subprocess.run([sys.executable, "-m", "strm_cli", "stream", str(video), "--server", srv.grpc_target,
                          "--prior", "48.01,11.01", "--every-s", "1", "--api-key", CLIENT_KEY, "--start-time", "1700000000",
                          "--gpx", str(tmp_path / "t.gpx"), "--geojson", str(tmp_path / "t.json")],
                         capture_output=True, text=True, timeout=120, cwd=REPO)
    assert out.returncode == 0, out.stderr[-3000:]
    assert "8 frames, 8 fixes" in out.stderr and "0 reconnects" in out.stderr
    track = gpxpy.parse((tmp_path / "t.gpx").read_text())
    points = track.tracks[0].segments[0].points
    assert len(points) == 8 and points[0].time.timestamp() == pytest.approx(1700000000.0)
    assert all(47.9 < p.latitude < 48.1 and 10.9 < p.longitude < 11.1 for p in points)
    gj = json.loads((tmp_path / "t.json").read_text())
    assert gj["features"][0]["geometry"]["type"] == "LineString"
    assert len(gj["features"][0]["geometry"]["coordinates"]) == 8 and len(gj["features"]) == 9


def test_strm_localize_over_rest(served, uploaded, tmp_path):
    srv, _, _ = served
    paths = []
    for i, rgb in enumerate(drive_frames(5, seed=95)):
        p = tmp_path / f"f{i}.jpg"
        p.write_bytes(jpeg(rgb))
        paths.append(str(p))
    out = subprocess.run([sys.executable, "-m", "strm_cli", "localize", *paths, "--server", srv.rest,
                          "--api-key", CLIENT_KEY, "--json"], capture_output=True, text=True, timeout=120, cwd=REPO)
    assert out.returncode == 0, out.stdout + out.stderr
    rows = [json.loads(line) for line in out.stdout.splitlines()]
    assert [r["sequence"] for r in rows] == [1, 2, 3, 4, 5] and all(r["fix"] for r in rows)
    assert [r["capture_time"] for r in rows] == [0.0, 1.0, 2.0, 3.0, 4.0]
    bad = subprocess.run([sys.executable, "-m", "strm_cli", "localize", *paths, "--server", srv.rest,
                          "--api-key", "wrong-key"], capture_output=True, text=True, timeout=120, cwd=REPO)
    assert bad.returncode == 1 and "401" in bad.stderr and "--api-key" in bad.stderr and "Traceback" not in bad.stderr


def test_async_client_moves_aliases_deletes_models_and_waits_ready(served, uploaded):
    """AsyncClient's set_alias, delete_model and wait_ready (the sync Client's, from the one core)."""
    srv, _, work = served
    v2 = make_bundle(work / "west-v2", "west", NORM, WEST, seed=96, version=2)

    async def go():
        async with AsyncClient(srv.grpc_target, api_key=ADMIN_KEY) as admin:
            assert await admin.wait_ready(timeout_s=30) is None
            model = await admin.upload_model(v2)
            try:
                moved = await admin.set_alias("west", "production", model.version)
                assert isinstance(moved, Model) and moved.ref == model.ref and "production" in moved.aliases
                assert (await admin.get_model("west@production")).ref == model.ref
                back = await admin.set_alias("west", "production", uploaded.version)
                assert back.ref == uploaded.ref
            finally:
                assert await admin.delete_model(model.ref) is None
            with pytest.raises(grpc.RpcError) as gone:
                await admin.get_model(model.ref)
            return model, [m.ref for m in await admin.list_models()], gone.value

    model, refs, gone = asyncio.run(go())
    assert model.ref == "west@2" and refs == ["west@1"]
    assert gone.code() == grpc.StatusCode.NOT_FOUND and code_of(gone) == 5
    with Client(srv.grpc_target, api_key=CLIENT_KEY) as client:
        assert client.get_model("west@production").ref == "west@1"
        with pytest.raises(grpc.RpcError) as denied:  # the localize scope cannot move aliases
            client.set_alias("west", "production", 1)
    assert denied.value.code() == grpc.StatusCode.PERMISSION_DENIED


def test_wait_ready_gives_up_alike_in_both_clients():
    """Nothing listens on port 9: both clients raise the same grpc error once timeout_s is spent."""
    with Client("127.0.0.1:9") as client, pytest.raises(grpc.RpcError) as sync_err:
        client.wait_ready(timeout_s=0.5)

    async def go():
        async with AsyncClient("127.0.0.1:9") as client:
            await client.wait_ready(timeout_s=0.5)

    with pytest.raises(grpc.RpcError) as async_err:
        asyncio.run(go())
    assert sync_err.value.code() == async_err.value.code() == grpc.StatusCode.DEADLINE_EXCEEDED
