"""The upload gate and the paged listing through a real `strm serve`, on both adapters (REST and gRPC).

* a manifest nested 1000 deep, or over max_manifest_bytes: 422 / INVALID_ARGUMENT naming the limit;
* an archive made the ordinary way (`tar -czf b.tar.gz -C dir .`) is accepted;
* a graph that is finite on zeros and NaN on real frames is refused, naming the output;
* ListModels is paged (page_size, page_token / next_page_token): versions whose manifests together
  pass the gRPC clients' default 4 MiB message limit are all listed, through the raw stub with its
  default limit, through REST, and through the python clients that follow the pages themselves.
"""

from __future__ import annotations

import io
import json
import shutil
import subprocess
import tarfile

import grpc
import httpx
import pytest

from hostile_bundles import nan_on_anything_but_zeros
from service_support import ADMIN_KEY, CLIENT, CLIENT_KEY, WEST, make_bundle, pack, upload_grpc
from strm.bundle.manifest import MANIFEST_NAME, sha256_file
from strm_protos import model_registry_pb2 as rpb
from strm_protos import model_registry_pb2_grpc as rgrpc

pytestmark = pytest.mark.e2e  # a live server

NORM = (47.99, 10.99, 48.03, 11.05)
A = {"Authorization": f"Bearer {ADMIN_KEY}"}
C = {"Authorization": f"Bearer {CLIENT_KEY}"}
SC = grpc.StatusCode
GRPC_DEFAULT_RECEIVE = 4 << 20  # what a gRPC client accepts unless it is told otherwise
FAT_VERSIONS = 20
FAT_PAD = 230 << 10  # each fat manifest: under the 256 KiB limit, 20 of them over 4 MiB


# `server`: conftest.py's, a `strm serve` on the default limits with an empty registry.


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    return make_bundle(tmp_path_factory.mktemp("registry-limits-base") / "base", "base", NORM, WEST, seed=7)


def variant(base, dest, name: str, version: int, edit=None, raw_config: str | None = None):
    """A copy of the base bundle under another name/version, its manifest edited (the graphs, hence the
    sha256s, are the base's). raw_config replaces the config with JSON text json.dumps could not write."""
    shutil.copytree(base, dest)
    m = json.loads((dest / MANIFEST_NAME).read_text())
    m.update(name=name, version=version)
    if edit:
        edit(m)
    text = json.dumps(m)
    if raw_config is not None:
        m["config"] = "@CONFIG@"
        text = json.dumps(m).replace('"@CONFIG@"', raw_config)
    (dest / MANIFEST_NAME).write_text(text)
    return dest


def upload_rest(srv, blob: bytes, aliases: str = ""):
    return httpx.post(f"{srv.rest}/v1/models", headers=A, files={"bundle": ("b.tar.gz", blob, "application/gzip")},
                      data={"aliases": aliases} if aliases else {}, timeout=120)


def refused_on_both(srv, blob: bytes) -> tuple[dict, str]:
    """Upload over REST and gRPC; both must refuse it as invalid. -> (REST body, gRPC details)."""
    r = upload_rest(srv, blob)
    assert r.status_code == 422, r.text
    body = r.json()
    assert body["error"] == "ValidationFailed" and body["reasons"], body
    channel = grpc.insecure_channel(srv.grpc_target)
    with channel, pytest.raises(grpc.RpcError) as err:
        upload_grpc(rgrpc.ModelRegistryStub(channel), blob)
    assert err.value.code() == SC.INVALID_ARGUMENT, (err.value.code(), err.value.details())
    return body, err.value.details()


# ----------------------------------------------------------------------------- hostile manifests


def test_a_manifest_nested_1000_deep_is_invalid_argument_on_both_adapters(server, base, tmp_path):
    for i, nest in enumerate(("[" * 1000 + "]" * 1000, '{"a":' * 1000 + "1" + "}" * 1000)):
        blob = pack(variant(base, tmp_path / f"deep{i}", "deep", 1, raw_config=nest))
        body, details = refused_on_both(server, blob)
        want = "manifest.json nests objects and arrays more than 32 levels deep (max_manifest_depth)"
        assert body["reasons"] == [want] and want in details, (body, details)
    assert httpx.get(f"{server.rest}/readyz", timeout=10).status_code == 200


def test_a_manifest_over_the_size_limit_is_refused_on_both_adapters(server, base, tmp_path):
    fat = variant(base, tmp_path / "fat", "fat", 1, edit=lambda m: m["config"].update(pad="x" * (300 << 10)))
    body, details = refused_on_both(server, pack(fat))
    assert "over the limit of 262144 (max_manifest_bytes)" in body["reasons"][0], body
    assert "max_manifest_bytes" in details
    r = httpx.get(f"{server.rest}/v1/models", params={"name": "fat"}, headers=C, timeout=30)
    assert r.json()["models"] == []


def test_an_archive_made_with_tar_c_dot_is_accepted_on_both_adapters(server, base, tmp_path):
    assert shutil.which("tar"), "the tar program is missing: this test packs the way users do, with tar -C dir ."
    blobs = []
    for version in (1, 2):
        b = variant(base, tmp_path / f"dotted{version}", "dotted", version)
        out = tmp_path / f"dotted{version}.tar.gz"
        subprocess.run(["tar", "-czf", str(out), "-C", str(b), "."], check=True)
        blobs.append(out.read_bytes())
    r = upload_rest(server, blobs[0])
    assert r.status_code == 201 and r.json()["ref"] == "dotted@1", r.text
    channel = grpc.insecure_channel(server.grpc_target)
    with channel:
        assert upload_grpc(rgrpc.ModelRegistryStub(channel), blobs[1]).model.ref == "dotted@2"


def test_the_dot_prefix_still_refuses_escapes_on_both_adapters(server, base, tmp_path):
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as tf:
        tf.add(variant(base, tmp_path / "escape", "escape", 1), arcname=".")
        info = tarfile.TarInfo("./../../escape.txt")
        info.size = 1
        tf.addfile(info, io.BytesIO(b"x"))
    body, details = refused_on_both(server, buf.getvalue())
    assert any("path escapes the bundle ('..')" in r for r in body["reasons"]) and "'..'" in details


def test_a_graph_finite_on_zeros_but_nan_on_frames_is_refused_on_both_adapters(server, base, tmp_path):
    b = variant(base, tmp_path / "sneaky", "sneaky", 1)
    nan_on_anything_but_zeros(b / "encoder.onnx")
    m = json.loads((b / MANIFEST_NAME).read_text())
    m["files"]["encoder.onnx"] = sha256_file(b / "encoder.onnx")
    (b / MANIFEST_NAME).write_text(json.dumps(m))
    body, details = refused_on_both(server, pack(b))
    want = "encoder.onnx: output 'mu' is not finite on random inputs (seed 0)"
    assert any(r.startswith(want) for r in body["reasons"]) and want in details, (body, details)


# ----------------------------------------------------------------------------- the paged listing


@pytest.fixture(scope="module")
def fat_catalog(server, base, tmp_path_factory):
    """FAT_VERSIONS versions of `fat-list` with manifests of about FAT_PAD bytes each, and three small models."""
    work = tmp_path_factory.mktemp("fat-catalog")
    for v in range(1, FAT_VERSIONS + 1):
        b = variant(base, work / f"fat{v}", "fat-list", v, edit=lambda m: m["config"].update(pad="y" * FAT_PAD))
        r = upload_rest(server, pack(b))
        assert r.status_code == 201, r.text
    for name in ("small-a", "small-b", "small-c"):
        assert upload_rest(server, pack(variant(base, work / name, name, 1))).status_code == 201
    return [f"fat-list@{v}" for v in range(1, FAT_VERSIONS + 1)] + ["small-a@1", "small-b@1", "small-c@1"]


def all_refs(server) -> list[str]:
    """Every ref, over REST in the largest pages the service gives (its byte budget ends them)."""
    refs, token = [], ""
    while True:
        body = httpx.get(f"{server.rest}/v1/models", params={"page_size": 500, "page_token": token}, headers=C,
                         timeout=30).json()
        refs += [m["ref"] for m in body["models"]]
        token = body["next_page_token"]
        if not token:
            return refs


def test_list_models_pages_over_grpc_with_the_default_message_limit(server, fat_catalog):
    assert FAT_VERSIONS * FAT_PAD > GRPC_DEFAULT_RECEIVE  # one answer with every manifest could not be received
    channel = grpc.insecure_channel(server.grpc_target)  # default options: 4 MiB receive limit
    with channel:
        stub = rgrpc.ModelRegistryStub(channel)
        seen, token, pages = [], "", 0
        while True:
            resp = stub.ListModels(rpb.ListModelsRequest(page_token=token), metadata=CLIENT, timeout=30)
            assert resp.ByteSize() < GRPC_DEFAULT_RECEIVE and resp.models
            seen += [m.ref for m in resp.models]
            pages += 1
            token = resp.next_page_token
            if not token:
                break
    assert [r for r in seen if r in fat_catalog] == fat_catalog  # each once, by name, then version
    assert seen == all_refs(server) and len(seen) == len(set(seen))
    assert pages >= FAT_VERSIONS * FAT_PAD // (1 << 20)  # a page holds about 1 MiB of manifests


def test_list_models_pages_over_rest(server, fat_catalog):
    with httpx.Client(base_url=server.rest, headers=C, timeout=30) as http:
        seen, token = [], ""
        while True:
            r = http.get("/v1/models", params={"page_size": 3, **({"page_token": token} if token else {})})
            assert r.status_code == 200, r.text
            body = r.json()
            assert 1 <= len(body["models"]) <= 3
            seen += [m["ref"] for m in body["models"]]
            token = body["next_page_token"]
            if not token:
                break
        assert seen == all_refs(server) and set(fat_catalog) <= set(seen)
        only = http.get("/v1/models", params={"name": "small-b"}).json()
        assert [m["ref"] for m in only["models"]] == ["small-b@1"] and only["next_page_token"] == ""
        r = http.get("/v1/models", params={"page_token": "not-a-token"})
        assert r.status_code == 422 and "page_token" in r.json()["message"], r.text
        r = http.get("/v1/models", params={"page_size": -1})
        assert r.status_code == 422 and "page_size" in r.json()["message"], r.text


def test_a_bad_page_token_is_invalid_argument_over_grpc(server, fat_catalog):
    channel = grpc.insecure_channel(server.grpc_target)
    with channel:
        with pytest.raises(grpc.RpcError) as err:
            rgrpc.ModelRegistryStub(channel).ListModels(rpb.ListModelsRequest(page_token="x" * 40), metadata=CLIENT,
                                                        timeout=30)
        assert err.value.code() == SC.INVALID_ARGUMENT and "page_token" in err.value.details()


def test_a_model_uploaded_between_pages_shifts_nothing(server, base, fat_catalog, tmp_path):
    with httpx.Client(base_url=server.rest, headers=C, timeout=30) as http:
        first = http.get("/v1/models", params={"page_size": 2, "name": "fat-list"}).json()
        assert [m["ref"] for m in first["models"]] == ["fat-list@1", "fat-list@2"]
        r = upload_rest(server, pack(variant(base, tmp_path / "aaa", "aaa-first", 1)))  # sorts before every page
        assert r.status_code == 201, r.text
        rest = http.get("/v1/models", params={"page_size": 2, "name": "fat-list",
                                              "page_token": first["next_page_token"]}).json()
        assert [m["ref"] for m in rest["models"]] == ["fat-list@3", "fat-list@4"]


def test_the_python_clients_follow_the_pages(server, fat_catalog):
    from strm_client import Client, RestClient

    want = all_refs(server)
    assert len(want) > 10
    with Client(server.grpc_target, api_key=CLIENT_KEY) as client:
        assert [m.ref for m in client.list_models()] == want
        assert [m.ref for m in client.list_models(page_size=2)] == want
    with RestClient(server.rest, api_key=CLIENT_KEY) as rest:
        assert [m.ref for m in rest.list_models(page_size=4)] == want
        assert [m.ref for m in rest.list_models(name="fat-list")] == [r for r in want if r.startswith("fat-list@")]


def test_strm_models_list_shows_every_page(server, fat_catalog):
    import os
    import sys

    from service_support import REPO

    out = subprocess.run([sys.executable, "-m", "strm_cli", "models", "--server", server.rest, "--api-key", CLIENT_KEY,
                          "--json", "list"], cwd=REPO, capture_output=True, text=True, timeout=120,
                         env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert out.returncode == 0, out.stderr
    assert [m["ref"] for m in json.loads(out.stdout)] == all_refs(server)
