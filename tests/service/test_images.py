"""Unit tests of service/images.py: header probes, the limits checked before a decode, reduced JPEG decodes."""

from __future__ import annotations

import struct

import cv2
import numpy as np
import pytest

from service import images
from service_support import drive_frames, jpeg, png, png_bomb
from strm.bundle.errors import InvalidFrame

LIMITS = images.Limits(max_bytes=1 << 20, max_width=1024, max_height=1024, max_pixels=1024 * 768)


# ----------------------------------------------------------------------------- images


def test_probe_reads_dimensions_from_headers():
    rgb = drive_frames(1, size=(40, 56))[0]
    for data, enc in ((jpeg(rgb), images.JPEG), (png(rgb), images.PNG)):
        h = images.probe(data, None, LIMITS)
        assert (h.encoding, h.width, h.height) == (enc, 56, 40)
        out = images.decode(data, h)
        assert out.shape == (40, 56, 3) and out.dtype == np.uint8
    assert np.array_equal(images.decode(png(rgb), images.probe(png(rgb), None, LIMITS)), rgb)  # PNG is lossless, RGB order kept
    lossy = images.decode(jpeg(rgb), images.probe(jpeg(rgb), None, LIMITS)).astype(int)
    assert np.abs(lossy - rgb).mean() < 0.5 * np.abs(lossy[..., ::-1] - rgb).mean()  # JPEG: RGB order kept too


def test_a_large_jpeg_is_decoded_reduced_to_what_the_model_and_view_need_and_keeps_its_pixels():
    from service.decoding import decoded_bytes, prepare

    rng = np.random.default_rng(3)
    rgb = cv2.resize(rng.integers(0, 256, (96, 128, 3), dtype=np.uint8), (2048, 1536), interpolation=cv2.INTER_CUBIC)
    data = jpeg(rgb)
    header = images.probe(data, None, images.Limits())
    # Twice the model's input and the 192 px view is all a decode must keep: 2048x1536 -> 1/4 (512x384).
    assert images.jpeg_reduction(header, (192, 192)) == 4
    assert images.decode(data, header, (192, 192)).shape == (384, 512, 3)
    assert decoded_bytes(header, (64, 64)) == 512 * 384 * 3 < decoded_bytes(header)
    # Nothing smaller than twice what is needed, PNG never: those decode whole.
    assert images.jpeg_reduction(header, (600, 600)) == 1
    assert images.jpeg_reduction(images.FrameHeader(images.PNG, 2048, 1536), (64, 64)) == 1
    # The model's input is the full decode's box average within a grey level.
    reduced, view = prepare(data, header, (64, 64))
    whole = cv2.resize(images.decode(data, header), (64, 64), interpolation=cv2.INTER_AREA)
    assert reduced.shape == (64, 64, 3) and max(view.shape[:2]) == 192
    assert np.abs(reduced.astype(int) - whole).max() <= 2 and np.abs(reduced.astype(int) - whole).mean() < 0.5


def test_decompression_bomb_is_refused_from_the_header():
    bomb = png_bomb(30000, 30000)
    assert len(bomb) < 2000
    with pytest.raises(InvalidFrame, match="30000x30000"):
        images.probe(bomb, None, LIMITS)
    # a JPEG whose SOF claims 20000 x 20000
    data = bytearray(jpeg(drive_frames(1, size=(16, 16))[0]))
    i = next(i for i in range(2, len(data) - 9) if data[i] == 0xFF and data[i + 1] in (0xC0, 0xC2))
    struct.pack_into(">HH", data, i + 5, 20000, 20000)
    with pytest.raises(InvalidFrame, match="20000x20000"):
        images.probe(bytes(data), None, LIMITS)


@pytest.mark.parametrize("data,match", [
    (b"", "zero bytes"),
    (b"\xff\xd8\xff\xe0garbage", "corrupt JPEG"),
    (b"hello world", "neither JPEG nor PNG"),
    (b"\x89PNG\r\n\x1a\n\x00\x00", "corrupt PNG"),
])
def test_bad_bytes(data, match):
    with pytest.raises(InvalidFrame, match=match):
        images.probe(data, None, LIMITS)


def test_corrupt_body_fails_at_decode_and_oversize_at_probe():
    good = jpeg(drive_frames(1, size=(32, 32))[0])
    broken = good[:40] + b"\x00" * (len(good) - 40)
    with pytest.raises(InvalidFrame):
        images.decode(broken, images.probe(broken, None, LIMITS))
    with pytest.raises(InvalidFrame, match="limit"):
        images.probe(b"\xff\xd8\xff" + b"\x00" * (2 << 20), None, LIMITS)


def test_raw_rgb_needs_matching_shape():
    rgb = drive_frames(1, size=(8, 10))[0]
    h = images.probe(rgb.tobytes(), images.RAW_RGB, LIMITS, width=10, height=8)
    assert np.array_equal(images.decode(rgb.tobytes(), h), rgb)
    with pytest.raises(InvalidFrame, match="needs 240 bytes"):
        images.probe(rgb.tobytes()[:-3], images.RAW_RGB, LIMITS, width=10, height=8)
    with pytest.raises(InvalidFrame, match="width and height"):
        images.probe(rgb.tobytes(), images.RAW_RGB, LIMITS)
