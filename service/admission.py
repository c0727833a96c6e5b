"""Admission, on the event loop, before a frame reaches a worker: the per-request limits, the
capture-time check, and each API key's quota of frames in flight (max_inflight_per_principal).

Nothing here decodes an image: the limits are checked on the headers (service.images.probe).
"""

from __future__ import annotations

import asyncio
import heapq
import math
import time
from collections.abc import Callable

from model_registry.errors import ValidationFailed
from service import images
from service.errors import QuotaExceeded, RequestTooLarge
from service.frames import FrameIn, prior_problems
from service.metrics import Metrics
from strm.bundle.errors import InvalidFrame

T_MAX_ABS = 62_135_596_800.0  # seconds from 1970 to year 1: any capture time must be nearer than that


MAX_SEQUENCE = (1 << 63) - 1  # a client's frame number: a signed 64-bit integer on every transport


def check_capture_time(frame: FrameIn) -> None:
    """The frame's number, capture time (and its prior, when it has one) are usable, else InvalidFrame."""
    if not 0 <= frame.sequence <= MAX_SEQUENCE:
        raise InvalidFrame(f"frame sequence {frame.sequence} is not a number in [1, {MAX_SEQUENCE}] (a uint64 "
                           "sent as -1 arrives as 2^64 - 1)")
    if frame.capture_time is not None and not 0 <= frame.capture_time[1] < 1_000_000_000:
        raise InvalidFrame(f"frame {frame.sequence}: capture_time.nanos {frame.capture_time[1]} is not in "
                           "[0, 999999999] (a Timestamp's nanos are a fraction of its seconds)")
    problems = prior_problems(frame.prior, f"frame {frame.sequence}: prior")
    if problems:
        raise InvalidFrame("; ".join(problems))
    if not math.isfinite(frame.t):
        raise InvalidFrame(f"frame {frame.sequence}: its timestamp (capture time) {frame.t!r} is not a finite "
                           "number of seconds")
    if abs(frame.t) > T_MAX_ABS:
        raise InvalidFrame(f"frame {frame.sequence}: its timestamp (capture time) {frame.t!r} s is not a usable "
                           "time (more than 1969 years from 1970)")


def check_request(frames: list[FrameIn], encoding: str | None, limits: images.Limits, max_frames: int,
                  max_pixels: int) -> None:
    """The per-request limits: the frame count, and the decoded-pixel budget summed from the frames'
    headers (a frame whose header is bad is left out here and refused on its own at admission)."""
    if len(frames) > max_frames:
        raise ValidationFailed([f"{len(frames)} frames; at most {max_frames} per request"], subject="request")
    total = 0
    for f in frames:
        try:
            header = images.probe(f.data, f.encoding or encoding, limits, f.width, f.height)
        except InvalidFrame:
            continue
        total += header.width * header.height
    if total > max_pixels:
        raise RequestTooLarge(f"the request's {len(frames)} frames hold {total} pixels; one request may hold "
                              f"{max_pixels} (max_request_pixels): send fewer or smaller frames")


class InflightQuota:
    """Frames admitted and not yet answered, per principal. Used on the event loop only: no lock.

    A stream waits for a slot (`slot`) while its key holds `limit` frames, or `shared_limit` while
    other keys stream too (`keys_streaming`): every frame crosses the one event loop several times,
    which serves its ready work in order, so another key's frame queues behind about as many of a
    flooding key's steps as that key has frames in flight. A small share (a frame per worker but one)
    keeps that queue short and a worker free for the others' frames (LocalizationCore._rehome sends
    them there), for a lower throughput of the flooding key while others stream.

    While another key streams that is not backlogged itself, a backlogged key (one whose stream waited
    for a slot) is also paced to `shared_duty`: a slot its frame leaves rests for the frame's time in
    flight x (1 / duty - 1) before it takes the next. A frame's time in flight is what it cost (its decoding, its batch, its rounds
    through the event loop and gRPC), so a key with costly frames rests longer. Fair queueing decides
    whose frame goes next, but a batch, once started, is not preempted, and the event loop, gRPC's
    threads and the decoding pool are shared: a flood that keeps every core busy delays the others'
    frames at each of those steps. Pacing leaves the cores that headroom."""

    def __init__(self, limit: int, retry_after_s: float, metrics: Metrics, shared_limit: int | None = None,
                 keys_streaming: Callable[[], int] | None = None, shared_duty: float = 1.0,
                 clock: Callable[[], float] = time.monotonic):
        if not 0.0 < shared_duty <= 1.0:
            raise ValueError(f"shared_duty {shared_duty!r} is not in (0, 1]")
        self.limit, self.retry_after_s, self.metrics = limit, retry_after_s, metrics
        self.shared_limit = min(limit, shared_limit) if shared_limit else limit
        self.keys_streaming = keys_streaming
        self.rest_per_busy = 1.0 / shared_duty - 1.0
        self.clock = clock
        self._held: dict[str, int] = {}
        self._resting: dict[str, list[float]] = {}  # per backlogged principal, a heap of when its resting slots open
        self._freed: dict[str, asyncio.Event] = {}  # set when a principal's count goes down

    def sharing(self) -> bool:
        return self.keys_streaming is not None and self.keys_streaming() > 1

    def stream_limit(self) -> int:
        """What a stream's key may hold in flight now."""
        return self.shared_limit if self.sharing() else self.limit

    def check(self, principal: str, n: int) -> None:
        held = self._held.get(principal, 0)
        if held + n > self.limit:
            self.metrics.refused_frames.labels("principal_quota").inc(n)
            raise QuotaExceeded(f"the API key {principal!r} has {held} frames in flight; {n} more would pass its quota of "
                             f"{self.limit} (max_inflight_per_principal)", self.retry_after_s)

    def take(self, principal: str, n: int) -> None:
        self.check(principal, n)
        self._held[principal] = self._held.get(principal, 0) + n

    def give(self, principal: str, n: int, busy_s: float = 0.0) -> None:
        """`n` frames answered, each in flight `busy_s` seconds (FrameOut.latency_s): what each of a backlogged
        key's `n` slots rests for."""
        now = self.clock()
        left = self._held.get(principal, 0) - n
        if left > 0:
            self._held[principal] = left
        else:
            self._held.pop(principal, None)
        freed = self._freed.pop(principal, None)
        if freed is not None:  # a stream of this key waits for a slot: it is backlogged
            if busy_s > 0 and self.rest_per_busy > 0 and self._a_light_key_streams(principal, now):
                rest = busy_s * self.rest_per_busy
                resting = self._resting.setdefault(principal, [])
                for _ in range(n):
                    heapq.heappush(resting, now + rest)
                self.metrics.paced_seconds.inc(n * rest)
            freed.set()

    def _a_light_key_streams(self, principal: str, now: float) -> bool:
        """Whether another key streams without waiting for slots: the one pacing leaves room for. When every
        key that streams is backlogged, resting would only leave the workers idle."""
        for other in [p for p, opens in self._resting.items() if max(opens) <= now]:
            del self._resting[other]
        backlogged = {principal, *self._freed, *self._resting}
        return self.keys_streaming is not None and self.keys_streaming() > len(backlogged)

    def rest_left(self, principal: str) -> tuple[int, float]:
        """How many of `principal`'s slots rest now, and the seconds until the first of them opens."""
        resting = self._resting.get(principal)
        now = self.clock()
        while resting and resting[0] <= now:
            heapq.heappop(resting)
        if not resting:
            self._resting.pop(principal, None)
            return 0, 0.0
        return len(resting), resting[0] - now

    async def slot(self, principal: str) -> None:
        """Wait until `principal` may put one more frame in flight: a stream is slowed to its key's quota
        (backpressure, like stream_max_inflight) instead of having frames refused, and paced while
        a light key streams."""
        while True:
            limit, held = self.stream_limit(), self._held.get(principal, 0)
            if held >= limit:
                await self._freed.setdefault(principal, asyncio.Event()).wait()
                continue
            resting, opens_in = self.rest_left(principal)
            if resting and held + resting >= limit and self.sharing():
                await asyncio.sleep(opens_in)
                continue
            return
