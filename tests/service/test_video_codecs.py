"""`/v1/localize:video` across containers and codecs, and videos whose frames grow past what their
header declares (a codec that changes resolution mid-stream), against a real `strm serve`.

The videos are written with PyAV (FFmpeg's encoders and muxers), a frame at a time, so that one
stream can hold frames from two encoders of different sizes under one declared size.
"""

from __future__ import annotations

import fractions
from pathlib import Path

import av
import httpx
import numpy as np
import pytest

from service_support import ADMIN_KEY, CLIENT_KEY, WEST, drive_frames, make_bundle, pack

pytestmark = pytest.mark.e2e  # a live server

NORM = (47.99, 10.99, 48.03, 11.05)
A, C = ({"Authorization": f"Bearer {k}"} for k in (ADMIN_KEY, CLIENT_KEY))
MIB = 1 << 20
# (container format, file suffix, encoder, pixel format): what this FFmpeg build writes and reads back
FORMATS = [
    ("avi", "avi", "mjpeg", "yuvj420p"),
    ("avi", "avi", "mpeg4", "yuv420p"),
    ("avi", "avi", "msmpeg4v2", "yuv420p"),
    ("mp4", "mp4", "mpeg4", "yuv420p"),
    ("mp4", "mp4", "libx264", "yuv420p"),
    ("matroska", "mkv", "libx264", "yuv420p"),
    ("matroska", "mkv", "ffv1", "yuv420p"),
    ("webm", "webm", "libvpx", "yuv420p"),
    ("webm", "webm", "libvpx-vp9", "yuv420p"),
    ("mpeg", "mpg", "mpeg2video", "yuv420p"),
    ("flv", "flv", "flv", "yuv420p"),
    ("mov", "mov", "png", "rgb24"),
]


def write_video(path: Path, fmt: str, codec: str, pix_fmt: str, frames: list[np.ndarray], fps: int = 2,
                declared: tuple[int, int] | None = None) -> Path:
    """frames (RGB, any sizes) as one video stream that declares `declared` (default: the first frame's size);
    a frame of another size gets an encoder of its own, its packets muxed into the same stream."""
    out = av.open(str(path), "w", format=fmt)
    stream = out.add_stream(codec, rate=fps)
    h0, w0 = frames[0].shape[:2]
    stream.width, stream.height = declared or (w0, h0)
    stream.pix_fmt = pix_fmt
    for pts, rgb in enumerate(frames):
        h, w = rgb.shape[:2]
        own = (w, h) == (stream.width, stream.height)
        enc = stream.codec_context if own else _encoder(codec, w, h, pix_fmt, fps)
        frame = av.VideoFrame.from_ndarray(rgb, format="rgb24").reformat(format=pix_fmt)
        frame.pts = pts
        for packet in [*enc.encode(frame), *(() if own else enc.encode(None))]:
            packet.stream = stream
            out.mux(packet)
    out.mux(stream.codec_context.encode(None))
    out.close()
    return path


def _encoder(codec: str, w: int, h: int, pix_fmt: str, fps: int):
    enc = av.CodecContext.create(codec, "w")
    enc.width, enc.height, enc.pix_fmt, enc.time_base = w, h, pix_fmt, fractions.Fraction(1, fps)
    return enc


def decoded_sizes(path: Path) -> list[tuple[int, int]]:
    """What an unbounded decoder makes of the video (for the test itself: that the attack is real)."""
    with av.open(str(path)) as c:
        return [(f.width, f.height) for f in c.decode(c.streams.video[0])]


@pytest.fixture(scope="module")
def server(start_module_server, tmp_path_factory):
    srv = start_module_server(name="video")
    bundle = make_bundle(tmp_path_factory.mktemp("video-bundle") / "west", "west", NORM, WEST, seed=6)
    r = httpx.post(f"{srv.rest}/v1/models", headers=A, timeout=120,
                   files={"bundle": ("b.tar.gz", pack(bundle), "application/gzip")})
    assert r.status_code == 201, r.text
    return srv


def post_video(server, path: Path, **data) -> httpx.Response:
    with path.open("rb") as f:
        return httpx.post(f"{server.rest}/v1/localize:video", headers=C, timeout=120,
                          data={"model": "west", "interval_s": "1.0", **data}, files={"video": (path.name, f)})


def peak_rss_bytes(pid: int) -> int:
    status = Path(f"/proc/{pid}/status").read_text()
    return int(next(line.split()[1] for line in status.splitlines() if line.startswith("VmHWM:"))) * 1024


@pytest.mark.parametrize("fmt, suffix, codec, pix_fmt", FORMATS, ids=[f"{f[1]}-{f[2]}" for f in FORMATS])
def test_every_container_and_codec_is_sampled_and_localised(server, tmp_path, fmt, suffix, codec, pix_fmt):
    video = write_video(tmp_path / f"v.{suffix}", fmt, codec, pix_fmt, drive_frames(6, seed=5))  # 64x48, 2 fps
    r = post_video(server, video)
    assert r.status_code == 200, r.text
    results = r.json()["results"]
    assert [x["t"] for x in results] == pytest.approx([0.0, 1.0, 2.0]), results
    assert all(x["status"]["code"] == 200 and x["fix"] for x in results)


@pytest.mark.parametrize("fmt, suffix, codec", [("avi", "avi", "mpeg4"), ("webm", "webm", "libvpx")],
                         ids=["avi-mpeg4", "webm-vp8"])
def test_a_stream_that_grows_past_its_declared_size_is_refused_before_the_big_frame_is_held(
        server, tmp_path, fmt, suffix, codec):
    small = drive_frames(1, seed=7)[0]  # 64x48, and so the stream declares
    big = np.full((4200, 4200, 3), 90, np.uint8)
    video = write_video(tmp_path / f"liar.{suffix}", fmt, codec, "yuv420p", [small, big, big])
    assert decoded_sizes(video)[:2] == [(64, 48), (4200, 4200)]  # the attack is real
    pid = server.ports["pid"]
    post_video(server, write_video(tmp_path / f"warm.{suffix}", fmt, codec, "yuv420p", [small] * 2))
    Path(f"/proc/{pid}/clear_refs").write_text("5")  # the peak (VmHWM) from now
    before = peak_rss_bytes(pid)
    r = post_video(server, video)
    assert r.status_code == 400, r.text
    message = r.json()["message"]
    assert "frame 1 of the video" in message and "4096" in message, message
    # one decoded 4200x4200 RGB frame alone would be 50 MiB: the decoder refused to allocate it
    assert peak_rss_bytes(pid) - before < 40 * MIB
