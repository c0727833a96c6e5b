"""POST /v1/localize: frames localised through a session that lives for the one request."""

from __future__ import annotations

from typing import Literal

from fastapi import APIRouter, File, Form, UploadFile

from service import images
from service.auth import LOCALIZE, Principal
from service.frames import SessionSpec
from service.rest.deps import CoreDep, need
from service.rest.encode import result_json
from service.rest.inputs import both_or_neither, read_frames
from service.rest.schema import LocalizeOut, answer
from service.sessions import GmpMode

__all__ = ["router"]

router = APIRouter(tags=["localize"])


@router.post("/v1/localize", responses=answer(LocalizeOut))
async def localize(
    core: CoreDep,
    images_: list[UploadFile] = File(..., alias="images", min_length=1, description="JPEG or PNG frames"),
    timestamps: list[str] = Form(..., min_length=1,
                                 description="capture times in seconds, one per image (repeated or comma-separated)"),
    # Typed float, not float | None: a form field cannot be null, and a schema that says so
    # would invite the string "null". Absent, they are None (defaults are not validated).
    lat: float = Form(None, ge=-90, le=90), lon: float = Form(None, ge=-180, le=180),
    accuracy_m: float = Form(0.0, ge=0),
    model: str = Form(None), gmp: GmpMode = Form(GmpMode.NEVER),
    gmp_every_n: int = Form(1, ge=1), gmp_format: Literal["png", "jpeg"] = Form(images.PNG),
    sequences: list[str] = Form(default=[], description="optional client numbers (>= 1), one per image, "
                                                         "echoed in the results (default: 1, 2, 3, ...)"),
    principal: Principal = need(LOCALIZE),
):
    both_or_neither(lat, lon)
    spec = SessionSpec(prior=(lat, lon, accuracy_m) if lat is not None else None, model=model or None,
                       gmp_mode=GmpMode.EVERY_N if gmp == GmpMode.ON_REQUEST else gmp, gmp_every_n=gmp_every_n,
                       gmp_format=gmp_format)
    frames = await read_frames(core.settings, images_, timestamps, want_gmp=False, sequences=sequences)
    outs = await core.localize(spec, frames, principal=principal)
    return {"results": [result_json(o) for o in outs]}
