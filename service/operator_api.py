"""The operator page and the small REST routes behind it (thin handlers over the core).

    GET  /                               the page (static HTML/JS/CSS from service/static, no build step)
    GET  /v1/tracks                      this replica's recently active sessions with their recent fixes
    GET  /v1/tracks/{id}/frame.jpg       the session's latest camera frame (small JPEG)
    GET  /v1/tracks/{id}/gmp.png         its latest GMP reconstruction (decoded from the last fix if need be)
    GET  /v1/models/{ref}/preview.png    the region's satellite preview, when the bundle carries one
    POST /v1/localize:video              a video file: one frame per interval_s through a stored session

The page itself needs no key; every /v1 route does (the page asks for one and keeps it in
localStorage).
"""

from __future__ import annotations

import asyncio
import tempfile
from pathlib import Path
from typing import Literal

from fastapi import FastAPI, File, Form, UploadFile
from fastapi.responses import FileResponse, Response
from fastapi.staticfiles import StaticFiles

from service import images
from service.auth import LOCALIZE, Authenticator
from service.rest_auth import need as need_scope
from service.core import FrameIn, LocalizationCore, SessionSpec
from service.sessions import GMP_NEVER
from strm import errors as E

STATIC = Path(__file__).resolve().parent / "static"
PREVIEW_NAME = "preview.png"
MAX_VIDEO_FRAMES = 3600


def video_frames(path: str, interval_s: float, max_frames: int = MAX_VIDEO_FRAMES) -> list[FrameIn]:
    """Decode a video, keeping one frame per interval_s of presentation time, as raw RGB frames."""
    import cv2

    cap = cv2.VideoCapture(path)
    if not cap.isOpened():
        raise E.InvalidFrame("the upload is not a video opencv can decode")
    frames: list[FrameIn] = []
    last = None
    try:
        while len(frames) < max_frames:
            ok, bgr = cap.read()
            if not ok:
                break
            t = cap.get(cv2.CAP_PROP_POS_MSEC) / 1000.0
            if last is not None and t - last < interval_s - 1e-6:
                continue
            last = t
            rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
            h, w = rgb.shape[:2]
            frames.append(FrameIn(data=rgb.tobytes(), t=t, sequence=len(frames), encoding=images.RAW_RGB,
                                  width=w, height=h))
    finally:
        cap.release()
    if not frames:
        raise E.InvalidFrame("the video holds no decodable frame")
    return frames


def add_routes(app: FastAPI, core: LocalizationCore, auth: Authenticator, result_json) -> None:
    s = core.settings

    def need(scope: str):
        return need_scope(auth, scope)

    @app.get("/", include_in_schema=False)
    async def index():
        return FileResponse(STATIC / "index.html", media_type="text/html")

    app.mount("/ui", StaticFiles(directory=STATIC), name="ui")

    @app.get("/v1/tracks", dependencies=[need(LOCALIZE)], tags=["operator"])
    async def tracks(points: int = 300, active_within_s: float | None = None):
        return {"replica": core.replica_id, "sessions": core.tracks.list(points, active_within_s)}

    def _track(session_id: str):
        tr = core.tracks.get(session_id)
        if tr is None:
            raise E.SessionNotFound(f"no recent track for session {session_id} on this replica")
        return tr

    @app.get("/v1/tracks/{session_id}/frame.jpg", dependencies=[need(LOCALIZE)], tags=["operator"])
    async def track_frame(session_id: str):
        tr = _track(session_id)
        if tr.frame_jpeg is None:
            raise E.SessionNotFound(f"session {session_id} has no frame yet")
        return Response(tr.frame_jpeg, media_type="image/jpeg", headers={"Cache-Control": "no-store"})

    @app.get("/v1/tracks/{session_id}/gmp.png", dependencies=[need(LOCALIZE)], tags=["operator"])
    async def track_gmp(session_id: str):
        _track(session_id)
        found = await asyncio.to_thread(core.tracks.gmp, session_id, core.require_ready())
        if found is None:
            raise E.SessionNotFound(f"session {session_id} has no GMP reconstruction (model without decoder?)")
        data, fmt = found
        return Response(data, media_type=f"image/{fmt}", headers={"Cache-Control": "no-store"})

    @app.get("/v1/models/{ref}/preview.png", dependencies=[need(LOCALIZE)], tags=["models"])
    async def model_preview(ref: str):
        rec = await asyncio.to_thread(core.get_model, ref)
        path = Path(getattr(rec, "artifact_dir", "")) / PREVIEW_NAME
        if PREVIEW_NAME not in rec.manifest.files or not path.is_file():
            raise E.ModelNotFound(f"{rec.ref} carries no {PREVIEW_NAME}")
        return FileResponse(path, media_type="image/png", headers={"Cache-Control": "max-age=3600"})

    @app.post("/v1/localize:video", dependencies=[need(LOCALIZE)], tags=["localize"])
    async def localize_video(
        video: UploadFile = File(..., description="a video file opencv can decode (mp4, avi, mkv, ...)"),
        interval_s: float = Form(1.0, gt=0, le=60), lat: float | None = Form(None), lon: float | None = Form(None),
        accuracy_m: float = Form(0.0), model: str | None = Form(None),
        gmp: Literal["never", "every_n"] = Form(GMP_NEVER), gmp_every_n: int = Form(1, ge=1),
    ):
        if (lat is None) != (lon is None):
            raise E.ValidationFailed(["give both lat and lon, or neither"], subject="request")
        spec = SessionSpec(prior=(lat, lon, accuracy_m) if lat is not None else None, model=model or None,
                           gmp_mode=gmp, gmp_every_n=gmp_every_n)
        with tempfile.NamedTemporaryFile(suffix=".video") as tmp:  # opencv reads from a path; the name is ours
            while chunk := await video.read(1 << 20):
                tmp.write(chunk)
            tmp.flush()
            frames = await asyncio.to_thread(video_frames, tmp.name, interval_s)
        state = await core.create_session(spec)  # a stored session, so the page shows it live
        try:
            outs = []
            step = s.max_frames_per_request
            for i in range(0, len(frames), step):
                outs += await core.push(state.session_id, frames[i: i + step])
        finally:
            await core.delete_session(state.session_id)
        return {"session_id": state.session_id, "results": [result_json(o) for o in outs]}
