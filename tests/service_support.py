"""Helpers for the service tests: tiny bundles, a synthetic drive, real server processes.

Servers are real `strm serve` processes (service.testing.LiveServer) on loopback ports they pick
themselves (port 0) and report through a port file; readiness is /readyz, never a sleep. The
fixtures that start them, and stop them whatever happens, are in conftest.py.
"""

from __future__ import annotations

import hashlib
import json
import sys
import uuid
from pathlib import Path

import cv2
import numpy as np

from service.testing import LiveKeys, LiveServer
from strm.bundle.testing import drive_frames, jpeg  # noqa: F401  (the suite's synthetic drive)
from strm.bundle.testing import pack_bundle as pack  # noqa: F401  (re-exported: the suite's bundle packer)

REPO = Path(__file__).resolve().parents[1]
ADMIN_KEY = "test-admin-key-" + uuid.uuid4().hex[:8]
CLIENT_KEY = "test-client-key-" + uuid.uuid4().hex[:8]
OTHER_KEY = "test-other-key-" + uuid.uuid4().hex[:8]  # a second tenant: must never see CLIENT_KEY's sessions
KEYS = LiveKeys(ADMIN_KEY, CLIENT_KEY, OTHER_KEY)  # principals admin, client, other
API_KEYS = KEYS.settings_json()
SERVE = [sys.executable, "-m", "strm_cli", "serve"]  # the suite's servers are real `strm serve` processes
ADMIN = (("authorization", f"Bearer {ADMIN_KEY}"),)
CLIENT = (("authorization", f"Bearer {CLIENT_KEY}"),)
OTHER = (("authorization", f"Bearer {OTHER_KEY}"),)

# Two adjacent regions (west | east) and the normalisation box they share.
WEST = (48.00, 11.00, 48.02, 11.02)
EAST = (48.00, 11.02, 48.02, 11.04)
TINY = dict(frame_interval_s=1.0, seq_len=4)


def make_bundle(out: Path, name: str, norm_bbox, region_bbox, seed: int = 0, version: int = 1, **overrides) -> Path:
    from strm.export.testing import make_tiny_bundle

    return make_tiny_bundle(out, name=name, version=version, norm_bbox=norm_bbox, region_bbox=region_bbox, seed=seed,
                            **{**TINY, **overrides})


def png(rgb: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    assert ok
    return buf.tobytes()


def png_bomb(width: int = 30000, height: int = 30000) -> bytes:
    """A tiny PNG whose header claims a huge image (the IHDR alone is checked)."""
    import struct
    import zlib

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\x00" * 1024)) + chunk(b"IEND", b"")


class Server(LiveServer):
    """A `strm serve` process (service.testing.LiveServer) with the suite's keys and one OpenMP thread.
    `env` overrides STRM_* settings."""

    def __init__(self, workdir: Path, registry_root: Path, env: dict | None = None, name: str = "srv"):
        super().__init__(workdir, registry_root, env={"OMP_NUM_THREADS": "1", **(env or {})}, keys=KEYS, name=name,
                         command=SERVE, cwd=REPO)


def grpc_stubs(target: str):
    import grpc

    from strm_protos import localizer_pb2_grpc, model_registry_pb2_grpc

    channel = grpc.insecure_channel(target, options=[("grpc.max_receive_message_length", 64 << 20),
                                                     ("grpc.max_send_message_length", 64 << 20)])
    return channel, localizer_pb2_grpc.LocalizerStub(channel), model_registry_pb2_grpc.ModelRegistryStub(channel)


def upload_grpc(registry_stub, blob: bytes, aliases=(), metadata=ADMIN, chunk: int = 64 << 10):
    from strm_protos import model_registry_pb2 as rpb

    def gen():
        yield rpb.UploadModelRequest(metadata=rpb.UploadModelMetadata(aliases=list(aliases)))
        for i in range(0, len(blob), chunk):
            yield rpb.UploadModelRequest(chunk=blob[i: i + chunk])

    return registry_stub.UploadModel(gen(), metadata=metadata, timeout=60)


def frame_msg(data: bytes, t: float, seq: int, **kw):
    from google.protobuf import timestamp_pb2

    from strm_protos import localizer_pb2 as lpb

    sec = int(t)
    return lpb.Frame(data=data, capture_time=timestamp_pb2.Timestamp(seconds=sec, nanos=int(round((t - sec) * 1e9))),
                     sequence=seq, **kw)


def offline_fixes(bundle: Path, frames) -> np.ndarray:
    """(lat, lon) of each (t, jpeg bytes) frame streamed offline through strm.runtime: what a
    served stream must equal."""
    from strm.runtime import Runtime, StreamLocalizer

    localizer = StreamLocalizer(Runtime(bundle))
    fixes = []
    for t, data in frames:
        rgb = cv2.cvtColor(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        fixes.append(localizer.push_frame(t, rgb))
    return np.array([[f.lat, f.lon] for f in fixes])


# ----------------------------------------------------------------------------- non-finite numbers


def strict_json(text: str):
    """JSON as the standard has it: NaN, Infinity and -Infinity are refused."""
    def refuse(name):
        raise AssertionError(f"non-standard JSON constant {name} in a response")
    return json.loads(text, parse_constant=refuse)


def poison_encoder(bundle: Path, value: float, threshold: float = 0.9) -> Path:
    """The bundle's encoder, plus `value` on the mu of each bright frame (mean input above threshold):
    finite on zeros and on random frames, so it passes the upload checks, but not on such real frames.
    NaN poisons the encoder's own output; 3e38 is finite but makes the head's LayerNorm overflow."""
    import onnx
    from onnx import helper, numpy_helper

    path = bundle / "encoder.onnx"
    model = onnx.load(path)
    graph = model.graph
    for node in graph.node:
        node.output[:] = ["mu_raw" if o == "mu" else o for o in node.output]
    graph.initializer.extend([numpy_helper.from_array(np.array(threshold, np.float32), "bright"),
                              numpy_helper.from_array(np.array(value, np.float32), "poison"),
                              numpy_helper.from_array(np.array(0.0, np.float32), "nothing"),
                              numpy_helper.from_array(np.array([1], np.int64), "one_axis")])
    # Per frame of the batch: (N, 3, h, w) -> (N, 1) means.
    graph.node.extend([helper.make_node("ReduceMean", ["fpp"], ["mean_n"], axes=[1, 2, 3], keepdims=0),
                       helper.make_node("Unsqueeze", ["mean_n", "one_axis"], ["mean"]),
                       helper.make_node("Greater", ["mean", "bright"], ["is_bright"]),
                       helper.make_node("Where", ["is_bright", "poison", "nothing"], ["extra"]),
                       helper.make_node("Add", ["mu_raw", "extra"], ["mu"])])
    onnx.checker.check_model(model)
    onnx.save(model, path)
    manifest = json.loads((bundle / "manifest.json").read_text())
    manifest["files"]["encoder.onnx"] = hashlib.sha256(path.read_bytes()).hexdigest()
    (bundle / "manifest.json").write_text(json.dumps(manifest, indent=2))
    return bundle


def bright(rgb: np.ndarray) -> np.ndarray:
    """The frame washed out to near white: what poison_encoder's graphs turn non-finite."""
    return np.clip(rgb.astype(np.int16) // 8 + 240, 0, 255).astype(np.uint8)
