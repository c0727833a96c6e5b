"""`strm models --server URL ...`: the registry CLI against a real `strm serve` over loopback.

Every command is a real `python -m strm_cli` process talking REST to the server through
strm_client; the server's errors (a key without the admin scope, an unknown version) must
come out as one clear line and a non-zero exit.
"""

from __future__ import annotations

import asyncio
import json
import os
import shutil
import subprocess
import sys

import pytest

from service_support import ADMIN_KEY, CLIENT_KEY, REPO, WEST, make_bundle, pack
from strm_client.rest import AsyncRestClient, RestError

pytestmark = pytest.mark.e2e  # the CLI as a process, a live server

NORM = (47.99, 10.99, 48.03, 11.05)
POINT = ("48.01", "11.01")  # inside WEST


# `server`: conftest.py's, a `strm serve` on the default settings with an empty registry.


@pytest.fixture(scope="module")
def bundle_dirs(tmp_path_factory):
    """campus v1 (exported) and v2 (the same graphs under a rewritten manifest)."""
    root = tmp_path_factory.mktemp("cli-bundles")
    v1 = make_bundle(root / "campus-1", "campus", NORM, WEST, seed=3)
    v2 = root / "campus-2"
    shutil.copytree(v1, v2)
    manifest = json.loads((v2 / "manifest.json").read_text())
    manifest["version"] = 2
    (v2 / "manifest.json").write_text(json.dumps(manifest, indent=2))
    return v1, v2


def strm_models(server_url: str, *argv: str, key: str | None = ADMIN_KEY, env_key: str | None = None,
                json_out: bool = False):
    env = {k: v for k, v in os.environ.items() if k != "STRM_API_KEY"}
    if env_key is not None:
        env["STRM_API_KEY"] = env_key
    cmd = [sys.executable, "-m", "strm_cli", "models", "--server", server_url, *(["--api-key", key] if key else []),
           *(["--json"] if json_out else []), *argv]
    p = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=60)
    out = json.loads(p.stdout) if json_out and p.returncode == 0 else p.stdout
    return p.returncode, out, p.stderr


def test_models_commands_against_a_server(server, bundle_dirs, tmp_path):
    v1, v2 = bundle_dirs
    url = server.rest

    code, out, err = strm_models(url, "upload", str(v1), "--alias", "production")  # a directory: tarred by the client
    assert code == 0, err
    assert "registered campus@1 (aliases: latest, production)" in out
    code, rec, err = strm_models(url, "upload", str(pack_to(v2, tmp_path / "campus-2.tar.gz")), json_out=True)
    assert code == 0, err
    assert rec["ref"] == "campus@2" and rec["aliases"] == ["latest"]

    code, out, err = strm_models(url, "list", key=None, env_key=CLIENT_KEY)  # key from $STRM_API_KEY; read scope
    assert code == 0, err
    lines = out.splitlines()
    assert lines[0].startswith("REF") and [ln.split()[0] for ln in lines[1:]] == ["campus@1", "campus@2"]
    assert "production" in lines[1] and f"{WEST[0]:.5f} {WEST[1]:.5f}" in lines[1]

    code, shown, err = strm_models(url, "show", "campus@production", json_out=True)
    assert code == 0, err
    assert shown["ref"] == "campus@1" and shown["manifest"]["name"] == "campus" and shown["created_at"]
    assert shown["region_bbox"] == list(WEST)

    code, out, err = strm_models(url, "resolve", *POINT)
    assert code == 0, err
    assert [ln.split()[0] for ln in out.splitlines()[1:]] == ["campus@1"]
    code, out, _ = strm_models(url, "resolve", "1.0", "1.0")
    assert code == 3 and out.strip() == "(none)"

    code, out, err = strm_models(url, "alias", "campus", "production", "2")
    assert code == 0 and "campus@production -> campus@2" in out, err
    code, found, err = strm_models(url, "resolve", *POINT, json_out=True)
    assert code == 0 and [r["ref"] for r in found] == ["campus@2"], err

    code, out, err = strm_models(url, "delete", "campus@1")
    assert code == 0 and "deleted campus@1" in out, err
    code, rows, err = strm_models(url, "list", json_out=True)
    assert code == 0 and [r["ref"] for r in rows] == ["campus@2"], err
    code, out, err = strm_models(url, "show", "campus@1")
    assert code == 1 and out == ""
    assert "error: the service answered 404 Not Found (ModelNotFound): no model 'campus@1'" in err
    assert "Traceback" not in err

    async def async_client_calls():  # AsyncRestClient mirrors the sync calls the CLI used
        async with AsyncRestClient(url, api_key=ADMIN_KEY) as rest:
            assert [m.ref for m in await rest.list_models("campus", include_retired=True)] == ["campus@2"]
            assert (await rest.get_model("campus@production")).created_at == rows[0]["created_at"]
            assert [m.ref for m in await rest.resolve(float(POINT[0]), float(POINT[1]))] == ["campus@2"]
            assert "stable" in (await rest.set_alias("campus", "stable", 2)).aliases
            with pytest.raises(RestError) as info:
                await rest.delete_model("campus@1")
            assert info.value.status == 404 and info.value.body["error"] == "ModelNotFound"

    asyncio.run(async_client_calls())


def pack_to(bundle, out):
    out.write_bytes(pack(bundle))
    return out


def test_server_errors_are_one_clear_line(server, bundle_dirs):
    v1, _ = bundle_dirs
    url = server.rest

    code, out, err = strm_models(url, "upload", str(v1), "--alias", "production", key=CLIENT_KEY)
    assert code == 1 and out == ""
    assert err.strip() == ("strm models: error: the service answered 403 Forbidden (PermissionDenied): "
                           "this API key lacks the 'admin' scope")
    code, _, err = strm_models(url, "delete", "campus@2", key=CLIENT_KEY)
    assert code == 1 and "403 Forbidden" in err and "'admin' scope" in err

    code, _, err = strm_models(url, "list", key=None)  # no key at all
    assert code == 1 and "401 Unauthorized" in err and "Traceback" not in err

    code, _, err = strm_models(url, "retire", "campus@2")  # the service's API has no retire
    assert code == 1 and "no way to retire a version" in err and "--registry DIR retire campus@2" in err

    code, _, err = strm_models("http://127.0.0.1:9", "list")  # nothing listens on the discard port
    assert code == 1 and "cannot reach the service at http://127.0.0.1:9" in err and "Traceback" not in err
