"""Frame sources: a video file, a camera index, or any iterable of frames.

Every source yields `Frame(t, data, encoding, width, height)` with encoded bytes ready for the
wire. Items of an iterable may be a `Frame`, a `(t, image)` pair or a bare image (timestamped
on arrival), where an image is JPEG/PNG bytes or a uint8 RGB numpy array (HxWx3).
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

JPEG, PNG, RAW_RGB = "jpeg", "png", "raw_rgb"
T = TypeVar("T")


@dataclass(frozen=True)
class Frame:
    t: float  # capture time, unix seconds
    data: bytes
    encoding: str = JPEG  # "jpeg" | "png" | "raw_rgb"
    width: int = 0  # raw RGB only
    height: int = 0
    want_gmp: bool = False


def _sniff(data: bytes) -> str:
    if data[:3] == b"\xff\xd8\xff":
        return JPEG
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        return PNG
    raise ValueError("frame bytes are neither JPEG nor PNG; pass a numpy RGB array or a Frame")


def encode_rgb(rgb: Any, encoding: str = JPEG, quality: int = 90) -> tuple[bytes, str, int, int]:
    """A uint8 RGB array -> (bytes, encoding, width, height). Raw RGB needs no opencv."""
    import numpy as np

    rgb = np.ascontiguousarray(rgb, dtype=np.uint8)
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"expected an HxWx3 RGB array, got shape {rgb.shape}")
    h, w = rgb.shape[:2]
    if encoding == RAW_RGB:
        return rgb.tobytes(), RAW_RGB, w, h
    import cv2

    ext, params = (".jpg", [cv2.IMWRITE_JPEG_QUALITY, quality]) if encoding == JPEG else (".png", [])
    ok, buf = cv2.imencode(ext, cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), params)
    if not ok:
        raise ValueError("opencv could not encode the frame")
    return buf.tobytes(), encoding, 0, 0


def to_frame(item: Any, encoding: str = JPEG) -> Frame:
    if isinstance(item, Frame):
        return item
    if isinstance(item, tuple) and len(item) == 2:
        t, image = item
    else:
        t, image = time.time(), item
    if isinstance(image, (bytes, bytearray, memoryview)):
        data = bytes(image)
        return Frame(float(t), data, _sniff(data))
    data, enc, w, h = encode_rgb(image, encoding)
    return Frame(float(t), data, enc, w, h)


def nearest_to_grid(items: Iterable[tuple[float, T]], every_s: float | None) -> Iterator[tuple[float, T]]:
    """Of time-ordered `(t, item)` pairs, the one nearest each grid time t0 + k * every_s between
    the first item's time t0 and the last's, each item at most once and in order; all of them
    when `every_s` is falsy. Grid times inside a gap of the stream get no item.

    Real frame times jitter (0.492-0.510 s apart in a 2 fps drive), so a rule like "keep a
    frame once every_s has passed since the last kept one" drifts and skips grid times.
    Deciding a grid time needs the first item after it: one item of lookahead."""
    if not every_s:
        yield from items
        return
    t0: float | None = None
    k = 0  # index of the next grid time to fill
    before: tuple[float, T] | None = None  # the latest item before that grid time, not yet given out
    for t, item in items:
        if t0 is None:
            t0 = t
        grid = t0 + k * every_s
        if t < grid:
            before = (t, item)
            continue
        if before is not None and grid - before[0] < t - grid:
            yield before
            k += 1
        before = None
        if t < t0 + k * every_s:
            before = (t, item)
            continue
        k = int(math.floor((t - t0) / every_s + 1e-9))  # the latest grid time at or before t
        yield t, item
        k += 1


def video_frames(path: str | Path, every_s: float | None = None, start_time: float | None = None,
                 encoding: str = JPEG, fps: float | None = None) -> Iterator[Frame]:
    """Frames of a video file, timestamped `start_time` (default: now) + the container's presentation time.

    `every_s` keeps the frame nearest each multiple of that many seconds (nearest_to_grid); `fps`
    overrides the container's rate."""
    import cv2

    if not Path(path).is_file():
        raise FileNotFoundError(f"{path}: no such file")
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise ValueError(f"{path}: not a video opencv can read")
    t0 = time.time() if start_time is None else float(start_time)

    def decoded() -> Iterator[tuple[float, Any]]:
        i = 0
        while True:
            ok, bgr = cap.read()
            if not ok:
                return
            yield (i / fps if fps else cap.get(cv2.CAP_PROP_POS_MSEC) / 1000.0), bgr
            i += 1

    try:
        for pts, bgr in nearest_to_grid(decoded(), every_s):
            data, enc, w, h = encode_rgb(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), encoding)
            yield Frame(t0 + pts, data, enc, w, h)
    finally:
        cap.release()


def video_frame_count(path: str | Path) -> int | None:
    try:
        import cv2

        cap = cv2.VideoCapture(str(path))
        n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        cap.release()
        return n if n > 0 else None
    except Exception:
        return None


def camera_frames(index: int, every_s: float | None = None, encoding: str = JPEG,
                  max_frames: int | None = None) -> Iterator[Frame]:
    """Live frames of camera `index`, timestamped on capture."""
    import cv2

    cap = cv2.VideoCapture(int(index))
    if not cap.isOpened():
        raise RuntimeError(f"camera {index} cannot be opened")

    def captured() -> Iterator[tuple[float, Any]]:
        while True:
            ok, bgr = cap.read()
            if not ok:
                return
            yield time.time(), bgr

    try:
        for n, (t, bgr) in enumerate(nearest_to_grid(captured(), every_s)):
            if max_frames is not None and n >= max_frames:
                return
            data, enc, w, h = encode_rgb(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), encoding)
            yield Frame(t, data, enc, w, h)
    finally:
        cap.release()


def frames_of(source: Any, every_s: float | None = None, encoding: str = JPEG) -> Iterator[Frame]:
    """Any supported source -> Frames: a path (video file), an int (camera index) or an iterable."""
    if isinstance(source, bool):
        raise TypeError("a frame source cannot be a bool")
    if isinstance(source, int):
        return camera_frames(source, every_s, encoding)
    if isinstance(source, (str, Path)):
        return video_frames(source, every_s, encoding=encoding)
    if isinstance(source, Iterable):
        return (to_frame(item, encoding) for item in source)
    raise TypeError(f"unsupported frame source {type(source).__name__}: a video path, a camera index or an iterable")
