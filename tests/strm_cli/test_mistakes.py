"""The ordinary mistakes a newcomer makes with `strm`, each answered with one `strm CMD: error:` line that
says what to do, a non-zero exit and no traceback (`--debug` shows it): a path that does not exist, a
file that is not a video, no API key, two models covering the place and no prior, a malformed
STRM_API_KEYS. Real `strm` processes, against a real `strm serve` where a server is involved."""

from __future__ import annotations

import os
import subprocess
import sys

import cv2
import pytest

from service_support import CLIENT_KEY, WEST, drive_frames, jpeg, make_bundle

pytestmark = pytest.mark.e2e  # the CLI as a process, a live server

NORM = (47.99, 10.99, 48.03, 11.05)
STRM = [sys.executable, "-m", "strm_cli"]


def strm(*args: str, env: dict | None = None, cwd=None) -> subprocess.CompletedProcess:
    full = {k: v for k, v in os.environ.items() if k not in ("STRM_API_KEY", "STRM_API_KEYS")} | (env or {})
    return subprocess.run([*STRM, *args], capture_output=True, text=True, timeout=120, env=full, cwd=cwd)


def one_error_line(out: subprocess.CompletedProcess, command: str) -> str:
    assert out.returncode == 1, (out.returncode, out.stderr[-2000:])
    assert "Traceback" not in out.stderr, out.stderr[-3000:]
    lines = [ln for ln in out.stderr.splitlines() if ln.startswith(f"strm {command}: error:")]
    assert len(lines) == 1, out.stderr[-2000:]
    return lines[0]


@pytest.fixture(scope="module")
def two_models(start_module_server, tmp_path_factory):
    """A server where two models cover the same place."""
    from model_registry import Registry

    work = tmp_path_factory.mktemp("cli-mistakes")
    reg = Registry(work / "registry")
    reg.upload(make_bundle(work / "a", "west", NORM, WEST, seed=1))
    reg.upload(make_bundle(work / "b", "west-too", NORM, WEST, seed=2))
    reg.close()
    return start_module_server(work, name="two-models")


@pytest.fixture(scope="module")
def video(tmp_path_factory):
    path = tmp_path_factory.mktemp("cli-video") / "drive.mp4"
    frames = drive_frames(4, seed=2)
    h, w = frames[0].shape[:2]
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 2.0, (w, h))
    for rgb in frames:
        out.write(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    out.release()
    return path


def test_a_path_that_does_not_exist(tmp_path):
    line = one_error_line(strm("stream", str(tmp_path / "missing.mp4"), "--server", "127.0.0.1:9"), "stream")
    assert "missing.mp4: no such file" in line
    line = one_error_line(strm("localize", str(tmp_path / "missing.jpg"), "--server", "http://127.0.0.1:9"), "localize")
    assert "missing.jpg" in line and "No such file" in line


def test_a_file_that_is_not_a_video(tmp_path):
    bad = tmp_path / "notes.mp4"
    bad.write_text("not a video")
    line = one_error_line(strm("stream", str(bad), "--server", "127.0.0.1:9"), "stream")
    assert "notes.mp4: not a video opencv can read" in line


def test_no_api_key_names_where_to_put_one(two_models, video):
    line = one_error_line(strm("stream", str(video), "--server", two_models.grpc_target, "--model", "west", "--quiet"),
                          "stream")
    assert "UNAUTHENTICATED" in line and "STRM_API_KEY" in line and "--api-key" in line


def test_two_models_and_no_prior_says_to_give_one(two_models, video, tmp_path):
    key = {"STRM_API_KEY": CLIENT_KEY}
    line = one_error_line(strm("stream", str(video), "--server", two_models.grpc_target, "--quiet", env=key), "stream")
    assert "choose among 2 models" in line and "--prior LAT,LON" in line
    frame = tmp_path / "f.jpg"
    frame.write_bytes(jpeg(drive_frames(1)[0]))
    line = one_error_line(strm("localize", str(frame), "--server", two_models.rest, env=key), "localize")
    assert "choose among 2 models" in line and "--prior" in line
    ok = strm("stream", str(video), "--server", two_models.grpc_target, "--quiet", "--prior", "48.01,11.01", env=key)
    assert ok.returncode == 0, ok.stderr[-2000:]  # and with the prior it streams


def test_a_malformed_key_list_says_what_it_must_be(tmp_path):
    line = one_error_line(strm("serve", "--registry", str(tmp_path / "reg"), env={"STRM_API_KEYS": "mysecretkey"}),
                          "serve")
    assert "STRM_API_KEYS" in line and '"sha256"' in line and "python -m service.auth new" in line


def test_debug_shows_the_traceback(tmp_path):
    out = strm("--debug", "stream", str(tmp_path / "missing.mp4"), "--server", "127.0.0.1:9")
    assert out.returncode != 0 and "Traceback" in out.stderr and "FileNotFoundError" in out.stderr
