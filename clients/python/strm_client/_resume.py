"""Reconnect-and-resume bookkeeping for one stream, shared by the sync and asyncio clients (no I/O here).

The client numbers its frames 1, 2, 3, ... and keeps every frame it has sent but not yet had an
answer for (at most `max_inflight`). The server writes a session's state (its window buffer and
its last answers by sequence number) after every processed batch and before the answers go out.
So after a lost connection the client reopens the stream with the same `session_id` (on the same
or another replica) and resends exactly its unanswered frames, oldest first: a frame the dead
server had processed but not answered gets its stored answer back, a frame it never saw is
processed for the first time, exactly as in an uninterrupted stream.
Every frame gets exactly one answer: answers for sequence numbers already answered (there are
none by construction, but a proxy could replay) are dropped, and a per-frame UNAVAILABLE or
ABORTED (the server was draining or lost the session's lease) keeps the frame for the resend.
"""

from __future__ import annotations

import random
import time
from collections import OrderedDict
from dataclasses import dataclass, field

from strm_client.frames import JPEG, PNG, RAW_RGB, Frame
from strm_client.types import ABORTED, NOT_FOUND, RESOURCE_EXHAUSTED, UNAVAILABLE, FrameResult
from strm_protos import localizer_pb2 as lpb

# Stream-level gRPC status codes after which the client reconnects and resumes.
RETRYABLE = frozenset({"UNAVAILABLE", "ABORTED", "RESOURCE_EXHAUSTED"})
# Per-frame codes meaning "not processed here; resend after reconnecting".
_RESEND_CODES = frozenset({UNAVAILABLE, ABORTED})
_ENCODING_PB = {JPEG: lpb.IMAGE_ENCODING_JPEG, PNG: lpb.IMAGE_ENCODING_PNG, RAW_RGB: lpb.IMAGE_ENCODING_RAW_RGB}
_GMP_MODE_PB = {"never": lpb.GMP_MODE_NEVER, "every_n": lpb.GMP_MODE_EVERY_N, "on_request": lpb.GMP_MODE_ON_REQUEST}


def stream_status(code: str, details: str, debug: str = "") -> tuple[str, str]:
    """The status a failed stream attempt ended with, as (code name, details).

    grpc.aio reports a request write that loses the race with the server's trailers as
    INTERNAL "Internal error from Core" (debug string: a failed SendMessageOperation batch),
    overwriting the status the server sent (grpc/grpc#36066). The server has ended the stream
    then, so it is treated as a dropped stream: the resume resends what is unanswered, and a
    server that really refuses says so again on the next attempt."""
    if code == "INTERNAL" and "SendMessageOperation" in debug:
        return "UNAVAILABLE", "the server ended the stream while a frame was being written"
    return code, details


class StreamError(RuntimeError):
    """A stream that cannot go on: a non-retryable status, or reconnecting ran out of time."""

    def __init__(self, message: str, code: str | None = None, session_id: str | None = None):
        super().__init__(message)
        self.code = code
        self.session_id = session_id


@dataclass
class StreamOptions:
    prior: tuple[float, float] | tuple[float, float, float] | None = None
    model: str | None = None
    session_id: str | None = None  # resume an existing session
    gmp: str = "never"  # "never" | "every_n" | "on_request"
    gmp_every_n: int = 1
    gmp_format: str = "png"
    max_inflight: int = 8
    reconnect_timeout_s: float = 60.0  # give up after this long without a single answer
    backoff_initial_s: float = 0.05
    backoff_max_s: float = 2.0


def prior_pb(prior) -> lpb.Prior | None:
    if prior is None:
        return None
    lat, lon, *rest = prior
    return lpb.Prior(lat=float(lat), lon=float(lon), accuracy_m=float(rest[0]) if rest else 0.0)


def policy_pb(mode: str, every_n: int, fmt: str) -> lpb.GmpPolicy:
    return lpb.GmpPolicy(mode=_GMP_MODE_PB[mode], every_n=max(1, every_n),
                         format=lpb.GMP_FORMAT_JPEG if fmt == "jpeg" else lpb.GMP_FORMAT_PNG)


def frame_pb(frame: Frame, sequence: int) -> lpb.Frame:
    msg = lpb.Frame(data=frame.data, sequence=sequence, encoding=_ENCODING_PB[frame.encoding],
                    width=frame.width, height=frame.height, want_gmp=frame.want_gmp)
    sec = int(frame.t // 1)
    msg.capture_time.seconds = sec
    msg.capture_time.nanos = min(999_999_999, int(round((frame.t - sec) * 1e9)))
    return msg


@dataclass
class ResumeState:
    opts: StreamOptions
    session_id: str | None = None
    next_sequence: int = 1
    unacked: OrderedDict = field(default_factory=OrderedDict)  # sequence -> lpb.Frame
    exhausted: bool = False  # the source has no more frames
    reconnects: int = 0
    restarted_sessions: int = 0  # the server had forgotten the session: a new one was opened
    last_fix: tuple[float, float] | None = None
    answered: int = 0
    dropped_duplicates: int = 0

    def __post_init__(self):
        self.session_id = self.opts.session_id or None

    @property
    def done(self) -> bool:
        return self.exhausted and not self.unacked

    @property
    def window_full(self) -> bool:
        return len(self.unacked) >= self.opts.max_inflight

    def open_request(self) -> lpb.StreamLocalizeRequest:
        o = self.opts
        prior = o.prior
        if self.session_id is None and self.last_fix is not None:
            prior = self.last_fix  # a restarted session starts where the old one was
        msg = lpb.SessionOpen(session_id=self.session_id or "", model=o.model or "",
                              gmp_policy=policy_pb(o.gmp, o.gmp_every_n, o.gmp_format))
        p = prior_pb(prior)
        if p is not None:
            msg.prior.CopyFrom(p)
        return lpb.StreamLocalizeRequest(open=msg)

    def resend_requests(self) -> list[lpb.StreamLocalizeRequest]:
        return [lpb.StreamLocalizeRequest(frame=f) for f in self.unacked.values()]

    def add(self, frame: Frame) -> lpb.StreamLocalizeRequest:
        seq = self.next_sequence
        self.next_sequence += 1
        msg = frame_pb(frame, seq)
        self.unacked[seq] = msg
        return lpb.StreamLocalizeRequest(frame=msg)

    def accept(self, result_pb) -> FrameResult | None:
        """One answer from the server -> the FrameResult to deliver, or None (duplicate / resend)."""
        if result_pb.session_id and self.session_id is None:
            self.session_id = result_pb.session_id
        seq = result_pb.sequence
        if seq not in self.unacked:
            self.dropped_duplicates += 1
            return None
        if result_pb.status.code in _RESEND_CODES:
            return None
        del self.unacked[seq]
        result = FrameResult.from_pb(result_pb)
        self.answered += 1
        if result.ok and result.fix is not None:
            self.last_fix = (result.fix.lat, result.fix.lon)
        return result

    def on_failure(self, code: str, got_answers: bool) -> None:
        """The stream failed with a status the caller decided to retry."""
        self.reconnects += 1
        if code == "NOT_FOUND" and self.session_id is not None and not got_answers:
            # The session expired (idle TTL) or its store was lost: start a new one from the last fix.
            self.session_id = None
            self.restarted_sessions += 1

    def retryable(self, code: str, got_answers: bool) -> bool:
        if code in RETRYABLE:
            return True
        return code == "NOT_FOUND" and self.session_id is not None and not got_answers and self.restarted_sessions < 3

    def plan_reconnect(self, code: str, details: str, got_answers: bool, backoff: Backoff, targets,
                       target: str) -> tuple[float, dict]:
        """After a failed attempt: raise StreamError, or move to the next replica and return the
        delay before reconnecting plus the 'reconnect' event. Shared by the sync and asyncio clients."""
        if not self.retryable(code, got_answers):
            raise StreamError(f"stream failed with {code}: {details}", code, self.session_id)
        delay = backoff.next_delay()
        if delay is None:
            raise StreamError(f"no answer for {self.opts.reconnect_timeout_s:.0f} s while reconnecting "
                              f"(last: {code}: {details})", code, self.session_id)
        self.on_failure(code, got_answers)
        targets.rotate()
        return delay, {"code": code, "details": details, "from": target, "to": targets.current,
                       "session_id": self.session_id, "unanswered": len(self.unacked), "delay_s": delay}


class Backoff:
    """Exponential backoff with jitter; a deadline that restarts whenever an answer arrives."""

    def __init__(self, opts: StreamOptions, clock):
        self.opts, self.clock = opts, clock
        self.reset()

    def reset(self) -> None:
        self.delay = self.opts.backoff_initial_s
        self.since: float | None = None

    def next_delay(self) -> float | None:
        """Seconds to wait before the next try, or None when the reconnect budget is spent."""
        now = self.clock()
        if self.since is None:
            self.since = now
        if now - self.since > self.opts.reconnect_timeout_s:
            return None
        d = self.delay * (0.5 + random.random())
        self.delay = min(self.delay * 2.0, self.opts.backoff_max_s)
        return d


def code_name(exc: BaseException) -> str:
    """A grpc.RpcError's status code name (UNKNOWN for an error without one)."""
    try:
        return exc.code().name  # type: ignore[attr-defined]  # an RpcError is also a grpc.Call
    except Exception:  # pragma: no cover - odd errors without a code
        return "UNKNOWN"


def details_of(exc: BaseException) -> str:
    try:
        return exc.details() or ""  # type: ignore[attr-defined]  # likewise
    except Exception:  # pragma: no cover
        return str(exc)


def debug_of(exc: BaseException) -> str:
    try:
        return exc.debug_error_string() or ""  # type: ignore[attr-defined]  # likewise
    except Exception:  # pragma: no cover - not every RpcError has one
        return ""


@dataclass
class Attempt:
    """One StreamLocalize call of a stream, from its open to its end."""

    target: str
    dead: bool = False  # the call has ended: its request side stops
    got_answers: bool = False
    source_error: BaseException | None = None  # the frame source raised: the stream ends with it
    code: str | None = None  # how the call ended (None: with every frame answered)
    details: str = ""


class StreamLoop:
    """The whole logic of one resumable stream, written once for both clients (no I/O, no locking).

    A driver runs attempts until `done`, each one StreamLocalize call on the current target:

        att = loop.attempt()
        call = StreamLocalize(requests(att))    # the request side, on its own thread or task:
            yield from loop.first_requests(att)   #   open + the unanswered frames, oldest first
            loop: wait (under the driver's lock) until loop.may_read(att)   # backpressure
                  if loop.should_stop(att): return
                  frame = next(source)  -> loop.source_ended() / loop.source_failed(att, exc) and return
                  req = loop.add(att, frame) (under the lock); None -> return; yield req
        for resp in call:                       # the answer side
            result = loop.answer(att, resp)       # under the lock, then wake the request side
            if result is not None: deliver it
        loop.ended(att)  or, on an RpcError, loop.failed(att, exc)
        finally: att.dead = True (under the lock, wake the request side); cancel the call
        delay = loop.after(att)                 # None: done; raises StreamError or the source's error
        sleep(delay)

    The driver supplies only its lock/condition, its sleep and its way of reading the source."""

    def __init__(self, opts: StreamOptions, targets, on_event=None, clock=None):
        self.state = ResumeState(opts)
        self.targets = targets
        self.backoff = Backoff(opts, clock or time.monotonic)
        self._on_event = on_event or (lambda kind, info: None)

    @property
    def done(self) -> bool:
        return self.state.done

    def attempt(self) -> Attempt:
        return Attempt(self.targets.current)

    # -- the request side

    def first_requests(self, att: Attempt) -> list[lpb.StreamLocalizeRequest]:
        """What a call sends first: the open (resuming the session, if it has one), then every unanswered frame."""
        return [self.state.open_request(), *self.state.resend_requests()]

    def may_read(self, att: Attempt) -> bool:
        """Whether the request side may go on (the condition it waits for): a free slot in the window, or the call's end."""
        return att.dead or not self.state.window_full

    def should_stop(self, att: Attempt) -> bool:
        return att.dead or self.state.exhausted

    def source_ended(self) -> None:
        self.state.exhausted = True

    def source_failed(self, att: Attempt, exc: BaseException) -> None:
        att.source_error = exc

    def add(self, att: Attempt, frame: Frame) -> lpb.StreamLocalizeRequest | None:
        """Number the frame and keep it as unanswered (a later attempt resends it if need be); the
        request to send, or None when the call has ended meanwhile."""
        req = self.state.add(frame)
        return None if att.dead else req

    # -- the answer side

    def answer(self, att: Attempt, resp: lpb.StreamLocalizeResponse) -> FrameResult | None:
        att.got_answers = True
        self.backoff.reset()
        return self.state.accept(resp.result)

    def ended(self, att: Attempt) -> None:
        """The server closed the call with OK."""
        if not self.state.done:
            att.code, att.details = "UNAVAILABLE", "the server ended the stream early"

    def failed(self, att: Attempt, exc: BaseException) -> None:
        """The call ended with an RpcError."""
        att.code, att.details = stream_status(code_name(exc), details_of(exc), debug_of(exc))

    def after(self, att: Attempt) -> float | None:
        """After a call: None when every frame is answered, else the seconds to wait before the
        next attempt (on the next target, the 'reconnect' event told). Raises the source's error,
        or StreamError when the status is not retryable or the reconnect budget is spent."""
        if att.source_error is not None:
            raise att.source_error
        if self.state.done:
            return None
        delay, event = self.state.plan_reconnect(att.code or "UNAVAILABLE", att.details, att.got_answers,
                                                 self.backoff, self.targets, att.target)
        self._on_event("reconnect", event)
        return delay


__all__ = ["Attempt", "Backoff", "RESOURCE_EXHAUSTED", "NOT_FOUND", "ResumeState", "StreamError", "StreamLoop",
           "StreamOptions", "code_name", "details_of", "frame_pb", "policy_pb", "prior_pb", "stream_status"]
