"""The REST app's middleware, each a pure ASGI class (outermost first, as create_app stacks them):

    SecurityHeaders   every answer says not to be framed, sniffed or to load anything from elsewhere
    AuthFirst         the key and the route's scope, from the headers, before any body byte is read
    BodyLimit         413 past the route's body limit
    RequestCount      strm_requests{api="rest"} by route and status

FastAPI parses a route's body (a multipart upload spools to disk) before it runs the route's
dependencies, so a key check in a dependency would come after a 1 GiB upload had been read.
`AuthFirst` finds the route the request will reach, reads the scope that route needs from its
`need(...)` dependency (service.rest.deps: the one declaration of a route's scope) and answers
401 / 403 from the headers alone, closing the connection so the server does not go on to read and
discard the body. Otherwise it sets `service.auth.current_principal`, which the route's `need`
hands to the handler: one key check per request.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

from fastapi.responses import JSONResponse, Response
from starlette.routing import BaseRoute, Match
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.auth import Authenticator, current_principal
from service.errors import RequestTooLarge
from service.metrics import Metrics
from service.rest.deps import required_scope
from service.rest.errors import error_body, http_of
from strm.bundle.errors import STRMError

__all__ = ["SECURITY_HEADERS", "AuthFirst", "BodyLimit", "RequestCount", "SecurityHeaders"]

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
    """Every answer (the page, the API, the refusals) says not to be framed, sniffed or to load
    anything from elsewhere."""

    def __init__(self, app: ASGIApp):
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)

        async def with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                present = {name.lower() for name, _ in message.get("headers", ())}
                message = {**message, "headers": [*message.get("headers", ()),
                                                  *(h for h in SECURITY_HEADERS if h[0] not in present)]}
            await send(message)

        await self.app(scope, receive, with_headers)


def _has_body(headers: Sequence[tuple[bytes, bytes]]) -> bool:
    for name, value in headers:
        if name == b"transfer-encoding" or (name == b"content-length" and value.strip() not in (b"", b"0")):
            return True
    return False


class AuthFirst:
    """The route's scope is checked from the headers before the app (and its body parser) runs; the
    principal is `current_principal` for the rest of the request."""

    def __init__(self, app: ASGIApp, auth: Authenticator, routes: Callable[[], Sequence[BaseRoute]],
                 reject: Callable[[STRMError], Response], on_reject: Callable[[str, int], None] | None = None):
        self.app, self.auth, self.routes, self.reject, self.on_reject = app, auth, routes, reject, on_reject

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        for route in self.routes():
            match, _ = route.matches(scope)
            if match is Match.FULL:
                needed = required_scope(route)
                if needed is not None:
                    try:
                        principal = self.auth.authorize(Authenticator.key_from_headers(
                            [(k.decode("latin-1"), v.decode("latin-1")) for k, v in scope.get("headers", ())]), needed)
                    except STRMError as exc:
                        response = self.reject(exc)
                        if _has_body(scope.get("headers", ())):
                            # The body stays unread: the connection cannot carry another request.
                            response.headers["connection"] = "close"
                        if self.on_reject is not None:
                            self.on_reject(getattr(route, "path", "unmatched"), response.status_code)
                        return await response(scope, receive, send)
                    token = current_principal.set(principal)
                    try:
                        return await self.app(scope, receive, send)
                    finally:
                        current_principal.reset(token)
                break
        return await self.app(scope, receive, send)


class BodyLimit:
    """413 past the limit, from Content-Length or while streaming the body. Routes that take files
    have their own limits (`per_path`); every other body is held to `default`."""

    def __init__(self, app: ASGIApp, default: int, per_path: dict[str, int]):
        self.app, self.default, self.per_path = app, default, per_path

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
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

        async def limited_receive() -> Message:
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

        async def tracking_send(message: Message) -> None:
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
    async def _reject(send: Send, limit: int, close: bool = False) -> None:
        too_large = RequestTooLarge(f"request body exceeds {limit} bytes")
        body = JSONResponse(error_body(too_large) | {"error": "PayloadTooLarge"}).body
        headers = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]
        if close:
            headers.append((b"connection", b"close"))
        await send({"type": "http.response.start", "status": http_of(too_large), "headers": headers})
        await send({"type": "http.response.body", "body": body})


class RequestCount:
    """Counts each answer the app gives by its route's path template (`unmatched` for none) and status."""

    def __init__(self, app: ASGIApp, metrics: Metrics):
        self.app, self.metrics = app, metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)

        async def counting_send(message: Message) -> None:
            if message["type"] == "http.response.start":
                # The router has put the route it chose in the scope by the time the answer starts.
                route = scope.get("route")
                self.metrics.requests.labels("rest", getattr(route, "path", "unmatched"), str(message["status"])).inc()
            await send(message)

        await self.app(scope, receive, counting_send)
