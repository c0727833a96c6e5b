"""The REST adapter (FastAPI): thin route handlers over service.core, errors mapped by service.errors.ERROR_CODES.

OpenAPI at /openapi.json. Every /v1 route needs an API key (`Authorization: Bearer <key>`),
checked with its scope from the headers before any body is read (service.rest_auth.AuthFirst);
/healthz, /readyz and /metrics do not.
"""

from __future__ import annotations

import asyncio
import base64
import math
from typing import Annotated, Literal

from fastapi import FastAPI, File, Form, Path, Query, Request, UploadFile
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, PlainTextResponse, Response
from pydantic import BaseModel, Field
from starlette.exceptions import HTTPException as StarletteHTTPException

from model_registry.errors import ValidationFailed
from model_registry.versions import ALIAS_MAX_LENGTH, ALIAS_PATTERN

from service import images
from service.auth import ADMIN, LOCALIZE, Authenticator, Principal
from service.core import LocalizationCore
from service.errors import OK_CODES, RPC_CODE, NotReady, RequestTooLarge, SessionNotFound, Unauthenticated, codes_of
from service.frames import FrameIn, FrameOut, SessionSpec
from service.model_pages import PageRequest
from service.operator_api import add_routes as add_operator_routes
from service.rest_auth import AuthFirst
from service.rest_auth import need as need_scope
from service.rest_schema import (MODEL_LINKS, SESSION_LINKS, HealthOut, LocalizeOut, ModelListOut, ModelOut, ReadyOut,
                                 ResolveOut, SessionId, SessionListOut, SessionOut, answer)
from service.sessions import GMP_EVERY_N, GMP_NEVER, GMP_ON_REQUEST, SessionState
from strm.bundle import errors as E

def http_of(exc: BaseException) -> int:
    return codes_of(exc).http


def finite_or_none(x: float) -> float | None:
    """JSON has no NaN or infinity: such a number goes out as null (the message says what it was)."""
    return x if math.isfinite(x) else None


def error_body(exc: BaseException) -> dict:
    """The JSON of an error answer; `rpc`/`rpc_code` say what gRPC answers for the same error."""
    codes = codes_of(exc)
    body = {"error": type(exc).__name__, "message": str(exc), "rpc": codes.rpc, "rpc_code": codes.rpc_code}
    for attr in ("reasons", "lat", "lon", "ref", "scope", "session_id", "retry_after_s", "model", "stage"):
        if hasattr(exc, attr):
            value = getattr(exc, attr)
            body[attr] = finite_or_none(value) if isinstance(value, float) else value
    return body


def error_response(exc: BaseException) -> JSONResponse:
    headers = {}
    if isinstance(exc, Unauthenticated):
        headers["WWW-Authenticate"] = "Bearer"
    retry = getattr(exc, "retry_after_s", None)
    if retry is not None:
        headers["Retry-After"] = str(max(1, round(retry)))
    return JSONResponse(error_body(exc), status_code=http_of(exc), headers=headers)


# ----------------------------------------------------------------------------- JSON shapes


class PriorIn(BaseModel):
    lat: float = Field(ge=-90, le=90, allow_inf_nan=False)
    lon: float = Field(ge=-180, le=180, allow_inf_nan=False)
    accuracy_m: float = Field(0.0, ge=0, allow_inf_nan=False)


class GmpPolicyIn(BaseModel):
    mode: Literal["never", "every_n", "on_request"] = GMP_NEVER
    every_n: int = Field(1, ge=1)
    format: Literal["png", "jpeg"] = images.PNG


class SessionIn(BaseModel):
    prior: PriorIn | None = None
    model: str | None = Field(None, description="pin: name, name@version or name@alias")
    gmp_policy: GmpPolicyIn = Field(default_factory=GmpPolicyIn)
    image_encoding: Literal["jpeg", "png"] | None = None


class AliasIn(BaseModel):
    version: int = Field(ge=1)


def spec_of(body: SessionIn) -> SessionSpec:
    p = body.prior
    return SessionSpec(
        prior=(p.lat, p.lon, p.accuracy_m) if p else None, model=body.model or None, gmp_mode=body.gmp_policy.mode,
        gmp_every_n=body.gmp_policy.every_n, gmp_format=body.gmp_policy.format, image_encoding=body.image_encoding,
    )


def frame_status(codes) -> dict:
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


def model_json(rec) -> dict:
    m = rec.manifest
    created = getattr(rec, "created_at", None)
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


# ----------------------------------------------------------------------------- body size limit


_MULTIPART_SLACK = 64 << 10  # the form's other fields and part headers around an upload
_DRAIN_MAX = 64 << 20  # how far past its limit a declared body is still read (and dropped) for the 413


SECURITY_HEADERS = (
    # The operator page loads its own script and style, and images as blob: URLs from its own fetches.
    (b"content-security-policy", b"default-src 'self'; img-src 'self' blob: data:; style-src 'self' 'unsafe-inline'; "
                                 b"frame-ancestors 'none'; base-uri 'none'; form-action 'self'"),
    (b"x-frame-options", b"DENY"),
    (b"x-content-type-options", b"nosniff"),
    (b"referrer-policy", b"no-referrer"),
)


class SecurityHeaders:
    """Pure ASGI: every answer (the page, the API, the refusals) says not to be framed, sniffed or to load
    anything from elsewhere."""

    def __init__(self, app):
        self.app = app

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)

        async def with_headers(message):
            if message["type"] == "http.response.start":
                present = {name.lower() for name, _ in message.get("headers", ())}
                message = {**message, "headers": [*message.get("headers", ()),
                                                  *(h for h in SECURITY_HEADERS if h[0] not in present)]}
            await send(message)

        await self.app(scope, receive, with_headers)


class BodyLimit:
    """Pure ASGI: 413 past the limit, from Content-Length or while streaming the body. Routes that
    take files have their own limits (`per_path`); every other body is held to `default`."""

    def __init__(self, app, default: int, per_path: dict[str, int]):
        self.app, self.default, self.per_path = app, default, per_path

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        limit = self.per_path.get(scope["path"], self.default)
        for name, value in scope.get("headers", ()):
            if name == b"content-length" and value.isdigit() and int(value) > limit:
                # A body a little over the limit is drained, so a client that sends it all before
                # reading gets the 413; a far larger one is not read (the connection closes).
                return await self._reject(send, limit, close=int(value) > limit + _DRAIN_MAX)
        seen = 0
        started = rejected = False

        async def limited_receive():
            nonlocal seen, rejected
            if rejected:
                return {"type": "http.disconnect"}
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > limit:
                    # Answered here, and nothing more is read: the app sees the client gone (a parser
                    # would otherwise turn the error into its own 400 after reading on).
                    rejected = True
                    if not started:
                        await self._reject(send, limit, close=True)
                    return {"type": "http.disconnect"}
            return message

        async def tracking_send(message):
            nonlocal started
            if rejected:
                return  # the 413 went out already
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, limited_receive, tracking_send)
        except Exception:
            if not rejected:  # after a 413, the app's complaint that the client went away is ours
                raise

    @staticmethod
    async def _reject(send, limit: int, close: bool = False):
        too_large = RequestTooLarge(f"request body exceeds {limit} bytes")
        body = JSONResponse(error_body(too_large) | {"error": "PayloadTooLarge"}).body
        headers = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]
        if close:
            headers.append((b"connection", b"close"))
        await send({"type": "http.response.start", "status": http_of(too_large), "headers": headers})
        await send({"type": "http.response.body", "body": body})


# ----------------------------------------------------------------------------- the contract


class ErrorBody(BaseModel):
    """Every error answer: the error class, a message naming the field or limit, and, for validation
    errors, one reason per problem (some errors add fields of their own, e.g. `scope`, `lat`)."""
    error: str
    message: str
    rpc: str | None = Field(None, description="the google.rpc.Code name gRPC answers for the same error")
    rpc_code: int | None = Field(None, description="its number")
    reasons: list[str] | None = None


_ERROR = {"model": ErrorBody}
# The answers any route may give besides its own (service/errors.py maps each error class to one).
ERROR_RESPONSES: dict[int | str, dict] = {
    400: {**_ERROR, "description": "a bad frame or request (InvalidFrame)"},
    401: {**_ERROR, "description": "no or an unknown API key"},
    403: {**_ERROR, "description": "the key lacks the route's scope"},
    404: {**_ERROR, "description": "no such session, model, route or covering region (another key's session too)"},
    405: {**_ERROR, "description": "the method is not allowed on this path (see Allow)"},
    409: {**_ERROR, "description": "a conflict: the session is held by another stream, or the version exists"},
    413: {**_ERROR, "description": "the body, or the request's decoded pixels, is over its limit"},
    422: {**_ERROR, "description": "the request failed validation (one reason per field)"},
    429: {**_ERROR, "description": "the API key holds its quota of sessions or frames in flight (Retry-After)"},
    503: {**_ERROR, "description": "not ready, draining, or at capacity (Retry-After)"},
}
AliasName = Annotated[str, Path(pattern=ALIAS_PATTERN, max_length=ALIAS_MAX_LENGTH, description="a slug of lowercase letters, digits, '-' and '_', "
                                                               "not all digits")]
# A delete names what it deletes: a bare name would take whichever version is latest.
VersionRef = Annotated[str, Path(pattern=r"^[^@]+@[^@]+$", description="name@version or name@alias")]
Latitude = Annotated[float, Query(ge=-90, le=90, description="WGS84 degrees")]
Longitude = Annotated[float, Query(ge=-180, le=180, description="WGS84 degrees")]


def allowed_methods(app: FastAPI, scope) -> list[str]:
    """Every method some route serves at this path (Starlette's 405 names only the first route's)."""
    from starlette.routing import Match

    methods: set[str] = set()
    for route in app.router.routes:
        route_methods = getattr(route, "methods", None)
        if route_methods and route.matches(scope)[0] is not Match.NONE:  # PARTIAL: the path, not the method
            methods |= set(route_methods)
    return sorted(methods)


# ----------------------------------------------------------------------------- the app


def create_app(core: LocalizationCore, auth: Authenticator) -> FastAPI:
    app = FastAPI(title="strm localisation service", version="1", openapi_url="/openapi.json",
                  description="Vision-based localisation over a database of regional STRMs.",
                  responses=ERROR_RESPONSES)
    s = core.settings

    @app.exception_handler(E.STRMError)
    async def _strm_error(request: Request, exc: E.STRMError):
        return error_response(exc)

    @app.exception_handler(RequestValidationError)
    async def _bad_request(request: Request, exc: RequestValidationError):
        # The same body as ValidationFailed: a message a person can read, one reason per field.
        reasons = [f"{'.'.join(str(p) for p in e.get('loc', ()))}: {e.get('msg', 'invalid')}" for e in exc.errors()]
        failed = ValidationFailed(reasons, subject="request")
        return JSONResponse(error_body(failed) | {"message": "invalid request: " + "; ".join(reasons)[:2000]},
                            status_code=http_of(failed))

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: StarletteHTTPException):
        message = exc.detail if isinstance(exc.detail, str) else str(exc.detail)
        if exc.status_code == 404 and message == "Not Found":
            message = f"no route {request.url.path}"
        headers = dict(getattr(exc, "headers", None) or {})
        if exc.status_code == 405:
            message = f"{request.method} is not allowed on {request.url.path}"
            headers["allow"] = ", ".join(allowed_methods(app, request.scope))
        body = {"error": type(exc).__name__, "message": message}
        rpc = {404: "NOT_FOUND", 405: "UNIMPLEMENTED"}.get(exc.status_code)  # what gRPC says for no such route
        if rpc:
            body |= {"rpc": rpc, "rpc_code": RPC_CODE[rpc]}
        return JSONResponse(body, status_code=exc.status_code, headers=headers or None)

    @app.middleware("http")
    async def _count(request: Request, call_next):
        response = await call_next(request)
        route = request.scope.get("route")
        core.metrics.requests.labels("rest", getattr(route, "path", "unmatched"), str(response.status_code)).inc()
        return response

    def need(scope: str):
        return need_scope(auth, scope)

    def read_sequences(sequences: list[str], n: int) -> list[int | None]:
        """The client's sequence numbers (optional; one per image, >= 1): resending a frame with a sequence
        the session already answered returns the stored answer instead of processing it again."""
        if not sequences:
            return [None] * n
        seqs = []
        for x in (x for item in sequences for x in item.split(",") if x.strip()):
            # ASCII digits only: str.isdigit() and int() take "１" (fullwidth) and "²" for digits too
            if not (x.strip().isascii() and x.strip().isdigit()) or not 1 <= int(x) < 1 << 63:
                raise ValidationFailed([f"sequence {x.strip()[:40]!r} is not a whole number >= 1"], subject="request")
            seqs.append(int(x))
        if len(seqs) != n:
            raise ValidationFailed([f"{n} images but {len(seqs)} sequences"], subject="request")
        return seqs

    async def read_frames(files: list[UploadFile], timestamps: list[str], want_gmp: bool,
                          sequences: list[str] = (), prior: tuple[float, float, float] | None = None) -> list[FrameIn]:
        ts = []
        for x in (x for item in timestamps for x in item.split(",") if x.strip()):
            try:
                if not x.strip().isascii():  # float() takes fullwidth and other Unicode digits too
                    raise ValueError(x)
                ts.append(float(x))
            except ValueError:
                raise ValidationFailed([f"timestamp {x.strip()[:40]!r} is not a number of seconds"],
                                         subject="request") from None
        if len(ts) != len(files):
            raise ValidationFailed([f"{len(files)} images but {len(ts)} timestamps"], subject="request")
        keys = read_sequences(list(sequences), len(files))
        if len(files) > s.max_frames_per_request:
            raise ValidationFailed([f"at most {s.max_frames_per_request} images per request"], subject="request")
        frames = []
        for i, (f, t) in enumerate(zip(files, ts)):
            data = await f.read(s.max_frame_bytes + 1)  # the bytes only: the part's filename is never used
            # The client's own number when it gives one, as gRPC echoes Frame.sequence; else the image's
            # position counted from 1 (0 is gRPC's "no number")
            frames.append(FrameIn(data=data, t=t, sequence=keys[i] or i + 1, want_gmp=want_gmp, replay_key=keys[i],
                                  prior=prior))
        return frames

    # -- localisation

    @app.post("/v1/localize", tags=["localize"], responses=answer(LocalizeOut))
    async def localize(
        images_: list[UploadFile] = File(..., alias="images", min_length=1, description="JPEG or PNG frames"),
        timestamps: list[str] = Form(..., min_length=1,
                                     description="capture times in seconds, one per image (repeated or comma-separated)"),
        # Typed float, not float | None: a form field cannot be null, and a schema that says so
        # would invite the string "null". Absent, they are None (defaults are not validated).
        lat: float = Form(None, ge=-90, le=90), lon: float = Form(None, ge=-180, le=180),
        accuracy_m: float = Form(0.0, ge=0),
        model: str = Form(None), gmp: Literal["never", "every_n", "on_request"] = Form(GMP_NEVER),
        gmp_every_n: int = Form(1, ge=1), gmp_format: Literal["png", "jpeg"] = Form(images.PNG),
        sequences: list[str] = Form(default=[], description="optional client numbers (>= 1), one per image, "
                                                             "echoed in the results (default: 1, 2, 3, ...)"),
        principal: Principal = need(LOCALIZE),
    ):
        if (lat is None) != (lon is None):
            raise ValidationFailed(["give both lat and lon, or neither"], subject="request")
        spec = SessionSpec(prior=(lat, lon, accuracy_m) if lat is not None else None, model=model or None,
                           gmp_mode=GMP_EVERY_N if gmp == GMP_ON_REQUEST else gmp, gmp_every_n=gmp_every_n,
                           gmp_format=gmp_format)
        frames = await read_frames(images_, timestamps, want_gmp=False, sequences=sequences)
        outs = await core.localize(spec, frames, principal=principal)
        return {"results": [result_json(o) for o in outs]}

    # -- sessions

    # A session belongs to the key that opened it: any other `localize` key gets 404 on it, as for an
    # unknown id; an `admin` key may read and end any session.

    @app.post("/v1/sessions", status_code=201, tags=["sessions"], responses=answer(SessionOut, 201, "Created", SESSION_LINKS))
    async def create_session(body: SessionIn, principal: Principal = need(LOCALIZE)):
        return session_json(await core.create_session(spec_of(body), principal=principal))

    @app.get("/v1/sessions", tags=["sessions"], responses=answer(SessionListOut))
    async def list_sessions(limit: int = Query(100, ge=1, le=1000), principal: Principal = need(LOCALIZE)):
        """The key's own live sessions; for an admin key, every session with the key name that owns it."""
        found = await core.list_sessions(principal, limit)
        if ADMIN in principal.scopes:
            return {"sessions": [{"session_id": sid, "principal": owner} for sid, owner in found]}
        return {"sessions": [{"session_id": sid} for sid, _ in found]}

    @app.post("/v1/sessions/{session_id}/frames", tags=["sessions"], responses=answer(LocalizeOut))
    async def push_frames(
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
        if (lat is None) != (lon is None):
            raise ValidationFailed(["give both lat and lon, or neither"], subject="request")
        frames = await read_frames(images_, timestamps, want_gmp=want_gmp, sequences=sequences,
                                   prior=(lat, lon, accuracy_m) if lat is not None else None)
        outs = await core.push(session_id, frames, principal=principal)
        return {"results": [result_json(o) for o in outs]}

    @app.get("/v1/sessions/{session_id}", tags=["sessions"], responses=answer(SessionOut))
    async def get_session(session_id: SessionId, principal: Principal = need(LOCALIZE)):
        return session_json(await core.get_session(session_id, principal=principal))

    @app.delete("/v1/sessions/{session_id}", status_code=204, tags=["sessions"], response_class=Response)
    async def delete_session(session_id: SessionId, principal: Principal = need(LOCALIZE)):
        if not await core.delete_session(session_id, principal=principal):
            raise SessionNotFound(f"session {session_id} is unknown or expired")
        return Response(status_code=204)

    # -- models

    @app.post("/v1/models", status_code=201, dependencies=[need(ADMIN)], tags=["models"],
              responses=answer(ModelOut, 201, "Created", MODEL_LINKS))
    async def upload_model(bundle: UploadFile = File(..., description="the bundle as .tar.gz"),
                           aliases: list[str] = Form(default=[])):
        names = [a.strip() for item in aliases for a in item.split(",") if a.strip()]
        chunks = iter(lambda: bundle.file.read(1 << 20), b"")  # the spooled part; its filename is ignored
        rec = await asyncio.to_thread(core.upload, chunks, names)
        return model_json(rec)

    @app.get("/v1/models", dependencies=[need(LOCALIZE)], tags=["models"], responses=answer(ModelListOut))
    async def list_models(name: str | None = None, include_retired: bool = False,
                          page_size: int = Query(0, ge=0, description="0: the service's default"),
                          page_token: str = Query("", description="next_page_token of the page before")):
        page = await asyncio.to_thread(core.list_models, name, include_retired, PageRequest(page_size, page_token))
        return {"models": [model_json(r) for r in page.models], "next_page_token": page.next_page_token}

    @app.get("/v1/models/{ref}", dependencies=[need(LOCALIZE)], tags=["models"], responses=answer(ModelOut))
    async def get_model(ref: str):
        return model_json(await asyncio.to_thread(core.get_model, ref))

    @app.put("/v1/models/{name}/aliases/{alias}", dependencies=[need(ADMIN)], tags=["models"], responses=answer(ModelOut))
    async def set_alias(name: str, alias: AliasName, body: AliasIn):
        return model_json(await asyncio.to_thread(core.set_alias, name, alias, body.version))

    @app.delete("/v1/models/{ref}", status_code=204, dependencies=[need(ADMIN)], tags=["models"],
                response_class=Response)
    async def delete_model(ref: VersionRef):
        await asyncio.to_thread(core.delete_model, ref)
        return Response(status_code=204)

    @app.get("/v1/regions:resolve", dependencies=[need(LOCALIZE)], tags=["models"], responses=answer(ResolveOut))
    async def resolve(lat: Latitude, lon: Longitude):
        recs = await asyncio.to_thread(core.resolve, lat, lon)
        return {"lat": lat, "lon": lon, "models": [model_json(r) for r in recs]}

    # -- operations

    @app.get("/healthz", tags=["ops"], responses=answer(HealthOut))
    async def healthz():
        return {"status": "ok"}

    @app.get("/readyz", tags=["ops"], responses=answer(ReadyOut))
    async def readyz():
        if core.ready and not core.draining:
            # Still ready when full (a full replica refuses frames with 503 + Retry-After and recovers
            # by itself); the capacity is here and in strm_at_capacity for autoscalers and people.
            b = core.batcher
            return {"status": "ready", "at_capacity": b.at_capacity,
                    "capacity": {"queued_frames": b.depth, "max_queued_frames": b.max_queue,
                                 "active_streams": core.active_streams}}
        status = "draining" if core.draining else ("failed" if core.load_error else "loading")
        return JSONResponse({"status": status, "error": core.load_error}, status_code=http_of(NotReady(status)))

    @app.get("/metrics", tags=["ops"], response_class=PlainTextResponse)
    async def metrics():
        return Response(core.metrics.render(), media_type="text/plain; version=0.0.4; charset=utf-8")

    add_operator_routes(app, core, auth, result_json)  # the operator page at / and its /v1 helpers
    app.add_middleware(BodyLimit, default=s.max_message_bytes,
                       per_path={"/v1/models": s.max_upload_bytes,
                                 "/v1/localize:video": s.max_video_bytes + _MULTIPART_SLACK})
    # Outermost: the key and its scope are checked before BodyLimit or a route reads any body.
    app.add_middleware(AuthFirst, auth=auth, routes=lambda: app.router.routes, reject=error_response,
                       on_reject=lambda path, code: core.metrics.requests.labels("rest", path, str(code)).inc())
    app.add_middleware(SecurityHeaders)  # outermost: on every answer, refusals included
    app.openapi = lambda: _with_security(app)
    return app


SECURITY_SCHEMES = {
    "bearer": {"type": "http", "scheme": "bearer", "description": "an API key: `Authorization: Bearer <key>`"},
    "apiKey": {"type": "apiKey", "in": "header", "name": "x-api-key", "description": "the same key as `x-api-key`"},
}


def _with_security(app: FastAPI) -> dict:
    """The OpenAPI document with the key schemes declared, and each route that needs a key saying so
    (with the scope it needs); routes without one (/, /metrics, /openapi.json, health) declare none."""
    if app.openapi_schema is not None:
        return app.openapi_schema
    from fastapi.openapi.utils import get_openapi

    from service.rest_auth import required_scope

    schema = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
    schema.setdefault("components", {})["securitySchemes"] = SECURITY_SCHEMES
    for route in app.routes:
        scope = required_scope(route)
        operations = schema.get("paths", {}).get(getattr(route, "path", None), {})
        for method in getattr(route, "methods", ()) or ():
            op = operations.get(method.lower())
            if op is None:
                continue
            if scope is None:
                op["security"] = []
            else:
                op["security"] = [{"bearer": []}, {"apiKey": []}]
                op["description"] = (op.get("description", "") + f"\n\nNeeds an API key with the `{scope}` scope.").strip()
    app.openapi_schema = schema
    return schema
