"""A third-party client: Node.js with @grpc/grpc-js + @grpc/proto-loader from protos/ alone
(clients/node), run with `node --test` against a live `strm serve`. Its fixes must equal the
Python client's bit for bit on the same frames."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import httpx
import pytest

from service_support import ADMIN_KEY, CLIENT_KEY, WEST, drive_frames, jpeg, make_bundle, pack

pytestmark = pytest.mark.e2e  # npm and a live server

NODE_DIR = Path(__file__).resolve().parents[2] / "clients" / "node"
NORM = (47.99, 10.99, 48.03, 11.05)


def _npm_install() -> None:
    if not (NODE_DIR / "node_modules" / "@grpc" / "grpc-js").exists():
        out = subprocess.run(["npm", "ci", "--no-audit", "--no-fund"], cwd=NODE_DIR, capture_output=True, text=True,
                             timeout=600)
        assert out.returncode == 0, out.stderr[-3000:]


def test_the_node_client_streams_and_matches_the_python_client(tmp_path, start_server):
    from strm_client import Client

    assert shutil.which("node") and shutil.which("npm"), "node and npm are missing (scripts/test-prereqs.sh installs them)"
    _npm_install()
    bundle = make_bundle(tmp_path / "west", "west", NORM, WEST, seed=71)
    srv = start_server(tmp_path)
    r = httpx.post(f"{srv.rest}/v1/models", headers={"authorization": f"Bearer {ADMIN_KEY}"}, timeout=60,
                   files={"bundle": ("b.tar.gz", pack(bundle), "application/gzip")})
    assert r.status_code == 201, r.text
    rgbs = drive_frames(8, seed=72)
    listing = []
    for i, rgb in enumerate(rgbs):
        (tmp_path / f"{i}.jpg").write_bytes(jpeg(rgb))
        listing.append({"path": f"{i}.jpg", "seconds": 1765880000 + i, "nanos": 497_838_000})
    (tmp_path / "frames.json").write_text(json.dumps(listing))
    out_file = tmp_path / "node-fixes.json"
    env = {**os.environ, "STRM_GRPC_TARGET": srv.grpc_target, "STRM_API_KEY": CLIENT_KEY,
           "STRM_FRAMES": str(tmp_path / "frames.json"), "STRM_NODE_OUT": str(out_file)}
    run = subprocess.run(["node", "--test", "test/"], cwd=NODE_DIR, env=env, capture_output=True, text=True,
                         timeout=300)
    assert run.returncode == 0, run.stdout[-4000:] + run.stderr[-2000:]
    assert "# pass 3" in run.stdout and "# skipped 0" in run.stdout, run.stdout[-2000:]
    node_fixes = json.loads(out_file.read_text())

    frames = [(it["seconds"] + it["nanos"] * 1e-9, (tmp_path / it["path"]).read_bytes()) for it in listing]
    with Client(srv.grpc_target, api_key=CLIENT_KEY) as client:
        python_fixes = [[r.fix.lat, r.fix.lon] for r in client.stream(iter(frames), prior=(48.01, 11.01))]
    assert node_fixes == python_fixes  # bit for bit: JSON keeps every digit of a double
