"""REST error answers: the JSON of an error (service/errors.py's one table gives its status), the
documented error responses, and the app's exception handlers."""

from __future__ import annotations

import math

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel, Field
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Match
from starlette.types import Scope

from model_registry.errors import ValidationFailed
from service.errors import RPC_CODE, Unauthenticated, codes_of
from service.rest.deps import served_routes
from strm.bundle import errors as E

__all__ = ["ERROR_RESPONSES", "ErrorBody", "add_error_handlers", "allowed_methods", "error_body", "error_response",
           "finite_or_none", "http_of"]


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


def allowed_methods(app: FastAPI, scope: Scope) -> list[str]:
    """Every method some route serves at this path (Starlette's 405 names only the first route's)."""
    methods: set[str] = set()
    for route in served_routes(app):
        route_methods = getattr(route, "methods", None)
        if route_methods and route.matches(scope)[0] is not Match.NONE:  # PARTIAL: the path, not the method
            methods |= set(route_methods)
    return sorted(methods)


async def _strm_error(request: Request, exc: Exception) -> JSONResponse:
    return error_response(exc)


async def _bad_request(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, RequestValidationError)
    # The same body as ValidationFailed: a message a person can read, one reason per field.
    reasons = [f"{'.'.join(str(p) for p in e.get('loc', ()))}: {e.get('msg', 'invalid')}" for e in exc.errors()]
    failed = ValidationFailed(reasons, subject="request")
    return JSONResponse(error_body(failed) | {"message": "invalid request: " + "; ".join(reasons)[:2000]},
                        status_code=http_of(failed))


async def _http_error(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, StarletteHTTPException)
    message = exc.detail if isinstance(exc.detail, str) else str(exc.detail)
    if exc.status_code == 404 and message == "Not Found":
        message = f"no route {request.url.path}"
    headers = dict(getattr(exc, "headers", None) or {})
    if exc.status_code == 405:
        message = f"{request.method} is not allowed on {request.url.path}"
        # Starlette's own Allow names the one route it matched; ours every method of the path, once.
        headers = {k: v for k, v in headers.items() if k.lower() != "allow"}
        headers["allow"] = ", ".join(allowed_methods(request.app, request.scope))
    body: dict[str, str | int] = {"error": type(exc).__name__, "message": message}
    rpc = {404: "NOT_FOUND", 405: "UNIMPLEMENTED"}.get(exc.status_code)  # what gRPC says for no such route
    if rpc:
        body |= {"rpc": rpc, "rpc_code": RPC_CODE[rpc]}
    return JSONResponse(body, status_code=exc.status_code, headers=headers or None)


def add_error_handlers(app: FastAPI) -> None:
    app.add_exception_handler(E.STRMError, _strm_error)
    app.add_exception_handler(RequestValidationError, _bad_request)
    app.add_exception_handler(StarletteHTTPException, _http_error)
