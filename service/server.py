"""One process, one event loop: the REST app (uvicorn) and the gRPC server share one core.

SIGTERM / SIGINT: readiness and health turn NOT_SERVING, streams stop taking frames, finish the
in-flight ones, persist their sessions and end with UNAVAILABLE ("resume with session_id"),
then both listeners stop within shutdown_grace_s.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import os
import signal
import socket
import sys
from pathlib import Path
from typing import cast

import h11
import uvicorn
from uvicorn.protocols.http.h11_impl import H11Protocol

from service.auth import Authenticator
from service.core import LocalizationCore
from service.grpc_api import GrpcServer
from service.registry_port import open_registry
from service.rest.app import create_app
from service.settings import ServiceSettings

log = logging.getLogger("strm.service")


class _Uvicorn(uvicorn.Server):
    """uvicorn without its own signal handling: this process handles SIGTERM once, for both servers."""

    @contextlib.contextmanager
    def capture_signals(self):
        yield

    def install_signal_handlers(self) -> None:  # uvicorn < 0.29
        pass


LINGER_BYTES = 256 << 10  # what a closing connection still reads (and drops) of a body in flight
LINGER_S = 2.0


class _LingeringTransport:
    """The connection's transport, whose close() lingers while the client is still sending a body
    the app refused (401/403/413 with `connection: close`): the answer is flushed and the write side
    shut (FIN), then up to LINGER_BYTES / LINGER_S of the body are read and dropped before the socket
    closes. Closing at once with unread bytes would send a RST, and the client, still writing, would
    lose the answer; reading the whole body is what AuthFirst is there to avoid."""

    def __init__(self, transport, protocol: _HeaderTimeoutH11):
        self.inner, self._protocol = transport, protocol

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def close(self) -> None:
        p = self._protocol
        if p.lingering or self.inner.is_closing():
            return
        if p.conn.their_state is not h11.SEND_BODY or not self.inner.can_write_eof():
            self.inner.close()
            return
        p.lingering, p.linger_left = True, LINGER_BYTES
        self.inner.write_eof()
        self.inner.resume_reading()
        p.loop.call_later(LINGER_S, self.inner.close)


class _HeaderTimeoutH11(H11Protocol):
    """uvicorn's h11 protocol plus a header timeout, which uvicorn lacks: a connection that has not
    finished a request's line and headers `header_timeout_s` after it opened (or after its last
    response, once it sends a byte of the next request) is closed. Without it, a slowloris client
    sending a header byte now and then holds its connection forever (any byte cancels uvicorn's
    keep-alive timer, and nothing re-arms it until a response). Its close() lingers (_LingeringTransport)."""

    header_timeout_s = 10.0
    lingering = False
    linger_left = 0
    _header_timer: asyncio.TimerHandle | None = None

    def connection_made(self, transport) -> None:
        self._socket_transport = transport
        # duck-typed: every attribute but close() is the socket transport's
        super().connection_made(cast(asyncio.Transport, _LingeringTransport(transport, self)))
        self._header_timer = self.loop.call_later(self.header_timeout_s, self._header_timeout)

    def data_received(self, data: bytes) -> None:
        if self.lingering:  # the answer is out; drop what the client still sends, up to a bound
            self.linger_left -= len(data)
            if self.linger_left <= 0:
                self._socket_transport.close()
            return
        super().data_received(data)
        waiting_for_head = self.conn.their_state is h11.IDLE
        if waiting_for_head and self._header_timer is None and not self.transport.is_closing():
            self._header_timer = self.loop.call_later(self.header_timeout_s, self._header_timeout)
        elif not waiting_for_head:
            self._cancel_header_timer()

    def connection_lost(self, exc) -> None:
        self._cancel_header_timer()
        self.lingering = False
        super().connection_lost(exc)

    def eof_received(self) -> None:
        if self.lingering:  # the client has sent all it will: done lingering
            self._socket_transport.close()
        super().eof_received()

    def _cancel_header_timer(self) -> None:
        if self._header_timer is not None:
            self._header_timer.cancel()
            self._header_timer = None

    def _header_timeout(self) -> None:
        self._header_timer = None
        if self.conn.their_state is h11.IDLE and not self.transport.is_closing():
            log.info("closing a REST connection that sent no complete request head in %.1f s", self.header_timeout_s)
            self.transport.close()


def _http_protocol(header_timeout_s: float) -> type[H11Protocol]:
    return type("HeaderTimeoutH11", (_HeaderTimeoutH11,), {"header_timeout_s": header_timeout_s})


def _bind(host: str, port: int) -> socket.socket:
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind((host, port))
    sock.listen(2048)
    sock.setblocking(False)
    return sock


def check_security(settings: ServiceSettings) -> None:
    if not settings.api_keys and not settings.allow_anonymous:
        raise SystemExit("strm serve: no API keys configured: set STRM_API_KEYS (sha256 digests; "
                         "`python -m service.auth new` makes one) or STRM_ALLOW_ANONYMOUS=true for development")


async def serve(settings: ServiceSettings, registry_factory=None, port_file: str | os.PathLike | None = None,
                stop: asyncio.Event | None = None) -> None:
    check_security(settings)
    factory = registry_factory or (lambda on_change: open_registry(settings, on_change))
    core = LocalizationCore(settings, factory)
    auth = Authenticator(settings.api_keys, settings.allow_anonymous)
    grpc_server = GrpcServer(core, auth, settings.host, settings.grpc_port)
    await grpc_server.start()
    sock = _bind(settings.host, settings.rest_port)
    rest = _Uvicorn(uvicorn.Config(create_app(core, auth), log_level="warning", lifespan="off", access_log=False,
                                   timeout_graceful_shutdown=max(1, int(settings.shutdown_grace_s)),
                                   http=_http_protocol(settings.http_header_timeout_s),
                                   # annotated int, used as call_later's delay: a float is what it takes
                                   timeout_keep_alive=settings.http_keepalive_timeout_s))  # type: ignore[arg-type]
    rest_task = asyncio.create_task(rest.serve(sockets=[sock]))
    await core.start()

    stop = stop or asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        with contextlib.suppress(NotImplementedError, RuntimeError):
            loop.add_signal_handler(sig, stop.set)
    while not rest.started and not rest_task.done():
        await asyncio.sleep(0.01)
    ports = {"rest": sock.getsockname()[1], "grpc": grpc_server.port, "pid": os.getpid()}
    if port_file:
        tmp = Path(f"{port_file}.tmp")
        tmp.write_text(json.dumps(ports))
        os.replace(tmp, port_file)
    log.info("strm serve: REST on %s:%d, gRPC on %s:%d", settings.host, ports["rest"], settings.host, ports["grpc"])

    stopper = asyncio.create_task(stop.wait())
    await asyncio.wait({stopper, rest_task}, return_when=asyncio.FIRST_COMPLETED)
    log.info("strm serve: draining (grace %.1f s)", settings.shutdown_grace_s)
    await grpc_server.begin_drain()
    await core.drain(settings.shutdown_grace_s)
    await grpc_server.stop(max(0.5, settings.shutdown_grace_s / 2))
    rest.should_exit = True
    with contextlib.suppress(Exception):
        await asyncio.wait_for(rest_task, timeout=max(1.0, settings.shutdown_grace_s))
    await core.close()
    stopper.cancel()
    if port_file:  # an exit report: the serving process must never have imported torch
        Path(port_file).write_text(json.dumps({**ports, "stopped": True, "torch_imported": "torch" in sys.modules}))
    log.info("strm serve: stopped")


def run(settings: ServiceSettings, port_file: str | None = None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    logging.getLogger("strm").setLevel(logging.INFO)
    asyncio.run(serve(settings, port_file=port_file))
    return 0
