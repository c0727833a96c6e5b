"""/v1/sessions: stored sessions, opened, fed frames, read, listed and ended.

A session belongs to the key that opened it: any other `localize` key gets 404 on it, as for an
unknown id; an `admin` key may read and end any session.
"""

from __future__ import annotations

from fastapi import APIRouter, File, Form, Query, UploadFile
from fastapi.responses import Response

from service.auth import ADMIN, LOCALIZE, Principal
from service.errors import SessionNotFound
from service.rest.deps import CoreDep, need
from service.rest.encode import result_json, session_json
from service.rest.inputs import SessionId, SessionIn, both_or_neither, read_frames, spec_of
from service.rest.schema import SESSION_LINKS, LocalizeOut, SessionListOut, SessionOut, answer

__all__ = ["router"]

router = APIRouter(tags=["sessions"])


@router.post("/v1/sessions", status_code=201, responses=answer(SessionOut, 201, "Created", SESSION_LINKS))
async def create_session(core: CoreDep, body: SessionIn, principal: Principal = need(LOCALIZE)):
    return session_json(await core.create_session(spec_of(body), principal=principal))


@router.get("/v1/sessions", responses=answer(SessionListOut))
async def list_sessions(core: CoreDep, limit: int = Query(100, ge=1, le=1000), principal: Principal = need(LOCALIZE)):
    """The key's own live sessions; for an admin key, every session with the key name that owns it."""
    found = await core.list_sessions(principal, limit)
    if ADMIN in principal.scopes:
        return {"sessions": [{"session_id": sid, "principal": owner} for sid, owner in found]}
    return {"sessions": [{"session_id": sid} for sid, _ in found]}


@router.post("/v1/sessions/{session_id}/frames", responses=answer(LocalizeOut))
async def push_frames(
    core: CoreDep,
    session_id: SessionId,
    images_: list[UploadFile] = File(..., alias="images", min_length=1, description="JPEG or PNG frames"),
    timestamps: list[str] = Form(..., min_length=1, description="capture times in seconds, one per image"),
    want_gmp: bool = Form(False),
    sequences: list[str] = Form(default=[], description="optional client sequence numbers (>= 1), one per "
                                                         "image: a resent sequence gets its stored answer"),
    lat: float = Form(None, ge=-90, le=90, description="optional prior for these frames' tracker (with lon)"),
    lon: float = Form(None, ge=-180, le=180), accuracy_m: float = Form(0.0, ge=0),
    principal: Principal = need(LOCALIZE),
):
    both_or_neither(lat, lon)
    frames = await read_frames(core.settings, images_, timestamps, want_gmp=want_gmp, sequences=sequences,
                               prior=(lat, lon, accuracy_m) if lat is not None else None)
    outs = await core.push(session_id, frames, principal=principal)
    return {"results": [result_json(o) for o in outs]}


@router.get("/v1/sessions/{session_id}", responses=answer(SessionOut))
async def get_session(core: CoreDep, session_id: SessionId, principal: Principal = need(LOCALIZE)):
    return session_json(await core.get_session(session_id, principal=principal))


@router.delete("/v1/sessions/{session_id}", status_code=204, response_class=Response)
async def delete_session(core: CoreDep, session_id: SessionId, principal: Principal = need(LOCALIZE)):
    if not await core.delete_session(session_id, principal=principal):
        raise SessionNotFound(f"session {session_id} is unknown or expired")
    return Response(status_code=204)
