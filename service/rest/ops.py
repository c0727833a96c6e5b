"""/healthz, /readyz and /metrics: for load balancers, autoscalers and Prometheus (no key)."""

from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import JSONResponse, PlainTextResponse, Response

from service.errors import NotReady
from service.rest.deps import CoreDep
from service.rest.errors import http_of
from service.rest.schema import HealthOut, ReadyOut, answer

__all__ = ["router"]

router = APIRouter(tags=["ops"])


@router.get("/healthz", responses=answer(HealthOut))
async def healthz():
    return {"status": "ok"}


@router.get("/readyz", responses=answer(ReadyOut))
async def readyz(core: CoreDep):
    if core.ready and not core.draining:
        # Still ready when full (a full replica refuses frames with 503 + Retry-After and recovers
        # by itself); the capacity is here and in strm_at_capacity for autoscalers and people.
        b = core.batcher
        return {"status": "ready", "at_capacity": b.at_capacity,
                "capacity": {"queued_frames": b.depth, "max_queued_frames": b.max_queue,
                             "active_streams": core.active_streams}}
    status = "draining" if core.draining else ("failed" if core.load_error else "loading")
    return JSONResponse({"status": status, "error": core.load_error}, status_code=http_of(NotReady(status)))


@router.get("/metrics", response_class=PlainTextResponse)
async def metrics(core: CoreDep):
    return Response(core.metrics.render(), media_type="text/plain; version=0.0.4; charset=utf-8")
