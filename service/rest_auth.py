"""REST authentication before any byte of the body is read.

FastAPI parses a route's body (a multipart upload spools to disk) before it runs the route's
dependencies, so a key check in a dependency alone would come after a 1 GiB upload had been
read. `AuthFirst` is a pure ASGI middleware: it finds the route the request will reach, reads
the scope that route needs from its `need(...)` dependency (the one declaration of a route's
scope) and answers 401 / 403 from the headers alone, closing the connection so the server
does not go on to read and discard the body.
"""

from __future__ import annotations

from typing import Callable

from fastapi import Depends, Request
from starlette.routing import Match

from service.auth import Authenticator, Principal
from strm.bundle.errors import STRMError


def need(auth: Authenticator, scope: str):
    """The dependency that declares (and, behind AuthFirst, re-checks) the scope a route needs; its
    value is the Principal."""

    async def dep(request: Request) -> Principal:
        return auth.authorize(Authenticator.key_from_headers(request.headers), scope)

    dep.required_scope = scope  # type: ignore[attr-defined]
    return Depends(dep)


def required_scope(route) -> str | None:
    """The scope of the route's `need(...)`, whether it is declared in the decorator's dependencies or
    as a parameter (`principal: Principal = need(LOCALIZE)`): FastAPI's dependency tree holds both."""
    dependant = getattr(route, "dependant", None)
    stack = list(dependant.dependencies) if dependant is not None else []
    while stack:
        dependency = stack.pop()
        scope = getattr(dependency.call, "required_scope", None)
        if scope is not None:
            return scope
        stack.extend(dependency.dependencies)
    return None


def _has_body(headers) -> bool:
    for name, value in headers:
        if name == b"transfer-encoding" or (name == b"content-length" and value.strip() not in (b"", b"0")):
            return True
    return False


class AuthFirst:
    """Pure ASGI: the route's scope is checked from the headers before the app (and its body parser) runs."""

    def __init__(self, app, auth: Authenticator, routes: Callable[[], list], reject: Callable[[STRMError], object],
                 on_reject: Callable[[str, int], None] | None = None):
        self.app, self.auth, self.routes, self.reject, self.on_reject = app, auth, routes, reject, on_reject

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        for route in self.routes():
            match, _ = route.matches(scope)
            if match is Match.FULL:
                needed = required_scope(route)
                if needed is not None:
                    try:
                        self.auth.authorize(Authenticator.key_from_headers(
                            [(k.decode("latin-1"), v.decode("latin-1")) for k, v in scope.get("headers", ())]), needed)
                    except STRMError as exc:
                        response = self.reject(exc)
                        if _has_body(scope.get("headers", ())):
                            # The body stays unread: the connection cannot carry another request.
                            response.headers["connection"] = "close"
                        if self.on_reject is not None:
                            self.on_reject(getattr(route, "path", "unmatched"), response.status_code)
                        return await response(scope, receive, send)
                break
        return await self.app(scope, receive, send)
