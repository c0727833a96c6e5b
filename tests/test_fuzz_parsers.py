"""Property tests (hypothesis) for the parsers that read untrusted bytes.

* frame decoder (service/images.py): any bytes -> a header and an RGB array matching it, or
  InvalidFrame; never another exception, never a decode past the limits; valid images round-trip.
* bundle manifest (strm/bundle/manifest.py): any JSON -> a BundleManifest or a pydantic ValidationError;
  valid manifests round-trip; a changed field is either still valid or refused, never mangled; the
  upload gate's depth count on the raw bytes equals the parsed depth.
* ListModels page tokens (service/model_pages.py): any text -> a cursor or ValidationFailed.
* NMEA and CSV (strm/data/formats.py): any text -> a Track or a DataFormatError naming the file;
  generated logs round-trip to the values written.

Bounded: a fixed example budget per test, derandomised, no example database.
"""

from __future__ import annotations

import json
import math
import tempfile
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from service import images
from strm.bundle.errors import DataFormatError, InvalidFrame
from strm.bundle.manifest import BundleManifest
from strm.data.formats import read_frames_csv, read_nmea, read_track_csv
from strm.sim.writers import nmea_sentences

FUZZ = settings(max_examples=120, deadline=None, database=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
FEW = settings(FUZZ, max_examples=40)
LIMITS = images.Limits(max_bytes=1 << 20, max_width=256, max_height=256, max_pixels=200 * 200)
_TMP = Path(tempfile.mkdtemp(prefix="strm-fuzz-"))


def _file(name: str, data: bytes) -> Path:
    p = _TMP / name
    p.write_bytes(data)
    return p


# ----------------------------------------------------------------------------- frames


def _encode(rgb: np.ndarray, fmt: str) -> bytes:
    ok, buf = cv2.imencode(".png" if fmt == images.PNG else ".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    assert ok
    return buf.tobytes()


rgb_images = st.tuples(st.integers(1, 40), st.integers(1, 40), st.integers(0, 2**32 - 1)).map(
    lambda a: np.random.default_rng(a[2]).integers(0, 256, (a[0], a[1], 3), dtype=np.uint8))


def decode_or_refuse(data: bytes, encoding=None, width=0, height=0):
    """The decoder's contract: (header, array) or InvalidFrame."""
    try:
        header = images.probe(data, encoding, LIMITS, width, height)
    except InvalidFrame as exc:
        assert str(exc)
        return None
    assert 0 < header.width <= LIMITS.max_width and 0 < header.height <= LIMITS.max_height
    assert header.width * header.height <= LIMITS.max_pixels
    try:
        rgb = images.decode(data, header)
    except InvalidFrame as exc:
        assert str(exc)
        return None
    assert rgb.dtype == np.uint8 and rgb.shape == (header.height, header.width, 3)
    return header, rgb


@FUZZ
@given(st.binary(max_size=2048), st.sampled_from([None, images.JPEG, images.PNG, images.RAW_RGB]),
       st.integers(-2, 300), st.integers(-2, 300))
def test_any_bytes_decode_or_invalid_frame(data, encoding, width, height):
    decode_or_refuse(data, encoding, width, height)


@FUZZ
@given(rgb_images, st.sampled_from([images.PNG, images.JPEG]), st.data())
def test_valid_images_round_trip_and_their_mutations_never_crash(rgb, fmt, data):
    blob = _encode(rgb, fmt)
    header, out = decode_or_refuse(blob)
    assert (header.encoding, header.width, header.height) == (fmt, rgb.shape[1], rgb.shape[0])
    if fmt == images.PNG:
        assert np.array_equal(out, rgb)  # lossless
    # truncations, flipped bytes and spliced garbage: a frame or InvalidFrame, nothing else
    cut = data.draw(st.integers(0, len(blob)))
    decode_or_refuse(blob[:cut])
    mutated = bytearray(blob)
    for _ in range(data.draw(st.integers(1, 8))):
        i = data.draw(st.integers(0, len(mutated) - 1))
        mutated[i] = data.draw(st.integers(0, 255))
    decode_or_refuse(bytes(mutated))
    decode_or_refuse(blob[:cut] + data.draw(st.binary(max_size=64)) + blob[cut:])


@FUZZ
@given(st.integers(1, 65535), st.integers(1, 65535), st.sampled_from([images.PNG, images.JPEG]))
def test_declared_size_past_the_limits_is_refused_before_decoding(width, height, fmt):
    assume(width > LIMITS.max_width or height > LIMITS.max_height or width * height > LIMITS.max_pixels)
    blob = _encode(np.zeros((8, 8, 3), np.uint8), fmt)
    if fmt == images.PNG:  # rewrite IHDR width/height (the CRC goes stale: it must not matter, we refuse first)
        blob = blob[:16] + width.to_bytes(4, "big") + height.to_bytes(4, "big") + blob[24:]
    else:  # rewrite the SOF0 frame header
        i = blob.index(b"\xff\xc0")
        blob = blob[: i + 5] + height.to_bytes(2, "big") + width.to_bytes(2, "big") + blob[i + 9:]
    with pytest.raises(InvalidFrame, match=f"{width}x{height}"):
        images.probe(blob, None, LIMITS)


@FUZZ
@given(st.integers(1, 64), st.integers(1, 64), st.integers(-3, 3))
def test_raw_rgb_needs_exactly_w_h_3_bytes(width, height, delta):
    n = width * height * 3 + delta
    assume(n > 0)
    data = bytes(range(256)) * (n // 256) + bytes(range(n % 256))
    got = decode_or_refuse(data, images.RAW_RGB, width, height)
    assert (got is not None) == (delta == 0 and width * height <= LIMITS.max_pixels)


# ----------------------------------------------------------------------------- manifest

H = "ab" * 32
BOX = {"min_lat": 48.0, "min_lon": 11.0, "max_lat": 48.1, "max_lon": 11.1}
VALID = {
    "name": "munich-west", "version": 3, "arch": "transformer", "region_bbox": BOX, "norm_bbox": BOX,
    "fpp": {"height": 128, "width": 128}, "gmp": {"height": 32, "width": 32, "meters_per_pixel": 2.0},
    "seq_len": 24, "frame_interval_s": 10.0, "latent_dim": 1000,
    "files": {"encoder.onnx": H, "head.onnx": H, "decoder.onnx": H},
}
json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-2**63, 2**63) | st.floats(allow_nan=False) | st.text(max_size=20),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=12), inner, max_size=4),
    max_leaves=12)


def parse_or_refuse(raw: bytes | str):
    try:
        m = BundleManifest.model_validate_json(raw)
    except ValidationError as exc:
        assert exc.errors() and str(exc)
        return None
    # whatever parses is a usable manifest: the invariants the registry relies on hold
    assert m.region_bbox.min_lat < m.region_bbox.max_lat and m.norm_bbox.min_lon < m.norm_bbox.max_lon
    assert {"encoder.onnx", "head.onnx", "decoder.onnx"} <= set(m.files)
    assert all("/" not in f and "\\" not in f and not f.startswith(".") for f in m.files)
    assert m.ref == f"{m.name}@{m.version}" and m.version >= 1 and m.seq_len >= 1
    return m


@FUZZ
@given(st.binary(max_size=512) | json_values.map(json.dumps))
def test_any_json_is_a_manifest_or_a_validation_error(raw):
    parse_or_refuse(raw)


@FUZZ
@given(st.sampled_from(sorted(VALID)), json_values)
def test_a_changed_field_is_valid_or_refused(key, value):
    m = parse_or_refuse(json.dumps({**VALID, key: value}))
    if m is not None:  # accepted: it must still round-trip exactly
        assert BundleManifest.model_validate_json(m.model_dump_json()) == m


@FUZZ
@given(st.text(max_size=70), st.integers(-5, 2**40), st.dictionaries(st.text(max_size=20), st.text(max_size=70), max_size=5))
def test_names_versions_and_file_lists(name, version, extra_files):
    m = parse_or_refuse(json.dumps({**VALID, "name": name, "version": version, "files": {**VALID["files"], **extra_files}}))
    if m is not None:
        assert m.name == name and m.version == version
        assert BundleManifest.model_validate_json(m.model_dump_json()) == m


def true_depth(value) -> int:
    if isinstance(value, dict):
        return 1 + max((true_depth(v) for v in value.values()), default=0)
    if isinstance(value, list):
        return 1 + max((true_depth(v) for v in value), default=0)
    return 0


@FUZZ
@given(json_values, st.integers(0, 200))
def test_manifest_depth_is_counted_exactly_on_the_bytes(value, wrap):
    """json_depth (the upload gate's check before any parser recurses) agrees with the parsed depth,
    strings full of brackets and quotes included, however deep the value is wrapped."""
    from model_registry.validate import json_depth

    raw = ("[" * wrap + json.dumps(value) + "]" * wrap).encode()
    assert json_depth(raw) == true_depth(value) + wrap


@FUZZ
@given(st.binary(max_size=600) | json_values.map(json.dumps).map(str.encode))
def test_manifest_bounds_any_bytes_is_a_reason_or_none(raw):
    from model_registry.validate import UploadLimits, check_manifest, manifest_bounds_problem

    problem = manifest_bounds_problem(raw, UploadLimits(max_manifest_bytes=400, max_manifest_depth=3))
    assert problem is None or "max_manifest" in problem
    if problem is None:
        check_manifest(raw)  # a reason list or a manifest, never an exception


@FUZZ
@given(st.text(max_size=80) | st.binary(max_size=60).map(lambda b: __import__("base64").urlsafe_b64encode(b).decode()))
def test_any_page_token_is_a_cursor_or_a_validation_error(token):
    from model_registry.errors import ValidationFailed
    from service.model_pages import decode_token, encode_token

    try:
        name, version = decode_token(token)
    except ValidationFailed as exc:
        assert "page_token" in str(exc)
        return
    assert decode_token(encode_token(name, version)) == (name, version)


@FUZZ
@given(st.text(max_size=70), st.integers(-2**63, 2**63))
def test_page_tokens_round_trip(name, version):
    from service.model_pages import decode_token, encode_token

    assert decode_token(encode_token(name, version)) == (name, version)


# ----------------------------------------------------------------------------- CSV


def read_or_refuse(reader, path: Path):
    try:
        return reader(path)
    except DataFormatError as exc:
        assert exc.path == str(path) and str(exc).startswith(str(path))
        return None


csv_text = st.lists(st.lists(st.sampled_from(["", " ", "1", "-3.5", "1e308", "1e999", "nan", "inf", "abc", "48.1",
                                              "11.2", "0", "\"", "a,b", "\x00", "é"]) | st.text(max_size=6),
                             max_size=7).map(",".join), max_size=8).map("\n".join)


@FUZZ
@given(st.sampled_from(["t_unix_s,lat,lon,h_acc_m", "t_unix_s,lat,lon,h_acc_m,alt_m,heading_deg", "lat,lon", ""]),
       csv_text | st.text(max_size=200))
def test_track_csv_any_text_is_a_track_or_a_data_format_error(header, body):
    path = _file("track.csv", (header + "\n" + body).encode("utf-8", "surrogatepass"))
    tr = read_or_refuse(read_track_csv, path)
    if tr is not None:
        assert len(tr) >= 1 and np.all(np.diff(tr.t) > 0) and np.all(np.isfinite(tr.t))
        assert np.all(np.abs(tr.lat) <= 90) and np.all(np.abs(tr.lon) <= 180) and np.all(tr.h_acc >= 0)


@FUZZ
@given(st.binary(max_size=300))
def test_csv_parsers_any_bytes(data):
    read_or_refuse(read_track_csv, _file("bytes.csv", b"t_unix_s,lat,lon,h_acc_m\n" + data))
    read_or_refuse(read_frames_csv, _file("frames.csv", b"frame_index,t_unix_s\n" + data))


fixes = st.lists(st.tuples(st.floats(0.001, 1000), st.floats(-90, 90), st.floats(-180, 180), st.floats(0, 1e4)),
                 min_size=1, max_size=20)


@FUZZ
@given(fixes, st.floats(0, 2e9))
def test_track_csv_round_trip(rows, t0):
    t = t0 + np.cumsum([r[0] for r in rows])
    assume(np.all(np.diff(np.round(t, 6)) > 0))
    text = "t_unix_s,lat,lon,h_acc_m\n" + "".join(f"{ti:.6f},{r[1]!r},{r[2]!r},{r[3]!r}\n" for ti, r in zip(t, rows))
    tr = read_track_csv(_file("rt.csv", text.encode()))
    assert np.allclose(tr.t, t, atol=1e-6, rtol=0)
    assert tr.lat.tolist() == [r[1] for r in rows] and tr.lon.tolist() == [r[2] for r in rows]
    assert tr.h_acc.tolist() == [r[3] for r in rows] and np.all(np.isnan(tr.alt))


# ----------------------------------------------------------------------------- NMEA

sentence_like = st.sampled_from([
    "$GNGGA,", "$GNRMC,", "$GNGST,", "$GPGSV,", "*", ",", "A", "V", "N", "S", "E", "W", "4", "0", "4807.038",
    "01131.000", "123519.00", "230394", "", "\r", "$", "!", "9" * 12, ".", "-", "ü",
]).map(str) | st.text(max_size=4)


@st.composite
def nmea_logs(draw):
    """Valid epochs, some lines corrupted, some garbage lines spliced in."""
    n = draw(st.integers(0, 6))
    t0 = draw(st.floats(1e9, 2e9))
    lines = []
    for i in range(n):
        lines += nmea_sentences(t0 + i, draw(st.floats(-89, 89)), draw(st.floats(-179, 179)), draw(st.floats(0, 50)),
                                draw(st.floats(-100, 5000)), draw(st.floats(0, 359)), draw(st.floats(0, 60)))
    for _ in range(draw(st.integers(0, 4))):
        if lines and draw(st.booleans()):
            k = draw(st.integers(0, len(lines) - 1))
            j = draw(st.integers(0, len(lines[k])))
            lines[k] = lines[k][:j] + draw(sentence_like) + lines[k][j + 1:]
        else:
            lines.insert(draw(st.integers(0, len(lines))), "".join(draw(st.lists(sentence_like, max_size=12))))
    return "\r\n".join(lines)


@FUZZ
@given(nmea_logs() | st.text(max_size=300))
def test_nmea_any_text_is_a_track_or_a_data_format_error(text):
    path = _file("log.nmea", text.encode("utf-8", "surrogatepass"))
    got = read_or_refuse(read_nmea, path)
    if got is not None:
        tr, summary = got
        assert len(tr) == summary.epochs >= 1 and np.all(np.diff(tr.t) > 0)
        assert np.all(np.abs(tr.lat) <= 90) and np.all(np.abs(tr.lon) <= 180) and np.all(tr.h_acc >= 0)


@FUZZ
@given(st.binary(max_size=400))
def test_nmea_any_bytes(data):
    read_or_refuse(read_nmea, _file("bytes.nmea", data))


@FEW
@given(st.lists(st.tuples(st.floats(-89, 89), st.floats(-179, 179), st.floats(0.01, 50)), min_size=1, max_size=8),
       st.floats(1e9, 2e9))
def test_nmea_round_trip(epochs, t0):
    t0 = math.floor(t0)
    lines = [s for i, (la, lo, h) in enumerate(epochs) for s in nmea_sentences(t0 + i, la, lo, h, 10.0, 90.0, 5.0)]
    tr, summary = read_nmea(_file("rt.nmea", "\r\n".join(lines).encode()))
    assert summary.epochs == len(epochs) and not summary.checksum_error_lines and not summary.unparsable_lines
    assert np.allclose(tr.t, t0 + np.arange(len(epochs)), atol=0.011)
    assert np.allclose(tr.lat, [e[0] for e in epochs], atol=1e-7) and np.allclose(tr.lon, [e[1] for e in epochs], atol=1e-7)
    assert np.allclose(tr.h_acc, [e[2] for e in epochs], atol=0.01)
