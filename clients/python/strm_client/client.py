"""The synchronous gRPC client: streaming with reconnect-and-resume, unary localize, the model registry.

    from strm_client import Client

    with Client("127.0.0.1:50051", api_key="...") as client:
        for r in client.stream("drive.mp4", prior=(48.01, 11.01), every_s=1.0):
            print(r.sequence, r.fix)

`target` may be a list of replicas (`["a:50051", "b:50051"]`): each reconnect moves to the next,
so a stream survives the loss of a replica when the sessions live in Redis. Behind a gRPC-aware
proxy (Envoy, a Kubernetes headless Service) give the one proxy address.
"""

from __future__ import annotations

import os
import threading
import time
from typing import Any, Callable, Iterable, Iterator, Sequence

import grpc

from strm_client import bundle as _bundle
from strm_client._protos import localizer_pb2 as lpb
from strm_client._protos import localizer_pb2_grpc as lgrpc
from strm_client._protos import model_registry_pb2 as rpb
from strm_client._protos import model_registry_pb2_grpc as rgrpc
from strm_client._pages import ModelPages
from strm_client._resume import Backoff, ResumeState, StreamError, StreamOptions, frame_pb, policy_pb, prior_pb
from strm_client.frames import JPEG, Frame, frames_of, to_frame
from strm_client.types import FrameResult, Model

CHANNEL_OPTIONS = [
    ("grpc.max_receive_message_length", 64 << 20),
    ("grpc.max_send_message_length", 64 << 20),
    ("grpc.keepalive_time_ms", 60_000),
    ("grpc.keepalive_timeout_ms", 10_000),
    ("grpc.enable_retries", 0),  # the client does its own resume
]

Event = Callable[[str, dict], None]


def _code_name(exc: grpc.RpcError) -> str:
    try:
        return exc.code().name
    except Exception:  # pragma: no cover - odd errors without a code
        return "UNKNOWN"


def _details(exc: grpc.RpcError) -> str:
    try:
        return exc.details() or ""
    except Exception:  # pragma: no cover
        return str(exc)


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


class FixStream:
    """An iterator of FrameResults, one per source frame, in order, across reconnects.

    Attributes while iterating: `session_id`, `reconnects`, `state` (the ResumeState)."""

    def __init__(self, client: "Client", source: Iterator[Frame], opts: StreamOptions, on_event: Event | None):
        self._client = client
        self._source = source
        self.state = ResumeState(opts)
        self._cond = threading.Condition()
        self._on_event = on_event or (lambda kind, info: None)
        self._iter = self._run()

    @property
    def session_id(self) -> str | None:
        return self.state.session_id

    @property
    def reconnects(self) -> int:
        return self.state.reconnects

    def __iter__(self) -> "FixStream":
        return self

    def __next__(self) -> FrameResult:
        return next(self._iter)

    def close(self) -> None:
        self._iter.close()

    def _requests(self, attempt: dict) -> Iterator[lpb.StreamLocalizeRequest]:
        st = self.state
        with self._cond:
            first = [st.open_request(), *st.resend_requests()]
        yield from first
        while True:
            with self._cond:
                while not attempt["dead"] and st.window_full:
                    self._cond.wait(0.1)
                if attempt["dead"] or st.exhausted:
                    return
            try:
                frame = next(self._source)
            except StopIteration:
                with self._cond:
                    st.exhausted = True
                return
            except Exception as exc:  # a broken source ends the stream with its own error
                attempt["source_error"] = exc
                return
            with self._cond:
                req = st.add(frame)  # unanswered from now on: a later attempt resends it if need be
                if attempt["dead"]:
                    return
            yield req

    def _run(self) -> Iterator[FrameResult]:
        st = self.state
        backoff = Backoff(st.opts, time.monotonic)
        while not st.done:
            attempt = {"dead": False, "source_error": None}
            target = self._client._targets.current
            stub = lgrpc.LocalizerStub(self._client._targets.channel())
            call = stub.StreamLocalize(self._requests(attempt), metadata=self._client._metadata)
            got = False
            code = None
            try:
                for resp in call:
                    with self._cond:
                        result = st.accept(resp.result)
                        self._cond.notify_all()
                    got = True
                    backoff.reset()
                    if result is not None:
                        yield result
                if st.done:
                    return
                code, details = "UNAVAILABLE", "the server ended the stream early"
            except grpc.RpcError as exc:
                code, details = _code_name(exc), _details(exc)
            finally:
                with self._cond:
                    attempt["dead"] = True
                    self._cond.notify_all()
                call.cancel()
            if attempt["source_error"] is not None:
                raise attempt["source_error"]
            if code == "CANCELLED" and st.done:
                return
            delay, event = st.plan_reconnect(code, details, got, backoff, self._client._targets, target)
            self._on_event("reconnect", event)
            time.sleep(delay)


class Client:
    """gRPC client for the Localizer and ModelRegistry services."""

    def __init__(self, target: str | Sequence[str], api_key: str | None = None, *,
                 options: Sequence[tuple[str, Any]] = (), timeout_s: float = 60.0):
        self.api_key = api_key_from_env(api_key)
        self._metadata = (("authorization", f"Bearer {self.api_key}"),) if self.api_key else ()
        self._options = [*CHANNEL_OPTIONS, *options]
        self._targets = _Targets(target, lambda t: grpc.insecure_channel(t, options=self._options))
        self.timeout_s = timeout_s

    # -- lifecycle

    def close(self) -> None:
        for ch in self._targets.channels():
            ch.close()
        self._targets.clear()

    def __enter__(self) -> "Client":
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

    def _unary(self, method: Callable[[Any], Callable], request, retries: int = 3):
        last = None
        for i in range(retries + 1):
            try:
                return method(self._targets.channel())(request, metadata=self._metadata, timeout=self.timeout_s)
            except grpc.RpcError as exc:
                last = exc
                if _code_name(exc) != "UNAVAILABLE" or i == retries:
                    raise
                self._targets.rotate()
                time.sleep(0.1 * 2 ** i)
        raise last  # pragma: no cover

    def localize(self, frames: Iterable[Any], *, prior=None, model: str | None = None, encoding: str = JPEG,
                 gmp: str = "never", gmp_every_n: int = 1) -> list[FrameResult]:
        """A whole image sequence in one call (no stored session): results in capture-time order."""
        req = lpb.LocalizeRequest(frames=[frame_pb(to_frame(f, encoding), i) for i, f in enumerate(frames)],
                                  model=model or "", gmp_policy=policy_pb(gmp, gmp_every_n, "png"))
        p = prior_pb(prior)
        if p is not None:
            req.prior.CopyFrom(p)
        resp = self._unary(lambda ch: lgrpc.LocalizerStub(ch).Localize, req)
        return [FrameResult.from_pb(r) for r in resp.results]

    # -- model registry

    def upload_model(self, bundle, aliases: Sequence[str] = (), chunk_bytes: int = 1 << 20) -> Model:
        """Upload a bundle directory or .tar.gz (admin scope)."""
        blob = _bundle.bundle_bytes(bundle)

        def requests():
            yield rpb.UploadModelRequest(metadata=rpb.UploadModelMetadata(aliases=list(aliases)))
            for c in _bundle.chunks(blob, chunk_bytes):
                yield rpb.UploadModelRequest(chunk=c)

        stub = rgrpc.ModelRegistryStub(self._targets.channel())
        resp = stub.UploadModel(requests(), metadata=self._metadata, timeout=max(self.timeout_s, 300.0))
        return Model.from_pb(resp.model)

    def list_models(self, name: str | None = None, include_retired: bool = False, page_size: int = 0) -> list[Model]:
        """Every matching model: the service answers in pages (page_size each, 0 = its default),
        fetched here one after another."""
        pages = ModelPages(name, include_retired, page_size)
        while not pages.take(self._unary(lambda ch: rgrpc.ModelRegistryStub(ch).ListModels, pages.request())):
            pass
        return pages.models

    def get_model(self, ref: str) -> Model:
        resp = self._unary(lambda ch: rgrpc.ModelRegistryStub(ch).GetModel, rpb.GetModelRequest(ref=ref))
        return Model.from_pb(resp.model)

    def resolve(self, lat: float, lon: float) -> list[Model]:
        resp = self._unary(lambda ch: rgrpc.ModelRegistryStub(ch).ResolveRegion,
                           rpb.ResolveRegionRequest(lat=lat, lon=lon))
        return [Model.from_pb(m) for m in resp.models]

    def set_alias(self, name: str, alias: str, version: int) -> Model:
        resp = self._unary(lambda ch: rgrpc.ModelRegistryStub(ch).SetAlias,
                           rpb.SetAliasRequest(name=name, alias=alias, version=version))
        return Model.from_pb(resp.model)

    def delete_model(self, ref: str) -> None:
        self._unary(lambda ch: rgrpc.ModelRegistryStub(ch).DeleteModel, rpb.DeleteModelRequest(ref=ref))

    def wait_ready(self, timeout_s: float = 30.0) -> None:
        """Block until the current target answers ListModels (the registry is loaded)."""
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                grpc.channel_ready_future(self._targets.channel()).result(timeout=max(0.1, deadline - time.monotonic()))
                self._unary(lambda ch: rgrpc.ModelRegistryStub(ch).ListModels, rpb.ListModelsRequest(page_size=1))
                return
            except (grpc.FutureTimeoutError, grpc.RpcError):
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.1)
