"""A model whose graphs cost more than a call may: its calls are stopped at `inference_timeout_ms`
(onnxruntime's terminate flag), its frames answered DEADLINE_EXCEEDED, and another tenant's frames on
another model are still answered, by a real `strm serve` over loopback."""

from __future__ import annotations

import threading

import httpx
import pytest

from hostile_bundles import costly_encoder
from service_support import ADMIN_KEY, CLIENT_KEY, EAST, OTHER_KEY, WEST, drive_frames, jpeg, make_bundle
from strm.bundle.manifest import read_manifest, sha256_file, write_manifest

pytestmark = pytest.mark.e2e  # a live server

NORM = (47.99, 10.99, 48.03, 11.05)
A, C, OTHER_AUTH = ({"Authorization": f"Bearer {k}"} for k in (ADMIN_KEY, CLIENT_KEY, OTHER_KEY))


def _rehash(bundle) -> None:
    m = read_manifest(bundle)
    write_manifest(bundle, m.model_copy(update={"files": {f: sha256_file(bundle / f) for f in m.files}}))


def _localize(rest: str, headers: dict, model: str, n: int = 2) -> list[dict]:
    frames = [jpeg(f) for f in drive_frames(n)]
    r = httpx.post(f"{rest}/v1/localize", headers=headers, timeout=120,
                   files=[("images", (f"{i}.jpg", d, "image/jpeg")) for i, d in enumerate(frames)],
                   data={"timestamps": ",".join(str(i + 1.0) for i in range(n)), "model": model})
    assert r.status_code == 200, r.text
    return r.json()["results"]


def test_a_costly_model_is_stopped_at_its_deadline_and_another_tenant_is_served(tmp_path, start_server):
    from model_registry import Registry, UploadLimits

    slow = make_bundle(tmp_path / "slow", "slow", NORM, EAST, seed=3)
    costly_encoder(slow / "encoder.onnx", loop=False, matmuls=150, size=1024)  # over a second a call
    _rehash(slow)
    reg = Registry(tmp_path / "registry", limits=UploadLimits(max_graph_run_s=600))  # the operator let it in
    reg.upload(slow)
    reg.upload(make_bundle(tmp_path / "west", "west", NORM, WEST, seed=4))
    reg.close()
    srv = start_server(tmp_path, env={"STRM_INFERENCE_TIMEOUT_MS": "300", "STRM_INFERENCE_WORKERS": "1",
                                      "STRM_FRAME_DEADLINE_MS": "60000"})

    answers: dict[str, list[dict]] = {}
    flood = threading.Thread(target=lambda: answers.setdefault("slow", _localize(srv.rest, OTHER_AUTH, "slow", n=4)))
    flood.start()
    answers["west"] = _localize(srv.rest, C, "west")  # while the other key's frames hold the one worker
    flood.join(120)
    assert not flood.is_alive()
    for res in answers["slow"]:
        assert res["status"]["rpc"] == "DEADLINE_EXCEEDED", res
        assert res["status"]["error"] == "InferenceTimeout" and "slow@1's encoder graph" in res["status"]["message"]
    assert [res["status"]["rpc"] for res in answers["west"]] == ["OK", "OK"], answers["west"]
    assert all(res["fix"] is not None for res in answers["west"])
