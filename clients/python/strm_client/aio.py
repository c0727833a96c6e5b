"""The asyncio gRPC client (grpc.aio): the same methods as the sync `Client`, awaited.

    from strm_client.aio import AsyncClient

    async with AsyncClient("127.0.0.1:50051", api_key="...") as client:
        async for r in client.stream(frames, prior=(48.01, 11.01)):
            print(r.sequence, r.fix)

`frames` may be an async iterable, a sync iterable, a video path or a camera index (sync
sources are read in a worker thread).

Like client.py this is a thin driver of the one core: every call comes from
`strm_client._core` (GrpcCore) and the stream's logic from `strm_client._resume` (StreamLoop),
so reconnect-and-resume, retries and results are exactly the sync client's.
"""

from __future__ import annotations

import asyncio
from collections.abc import AsyncGenerator, AsyncIterator, Iterable, Sequence
from typing import Any

import grpc

from strm_client._core import CoreSettings, Event, GrpcCore, Operation, Sleep, step
from strm_client._resume import Attempt, StreamError, StreamLoop, StreamOptions
from strm_client.frames import JPEG, frames_of, to_frame
from strm_client.types import FrameResult, Model
from strm_protos import localizer_pb2_grpc as lgrpc

_END = object()


def _next_or_end(it: Any) -> Any:
    return next(it, _END)


class _Source:
    """One interface over async and sync frame sources."""

    def __init__(self, source: Any, every_s: float | None, encoding: str):
        if hasattr(source, "__aiter__"):
            self._aiter = source.__aiter__()
            self._iter = None
        else:
            self._aiter = None
            self._iter = iter(frames_of(source, every_s, encoding))
        self.encoding = encoding

    async def next(self):
        if self._aiter is not None:
            try:
                return to_frame(await self._aiter.__anext__(), self.encoding)
            except StopAsyncIteration:
                return _END
        return await asyncio.to_thread(_next_or_end, self._iter)


class AsyncFixStream:
    """An async iterator of FrameResults, one per source frame, in order, across reconnects
    (FixStream's attributes: `session_id`, `reconnects`, `state`)."""

    def __init__(self, client: AsyncClient, source: _Source, opts: StreamOptions, on_event: Event | None):
        self._core = client._core
        self._source = source
        self._loop = StreamLoop(opts, self._core.targets, on_event)
        self._cond: asyncio.Condition | None = None  # made in the running loop, on first use
        self._iter = self._run()

    @property
    def state(self):
        return self._loop.state

    @property
    def session_id(self) -> str | None:
        return self._loop.state.session_id

    @property
    def reconnects(self) -> int:
        return self._loop.state.reconnects

    def __aiter__(self) -> AsyncFixStream:
        return self

    async def __anext__(self) -> FrameResult:
        return await self._iter.__anext__()

    async def close(self) -> None:
        """Stop streaming (the call is cancelled; frames not yet answered get no answer)."""
        await self._iter.aclose()

    async def _requests(self, att: Attempt) -> AsyncIterator:
        loop, cond = self._loop, self._cond
        assert cond is not None, "_run makes the condition before it sends any request"
        for first in loop.first_requests(att):
            yield first
        while True:
            async with cond:
                await cond.wait_for(lambda: loop.may_read(att))
                if loop.should_stop(att):
                    return
            try:
                frame = await self._source.next()
            except Exception as exc:  # a broken source ends the stream with its own error
                loop.source_failed(att, exc)
                return
            if frame is _END:
                loop.source_ended()
                return
            req = loop.add(att, frame)
            if req is None:
                return
            yield req

    async def _run(self) -> AsyncGenerator[FrameResult, None]:
        loop, core = self._loop, self._core
        self._cond = asyncio.Condition()
        while not loop.done:
            att = loop.attempt()
            call = lgrpc.LocalizerStub(core.targets.channel()).StreamLocalize(self._requests(att),
                                                                              metadata=core.metadata)
            try:
                async for resp in call:
                    async with self._cond:
                        result = loop.answer(att, resp)
                        self._cond.notify_all()
                    if result is not None:
                        yield result
                loop.ended(att)
            except grpc.RpcError as exc:  # grpc.aio.AioRpcError
                loop.failed(att, exc)
            finally:
                async with self._cond:
                    att.dead = True
                    self._cond.notify_all()
                call.cancel()
            delay = loop.after(att)
            if delay is None:
                return
            await asyncio.sleep(delay)


class AsyncClient(CoreSettings):
    """grpc.aio client for the Localizer and ModelRegistry services (create it inside a running loop)."""

    def __init__(self, target: str | Sequence[str], api_key: str | None = None, *,
                 options: Sequence[tuple[str, Any]] = (), timeout_s: float = 60.0):
        self._core = GrpcCore(target, api_key, lambda t, opts: grpc.aio.insecure_channel(t, options=opts), options,
                              timeout_s)

    async def _run(self, op: Operation):
        """Carry out an operation of the core (see Client._run), awaiting its calls and sleeps."""
        value = error = None
        while True:
            finished, cmd = step(op, value, error)
            if finished:
                return cmd
            value = error = None
            if isinstance(cmd, Sleep):
                await asyncio.sleep(cmd.seconds)
                continue
            method, request, kwargs = self._core.invoke(cmd)
            try:
                value = await method(request, **kwargs)
            except grpc.RpcError as exc:  # grpc.aio.AioRpcError
                error = exc

    # -- lifecycle

    async def close(self) -> None:
        for ch in self._core.targets.channels():
            await ch.close()
        self._core.targets.clear()

    async def __aenter__(self) -> AsyncClient:
        return self

    async def __aexit__(self, *exc) -> None:
        await self.close()

    # -- streaming

    def stream(self, source: Any, *, prior=None, model: str | None = None, session_id: str | None = None,
               every_s: float | None = None, encoding: str = JPEG, gmp: str = "never", gmp_every_n: int = 1,
               gmp_format: str = "png", max_inflight: int = 8, reconnect_timeout_s: float = 60.0,
               on_event: Event | None = None) -> AsyncFixStream:
        """See Client.stream; iterate with `async for` (an async iterable of frames works as a source)."""
        opts = StreamOptions(prior=prior, model=model, session_id=session_id, gmp=gmp, gmp_every_n=gmp_every_n,
                             gmp_format=gmp_format, max_inflight=max_inflight, reconnect_timeout_s=reconnect_timeout_s)
        return AsyncFixStream(self, _Source(source, every_s, encoding), opts, on_event)

    # -- unary

    async def localize(self, frames: Iterable[Any], *, prior=None, model: str | None = None, encoding: str = JPEG,
                       gmp: str = "never", gmp_every_n: int = 1) -> list[FrameResult]:
        """See Client.localize."""
        return await self._run(self._core.localize(frames, prior, model, encoding, gmp, gmp_every_n))

    # -- model registry

    async def upload_model(self, bundle, aliases: Sequence[str] = (), chunk_bytes: int = 1 << 20) -> Model:
        """See Client.upload_model."""
        return await self._run(self._core.upload_model(bundle, aliases, chunk_bytes))

    async def list_models(self, name: str | None = None, include_retired: bool = False,
                          page_size: int = 0) -> list[Model]:
        """See Client.list_models."""
        return await self._run(self._core.list_models(name, include_retired, page_size))

    async def get_model(self, ref: str) -> Model:
        """See Client.get_model."""
        return await self._run(self._core.get_model(ref))

    async def resolve(self, lat: float, lon: float) -> list[Model]:
        """See Client.resolve."""
        return await self._run(self._core.resolve(lat, lon))

    async def set_alias(self, name: str, alias: str, version: int) -> Model:
        """See Client.set_alias."""
        return await self._run(self._core.set_alias(name, alias, version))

    async def delete_model(self, ref: str) -> None:
        """See Client.delete_model."""
        return await self._run(self._core.delete_model(ref))

    async def wait_ready(self, timeout_s: float = 30.0) -> None:
        """See Client.wait_ready."""
        return await self._run(self._core.wait_ready(timeout_s))


__all__ = ["AsyncClient", "AsyncFixStream", "StreamError"]
