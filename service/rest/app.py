"""The REST app: one router per resource over service.core, the core in `app.state`, errors mapped by
service.errors.ERROR_CODES (service.rest.errors).

OpenAPI at /openapi.json. Every /v1 route needs an API key (`Authorization: Bearer <key>`),
checked once with its scope from the headers before any body is read (service.rest.middleware.AuthFirst);
/healthz, /readyz and /metrics do not.
"""

from __future__ import annotations

from fastapi import FastAPI

from service.auth import Authenticator
from service.core import LocalizationCore
from service.rest import localize, models, operator_page, ops, sessions
from service.rest.deps import required_scope, served_routes
from service.rest.errors import ERROR_RESPONSES, add_error_handlers, error_response
from service.rest.middleware import AuthFirst, BodyLimit, RequestCount, SecurityHeaders

__all__ = ["SECURITY_SCHEMES", "create_app"]

_MULTIPART_SLACK = 64 << 10  # the form's other fields and part headers around an upload


def create_app(core: LocalizationCore, auth: Authenticator) -> FastAPI:
    app = FastAPI(title="strm localisation service", version="1", openapi_url="/openapi.json",
                  description="Vision-based localisation over a database of regional STRMs.",
                  responses=ERROR_RESPONSES)
    app.state.core = core  # what service.rest.deps.CoreDep hands the handlers
    add_error_handlers(app)
    for resource in (localize, sessions, models, ops, operator_page):
        app.include_router(resource.router)
    app.mount("/ui", operator_page.static_files(), name="ui")

    s = core.settings
    app.add_middleware(RequestCount, metrics=core.metrics)
    app.add_middleware(BodyLimit, default=s.max_message_bytes,
                       per_path={"/v1/models": s.max_upload_bytes,
                                 "/v1/localize:video": s.max_video_bytes + _MULTIPART_SLACK})
    # Outside BodyLimit: the key and its scope are checked before BodyLimit or a route reads any body.
    app.add_middleware(AuthFirst, auth=auth, routes=lambda: served_routes(app), reject=error_response,
                       on_reject=lambda path, code: core.metrics.requests.labels("rest", path, str(code)).inc())
    app.add_middleware(SecurityHeaders)  # outermost: on every answer, refusals included
    app.openapi = lambda: _with_security(app)  # type: ignore[method-assign]  # FastAPI's documented override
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

    schema = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
    schema.setdefault("components", {})["securitySchemes"] = SECURITY_SCHEMES
    for route in served_routes(app):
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
