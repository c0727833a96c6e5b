"""The localisation core: the thin orchestration over the frame path. Knows nothing of HTTP or gRPC.

It owns the lifecycle (load the registry, housekeeping, drain), the sessions' leases (open,
resume, close) and admission; the work on frames is in the modules it wires together:

  service.admission   per-request limits, capture times, each key's frames in flight
  service.batcher     fair per-worker queues; worker threads hand whole batches to ...
  service.ahead       ... and, when idle, build each slots-mode stream's next prefix beforehand
  service.pipeline    ... the FramePipeline: decode -> encode -> localize -> GMP -> route -> persist -> answer
  service.routing     which model serves a session, and the handoff to the next region
  service.sessions    the session state and its stores (memory, Redis)

docs/architecture.md follows one frame through these, one hop per line.
"""

from __future__ import annotations

import asyncio
import functools
import logging
import math
import time
from collections import Counter
from collections.abc import Callable, Iterable

import cv2

from model_registry.errors import ValidationFailed
from service import images
from service.admission import InflightQuota, check_capture_time, check_request
from service.ahead import AheadBuilder
from service.auth import ADMIN, Principal
from service.batcher import Batcher
from service.decoding import DecodeStage
from service.errors import FrameInFlight, NotReady, SessionBusy, SessionNotFound, StoreUnavailable
from service.frames import Admitted, Attachment, FrameIn, FrameOut, SessionSpec, error_out, replayed_out
from service.metrics import Metrics
from service.model_pages import ModelPage, PageRequest, page_of
from service.pipeline import FramePipeline
from service.registry_port import ModelRecordLike, RegistryPort
from service.routing import Router
from service.sessions import (
    MemorySessionStore,
    RedisSessionStore,
    SessionState,
    SessionStore,
    check_session_id,
    new_owner,
    new_session_id,
)
from service.settings import ServiceSettings, usable_cores
from service.tracks import TrackLog
from strm.bundle.errors import STRMError

log = logging.getLogger("strm.service")


def make_store(s: ServiceSettings) -> SessionStore:
    if s.session_backend == "redis":
        return RedisSessionStore(s.redis_url, s.redis_prefix, s.max_sessions, s.session_idle_ttl_s, s.session_lease_ttl_s,
                                 max_per_principal=s.sessions_per_principal)
    return MemorySessionStore(s.max_sessions, s.session_idle_ttl_s, max_per_principal=s.sessions_per_principal)


def scope_of(principal: Principal) -> str | None:
    """The owner a principal may act for: None (any) for admin, else its own name."""
    return None if ADMIN in principal.scopes else principal.name


def _discard_key(in_flight: set, key: int, _future: asyncio.Future) -> None:
    in_flight.discard(key)


def _give_slot(quota: InflightQuota, principal: str, future: asyncio.Future) -> None:
    answered = not future.cancelled() and future.exception() is None
    quota.give(principal, 1, future.result().latency_s if answered else 0.0)


class LocalizationCore:
    def __init__(
        self,
        settings: ServiceSettings,
        registry_factory: Callable[[Callable], RegistryPort],
        store: SessionStore | None = None,
        metrics: Metrics | None = None,
    ):
        s = self.settings = settings
        self.metrics = metrics or Metrics()
        self.replica_id = new_session_id()[:12]
        self._registry_factory = registry_factory
        self.registry: RegistryPort | None = None
        self.router: Router | None = None
        self.pipeline: FramePipeline | None = None
        self.store: SessionStore = store or make_store(s)
        self.limits = images.Limits(s.max_frame_bytes, s.max_image_width, s.max_image_height, s.max_image_pixels)
        # OpenCV's own thread pool (the tracker's remap, blur and template matching) would give every inference
        # worker a thread per core: each gets inference_threads, as its onnxruntime sessions do (process-wide).
        cv2.setNumThreads(s.inference_threads or usable_cores())
        self.ready = False
        self.draining = False
        self.load_error: str | None = None
        self._attachments: dict[int, Attachment] = {}
        self._attached_per_worker = [0] * s.inference_workers
        self._keys_per_worker: list[Counter[str]] = [Counter() for _ in range(s.inference_workers)]  # attachments by key
        self._drain_hooks: dict[int, Callable[[], None]] = {}
        self.ahead = AheadBuilder(s.inference_workers, lambda: self.registry) if s.build_ahead else None
        # The batcher's workers run the pipeline, which exists once the registry is loaded (`load`): frames
        # reach a worker only after require_ready.
        self.batcher = Batcher(None, lambda worker: self._attached_per_worker[worker], self.metrics,
                               s.inference_workers, s.max_batch, s.max_wait_ms / 1000.0, s.queue_max_frames,
                               s.retry_after_s, idle=self.ahead.work if self.ahead else None,
                               keys_on=lambda worker: len(self._keys_per_worker[worker]),
                               shared_max_batch=s.shared_max_batch)
        self.inflight = InflightQuota(s.inflight_per_principal, s.retry_after_s, self.metrics,
                                      s.shared_inflight_per_principal_limit, self._keys_streaming,
                                      shared_duty=s.shared_duty)
        self.decoder = DecodeStage(s.decode_workers, s.decodes_per_principal, s.decoded_bytes_per_principal,
                                   s.max_decoded_bytes, enqueue=self.batcher.put, fail=self._decode_failed,
                                   input_size=self._input_size, nice=s.decode_nice)
        self._input_sizes: dict[str, tuple[int, int]] = {}  # model ref -> its encoder's (w, h): refs never change
        self.batcher.busy = lambda: self.decoder.saturated
        self._tasks: list[asyncio.Task] = []
        self._closing: set[asyncio.Task] = set()  # close_attachment's, held until done (they outlive a cancelled caller)
        # recent fixes per session, for the operator page (GET /v1/tracks); none outlives its session's idle TTL
        self.tracks = TrackLog(max_idle_s=s.session_idle_ttl_s)

    @property
    def active_streams(self) -> int:
        return len(self._attachments)

    # -- lifecycle

    def load(self) -> None:
        """Open the registry and warm the configured models (blocking; health says NOT_SERVING until done)."""
        s = self.settings
        self.registry = self._registry_factory(self._registry_changed)
        self.router = Router(self.registry, s.handoff_margin_m, s.handoff_confirm_fixes, handoff_frames=s.handoff_frames,
                             keep_within_m=s.handoff_keep_within_m)
        self.pipeline = FramePipeline(self.registry, self.router, self.store, self.metrics, self.tracks,
                                      handoff_frame_px=s.handoff_frame_px, replay_answers=s.session_replay_answers,
                                      limits=self.limits, after_batch=self._after_batch if self.ahead else None)
        self.batcher.handle = self.pipeline
        self.metrics.watch_registry(self.registry.stats)
        for ref in s.warm_models:
            self.registry.warm(ref)
        self.ready = True

    def _router(self) -> Router:
        """The router, once the registry is loaded (every call that routes comes after require_ready)."""
        if self.router is None:
            raise NotReady("the model registry is not loaded yet")
        return self.router

    def _registry_changed(self, *_args, **_kwargs) -> None:
        if self.router is not None:  # the registry may report changes while it opens, before the router exists
            self.router.forget()

    def _keys_streaming(self) -> int:
        """How many API keys have sessions attached on this replica (streams, and requests being answered)."""
        keys = self._keys_per_worker
        return len(keys[0]) if len(keys) == 1 else len(set().union(*keys))

    def _input_size(self, job: Admitted) -> tuple[int, int] | None:
        """The (w, h) the frame's model takes (a handoff may still change the model: its frames are then
        resized again by Runtime.preprocess)."""
        ref = job.att.view.model_ref
        if not ref or self.registry is None:
            return None
        size = self._input_sizes.get(ref)
        if size is None:
            try:
                fpp = self.registry.get(ref).manifest.fpp
            except STRMError:
                return None
            size = self._input_sizes[ref] = (fpp.width, fpp.height)
        return size

    def _decode_failed(self, job: Admitted, exc: STRMError) -> None:
        self.batcher.unreserve()
        out = job.error(exc)
        self.metrics.frames.labels(out.model or "-", type(exc).__name__).inc()
        job.future.set_result(out)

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
                    if not att.view.ephemeral and not await asyncio.to_thread(self.store.renew, att.session_id, att.owner,
                                                                              att.view.principal):
                        ended = not await asyncio.to_thread(self.store.alive, [att.session_id])
                        att.lose(SessionNotFound(f"session {att.session_id} was ended (deleted) while attached; "
                                                 "open a new one") if ended else SessionBusy(att.session_id))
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
        if self._closing:  # attachments letting go: their sessions saved and leases released first
            await asyncio.gather(*self._closing, return_exceptions=True)
        for task in self._tasks:
            task.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        await asyncio.to_thread(self.batcher.stop)
        self.decoder.close()
        if self.registry is not None:
            await asyncio.to_thread(self.registry.close)
        await asyncio.to_thread(self.store.close)

    # -- sessions

    def _new_state(self, spec: SessionSpec, rec: ModelRecordLike, principal: Principal,
                   ephemeral: bool = False) -> SessionState:
        state = SessionState(session_id=new_session_id(), pin=spec.model or None, prior=spec.prior, ephemeral=ephemeral,
                             principal=principal.name)
        state.set_policy(spec.gmp_mode, spec.gmp_every_n, spec.gmp_format, spec.image_encoding)
        state.put_on(*self._router().assignment(rec))
        return state

    async def _reroute(self, state: SessionState) -> None:
        """A resumed session onto a model that is still there (before it is attached)."""
        onto = await asyncio.to_thread(self._router().reroute, state)
        if onto is not None:
            state.put_on(*onto)

    def _attach(self, state: SessionState, owner: str, resumed: bool, principal: Principal,
                stream: bool = False) -> Attachment:
        # The least loaded worker: hashing session ids splits streams unevenly between workers, and the
        # busier one sets the pace while the other runs dry.
        worker = min(range(len(self._attached_per_worker)), key=self._attached_per_worker.__getitem__)
        att = Attachment(state, owner, worker, principal=principal.name, resumed=resumed, stream=stream)
        self._attachments[id(att)] = att
        self._attached_per_worker[att.worker] += 1
        self._keys_per_worker[att.worker][att.principal] += 1
        self.metrics.active_sessions.set(len(self._attachments))
        return att

    def _after_batch(self, batch: list) -> None:
        """On the worker's thread, once its batch is answered."""
        worker = self.batcher.current_worker()
        if self.ahead is not None and worker is not None:
            self.ahead.touched(batch, worker)

    def _rehome(self, att: Attachment) -> None:
        """Before a frame of an attachment with none in flight: when its worker is busy (a batch running or
        frames queued) and another is idle, the attachment moves there. Its frames keep their order (none
        is in flight to overtake), and a frame of one key no longer waits behind another key's batch on
        its worker while a core has nothing to do. (Called on the event loop, as _attach.)"""
        if att.pending or len(self._attached_per_worker) == 1 or id(att) not in self._attachments:
            return
        idle = self.batcher.idle_workers()
        if not idle or att.worker in idle or self.batcher.in_batch(att):
            return  # in a running batch: a frame whose future was cancelled still runs there, on its state
        worker = min(idle, key=self._attached_per_worker.__getitem__)
        old = att.worker
        if self.ahead is not None:
            if not self.ahead.moved(att, worker):
                return
        else:
            att.worker = worker
        for w, step in ((old, -1), (worker, 1)):
            self._attached_per_worker[w] += step
            keys = self._keys_per_worker[w]
            keys[att.principal] += step
            if keys[att.principal] <= 0:
                del keys[att.principal]

    async def _acquire(self, session_id: str, owner: str, principal: Principal) -> SessionState:
        """Take the session's lease for `principal`: another principal's session is SessionNotFound, like an unknown id."""
        check_session_id(session_id)
        state = await asyncio.to_thread(self.store.acquire, session_id, owner, self.settings.lease_wait_s,
                                        scope_of(principal))
        state.claim(principal.name)
        return state

    async def open(self, spec: SessionSpec, session_id: str | None = None, *, principal: Principal) -> Attachment:
        """Open a new session for `principal`, or resume its `session_id` (waiting up to lease_wait_s for the lease)."""
        self.require_ready()
        owner = new_owner(self.replica_id)
        if session_id:
            state = await self._acquire(session_id, owner, principal)
            try:
                state.set_policy(spec.gmp_mode, spec.gmp_every_n, spec.gmp_format, spec.image_encoding)
                await self._reroute(state)
            except BaseException:
                await asyncio.to_thread(self.store.release, session_id, owner)
                raise
            return self._attach(state, owner, resumed=True, principal=principal, stream=True)
        rec = await asyncio.to_thread(self._router().pick, spec)
        state = self._new_state(spec, rec, principal)
        await asyncio.to_thread(self.store.create, state, owner, self.settings.session_limit_for(principal.scopes))
        return self._attach(state, owner, resumed=False, principal=principal, stream=True)

    async def close_attachment(self, att: Attachment) -> None:
        """Wait for the attachment's in-flight frames, then persist and release the lease. It runs to its end
        even when the caller is cancelled while it waits (a client's cancel or deadline can cancel the call
        again as it lets go): a lease left held would refuse the session's resume until it lapsed."""
        task = asyncio.ensure_future(self._close_attachment(att))
        self._closing.add(task)
        task.add_done_callback(self._closing.discard)
        await asyncio.shield(task)

    async def _close_attachment(self, att: Attachment) -> None:
        if att.pending:
            await asyncio.gather(*list(att.pending), return_exceptions=True)
        if self._attachments.pop(id(att), None) is not None:
            self._attached_per_worker[att.worker] -= 1
            keys = self._keys_per_worker[att.worker]
            keys[att.principal] -= 1
            if keys[att.principal] <= 0:
                del keys[att.principal]
        if self.ahead is not None:
            self.ahead.detached(att)
        self._drain_hooks.pop(id(att), None)
        self.metrics.active_sessions.set(len(self._attachments))
        if att.view.ephemeral:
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
        return await asyncio.to_thread(self.store.peek, session_id, scope_of(principal))

    async def delete_session(self, session_id: str, *, principal: Principal) -> bool:
        """End a session: the principal's own, or any for admin. Its operator track (frames, GMPs) goes with it."""
        check_session_id(session_id)
        found = await asyncio.to_thread(self.store.delete, session_id, scope_of(principal))
        if found:
            self.tracks.drop(session_id)
        return found

    async def list_sessions(self, principal: Principal, limit: int) -> list[tuple[str, str | None]]:
        """Live sessions: the principal's own, or every one for admin (with its owner)."""
        return await asyncio.to_thread(self.store.list, scope_of(principal), limit)

    # -- the operator view (per replica): only the principal's own sessions, and only while they live

    async def list_tracks(self, principal: Principal, points: int | None, active_within_s: float | None) -> list[dict]:
        ids = self.tracks.ids()
        alive = await asyncio.to_thread(self.store.alive, ids)
        for sid in ids:
            if sid not in alive:
                self.tracks.drop(sid)
        return self.tracks.list(points, active_within_s, owner=scope_of(principal))

    async def track(self, session_id: str, principal: Principal):
        """The session's track, or None when it is not this principal's or has ended (the same answer)."""
        tr = self.tracks.get(session_id, owner=scope_of(principal))
        if tr is not None and not await asyncio.to_thread(self.store.alive, [session_id]):
            self.tracks.drop(session_id)  # ended on another replica (deleted there) or expired
            return None
        return tr

    # -- frames

    def submit(self, att: Attachment, frame: FrameIn, deadline_s: float | None = None) -> asyncio.Future:
        """Admit one frame; the future resolves to a FrameOut (errors included, never raised)."""
        loop = asyncio.get_running_loop()
        fut = loop.create_future()
        received = time.perf_counter()
        budget = self.settings.frame_deadline_ms / 1000.0
        if deadline_s is not None:
            budget = min(budget, deadline_s)
        try:
            if self.draining:
                raise NotReady("the server is shutting down")
            if att.lost:
                raise SessionBusy(att.session_id)
            stored = att.view.answers.get(frame.replay_key) if frame.replay_key is not None else None
            if stored is not None:  # answered before a failover: the same answer again, not a second fix
                self.metrics.frames.labels(stored["model"] or "-", "replayed").inc()
                fut.set_result(replayed_out(att.session_id, frame, stored, received))
                return fut
            if frame.replay_key is not None and frame.replay_key in att.in_flight:
                raise FrameInFlight(frame.replay_key)  # processed twice, it would move the session twice
            check_capture_time(frame)
            header = images.probe(frame.data, frame.encoding or att.view.image_encoding, self.limits,
                                  frame.width, frame.height)
            self.inflight.take(att.principal, 1)
            try:
                self.batcher.reserve()
            except BaseException:
                self.inflight.give(att.principal, 1)
                raise
            cost = self.pipeline.frame_cost(att.view.model_ref) if self.pipeline is not None else 1.0
            self._rehome(att)
            self.decoder.submit(Admitted(att, frame, header, received, time.monotonic() + budget, loop, fut, cost=cost))
        except STRMError as exc:
            out = error_out(att, frame, exc, received)
            self.metrics.frames.labels(out.model or "-", type(exc).__name__).inc()
            fut.set_result(out)
            return fut
        att.pending.add(fut)
        fut.add_done_callback(att.pending.discard)
        if frame.replay_key is not None:
            att.in_flight.add(frame.replay_key)
            fut.add_done_callback(functools.partial(_discard_key, att.in_flight, frame.replay_key))
        fut.add_done_callback(functools.partial(_give_slot, self.inflight, att.principal))
        return fut

    async def inflight_slot(self, principal: str) -> None:
        """Wait until `principal` may put one more frame in flight (a stream's backpressure)."""
        await self.inflight.slot(principal)

    def _admit_request(self, frames: list[FrameIn], encoding: str | None, principal: Principal) -> None:
        s = self.settings
        check_request(frames, encoding, self.limits, s.max_frames_per_request, s.max_request_pixels)
        self.require_ready()
        self.inflight.check(principal.name, len(frames))  # the key's own quota first: the more specific answer
        self.batcher.admit(len(frames))

    async def localize(self, spec: SessionSpec, frames: list[FrameIn], deadline_s: float | None = None, *,
                       principal: Principal) -> list[FrameOut]:
        """A sequence without a stored session: fixes in capture-time order."""
        if not frames:
            raise ValidationFailed(["frames: at least one frame is needed"], subject="request")
        self.require_ready()
        self._admit_request(frames, spec.image_encoding, principal)
        rec = await asyncio.to_thread(self._router().pick, spec)
        att = self._attach(self._new_state(spec, rec, principal, ephemeral=True), "ephemeral", resumed=False,
                           principal=principal)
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
        self._admit_request(frames, None, principal)
        owner = new_owner(self.replica_id)
        check_session_id(session_id)
        # A live stream here renews its lease until it ends: waiting for it (lease_wait_s, meant for
        # the lease of a replica that died) would only delay the same refusal. Only for the session's
        # own principal: anyone else gets the store's SessionNotFound, as for an unknown id.
        scope = scope_of(principal)
        if any(a.stream and not a.lost and a.session_id == session_id and a.view.owned_by(scope)
               for a in self._attachments.values()):
            raise SessionBusy(session_id, holder="a live stream on this server")
        state = await self._acquire(session_id, owner, principal)
        try:
            await self._reroute(state)
        except BaseException:
            await asyncio.to_thread(self.store.release, session_id, owner)
            raise
        att = self._attach(state, owner, resumed=True, principal=principal)
        try:
            futs = [self.submit(att, f) for f in frames]
            return list(await asyncio.gather(*futs))
        finally:
            await self.close_attachment(att)

    # -- registry pass-through (blocking; the adapters run these in a thread)

    def list_models(self, name: str | None = None, include_retired: bool = False,
                    page: PageRequest = PageRequest()) -> ModelPage:
        """One page of the catalog (service.model_pages): its models and the token of the next."""
        recs = self.require_ready().list(name=name, include_retired=include_retired)
        s = self.settings
        return page_of(recs, page, default_size=s.models_page_size, max_size=s.models_page_max,
                       max_bytes=s.models_page_bytes)

    def get_model(self, ref: str):
        if not ref:
            raise ValidationFailed(["ref: empty; name a model as name, name@version or name@alias"], subject="request")
        return self.require_ready().get(ref)

    def resolve(self, lat: float, lon: float):
        if not (math.isfinite(lat) and math.isfinite(lon) and -90 <= lat <= 90 and -180 <= lon <= 180):
            raise ValidationFailed([f"lat={lat} lon={lon} is not a WGS84 position"], subject="request")
        return self.require_ready().resolve(lat, lon)

    def upload(self, chunks: Iterable[bytes], aliases: Iterable[str] = ()):
        return self.require_ready().upload_stream(chunks, aliases=tuple(aliases))

    def set_alias(self, name: str, alias: str, version: int):
        if version < 1:  # as REST's schema says (version >= 1): one mistake, one answer
            raise ValidationFailed([f"version: {version} is not a version (versions start at 1)"], subject="request")
        reg = self.require_ready()
        reg.set_alias(name, alias, version)
        return reg.get(f"{name}@{alias}")

    def delete_model(self, ref: str):
        """Delete one version, named explicitly (name@version or name@alias): a bare name would delete
        whichever version is latest, and move `latest` silently."""
        if "@" not in ref:
            raise ValidationFailed([f"ref: {ref!r} names no version; delete name@version or name@alias"],
                                   subject="request")
        reg = self.require_ready()
        return reg.delete(reg.get(ref).ref)
