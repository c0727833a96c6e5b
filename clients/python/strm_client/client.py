"""The synchronous gRPC client: streaming with reconnect-and-resume, unary localize, the model registry.

    from strm_client import Client

    with Client("127.0.0.1:50051", api_key="...") as client:
        for r in client.stream("drive.mp4", prior=(48.01, 11.01), every_s=1.0):
            print(r.sequence, r.fix)

`target` may be a list of replicas (`["a:50051", "b:50051"]`): each reconnect moves to the next,
so a stream survives the loss of a replica when the sessions live in Redis. Behind a gRPC-aware
proxy (Envoy, a Kubernetes headless Service) give the one proxy address.

This module is a thin driver: every call is written once in `strm_client._core` (GrpcCore) and
the stream's logic once in `strm_client._resume` (StreamLoop); `strm_client.aio` drives the
same core with grpc.aio. A failed call raises the grpc.RpcError (`strm_client.code_of` gives its
google.rpc code, as for a RestError); a stream that cannot go on raises StreamError.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Generator, Iterable, Iterator, Sequence
from typing import Any

import grpc

from strm_client._core import CHANNEL_OPTIONS, CoreSettings, Event, GrpcCore, Operation, Sleep, api_key_from_env, step
from strm_client._resume import Attempt, StreamError, StreamLoop, StreamOptions
from strm_client.frames import JPEG, Frame, frames_of
from strm_client.types import FrameResult, Model
from strm_protos import localizer_pb2 as lpb
from strm_protos import localizer_pb2_grpc as lgrpc


class FixStream:
    """An iterator of FrameResults, one per source frame, in order, across reconnects.

    Attributes while iterating: `session_id`, `reconnects`, `state` (the ResumeState)."""

    def __init__(self, client: Client, source: Iterator[Frame], opts: StreamOptions, on_event: Event | None):
        self._core = client._core
        self._source = source
        self._loop = StreamLoop(opts, self._core.targets, on_event)
        self._cond = threading.Condition()  # the request side runs on grpc's thread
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

    def __iter__(self) -> FixStream:
        return self

    def __next__(self) -> FrameResult:
        return next(self._iter)

    def close(self) -> None:
        """Stop streaming (the call is cancelled; frames not yet answered get no answer)."""
        self._iter.close()

    def _requests(self, att: Attempt) -> Iterator[lpb.StreamLocalizeRequest]:
        loop, cond = self._loop, self._cond
        with cond:
            first = loop.first_requests(att)
        yield from first
        while True:
            with cond:
                while not loop.may_read(att):
                    cond.wait(0.1)
                if loop.should_stop(att):
                    return
            try:
                frame = next(self._source)
            except StopIteration:
                with cond:
                    loop.source_ended()
                return
            except Exception as exc:  # a broken source ends the stream with its own error
                loop.source_failed(att, exc)
                return
            with cond:
                req = loop.add(att, frame)
            if req is None:
                return
            yield req

    def _run(self) -> Generator[FrameResult, None, None]:
        loop, core = self._loop, self._core
        while not loop.done:
            att = loop.attempt()
            call = lgrpc.LocalizerStub(core.targets.channel()).StreamLocalize(self._requests(att),
                                                                              metadata=core.metadata)
            try:
                for resp in call:
                    with self._cond:
                        result = loop.answer(att, resp)
                        self._cond.notify_all()
                    if result is not None:
                        yield result
                loop.ended(att)
            except grpc.RpcError as exc:
                loop.failed(att, exc)
            finally:
                with self._cond:
                    att.dead = True
                    self._cond.notify_all()
                call.cancel()
            delay = loop.after(att)
            if delay is None:
                return
            time.sleep(delay)


class Client(CoreSettings):
    """gRPC client for the Localizer and ModelRegistry services."""

    def __init__(self, target: str | Sequence[str], api_key: str | None = None, *,
                 options: Sequence[tuple[str, Any]] = (), timeout_s: float = 60.0):
        self._core = GrpcCore(target, api_key, lambda t, opts: grpc.insecure_channel(t, options=opts), options,
                              timeout_s)

    def _run(self, op: Operation):
        """Carry out an operation of the core: its calls, its sleeps; its result."""
        value = error = None
        while True:
            finished, cmd = step(op, value, error)
            if finished:
                return cmd
            value = error = None
            if isinstance(cmd, Sleep):
                time.sleep(cmd.seconds)
                continue
            method, request, kwargs = self._core.invoke(cmd)
            try:
                value = method(request, **kwargs)
            except grpc.RpcError as exc:
                error = exc

    # -- lifecycle

    def close(self) -> None:
        for ch in self._core.targets.channels():
            ch.close()
        self._core.targets.clear()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- streaming

    def stream(self, source: Any, *, prior=None, model: str | None = None, session_id: str | None = None,
               every_s: float | None = None, encoding: str = JPEG, gmp: str = "never", gmp_every_n: int = 1,
               gmp_format: str = "png", max_inflight: int = 8, reconnect_timeout_s: float = 60.0,
               on_event: Event | None = None) -> FixStream:
        """Stream a video file (path), a camera (int) or an iterable of frames; one FrameResult per frame.

        `prior` (lat, lon[, accuracy_m]) picks the first model; `model` pins one. On UNAVAILABLE,
        ABORTED or RESOURCE_EXHAUSTED the stream reconnects (to the next target) and resumes the
        same session, resending the unanswered frames: no fix is lost or delivered twice."""
        opts = StreamOptions(prior=prior, model=model, session_id=session_id, gmp=gmp, gmp_every_n=gmp_every_n,
                             gmp_format=gmp_format, max_inflight=max_inflight, reconnect_timeout_s=reconnect_timeout_s)
        return FixStream(self, iter(frames_of(source, every_s, encoding)), opts, on_event)

    # -- unary

    def localize(self, frames: Iterable[Any], *, prior=None, model: str | None = None, encoding: str = JPEG,
                 gmp: str = "never", gmp_every_n: int = 1) -> list[FrameResult]:
        """A whole image sequence in one call (no stored session): results in capture-time order."""
        return self._run(self._core.localize(frames, prior, model, encoding, gmp, gmp_every_n))

    # -- model registry

    def upload_model(self, bundle, aliases: Sequence[str] = (), chunk_bytes: int = 1 << 20) -> Model:
        """Upload a bundle directory or .tar.gz (admin scope)."""
        return self._run(self._core.upload_model(bundle, aliases, chunk_bytes))

    def list_models(self, name: str | None = None, include_retired: bool = False, page_size: int = 0) -> list[Model]:
        """Every matching model: the service answers in pages (page_size each, 0 = its default),
        fetched here one after another."""
        return self._run(self._core.list_models(name, include_retired, page_size))

    def get_model(self, ref: str) -> Model:
        """One model by NAME, NAME@VERSION or NAME@ALIAS."""
        return self._run(self._core.get_model(ref))

    def resolve(self, lat: float, lon: float) -> list[Model]:
        """The models whose region covers the position, best first."""
        return self._run(self._core.resolve(lat, lon))

    def set_alias(self, name: str, alias: str, version: int) -> Model:
        """Point NAME@ALIAS at NAME@VERSION (admin scope); the answer is the version it now names."""
        return self._run(self._core.set_alias(name, alias, version))

    def delete_model(self, ref: str) -> None:
        """Remove a version and its artifacts (admin scope)."""
        return self._run(self._core.delete_model(ref))

    def wait_ready(self, timeout_s: float = 30.0) -> None:
        """Block until the current target answers ListModels (the registry is loaded)."""
        return self._run(self._core.wait_ready(timeout_s))


__all__ = ["CHANNEL_OPTIONS", "Client", "Event", "FixStream", "StreamError", "api_key_from_env"]
