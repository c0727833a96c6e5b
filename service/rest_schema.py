"""The REST answers' shapes, and the session id path parameter every session route takes, for the OpenAPI
document (and so for generated clients and schemathesis).

The handlers build their JSON with `service.rest_api`'s `*_json` functions; these models only say
what that JSON is. They are declared as each route's documented response, not as a `response_model`
that would re-validate every answer, and `tests/test_openapi_contract.py` checks the real answers
against them.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from fastapi import Path
from pydantic import BaseModel, Field

from service.sessions import SESSION_ID_PATTERN

__all__ = ["BINARY", "HealthOut", "LocalizeOut", "ModelListOut", "ModelOut", "ReadyOut", "ResolveOut",
           "SessionId", "SessionListOut", "SessionOut", "TracksOut", "VideoOut", "answer", "image_response",
           "MODEL_LINKS", "SESSION_LINKS"]

SessionId = Annotated[str, Path(pattern=SESSION_ID_PATTERN, description="8-64 characters of [A-Za-z0-9_-]")]


class FrameStatusOut(BaseModel):
    """A frame's own status, in gRPC's FrameStatus vocabulary; an error adds its `error` and `message`."""
    code: int = Field(description="the HTTP status a REST client would expect for this frame alone")
    rpc: str = Field(description="google.rpc.Code name")
    rpc_code: int
    error: str | None = None
    message: str | None = None
    reasons: list[str] | None = None


class NormalizedOut(BaseModel):
    lat: float = Field(description="0..1 across the model's box")
    lon: float


class FixOut(BaseModel):
    lat: float = Field(description="WGS84 degrees")
    lon: float
    horizontal_accuracy_m: float = Field(description="radius expected to hold 68 % of fixes")
    normalized: NormalizedOut
    lost: bool = Field(False, description="the tracker has not found itself: the radius covers where it may be")


class GmpOut(BaseModel):
    format: Literal["png", "jpeg"]
    width: int
    height: int
    meters_per_pixel: float
    data_base64: str


class HandoffOut(BaseModel):
    from_model: str
    to_model: str
    reencoded_frames: int


class FrameResultOut(BaseModel):
    session_id: str
    sequence: int
    t: float | None = Field(description="the frame's capture time; null if it was not a finite number")
    model: str
    buffer_fill: int
    warming: bool
    warming_reason: str = Field("", description="set while warming when the frames come too far apart for the "
                                                "model's window to fill: how far apart they must be")
    server_latency_ms: float
    status: FrameStatusOut
    fix: FixOut | None = None
    gmp: GmpOut | None = None
    handoff: HandoffOut | None = None


class LocalizeOut(BaseModel):
    results: list[FrameResultOut] = Field(description="one per image, in order; each with its own status")


class VideoOut(LocalizeOut):
    session_id: str = Field(description="the session the video was streamed through (ended when the answer is sent)")


class LastFixOut(BaseModel):
    t: float
    lat: float
    lon: float
    horizontal_accuracy_m: float


class GmpPolicyOut(BaseModel):
    mode: Literal["never", "every_n", "on_request"]
    every_n: int
    format: Literal["png", "jpeg"]


class SessionOut(BaseModel):
    session_id: str
    model: str | None = Field(description="the model the session's frames go to (null before its first frame)")
    pinned: bool
    frames: int
    buffer_entries: int
    buffer_fill: int
    warming: bool
    last_fix: LastFixOut | None
    handoffs: int
    state_bytes: int
    recent_frames: int
    gmp_policy: GmpPolicyOut
    created_at: float = Field(description="Unix seconds")
    updated_at: float


class SessionRefOut(BaseModel):
    session_id: str
    principal: str | None = Field(None, description="the key that owns it (admin listings only)")


class SessionListOut(BaseModel):
    sessions: list[SessionRefOut]


class ModelOut(BaseModel):
    name: str
    version: int
    ref: str = Field(description="name@version")
    aliases: list[str]
    retired: bool
    created_at: str | float | None
    manifest: dict[str, Any] = Field(description="the bundle's manifest (docs/bundle-manifest.schema.json), "
                                                 "without its training config")


class ModelListOut(BaseModel):
    models: list[ModelOut]
    next_page_token: str = Field(description="pass as page_token for the next page; empty on the last")


class ResolveOut(BaseModel):
    lat: float
    lon: float
    models: list[ModelOut] = Field(description="the models whose region covers the point, the one used first")


class CapacityOut(BaseModel):
    queued_frames: int
    max_queued_frames: int
    active_streams: int


class ReadyOut(BaseModel):
    status: Literal["ready"]
    at_capacity: bool
    capacity: CapacityOut


class HealthOut(BaseModel):
    status: Literal["ok"]


class TrackOut(BaseModel):
    session_id: str
    model: str | None
    frames: int
    handoffs: int
    updated_at: float
    age_s: float
    has_frame: bool
    points: list[list[float]] = Field(description="[t, lat, lon, horizontal_accuracy_m], oldest first")


class TracksOut(BaseModel):
    replica: str
    sessions: list[TrackOut]


BINARY = {"schema": {"type": "string", "format": "binary"}}


def answer(model: type[BaseModel], status: int = 200, description: str = "OK", links: dict | None = None) -> dict:
    """`responses=` for a route whose success body is `model`'s JSON (with OpenAPI links to the
    routes its values address, for generated clients and stateful testing)."""
    return {status: {"description": description, "model": model, **({"links": links} if links else {})}}


def _links(parameter: str, pointer: str, operations: dict[str, str]) -> dict:
    return {name: {"operationId": op, "parameters": {parameter: f"$response.body#/{pointer}"}}
            for name, op in operations.items()}


# The operation ids FastAPI gives the routes (function name, path, method).
SESSION_LINKS = _links("session_id", "session_id", {
    "GetSession": "get_session_v1_sessions__session_id__get",
    "PushFrames": "push_frames_v1_sessions__session_id__frames_post",
    "DeleteSession": "delete_session_v1_sessions__session_id__delete",
    "TrackFrame": "track_frame_v1_tracks__session_id__frame_jpg_get",
    "TrackGmp": "track_gmp_v1_tracks__session_id__gmp_png_get",
})
MODEL_LINKS = _links("ref", "ref", {
    "GetModel": "get_model_v1_models__ref__get",
    "Preview": "model_preview_v1_models__ref__preview_png_get",
    "DeleteModel": "delete_model_v1_models__ref__delete",
})


def image_response(description: str, *media_types: str) -> dict:
    """An OpenAPI 200 whose body is an image of one of these types (not the JSON FastAPI assumes)."""
    return {200: {"description": description, "content": {t: BINARY for t in media_types}}}

