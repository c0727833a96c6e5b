"""Session state and its two stores: in-memory (default) and Redis (shared by replicas).

A session is one vehicle's stream: the model it is on, its buffer of latents (a `WindowBuffer` of
(t, mu), or a `SlotBuffer` of the grid's slots for a slots-mode head), a bounded
ring of recent downscaled frames (re-encoded for a new model at handoff), its GMP policy and its
last fix. A stream *attaches* to a session for its lifetime: the attachment holds an ownership
lease (a unique owner token) and every write is fenced by it, so two streams -- on one replica or
two -- never write one session at once. In Redis the lease is a key with a TTL, renewed while the
stream lives: a killed replica's lease lapses and any replica can take the session over, with
the buffer as last written (the state is written after every processed batch of frames).

State bytes per session are bounded: the buffer's `max_nbytes` + ring frames (count x one
downscaled JPEG) + a small JSON header (with at most `session_replay_answers` stored answers);
`SessionState.nbytes` is the serialised size.

A session belongs to the principal (API key name) that opened it. Every store call that reads or
takes a session can be given the caller's principal: a session of another principal then answers
exactly like an unknown id (SessionNotFound), before any lease is touched, so the answer leaks
nothing. `principal=None` means any owner (admin, and the server's own bookkeeping). A session
stored before owners existed (no principal) is claimed by the first principal that attaches.
Each store also counts the live sessions of each principal against `max_per_principal`, so one
key cannot take every session slot.

Redis keys (`prefix` from settings, unique per deployment or test run):
    {prefix}session:{id}   the serialised state, PX = idle TTL
    {prefix}lease:{id}     the owner token, PX = lease TTL
    {prefix}sessions       ZSET id -> expiry (ms), to count live sessions against max_sessions
    {prefix}principal:{id} the owning principal's name, PX = idle TTL (checked inside the Lua scripts)
    {prefix}owned:{name}   ZSET id -> expiry (ms) of one principal's sessions, against max_per_principal
"""

from __future__ import annotations

import functools
import json
import re
import secrets
import struct
import threading
import time
import uuid
from collections.abc import Mapping
from dataclasses import dataclass, field
from enum import StrEnum
from types import MappingProxyType
from typing import Protocol, cast

from model_registry.errors import ValidationFailed
from service.errors import Overloaded, QuotaExceeded, SessionBusy, SessionNotFound, StoreUnavailable
from strm.runtime.buffer import Window, WindowBuffer
from strm.runtime.slots import SlotBuffer, SlotWindow
from strm.runtime.tracker import TrackerState

SESSION_ID_PATTERN = r"^[A-Za-z0-9_-]{8,64}$"  # also in the OpenAPI schema of every session_id path parameter
_SESSION_ID = re.compile(SESSION_ID_PATTERN)


# Its values are the wire's (the REST `gmp_policy.mode` and `gmp` form field, the stored session JSON);
# grpc_api maps the proto's GmpMode onto them. Its docstring is the OpenAPI document's description.
class GmpMode(StrEnum):
    """When a session's answers carry a GMP: never, on every N-th frame, or on the frames that ask (want_gmp)."""

    NEVER = "never"
    EVERY_N = "every_n"
    ON_REQUEST = "on_request"



def new_session_id() -> str:
    return secrets.token_urlsafe(16)


def check_session_id(session_id: str) -> str:
    if not _SESSION_ID.match(session_id or ""):
        raise ValidationFailed(["session_id must be 8-64 characters of [A-Za-z0-9_-]"], subject="request")
    return session_id


def may_use(principal: str | None, owner: str | None) -> bool:
    """Whether the caller `principal` (None: admin or housekeeping, any owner) may use a session owned
    by `owner` (None: stored before owners existed, so the first principal to attach claims it)."""
    return principal is None or owner is None or owner == principal


def new_owner(replica_id: str) -> str:
    """A unique token per attachment: fencing works between streams of one replica too."""
    return f"{replica_id}:{uuid.uuid4().hex[:12]}"


@dataclass
class RecentFrames:
    """Downscaled JPEG frames, at most `capacity`, about one per model interval (for handoff)."""

    capacity: int
    min_spacing_s: float
    items: list[tuple[float, bytes]] = field(default_factory=list)

    def offer(self, t: float, jpeg: bytes | None = None, make=None) -> bool:
        """Keep the frame when it is `min_spacing_s` after the newest kept one; `make()` builds the JPEG lazily."""
        if self.capacity <= 0:
            return False
        if self.items and t < self.items[-1][0] + self.min_spacing_s:
            return False
        self.items.append((float(t), jpeg if jpeg is not None else make()))
        del self.items[: max(0, len(self.items) - self.capacity)]
        return True

    def clear(self) -> None:
        self.items.clear()

    def until(self, t: float) -> list[tuple[float, bytes]]:
        """The frames kept at or before `t`, oldest first."""
        return [item for item in self.items if item[0] <= t]

    def with_items(self, items: list[tuple[float, bytes]]) -> RecentFrames:
        """This ring (empty, as a new model's is) holding the newest `capacity` of `items`."""
        return RecentFrames(self.capacity, self.min_spacing_s, items[-self.capacity:] if self.capacity > 0 else [])

    @property
    def nbytes(self) -> int:
        return sum(len(b) + 12 for _, b in self.items)


@dataclass
class SessionState:
    session_id: str
    model_ref: str | None = None  # "name@version" the buffer belongs to
    pin: str | None = None  # as the client gave it; a pinned session never hands off
    prior: tuple[float, float, float] | None = None  # lat, lon, accuracy_m
    gmp_mode: GmpMode = GmpMode.NEVER
    gmp_every_n: int = 1
    gmp_format: str = "png"
    image_encoding: str | None = None  # None = sniff
    buffer: WindowBuffer | SlotBuffer | None = None  # SlotBuffer for a slots-mode head
    tracker: TrackerState | None = None  # the model's tracker over this stream, when it has one
    recent: RecentFrames = field(default_factory=lambda: RecentFrames(0, 1.0))
    frames: int = 0  # frames that produced a fix
    last_fix: tuple[float, float, float, float] | None = None  # t, lat, lon, h_acc_m
    map_track: tuple | None = None  # strm.runtime.latent_map.MapTrack after the last fix, for the map's radius
    outside: int = 0  # consecutive fixes outside the model's region (handoff hysteresis)
    handoffs: int = 0
    last_sequence: int = 0
    created_at: float = field(default_factory=time.time)
    updated_at: float = field(default_factory=time.time)
    ephemeral: bool = False  # unary Localize: never stored
    principal: str | None = None  # the API key name that owns it; None: stored before owners existed
    # Answers already given, by client sequence number (oldest first, bounded): a frame resent after a
    # failover gets its stored answer instead of being processed twice (exactly once).
    answers: dict[int, dict] = field(default_factory=dict)

    _MAGIC = b"STRMSS3\n"  # + principal and answers in the header
    _MAGIC_V2 = b"STRMSS2\n"  # before owners and answers: read, never written
    _MAGIC_V1 = b"STRMSS1\n"  # before the tracker: read, never written

    # -- what changes a session. Before it is attached (open, resume) the event loop sets it up; once
    # attached, only the worker that serves it calls these, and the event loop reads `snapshot()`s.

    def set_policy(self, gmp_mode: GmpMode | str, gmp_every_n: int, gmp_format: str,
                   image_encoding: str | None) -> None:
        """The stream's own choices (GMP policy, image encoding), given on open and on resume."""
        self.gmp_mode = GmpMode(gmp_mode)  # a REST field arrives as its plain string
        self.gmp_every_n = max(1, gmp_every_n)
        self.gmp_format = gmp_format
        self.image_encoding = image_encoding

    def claim(self, principal: str) -> None:
        """A session stored before sessions had owners belongs to the first principal that attaches."""
        if self.principal is None:
            self.principal = principal

    def put_on(self, model_ref: str, recent: RecentFrames) -> None:
        """Serve the session with another model from its next frame: a fresh buffer and tracker (made
        from that model's Runtime on the next frame, `start_history`), and an empty ring of frames."""
        self.model_ref = model_ref
        self.buffer = None
        self.tracker = None  # a tracker's state is in the model's own map frame
        self.recent = recent
        self.outside = 0

    def hand_off_to(self, model_ref: str, recent: RecentFrames) -> None:
        """`put_on` in the course of a stream: its recent frames are then encoded by the new model
        (`add_latent`), so its window is full again at once."""
        self.put_on(model_ref, recent)
        self.handoffs += 1

    def start_history(self, new_buffer, new_tracker=None) -> None:
        """The buffer (and tracker) of the session's model, made on its first frame there."""
        if self.buffer is None:
            self.buffer = new_buffer()
        if self.tracker is None and new_tracker is not None:
            self.tracker = new_tracker()

    def add_latent(self, t: float, mu) -> Window | SlotWindow:
        """The frame's latent into the buffer; the window it ends. A long gap empties the buffer, and the
        recent frames with it: they cannot make a window any more."""
        buffer = self.buffer
        if buffer is None:
            raise RuntimeError(f"session {self.session_id}: a latent before its buffer (start_history)")
        if buffer.add(t, mu):
            self.recent.clear()
        return buffer.window_at(t)

    def record_fix(self, t: float, lat: float, lon: float, h_acc_m: float, sequence: int,
                   map_track: tuple | None = None) -> None:
        self.frames += 1
        self.last_fix = (t, lat, lon, h_acc_m)
        if map_track is not None:
            self.map_track = tuple(map_track)
        self.last_sequence = max(self.last_sequence, sequence)
        self.updated_at = time.time()

    def retract_fixes(self, n: int) -> None:
        """The last `n` fixes do not count: a handoff runs those frames again on the new model."""
        self.frames -= n

    def keep_recent(self, t: float, make) -> bool:
        """Offer the frame at `t` to the ring kept for a handoff (`make()` builds its JPEG when kept)."""
        return self.recent.offer(t, make=make)

    def drop_recent(self) -> None:
        """No handoff is in sight: the session stores only its buffer."""
        self.recent.clear()

    def count_outside(self, outside: int) -> None:
        """Consecutive fixes outside the model's region, as the router counts them (its hysteresis)."""
        self.outside = outside

    def remember(self, sequence: int, answer: dict, capacity: int) -> None:
        """Keep the answer to `sequence`; only the newest `capacity` answers are kept."""
        if capacity <= 0:
            return
        self.answers.pop(sequence, None)
        self.answers[sequence] = answer
        while len(self.answers) > capacity:
            del self.answers[next(iter(self.answers))]

    def owned_by(self, principal: str | None) -> bool:
        """Whether `principal` may use this session (may_use)."""
        return may_use(principal, self.principal)

    def snapshot(self) -> SessionView:
        """What the event loop may read of the session, frozen as it is now."""
        return SessionView(self.session_id, self.principal, self.model_ref, self.image_encoding, self.ephemeral,
                           MappingProxyType(dict(self.answers)))

    # -- serialisation (shared by the Redis store and the bytes-per-session figure)

    def to_bytes(self) -> bytes:
        meta = {
            "session_id": self.session_id,
            "model_ref": self.model_ref,
            "pin": self.pin,
            "prior": self.prior,
            "gmp_mode": self.gmp_mode,
            "gmp_every_n": self.gmp_every_n,
            "gmp_format": self.gmp_format,
            "image_encoding": self.image_encoding,
            "recent_capacity": self.recent.capacity,
            "recent_spacing_s": self.recent.min_spacing_s,
            "recent_times": [t for t, _ in self.recent.items],
            "recent_sizes": [len(b) for _, b in self.recent.items],
            "frames": self.frames,
            "last_fix": self.last_fix,
            "map_track": self.map_track,
            "outside": self.outside,
            "handoffs": self.handoffs,
            "last_sequence": self.last_sequence,
            "created_at": self.created_at,
            "updated_at": self.updated_at,
            "principal": self.principal,
            "answers": [[seq, a] for seq, a in self.answers.items()],
        }
        header = json.dumps(meta, separators=(",", ":")).encode()
        buf = self.buffer.to_bytes() if self.buffer is not None else b""
        tracker = self.tracker.to_bytes() if self.tracker is not None else b""
        parts = [self._MAGIC, struct.pack("<III", len(header), len(buf), len(tracker)), header, buf, tracker]
        parts.extend(b for _, b in self.recent.items)
        return b"".join(parts)

    @classmethod
    def from_bytes(cls, blob: bytes) -> SessionState:
        if blob.startswith(cls._MAGIC) or blob.startswith(cls._MAGIC_V2):
            off = len(cls._MAGIC)
            hlen, blen, tlen = struct.unpack_from("<III", blob, off)
            off += 12
        elif blob.startswith(cls._MAGIC_V1):
            off = len(cls._MAGIC_V1)
            (hlen, blen), tlen = struct.unpack_from("<II", blob, off), 0
            off += 8
        else:
            raise ValueError("not a serialised session")
        meta = json.loads(blob[off : off + hlen])
        off += hlen
        raw = blob[off : off + blen]
        buffer = (SlotBuffer if SlotBuffer.is_serialised(raw) else WindowBuffer).from_bytes(raw) if blen else None
        off += blen
        tracker = TrackerState.from_bytes(blob[off : off + tlen]) if tlen else None
        off += tlen
        items = []
        for t, size in zip(meta.pop("recent_times"), meta.pop("recent_sizes")):
            items.append((float(t), bytes(blob[off : off + size])))
            off += size
        if off != len(blob):
            raise ValueError(f"serialised session has {len(blob)} bytes, expected {off}")
        recent = RecentFrames(meta.pop("recent_capacity"), meta.pop("recent_spacing_s"), items)
        meta.setdefault("map_track", None)  # stored before the course radius
        for key in ("prior", "last_fix", "map_track"):
            if meta[key] is not None:
                meta[key] = tuple(meta[key])
        meta["answers"] = {int(seq): a for seq, a in meta.get("answers", ())}
        meta["gmp_mode"] = GmpMode(meta["gmp_mode"])
        return cls(buffer=buffer, tracker=tracker, recent=recent, **meta)

    @property
    def nbytes(self) -> int:
        """Exact: the serialised size."""
        return len(self.to_bytes())


@dataclass(frozen=True)
class SessionView:
    """A frozen snapshot of an attached session (SessionState.snapshot), published by the worker that
    serves it after each batch is stored: all that the event loop reads while frames are in flight."""

    session_id: str
    principal: str | None
    model_ref: str | None
    image_encoding: str | None
    ephemeral: bool
    answers: Mapping[int, dict]  # the stored answers by client sequence number (exactly once)

    def owned_by(self, principal: str | None) -> bool:
        return may_use(principal, self.principal)


class SessionStore(Protocol):
    """What the core needs from a store. Blocking calls: the core runs them off the event loop.

    `principal`: the caller's API key name, or None for any owner (admin, housekeeping)."""

    def create(self, state: SessionState, owner: str, limit: int | None = None) -> None: ...
    def acquire(self, session_id: str, owner: str, wait_s: float, principal: str | None = None) -> SessionState: ...
    def save(self, state: SessionState, owner: str) -> int: ...  # -> state bytes
    def renew(self, session_id: str, owner: str, principal: str | None = None) -> bool: ...
    def release(self, session_id: str, owner: str) -> None: ...
    def peek(self, session_id: str, principal: str | None = None) -> SessionState: ...
    def delete(self, session_id: str, principal: str | None = None) -> bool: ...
    def alive(self, session_ids: list[str]) -> set[str]: ...
    def list(self, principal: str | None = None, limit: int = 100) -> list[tuple[str, str | None]]: ...
    def count(self) -> int: ...
    def sweep(self) -> int: ...
    def close(self) -> None: ...


def _not_found(session_id: str) -> SessionNotFound:
    # One message for "no such id", "expired" and "another principal's": the answer leaks nothing.
    return SessionNotFound(f"session {session_id} is unknown or expired")


def _ended(session_id: str) -> SessionNotFound:
    return SessionNotFound(f"session {session_id} was ended (deleted) while attached; open a new one")


def _per_principal_full(principal: str, limit: int) -> QuotaExceeded:
    return QuotaExceeded(f"the API key {principal!r} holds its maximum of {limit} open sessions "
                      "(max_sessions_per_principal); delete or let some expire", retry_after_s=5.0)


class MemorySessionStore:
    """The default: sessions live in this process; the attachment lock is the lease.

    It keeps each session serialised, as Redis does: what `acquire` and `peek` hand out is a copy,
    never the object a worker is changing, so both stores behave alike behind SessionStore and every
    test exercises the serialisation."""

    def __init__(self, max_sessions: int, idle_ttl_s: float, clock=time.monotonic, max_per_principal: int | None = None):
        self.max_sessions = max_sessions
        self.max_per_principal = max_per_principal or max_sessions
        self.idle_ttl_s = idle_ttl_s
        self._clock = clock
        self._cond = threading.Condition()
        self._sessions: dict[str, _Stored] = {}

    def create(self, state: SessionState, owner: str, limit: int | None = None) -> None:
        """`limit`: how many sessions there may be once this one is open (default max_sessions; a key
        without the admin scope gets less, so that room is left for an admin)."""
        limit = self.max_sessions if limit is None else min(limit, self.max_sessions)
        blob = state.to_bytes()
        with self._cond:
            self._sweep_locked()
            if len(self._sessions) >= limit:
                raise Overloaded(f"the server holds its maximum of {limit} sessions", retry_after_s=5.0)
            if state.principal is not None:
                held = sum(1 for e in self._sessions.values() if e.principal == state.principal)
                if held >= self.max_per_principal:
                    raise _per_principal_full(state.principal, self.max_per_principal)
            if state.session_id in self._sessions:
                raise ValidationFailed([f"session {state.session_id} exists"], subject="request")
            self._sessions[state.session_id] = _Stored(blob, state.principal, owner, self._clock())

    def _entry(self, session_id: str, principal: str | None = None) -> _Stored:
        entry = self._sessions.get(session_id)
        if entry is None or (entry.owner is None and self._clock() - entry.used > self.idle_ttl_s):
            self._sessions.pop(session_id, None)
            raise _not_found(session_id)
        if not may_use(principal, entry.principal):
            raise _not_found(session_id)
        return entry

    def acquire(self, session_id: str, owner: str, wait_s: float, principal: str | None = None) -> SessionState:
        deadline = self._clock() + wait_s
        with self._cond:
            while True:
                entry = self._entry(session_id, principal)
                if entry.owner is None or entry.owner == owner:
                    entry.owner, entry.used = owner, self._clock()
                    blob = entry.blob
                    break
                left = deadline - self._clock()
                if left <= 0:
                    raise SessionBusy(session_id, retry_after_s=1.0)
                self._cond.wait(left)
        return SessionState.from_bytes(blob)

    def save(self, state: SessionState, owner: str) -> int:
        blob = state.to_bytes()
        with self._cond:
            if state.session_id not in self._sessions:
                raise _ended(state.session_id)
            entry = self._entry(state.session_id)
            if entry.owner != owner:
                raise SessionBusy(state.session_id)
            entry.blob, entry.principal, entry.used = blob, state.principal, self._clock()
        return len(blob)

    def renew(self, session_id: str, owner: str, principal: str | None = None) -> bool:
        with self._cond:
            entry = self._sessions.get(session_id)
            if entry is None or entry.owner != owner:
                return False
            entry.used = self._clock()
            return True

    def release(self, session_id: str, owner: str) -> None:
        with self._cond:
            entry = self._sessions.get(session_id)
            if entry is not None and entry.owner == owner:
                entry.owner, entry.used = None, self._clock()
                self._cond.notify_all()

    def peek(self, session_id: str, principal: str | None = None) -> SessionState:
        with self._cond:
            blob = self._entry(session_id, principal).blob
        return SessionState.from_bytes(blob)

    def delete(self, session_id: str, principal: str | None = None) -> bool:
        with self._cond:
            try:
                self._entry(session_id, principal)
            except SessionNotFound:
                return False
            del self._sessions[session_id]
            self._cond.notify_all()
            return True

    def alive(self, session_ids: list[str]) -> set[str]:
        with self._cond:
            self._sweep_locked()
            return {sid for sid in session_ids if sid in self._sessions}

    def list(self, principal: str | None = None, limit: int = 100) -> list[tuple[str, str | None]]:
        """(id, owner) of live sessions, `principal`'s only unless None; sorted by id, at most `limit`."""
        with self._cond:
            self._sweep_locked()
            found = sorted((sid, e.principal) for sid, e in self._sessions.items()
                           if principal is None or e.principal == principal)
        return found[:limit]

    def count(self) -> int:
        with self._cond:
            self._sweep_locked()
            return len(self._sessions)

    def _sweep_locked(self) -> int:
        now = self._clock()
        idle = [sid for sid, e in self._sessions.items() if e.owner is None and now - e.used > self.idle_ttl_s]
        for sid in idle:
            del self._sessions[sid]
        return len(idle)

    def sweep(self) -> int:
        with self._cond:
            return self._sweep_locked()

    def close(self) -> None:
        pass


@dataclass
class _Stored:
    """One session in the memory store: its serialised state, its owning principal, and its lease."""

    blob: bytes
    principal: str | None
    owner: str | None  # the attachment holding the lease, None while detached
    used: float  # the store's clock at the last write, renewal or release


# KEYS: state, lease, index, principal, owned. An empty principal argument means "any owner".
_CREATE = """
redis.call('ZREMRANGEBYSCORE', KEYS[3], '-inf', ARGV[5])
if redis.call('ZCARD', KEYS[3]) >= tonumber(ARGV[6]) then return -1 end
if ARGV[8] ~= '' then
  redis.call('ZREMRANGEBYSCORE', KEYS[5], '-inf', ARGV[5])
  if redis.call('ZCARD', KEYS[5]) >= tonumber(ARGV[9]) then return -3 end
end
if redis.call('EXISTS', KEYS[1]) == 1 then return -2 end
redis.call('SET', KEYS[2], ARGV[1], 'PX', ARGV[4])
redis.call('SET', KEYS[1], ARGV[2], 'PX', ARGV[3])
redis.call('ZADD', KEYS[3], tonumber(ARGV[5]) + tonumber(ARGV[3]), ARGV[7])
if ARGV[8] ~= '' then
  redis.call('SET', KEYS[4], ARGV[8], 'PX', ARGV[3])
  redis.call('ZADD', KEYS[5], tonumber(ARGV[5]) + tonumber(ARGV[3]), ARGV[7])
end
return 1
"""
_OWNER_CHECK = """
local function foreign(pkey, principal)
  if principal == '' then return false end
  local p = redis.call('GET', pkey)
  return p ~= false and p ~= principal
end
"""
_ACQUIRE = _OWNER_CHECK + """
if redis.call('EXISTS', KEYS[1]) == 0 or foreign(KEYS[3], ARGV[3]) then return {-1, 0} end
local cur = redis.call('GET', KEYS[2])
if cur and cur ~= ARGV[1] then return {-2, redis.call('PTTL', KEYS[2])} end
redis.call('SET', KEYS[2], ARGV[1], 'PX', ARGV[2])
return {1, redis.call('GET', KEYS[1])}
"""
_SAVE = """
if redis.call('EXISTS', KEYS[1]) == 0 then return -1 end
if redis.call('GET', KEYS[2]) ~= ARGV[1] then return 0 end
redis.call('SET', KEYS[1], ARGV[2], 'PX', ARGV[3])
redis.call('PEXPIRE', KEYS[2], ARGV[4])
redis.call('ZADD', KEYS[3], ARGV[5], ARGV[6])
if ARGV[7] ~= '' then
  redis.call('SET', KEYS[4], ARGV[7], 'PX', ARGV[3])
  redis.call('ZADD', KEYS[5], ARGV[5], ARGV[6])
end
return 1
"""
_RENEW = """
if redis.call('GET', KEYS[2]) ~= ARGV[1] then return 0 end
redis.call('PEXPIRE', KEYS[2], ARGV[2])
redis.call('PEXPIRE', KEYS[1], ARGV[3])
redis.call('PEXPIRE', KEYS[4], ARGV[3])
redis.call('ZADD', KEYS[3], ARGV[4], ARGV[5])
if ARGV[6] ~= '' then redis.call('ZADD', KEYS[5], ARGV[4], ARGV[5]) end
return 1
"""
_RELEASE = """
if redis.call('GET', KEYS[1]) == ARGV[1] then return redis.call('DEL', KEYS[1]) end
return 0
"""
# KEYS: state, lease, index, principal. ARGV: principal ('' = any), session id, owned-key prefix.
_DELETE = _OWNER_CHECK + """
if redis.call('EXISTS', KEYS[1]) == 0 or foreign(KEYS[4], ARGV[1]) then return 0 end
local p = redis.call('GET', KEYS[4])
if p then redis.call('ZREM', ARGV[3] .. p, ARGV[2]) end
redis.call('DEL', KEYS[1], KEYS[2], KEYS[4])
redis.call('ZREM', KEYS[3], ARGV[2])
return 1
"""


def _redis_down(method):
    """Redis unreachable (down, restarting, loading) -> StoreUnavailable: UNAVAILABLE / 503, retry later."""

    @functools.wraps(method)
    def call(self, *args, **kwargs):
        import redis

        try:
            return method(self, *args, **kwargs)
        except (redis.exceptions.ConnectionError, redis.exceptions.TimeoutError) as exc:
            raise StoreUnavailable(f"the session store (Redis) is unavailable: {exc}; retry shortly") from exc

    return call


class RedisSessionStore:
    """Sessions shared by replicas. Every write checks the lease, and every read the owner, inside one Lua script."""

    def __init__(self, url: str, prefix: str, max_sessions: int, idle_ttl_s: float, lease_ttl_s: float, client=None,
                 max_per_principal: int | None = None):
        import redis

        self.redis = client or redis.Redis.from_url(url, socket_timeout=5.0, socket_connect_timeout=5.0)
        self.prefix = prefix
        self.max_sessions = max_sessions
        self.max_per_principal = max_per_principal or max_sessions
        self.ttl_ms = max(1, int(idle_ttl_s * 1000))
        self.lease_ms = max(1, int(lease_ttl_s * 1000))
        self._create = self.redis.register_script(_CREATE)
        self._acquire = self.redis.register_script(_ACQUIRE)
        self._save = self.redis.register_script(_SAVE)
        self._renew = self.redis.register_script(_RENEW)
        self._release = self.redis.register_script(_RELEASE)
        self._delete = self.redis.register_script(_DELETE)

    def _keys(self, sid: str, principal: str | None = None) -> list[str]:
        """state, lease, index, principal, and the owner's index (when the owner is known)."""
        return [f"{self.prefix}session:{sid}", f"{self.prefix}lease:{sid}", f"{self.prefix}sessions",
                f"{self.prefix}principal:{sid}", f"{self.prefix}owned:{principal or ''}"]

    @staticmethod
    def _now_ms() -> int:
        return int(time.time() * 1000)

    @_redis_down
    def create(self, state: SessionState, owner: str, limit: int | None = None) -> None:
        limit = self.max_sessions if limit is None else min(limit, self.max_sessions)
        rc = self._create(
            keys=self._keys(state.session_id, state.principal),
            args=[owner, state.to_bytes(), self.ttl_ms, self.lease_ms, self._now_ms(), limit, state.session_id,
                  state.principal or "", self.max_per_principal],
        )
        if rc == -1:
            raise Overloaded(f"the deployment holds its maximum of {limit} sessions", retry_after_s=5.0)
        if rc == -3:
            raise _per_principal_full(state.principal or "", self.max_per_principal)
        if rc == -2:
            raise ValidationFailed([f"session {state.session_id} exists"], subject="request")

    @_redis_down
    def acquire(self, session_id: str, owner: str, wait_s: float, principal: str | None = None) -> SessionState:
        deadline = time.monotonic() + wait_s
        state_key, lease_key, _, principal_key, _ = self._keys(session_id)
        while True:
            rc, value = self._acquire(keys=[state_key, lease_key, principal_key], args=[owner, self.lease_ms, principal or ""])
            if rc == -1:
                raise _not_found(session_id)
            if rc == 1:
                return SessionState.from_bytes(value)
            left = deadline - time.monotonic()
            pttl_s = max(0.0, float(value) / 1000.0)
            if left <= 0:
                raise SessionBusy(session_id, retry_after_s=max(0.1, pttl_s))
            time.sleep(min(left, max(0.02, min(pttl_s, 0.25))))  # poll the lease until it lapses or is released

    @_redis_down
    def save(self, state: SessionState, owner: str) -> int:
        now = self._now_ms()
        blob = state.to_bytes()
        ok = self._save(keys=self._keys(state.session_id, state.principal),
                        args=[owner, blob, self.ttl_ms, self.lease_ms, now + self.ttl_ms, state.session_id,
                              state.principal or ""])
        if ok == -1:  # deleted (admin or its owner ended it) while attached: attached sessions never expire
            raise _ended(state.session_id)
        if not ok:
            raise SessionBusy(state.session_id)
        return len(blob)

    @_redis_down
    def renew(self, session_id: str, owner: str, principal: str | None = None) -> bool:
        now = self._now_ms()
        return bool(self._renew(keys=self._keys(session_id, principal),
                                args=[owner, self.lease_ms, self.ttl_ms, now + self.ttl_ms, session_id, principal or ""]))

    @_redis_down
    def release(self, session_id: str, owner: str) -> None:
        self._release(keys=[self._keys(session_id)[1]], args=[owner])

    @_redis_down
    def peek(self, session_id: str, principal: str | None = None) -> SessionState:
        state_key, _, _, principal_key, _ = self._keys(session_id)
        value, owner = cast("list[bytes | None]", self.redis.mget([state_key, principal_key]))
        if value is None or (principal is not None and owner is not None and owner.decode() != principal):
            raise _not_found(session_id)
        state = SessionState.from_bytes(value)
        if not state.owned_by(principal):
            raise _not_found(session_id)
        return state

    @_redis_down
    def delete(self, session_id: str, principal: str | None = None) -> bool:
        return bool(self._delete(keys=self._keys(session_id)[:4],
                                 args=[principal or "", session_id, f"{self.prefix}owned:"]))

    @_redis_down
    def alive(self, session_ids: list[str]) -> set[str]:
        if not session_ids:
            return set()
        pipe = self.redis.pipeline()
        for sid in session_ids:
            pipe.exists(self._keys(sid)[0])
        return {sid for sid, n in zip(session_ids, pipe.execute()) if n}

    @_redis_down
    def list(self, principal: str | None = None, limit: int = 100) -> list[tuple[str, str | None]]:
        """(id, owner) of live sessions, `principal`'s only unless None; sorted by id, at most `limit`."""
        index = self._keys("x", principal)[4 if principal is not None else 2]
        members = cast("list[bytes]", self.redis.zrangebyscore(index, self._now_ms(), "+inf"))
        ids = sorted(m.decode() for m in members)[:limit]
        if principal is not None or not ids:
            return [(sid, principal) for sid in ids]
        owners = cast("list[bytes | None]", self.redis.mget([self._keys(sid)[3] for sid in ids]))
        return [(sid, o.decode() if o is not None else None) for sid, o in zip(ids, owners)]

    @_redis_down
    def count(self) -> int:
        index = self._keys("x")[2]
        pipe = self.redis.pipeline()
        pipe.zremrangebyscore(index, "-inf", self._now_ms())
        pipe.zcard(index)
        return int(pipe.execute()[1])

    @_redis_down
    def sweep(self) -> int:
        return int(self.redis.zremrangebyscore(self._keys("x")[2], "-inf", self._now_ms()))

    def close(self) -> None:
        self.redis.close()


__all__ = [
    "GmpMode", "MemorySessionStore", "RecentFrames", "RedisSessionStore",
    "SessionState", "SessionStore", "SessionView", "check_session_id", "may_use", "new_owner", "new_session_id",
]
