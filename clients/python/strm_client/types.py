"""Typed results: plain frozen dataclasses, built from gRPC messages or REST JSON alike."""

from __future__ import annotations

import base64
import json
from dataclasses import dataclass, field
from datetime import timezone
from typing import Any

# google.rpc.Code, name -> number: the vocabulary both transports speak. gRPC carries it as the
# call's status and as each FrameStatus.code; REST as `rpc` / `rpc_code` in every per-frame status
# and error body, beside the HTTP status (the service's one error table, service.errors.ERROR_CODES,
# gives both for each error). A FrameResult's `code` and a RestError's `code` are such numbers.
RPC_CODES: dict[str, int] = {
    "OK": 0, "CANCELLED": 1, "UNKNOWN": 2, "INVALID_ARGUMENT": 3, "DEADLINE_EXCEEDED": 4, "NOT_FOUND": 5,
    "ALREADY_EXISTS": 6, "PERMISSION_DENIED": 7, "RESOURCE_EXHAUSTED": 8, "FAILED_PRECONDITION": 9, "ABORTED": 10,
    "OUT_OF_RANGE": 11, "UNIMPLEMENTED": 12, "INTERNAL": 13, "UNAVAILABLE": 14, "DATA_LOSS": 15, "UNAUTHENTICATED": 16,
}
RPC_NAMES: dict[int, str] = {v: k for k, v in RPC_CODES.items()}
OK, INVALID_ARGUMENT, NOT_FOUND, ABORTED, RESOURCE_EXHAUSTED, FAILED_PRECONDITION, UNAVAILABLE = 0, 3, 5, 10, 8, 9, 14

# Only for an answer that names no rpc code (a server older than the rpc fields, or a proxy's own
# error page): the usual correspondence of HTTP statuses to google.rpc codes. It is a guess: one
# HTTP status stands for several codes (409 is ABORTED, ALREADY_EXISTS or FAILED_PRECONDITION,
# 503 UNAVAILABLE or RESOURCE_EXHAUSTED), which is why the server's own rpc code always wins.
_HTTP_GUESS = {400: 3, 401: 16, 403: 7, 404: 5, 405: 12, 408: 4, 409: 10, 412: 9, 413: 3, 415: 3, 416: 11, 422: 3,
               429: 8, 499: 1, 500: 13, 501: 12, 502: 14, 503: 14, 504: 4, 507: 8}


def rpc_code_from_http(http: int) -> int:
    """The google.rpc code an HTTP status most likely stands for (UNKNOWN where none is usual)."""
    if 200 <= http < 300:
        return OK
    return _HTTP_GUESS.get(http, RPC_CODES["UNKNOWN"])


def rpc_code_of(status: Any, http: int | None = None) -> int:
    """The google.rpc code of a REST per-frame status or error body: the server's `rpc_code`, else its
    `rpc` (the code's name), else a guess from the HTTP status (`http`, else the status's own `code`).
    No status at all is OK."""
    if not isinstance(status, dict):
        return OK if http is None else rpc_code_from_http(http)
    code = status.get("rpc_code")
    if isinstance(code, int) and not isinstance(code, bool) and code in RPC_NAMES:
        return code
    name = status.get("rpc")
    if isinstance(name, str) and name.upper() in RPC_CODES:
        return RPC_CODES[name.upper()]
    if http is None:
        http = status.get("code")
    if isinstance(http, int) and not isinstance(http, bool):
        return rpc_code_from_http(http)
    return OK


def code_of(exc: BaseException) -> int | None:
    """The google.rpc code of an error the client raised, whichever transport: a grpc.RpcError's
    status, a RestError's (the server's rpc code), a StreamError's; None for any other error."""
    code = getattr(exc, "code", None)
    if callable(code):  # grpc.RpcError (grpc.Call): code() is a grpc.StatusCode
        try:
            value = code()
        except Exception:  # pragma: no cover - an RpcError without a status
            return None
        value = getattr(value, "value", value)
        return value[0] if isinstance(value, tuple) else None
    if isinstance(code, str):  # StreamError: the code's name
        return RPC_CODES.get(code)
    if isinstance(code, int) and not isinstance(code, bool):
        return code
    return None


@dataclass(frozen=True)
class Fix:
    lat: float
    lon: float
    horizontal_accuracy_m: float
    normalized: tuple[float, float] = (float("nan"), float("nan"))
    # The model's tracker has not found itself yet (or lost the track): a best guess, whose radius covers it.
    lost: bool = False


@dataclass(frozen=True)
class GmpImage:
    """The reconstructed satellite view at the fix (encoded PNG or JPEG bytes)."""

    data: bytes
    format: str  # "png" | "jpeg"
    width: int
    height: int
    meters_per_pixel: float

    def to_rgb(self):
        """Decoded uint8 RGB array (needs opencv)."""
        import cv2
        import numpy as np

        bgr = cv2.imdecode(np.frombuffer(self.data, np.uint8), cv2.IMREAD_COLOR)
        if bgr is None:
            raise ValueError(f"the GMP image ({self.format}, {len(self.data)} bytes) does not decode")
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


@dataclass(frozen=True)
class Handoff:
    from_model: str
    to_model: str
    reencoded_frames: int


@dataclass(frozen=True)
class FrameResult:
    """The answer for one frame. `code` is a google.rpc.Code (0 = OK); `fix` is None on error."""

    session_id: str
    sequence: int
    capture_time: float
    code: int = OK
    message: str = ""
    fix: Fix | None = None
    model: str = ""
    buffer_fill: int = 0
    warming: bool = True
    server_latency_s: float = 0.0
    gmp: GmpImage | None = None
    handoff: Handoff | None = None
    warming_reason: str = ""  # set while warming when the frames are too sparse for the window to fill

    @property
    def ok(self) -> bool:
        return self.code == OK and self.fix is not None

    @classmethod
    def from_pb(cls, r) -> FrameResult:
        fix = None
        if r.status.code == 0 and r.HasField("fix"):
            fix = Fix(r.fix.lat, r.fix.lon, r.fix.horizontal_accuracy_m, (r.fix.normalized.lat, r.fix.normalized.lon),
                      r.fix.lost)
        gmp = None
        if r.HasField("gmp") and r.gmp.data:
            gmp = GmpImage(bytes(r.gmp.data), "jpeg" if r.gmp.format == 2 else "png", r.gmp.width, r.gmp.height,
                           r.gmp.meters_per_pixel)
        handoff = None
        if r.HasField("handoff") and r.handoff.to_model:
            handoff = Handoff(r.handoff.from_model, r.handoff.to_model, r.handoff.reencoded_frames)
        t = r.capture_time.seconds + r.capture_time.nanos * 1e-9
        latency = r.server_latency.seconds + r.server_latency.nanos * 1e-9
        return cls(r.session_id, r.sequence, t, r.status.code, r.status.message, fix, r.model, r.buffer_fill,
                   r.warming, latency, gmp, handoff, r.warming_reason)

    @classmethod
    def from_json(cls, d: dict) -> FrameResult:
        status = d.get("status") or {}
        code = rpc_code_of(status)
        fix = None
        if code == OK and d.get("fix"):
            f = d["fix"]
            norm = f.get("normalized") or {}
            fix = Fix(f["lat"], f["lon"], f["horizontal_accuracy_m"],
                      (norm.get("lat", float("nan")), norm.get("lon", float("nan"))), bool(f.get("lost", False)))
        gmp = None
        if d.get("gmp"):
            g = d["gmp"]
            gmp = GmpImage(base64.b64decode(g["data_base64"]), g["format"], g["width"], g["height"],
                           g["meters_per_pixel"])
        handoff = Handoff(**d["handoff"]) if d.get("handoff") else None
        return cls(d.get("session_id", ""), int(d.get("sequence", 0)), float(d.get("t", 0.0)),
                   code, status.get("message", ""), fix, d.get("model", ""),
                   int(d.get("buffer_fill", 0)), bool(d.get("warming", True)),
                   float(d.get("server_latency_ms", 0.0)) / 1000.0, gmp, handoff, str(d.get("warming_reason", "")))


@dataclass(frozen=True)
class BoundingBox:
    min_lat: float
    min_lon: float
    max_lat: float
    max_lon: float

    @classmethod
    def of(cls, b: Any) -> BoundingBox:
        if isinstance(b, dict):
            return cls(b["min_lat"], b["min_lon"], b["max_lat"], b["max_lon"])
        return cls(b.min_lat, b.min_lon, b.max_lat, b.max_lon)


@dataclass(frozen=True)
class Model:
    name: str
    version: int
    ref: str
    aliases: tuple[str, ...]
    region: BoundingBox
    norm_bbox: BoundingBox
    arch: str
    seq_len: int
    frame_interval_s: float
    with_recon: bool
    retired: bool = False
    manifest: dict = field(default_factory=dict, compare=False, repr=False)
    created_at: str = field(default="", compare=False)  # when the registry took it (ISO 8601); "" if not told

    @classmethod
    def from_pb(cls, m) -> Model:
        manifest = json.loads(m.manifest_json) if m.manifest_json else {}
        created = m.created_at.ToDatetime(tzinfo=timezone.utc).isoformat() if m.HasField("created_at") else ""
        return cls(m.name, m.version, m.ref, tuple(m.aliases), BoundingBox.of(m.region), BoundingBox.of(m.norm_bbox),
                   m.arch, m.seq_len, m.frame_interval_s, m.with_recon, m.retired, manifest, created)

    @classmethod
    def from_json(cls, d: dict) -> Model:
        m = d.get("manifest", {})
        return cls(d["name"], int(d["version"]), d["ref"], tuple(d.get("aliases", ())), BoundingBox.of(m["region_bbox"]),
                   BoundingBox.of(m["norm_bbox"]), m.get("arch", ""), int(m.get("seq_len", 0)),
                   float(m.get("frame_interval_s", 0.0)), bool(m.get("with_recon", True)), bool(d.get("retired", False)),
                   m, str(d.get("created_at") or ""))
