"""The gRPC adapter (grpc.aio): parse, authenticate (once per call, in _AuthFirst), map errors. The work
is in service.core; a StreamLocalize call is a StreamCall.

Errors map once, in service.errors.ERROR_CODES. Health (grpc.health.v1) says NOT_SERVING until the registry
is loaded and again while draining; reflection is on.
"""

from __future__ import annotations

import asyncio
import contextlib
import inspect
import logging
import tempfile
import time
from collections.abc import AsyncIterator
from typing import NoReturn

import grpc
from google.protobuf import duration_pb2, timestamp_pb2
from google.protobuf.message import DecodeError
from grpc_health.v1 import health, health_pb2, health_pb2_grpc

from model_registry.errors import ValidationFailed
from service import images
from service.auth import ADMIN, LOCALIZE, Authenticator, current_principal
from service.core import LocalizationCore
from service.errors import NotReady, SessionBusy, StreamIdle, codes_of
from service.frames import Attachment, FrameIn, FrameOut, SessionSpec
from service.model_pages import PageRequest
from service.reflection import add_reflection
from service.sessions import GmpMode
from strm.bundle import errors as E
from strm.bundle.manifest import BBox
from strm_protos import descriptor_set
from strm_protos import localizer_pb2 as lpb
from strm_protos import localizer_pb2_grpc as lgrpc
from strm_protos import model_registry_pb2 as rpb
from strm_protos import model_registry_pb2_grpc as rgrpc

log = logging.getLogger("strm.service.grpc")
SC = grpc.StatusCode

def status_of(exc: BaseException) -> grpc.StatusCode:
    return grpc.StatusCode[codes_of(exc).rpc]


def _trailers(exc: BaseException) -> tuple:
    retry = getattr(exc, "retry_after_s", None)
    return (("retry-after", f"{max(1, round(retry))}"),) if retry is not None else ()


async def _abort(context: grpc.aio.ServicerContext, exc: BaseException):
    await context.abort(status_of(exc), str(exc), trailing_metadata=_trailers(exc))


_ENCODING = {lpb.IMAGE_ENCODING_JPEG: images.JPEG, lpb.IMAGE_ENCODING_PNG: images.PNG,
             lpb.IMAGE_ENCODING_RAW_RGB: images.RAW_RGB}
_GMP_MODE = {lpb.GMP_MODE_UNSPECIFIED: GmpMode.NEVER, lpb.GMP_MODE_NEVER: GmpMode.NEVER,
             lpb.GMP_MODE_EVERY_N: GmpMode.EVERY_N, lpb.GMP_MODE_ON_REQUEST: GmpMode.ON_REQUEST}
_GMP_FORMAT = {lpb.GMP_FORMAT_JPEG: images.JPEG}
_GMP_FORMAT_PB = {images.PNG: lpb.GMP_FORMAT_PNG, images.JPEG: lpb.GMP_FORMAT_JPEG}


def _known(value: int, table: dict, field: str) -> None:
    """An enum value this server knows (proto3 keeps unknown numbers: `encoding: 7` arrives as 7)."""
    if value and value not in table:
        raise ValidationFailed([f"{field}: {value} is not a known value"], subject="request")


def _paired(prior, field: str = "prior") -> None:
    """lat and lon come together (proto3 would read a missing one as 0: a place in the Gulf of Guinea)."""
    if prior.HasField("lat") != prior.HasField("lon"):
        raise ValidationFailed([f"{field}: give both lat and lon, or neither"], subject="request")


def spec_from(prior, has_prior: bool, model: str, policy, encoding) -> SessionSpec:
    if has_prior:
        _paired(prior)
    _known(policy.mode, _GMP_MODE, "gmp_policy.mode")
    _known(policy.format, {**_GMP_FORMAT, lpb.GMP_FORMAT_PNG: images.PNG}, "gmp_policy.format")
    _known(encoding, _ENCODING, "image_encoding")
    return SessionSpec(
        prior=(prior.lat, prior.lon, prior.accuracy_m) if has_prior and prior.HasField("lat") else None,
        model=model or None,
        gmp_mode=_GMP_MODE.get(policy.mode, GmpMode.NEVER),
        gmp_every_n=max(1, policy.every_n or 1),
        gmp_format=_GMP_FORMAT.get(policy.format, images.PNG),
        image_encoding=_ENCODING.get(encoding),
    )


def frame_from(msg: lpb.Frame) -> FrameIn:
    """A frame without a capture_time is stamped with the server's clock on arrival."""
    timed = msg.HasField("capture_time")
    t = msg.capture_time.seconds + msg.capture_time.nanos * 1e-9 if timed else time.time()
    prior = None
    if msg.HasField("prior"):
        if msg.prior.HasField("lat") != msg.prior.HasField("lon"):
            raise E.InvalidFrame(f"frame {msg.sequence}: prior: give both lat and lon, or neither")
        if msg.prior.HasField("lat"):
            prior = (msg.prior.lat, msg.prior.lon, msg.prior.accuracy_m)
    if msg.encoding and msg.encoding not in _ENCODING:
        raise E.InvalidFrame(f"frame {msg.sequence}: encoding {msg.encoding} is not a known value")
    return FrameIn(data=msg.data, t=t, sequence=msg.sequence, encoding=_ENCODING.get(msg.encoding),
                   width=msg.width, height=msg.height, want_gmp=msg.want_gmp, replay_key=msg.sequence or None,
                   capture_time=(msg.capture_time.seconds, msg.capture_time.nanos) if timed else None, prior=prior)


class CaptureClock:
    """One time base per stream or request: every frame carries its capture_time, or none does (the
    server's clock). Mixed, the server-clock frames would sit years from the recorded ones in one
    window buffer, and every recorded frame after them would be refused as too old."""

    def __init__(self, what: str) -> None:
        self.what = what  # "stream" or "request", for the message
        self.timed: bool | None = None

    def check(self, msg: lpb.Frame) -> E.InvalidFrame | None:
        timed = msg.HasField("capture_time")
        if self.timed is None:
            self.timed = timed
        if timed == self.timed:
            return None
        return E.InvalidFrame(f"frame {msg.sequence}: capture_time is {'set' if timed else 'unset'} but the earlier "
                              f"frames of this {self.what} {'had none' if timed else 'carry one'}: set it on every "
                              "frame (recorded times) or on none (the server's clock)")


def _timestamp(t: float) -> timestamp_pb2.Timestamp | None:
    """A Timestamp for t, or None outside the range a Timestamp may hold (years 1 to 9999)."""
    if not (_TS_MIN <= t <= _TS_MAX):
        return None
    seconds = int(t // 1)
    return timestamp_pb2.Timestamp(seconds=seconds, nanos=min(999_999_999, int(round((t - seconds) * 1e9))))


_TS_MIN, _TS_MAX = -62_135_596_800.0, 253_402_300_799.0


def _malformed(exc: DecodeError, what: str) -> ValidationFailed:
    return ValidationFailed([f"malformed {what} message (not valid protobuf): {exc}"], subject="stream")


def result_pb(out: FrameOut) -> lpb.FrameResult:
    r = lpb.FrameResult(
        session_id=out.session_id,
        sequence=out.sequence,
        capture_time=(timestamp_pb2.Timestamp(seconds=out.capture_time[0], nanos=out.capture_time[1])
                      if out.capture_time is not None else _timestamp(out.t)),
        model=out.model,
        buffer_fill=out.fill,
        warming=out.warming,
        warming_reason=out.warming_reason,
        server_latency=duration_pb2.Duration(nanos=int(out.latency_s * 1e9) % 1_000_000_000, seconds=int(out.latency_s)),
    )
    if out.error is not None:
        r.status.code = status_of(out.error).value[0]
        r.status.message = str(out.error)
        return r
    r.status.SetInParent()  # always present, code 0: a client need not know proto3 drops an all-default message
    f = out.fix
    assert f is not None, "a frame answered without an error has a fix"
    r.fix.lat, r.fix.lon, r.fix.horizontal_accuracy_m = f.lat, f.lon, f.h_acc_m
    r.fix.normalized.lat, r.fix.normalized.lon = f.norm
    r.fix.lost = f.lost
    if out.gmp is not None:
        g = out.gmp
        r.gmp.data, r.gmp.format, r.gmp.width, r.gmp.height, r.gmp.meters_per_pixel = (
            g.data, _GMP_FORMAT_PB[g.format], g.width, g.height, g.meters_per_pixel)
    if out.handoff is not None:
        r.handoff.from_model, r.handoff.to_model, r.handoff.reencoded_frames = out.handoff
    return r


def model_pb(rec) -> rpb.Model:
    m = rec.manifest
    created = timestamp_pb2.Timestamp()
    created_at = getattr(rec, "created_at", None) or m.created_at
    with contextlib.suppress(Exception):
        if isinstance(created_at, (int, float)):
            created.FromNanoseconds(int(created_at * 1e9))
        else:
            created.FromDatetime(created_at)

    def box(b: BBox) -> rpb.BoundingBox:
        return rpb.BoundingBox(min_lat=b.min_lat, min_lon=b.min_lon, max_lat=b.max_lat, max_lon=b.max_lon)

    return rpb.Model(
        name=rec.name, version=rec.version, ref=rec.ref, aliases=sorted(getattr(rec, "aliases", ()) or ()),
        region=box(m.region_bbox), norm_bbox=box(m.norm_bbox), arch=m.arch, seq_len=m.seq_len,
        frame_interval_s=m.frame_interval_s, latent_dim=m.latent_dim, input_width=m.fpp.width,
        input_height=m.fpp.height, gmp_width=m.gmp.width, gmp_height=m.gmp.height, with_recon=m.with_recon,
        retired=bool(getattr(rec, "retired", False)), created_at=created, manifest_json=m.model_dump_json(),
    )


class _Base:
    def __init__(self, core: LocalizationCore):
        self.core = core

    def _count(self, method: str, code: grpc.StatusCode) -> None:
        self.core.metrics.requests.labels("grpc", method, code.name).inc()

    async def _refuse(self, context, method: str, exc: E.STRMError) -> NoReturn:
        self._count(method, status_of(exc))
        await _abort(context, exc)
        raise AssertionError("context.abort returned")  # pragma: no cover

    async def _call(self, context, method: str, fn, *args):
        """Run a blocking core call in a thread; map its error."""
        try:
            result = await asyncio.to_thread(fn, *args)
        except E.STRMError as exc:
            await self._refuse(context, method, exc)
        self._count(method, SC.OK)
        return result


_STOP = object()  # the end of a stream's answers, in StreamCall.pending


class StreamCall:
    """One StreamLocalize call on its attached session: a reader and a writer, under one TaskGroup.

    The reader turns each message into a future answer, in order, and stops reading while
    `stream_max_inflight` of the stream's frames (or its key's quota) are in the pipeline; the writer
    sends the answers in that order. A bad frame gets an error answer and the stream goes on; the call
    ends when the client closes its side, when nothing arrives for the session idle TTL, on a message
    that is not valid protobuf, when the session is lost, or when the server drains. `ended` says why,
    when it is not the client's close. The writer sends with `context.write` rather than from an async
    generator: a TaskGroup cannot be held across a generator's `yield` (its cancellation would land in
    grpc's code, or in the finalizer that closes the generator)."""

    def __init__(self, core: LocalizationCore, att: Attachment, requests: AsyncIterator[lpb.StreamLocalizeRequest],
                 context: grpc.aio.ServicerContext):
        self.core, self.att, self.requests, self.context = core, att, requests, context
        self.pending: asyncio.Queue[asyncio.Future | object] = asyncio.Queue()
        self.slots = asyncio.Semaphore(core.settings.stream_max_inflight)
        self.clock = CaptureClock("stream")
        self.ended: E.STRMError | None = None
        self.reader: asyncio.Task | None = None
        self.writer: asyncio.Task | None = None

    async def run(self) -> E.STRMError | None:
        """Read and answer until the call ends; then wait for its frames and let go of the session. -> `ended`."""
        self.core.on_drain(self.att, lambda: self.pending.put_nowait(_STOP))
        try:
            async with asyncio.TaskGroup() as group:
                self.reader = group.create_task(self.read())
                self.writer = group.create_task(self.write())
            if self.ended is None and self.core.draining:
                self.ended = NotReady(f"the server is shutting down; resume with session_id={self.att.session_id}")
        finally:
            await self.core.close_attachment(self.att)
        return self.ended

    async def read(self) -> None:
        idle_s = self.core.settings.session_idle_ttl_s
        loop = asyncio.get_running_loop()
        try:
            # A stream that sends nothing for the session idle TTL ends: it would hold its session (and its
            # lease, renewed while attached) forever. One timer per stream, pushed back for each message and
            # off while the pipeline pushes back (wait_for would start a task for every message).
            async with asyncio.timeout(idle_s) as deadline:
                async for req in self.requests:
                    deadline.reschedule(None)
                    if self.core.draining or self.att.lost:
                        break
                    await self.slots.acquire()  # backpressure: stop reading the stream while the pipeline is full
                    await self.core.inflight_slot(self.att.principal)  # ... or its key's frames fill its quota
                    self.pending.put_nowait(self.answer(req))
                    deadline.reschedule(loop.time() + idle_s)
        except TimeoutError:
            self.ended = self.ended or StreamIdle(
                f"no message on this stream for {idle_s:g} s: the session idle timeout (session_idle_ttl_s) "
                f"closed it; resume with session_id={self.att.session_id}")
        except DecodeError as exc:  # the frames before it are answered; the stream cannot go on
            self.ended = self.ended or _malformed(exc, "StreamLocalizeRequest")
        finally:
            self.pending.put_nowait(_STOP)

    def answer(self, req: lpb.StreamLocalizeRequest) -> asyncio.Future:
        """The future answer to one message: the pipeline's for a frame, else an error answer at once."""
        if req.HasField("frame"):
            error = self.clock.check(req.frame)
            if error is None:
                try:
                    frame = frame_from(req.frame)
                except E.InvalidFrame as exc:  # one bad frame never ends the stream
                    error = exc
                else:
                    return self.core.submit(self.att, frame, self.context.time_remaining())
            ct = req.frame.capture_time
            out = FrameOut(self.att.session_id, req.frame.sequence, ct.seconds + ct.nanos * 1e-9, error=error,
                           capture_time=(ct.seconds, ct.nanos) if req.frame.HasField("capture_time") else None)
        else:
            out = FrameOut(self.att.session_id, 0, 0.0, error=ValidationFailed(
                ["only the first message of a stream may be `open`"], subject="stream"))
        fut = asyncio.get_running_loop().create_future()
        fut.set_result(out)
        return fut

    async def write(self) -> None:
        try:
            while isinstance(fut := await self.pending.get(), asyncio.Future):  # until _STOP
                out = await fut
                self.slots.release()
                await self.context.write(lpb.StreamLocalizeResponse(result=result_pb(out)))
                if self.att.lost:
                    self.ended = self.att.lost_reason or SessionBusy(self.att.session_id)
                    return
        finally:
            if self.reader is not None:
                self.reader.cancel()


class LocalizerServicer(_Base, lgrpc.LocalizerServicer):
    async def StreamLocalize(self, request_iterator, context):
        method = "StreamLocalize"
        requests = aiter(request_iterator)
        try:
            first = await anext(requests, None)
        except DecodeError as exc:
            await self._refuse(context, method, _malformed(exc, "StreamLocalizeRequest"))
        if first is None:
            return
        if not first.HasField("open"):
            self._count(method, SC.INVALID_ARGUMENT)
            await context.abort(SC.INVALID_ARGUMENT, "the first message of a stream must be `open`")
        o = first.open
        try:
            spec = spec_from(o.prior, o.HasField("prior"), o.model, o.gmp_policy, o.image_encoding)
            # another principal's session_id: NOT_FOUND, as for an unknown id
            att = await self.core.open(spec, o.session_id or None, principal=current_principal.get())
        except E.STRMError as exc:
            await self._refuse(context, method, exc)
        ended = await StreamCall(self.core, att, requests, context).run()
        if ended is not None:
            await self._refuse(context, method, ended)
        self._count(method, SC.OK)

    async def Localize(self, request, context):
        method = "Localize"
        try:
            spec = spec_from(request.prior, request.HasField("prior"), request.model, request.gmp_policy,
                             request.image_encoding)
        except E.STRMError as exc:
            await self._refuse(context, method, exc)
        limit = self.core.settings.max_frames_per_request
        if len(request.frames) > limit:  # counted before any frame is looked at
            await self._refuse(context, method, ValidationFailed(
                [f"{len(request.frames)} frames; at most {limit} per request"], subject="request"))
        try:
            clock = CaptureClock("request")
            mixed = [e for e in (clock.check(f) for f in request.frames) if e is not None]
            if mixed:
                raise mixed[0]
            outs = await self.core.localize(spec, [frame_from(f) for f in request.frames], context.time_remaining(),
                                            principal=current_principal.get())
        except E.STRMError as exc:
            await self._refuse(context, method, exc)
        self._count(method, SC.OK)
        return lpb.LocalizeResponse(results=[result_pb(o) for o in outs])


class ModelRegistryServicer(_Base, rgrpc.ModelRegistryServicer):
    async def UploadModel(self, request_iterator, context):
        method = "UploadModel"
        aliases: list[str] = []
        limit = self.core.settings.max_upload_bytes
        # Spooled to an anonymous temporary file: no name from the request reaches the filesystem.
        with tempfile.SpooledTemporaryFile(max_size=64 << 20) as spool:
            size = 0
            try:
                async for req in request_iterator:
                    if req.HasField("metadata"):
                        aliases = list(req.metadata.aliases)
                    elif req.HasField("chunk"):
                        size += len(req.chunk)
                        if size > limit:
                            await self._refuse(context, method, ValidationFailed(
                                [f"upload exceeds {limit} bytes"], subject="upload"))
                        spool.write(req.chunk)
            except DecodeError as exc:
                await self._refuse(context, method, _malformed(exc, "UploadModelRequest"))
            spool.seek(0)
            chunks = iter(lambda: spool.read(1 << 20), b"")
            rec = await self._call(context, method, self.core.upload, chunks, aliases)
        return rpb.UploadModelResponse(model=model_pb(rec))

    async def ListModels(self, request, context):
        page = await self._call(context, "ListModels", self.core.list_models, request.name or None,
                                request.include_retired, PageRequest(request.page_size, request.page_token))
        return rpb.ListModelsResponse(models=[model_pb(r) for r in page.models], next_page_token=page.next_page_token)

    async def GetModel(self, request, context):
        rec = await self._call(context, "GetModel", self.core.get_model, request.ref)
        return rpb.GetModelResponse(model=model_pb(rec))

    async def ResolveRegion(self, request, context):
        recs = await self._call(context, "ResolveRegion", self.core.resolve, request.lat, request.lon)
        return rpb.ResolveRegionResponse(models=[model_pb(r) for r in recs])

    async def SetAlias(self, request, context):
        rec = await self._call(context, "SetAlias", self.core.set_alias, request.name, request.alias, request.version)
        return rpb.SetAliasResponse(model=model_pb(rec))

    async def DeleteModel(self, request, context):
        await self._call(context, "DeleteModel", self.core.delete_model, request.ref)
        return rpb.DeleteModelResponse()


SERVICE_NAMES = (
    lpb.DESCRIPTOR.services_by_name["Localizer"].full_name,
    rpb.DESCRIPTOR.services_by_name["ModelRegistry"].full_name,
)


def occurrences_over(raw: bytes, field_number: int, limit: int) -> bool:
    """Whether the top-level length-delimited field `field_number` occurs more than `limit` times in a
    serialized message, read from its wire format and stopping at the first one past the limit: a
    message of a million empty frames is refused after reading limit + 1 of them, never parsed."""
    i, n, seen, end = 0, 0, 0, len(raw)

    def varint(i: int) -> tuple[int, int]:
        value = shift = 0
        while True:
            if i >= end or shift > 63:
                raise DecodeError("truncated or overlong varint")
            b = raw[i]
            value |= (b & 0x7F) << shift
            i, shift = i + 1, shift + 7
            if not b & 0x80:
                return value, i

    while i < end:
        key, i = varint(i)
        number, wire = key >> 3, key & 7
        if wire == 0:
            _, i = varint(i)
        elif wire == 1:
            i += 8
        elif wire == 5:
            i += 4
        elif wire == 2:
            n, i = varint(i)
            i += n
            if number == field_number:
                seen += 1
                if seen > limit:
                    return True
        else:  # groups (3, 4) are not in these messages; the parser reports the rest
            return False
    return False


class _DecodeGuard(grpc.aio.ServerInterceptor):
    """A unary request that is not valid protobuf answers INVALID_ARGUMENT, not UNKNOWN.

    grpc.aio decodes a unary request before the servicer runs and reports a DecodeError as UNKNOWN
    ("Unexpected ..."); this decodes it inside the handler instead. Streaming methods decode each
    message as they read it (StreamCall.read, UploadModel). A Localize with more frames than a request
    may hold is refused from its wire format, before it is parsed."""

    def __init__(self, max_frames_per_request: int):
        self.max_frames = max_frames_per_request

    async def intercept_service(self, continuation, handler_call_details):
        handler = await continuation(handler_call_details)
        if handler is None or handler.request_streaming or handler.response_streaming or not handler.request_deserializer:
            return handler
        decode, behavior = handler.request_deserializer, handler.unary_unary
        name = handler_call_details.method.rsplit("/", 1)[-1]

        async def guarded(raw: bytes, context):
            try:
                if name == "Localize" and occurrences_over(raw, LOCALIZE_FRAMES_FIELD, self.max_frames):
                    await _abort(context, ValidationFailed(
                        [f"more than {self.max_frames} frames; at most {self.max_frames} per request"], subject="request"))
                # Off the event loop: a small message of a million empty frames takes a while to parse,
                # and no other call may wait on it.
                request = await asyncio.to_thread(decode, raw)
            except DecodeError as exc:
                await _abort(context, _malformed(exc, f"{name} request"))
            result = behavior(request, context)
            return await result if inspect.isawaitable(result) else result

        return grpc.unary_unary_rpc_method_handler(guarded, request_deserializer=None,
                                                   response_serializer=handler.response_serializer)


LOCALIZE_FRAMES_FIELD = lpb.LocalizeRequest.DESCRIPTOR.fields_by_name["frames"].number

# The scope each method needs, checked from the call's metadata by _AuthFirst before any request
# message is read: the call's one key check.
ADMIN_METHODS = frozenset({"UploadModel", "SetAlias", "DeleteModel"})


def method_scope(full_method: str) -> str | None:
    """The scope a /package.Service/Method needs; None for health and reflection."""
    service_name, _, name = full_method.lstrip("/").rpartition("/")
    if service_name not in SERVICE_NAMES:
        return None
    return ADMIN if name in ADMIN_METHODS else LOCALIZE


class _AuthFirst(grpc.aio.ServerInterceptor):
    """The call's key check, on its metadata alone: a call without a valid key (or scope) ends before
    its first request message is read; any other call runs with its principal in `current_principal`.

    grpc.aio reads a unary request before the servicer runs, and a client may push a stream's
    messages up to the flow-control window: rejecting here means neither happens for an
    unauthenticated caller. grpc.aio runs a call's interceptors and its handler in the one task it
    starts for that call, so the value set here is the handler's, and no other call's
    (tests/service/test_grpc_principal.py)."""

    def __init__(self, auth: Authenticator, on_reject):
        self.auth, self.on_reject = auth, on_reject

    async def intercept_service(self, continuation, handler_call_details):
        scope = method_scope(handler_call_details.method)
        if scope is not None:
            try:
                key = Authenticator.key_from_headers(handler_call_details.invocation_metadata or ())
                current_principal.set(self.auth.authorize(key, scope))
            except E.STRMError as exc:
                self.on_reject(handler_call_details.method.rsplit("/", 1)[-1], status_of(exc))
                return _refusal(await continuation(handler_call_details), exc)
        return await continuation(handler_call_details)


def interceptors(auth: Authenticator, max_frames_per_request: int, on_reject) -> list[grpc.aio.ServerInterceptor]:
    """The server's interceptors, in order: the key first, then the unary decode guard."""
    return [_AuthFirst(auth, on_reject), _DecodeGuard(max_frames_per_request)]


def _refusal(handler, exc: E.STRMError):
    """A handler of the same shape as `handler` that aborts with exc without reading the request."""
    if handler is None:
        return None

    async def unary_in(request, context):
        await _abort(context, exc)

    async def stream_in(request_iterator, context):
        await _abort(context, exc)

    async def stream_out(request, context):
        await _abort(context, exc)
        yield  # pragma: no cover - makes this an async generator

    if handler.request_streaming and handler.response_streaming:
        return grpc.stream_stream_rpc_method_handler(stream_out, response_serializer=handler.response_serializer)
    if handler.request_streaming:
        return grpc.stream_unary_rpc_method_handler(stream_in, response_serializer=handler.response_serializer)
    if handler.response_streaming:
        return grpc.unary_stream_rpc_method_handler(stream_out, response_serializer=handler.response_serializer)
    # request_deserializer=None: the (possibly large) request is never parsed.
    return grpc.unary_unary_rpc_method_handler(unary_in, response_serializer=handler.response_serializer)


class GrpcServer:
    """grpc.aio server with the two services, health and reflection."""

    def __init__(self, core: LocalizationCore, auth: Authenticator, host: str, port: int):
        s = core.settings
        self.core = core

        def on_reject(method: str, code: grpc.StatusCode) -> None:
            core.metrics.requests.labels("grpc", method, code.name).inc()

        self.server = grpc.aio.server(interceptors=interceptors(auth, s.max_frames_per_request, on_reject), options=[
            ("grpc.max_receive_message_length", s.max_message_bytes),
            ("grpc.max_send_message_length", s.max_message_bytes),
            ("grpc.so_reuseport", 0),
            # Slow or vanished clients: ping idle connections and drop the dead, close connections with
            # no call, and bound the handshake (a connection that never finishes it holds a socket).
            ("grpc.keepalive_time_ms", int(s.grpc_keepalive_time_s * 1000)),
            ("grpc.keepalive_timeout_ms", int(s.grpc_keepalive_timeout_s * 1000)),
            ("grpc.max_connection_idle_ms", int(s.grpc_max_connection_idle_s * 1000)),
            ("grpc.server_handshake_timeout_ms", int(s.grpc_handshake_timeout_s * 1000)),
        ])
        lgrpc.add_LocalizerServicer_to_server(LocalizerServicer(core), self.server)
        rgrpc.add_ModelRegistryServicer_to_server(ModelRegistryServicer(core), self.server)
        self.health = health.aio.HealthServicer()
        health_pb2_grpc.add_HealthServicer_to_server(self.health, self.server)
        add_reflection(self.server, (*SERVICE_NAMES, health.SERVICE_NAME), descriptor_set())
        self.port = self.server.add_insecure_port(f"{host}:{port}")
        self._watch: asyncio.Task | None = None

    async def _set(self, status) -> None:
        for name in ("", *SERVICE_NAMES):
            await self.health.set(name, status)

    async def start(self) -> None:
        await self._set(health_pb2.HealthCheckResponse.NOT_SERVING)
        await self.server.start()

        async def watch():
            while not self.core.ready:
                await asyncio.sleep(0.02)
            if not self.core.draining:
                await self._set(health_pb2.HealthCheckResponse.SERVING)

        self._watch = asyncio.create_task(watch())

    async def begin_drain(self) -> None:
        if self._watch:
            self._watch.cancel()
        await self.health.enter_graceful_shutdown()

    async def stop(self, grace_s: float) -> None:
        await self.server.stop(grace_s)
