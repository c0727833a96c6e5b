"""The OpenAPI document matches the server: schemathesis, every check, against a live `strm serve`
(with schemathesis.toml at the repository root for what a schema cannot state). Bounded: a few
examples per operation, one worker, a fixed seed."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import httpx
import pytest

from service_support import ADMIN_KEY, WEST, make_bundle, pack

pytestmark = pytest.mark.e2e  # schemathesis against a live server

REPO = Path(__file__).resolve().parents[2]
NORM = (47.99, 10.99, 48.03, 11.05)


def test_schemathesis_with_every_check_finds_nothing(tmp_path, start_server):
    cli = shutil.which("schemathesis", path=str(Path(sys.executable).parent))
    assert cli, "schemathesis is missing from the dev extra"
    srv = start_server(tmp_path)
    r = httpx.post(f"{srv.rest}/v1/models", headers={"authorization": f"Bearer {ADMIN_KEY}"}, timeout=60,
                   files={"bundle": ("b.tar.gz", pack(make_bundle(tmp_path / "west", "west", NORM, WEST, seed=5)),
                                     "application/gzip")})
    assert r.status_code == 201, r.text
    spec = httpx.get(f"{srv.rest}/openapi.json", timeout=30).json()
    ids = {op["operationId"] for path in spec["paths"].values() for op in path.values()}
    links = [link for path in spec["paths"].values() for op in path.values()
             for answer in op["responses"].values() for link in answer.get("links", {}).values()]
    assert len(links) >= 8 and {link["operationId"] for link in links} <= ids  # every link names a real operation
    out = subprocess.run([cli, "run", f"{srv.rest}/openapi.json", "--checks", "all", "--max-examples", "8",
                          "--workers", "1", "--seed", "20261224", "-H", f"Authorization: Bearer {ADMIN_KEY}"],
                         cwd=REPO, capture_output=True, text=True, timeout=900)
    assert out.returncode == 0, out.stdout[-6000:]
    counts = re.search(r"(\d+) generated, (\d+) passed", out.stdout)
    assert counts and counts[1] == counts[2] and int(counts[1]) > 300, out.stdout[-2000:]  # every case passed
