"""/v1/models and /v1/regions:resolve: the catalog (every `localize` key reads it; `admin` changes it)."""

from __future__ import annotations

import asyncio

from fastapi import APIRouter, File, Form, Query, UploadFile
from fastapi.responses import Response

from service.auth import ADMIN, LOCALIZE
from service.model_pages import PageRequest
from service.rest.deps import CoreDep, need
from service.rest.encode import model_json
from service.rest.inputs import AliasIn, AliasName, Latitude, Longitude, VersionRef
from service.rest.schema import MODEL_LINKS, ModelListOut, ModelOut, ResolveOut, answer

__all__ = ["router"]

router = APIRouter(tags=["models"])


@router.post("/v1/models", status_code=201, dependencies=[need(ADMIN)],
             responses=answer(ModelOut, 201, "Created", MODEL_LINKS))
async def upload_model(core: CoreDep, bundle: UploadFile = File(..., description="the bundle as .tar.gz"),
                       aliases: list[str] = Form(default=[])):
    names = [a.strip() for item in aliases for a in item.split(",") if a.strip()]
    chunks = iter(lambda: bundle.file.read(1 << 20), b"")  # the spooled part; its filename is ignored
    rec = await asyncio.to_thread(core.upload, chunks, names)
    return model_json(rec)


@router.get("/v1/models", dependencies=[need(LOCALIZE)], responses=answer(ModelListOut))
async def list_models(core: CoreDep, name: str | None = None, include_retired: bool = False,
                      page_size: int = Query(0, ge=0, description="0: the service's default"),
                      page_token: str = Query("", description="next_page_token of the page before")):
    page = await asyncio.to_thread(core.list_models, name, include_retired, PageRequest(page_size, page_token))
    return {"models": [model_json(r) for r in page.models], "next_page_token": page.next_page_token}


@router.get("/v1/models/{ref}", dependencies=[need(LOCALIZE)], responses=answer(ModelOut))
async def get_model(core: CoreDep, ref: str):
    return model_json(await asyncio.to_thread(core.get_model, ref))


@router.put("/v1/models/{name}/aliases/{alias}", dependencies=[need(ADMIN)], responses=answer(ModelOut))
async def set_alias(core: CoreDep, name: str, alias: AliasName, body: AliasIn):
    return model_json(await asyncio.to_thread(core.set_alias, name, alias, body.version))


@router.delete("/v1/models/{ref}", status_code=204, dependencies=[need(ADMIN)], response_class=Response)
async def delete_model(core: CoreDep, ref: VersionRef):
    await asyncio.to_thread(core.delete_model, ref)
    return Response(status_code=204)


@router.get("/v1/regions:resolve", dependencies=[need(LOCALIZE)], responses=answer(ResolveOut))
async def resolve(core: CoreDep, lat: Latitude, lon: Longitude):
    recs = await asyncio.to_thread(core.resolve, lat, lon)
    return {"lat": lat, "lon": lon, "models": [model_json(r) for r in recs]}
