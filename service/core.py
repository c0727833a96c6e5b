"""The localisation core: sessions, routing and handoff, the micro-batcher. Knows nothing of HTTP or gRPC.

The path of one frame (ARCHITECTURE.md):
  admission (event loop)  probe the image header against the limits, bound the queue, stamp a deadline
  worker thread           decode -> encode (one call for the whole batch, per model) -> buffer.add ->
                          window_at -> head (one call per window length) -> fix_from_head -> GMP decode
                          (batched) for the frames the policy picks -> handoff check -> persist the session
  back on the loop        the future of each frame resolves to a FrameOut

Frames of one session always go to the same worker and keep their arrival order, so a batch that
holds several frames of one session gives exactly the fixes of one-at-a-time processing.
"""

from __future__ import annotations

import asyncio
import logging
import math
import threading
import time
import zlib
from collections import OrderedDict, deque
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable

import numpy as np

from service import images
from service.auth import ADMIN, Principal
from service.errors import (FrameDeadlineExceeded, ModelUnavailable, NotReady, RequestTooLarge, SessionBusy,
                            StoreUnavailable)
from service.metrics import Metrics
from service.model_pages import ModelPage, PageRequest, page_of
from service.registry_port import ModelRecordLike, RegistryPort
from service.sessions import (
    GMP_EVERY_N,
    GMP_NEVER,
    GMP_ON_REQUEST,
    MemorySessionStore,
    RecentFrames,
    RedisSessionStore,
    SessionState,
    SessionStore,
    check_session_id,
    new_owner,
    new_session_id,
)
from service.settings import ServiceSettings
from service.tracks import TrackLog
from strm.errors import (InvalidFrame, ModelNotFound, ModelOutputNotFinite, NoModelForPosition, Overloaded,
                         SessionNotFound, STRMError,
                         ValidationFailed)
from strm.runtime import Runtime
from strm.runtime.stream import Fix, checked_gmp_images, finite_rows, fixes_for_windows, new_buffer

log = logging.getLogger("strm.service")
_M_PER_DEG = 111_320.0
_T_MAX_ABS = 62_135_596_800.0  # seconds from 1970 to year 1: any capture time must be nearer than that


# ----------------------------------------------------------------------------- value types


@dataclass(frozen=True)
class SessionSpec:
    """What opens a session (a stream's first message, POST /v1/sessions, a unary Localize)."""

    prior: tuple[float, float, float] | None = None  # lat, lon, accuracy_m
    model: str | None = None  # pin: name, name@version or name@alias
    gmp_mode: str = GMP_NEVER
    gmp_every_n: int = 1
    gmp_format: str = images.PNG
    image_encoding: str | None = None


@dataclass
class FrameIn:
    data: bytes
    t: float
    sequence: int = 0
    encoding: str | None = None
    width: int = 0
    height: int = 0
    want_gmp: bool = False
    # The client's own sequence number, when it gives one (gRPC: sequence > 0; REST: `sequences`): the key
    # under which the session keeps the answer, so a resent frame is answered once, not processed twice.
    replay_key: int | None = None
    # The capture time exactly as the client sent it (gRPC: Timestamp seconds, nanos), echoed in the
    # answer: `t`, a float, carries it only to ~0.4 us.
    capture_time: tuple[int, int] | None = None


@dataclass
class GmpOut:
    data: bytes
    format: str
    width: int
    height: int
    meters_per_pixel: float


@dataclass
class FrameOut:
    session_id: str
    sequence: int
    t: float
    error: STRMError | None = None
    fix: Fix | None = None
    model: str = ""
    fill: int = 0
    warming: bool = True
    latency_s: float = 0.0
    gmp: GmpOut | None = None
    handoff: tuple[str, str, int] | None = None  # from, to, re-encoded frames
    capture_time: tuple[int, int] | None = None  # FrameIn.capture_time, echoed


@dataclass
class Attachment:
    """A stream (or one REST call) holding a session's ownership lease."""

    state: SessionState
    owner: str
    worker: int
    principal: str = ""  # the API key name the frames are counted against (in-flight quota)
    lost: bool = False
    lost_reason: STRMError | None = None  # why, when not another stream's lease (SessionBusy)
    resumed: bool = False
    stream: bool = False  # a StreamLocalize stream, not one REST call
    pending: set = field(default_factory=set)

    @property
    def session_id(self) -> str:
        return self.state.session_id


@dataclass
class _Job:
    att: Attachment
    frame: FrameIn
    header: images.FrameHeader
    received: float  # perf_counter
    deadline: float  # monotonic
    loop: asyncio.AbstractEventLoop
    future: asyncio.Future
    rgb: np.ndarray | None = None
    window: Any = None
    out: FrameOut | None = None


_STOP = object()


def _distance_outside_m(bbox, lat: float, lon: float) -> float:
    """Metres from (lat, lon) to the box; 0 inside."""
    dlat = max(bbox.min_lat - lat, 0.0, lat - bbox.max_lat)
    dlon = max(bbox.min_lon - lon, 0.0, lon - bbox.max_lon)
    return math.hypot(dlat * _M_PER_DEG, dlon * _M_PER_DEG * math.cos(math.radians(lat)))


def _resolve(fut: asyncio.Future, value) -> None:
    if not fut.done():
        fut.set_result(value)


def check_spec(spec: SessionSpec) -> None:
    """A prior must be finite and on the globe (NaN passes every `<` test, so it is named here)."""
    if spec.prior is None:
        return
    lat, lon, acc = spec.prior
    reasons = []
    if not (math.isfinite(lat) and -90 <= lat <= 90):
        reasons.append(f"prior.lat: {lat!r} is not a finite latitude in [-90, 90]")
    if not (math.isfinite(lon) and -180 <= lon <= 180):
        reasons.append(f"prior.lon: {lon!r} is not a finite longitude in [-180, 180]")
    if not (math.isfinite(acc) and acc >= 0):
        reasons.append(f"prior.accuracy_m: {acc!r} is not a finite number of metres >= 0")
    if reasons:
        raise ValidationFailed(reasons, subject="request")


# ----------------------------------------------------------------------------- routing


class Router:
    """Picks a session's first model, then hands off when its own fixes leave the region.

    Hysteresis: a fix counts as outside only `margin_m` beyond the region's box, and only
    `confirm` consecutive outside fixes trigger a handoff; a fix back inside resets the count.
    A pinned session never hands off.
    """

    def __init__(self, registry: RegistryPort, margin_m: float, confirm: int):
        self.registry = registry
        self.margin_m = margin_m
        self.confirm = confirm
        self._records: dict[str, ModelRecordLike] = {}
        self._lock = threading.Lock()

    def forget(self, *_args, **_kwargs) -> None:
        """Drop cached records (the registry's on_change hook)."""
        with self._lock:
            self._records.clear()

    def record(self, ref: str) -> ModelRecordLike:
        with self._lock:
            rec = self._records.get(ref)
        if rec is None:
            try:
                rec = self.registry.get(ref)
            except ModelNotFound as exc:
                raise ModelUnavailable(f"model {ref} is no longer in the registry") from exc
            with self._lock:
                self._records[ref] = rec
        return rec

    def pick(self, spec: SessionSpec) -> ModelRecordLike:
        check_spec(spec)
        if spec.model:
            return self.registry.get(spec.model)
        if spec.prior is not None:
            lat, lon, _ = spec.prior
            found = [r for r in self.registry.resolve(lat, lon) if not getattr(r, "retired", False)]
            if not found:
                raise NoModelForPosition(lat, lon, f"no registered model covers the prior lat={lat:.6f} lon={lon:.6f}")
            return found[0]
        names = sorted({r.name for r in self.registry.list()})
        if len(names) == 1:  # a one-region deployment needs no prior
            return self.registry.get(names[0])
        raise ValidationFailed(
            [f"a prior position or a model pin is needed to choose among {len(names)} models"], subject="session"
        )

    def observe(self, state: SessionState, fix: Fix) -> ModelRecordLike | None:
        """After each fix: the model to hand off to, or None."""
        if state.pin or state.model_ref is None:
            return None
        region = self.record(state.model_ref).manifest.region_bbox
        if _distance_outside_m(region, fix.lat, fix.lon) <= self.margin_m:
            state.outside = 0
            return None
        state.outside += 1
        if state.outside < self.confirm:
            return None
        for rec in self.registry.resolve(fix.lat, fix.lon):
            if rec.ref != state.model_ref and not getattr(rec, "retired", False):
                state.outside = 0
                return rec
        return None  # nothing else covers the fix: stay on the current model


# ----------------------------------------------------------------------------- the micro-batcher


class FairQueue:
    """One worker's queue: a FIFO lane per principal, served round robin, so a principal with 500
    frames queued and one with a single frame take turns (the single frame goes into the next
    batch). A session's frames are all in one lane, so they keep their order."""

    def __init__(self):
        self._lanes: OrderedDict[str, deque] = OrderedDict()
        self._cond = threading.Condition()
        self._stopped = False

    def put(self, principal: str, job: "_Job") -> None:
        with self._cond:
            self._lanes.setdefault(principal, deque()).append(job)
            self._cond.notify()

    def stop(self) -> None:
        """What is queued is still handed out; then get() returns _STOP."""
        with self._cond:
            self._stopped = True
            self._cond.notify_all()

    def get(self, timeout: float | None = None):
        """The next job in turn; None when `timeout` passes first; _STOP once stopped and empty."""
        with self._cond:
            if not self._cond.wait_for(lambda: self._lanes or self._stopped, timeout):
                return None
            if not self._lanes:
                return _STOP
            principal, lane = self._lanes.popitem(last=False)
            job = lane.popleft()
            if lane:  # to the back of the round
                self._lanes[principal] = lane
            return job


class Batcher:
    """Per-worker fair queues (FairQueue); each worker thread takes up to max_batch frames, waiting
    at most max_wait for more while other streams are active, and runs the whole batch. What one
    principal may hold of the queue is bounded before its frames get here (the core's in-flight
    quota, max_inflight_per_principal)."""

    def __init__(self, core: "LocalizationCore", workers: int, max_batch: int, max_wait_s: float, max_queue: int):
        self.core = core
        self.max_batch = max_batch
        self.max_wait_s = max_wait_s
        self.max_queue = max_queue
        self._queues = [FairQueue() for _ in range(workers)]
        core.metrics.queue_capacity.set(max_queue)
        core.metrics.at_capacity.set_function(lambda: 1.0 if self.at_capacity else 0.0)
        self._depth = 0
        self._refused_at = -math.inf
        self._lock = threading.Lock()
        self._threads = [
            threading.Thread(target=self._run, args=(q,), name=f"strm-infer-{i}", daemon=True)
            for i, q in enumerate(self._queues)
        ]
        for t in self._threads:
            t.start()

    @property
    def depth(self) -> int:
        return self._depth

    @property
    def at_capacity(self) -> bool:
        """The queue is full, or turned frames away for lack of room within the last retry_after_s."""
        recently = time.monotonic() - self._refused_at < self.core.settings.retry_after_s
        return self._depth >= self.max_queue or recently

    def _refuse(self, reason: str, message: str, n: int = 1) -> Overloaded:
        if reason == "queue_full":
            self._refused_at = time.monotonic()
        self.core.metrics.refused_frames.labels(reason).inc(n)
        return Overloaded(message, self.core.settings.retry_after_s)

    def admit(self, n: int) -> None:
        """Refuse a request of n frames up front when the queue cannot take them (REST / unary)."""
        if self._depth + n > self.max_queue:
            raise self._refuse("queue_full", f"the inference queue cannot take {n} more frames ({self._depth} of "
                               f"{self.max_queue} queued)", n)

    def submit(self, worker: int, job: _Job) -> None:
        with self._lock:
            if self._depth >= self.max_queue:
                raise self._refuse("queue_full", f"the inference queue is full ({self.max_queue} frames)")
            self._depth += 1
        self._observe()
        self._queues[worker].put(job.att.principal, job)

    def _taken(self, batch: list[_Job]) -> None:
        with self._lock:
            self._depth -= len(batch)
        self._observe()

    def _observe(self) -> None:
        self.core.metrics.queue_depth.set(self._depth)

    def stop(self) -> None:
        for q in self._queues:
            q.stop()
        for t in self._threads:
            t.join(timeout=10)

    def _run(self, q: FairQueue) -> None:
        while True:
            first = q.get()
            if first is _STOP:
                return
            batch = [first]
            until = time.monotonic() + self.max_wait_s
            while len(batch) < self.max_batch:
                item = q.get(timeout=0)
                if item is None:
                    # Wait only while more streams are active than this batch serves.
                    sessions = len({id(j.att) for j in batch})
                    left = until - time.monotonic()
                    if left <= 0 or self.core.active_streams <= sessions:
                        break
                    item = q.get(timeout=left)
                    if item is None:
                        break
                if item is _STOP:
                    break
                batch.append(item)
            self._taken(batch)
            self.core.metrics.batch_size.observe(len(batch))
            try:
                self.core._process(batch)
            except Exception as exc:  # never let a worker die: fail the batch
                log.exception("inference batch failed")
                for job in batch:
                    if job.out is None:
                        job.out = self.core._error_out(job, STRMError(f"internal error: {exc}"))
                    job.loop.call_soon_threadsafe(_resolve, job.future, job.out)


# ----------------------------------------------------------------------------- the core


class LocalizationCore:
    def __init__(
        self,
        settings: ServiceSettings,
        registry_factory: Callable[[Callable], RegistryPort],
        store: SessionStore | None = None,
        metrics: Metrics | None = None,
    ):
        self.settings = settings
        self.metrics = metrics or Metrics()
        self.replica_id = new_session_id()[:12]
        self._registry_factory = registry_factory
        self.registry: RegistryPort | None = None
        self.router: Router | None = None
        self.store: SessionStore = store or self._make_store(settings)
        self.limits = images.Limits(settings.max_frame_bytes, settings.max_image_width, settings.max_image_height,
                                    settings.max_image_pixels)
        self.ready = False
        self.draining = False
        self.load_error: str | None = None
        self._attachments: dict[int, Attachment] = {}
        self._drain_hooks: dict[int, Callable[[], None]] = {}
        self.batcher = Batcher(self, settings.inference_workers, settings.max_batch, settings.max_wait_ms / 1000.0,
                               settings.queue_max_frames)
        self._tasks: list[asyncio.Task] = []
        # recent fixes per session, for the operator page (GET /v1/tracks); none outlives its session's idle TTL
        self.tracks = TrackLog(max_idle_s=settings.session_idle_ttl_s)
        self._inflight: dict[str, int] = {}  # principal -> frames admitted and not yet answered
        self._inflight_freed: dict[str, asyncio.Event] = {}  # set when a principal's count goes down

    @staticmethod
    def _make_store(s: ServiceSettings) -> SessionStore:
        if s.session_backend == "redis":
            return RedisSessionStore(s.redis_url, s.redis_prefix, s.max_sessions, s.session_idle_ttl_s, s.session_lease_ttl_s,
                                     max_per_principal=s.sessions_per_principal)
        return MemorySessionStore(s.max_sessions, s.session_idle_ttl_s, max_per_principal=s.sessions_per_principal)

    @property
    def active_streams(self) -> int:
        return len(self._attachments)

    # -- lifecycle

    def load(self) -> None:
        """Open the registry and warm the configured models (blocking; health says NOT_SERVING until done)."""
        router_box: list[Router] = []
        self.registry = self._registry_factory(lambda *a, **k: router_box[0].forget() if router_box else None)
        self.router = Router(self.registry, self.settings.handoff_margin_m, self.settings.handoff_confirm_fixes)
        router_box.append(self.router)
        self.metrics.watch_registry(self.registry.stats)
        for ref in self.settings.warm_models:
            self.registry.warm(ref)
        self.ready = True

    async def start(self) -> None:
        """Load in the background; the listeners come up at once and report NOT_SERVING meanwhile."""

        async def _load():
            try:
                await asyncio.to_thread(self.load)
                log.info("registry loaded; serving")
            except Exception as exc:  # stays not ready, and says why
                self.load_error = f"{type(exc).__name__}: {exc}"
                log.exception("registry failed to load")

        self._tasks.append(asyncio.create_task(_load()))
        self._tasks.append(asyncio.create_task(self._housekeeping()))

    async def _housekeeping(self) -> None:
        """Renew the leases of attached sessions; sweep idle ones."""
        period = max(0.05, min(self.settings.session_lease_ttl_s / 3.0, self.settings.session_idle_ttl_s / 4.0, 30.0))
        while True:
            await asyncio.sleep(period)
            try:
                for att in list(self._attachments.values()):
                    if not att.state.ephemeral and not await asyncio.to_thread(self.store.renew, att.session_id, att.owner,
                                                                               att.state.principal):
                        if not await asyncio.to_thread(self.store.alive, [att.session_id]):
                            att.lost_reason = SessionNotFound(
                                f"session {att.session_id} was ended (deleted) while attached; open a new one")
                        att.lost = True
                await asyncio.to_thread(self.store.sweep)
            except Exception:
                log.exception("session housekeeping failed")

    def require_ready(self) -> RegistryPort:
        if self.draining:
            raise NotReady("the server is shutting down")
        if not self.ready or self.registry is None:
            raise NotReady("the model registry is not loaded yet" + (f": {self.load_error}" if self.load_error else ""))
        return self.registry

    async def drain(self, grace_s: float) -> None:
        """Stop taking frames, let in-flight ones finish, persist and release every session."""
        self.draining = True
        for hook in list(self._drain_hooks.values()):
            hook()
        until = time.monotonic() + grace_s
        while self._attachments and time.monotonic() < until:
            await asyncio.sleep(0.02)

    async def close(self) -> None:
        for task in self._tasks:
            task.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        await asyncio.to_thread(self.batcher.stop)
        if self.registry is not None:
            await asyncio.to_thread(self.registry.close)
        await asyncio.to_thread(self.store.close)

    # -- sessions

    def _new_state(self, spec: SessionSpec, rec: ModelRecordLike, session_id: str | None = None,
                   ephemeral: bool = False) -> SessionState:
        state = SessionState(
            session_id=session_id or new_session_id(),
            pin=spec.model or None,
            prior=spec.prior,
            ephemeral=ephemeral,
        )
        self._apply_policy(state, spec)
        self._set_model(state, rec)
        return state

    @staticmethod
    def _apply_policy(state: SessionState, spec: SessionSpec) -> None:
        state.gmp_mode = spec.gmp_mode
        state.gmp_every_n = max(1, spec.gmp_every_n)
        state.gmp_format = spec.gmp_format
        state.image_encoding = spec.image_encoding

    def _set_model(self, state: SessionState, rec: ModelRecordLike) -> None:
        m = rec.manifest
        state.model_ref = rec.ref
        state.buffer = None  # created on the first frame from the Runtime (new_buffer)
        state.tracker = None  # likewise: a tracker's state is in the model's own map frame
        cap = self.settings.handoff_frames if self.settings.handoff_frames is not None else m.seq_len
        state.recent = RecentFrames(cap, 0.9 * m.frame_interval_s)
        state.outside = 0

    def _worker_of(self, session_id: str) -> int:
        return zlib.crc32(session_id.encode()) % len(self.batcher._queues)

    @staticmethod
    def _scope_of(principal: Principal) -> str | None:
        """The owner a principal may act for: None (any) for admin, else its own name."""
        return None if ADMIN in principal.scopes else principal.name

    def _attach(self, state: SessionState, owner: str, resumed: bool, principal: Principal,
                stream: bool = False) -> Attachment:
        att = Attachment(state, owner, self._worker_of(state.session_id), principal=principal.name, resumed=resumed,
                         stream=stream)
        self._attachments[id(att)] = att
        self.metrics.active_sessions.set(len(self._attachments))
        return att

    async def _acquire(self, session_id: str, owner: str, principal: Principal) -> SessionState:
        """Take the session's lease for `principal`: another principal's session is SessionNotFound, like an unknown id."""
        check_session_id(session_id)
        state = await asyncio.to_thread(self.store.acquire, session_id, owner, self.settings.lease_wait_s,
                                        self._scope_of(principal))
        if state.principal is None:  # stored before sessions had owners: the first to attach claims it
            state.principal = principal.name
        return state

    async def open(self, spec: SessionSpec, session_id: str | None = None, *, principal: Principal) -> Attachment:
        """Open a new session for `principal`, or resume its `session_id` (waiting up to lease_wait_s for the lease)."""
        self.require_ready()
        owner = new_owner(self.replica_id)
        if session_id:
            state = await self._acquire(session_id, owner, principal)
            try:
                self._apply_policy(state, spec)
                await asyncio.to_thread(self._revalidate_model, state)
            except BaseException:
                await asyncio.to_thread(self.store.release, session_id, owner)
                raise
            return self._attach(state, owner, resumed=True, principal=principal, stream=True)
        rec = await asyncio.to_thread(self.router.pick, spec)
        state = self._new_state(spec, rec)
        state.principal = principal.name
        await asyncio.to_thread(self.store.create, state, owner)
        return self._attach(state, owner, resumed=False, principal=principal, stream=True)

    def _revalidate_model(self, state: SessionState) -> None:
        """A resumed session whose model was deleted meanwhile re-routes from its last fix."""
        try:
            self.router.record(state.model_ref)
        except ModelUnavailable:
            pos = state.last_fix[1:3] if state.last_fix else (state.prior[:2] if state.prior else None)
            if state.pin:
                rec = self.registry.get(state.pin)
            elif pos is None:
                raise
            else:
                found = self.registry.resolve(*pos)
                if not found:
                    raise NoModelForPosition(*pos)
                rec = found[0]
            self._set_model(state, rec)

    async def close_attachment(self, att: Attachment) -> None:
        """Wait for the attachment's in-flight frames, then persist and release the lease."""
        if att.pending:
            await asyncio.gather(*list(att.pending), return_exceptions=True)
        self._attachments.pop(id(att), None)
        self._drain_hooks.pop(id(att), None)
        self.metrics.active_sessions.set(len(self._attachments))
        if att.state.ephemeral:
            return
        try:
            if not att.lost:
                await asyncio.to_thread(self.store.save, att.state, att.owner)
        except STRMError:
            pass
        finally:
            try:
                await asyncio.to_thread(self.store.release, att.session_id, att.owner)
            except StoreUnavailable as exc:  # the lease lapses by itself
                log.warning("releasing session %s failed: %s", att.session_id, exc)

    def on_drain(self, att: Attachment, hook: Callable[[], None]) -> None:
        self._drain_hooks[id(att)] = hook

    async def create_session(self, spec: SessionSpec, *, principal: Principal) -> SessionState:
        att = await self.open(spec, principal=principal)
        await self.close_attachment(att)
        return att.state

    async def get_session(self, session_id: str, *, principal: Principal) -> SessionState:
        check_session_id(session_id)
        return await asyncio.to_thread(self.store.peek, session_id, self._scope_of(principal))

    async def delete_session(self, session_id: str, *, principal: Principal) -> bool:
        """End a session: the principal's own, or any for admin. Its operator track (frames, GMPs) goes with it."""
        check_session_id(session_id)
        found = await asyncio.to_thread(self.store.delete, session_id, self._scope_of(principal))
        if found:
            self.tracks.drop(session_id)
        return found

    async def list_sessions(self, principal: Principal, limit: int) -> list[tuple[str, str | None]]:
        """Live sessions: the principal's own, or every one for admin (with its owner)."""
        return await asyncio.to_thread(self.store.list, self._scope_of(principal), limit)

    # -- the operator view (per replica): only the principal's own sessions, and only while they live

    async def list_tracks(self, principal: Principal, points: int | None, active_within_s: float | None) -> list[dict]:
        await self._forget_ended_tracks()
        return self.tracks.list(points, active_within_s, owner=self._scope_of(principal))

    async def track(self, session_id: str, principal: Principal):
        """The session's track, or None when it is not this principal's or has ended (the same answer)."""
        tr = self.tracks.get(session_id, owner=self._scope_of(principal))
        if tr is not None and not await asyncio.to_thread(self.store.alive, [session_id]):
            self.tracks.drop(session_id)  # ended on another replica (deleted there) or expired
            return None
        return tr

    async def _forget_ended_tracks(self) -> None:
        ids = self.tracks.ids()
        alive = await asyncio.to_thread(self.store.alive, ids)
        for sid in ids:
            if sid not in alive:
                self.tracks.drop(sid)

    # -- frames

    def submit(self, att: Attachment, frame: FrameIn, deadline_s: float | None = None) -> asyncio.Future:
        """Admit one frame; the future resolves to a FrameOut (errors included, never raised)."""
        loop = asyncio.get_running_loop()
        fut = loop.create_future()
        received = time.perf_counter()
        budget = self.settings.frame_deadline_ms / 1000.0
        if deadline_s is not None:
            budget = min(budget, deadline_s)
        job = _Job(att, frame, None, received, time.monotonic() + budget, loop, fut)  # type: ignore[arg-type]
        try:
            if self.draining:
                raise NotReady("the server is shutting down")
            if att.lost:
                raise SessionBusy(att.session_id)
            stored = att.state.answers.get(frame.replay_key) if frame.replay_key is not None else None
            if stored is not None:  # answered before a failover: the same answer again, not a second fix
                fut.set_result(self._replayed_out(att.state, frame, stored, received))
                return fut
            if not math.isfinite(frame.t):
                raise InvalidFrame(f"frame {frame.sequence}: its timestamp (capture time) {frame.t!r} is not a finite "
                                   "number of seconds")
            if abs(frame.t) > _T_MAX_ABS:
                raise InvalidFrame(f"frame {frame.sequence}: its timestamp (capture time) {frame.t!r} s is not a usable "
                                   "time (more than 1969 years from 1970)")
            job.header = images.probe(frame.data, frame.encoding or att.state.image_encoding, self.limits,
                                      frame.width, frame.height)
            self._take_inflight(att.principal, 1)
            try:
                self.batcher.submit(att.worker, job)
            except BaseException:
                self._give_inflight(att.principal, 1)
                raise
        except STRMError as exc:
            fut.set_result(self._error_out(job, exc))
            return fut
        att.pending.add(fut)
        fut.add_done_callback(att.pending.discard)
        fut.add_done_callback(lambda _f, who=att.principal: self._give_inflight(who, 1))
        return fut

    # -- the per-principal in-flight quota (event loop only: no lock needed)

    def _check_inflight(self, principal: str, n: int) -> None:
        limit = self.settings.inflight_per_principal
        held = self._inflight.get(principal, 0)
        if held + n > limit:
            self.metrics.refused_frames.labels("principal_quota").inc(n)
            raise Overloaded(f"the API key {principal!r} has {held} frames in flight; {n} more would pass its quota of "
                             f"{limit} (max_inflight_per_principal)", self.settings.retry_after_s)

    def _take_inflight(self, principal: str, n: int) -> None:
        self._check_inflight(principal, n)
        self._inflight[principal] = self._inflight.get(principal, 0) + n

    def _give_inflight(self, principal: str, n: int) -> None:
        left = self._inflight.get(principal, 0) - n
        if left > 0:
            self._inflight[principal] = left
        else:
            self._inflight.pop(principal, None)
        freed = self._inflight_freed.pop(principal, None)
        if freed is not None:
            freed.set()

    async def inflight_slot(self, principal: str) -> None:
        """Wait until `principal` may put one more frame in flight: a stream is slowed to its key's quota
        (backpressure, like stream_max_inflight) instead of having frames refused."""
        while self._inflight.get(principal, 0) >= self.settings.inflight_per_principal:
            await self._inflight_freed.setdefault(principal, asyncio.Event()).wait()

    # -- stored answers (exactly once across a failover)

    @staticmethod
    def _answer_of(out: FrameOut) -> dict:
        """What a replayed answer needs, JSON-able (it is stored with the session state). No GMP image: a
        replayed answer carries the fix, and the client asks for the GMP again if it needs it."""
        f = out.fix
        floats = lambda v: [float(x) for x in v] if v is not None else None  # noqa: E731  (numpy scalars -> JSON)
        return {"t": float(f.t), "lat": float(f.lat), "lon": float(f.lon), "h": float(f.h_acc_m), "norm": floats(f.norm),
                "warming": bool(f.warming), "fill": int(f.fill), "head": floats(f.head), "untracked": floats(f.untracked),
                "heading": float(f.heading_deg) if f.heading_deg is not None else None, "model": out.model,
                "handoff": list(out.handoff) if out.handoff else None}

    def _replayed_out(self, state: SessionState, frame: FrameIn, a: dict, received: float) -> FrameOut:
        tup = lambda v: tuple(v) if v is not None else None  # noqa: E731
        fix = Fix(t=a["t"], lat=a["lat"], lon=a["lon"], h_acc_m=a["h"], norm=tuple(a["norm"]), warming=a["warming"],
                  fill=a["fill"], latent=np.zeros(0, np.float32), head=tup(a["head"]), untracked=tup(a["untracked"]),
                  heading_deg=a["heading"])
        self.metrics.frames.labels(a["model"] or "-", "replayed").inc()
        return FrameOut(state.session_id, frame.sequence, fix.t, capture_time=frame.capture_time, fix=fix,
                        model=a["model"], fill=fix.fill,
                        warming=fix.warming, handoff=tup(a["handoff"]), latency_s=time.perf_counter() - received)

    def check_request(self, frames: list[FrameIn], encoding: str | None = None) -> None:
        """The per-request limits: the frame count, and the decoded-pixel budget summed from the frames'
        headers (nothing is decoded; a frame whose header is bad is refused on its own in submit)."""
        s = self.settings
        if len(frames) > s.max_frames_per_request:
            raise ValidationFailed([f"{len(frames)} frames; at most {s.max_frames_per_request} per request"],
                                   subject="request")
        total = 0
        for f in frames:
            try:
                header = images.probe(f.data, f.encoding or encoding, self.limits, f.width, f.height)
            except InvalidFrame:
                continue
            total += header.width * header.height
        if total > s.max_request_pixels:
            raise RequestTooLarge(f"the request's {len(frames)} frames hold {total} pixels; one request may hold "
                                  f"{s.max_request_pixels} (max_request_pixels): send fewer or smaller frames")

    async def localize(self, spec: SessionSpec, frames: list[FrameIn], deadline_s: float | None = None, *,
                       principal: Principal) -> list[FrameOut]:
        """A sequence without a stored session: fixes in capture-time order."""
        self.require_ready()
        self.check_request(frames, spec.image_encoding)
        self._check_inflight(principal.name, len(frames))  # the key's own quota first: the more specific answer
        self.batcher.admit(len(frames))
        rec = await asyncio.to_thread(self.router.pick, spec)
        state = self._new_state(spec, rec, ephemeral=True)
        att = self._attach(state, "ephemeral", resumed=False, principal=principal)
        try:
            # A NaN key would scramble the sort; such frames go last and are refused one by one in submit.
            in_order = sorted(frames, key=lambda f: (0, f.t) if math.isfinite(f.t) else (1, 0.0))
            futs = [self.submit(att, f, deadline_s) for f in in_order]
            return list(await asyncio.gather(*futs))
        finally:
            await self.close_attachment(att)

    async def push(self, session_id: str, frames: list[FrameIn], spec: SessionSpec | None = None, *,
                   principal: Principal) -> list[FrameOut]:
        """REST: attach, push frames in order, detach."""
        self.check_request(frames)
        self.require_ready()
        self._check_inflight(principal.name, len(frames))  # the key's own quota first: the more specific answer
        self.batcher.admit(len(frames))
        owner = new_owner(self.replica_id)
        check_session_id(session_id)
        # A live stream here renews its lease until it ends: waiting for it (lease_wait_s, meant for
        # the lease of a replica that died) would only delay the same refusal. Only for the session's
        # own principal: anyone else gets the store's SessionNotFound, as for an unknown id.
        scope = self._scope_of(principal)
        if any(a.stream and not a.lost and a.session_id == session_id and a.state.owned_by(scope)
               for a in self._attachments.values()):
            raise SessionBusy(session_id, holder="a live stream on this server")
        state = await self._acquire(session_id, owner, principal)
        att = self._attach(state, owner, resumed=True, principal=principal)
        try:
            await asyncio.to_thread(self._revalidate_model, state)
            futs = [self.submit(att, f) for f in frames]
            return list(await asyncio.gather(*futs))
        finally:
            await self.close_attachment(att)

    # -- the worker side

    def _error_out(self, job: _Job, exc: STRMError) -> FrameOut:
        state = job.att.state
        out = FrameOut(state.session_id, job.frame.sequence, job.frame.t, capture_time=job.frame.capture_time,
                       error=exc, model=state.model_ref or "",
                       latency_s=time.perf_counter() - job.received)
        self.metrics.frames.labels(out.model or "-", type(exc).__name__).inc()
        return out

    def _process(self, batch: list[_Job]) -> None:
        now = time.monotonic()
        live: list[_Job] = []
        for job in batch:
            if job.future.cancelled():
                continue
            try:
                if now > job.deadline:
                    raise FrameDeadlineExceeded(
                        f"frame {job.frame.sequence} waited {time.perf_counter() - job.received:.3f} s, past its deadline"
                    )
                job.rgb = images.decode(job.frame.data, job.header)
                live.append(job)
            except STRMError as exc:
                job.out = self._error_out(job, exc)
        by_model: dict[str, list[_Job]] = {}
        for job in live:
            by_model.setdefault(job.att.state.model_ref, []).append(job)
        for ref, jobs in by_model.items():
            try:
                with self.registry.acquire(ref) as runtime:
                    self._run_model(runtime, jobs)
            except ModelNotFound as exc:
                err = ModelUnavailable(f"model {ref} is no longer in the registry: {exc}")
                for job in jobs:
                    if job.out is None:
                        job.out = self._error_out(job, err)
            except STRMError as exc:
                for job in jobs:
                    if job.out is None:
                        job.out = self._error_out(job, exc)
        self._route(live)
        self._persist(batch)
        try:
            self.tracks.record(batch)
        except Exception:  # a view for people: never fails a batch
            log.exception("recording tracks failed")
        for job in batch:
            if job.out is None:  # cancelled before processing
                continue
            job.loop.call_soon_threadsafe(_resolve, job.future, job.out)

    def _run_model(self, runtime: Runtime, jobs: list[_Job]) -> None:
        pixels = runtime.preprocess([j.rgb for j in jobs])
        mus = runtime.encode(pixels)
        finite = finite_rows(mus)
        ready: list[_Job] = []
        rows: list[int] = []
        for row, (job, mu) in enumerate(zip(jobs, mus)):
            state = job.att.state
            if not finite[row]:  # never into the session's buffer: it would poison every later window
                job.out = self._error_out(job, ModelOutputNotFinite(runtime.ref, "encoder"))
                continue
            if state.buffer is None:
                state.buffer = new_buffer(runtime)
            if state.tracker is None and runtime.tracker is not None:
                # One seed for every stream: the same frames get the same fixes here and in `strm evaluate`.
                state.tracker = runtime.tracker.new_state(seed=0)
            t = job.frame.t
            try:
                if state.buffer.add(t, mu):
                    state.recent.clear()  # a long gap: the old frames cannot make a window any more
            except InvalidFrame as exc:
                job.out = self._error_out(job, exc)
                continue
            job.window = state.buffer.window_at(t)  # a copy: later frames of the batch do not change it
            ready.append(job)
            rows.append(row)
        if not ready:
            return
        # A session's frames in one batch update its tracker in order, as a lone stream would.
        fixes = fixes_for_windows(runtime, [j.frame.t for j in ready], [j.window for j in ready], pixels=pixels[rows],
                                  trackers=[j.att.state.tracker for j in ready])
        want: list[int] = []
        m = runtime.manifest
        for i, (job, fix) in enumerate(zip(ready, fixes)):
            state = job.att.state
            if isinstance(fix, STRMError):  # a non-finite head, latent-map or tracker output: nothing is kept
                job.out = self._error_out(job, fix)
                continue
            state.frames += 1
            state.last_fix = (fix.t, fix.lat, fix.lon, fix.h_acc_m)
            state.last_sequence = max(state.last_sequence, job.frame.sequence)
            state.updated_at = time.time()
            job.out = FrameOut(state.session_id, job.frame.sequence, fix.t, capture_time=job.frame.capture_time,
                               fix=fix, model=runtime.ref, fill=fix.fill,
                               warming=fix.warming)
            if m.with_recon and self._wants_gmp(state, job.frame):
                want.append(i)
        if want:
            imgs = checked_gmp_images(runtime, [fixes[i] for i in want])
            for i, img in zip(want, imgs):
                if isinstance(img, STRMError):
                    ready[i].out = self._error_out(ready[i], img)
                    continue
                state = ready[i].att.state
                ready[i].out.gmp = GmpOut(images.encode(img, state.gmp_format), state.gmp_format, m.gmp.width,
                                          m.gmp.height, m.gmp.meters_per_pixel)
                self.metrics.gmp.labels(runtime.ref).inc()
        for job in ready:
            if job.out.error is not None:
                continue
            job.out.latency_s = time.perf_counter() - job.received
            self.metrics.frames.labels(runtime.ref, "OK").inc()
            self.metrics.frame_latency.labels(runtime.ref).observe(job.out.latency_s)

    @staticmethod
    def _wants_gmp(state: SessionState, frame: FrameIn) -> bool:
        if state.gmp_mode == GMP_EVERY_N:
            return (state.frames - 1) % state.gmp_every_n == 0
        if state.gmp_mode == GMP_ON_REQUEST:
            return frame.want_gmp
        return False

    def _route(self, jobs: list[_Job]) -> None:
        """Per session, in frame order: keep the frame for a later handoff, then route on its fix.
        A handoff at frame k re-runs the session's later frames of this batch on the new model,
        so batching never changes the answers."""
        px = self.settings.handoff_frame_px
        per_session: dict[int, list[_Job]] = {}
        for job in jobs:
            per_session.setdefault(id(job.att), []).append(job)
        for session_jobs in per_session.values():
            for k, job in enumerate(session_jobs):
                out = job.out
                state = job.att.state
                if out is None or out.fix is None or out.model != state.model_ref:
                    continue
                if state.recent.capacity:
                    rgb = job.rgb
                    state.recent.offer(job.frame.t, make=lambda: images.encode(images.shrink(rgb, px), images.JPEG, 90))
                try:
                    target = self.router.observe(state, out.fix)
                    if target is None:
                        continue
                    later = [j for j in session_jobs[k + 1:] if j.out is not None and j.out.fix is not None]
                    out.handoff = self._handoff(state, target, upto_t=job.frame.t)
                    if later:
                        state.frames -= len(later)
                        for j in later:
                            j.out = None
                        with self.registry.acquire(target.ref) as runtime:
                            self._run_model(runtime, later)
                except STRMError as exc:
                    log.warning("handoff of session %s failed: %s", state.session_id, exc)

    def _handoff(self, state: SessionState, target: ModelRecordLike, upto_t: float) -> tuple[str, str, int]:
        """Move the session to `target`, re-encoding its recent frames (up to upto_t) into a fresh buffer."""
        old = state.model_ref
        frames = [item for item in state.recent.items if item[0] <= upto_t]
        with self.registry.acquire(target.ref) as runtime:
            buffer = new_buffer(runtime)
            if frames:
                rgbs = [images.decode(b, images.probe(b, images.JPEG, self.limits)) for _, b in frames]
                mus = runtime.encode(runtime.preprocess(rgbs))
                for (t, _), mu in zip(frames, mus):
                    buffer.add(t, mu)
        self._set_model(state, target)
        state.buffer = buffer
        state.recent.items = frames[-state.recent.capacity:] if state.recent.capacity else []
        state.handoffs += 1
        self.metrics.handoffs.labels(old or "-", target.ref).inc()
        log.info("session %s handed off %s -> %s (%d frames re-encoded)", state.session_id, old, target.ref, len(frames))
        return (old or "", target.ref, len(frames))

    def _persist(self, batch: list[_Job]) -> None:
        seen: dict[int, Attachment] = {}
        for job in batch:
            if not job.att.state.ephemeral and job.out is not None:
                seen[id(job.att)] = job.att
        cap = self.settings.session_replay_answers
        for job in batch:  # the answers are stored with the state that produced them (one save below)
            if (job.frame.replay_key is not None and job.out is not None and job.out.fix is not None
                    and not job.att.state.ephemeral):
                job.att.state.remember(job.frame.replay_key, self._answer_of(job.out), cap)
        for att in seen.values():
            # An answer goes out only once the state that produced it is stored: a frame whose state
            # could not be written is answered with the reason (ABORTED / UNAVAILABLE) and is resent
            # by the client after it resumes, so no fix is lost or counted twice.
            exc = (att.lost_reason or SessionBusy(att.session_id)) if att.lost else None
            if exc is None:
                try:
                    nbytes = self.store.save(att.state, att.owner)
                    self.metrics.session_bytes.observe(nbytes)
                    continue
                except (SessionBusy, SessionNotFound) as busy:  # another's lease now, or the session was ended
                    exc = busy
                except Exception as down:  # the store is down: the resume point is not written
                    log.warning("saving session %s failed: %s", att.session_id, down)
                    exc = StoreUnavailable(f"{down if isinstance(down, StoreUnavailable) else f'the session store failed: {down}'}"
                                           f" (frame not processed; resume with session_id={att.session_id})")
                att.lost, att.lost_reason = True, exc
            for job in batch:
                if job.att is att and job.out is not None:
                    job.out = self._error_out(job, exc)

    # -- registry pass-through (blocking; the adapters run these in a thread)

    def list_models(self, name: str | None = None, include_retired: bool = False,
                    page: PageRequest = PageRequest()) -> ModelPage:
        """One page of the catalog (service.model_pages): its models and the token of the next."""
        recs = self.require_ready().list(name=name, include_retired=include_retired)
        s = self.settings
        return page_of(recs, page, default_size=s.models_page_size, max_size=s.models_page_max,
                       max_bytes=s.models_page_bytes)

    def get_model(self, ref: str):
        return self.require_ready().get(ref)

    def resolve(self, lat: float, lon: float):
        if not (math.isfinite(lat) and math.isfinite(lon) and -90 <= lat <= 90 and -180 <= lon <= 180):
            raise ValidationFailed([f"lat={lat} lon={lon} is not a WGS84 position"], subject="request")
        return self.require_ready().resolve(lat, lon)

    def upload(self, chunks: Iterable[bytes], aliases: Iterable[str] = ()):
        return self.require_ready().upload_stream(chunks, aliases=tuple(aliases))

    def set_alias(self, name: str, alias: str, version: int):
        reg = self.require_ready()
        reg.set_alias(name, alias, version)
        return reg.get(f"{name}@{alias}")

    def delete_model(self, ref: str):
        reg = self.require_ready()
        return reg.delete(reg.get(ref).ref)
