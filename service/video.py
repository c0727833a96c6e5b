"""Frames sampled from an uploaded video, as a stream, with every limit checked before a frame is decoded.

A video's own header can lie (an AVI that declares 64x64 may hold 8000x8000 MJPG frames), so:
  - the declared size is checked when the file is opened, before anything is decoded;
  - an MJPG video is read packet by packet (OpenCV's raw mode): each packet is a JPEG whose own
    header is checked by `images.probe` against the frame limits, and only the frames that are
    kept (one per interval_s) are ever decoded; they go on as JPEG bytes, decoded by the worker
    like any uploaded frame;
  - any other codec is decoded by FFmpeg frame by frame, at the declared size; each decoded
    frame's size is checked again and it is kept as raw RGB;
  - at most `max_frames` frames are kept, their pixels count against the request's pixel budget,
    and every decoded pixel against the video's decoding budget.
Frames are yielded one at a time: the caller pushes them on in small chunks and never holds the video.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterator

import cv2

from service import images
from service.errors import RequestTooLarge
from service.frames import FrameIn
from strm.errors import InvalidFrame

_MJPG = {b"MJPG", b"mjpg", b"AVRn", b"LJPG", b"JPGL", b"dmb1"}


@dataclass(frozen=True)
class VideoLimits:
    frame: images.Limits
    max_frames: int  # frames kept
    max_kept_pixels: int  # sum of width x height over the kept frames (the request's pixel budget)
    max_decoded_pixels: int  # sum over every frame decoded, kept or not


def sample_frames(path: str, interval_s: float, limits: VideoLimits) -> Iterator[FrameIn]:
    """One frame per interval_s of presentation time; raises InvalidFrame / RequestTooLarge at the first breach."""
    cap = cv2.VideoCapture(path, cv2.CAP_FFMPEG)
    if not cap.isOpened():
        raise InvalidFrame("the upload is not a video opencv can decode")
    try:
        width, height = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        _check_size(width, height, limits.frame, "the video declares")
        fourcc = int(cap.get(cv2.CAP_PROP_FOURCC)).to_bytes(4, "little")
        raw = fourcc in _MJPG and cap.set(cv2.CAP_PROP_FORMAT, -1)  # packets, not decoded frames
        kept = kept_px = decoded_px = 0
        last: float | None = None
        while kept < limits.max_frames:
            if raw:
                ok, packet = cap.read()
            else:
                ok, packet = cap.grab(), None
            if not ok:
                break
            t = cap.get(cv2.CAP_PROP_POS_MSEC) / 1000.0
            if not raw:  # FFmpeg has decoded this frame already, kept or not
                decoded_px += width * height
                _check_budget(decoded_px, limits.max_decoded_pixels, "decoded")
            if last is not None and t - last < interval_s - 1e-6:
                continue
            if raw:
                data = packet.tobytes()
                header = images.probe(data, images.JPEG, limits.frame)  # the JPEG's own size, before decoding
                pixels = header.width * header.height
                decoded_px += pixels
                _check_budget(decoded_px, limits.max_decoded_pixels, "decoded")
                frame = FrameIn(data=data, t=t, sequence=kept + 1, encoding=images.JPEG)
            else:
                ok, bgr = cap.retrieve()
                if not ok:
                    break
                h, w = bgr.shape[:2]
                _check_size(w, h, limits.frame, f"frame {kept} of the video is")
                pixels = w * h
                rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
                frame = FrameIn(data=rgb.tobytes(), t=t, sequence=kept + 1, encoding=images.RAW_RGB, width=w, height=h)
            kept_px += pixels
            _check_budget(kept_px, limits.max_kept_pixels, "kept")
            last = t
            kept += 1
            yield frame
        if kept == 0:
            raise InvalidFrame("the video holds no decodable frame")
    finally:
        cap.release()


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
