"""Faults in the model store, through the service (the registry's own tests cover every upload stage
of a kill -9 and the cache's corrupt-artifact check: tests/model_registry/test_crash.py, test_cache.py).

* disk full during an upload: the registry root is a small tmpfs; the upload that does not fit is
  answered with a clean error (507 / RESOURCE_EXHAUSTED naming the disk), the store and catalog are as
  before, staging is cleaned up and the served model goes on serving;
* a corrupt artifact: a stored version's graph is changed on disk; a cold replica detects it at load
  and refuses it (per-frame INTERNAL naming the artifact, alias switch refused), while the previous
  version keeps serving;
* kill -9 of the server during a streamed upload: after a restart the store holds exactly what it did,
  and the same upload then succeeds;
* an upload of a few MB that inflates to a 1.5 GiB encoder.onnx: refused from its tar header on both
  adapters, the server's peak RSS growing by under 100 MB.
"""

from __future__ import annotations

import os
import shutil
import subprocess

import grpc
import httpx
import pytest

from service_support import (
    ADMIN,
    ADMIN_KEY,
    CLIENT,
    WEST,
    Server,
    drive_frames,
    frame_msg,
    grpc_stubs,
    jpeg,
    make_bundle,
    pack,
    upload_grpc,
)
from strm_protos import localizer_pb2 as lpb
from strm_protos import model_registry_pb2 as rpb

pytestmark = pytest.mark.e2e  # processes killed with -9, a live server

NORM = (47.99, 10.99, 48.03, 11.05)
A = {"Authorization": f"Bearer {ADMIN_KEY}"}
PRIOR = lpb.Prior(lat=48.01, lon=11.01)
FRAMES = [jpeg(f) for f in drive_frames(3, seed=91)]


def _can_mount() -> bool:
    return os.geteuid() == 0 and shutil.which("mount") is not None


def store_snapshot(root) -> dict:
    """Every file under objects/ and bundles/ with its size: what 'the store is intact' compares."""
    out = {}
    for sub in ("objects", "bundles"):
        for dirpath, _, files in os.walk(root / sub):
            for f in files:
                p = os.path.join(dirpath, f)
                out[os.path.relpath(p, root)] = os.path.getsize(p)
    return out


def stream(loc, opening, frames, t0=10.0):
    reqs = [lpb.StreamLocalizeRequest(open=opening)]
    reqs += [lpb.StreamLocalizeRequest(frame=frame_msg(d, t0 + i, i)) for i, d in enumerate(frames)]
    return [r.result for r in loc.StreamLocalize(iter(reqs), metadata=CLIENT, timeout=60)]


def upload_rest(srv, blob, aliases=""):
    return httpx.post(f"{srv.rest}/v1/models", headers=A, files={"bundle": ("b.tar.gz", blob, "application/gzip")},
                      data={"aliases": aliases} if aliases else {}, timeout=120)


@pytest.fixture()
def tmpfs(tmp_path):
    if not _can_mount():
        pytest.skip("needs root to mount a tmpfs")
    mnt = tmp_path / "small-disk"
    mnt.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=2m", "tmpfs", str(mnt)], capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs: {r.stderr.strip()}")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=False)


def test_disk_full_during_upload_is_a_clean_error_and_the_store_is_intact(tmp_path, tmpfs):
    root = tmpfs / "registry"
    small = make_bundle(tmp_path / "v1", "west", NORM, WEST, seed=92)
    big = make_bundle(tmp_path / "v2", "west", NORM, WEST, seed=93, version=2, latent_dim=2048)
    blob = pack(big)
    srv = Server(tmp_path, root, name="tmpfs").start()
    try:
        r = upload_rest(srv, pack(small), "production")
        assert r.status_code == 201, r.text
        before = store_snapshot(root)
        st = os.statvfs(root)
        free = st.f_bavail * st.f_frsize
        # the archive fits, the archive and the unpacked bundle beside it do not
        assert len(blob) < free < len(blob) + sum(f.stat().st_size for f in big.iterdir()), (len(blob), free)
        r = upload_rest(srv, blob)
        assert r.status_code == 507, r.text
        body = r.json()
        assert body["error"] == "StorageFull" and "no space left" in body["message"].lower(), body
        # the same over gRPC
        channel, loc, reg = grpc_stubs(srv.grpc_target)
        with channel:
            def gen():
                yield rpb.UploadModelRequest(metadata=rpb.UploadModelMetadata())
                for i in range(0, len(blob), 64 << 10):
                    yield rpb.UploadModelRequest(chunk=blob[i: i + 64 << 10])
            with pytest.raises(grpc.RpcError) as err:
                reg.UploadModel(gen(), metadata=ADMIN, timeout=120)
            assert err.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED and "space" in err.value.details()
            # intact: the same objects and bundles, no staging left, the catalog unchanged, still serving
            assert store_snapshot(root) == before
            assert not any((root / "tmp").iterdir())
            assert [m["ref"] for m in httpx.get(f"{srv.rest}/v1/models", headers=A, timeout=30).json()["models"]] == ["west@1"]
            out = stream(loc, lpb.SessionOpen(prior=PRIOR), FRAMES)
            assert [r.status.code for r in out] == [0, 0, 0] and {r.model for r in out} == {"west@1"}
    finally:
        srv.stop()


def corrupt_graph(root, ref_manifest_sha: str, fname: str = "head.onnx") -> None:
    """Change bytes of a stored graph in place (the bundle file and its object are one inode)."""
    path = root / "bundles" / ref_manifest_sha / fname
    data = bytearray(path.read_bytes())
    mid = len(data) // 2
    data[mid: mid + 16] = bytes(b ^ 0xFF for b in data[mid: mid + 16])
    path.write_bytes(bytes(data))


def test_corrupt_artifact_is_refused_at_load_and_the_previous_version_serves(tmp_path):
    from model_registry import Registry

    root = tmp_path / "registry"
    reg = Registry(root)
    reg.upload(make_bundle(tmp_path / "v1", "west", NORM, WEST, seed=94), aliases=["production"])
    v2 = reg.upload(make_bundle(tmp_path / "v2", "west", NORM, WEST, seed=95, version=2))
    reg.close()
    corrupt_graph(root, v2.manifest_sha256)
    srv = Server(tmp_path, root, name="cold").start()  # a cold replica: nothing loaded yet
    try:
        channel, loc, _ = grpc_stubs(srv.grpc_target)
        with channel:
            out = stream(loc, lpb.SessionOpen(model="west@2"), FRAMES)
            assert [r.status.code for r in out] == [grpc.StatusCode.INTERNAL.value[0]] * 3
            assert all("west@2" in r.status.message and "corrupt" in r.status.message for r in out), out[0].status
            r = httpx.put(f"{srv.rest}/v1/models/west/aliases/production", headers=A, json={"version": 2}, timeout=60)
            assert r.status_code >= 400 and "corrupt" in r.json()["message"], r.text
            assert httpx.get(f"{srv.rest}/v1/models/west@production", headers=A, timeout=30).json()["ref"] == "west@1"
            out = stream(loc, lpb.SessionOpen(prior=PRIOR), FRAMES)  # routed by position: the served version
            assert [r.status.code for r in out] == [0, 0, 0] and {r.model for r in out} == {"west@1"}
            out = stream(loc, lpb.SessionOpen(model="west@2"), FRAMES)  # still refused, not half-loaded
            assert {r.status.code for r in out} == {grpc.StatusCode.INTERNAL.value[0]}
    finally:
        srv.stop()


def test_kill_9_during_a_streamed_upload_leaves_the_store_as_it_was(tmp_path):
    root = tmp_path / "registry"
    srv = Server(tmp_path, root, name="first").start()
    r = upload_rest(srv, pack(make_bundle(tmp_path / "v1", "west", NORM, WEST, seed=96)), "production")
    assert r.status_code == 201, r.text
    blob = pack(make_bundle(tmp_path / "v2", "west", NORM, WEST, seed=97, version=2))
    before = store_snapshot(root)
    sent = []
    channel, loc, reg = grpc_stubs(srv.grpc_target)

    def gen():
        yield rpb.UploadModelRequest(metadata=rpb.UploadModelMetadata(aliases=["production"]))
        for i in range(0, len(blob), 16 << 10):
            if len(sent) == 3:
                srv.kill()  # SIGKILL with the upload half received
            sent.append(i)
            yield rpb.UploadModelRequest(chunk=blob[i: i + (16 << 10)])

    with channel, pytest.raises(grpc.RpcError) as err:
        reg.UploadModel(gen(), metadata=ADMIN, timeout=60)
    assert err.value.code() in (grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.CANCELLED, grpc.StatusCode.UNKNOWN)
    assert len(sent) < len(range(0, len(blob), 16 << 10))
    srv = Server(tmp_path, root, name="second").start()
    try:
        assert store_snapshot(root) == before
        models = httpx.get(f"{srv.rest}/v1/models", headers=A, timeout=30).json()["models"]
        assert [(m["ref"], m["aliases"]) for m in models] == [("west@1", ["latest", "production"])]
        r = upload_rest(srv, blob, "production")
        assert r.status_code == 201 and r.json()["ref"] == "west@2", r.text
        channel, loc, _ = grpc_stubs(srv.grpc_target)
        with channel:
            out = stream(loc, lpb.SessionOpen(prior=PRIOR), FRAMES)
            assert {r.model for r in out} == {"west@2"} and [r.status.code for r in out] == [0, 0, 0]
    finally:
        srv.stop()


def _status_kib(pid: int, field: str) -> int:
    for line in open(f"/proc/{pid}/status"):
        if line.startswith(field + ":"):
            return int(line.split()[1])
    raise KeyError(field)


def inflating_archive(bundle, out, graph_bytes: int):
    """The bundle's manifest and graphs, its encoder.onnx replaced by `graph_bytes` zero bytes: a few MB
    of .tar.gz that inflate to gigabytes. The tar records are written by hand, in large blocks, so
    that making it takes seconds and never holds the zeros."""
    import gzip
    import tarfile

    def record(name: str, size: int) -> bytes:
        info = tarfile.TarInfo(name)
        info.size, info.mode = size, 0o644
        return info.tobuf(format=tarfile.GNU_FORMAT)

    zeros = memoryview(bytes(16 << 20))
    with open(out, "wb") as raw, gzip.GzipFile(fileobj=raw, mode="wb", compresslevel=1, mtime=0) as gz:
        for f in sorted(bundle.iterdir()):
            if f.name != "encoder.onnx":
                data = f.read_bytes()
                gz.write(record(f.name, len(data)) + data + bytes(-len(data) % 512))
        gz.write(record("encoder.onnx", graph_bytes))
        left = graph_bytes
        while left:
            k = min(left, len(zeros))
            gz.write(zeros[:k])
            left -= k
        gz.write(bytes(-graph_bytes % 512) + bytes(1024))  # the padding, then the end of the archive
    return out


def test_an_upload_that_inflates_to_gigabytes_is_refused_without_holding_them(tmp_path):
    """The 1.5 GiB zero encoder.onnx of issue 14: refused from its tar header, on both adapters, with the
    server's peak RSS (VmHWM, reset before) growing by under 100 MB."""
    root = tmp_path / "registry"
    srv = Server(tmp_path, root, name="inflating").start()  # the default limits
    try:
        good = make_bundle(tmp_path / "v1", "west", NORM, WEST, seed=98)
        r = upload_rest(srv, pack(good), "production")  # onnx, onnxruntime and the gate are loaded and warm
        assert r.status_code == 201, r.text
        bomb = inflating_archive(good, tmp_path / "bomb.tar.gz", 3 << 29).read_bytes()
        assert len(bomb) < 16 << 20  # MBs on the wire, 1.5 GiB unpacked
        before_store = store_snapshot(root)
        pid = srv.proc.pid
        with open(f"/proc/{pid}/clear_refs", "w") as fh:
            fh.write("5")  # reset VmHWM to the current RSS: what follows is measured alone
        baseline = _status_kib(pid, "VmHWM")
        want = "encoder.onnx: unpacks to 1610612736 bytes, over the limit of 536870912 (max_graph_bytes)"
        r = upload_rest(srv, bomb)
        assert r.status_code == 422 and want in r.json()["reasons"], r.text
        channel, loc, reg = grpc_stubs(srv.grpc_target)
        with channel:
            with pytest.raises(grpc.RpcError) as err:
                upload_grpc(reg, bomb)
            assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT and want in err.value.details()
            growth_kib = _status_kib(pid, "VmHWM") - baseline
            assert growth_kib < 100 << 10, f"peak RSS grew by {growth_kib >> 10} MiB"
            assert store_snapshot(root) == before_store and not any((root / "tmp").iterdir())
            out = stream(loc, lpb.SessionOpen(prior=PRIOR), FRAMES)  # and it goes on serving
            assert [r.status.code for r in out] == [0, 0, 0] and {r.model for r in out} == {"west@1"}
    finally:
        srv.stop()
