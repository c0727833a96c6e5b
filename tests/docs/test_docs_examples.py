"""docs/examples.md runs: every shell block, top to bottom, against a live `strm serve` on loopback,
with real curl and jq (and grpcurl, or tests/tools/grpcurl where it is not installed). A block fails
when any of its commands does (`set -euo pipefail`; the checks are `jq -e` and `grep`, never `grep -q`, which stops reading at its
first match and under pipefail fails the line with its writer's SIGPIPE)."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import cv2
import pytest

from service_support import ADMIN_KEY, CLIENT_KEY, WEST, drive_frames, jpeg, make_bundle, pack

pytestmark = pytest.mark.e2e  # curl and grpcurl against a live server

REPO = Path(__file__).resolve().parents[2]
DOC = REPO / "docs" / "examples.md"
NORM = (47.99, 10.99, 48.03, 11.05)


def shell_blocks(text: str) -> list[str]:
    return re.findall(r"```sh\n(.*?)```", text, flags=re.S)


def test_every_example_in_docs_examples_runs_against_a_live_server(tmp_path, start_server):
    blocks = shell_blocks(DOC.read_text())
    assert blocks[0].startswith("export STRM=")  # the settings block: the test sets them itself
    runnable = blocks[1:]
    text = "\n".join(runnable)
    for route in ("/healthz", "/readyz", "/metrics", "/v1/models", "regions:resolve", "/aliases/", "preview.png",
                  "/v1/localize ", "localize:video", "/v1/sessions", "/frames", "/v1/tracks", "frame.jpg", "gmp.png",
                  "-X DELETE"):
        assert route in text, f"docs/examples.md shows no {route}"
    for rpc in ("Health/Check", "ListModels", "GetModel", "ResolveRegion", "SetAlias", "UploadModel", "DeleteModel",
                "Localizer/Localize ", "StreamLocalize"):
        assert rpc in text, f"docs/examples.md shows no {rpc}"

    srv = start_server(tmp_path / "server")
    work = tmp_path / "cwd"
    work.mkdir()
    (work / "bundle.tar.gz").write_bytes(pack(make_bundle(tmp_path / "west", "west", NORM, WEST, seed=2)))
    frames = drive_frames(6, seed=4)
    (work / "frame.jpg").write_bytes(jpeg(frames[0]))
    h, w = frames[0].shape[:2]
    video = cv2.VideoWriter(str(work / "drive.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), 2.0, (w, h))
    for rgb in frames:
        video.write(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    video.release()
    env = {**os.environ, "STRM": srv.rest, "GRPC": srv.grpc_target, "ADMIN_KEY": ADMIN_KEY, "KEY": CLIENT_KEY,
           # the stand-in runs on this interpreter (it needs grpcio); a real grpcurl on PATH goes first
           "PATH": os.pathsep.join([str(Path(sys.executable).parent), os.environ["PATH"], str(REPO / "tests" / "tools")])}
    # One shell for all blocks, as a reader's terminal would be (a block may use an earlier one's variables);
    # each block announces itself on stderr, so a failure names its block.
    script = "set -euo pipefail\n" + "".join(f"echo '::block {i}' >&2\n{b}" for i, b in enumerate(runnable, start=1))
    out = subprocess.run(["bash", "-c", script], cwd=work, env=env, capture_output=True, text=True, timeout=600)
    if out.returncode != 0:
        failed = max([int(m) for m in re.findall(r"::block (\d+)", out.stderr)] or [0])
        raise AssertionError(f"block {failed} of docs/examples.md failed:\n{runnable[failed - 1] if failed else ''}\n"
                             f"--- stdout\n{out.stdout[-3000:]}\n--- stderr\n{out.stderr[-3000:]}")
    assert out.stderr.count("::block") == len(runnable)  # every block ran
