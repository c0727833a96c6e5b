"""REST checks a request's key once: AuthFirst authorizes it from the headers and the handler is
handed that principal (service.auth.current_principal), on a real uvicorn over loopback."""

from __future__ import annotations

import asyncio
import socket
from types import SimpleNamespace

import httpx
import pytest
import uvicorn

from service.auth import Authenticator, Principal, hash_key
from service.metrics import Metrics
from service.rest.app import create_app
from service.settings import ApiKeyConfig, ServiceSettings

pytestmark = pytest.mark.service  # the REST app in-process, on a real socket


class CountingAuthenticator(Authenticator):
    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.checks: list[str] = []

    def authorize(self, key: str | None, scope: str) -> Principal:
        self.checks.append(scope)
        return super().authorize(key, scope)


def test_a_rest_request_checks_its_key_once_and_its_handler_gets_that_principal():
    auth = CountingAuthenticator([ApiKeyConfig(name="fleet-a", sha256=hash_key("key-a"), scopes=["localize"])])
    handed: list[Principal] = []

    async def list_sessions(principal: Principal, limit: int):
        handed.append(principal)
        return [("sess-0001", principal.name)]

    core = SimpleNamespace(settings=ServiceSettings(), metrics=Metrics(), list_sessions=list_sessions)

    async def run():
        sock = socket.socket()
        sock.bind(("127.0.0.1", 0))
        sock.listen()
        server = uvicorn.Server(uvicorn.Config(create_app(core, auth), log_level="warning", lifespan="off"))
        task = asyncio.create_task(server.serve(sockets=[sock]))
        while not server.started:
            await asyncio.sleep(0.01)
        try:
            async with httpx.AsyncClient(base_url=f"http://127.0.0.1:{sock.getsockname()[1]}", timeout=30) as http:
                ok = await http.get("/v1/sessions", headers={"Authorization": "Bearer key-a"})
                assert ok.status_code == 200, ok.text
                assert ok.json() == {"sessions": [{"session_id": "sess-0001"}]}
                assert auth.checks == ["localize"]  # AuthFirst's check; the handler's need() checks nothing
                assert [p.name for p in handed] == ["fleet-a"]

                refused = await http.get("/v1/sessions", headers={"Authorization": "Bearer wrong"})
                assert refused.status_code == 401 and refused.json()["error"] == "Unauthenticated"
                assert auth.checks == ["localize", "localize"] and len(handed) == 1  # refused before the handler

                assert (await http.get("/healthz")).status_code == 200
                assert len(auth.checks) == 2  # a route without a scope checks no key
        finally:
            server.should_exit = True
            await task

    asyncio.run(run())
