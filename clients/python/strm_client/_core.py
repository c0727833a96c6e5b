"""The gRPC client's one core, run by two thin drivers: `Client` (client.py) and `AsyncClient` (aio.py).

Each call is written once here, as an *operation* (a GrpcCore method returning a generator): it
builds the request, yields an `Rpc` (one call on the current target) or a `Sleep`, is sent the
response back (or has the call's grpc.RpcError thrown in), and returns the typed result
(types.py). Retrying an UNAVAILABLE on the next replica, ListModels' pages and wait_ready's
polling are part of the operation, so both clients behave the same. A driver only carries the
commands out, the sync one by calling and sleeping, the asyncio one by awaiting:

    def _run(self, op):                    # Client._run; AsyncClient._run awaits the call and the sleep
        value = error = None
        while True:
            finished, cmd = step(op, value, error)      # send the answer in, or throw the error in
            if finished:
                return cmd                              # the operation's result
            value = error = None
            if isinstance(cmd, Sleep): time.sleep(cmd.seconds); continue
            method, request, kwargs = self._core.invoke(cmd)
            try: value = method(request, **kwargs)
            except grpc.RpcError as exc: error = exc

as REST's `_Calls` (rest.py) describe each endpoint once for its two transports. The stream's
logic (resume, replay of unanswered frames, backpressure) is likewise one `StreamLoop`
(_resume.py), driven by a threaded FixStream and an asyncio AsyncFixStream.
Nothing in this module does I/O.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Generator, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

import grpc

from strm_client import bundle as _bundle
from strm_client._pages import ModelPages
from strm_client._resume import code_name, frame_pb, policy_pb, prior_pb
from strm_client.frames import to_frame
from strm_client.types import FrameResult, Model
from strm_protos import localizer_pb2 as lpb
from strm_protos import localizer_pb2_grpc as lgrpc
from strm_protos import model_registry_pb2 as rpb
from strm_protos import model_registry_pb2_grpc as rgrpc

CHANNEL_OPTIONS = [
    ("grpc.max_receive_message_length", 64 << 20),
    ("grpc.max_send_message_length", 64 << 20),
    ("grpc.keepalive_time_ms", 60_000),
    ("grpc.keepalive_timeout_ms", 10_000),
    ("grpc.enable_retries", 0),  # the client does its own resume
]
UNARY_RETRIES = 3  # an UNAVAILABLE unary call is retried this often, each time on the next target
UPLOAD_TIMEOUT_S = 300.0  # at least this long for an upload, whatever the client's timeout_s

Event = Callable[[str, dict], None]


def api_key_from_env(api_key: str | None) -> str | None:
    return api_key if api_key is not None else os.environ.get("STRM_API_KEY") or None


class _Targets:
    """Round-robin over replica addresses, one channel each (created lazily)."""

    def __init__(self, target: str | Sequence[str], make_channel):
        self.targets = [target] if isinstance(target, str) else list(target)
        if not self.targets:
            raise ValueError("give at least one server address")
        self.i = 0
        self._make = make_channel
        self._channels: dict[str, Any] = {}

    @property
    def current(self) -> str:
        return self.targets[self.i]

    def channel(self):
        t = self.current
        if t not in self._channels:
            self._channels[t] = self._make(t)
        return self._channels[t]

    def rotate(self) -> None:
        self.i = (self.i + 1) % len(self.targets)

    def channels(self):
        return list(self._channels.values())

    def clear(self) -> None:
        self._channels.clear()


# -- the commands an operation yields


@dataclass(frozen=True)
class Rpc:
    """One call on the current target: `stub(channel).<method>(request, ...)`. For a client-streaming
    method `requests` (a function giving a fresh iterator of messages) stands for `request`."""

    stub: type
    method: str
    request: Any = None
    requests: Callable[[], Iterator[Any]] | None = field(default=None, compare=False)
    timeout_s: float | None = None  # None: the client's timeout_s
    wait_for_ready: bool = False


@dataclass(frozen=True)
class Sleep:
    seconds: float


Command = Rpc | Sleep
Operation = Generator[Command, Any, Any]


class GrpcCore:
    """What both gRPC clients share: targets, credentials, timeouts, and every call as an operation."""

    def __init__(self, target: str | Sequence[str], api_key: str | None, make_channel: Callable[[str, list], Any],
                 options: Sequence[tuple[str, Any]], timeout_s: float):
        self.api_key = api_key_from_env(api_key)
        self.metadata = (("authorization", f"Bearer {self.api_key}"),) if self.api_key else ()
        self.options = [*CHANNEL_OPTIONS, *options]
        self.targets = _Targets(target, lambda t: make_channel(t, self.options))
        self.timeout_s = timeout_s

    def invoke(self, cmd: Rpc) -> tuple[Callable, Any, dict]:
        """The callable for `cmd` on the current target, its request (or request iterator), its keywords."""
        method = getattr(cmd.stub(self.targets.channel()), cmd.method)
        request = cmd.requests() if cmd.requests is not None else cmd.request
        kwargs: dict = {"metadata": self.metadata, "timeout": cmd.timeout_s if cmd.timeout_s is not None else self.timeout_s}
        if cmd.wait_for_ready:
            kwargs["wait_for_ready"] = True
        return method, request, kwargs

    # -- building blocks

    def unary(self, stub: type, method: str, request, retries: int = UNARY_RETRIES) -> Operation:
        """One call; an UNAVAILABLE (replica gone, draining, not ready) is retried on the next target."""
        for i in range(retries + 1):
            try:
                return (yield Rpc(stub, method, request))
            except grpc.RpcError as exc:
                if code_name(exc) != "UNAVAILABLE" or i == retries:
                    raise
                self.targets.rotate()
                yield Sleep(0.1 * 2 ** i)
        raise AssertionError("unreachable")  # pragma: no cover

    # -- the calls, each once

    def localize(self, frames: Iterable[Any], prior, model: str | None, encoding: str, gmp: str,
                 gmp_every_n: int) -> Operation:
        req = lpb.LocalizeRequest(frames=[frame_pb(to_frame(f, encoding), i) for i, f in enumerate(frames)],
                                  model=model or "", gmp_policy=policy_pb(gmp, gmp_every_n, "png"))
        p = prior_pb(prior)
        if p is not None:
            req.prior.CopyFrom(p)
        resp = yield from self.unary(lgrpc.LocalizerStub, "Localize", req)
        return [FrameResult.from_pb(r) for r in resp.results]

    def upload_model(self, bundle, aliases: Sequence[str], chunk_bytes: int) -> Operation:
        blob = _bundle.bundle_bytes(bundle)

        def requests():
            yield rpb.UploadModelRequest(metadata=rpb.UploadModelMetadata(aliases=list(aliases)))
            for c in _bundle.chunks(blob, chunk_bytes):
                yield rpb.UploadModelRequest(chunk=c)

        # Not retried: an upload the server took but whose answer was lost would come back VersionExists.
        resp = yield Rpc(rgrpc.ModelRegistryStub, "UploadModel", requests=requests,
                         timeout_s=max(self.timeout_s, UPLOAD_TIMEOUT_S))
        return Model.from_pb(resp.model)

    def list_models(self, name: str | None, include_retired: bool, page_size: int) -> Operation:
        pages = ModelPages(name, include_retired, page_size)
        while not pages.take((yield from self.unary(rgrpc.ModelRegistryStub, "ListModels", pages.request()))):
            pass
        return pages.models

    def get_model(self, ref: str) -> Operation:
        resp = yield from self.unary(rgrpc.ModelRegistryStub, "GetModel", rpb.GetModelRequest(ref=ref))
        return Model.from_pb(resp.model)

    def resolve(self, lat: float, lon: float) -> Operation:
        resp = yield from self.unary(rgrpc.ModelRegistryStub, "ResolveRegion", rpb.ResolveRegionRequest(lat=lat, lon=lon))
        return [Model.from_pb(m) for m in resp.models]

    def set_alias(self, name: str, alias: str, version: int) -> Operation:
        resp = yield from self.unary(rgrpc.ModelRegistryStub, "SetAlias",
                                     rpb.SetAliasRequest(name=name, alias=alias, version=int(version)))
        return Model.from_pb(resp.model)

    def delete_model(self, ref: str) -> Operation:
        yield from self.unary(rgrpc.ModelRegistryStub, "DeleteModel", rpb.DeleteModelRequest(ref=ref))
        return None

    def wait_ready(self, timeout_s: float, clock: Callable[[], float] = time.monotonic) -> Operation:
        """Until the current target answers a ListModels (its registry is loaded): each try waits for
        the channel to connect (wait_for_ready) within what is left of `timeout_s`; the last error is
        raised once that is spent (DEADLINE_EXCEEDED when nothing ever answered)."""
        deadline = clock() + timeout_s
        while True:
            try:
                yield Rpc(rgrpc.ModelRegistryStub, "ListModels", rpb.ListModelsRequest(page_size=1),
                          timeout_s=max(0.1, deadline - clock()), wait_for_ready=True)
                return None
            except grpc.RpcError:
                if clock() >= deadline:
                    raise
                yield Sleep(0.1)


class CoreSettings:
    """What both gRPC clients expose of their GrpcCore (`self._core`)."""

    _core: GrpcCore

    @property
    def api_key(self) -> str | None:
        return self._core.api_key

    @property
    def timeout_s(self) -> float:
        """Seconds each unary call may take (an upload at least 300 s)."""
        return self._core.timeout_s

    @timeout_s.setter
    def timeout_s(self, value: float) -> None:
        self._core.timeout_s = value


def step(op: Operation, value: Any = None, error: BaseException | None = None) -> tuple[bool, Any]:
    """Advance `op` by one step: (True, its result) when it returned, else (False, the next command)."""
    try:
        cmd = op.throw(error) if error is not None else op.send(value)
    except StopIteration as stop:
        return True, stop.value
    return False, cmd


__all__ = ["CHANNEL_OPTIONS", "CoreSettings", "Event", "GrpcCore", "Operation", "Rpc", "Sleep", "api_key_from_env", "step"]
