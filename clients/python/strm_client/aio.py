"""The asyncio gRPC client (grpc.aio), with the same reconnect-and-resume as the sync one.

    from strm_client.aio import AsyncClient

    async with AsyncClient("127.0.0.1:50051", api_key="...") as client:
        async for r in client.stream(frames, prior=(48.01, 11.01)):
            print(r.sequence, r.fix)

`frames` may be an async iterable, a sync iterable, a video path or a camera index (sync
sources are read in a worker thread).
"""

from __future__ import annotations

import asyncio
import time
from typing import Any, AsyncIterator, Iterable, Sequence

import grpc

from strm_client import bundle as _bundle
from strm_client._protos import localizer_pb2 as lpb
from strm_client._protos import localizer_pb2_grpc as lgrpc
from strm_client._protos import model_registry_pb2 as rpb
from strm_client._protos import model_registry_pb2_grpc as rgrpc
from strm_client._resume import (Backoff, ResumeState, StreamError, StreamOptions, frame_pb, policy_pb, prior_pb,
                                  stream_status)
from strm_client._pages import ModelPages
from strm_client.client import CHANNEL_OPTIONS, Event, _Targets, api_key_from_env
from strm_client.frames import JPEG, frames_of, to_frame
from strm_client.types import FrameResult, Model

_END = object()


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
        return await asyncio.to_thread(next, self._iter, _END)


class AsyncFixStream:
    def __init__(self, client: "AsyncClient", source: _Source, opts: StreamOptions, on_event: Event | None):
        self._client = client
        self._source = source
        self.state = ResumeState(opts)
        self._cond = asyncio.Condition()
        self._on_event = on_event or (lambda kind, info: None)

    @property
    def session_id(self) -> str | None:
        return self.state.session_id

    @property
    def reconnects(self) -> int:
        return self.state.reconnects

    def __aiter__(self) -> AsyncIterator[FrameResult]:
        return self._run()

    async def _requests(self, attempt: dict):
        st = self.state
        for req in [st.open_request(), *st.resend_requests()]:
            yield req
        while True:
            async with self._cond:
                await self._cond.wait_for(lambda: attempt["dead"] or not st.window_full)
                if attempt["dead"] or st.exhausted:
                    return
            try:
                frame = await self._source.next()
            except Exception as exc:
                attempt["source_error"] = exc
                return
            if frame is _END:
                st.exhausted = True
                return
            req = st.add(frame)
            if attempt["dead"]:
                return
            yield req

    async def _run(self):
        st = self.state
        backoff = Backoff(st.opts, time.monotonic)
        while not st.done:
            attempt = {"dead": False, "source_error": None}
            target = self._client._targets.current
            stub = lgrpc.LocalizerStub(self._client._targets.channel())
            call = stub.StreamLocalize(self._requests(attempt), metadata=self._client._metadata)
            got = False
            code = details = None
            try:
                async for resp in call:
                    async with self._cond:
                        result = st.accept(resp.result)
                        self._cond.notify_all()
                    got = True
                    backoff.reset()
                    if result is not None:
                        yield result
                if st.done:
                    return
                code, details = "UNAVAILABLE", "the server ended the stream early"
            except grpc.aio.AioRpcError as exc:
                code, details = stream_status(exc.code().name, exc.details() or "", exc.debug_error_string() or "")
            finally:
                async with self._cond:
                    attempt["dead"] = True
                    self._cond.notify_all()
                call.cancel()
            if attempt["source_error"] is not None:
                raise attempt["source_error"]
            delay, event = st.plan_reconnect(code, details, got, backoff, self._client._targets, target)
            self._on_event("reconnect", event)
            await asyncio.sleep(delay)


class AsyncClient:
    """grpc.aio client for the Localizer and ModelRegistry services (create it inside a running loop)."""

    def __init__(self, target: str | Sequence[str], api_key: str | None = None, *,
                 options: Sequence[tuple[str, Any]] = (), timeout_s: float = 60.0):
        self.api_key = api_key_from_env(api_key)
        self._metadata = (("authorization", f"Bearer {self.api_key}"),) if self.api_key else ()
        self._options = [*CHANNEL_OPTIONS, *options]
        self._targets = _Targets(target, lambda t: grpc.aio.insecure_channel(t, options=self._options))
        self.timeout_s = timeout_s

    async def close(self) -> None:
        for ch in self._targets.channels():
            await ch.close()
        self._targets.clear()

    async def __aenter__(self) -> "AsyncClient":
        return self

    async def __aexit__(self, *exc) -> None:
        await self.close()

    def stream(self, source: Any, *, prior=None, model: str | None = None, session_id: str | None = None,
               every_s: float | None = None, encoding: str = JPEG, gmp: str = "never", gmp_every_n: int = 1,
               gmp_format: str = "png", max_inflight: int = 8, reconnect_timeout_s: float = 60.0,
               on_event: Event | None = None) -> AsyncFixStream:
        """See Client.stream; iterate with `async for`."""
        opts = StreamOptions(prior=prior, model=model, session_id=session_id, gmp=gmp, gmp_every_n=gmp_every_n,
                             gmp_format=gmp_format, max_inflight=max_inflight, reconnect_timeout_s=reconnect_timeout_s)
        return AsyncFixStream(self, _Source(source, every_s, encoding), opts, on_event)

    async def _unary(self, method, request, retries: int = 3):
        for i in range(retries + 1):
            try:
                return await method(self._targets.channel())(request, metadata=self._metadata, timeout=self.timeout_s)
            except grpc.aio.AioRpcError as exc:
                if exc.code() != grpc.StatusCode.UNAVAILABLE or i == retries:
                    raise
                self._targets.rotate()
                await asyncio.sleep(0.1 * 2 ** i)

    async def localize(self, frames: Iterable[Any], *, prior=None, model: str | None = None, encoding: str = JPEG,
                       gmp: str = "never", gmp_every_n: int = 1) -> list[FrameResult]:
        req = lpb.LocalizeRequest(frames=[frame_pb(to_frame(f, encoding), i) for i, f in enumerate(frames)],
                                  model=model or "", gmp_policy=policy_pb(gmp, gmp_every_n, "png"))
        p = prior_pb(prior)
        if p is not None:
            req.prior.CopyFrom(p)
        resp = await self._unary(lambda ch: lgrpc.LocalizerStub(ch).Localize, req)
        return [FrameResult.from_pb(r) for r in resp.results]

    async def upload_model(self, bundle, aliases: Sequence[str] = (), chunk_bytes: int = 1 << 20) -> Model:
        blob = _bundle.bundle_bytes(bundle)

        async def requests():
            yield rpb.UploadModelRequest(metadata=rpb.UploadModelMetadata(aliases=list(aliases)))
            for c in _bundle.chunks(blob, chunk_bytes):
                yield rpb.UploadModelRequest(chunk=c)

        stub = rgrpc.ModelRegistryStub(self._targets.channel())
        resp = await stub.UploadModel(requests(), metadata=self._metadata, timeout=max(self.timeout_s, 300.0))
        return Model.from_pb(resp.model)

    async def list_models(self, name: str | None = None, include_retired: bool = False,
                          page_size: int = 0) -> list[Model]:
        """Every matching model, fetched page by page (see Client.list_models)."""
        pages = ModelPages(name, include_retired, page_size)
        while not pages.take(await self._unary(lambda ch: rgrpc.ModelRegistryStub(ch).ListModels, pages.request())):
            pass
        return pages.models

    async def get_model(self, ref: str) -> Model:
        resp = await self._unary(lambda ch: rgrpc.ModelRegistryStub(ch).GetModel, rpb.GetModelRequest(ref=ref))
        return Model.from_pb(resp.model)

    async def resolve(self, lat: float, lon: float) -> list[Model]:
        resp = await self._unary(lambda ch: rgrpc.ModelRegistryStub(ch).ResolveRegion,
                                 rpb.ResolveRegionRequest(lat=lat, lon=lon))
        return [Model.from_pb(m) for m in resp.models]


__all__ = ["AsyncClient", "AsyncFixStream", "StreamError"]
