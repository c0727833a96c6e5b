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
from collections import OrderedDict
from dataclasses import dataclass, field

from strm_client._protos import localizer_pb2 as lpb
from strm_client.frames import JPEG, PNG, RAW_RGB, Frame
from strm_client.types import ABORTED, NOT_FOUND, RESOURCE_EXHAUSTED, UNAVAILABLE, FrameResult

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
        if result.ok:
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

    def plan_reconnect(self, code: str, details: str, got_answers: bool, backoff: "Backoff", targets,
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


__all__ = ["Backoff", "RESOURCE_EXHAUSTED", "NOT_FOUND", "ResumeState", "StreamError", "StreamOptions",
           "frame_pb", "policy_pb", "prior_pb"]
