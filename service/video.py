"""Frames sampled from an uploaded video, as a stream, with every limit checked before a frame is decoded.

A video's own header can lie (an AVI that declares 64x64 may hold 8000x8000 frames, as MJPG JPEGs or
as an MPEG-4 bitstream that changes its size after the first frame), so the video is read with PyAV,
which reports what the decoder itself produces, never a frame scaled to the declared size:
  - the declared size is checked when the file is opened, before anything is decoded;
  - an MJPG video is read packet by packet: each packet is a JPEG whose own header is checked by
    `images.probe` against the frame limits, and only the frames that are kept (one per interval_s)
    are ever decoded; they go on as JPEG bytes, decoded by the worker like any uploaded frame;
  - any other codec is decoded by FFmpeg frame by frame, the decoder told the most pixels a frame may
    have (FFmpeg's `max_pixels`, so a larger frame is refused before it is allocated), and each decoded
    frame's own size is checked again; a kept frame goes on as raw RGB;
  - at most `max_frames` frames are kept, their pixels count against the request's pixel budget,
    and every decoded pixel against the video's decoding budget.
Frames are yielded one at a time: the caller pushes them on in small chunks and never holds the video.
"""

from __future__ import annotations

from collections.abc import Generator, Iterator
from dataclasses import dataclass
from fractions import Fraction

import av

from service import images
from service.errors import RequestTooLarge
from service.frames import FrameIn
from strm.bundle.errors import InvalidFrame

__all__ = ["VideoLimits", "sample_frames"]

_MJPEG_CODECS = {"mjpeg", "mjpegb", "ljpeg", "jpegls"}


@dataclass(frozen=True)
class VideoLimits:
    frame: images.Limits
    max_frames: int  # frames kept
    max_kept_pixels: int  # sum of width x height over the kept frames (the request's pixel budget)
    max_decoded_pixels: int  # sum over every frame decoded, kept or not


def sample_frames(path: str, interval_s: float, limits: VideoLimits) -> Generator[FrameIn, None, None]:
    """One frame per interval_s of presentation time; raises InvalidFrame / RequestTooLarge at the first breach."""
    try:
        container = av.open(path, mode="r")
    except (av.FFmpegError, UnicodeDecodeError) as exc:
        raise InvalidFrame(f"the upload is not a video FFmpeg can read ({type(exc).__name__})") from None
    try:
        if not container.streams.video:
            raise InvalidFrame("the upload holds no video stream")
        stream = container.streams.video[0]
        ctx = stream.codec_context
        _check_size(ctx.width, ctx.height, limits.frame, "the video declares")
        sampler = _Sampler(interval_s, limits)
        if ctx.name in _MJPEG_CODECS:
            yield from _mjpeg_frames(container, stream, sampler)
        else:
            ctx.options = {"max_pixels": str(limits.frame.max_pixels)}  # FFmpeg refuses a larger frame unallocated
            yield from _decoded_frames(container, stream, sampler, limits.frame)
        if sampler.kept == 0:
            raise InvalidFrame("the video holds no decodable frame")
    finally:
        container.close()


class _Sampler:
    """Which frames are kept (one per interval_s), and the two pixel budgets."""

    def __init__(self, interval_s: float, limits: VideoLimits):
        self.interval_s, self.limits = interval_s, limits
        self.kept = self.kept_px = self.decoded_px = 0
        self.last: float | None = None

    @property
    def full(self) -> bool:
        return self.kept >= self.limits.max_frames

    def decoded(self, pixels: int) -> None:
        self.decoded_px += pixels
        _check_budget(self.decoded_px, self.limits.max_decoded_pixels, "decoded")

    def wants(self, t: float) -> bool:
        return self.last is None or t - self.last >= self.interval_s - 1e-6

    def keep(self, t: float, pixels: int) -> int:
        self.kept_px += pixels
        _check_budget(self.kept_px, self.limits.max_kept_pixels, "kept")
        self.last, self.kept = t, self.kept + 1
        return self.kept


def _seconds(pts: int | None, time_base: Fraction | None, fallback: float, stream) -> float:
    """Presentation time from the stream's start (an MPEG program stream starts at a clock offset)."""
    if pts is None or time_base is None:
        return fallback
    return float((pts - (stream.start_time or 0)) * time_base)


def _mjpeg_frames(container, stream, sampler: _Sampler) -> Iterator[FrameIn]:
    n = 0
    for packet in container.demux(stream):
        if sampler.full:
            return
        if packet.size == 0:  # the demuxer's flush packet
            continue
        t = _seconds(packet.pts, packet.time_base, n / float(stream.average_rate or 1), stream)
        n += 1
        if not sampler.wants(t):
            continue
        data = bytes(packet)
        header = images.probe(data, images.JPEG, sampler.limits.frame)  # the JPEG's own size, before decoding
        pixels = header.width * header.height
        sampler.decoded(pixels)
        yield FrameIn(data=data, t=t, sequence=sampler.keep(t, pixels), encoding=images.JPEG)


def _decoded_frames(container, stream, sampler: _Sampler, limits: images.Limits) -> Iterator[FrameIn]:
    n = 0
    frames = container.decode(stream)
    while not sampler.full:
        try:
            frame = next(frames, None)
        except av.FFmpegError as exc:
            # max_pixels makes the decoder refuse a frame over the limit without allocating it; any other
            # decoding error is a broken video all the same
            raise InvalidFrame(f"frame {n} of the video cannot be decoded within the frame limits "
                               f"({limits.max_width}x{limits.max_height}, {limits.max_pixels} pixels): "
                               f"FFmpeg refused it ({exc.strerror or type(exc).__name__})") from None
        if frame is None:
            return
        _check_size(frame.width, frame.height, limits, f"frame {n} of the video is")
        t = _seconds(frame.pts, frame.time_base, n / float(stream.average_rate or 1), stream)
        n += 1
        pixels = frame.width * frame.height
        sampler.decoded(pixels)
        if not sampler.wants(t):
            continue
        rgb = frame.to_ndarray(format="rgb24")
        yield FrameIn(data=rgb.tobytes(), t=t, sequence=sampler.keep(t, pixels), encoding=images.RAW_RGB,
                      width=frame.width, height=frame.height)


def _check_size(width: int, height: int, limits: images.Limits, what: str) -> None:
    if width <= 0 or height <= 0:
        raise InvalidFrame(f"{what} {width}x{height} pixels")
    if width > limits.max_width or height > limits.max_height or width * height > limits.max_pixels:
        raise InvalidFrame(f"{what} {width}x{height} pixels; the limits are {limits.max_width}x{limits.max_height} "
                           f"and {limits.max_pixels} pixels")


def _check_budget(used: int, budget: int, kind: str) -> None:
    if used > budget:
        setting = "max_request_pixels" if kind == "kept" else "max_video_decoded_pixels"
        raise RequestTooLarge(f"the video's {kind} frames exceed {budget} pixels ({setting})")
