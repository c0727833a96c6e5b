"""The frame pipeline: what a worker thread does with one batch, top to bottom.

    decode       Admitted -> Decoded          past-deadline frames answered, the image decoded
    encode       Decoded  -> Windowed         per model, one encoder call for the whole batch; buffer.add, window_at
    localize     Windowed -> Fix              the head, one call per window length (+ latent map, tracker)
    gmp          Fix      -> GmpOut           the GMP decoder, batched, for the frames the session's policy picks;
                                              then each frame's FrameOut
    route        per session, in frame order  keep the frame for a later handoff; hand off when the fix left the region
    persist      per session                  save the state; a frame is answered only once its state is stored
    answer       back on the event loop       each frame's future resolves to its FrameOut

Every frame of the batch gets exactly one FrameOut (an error is a FrameOut too), keyed by its Admitted
value. Each stage returns its answers; none fills in another's. The sessions' states are changed only
here, on the worker that serves them, through SessionState's methods; after persist each attachment
publishes its snapshot (Attachment.publish) for the event loop.
"""

from __future__ import annotations

import asyncio
import logging
import threading
import time
import weakref
from collections.abc import Callable
from dataclasses import replace

import numpy as np

from model_registry.errors import ModelNotFound
from service import images
from service.errors import FrameDeadlineExceeded, ModelUnavailable, SessionBusy, SessionNotFound, StoreUnavailable
from service.frames import VIEW_PX, Admitted, Attachment, Decoded, FrameOut, GmpOut, Windowed, answer_of, wants_gmp
from service.metrics import Metrics
from service.registry_port import ModelRecordLike, RegistryPort
from service.routing import Router
from service.sessions import SessionState, SessionStore
from service.tracks import TrackedFix, TrackLog
from strm.bundle.errors import InvalidFrame, ModelOutputNotFinite, STRMError
from strm.runtime import Runtime
from strm.runtime.buffer import Window
from strm.runtime.latent_map import MapTrack
from strm.runtime.slots import SlotWindow, StepCaches
from strm.runtime.stream import Fix, checked_gmp_images, finite_rows, fixes_for_windows, followed_track, new_buffer
from strm.runtime.tracker import Prior

log = logging.getLogger("strm.service")

Answers = dict[Admitted, FrameOut]

STEP_CACHE_MODELS = 4  # slots-mode models a worker keeps stacked caches for (see step_caches)


def _resolve(answered: list[tuple[asyncio.Future, FrameOut]]) -> None:
    for fut, value in answered:
        if not fut.done():
            fut.set_result(value)


class FrameCosts:
    """What one frame of each model costs the worker (seconds, an exponential moving average over its
    batches), as the fair queue charges it; relative to the cheapest model seen, so a frame of an
    ordinary model costs about 1. Written by the workers, read on the event loop: a dict of floats."""

    def __init__(self, smoothing: float = 0.2):
        self.smoothing = smoothing
        self._seconds: dict[str, float] = {}
        self._cheapest = 0.0  # kept by observe(), so that of() is a lookup on the event loop

    def observe(self, ref: str, seconds: float) -> None:
        old = self._seconds.get(ref)
        self._seconds[ref] = seconds if old is None else old + self.smoothing * (seconds - old)
        self._cheapest = min(self._seconds.values())

    def of(self, ref: str | None) -> float:
        seconds = self._seconds.get(ref) if ref else None
        if not seconds or self._cheapest <= 0:
            return 1.0
        return max(1.0, seconds / self._cheapest)


def stream_track(state: SessionState) -> MapTrack | tuple | None:
    """The session's fixes as the map's radius reads them: its track, or (stored before tracks) its last fix."""
    return MapTrack(*state.map_track) if state.map_track is not None else state.last_fix


def tracker_prior(job: Admitted) -> Prior | None:
    """The client's belief for this frame's tracker: the frame's own prior, else the session's prior
    until its tracker has first found itself (an open's prior says where the stream started)."""
    prior = job.frame.prior
    state = job.att.state
    if prior is None and state.prior is not None and (state.tracker is None or state.tracker.found_t is None):
        prior = state.prior
    return None if prior is None else Prior(*prior)


def add_latents(runtime: Runtime, frames: list[tuple[SessionState, float]],
                pixels: np.ndarray) -> list[Window | SlotWindow | STRMError]:
    """The encoder over the frames' pixels (N, 3, H, W), in one call, and each latent into its session's
    buffer (made for this model on its first frame there): per frame the window it ends, or why not (a
    latent that is not finite never enters a buffer: it would poison every later window; a frame
    out of time order). Frames of one session in time order: they enter its buffer in turn."""
    mus = runtime.encode(pixels)  # (N, latent_dim)
    finite = finite_rows(mus)
    out: list[Window | SlotWindow | STRMError] = []
    for (state, t), mu, ok in zip(frames, mus, finite):
        if not ok:
            out.append(ModelOutputNotFinite(runtime.ref, "encoder"))
            continue
        # One seed for every stream: the same frames get the same fixes here and in `strm evaluate`.
        state.start_history(lambda: new_buffer(runtime),
                            (lambda: runtime.tracker.new_state(seed=0)) if runtime.tracker is not None else None)
        try:
            out.append(state.add_latent(t, mu))
        except InvalidFrame as exc:
            out.append(exc)
    return out


class FramePipeline:
    """Runs batches of admitted frames (the Batcher's `handle`)."""

    def __init__(self, registry: RegistryPort, router: Router, store: SessionStore, metrics: Metrics,
                 tracks: TrackLog, *, handoff_frame_px: int, replay_answers: int, limits: images.Limits | None = None,
                 after_batch: Callable[[list[Admitted]], None] | None = None):
        self.registry = registry
        self.limits = limits or images.Limits()  # of the frames a handoff decodes again (its own JPEGs)
        # Called with each batch once it is answered, on the worker's thread (service.ahead.AheadBuilder.touched).
        self.after_batch = after_batch
        self.router = router
        self.store = store
        self.metrics = metrics
        self.tracks = tracks
        self.handoff_frame_px = handoff_frame_px
        self.replay_answers = replay_answers
        self._worker = threading.local()
        self._costs = FrameCosts()

    def frame_cost(self, ref: str | None) -> float:
        """What the fair queue charges for one frame of model `ref` (1: the cheapest model's frame)."""
        return self._costs.of(ref)

    def step_caches(self, runtime: Runtime) -> StepCaches | None:
        """This worker thread's stacked step caches for a slots-mode model (None for others): a worker
        mostly serves the same sessions batch after batch (Attachment.worker; a stream that moved is
        restacked), so the stack is kept. Held for the models loaded (weakly) and the last few of them,
        so memory stays bounded."""
        if not runtime.slots:
            return None
        kept = getattr(self._worker, "step_caches", None)
        if kept is None:
            kept = self._worker.step_caches = weakref.WeakKeyDictionary()
        caches = kept.get(runtime)
        if caches is None:
            if len(kept) >= STEP_CACHE_MODELS:
                kept.clear()
            caches = kept[runtime] = StepCaches(runtime.cache_batch_axis)
        return caches

    def __call__(self, batch: list[Admitted]) -> None:
        try:
            answers = self.run(batch)
        except Exception as exc:  # never let a worker die: the batch's frames are answered with the error
            log.exception("inference batch failed")
            answers = {job: self.failed(job, STRMError(f"internal error: {exc}"))
                       for job in batch if not job.future.cancelled()}
        # One wake-up per event loop for the whole batch, not one per frame.
        by_loop: dict[asyncio.AbstractEventLoop, list[tuple[asyncio.Future, FrameOut]]] = {}
        for job, out in answers.items():
            by_loop.setdefault(job.loop, []).append((job.future, out))
        for loop, answered in by_loop.items():
            loop.call_soon_threadsafe(_resolve, answered)
        if self.after_batch is not None:
            try:
                self.after_batch(batch)
            except Exception:  # work for later batches: never a reason to fail this one
                log.exception("after-batch work failed")

    def failed(self, job: Admitted, exc: STRMError) -> FrameOut:
        out = job.error(exc)
        self.metrics.frames.labels(out.model or "-", type(exc).__name__).inc()
        return out

    def run(self, batch: list[Admitted]) -> Answers:
        """The batch through every stage; each frame's answer (none for a frame whose client has gone)."""
        live, answers = self.decode(batch)
        by_model: dict[str, list[Decoded]] = {}
        for d in live:  # every attached session is on a model (put_on)
            by_model.setdefault(d.admitted.att.state.model_ref or "", []).append(d)
        for ref, group in by_model.items():
            answers.update(self.localize_on(ref, group))
        answers = self.route(live, answers)
        answers = self.persist(batch, answers)
        for att in {id(job.att): job.att for job in batch}.values():
            att.publish()
        try:
            self.tracks.record([TrackedFix(answers[d.admitted], d.admitted.att.state.principal,
                                           d.admitted.att.state.handoffs, d.view)
                                for d in live if not d.admitted.att.state.ephemeral and d.admitted in answers])
        except Exception:  # a view for people: never fails a batch
            log.exception("recording tracks failed")
        return answers

    # -- the stages

    def decode(self, batch: list[Admitted]) -> tuple[list[Decoded], Answers]:
        """Frames whose client is still waiting, decoded; the others' answers (deadline, bad image); the
        cancelled ones dropped."""
        now = time.monotonic()
        live, refused = [], {}
        for job in batch:
            if job.future.cancelled():
                continue
            try:
                if now > job.deadline:
                    raise FrameDeadlineExceeded(
                        f"frame {job.frame.sequence} waited {time.perf_counter() - job.received:.3f} s, past its deadline")
                if job.rgb is not None and job.view is not None:
                    live.append(Decoded(job, job.rgb, job.view))
                else:
                    rgb = images.decode(job.frame.data, job.header)
                    live.append(Decoded(job, rgb, images.shrink(rgb, VIEW_PX)))
            except STRMError as exc:
                refused[job] = self.failed(job, exc)
        return live, refused

    def localize_on(self, ref: str, frames: list[Decoded]) -> Answers:
        """`localize` on the model `ref`, which the frames' sessions are on; every frame answered with the
        error where the model cannot run."""
        try:
            with self.registry.acquire(ref) as runtime:
                started = time.perf_counter()
                answers = self.localize(runtime, frames)
                self._costs.observe(ref, (time.perf_counter() - started) / len(frames))
                return answers
        except STRMError as exc:
            if isinstance(exc, ModelNotFound):
                exc = ModelUnavailable(f"model {ref} is no longer in the registry: {exc}")
            return {d.admitted: self.failed(d.admitted, exc) for d in frames}

    def localize(self, runtime: Runtime, frames: list[Decoded]) -> Answers:
        """One model over its frames of the batch: encoder, window buffers, head, GMP decoder."""
        pixels = runtime.preprocess([d.rgb for d in frames])  # (N, 3, H, W) float32
        windowed, answers = self.encode(runtime, frames, pixels)
        if not windowed:
            return answers
        # A session's frames in one batch update its tracker in order, as a lone stream would.
        fixes = fixes_for_windows(runtime, [w.decoded.admitted.frame.t for w in windowed], [w.window for w in windowed],
                                  pixels=pixels[[w.row for w in windowed]],
                                  trackers=[w.decoded.admitted.att.state.tracker for w in windowed],
                                  buffers=[w.decoded.admitted.att.state.buffer for w in windowed],
                                  step_caches=self.step_caches(runtime),
                                  priors=[tracker_prior(w.decoded.admitted) for w in windowed],
                                  previous=[stream_track(w.decoded.admitted.att.state) for w in windowed])
        located: list[tuple[Admitted, Fix]] = []
        want: list[tuple[Admitted, Fix]] = []  # decided frame by frame: the policy counts the session's fixes so far
        for w, fix in zip(windowed, fixes):
            job = w.decoded.admitted
            if isinstance(fix, STRMError):  # a non-finite head, latent-map or tracker output: nothing is kept
                answers[job] = self.failed(job, fix)
                continue
            state = job.att.state
            state.record_fix(fix.t, fix.lat, fix.lon, fix.h_acc_m, job.frame.sequence,
                             followed_track(runtime, stream_track(state), fix))
            located.append((job, fix))
            if runtime.manifest.with_recon and wants_gmp(state, job.frame):
                want.append((job, fix))
        gmps = self.gmp(runtime, want) if want else {}
        now = time.perf_counter()
        latency = self.metrics.frame_latency.labels(runtime.ref)
        answered = 0
        for job, fix in located:
            gmp = gmps.get(job)
            if isinstance(gmp, STRMError):
                answers[job] = self.failed(job, gmp)
                continue
            answers[job] = out = FrameOut(job.att.session_id, job.frame.sequence, fix.t,
                                          capture_time=job.frame.capture_time, fix=fix, model=runtime.ref, fill=fix.fill,
                                          warming=fix.warming, warming_reason=fix.warming_reason,
                                          latency_s=now - job.received, gmp=gmp)
            latency.observe(out.latency_s)
            answered += 1
        if answered:
            self.metrics.frames.labels(runtime.ref, "OK").inc(answered)
        return answers

    def encode(self, runtime: Runtime, frames: list[Decoded], pixels) -> tuple[list[Windowed], Answers]:
        """The encoder over the frames, each latent into its session's buffer: the windows they end, and
        the answers of the frames refused (a non-finite latent, a frame out of time order)."""
        windows = add_latents(runtime, [(d.admitted.att.state, d.admitted.frame.t) for d in frames], pixels)
        windowed, refused = [], {}
        for row, (d, window) in enumerate(zip(frames, windows)):
            if isinstance(window, STRMError):
                refused[d.admitted] = self.failed(d.admitted, window)
            else:
                windowed.append(Windowed(d, window, row))
        return windowed, refused

    def hand_off(self, state: SessionState, target: ModelRecordLike, upto_t: float) -> tuple[str, str, int]:
        """Move the session to `target`, its recent frames (up to upto_t) encoded again by that model, so
        its window is full at once. Returns (from, to, frames re-encoded): FrameOut.handoff."""
        old = state.model_ref or ""
        frames = state.recent.until(upto_t)
        onto = self.router.assignment(target)
        state.hand_off_to(onto.model_ref, onto.recent.with_items(frames))
        with self.registry.acquire(target.ref) as runtime:
            rgbs = [images.decode(b, images.probe(b, images.JPEG, self.limits)) for _, b in frames]
            failed = [w for w in add_latents(runtime, [(state, t) for t, _ in frames], runtime.preprocess(rgbs))
                      if isinstance(w, STRMError)] if rgbs else []
        if failed:
            log.warning("session %s: %d of its recent frames did not encode on %s: %s", state.session_id, len(failed),
                        target.ref, failed[0])
        self.metrics.handoffs.labels(old or "-", target.ref).inc()
        log.info("session %s handed off %s -> %s (%d frames re-encoded)", state.session_id, old, target.ref, len(frames))
        return (old, target.ref, len(frames))

    def gmp(self, runtime: Runtime, located: list[tuple[Admitted, Fix]]) -> dict[Admitted, GmpOut | STRMError]:
        """The GMP of these frames, encoded in each session's format, in one decoder call; the error
        instead where a GMP is not finite."""
        g = runtime.manifest.gmp
        out: dict[Admitted, GmpOut | STRMError] = {}
        for (job, _), img in zip(located, checked_gmp_images(runtime, [fix for _, fix in located])):
            if isinstance(img, STRMError):
                out[job] = img
                continue
            fmt = job.att.state.gmp_format
            out[job] = GmpOut(images.encode(img, fmt), fmt, g.width, g.height, g.meters_per_pixel)
            self.metrics.gmp.labels(runtime.ref).inc()
        return out

    def route(self, live: list[Decoded], answers: Answers) -> Answers:
        """Per session, in frame order: keep the frame for a later handoff, then route on its fix.
        A handoff at frame k re-runs the session's later frames of this batch on the new model,
        so batching never changes the answers. Returns the answers, those changed by a handoff new."""
        answers = dict(answers)
        per_session: dict[int, list[Decoded]] = {}
        for d in live:
            per_session.setdefault(id(d.admitted.att), []).append(d)
        for frames in per_session.values():
            for k, d in enumerate(frames):
                out = answers.get(d.admitted)
                state = d.admitted.att.state
                if out is None or out.fix is None or out.model != state.model_ref:
                    continue
                if state.recent.capacity and self.router.keeps_frames(state, out.fix):
                    rgb, px = d.view, self.handoff_frame_px
                    state.keep_recent(d.admitted.frame.t,
                                      make=lambda: images.encode(images.shrink(rgb, px), images.JPEG, 90))
                elif state.recent.items:
                    state.drop_recent()
                try:
                    decision = self.router.observe(state, out.fix)
                    state.count_outside(decision.outside)
                    if decision.target is None:
                        continue
                    later = [e for e in frames[k + 1:] if answers.get(e.admitted) is not None
                             and answers[e.admitted].fix is not None]
                    answers[d.admitted] = replace(out, handoff=self.hand_off(state, decision.target,
                                                                             d.admitted.frame.t))
                    if later:
                        state.retract_fixes(len(later))
                        answers.update(self.localize_on(decision.target.ref, later))
                except STRMError as exc:
                    log.warning("handoff of session %s failed: %s", state.session_id, exc)
        return answers

    def persist(self, batch: list[Admitted], answers: Answers) -> Answers:
        """Store each session's state once, with the answers it produced. An answer goes out only once
        the state that produced it is stored: a frame whose state could not be written is answered with
        the reason (ABORTED / UNAVAILABLE) and is resent by the client after it resumes, so no fix is
        lost or counted twice. Returns the answers, those of frames not stored replaced by the reason."""
        sessions: dict[int, Attachment] = {}
        for job in batch:
            if job.att.state.ephemeral or job not in answers:
                continue
            sessions[id(job.att)] = job.att
            out = answers[job]
            if job.frame.replay_key is not None and out.fix is not None:
                job.att.state.remember(job.frame.replay_key, answer_of(out), self.replay_answers)
        answers = dict(answers)
        for att in sessions.values():
            exc = self.save(att)
            if exc is None:
                continue
            for job in batch:
                if job.att is att and job in answers:
                    answers[job] = self.failed(job, exc)
        return answers

    def save(self, att: Attachment) -> STRMError | None:
        """None once stored; else why not, and the attachment is lost from then on."""
        if att.lost:
            return att.lost_reason
        try:
            self.metrics.session_bytes.observe(self.store.save(att.state, att.owner))
            return None
        except (SessionBusy, SessionNotFound) as busy:  # another's lease now, or the session was ended
            exc: STRMError = busy
        except Exception as down:  # the store is down: the resume point is not written
            log.warning("saving session %s failed: %s", att.session_id, down)
            exc = StoreUnavailable(f"{down if isinstance(down, StoreUnavailable) else f'the session store failed: {down}'}"
                                   f" (frame not processed; resume with session_id={att.session_id})")
        return att.lose(exc)
