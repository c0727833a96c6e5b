"""The operator page and the small REST routes behind it (thin handlers over the core).

    GET  /                               the page (static HTML/JS/CSS from service/static, no build step)
    GET  /v1/tracks                      this replica's recently active sessions with their recent fixes
                                         (a `localize` key sees its own sessions only, `admin` sees all)
    GET  /v1/tracks/{id}/frame.jpg       the session's latest camera frame (small JPEG)
    GET  /v1/tracks/{id}/gmp.png         its latest GMP reconstruction (decoded from the last fix if need be)
    GET  /v1/models/{ref}/preview.png    the region's satellite preview, when the bundle carries one
    POST /v1/localize:video              a video file: one frame per interval_s through a stored session

The page itself needs no key; every /v1 route does. The page asks for the key in a password
field, keeps it in sessionStorage and sends it as `Authorization: Bearer` from its JS: a key never
travels in a URL (where logs, history and Referer headers would keep it).
"""

from __future__ import annotations

import asyncio
import tempfile
from pathlib import Path
from typing import Literal

from fastapi import APIRouter, File, Form, Query, UploadFile
from fastapi.responses import FileResponse, Response
from fastapi.staticfiles import StaticFiles

from model_registry.errors import ModelNotFound
from service.auth import LOCALIZE, Principal
from service.core import LocalizationCore
from service.errors import RequestTooLarge, SessionNotFound
from service.frames import FrameIn, FrameOut, SessionSpec
from service.rest.deps import CoreDep, need
from service.rest.encode import result_json
from service.rest.inputs import SessionId, both_or_neither
from service.rest.schema import TracksOut, VideoOut, answer, image_response
from service.sessions import GmpMode
from service.tracks import Track
from service.video import VideoLimits, sample_frames

__all__ = ["STATIC", "router", "static_files"]

STATIC = Path(__file__).resolve().parents[1] / "static"
PREVIEW_NAME = "preview.png"
VIDEO_CHUNK_FRAMES = 16  # frames decoded ahead of the localiser

router = APIRouter()


def static_files() -> StaticFiles:
    """The page's script, style and images, mounted at /ui (a router cannot carry a mount)."""
    return StaticFiles(directory=STATIC)


@router.get("/", include_in_schema=False)
async def index():
    return FileResponse(STATIC / "index.html", media_type="text/html")


@router.get("/favicon.ico", include_in_schema=False)
async def favicon():
    return FileResponse(STATIC / "favicon.svg", media_type="image/svg+xml", headers={"Cache-Control": "max-age=86400"})


@router.get("/v1/tracks", tags=["operator"], responses=answer(TracksOut))
async def tracks(core: CoreDep, points: int = Query(300, ge=1, le=10_000),
                 active_within_s: float | None = Query(None, ge=0, allow_inf_nan=False),
                 principal: Principal = need(LOCALIZE)):
    return {"replica": core.replica_id, "sessions": await core.list_tracks(principal, points, active_within_s)}


async def _track(core: LocalizationCore, session_id: str, principal: Principal) -> Track:
    tr = await core.track(session_id, principal)
    if tr is None:
        raise SessionNotFound(f"no recent track for session {session_id} on this replica")
    return tr


@router.get("/v1/tracks/{session_id}/frame.jpg", tags=["operator"], response_class=Response,
            responses=image_response("the session's latest frame, downscaled", "image/jpeg"))
async def track_frame(core: CoreDep, session_id: SessionId, principal: Principal = need(LOCALIZE)):
    tr = await _track(core, session_id, principal)
    if tr.frame_jpeg is None:
        raise SessionNotFound(f"session {session_id} has no frame yet")
    return Response(tr.frame_jpeg, media_type="image/jpeg", headers={"Cache-Control": "no-store"})


@router.get("/v1/tracks/{session_id}/gmp.png", tags=["operator"], response_class=Response,
            responses=image_response("the GMP of the latest fix, in the session's gmp_policy format", "image/png",
                                     "image/jpeg"))
async def track_gmp(core: CoreDep, session_id: SessionId, principal: Principal = need(LOCALIZE)):
    await _track(core, session_id, principal)
    found = await asyncio.to_thread(core.tracks.gmp, session_id, core.require_ready())
    if found is None:
        raise SessionNotFound(f"session {session_id} has no GMP reconstruction (model without decoder?)")
    data, fmt = found
    return Response(data, media_type=f"image/{fmt}", headers={"Cache-Control": "no-store"})


@router.get("/v1/models/{ref}/preview.png", dependencies=[need(LOCALIZE)], tags=["models"], response_class=Response,
            responses=image_response("the region's satellite preview", "image/png"))
async def model_preview(core: CoreDep, ref: str):
    rec = await asyncio.to_thread(core.get_model, ref)
    path = Path(getattr(rec, "artifact_dir", "")) / PREVIEW_NAME
    if PREVIEW_NAME not in rec.manifest.files or not path.is_file():
        raise ModelNotFound(rec.ref, f"{rec.ref} carries no {PREVIEW_NAME}")
    return FileResponse(path, media_type="image/png", headers={"Cache-Control": "max-age=3600"})


@router.post("/v1/localize:video", tags=["localize"], responses=answer(VideoOut))
async def localize_video(
    core: CoreDep,
    video: UploadFile = File(..., description="a video file opencv can decode (mp4, avi, mkv, ...)"),
    interval_s: float = Form(1.0, gt=0, le=60), lat: float = Form(None, ge=-90, le=90),
    lon: float = Form(None, ge=-180, le=180),
    accuracy_m: float = Form(0.0, ge=0), model: str = Form(None),
    gmp: Literal[GmpMode.NEVER, GmpMode.EVERY_N] = Form(GmpMode.NEVER), gmp_every_n: int = Form(1, ge=1),
    principal: Principal = need(LOCALIZE),
):
    both_or_neither(lat, lon)
    s = core.settings
    spec = SessionSpec(prior=(lat, lon, accuracy_m) if lat is not None else None, model=model or None,
                       gmp_mode=gmp, gmp_every_n=gmp_every_n)
    limits = VideoLimits(core.limits, s.max_video_frames, s.max_request_pixels, s.max_video_decoded_pixels)
    with tempfile.NamedTemporaryFile(suffix=".video") as tmp:  # opencv reads from a path; the name is ours
        size = 0
        while chunk := await video.read(1 << 20):
            size += len(chunk)
            if size > s.max_video_bytes:  # BodyLimit stops it first; the multipart part is checked as well
                raise RequestTooLarge(f"the video exceeds {s.max_video_bytes} bytes (max_video_bytes)")
            tmp.write(chunk)
        tmp.flush()
        frames = sample_frames(tmp.name, interval_s, limits)
        try:
            # Decode a few frames, localise them, decode the next few: the video is never held decoded.
            # The first frame comes before the session: a video refused outright opens none.
            frame = await asyncio.to_thread(next, frames, None)
            state = await core.create_session(spec, principal=principal)  # a stored session, so the page shows it live
            try:
                outs: list[FrameOut] = []
                batch: list[FrameIn] = []
                step = min(s.max_frames_per_request, VIDEO_CHUNK_FRAMES)
                while frame is not None:
                    batch.append(frame)
                    frame = await asyncio.to_thread(next, frames, None)
                    if frame is None or len(batch) == step:
                        outs += await core.push(state.session_id, batch, principal=principal)
                        batch = []
            finally:
                await core.delete_session(state.session_id, principal=principal)
        finally:
            frames.close()
    return {"session_id": state.session_id, "results": [result_json(o) for o in outs]}
