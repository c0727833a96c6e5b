"""Recent fixes of this replica's sessions, for the operator page (`GET /v1/tracks`).

A bounded, in-memory observer of the frame pipeline: after each batch the pipeline hands it the
fixes of stored sessions (`TrackedFix`), and it keeps, per recently active stored session (ephemeral unary calls are skipped), the
last `max_points` fixes, a small copy of the latest frame (at most one per `thumb_every_s`,
JPEG-encoded only when the page asks for it: most are never looked at) and
the latest `strm.runtime` Fix, whose latent lets the page ask for the GMP reconstruction on
demand. Only `max_sessions` sessions are kept (least recently active dropped). It is per
replica by design: it is a view for people, not state; sessions themselves live in the store.

Camera frames are tenant data: each track remembers the principal that owns its session, and
`list`/`get` given an `owner` show only that principal's tracks. A track is dropped when its
session is deleted (`drop`, called by the core, which also drops tracks whose session the store
no longer holds) and once it had no fix for `max_idle_s` (the session idle TTL), so no frame or
GMP outlives its session.
"""

from __future__ import annotations

import builtins
import threading
import time
from collections import OrderedDict, deque
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np

from service import images

if TYPE_CHECKING:
    from service.frames import FrameOut


class TrackedFix(NamedTuple):
    """One answered frame of a stored session, as the operator page shows it."""

    out: FrameOut
    principal: str | None  # the session's owner
    handoffs: int  # the session's handoffs so far
    rgb: np.ndarray | None  # the decoded frame, for the thumbnail


@dataclass
class Track:
    session_id: str
    principal: str | None = None  # the owner of the session
    model: str = ""
    points: deque = field(default_factory=deque)  # (t, lat, lon, h_acc_m)
    frames: int = 0
    handoffs: int = 0
    updated_at: float = 0.0  # wall clock
    thumb: tuple[np.ndarray, bytes | None] | None = None  # the latest frame, shrunk; its JPEG once asked for
    frame_t: float | None = None
    thumb_wall: float = 0.0
    last_fix: Any = None  # strm.runtime.stream.Fix of the newest point
    gmp: tuple[bytes, str, float] | None = None  # the newest GMP the session's policy produced (data, format, t)

    @property
    def frame_jpeg(self) -> bytes | None:
        thumb = self.thumb  # one read: the pipeline may put a newer frame meanwhile
        if thumb is None:
            return None
        rgb, jpeg = thumb
        if jpeg is None:
            jpeg = images.encode(rgb, images.JPEG, 85)
            if self.thumb is thumb:
                self.thumb = (rgb, jpeg)
        return jpeg

    def summary(self, points: int | None = None) -> dict:
        pts = list(self.points)[-points:] if points else list(self.points)
        # age_s by the server's clock: the page must not compare updated_at with a skewed browser clock
        return {"session_id": self.session_id, "model": self.model, "frames": self.frames, "handoffs": self.handoffs,
                "updated_at": self.updated_at, "age_s": round(max(0.0, time.time() - self.updated_at), 2),
                "has_frame": self.thumb is not None,
                "points": [[round(t, 3), lat, lon, round(acc, 2)] for t, lat, lon, acc in pts]}


class TrackLog:
    def __init__(self, max_sessions: int = 32, max_points: int = 900, thumb_px: int = 192, thumb_every_s: float = 1.0,
                 max_idle_s: float = float("inf")):
        self.max_sessions, self.max_points, self.max_idle_s = max_sessions, max_points, max_idle_s
        self.thumb_px, self.thumb_every_s = thumb_px, thumb_every_s
        self._tracks: OrderedDict[str, Track] = OrderedDict()
        self._lock = threading.Lock()

    def record(self, fixes: list[TrackedFix]) -> None:
        """Called by the pipeline after a batch, with the answers of stored sessions; errors are skipped."""
        now = time.time()
        for out, principal, handoffs, rgb in fixes:
            if out.fix is None:
                continue
            with self._lock:
                tr = self._tracks.pop(out.session_id, None) or Track(out.session_id, principal,
                                                                      points=deque(maxlen=self.max_points))
                self._tracks[out.session_id] = tr
                while len(self._tracks) > self.max_sessions:
                    self._tracks.popitem(last=False)
            f = out.fix
            tr.points.append((float(f.t), float(f.lat), float(f.lon), float(f.h_acc_m)))
            tr.model, tr.frames, tr.handoffs, tr.updated_at, tr.last_fix = out.model, tr.frames + 1, handoffs, now, f
            if out.gmp is not None:
                tr.gmp = (out.gmp.data, out.gmp.format, float(f.t))
            if rgb is not None and now - tr.thumb_wall >= self.thumb_every_s:
                tr.thumb = (images.shrink(rgb, self.thumb_px), None)
                tr.frame_t, tr.thumb_wall = float(f.t), now

    def _expire_locked(self) -> None:
        now = time.time()
        for sid in [sid for sid, t in self._tracks.items() if now - t.updated_at > self.max_idle_s]:
            del self._tracks[sid]

    def list(self, points: int | None = 300, active_within_s: float | None = None, owner: str | None = None) -> list[dict]:
        """Most recently active first; with `owner`, only that principal's sessions."""
        now = time.time()
        with self._lock:
            self._expire_locked()
            tracks = [t for t in self._tracks.values() if owner is None or t.principal == owner]
        tracks = [t for t in tracks if active_within_s is None or now - t.updated_at <= active_within_s]
        return [t.summary(points) for t in reversed(tracks)]

    def get(self, session_id: str, owner: str | None = None) -> Track | None:
        """The track, or None when there is none or it is not `owner`'s (the same answer)."""
        with self._lock:
            self._expire_locked()
            tr = self._tracks.get(session_id)
        return tr if tr is not None and (owner is None or tr.principal == owner) else None

    def ids(self) -> builtins.list[str]:
        with self._lock:
            return list(self._tracks)

    def drop(self, session_id: str) -> None:
        with self._lock:
            self._tracks.pop(session_id, None)

    def gmp(self, session_id: str, registry) -> tuple[bytes, str] | None:
        """The session's latest GMP: the one its policy produced, else decoded now from its last fix."""
        tr = self.get(session_id)
        if tr is None or tr.last_fix is None:
            return None
        if tr.gmp is not None and tr.gmp[2] == tr.last_fix.t:
            return tr.gmp[0], tr.gmp[1]
        from strm.runtime.stream import gmp_images

        with registry.acquire(tr.model) as runtime:
            if not runtime.manifest.with_recon:
                return None
            img = gmp_images(runtime, [tr.last_fix])[0]
        return images.encode(img, images.PNG), images.PNG
