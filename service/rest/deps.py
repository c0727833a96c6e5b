"""What a REST handler is given besides its request: the core (from `app.state`) and the principal
its key authenticated as.

A route declares the scope it needs once, with `need(scope)` (as a parameter, `principal: Principal =
need(LOCALIZE)`, or in the decorator's `dependencies=`). `AuthFirst` (service.rest.middleware) reads
that declaration, checks the key from the headers before any body is read and sets
`service.auth.current_principal`; `need` hands the handler that principal: the key is checked once.
"""

from __future__ import annotations

from typing import Annotated, Any

import fastapi.routing
from fastapi import Depends, FastAPI, Request
from starlette.routing import BaseRoute

from service.auth import Principal, current_principal
from service.core import LocalizationCore

# Newer FastAPI keeps an included router as one entry of app.routes, and says what it holds; older
# FastAPI copies an included router's routes into app.routes (and has no iter_route_contexts).
iter_route_contexts = getattr(fastapi.routing, "iter_route_contexts", None)

__all__ = ["CoreDep", "core_of", "need", "required_scope", "served_routes"]


def core_of(request: Request) -> LocalizationCore:
    return request.app.state.core


CoreDep = Annotated[LocalizationCore, Depends(core_of)]


def need(scope: str) -> Any:
    """The dependency that declares the scope a route needs; its value is the Principal AuthFirst
    authenticated for this request."""

    async def principal() -> Principal:
        try:
            return current_principal.get()
        except LookupError:  # a wiring fault, not the client's: the route was reached without AuthFirst
            raise RuntimeError(f"a route that needs {scope!r} was reached without AuthFirst") from None

    principal.required_scope = scope  # type: ignore[attr-defined]  # a mark on the function, read by required_scope
    return Depends(principal)


def required_scope(route: BaseRoute) -> str | None:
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


def served_routes(app: FastAPI) -> list[BaseRoute]:
    """Every route the app serves, its routers' included, in the order the app tries them."""
    if iter_route_contexts is None:
        return list(app.router.routes)
    return [context.original_route for context in iter_route_contexts(app.router.routes)]
