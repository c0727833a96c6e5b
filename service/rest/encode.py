"""The JSON of the REST answers, built from the core's values (service.rest.schema says what it is,
for the OpenAPI document)."""

from __future__ import annotations

import base64
from typing import Any

from service.errors import OK_CODES, ErrorCodes, codes_of
from service.frames import FrameOut
from service.registry_port import ModelRecordLike
from service.rest.errors import error_body, finite_or_none
from service.sessions import SessionState

__all__ = ["frame_status", "model_json", "result_json", "session_json"]


def frame_status(codes: ErrorCodes) -> dict:
    """A frame's status in the vocabulary gRPC's FrameStatus speaks (rpc, rpc_code: google.rpc.Code),
    with the HTTP status a REST client would expect for it as `code`."""
    return {"code": codes.http, "rpc": codes.rpc, "rpc_code": codes.rpc_code}


def result_json(out: FrameOut) -> dict:
    r: dict = {"session_id": out.session_id, "sequence": out.sequence, "t": finite_or_none(out.t), "model": out.model,
               "buffer_fill": out.fill, "warming": out.warming, "warming_reason": out.warming_reason,
               "server_latency_ms": round(out.latency_s * 1000, 3)}
    if out.error is not None:
        r["status"] = {**frame_status(codes_of(out.error)), **error_body(out.error)}
        return r
    f = out.fix
    assert f is not None, "a frame answered without an error has a fix"
    r["status"] = frame_status(OK_CODES)
    r["fix"] = {"lat": f.lat, "lon": f.lon, "horizontal_accuracy_m": f.h_acc_m,
                "normalized": {"lat": f.norm[0], "lon": f.norm[1]}, "lost": f.lost}
    if out.gmp is not None:
        g = out.gmp
        r["gmp"] = {"format": g.format, "width": g.width, "height": g.height, "meters_per_pixel": g.meters_per_pixel,
                    "data_base64": base64.b64encode(g.data).decode()}
    if out.handoff is not None:
        r["handoff"] = dict(zip(("from_model", "to_model", "reencoded_frames"), out.handoff))
    return r


def model_json(rec: ModelRecordLike) -> dict:
    m = rec.manifest
    created: Any = getattr(rec, "created_at", None)
    return {"name": rec.name, "version": rec.version, "ref": rec.ref, "aliases": sorted(getattr(rec, "aliases", ()) or ()),
            "retired": bool(getattr(rec, "retired", False)),
            "created_at": created.isoformat() if hasattr(created, "isoformat") else created,
            "manifest": m.model_dump(mode="json", exclude={"config"})}


def session_json(state: SessionState) -> dict:
    fill, warming = state.buffer.newest_fill() if state.buffer is not None and len(state.buffer) else (0, True)
    return {
        "session_id": state.session_id, "model": state.model_ref, "pinned": bool(state.pin), "frames": state.frames,
        "buffer_entries": len(state.buffer) if state.buffer is not None else 0,
        "buffer_fill": fill, "warming": warming,
        "last_fix": dict(zip(("t", "lat", "lon", "horizontal_accuracy_m"), state.last_fix)) if state.last_fix else None,
        "handoffs": state.handoffs, "state_bytes": state.nbytes, "recent_frames": len(state.recent.items),
        "gmp_policy": {"mode": state.gmp_mode, "every_n": state.gmp_every_n, "format": state.gmp_format},
        "created_at": state.created_at, "updated_at": state.updated_at,
    }
