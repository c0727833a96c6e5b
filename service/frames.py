"""The values of the frame path: what opens a session, a frame coming in, a frame going out, and
the stages a frame passes through in the worker (Admitted -> Decoded -> Windowed -> FrameOut).

Every stage value is frozen: a stage returns a new value instead of filling in the last one, so
what a frame holds at each step is in its type. The one mutable value is the `Attachment`, a
stream's (or one REST call's) lease on its session, shared by every frame it sends: its session
state is its worker's, and the event loop reads the snapshot the worker publishes (`view`).
"""

from __future__ import annotations

import asyncio
import math
import threading
import time
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from model_registry.errors import ValidationFailed
from service import images
from service.sessions import GmpMode, SessionState, SessionView
from strm.bundle.errors import STRMError
from strm.runtime.buffer import Window
from strm.runtime.slots import SlotWindow
from strm.runtime.stream import Fix


@dataclass(frozen=True)
class SessionSpec:
    """What opens a session (a stream's first message, POST /v1/sessions, a unary Localize)."""

    prior: tuple[float, float, float] | None = None  # lat, lon, accuracy_m
    model: str | None = None  # pin: name, name@version or name@alias
    gmp_mode: GmpMode = GmpMode.NEVER
    gmp_every_n: int = 1
    gmp_format: str = images.PNG
    image_encoding: str | None = None


def check_spec(spec: SessionSpec) -> None:
    """A prior must be finite and on the globe (NaN passes every `<` test, so it is named here)."""
    reasons = prior_problems(spec.prior)
    if reasons:
        raise ValidationFailed(reasons, subject="request")


def prior_problems(prior: tuple[float, float, float] | None, what: str = "prior") -> list[str]:
    """What is wrong with a (lat, lon, accuracy_m) prior, if anything."""
    if prior is None:
        return []
    lat, lon, acc = prior
    reasons = []
    if not (math.isfinite(lat) and -90 <= lat <= 90):
        reasons.append(f"{what}.lat: {lat!r} is not a finite latitude in [-90, 90]")
    if not (math.isfinite(lon) and -180 <= lon <= 180):
        reasons.append(f"{what}.lon: {lon!r} is not a finite longitude in [-180, 180]")
    if not (math.isfinite(acc) and acc >= 0):
        reasons.append(f"{what}.accuracy_m: {acc!r} is not a finite number of metres >= 0")
    return reasons


@dataclass(frozen=True)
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
    # Where the client believes it was (lat, lon, accuracy_m), for the tracker; checked at admission.
    prior: tuple[float, float, float] | None = None


@dataclass(frozen=True)
class GmpOut:
    data: bytes
    format: str
    width: int
    height: int
    meters_per_pixel: float


@dataclass(frozen=True)
class FrameOut:
    session_id: str
    sequence: int
    t: float
    error: STRMError | None = None
    fix: Fix | None = None
    model: str = ""
    fill: int = 0
    warming: bool = True
    warming_reason: str = ""  # Fix.warming_reason
    latency_s: float = 0.0
    gmp: GmpOut | None = None
    handoff: tuple[str, str, int] | None = None  # from, to, re-encoded frames
    capture_time: tuple[int, int] | None = None  # FrameIn.capture_time, echoed


@dataclass(eq=False)
class Attachment:
    """A stream (or one REST call) holding a session's ownership lease.

    `state` is its worker's: only the worker that serves the session (`worker`, which the event loop
    may change while none of its frames is in flight) changes it, through
    SessionState's methods. The event loop reads `view`, the snapshot the worker publishes after each
    stored batch. Losing the lease is the one thing both sides report: `lose` keeps the first reason."""

    state: SessionState
    owner: str
    worker: int
    principal: str = ""  # the API key name the frames are counted against (in-flight quota)
    resumed: bool = False
    stream: bool = False  # a StreamLocalize stream, not one REST call
    pending: set = field(default_factory=set)
    in_flight: set = field(default_factory=set)  # the replay keys of its frames now in the pipeline
    view: SessionView = field(init=False)
    _lost: STRMError | None = field(default=None, init=False, repr=False)
    _lock: threading.Lock = field(default_factory=threading.Lock, init=False, repr=False)

    def __post_init__(self) -> None:
        self.view = self.state.snapshot()

    def publish(self) -> None:
        """The worker's state as it is now (stored), for the event loop."""
        self.view = self.state.snapshot()

    def lose(self, reason: STRMError) -> STRMError:
        """The lease is lost (another stream holds it, the session was ended, the store failed): no more
        frames are stored. Returns the reason that counts, the first one given."""
        with self._lock:
            if self._lost is None:
                self._lost = reason
            return self._lost

    @property
    def lost(self) -> bool:
        return self._lost is not None

    @property
    def lost_reason(self) -> STRMError | None:
        return self._lost

    @property
    def session_id(self) -> str:
        return self.view.session_id


def error_out(att: Attachment, frame: FrameIn, exc: STRMError, received: float) -> FrameOut:
    """The answer to a frame that failed (at admission or at any stage of the pipeline)."""
    return FrameOut(att.session_id, frame.sequence, frame.t, capture_time=frame.capture_time, error=exc,
                    model=att.view.model_ref or "", latency_s=time.perf_counter() - received)


# ----------------------------------------------------------------------------- the worker's stages


@dataclass(frozen=True, eq=False)  # eq=False: hashed by identity, a key of the batch's answers
class Admitted:
    """A frame that passed admission (header probed, quota taken) and waits in a worker's queue."""

    att: Attachment
    frame: FrameIn
    header: images.FrameHeader
    received: float  # perf_counter
    deadline: float  # monotonic
    loop: asyncio.AbstractEventLoop
    future: asyncio.Future
    # Decoded before it reached the queue (service.decoding): at its model's input size, and a small view
    # of it for the operator page and handoffs, so the batch holds no full-size frame.
    rgb: np.ndarray | None = None
    view: np.ndarray | None = None
    cost: float = 1.0  # what the fair queue charges its principal for it (service.batcher.FairQueue)

    def with_rgb(self, rgb: np.ndarray, view: np.ndarray) -> Admitted:
        return replace(self, rgb=rgb, view=view)

    def error(self, exc: STRMError) -> FrameOut:
        """This frame's answer when it fails at any stage."""
        return error_out(self.att, self.frame, exc, self.received)


@dataclass(frozen=True, eq=False)
class Decoded:
    admitted: Admitted
    rgb: np.ndarray  # (H, W, 3) uint8, at the model's input size when the decode stage knew it
    view: np.ndarray  # (h, w, 3) uint8, the longer side at most VIEW_PX: for the operator page and handoffs


VIEW_PX = 192  # the longer side of Decoded.view (the operator page's thumbnails are this size)


@dataclass(frozen=True, eq=False)
class Windowed:
    decoded: Decoded
    window: Window | SlotWindow  # a copy of the session's buffer at this frame: later frames of the batch do not change it
    row: int  # the frame's row in its model call's pixel batch


def wants_gmp(state: SessionState, frame: FrameIn) -> bool:
    """The session's GMP policy for a frame that has just produced its fix (state.frames counts it)."""
    if state.gmp_mode == GmpMode.EVERY_N:
        return (state.frames - 1) % state.gmp_every_n == 0
    if state.gmp_mode == GmpMode.ON_REQUEST:
        return frame.want_gmp
    return False


# ----------------------------------------------------------------------------- stored answers (exactly once)


def answer_of(out: FrameOut) -> dict:
    """What a replayed answer needs, JSON-able (it is stored with the session state): the fix as the Fix
    type has it, less its latent (no GMP: a replayed answer carries the fix, and the client asks for
    the GMP again if it needs it), its model and handoff. Built from Fix's own fields, so a field added
    there is stored and replayed with no change here; each transport then serialises the FrameOut it
    gives back as it does every other (grpc_api.result_pb, rest.encode.result_json)."""
    assert out.fix is not None, "only an answer with a fix is stored"
    fix = {name: _plain(value) for name, value in out.fix._asdict().items() if name != "latent"}
    return {"fix": fix, "model": out.model, "handoff": list(out.handoff) if out.handoff else None}


def _plain(value):
    """numpy scalars and tuples as JSON has them."""
    if isinstance(value, (tuple, list, np.ndarray)):
        return [_plain(v) for v in value]
    return value.item() if isinstance(value, np.generic) else value


# How answers stored before the fix was kept by its own field names (STRMSS3 sessions of earlier releases)
# name them: read, never written.
_EARLIER_FIX_KEYS = {"t": "t", "lat": "lat", "lon": "lon", "h": "h_acc_m", "norm": "norm", "warming": "warming",
                     "fill": "fill", "head": "head", "untracked": "untracked", "heading": "heading_deg",
                     "warming_reason": "warming_reason"}


def replayed_out(session_id: str, frame: FrameIn, a: dict, received: float) -> FrameOut:
    """The stored answer `a` (answer_of) to a frame sent again."""
    stored = a["fix"] if "fix" in a else {new: a[old] for old, new in _EARLIER_FIX_KEYS.items() if old in a}
    fields: dict[str, Any] = {name: tuple(v) if isinstance(v, list) else v for name, v in stored.items()
                              if name in Fix._fields}
    fix = Fix(**fields, latent=np.zeros(0, np.float32))
    return FrameOut(session_id, frame.sequence, fix.t, capture_time=frame.capture_time, fix=fix, model=a["model"],
                    fill=fix.fill, warming=fix.warming, warming_reason=fix.warming_reason,
                    handoff=tuple(a["handoff"]) if a.get("handoff") else None, latency_s=time.perf_counter() - received)
