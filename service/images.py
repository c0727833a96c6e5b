"""Frame decoding with limits, GMP encoding. No filesystem access: bytes in, arrays out.

`probe()` reads the width and height from the JPEG/PNG header *before* anything is decoded,
so a small file that claims a huge image (a decompression bomb) is refused without
allocating it. `decode()` then decodes and checks the result matches the header.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import Final

import cv2
import numpy as np

from strm.bundle.errors import InvalidFrame

JPEG: Final = "jpeg"
PNG: Final = "png"
RAW_RGB: Final = "raw_rgb"
_PNG_SIG = b"\x89PNG\r\n\x1a\n"
# SOF markers that carry the frame size (C4 = DHT, C8 = JPG extension, CC = DAC are not SOFs).
_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


@dataclass(frozen=True)
class Limits:
    max_bytes: int = 8 << 20
    max_width: int = 4096
    max_height: int = 4096
    max_pixels: int = 4096 * 3072


@dataclass(frozen=True)
class FrameHeader:
    encoding: str
    width: int
    height: int


def sniff(data: bytes) -> str:
    if data[:3] == b"\xff\xd8\xff":
        return JPEG
    if data[:8] == _PNG_SIG:
        return PNG
    raise InvalidFrame("frame bytes are neither JPEG nor PNG (set the encoding for raw RGB)")


def _jpeg_size(data: bytes) -> tuple[int, int]:
    if data[:2] != b"\xff\xd8":
        raise InvalidFrame("not a JPEG: no SOI marker")
    i, n = 2, len(data)
    while i < n:
        if data[i] != 0xFF:
            raise InvalidFrame(f"corrupt JPEG: expected a marker at byte {i}")
        while i < n and data[i] == 0xFF:  # fill bytes
            i += 1
        if i >= n:
            break
        marker = data[i]
        i += 1
        if marker == 0x01 or 0xD0 <= marker <= 0xD8:
            continue  # stand-alone markers
        if marker in (0xD9, 0xDA):
            raise InvalidFrame("corrupt JPEG: no frame header (SOF) before the image data")
        if i + 2 > n:
            break
        (length,) = struct.unpack_from(">H", data, i)
        if length < 2:
            raise InvalidFrame("corrupt JPEG: bad segment length")
        if marker in _SOF:
            if i + 7 > n:
                break
            height, width = struct.unpack_from(">HH", data, i + 3)
            return width, height
        i += length
    raise InvalidFrame("corrupt JPEG: truncated before the frame header")


def _png_size(data: bytes) -> tuple[int, int]:
    if len(data) < 24 or data[12:16] != b"IHDR":
        raise InvalidFrame("corrupt PNG: no IHDR chunk")
    width, height = struct.unpack_from(">II", data, 16)
    return width, height


def probe(data: bytes, encoding: str | None, limits: Limits, width: int = 0, height: int = 0) -> FrameHeader:
    """Check size and header-declared dimensions; decodes nothing."""
    if not data:
        raise InvalidFrame("empty frame (zero bytes)")
    if len(data) > limits.max_bytes:
        raise InvalidFrame(f"frame is {len(data)} bytes, the limit is {limits.max_bytes}")
    encoding = encoding or sniff(data)
    if encoding == JPEG:
        width, height = _jpeg_size(data)
    elif encoding == PNG:
        if data[:8] != _PNG_SIG:
            raise InvalidFrame("not a PNG: bad signature")
        width, height = _png_size(data)
    elif encoding == RAW_RGB:
        if width <= 0 or height <= 0:
            raise InvalidFrame("raw RGB frames need width and height")
    else:
        raise InvalidFrame(f"unknown image encoding {encoding!r}")
    if width <= 0 or height <= 0:
        raise InvalidFrame(f"image declares {width}x{height} pixels")
    if width > limits.max_width or height > limits.max_height or width * height > limits.max_pixels:
        raise InvalidFrame(
            f"image is {width}x{height}; the limits are {limits.max_width}x{limits.max_height} "
            f"and {limits.max_pixels} pixels"
        )
    if encoding == RAW_RGB and len(data) != width * height * 3:
        raise InvalidFrame(f"raw RGB {width}x{height} needs {width * height * 3} bytes, got {len(data)}")
    return FrameHeader(encoding, width, height)


# libjpeg decodes at 1/2, 1/4 or 1/8 of the size by its DCT, for a fraction of the cost of the whole
# image and of the resize after it. Only where the reduced image keeps twice the size that is needed, so
# that what is resized to the model's input afterwards is the same box average within a grey level.
_JPEG_REDUCED = {2: cv2.IMREAD_REDUCED_GRAYSCALE_2, 4: cv2.IMREAD_REDUCED_GRAYSCALE_4, 8: cv2.IMREAD_REDUCED_GRAYSCALE_8}


def jpeg_reduction(header: FrameHeader, at_least: tuple[int, int] | None) -> int:
    """The largest factor (1, 2, 4 or 8) a JPEG can be decoded smaller by and keep 2 x `at_least` (w, h)."""
    if header.encoding != JPEG or at_least is None:
        return 1
    w, h = at_least
    for factor in (8, 4, 2):
        if header.width // factor >= 2 * w and header.height // factor >= 2 * h:
            return factor
    return 1


def decoded_shape(header: FrameHeader, at_least: tuple[int, int] | None = None) -> tuple[int, int]:
    """(height, width) that decode() gives for this header and `at_least`."""
    f = jpeg_reduction(header, at_least)
    return -(-header.height // f), -(-header.width // f)


def decode(data: bytes, header: FrameHeader, at_least: tuple[int, int] | None = None) -> np.ndarray:
    """-> (H, W, 3) uint8 RGB, after probe(). With `at_least` (w, h), a large JPEG comes out reduced
    (decoded_shape) but never below twice that size."""
    if header.encoding == RAW_RGB:
        return np.frombuffer(data, dtype=np.uint8).reshape(header.height, header.width, 3)
    factor = jpeg_reduction(header, at_least)
    flags = cv2.IMREAD_COLOR_RGB | (_JPEG_REDUCED[factor] if factor > 1 else 0)  # no BGR pass to undo
    rgb = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), flags)
    if rgb is None:
        raise InvalidFrame(f"corrupt {header.encoding.upper()}: the image data cannot be decoded")
    if rgb.shape[:2] != decoded_shape(header, at_least):
        raise InvalidFrame(f"decoded {rgb.shape[1]}x{rgb.shape[0]} but the header says {header.width}x{header.height}")
    return rgb


def encode(rgb: np.ndarray, fmt: str = PNG, jpeg_quality: int = 90) -> bytes:
    """(H, W, 3) uint8 RGB -> PNG or JPEG bytes."""
    bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
    if fmt == JPEG:
        ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
    else:
        ok, buf = cv2.imencode(".png", bgr, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    if not ok:  # pragma: no cover - opencv only fails on invalid input
        raise RuntimeError("opencv could not encode the image")
    return buf.tobytes()


def shrink(rgb: np.ndarray, max_side: int) -> np.ndarray:
    """Downscale so the longer side is at most max_side (the recent-frames buffer for handoff)."""
    h, w = rgb.shape[:2]
    scale = max_side / max(h, w)
    if scale >= 1.0:
        return rgb
    return cv2.resize(rgb, (max(1, round(w * scale)), max(1, round(h * scale))), interpolation=cv2.INTER_AREA)
