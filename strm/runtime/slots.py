"""The slot buffer: the history of one stream for a slots-mode head (manifest head_mode "slots").

A window is S = seq_len - 1 *slots* and the frame itself. The slots sit on a fixed grid,
g_j = origin + j * interval, counted from the stream's first frame: slot j holds the newest frame
at or before g_j, no more than tolerance_s before it. A frame at t in cell m (g_m <= t < g_m+1)
is localised from the longest unbroken run of slots m, m-1, ... (at most S) and itself, each
token told its offset from its grid time in intervals (the frame: delta = (t - g_m) / interval).

The slots of cell m do not change while frames arrive in that cell, so the head's work on them
(the prefix: per-layer keys and values, or the RNN state) is cached here, `cache`, and reused
until the grid advances: about once per interval, whatever the frame rate. When the stream has idle
time, the next cell's prefix less its newest slot (`ahead`) can be built beforehand
(strm.runtime.stream.build_ahead), so that the grid's advance costs one token, not a prefix of
every slot. Both live only in memory; `to_bytes` keeps the slot latents (float16 by default) and a
small header, so a resumed or handed-off stream rebuilds them from exactly the same slots.

A pure data structure (numpy only), shared by the service's session stores and `strm evaluate`.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import numpy as np

from strm.bundle.errors import InvalidFrame
from strm.runtime import framing
from strm.runtime.buffer import checked_entry, short_window_reason


class SlotKey(NamedTuple):
    """What a cached prefix was computed from: the run of slots and the buffer's slot version."""

    first: int
    last: int
    version: int


class SlotWindow(NamedTuple):
    """A slots-mode window, as Window gives it (mu, times, warming, fill, offsets, key), kept as its
    slots' rows, shared by every frame of a cell and never written, and the frame's own row: a step
    reads only that one, so a frame copies no slots."""

    slot_mu: np.ndarray  # (L-1, D) float32, oldest first
    newest: np.ndarray  # (D,) float32
    times: np.ndarray  # (L,) float64
    warming: bool
    fill: int  # L
    offsets: np.ndarray  # (L,) float32, each row's offset from its grid time, in intervals
    key: SlotKey | None  # the prefix the slots give (None: no slots)
    reason: str = ""  # as Window.reason

    @property
    def mu(self) -> np.ndarray:
        """(L, D) float32: the slots, then the frame."""
        return np.concatenate([self.slot_mu, self.newest[None]])


class AheadPrefix(NamedTuple):
    """The next cell's prefix less its newest slot, built ahead: its slots (grid indices, oldest
    first), what they held then (`stamps`), and the cache."""

    slots: tuple[int, ...]
    stamps: tuple[int, ...]
    cache: Any


class SlotBuffer:
    _MAGIC = b"STRMSB1\n"

    def __init__(self, seq_len: int, interval_s: float, latent_dim: int, tolerance_s: float | None = None,
                 max_gap_s: float | None = None, dtype: str = "float16"):
        if seq_len < 2 or interval_s <= 0:
            raise ValueError("a slots-mode window needs seq_len >= 2 and interval_s > 0")
        self.seq_len = seq_len
        self.slots = seq_len - 1
        self.interval_s = float(interval_s)
        self.latent_dim = latent_dim
        self.tolerance_s = float(tolerance_s if tolerance_s is not None else 0.5 * interval_s)
        self.max_gap_s = float(max_gap_s if max_gap_s is not None else 3.0 * interval_s)
        self.dtype = np.dtype(dtype)
        self.origin: float | None = None
        self.newest_t: float | None = None
        self._slots: dict[int, tuple[float, np.ndarray]] = {}  # grid index -> (t, mu)
        self._stamps: dict[int, int] = {}  # grid index -> the write that put its frame there
        self._writes = 0
        self.version = 0  # bumped whenever a slot of the current cell's window changes
        self._current: tuple[float, np.ndarray] | None = None  # the frame last added: the newest token
        self.cache: tuple[SlotKey, Any] | None = None  # the prefix for SlotKey, in memory only
        self.ahead: AheadPrefix | None = None  # in memory only
        self._stacked: tuple[SlotKey | None, np.ndarray, np.ndarray, np.ndarray] | None = None  # see window_at
        self._pruned_at: int | None = None  # the newest cell when slots out of reach were last dropped
        self.gap_s: float | None = None  # as WindowBuffer.gap_s

    def __len__(self) -> int:
        return len(self._slots)

    @property
    def span_s(self) -> float:
        return self.slots * self.interval_s + self.tolerance_s

    @property
    def nbytes(self) -> int:
        return len(self._slots) * (self.latent_dim * self.dtype.itemsize + 16)

    @property
    def max_nbytes(self) -> int:
        # the current cell's S slots, one more for a late frame of the previous cell, the next cell's slot
        return (self.slots + 2) * (self.latent_dim * self.dtype.itemsize + 16)

    def clear(self) -> None:
        self.origin = self.newest_t = self._current = self.cache = self._stacked = self.ahead = self._pruned_at = None
        self._slots.clear()
        self._stamps.clear()
        self.version += 1

    def cell(self, t: float) -> int:
        return math.floor((t - self._origin()) / self.interval_s + 1e-9)

    def grid(self, j: int) -> float:
        return self._origin() + j * self.interval_s

    def _origin(self) -> float:
        if self.origin is None:
            raise ValueError("the slot grid starts with the stream's first frame: no frame yet")
        return self.origin

    def add(self, t: float, mu: np.ndarray) -> bool:
        """Take one frame. Returns True when a long gap reset the history first (as WindowBuffer.add)."""
        mu = checked_entry(t, mu, self.latent_dim)
        reset = False
        if self.newest_t is None or t > self.newest_t:
            self.gap_s = None if self.newest_t is None else t - self.newest_t
        if self.newest_t is not None:
            if t - self.newest_t > self.max_gap_s:
                self.clear()
                reset = True
            elif self.newest_t - t > self.span_s:
                raise InvalidFrame(f"frame at t={t:.3f} is {self.newest_t - t:.1f} s older than the newest "
                                   f"({self.newest_t:.3f}); the buffer keeps {self.span_s:.1f} s")
        if self.origin is None:
            self.origin = float(t)
        if t < self.origin:
            raise InvalidFrame(f"frame at t={t:.3f} is before the stream's first frame ({self.origin:.3f})")
        # The slot this frame may hold: the first grid time at or after it, if within the tolerance.
        j = math.ceil((t - self.origin) / self.interval_s - 1e-9)
        held = self._slots.get(j)
        if self.grid(j) - t <= self.tolerance_s and (held is None or t >= held[0]):
            self._slots[j] = (float(t), mu.astype(self.dtype))
            self._writes += 1
            self._stamps[j] = self._writes
            newest_cell = self.cell(max(t, self.newest_t if self.newest_t is not None else t))
            if j <= newest_cell:  # a slot of a window already in use (j > newest cell: the next cell's slot)
                self.version += 1
        self.newest_t = float(t) if self.newest_t is None else max(self.newest_t, float(t))
        self._current = (float(t), mu)
        last = self.cell(self.newest_t)
        if last != self._pruned_at or j < last - self.slots:  # slots fall out of use only as the grid advances
            self._pruned_at = last
            for k in [k for k in self._slots if k < last - self.slots]:
                del self._slots[k]
                del self._stamps[k]
        return reset

    def run(self, m: int) -> list[int]:
        """The slots of cell m's window, oldest first: the longest unbroken run back from m, at most S."""
        picked = []
        for j in range(m, m - self.slots, -1):
            if j not in self._slots:
                break
            picked.append(j)
        return picked[::-1]

    def window_at(self, t: float) -> SlotWindow:
        """The window of the frame last added (at t): its slots, then the frame with its offset."""
        if self._current is None or self._current[0] != t:
            raise ValueError(f"window_at({t}) must follow add() of that frame")
        _, mu = self._current
        m = self.cell(t)
        run = self.run(m)
        key = SlotKey(run[0], run[-1], self.version) if run else None
        if self._stacked is None or self._stacked[0] != key:
            # The slots of a window change once per interval: their float32 rows, times and offsets
            # are kept until then and shared by the cell's windows, read-only, so a frame copies none.
            rows, offsets = self.slot_rows(run)
            rows.flags.writeable = False
            times = np.array([self._slots[j][0] for j in run] + [math.nan], np.float64)  # the frame's last
            self._stacked = (key, times, np.append(offsets, np.float32(math.nan)), rows)
        _, times, offsets, slot_rows = self._stacked
        times, offsets = times.copy(), offsets.copy()
        times[-1], offsets[-1] = t, (t - self.grid(m)) / self.interval_s
        fill = len(run) + 1
        reason = short_window_reason(self.gap_s, self.interval_s, self.tolerance_s, self.max_gap_s) \
            if t == self.newest_t else ""
        if reason and any(self._slots[j][0] != t for j in run):  # a frame before this one is in the window
            reason = ""
        return SlotWindow(slot_rows, mu, times, fill < self.seq_len, fill, offsets, key, reason)

    def stamps(self, slots) -> tuple[int, ...]:
        """What each slot holds, as the write that put it there (0: empty)."""
        return tuple(self._stamps.get(j, 0) for j in slots)

    def ahead_slots(self) -> tuple[int, ...]:
        """The slots the next cell's window will have before its newest one, if that one is filled:
        the newest cell's run, less its oldest slot when the run is already full."""
        if self.newest_t is None:
            return ()
        m = self.cell(self.newest_t)
        return tuple(j for j in self.run(m) if j > m - self.slots + 1)

    def slot_rows(self, slots) -> tuple[np.ndarray, np.ndarray]:
        """The latents (K, D) float32 and offsets (K,) of these slots, as a window gives them."""
        mu = np.array([self._slots[j][1] for j in slots], np.float32).reshape(len(slots), self.latent_dim)
        offsets = np.array([(self._slots[j][0] - self.grid(j)) / self.interval_s for j in slots], np.float32)
        return mu, offsets

    def newest_fill(self) -> tuple[int, bool]:
        """(fill, warming) of the newest frame's window."""
        if self.newest_t is None:
            return 0, True
        fill = len(self.run(self.cell(self.newest_t))) + 1
        return fill, fill < self.seq_len

    # -- the prefix caches (in memory only): what strm.runtime.stream reads and keeps through these

    def cached_prefix(self, key: SlotKey | None) -> Any | None:
        """The prefix kept for `key`, if it is the one kept."""
        if key is None or self.cache is None or self.cache[0] != key:
            return None
        return self.cache[1]

    def keep_prefix(self, key: SlotKey, cache: Any) -> None:
        self.cache = (key, cache)

    def ahead_prefix(self, key: SlotKey) -> Any | None:
        """The prefix built ahead when it is of `key`'s slots but the newest, as they are now."""
        if self.ahead is None:
            return None
        slots = tuple(range(key.first, key.last))
        return self.ahead.cache if self.ahead.slots == slots and self.ahead.stamps == self.stamps(slots) else None

    def keep_extended(self, key: SlotKey, cache: Any) -> None:
        """The prefix for `key`, made from the one built ahead: that one is used up."""
        self.cache, self.ahead = (key, cache), None

    def slots_to_build_ahead(self) -> tuple[int, ...]:
        """The next cell's slots but its newest whose prefix is still to be built: () when it is built
        already or there is none to build. A warming window keeps its slots where they are, so its
        cached prefix is the next one's ahead: it is taken as such, and () returned."""
        slots = self.ahead_slots()
        if not slots:
            self.ahead = None
            return ()
        stamps = self.stamps(slots)
        if self.ahead is not None and (self.ahead.slots, self.ahead.stamps) == (slots, stamps):
            return ()
        if self.cache is not None and (self.cache[0].first, self.cache[0].last, self.cache[0].version) == (
                slots[0], slots[-1], self.version):
            self.ahead = AheadPrefix(slots, stamps, self.cache[1])
            return ()
        return slots

    def keep_ahead(self, slots: tuple[int, ...], cache: Any) -> None:
        self.ahead = AheadPrefix(slots, self.stamps(slots), cache)

    def drop_ahead(self) -> None:
        """Let go of the prefix built ahead (as large as the cache): the stream has ended here."""
        self.ahead = None

    # -- serialisation for shared session stores: the slots, not the cache

    def to_bytes(self) -> bytes:
        keys = sorted(self._slots)
        meta = {"seq_len": self.seq_len, "interval_s": self.interval_s, "latent_dim": self.latent_dim,
                "tolerance_s": self.tolerance_s, "max_gap_s": self.max_gap_s, "dtype": self.dtype.name,
                "origin": self.origin, "newest_t": self.newest_t, "version": self.version, "slots": keys}
        times = np.array([self._slots[k][0] for k in keys], "<f8").tobytes()
        mus = (np.stack([self._slots[k][1] for k in keys]) if keys else np.zeros((0, self.latent_dim), self.dtype))
        return framing.pack(self._MAGIC, meta, times + mus.astype(self.dtype.newbyteorder("<")).tobytes())

    @classmethod
    def from_bytes(cls, blob: bytes) -> SlotBuffer:
        meta, off = framing.unpack(cls._MAGIC, blob, "SlotBuffer")
        keys, origin, newest, version = meta.pop("slots"), meta.pop("origin"), meta.pop("newest_t"), meta.pop("version")
        buf = cls(**meta)
        n, d = len(keys), buf.latent_dim
        expected = off + n * 8 + n * d * buf.dtype.itemsize
        if len(blob) != expected:
            raise ValueError(f"serialised SlotBuffer has {len(blob)} bytes, expected {expected}")
        times = np.frombuffer(blob, "<f8", count=n, offset=off)
        mus = np.frombuffer(blob, buf.dtype.newbyteorder("<"), count=n * d, offset=off + n * 8).reshape(n, d)
        buf.origin, buf.newest_t, buf.version = origin, newest, version
        buf._slots = {int(k): (float(t), row.astype(buf.dtype)) for k, t, row in zip(keys, times, mus)}
        buf._stamps = {int(k): i + 1 for i, k in enumerate(keys)}
        buf._writes = len(keys)
        return buf

    @staticmethod
    def is_serialised(blob: bytes) -> bool:
        return blob.startswith(SlotBuffer._MAGIC)


class StepCaches:
    """One worker's stacked slot caches for its step calls, kept from batch to batch.

    A step call takes the batch's caches stacked on the batch axis, hundreds of kB a session at paper
    size, so stacking them anew would copy as much memory per batch as the step reads. But a
    stream's prefix changes once per interval and a worker's batches hold the same sessions, so the
    stack is kept and only the rows whose cache changed are written. Rows are matched by the cache
    arrays themselves, held here so that no other array can take their id. One stack per cache
    shape (a warming window has fewer slots)."""

    def __init__(self, axis: int):
        self.axis = axis
        self._stacks: dict[tuple[int, ...], tuple[list[Any], np.ndarray]] = {}  # shape -> (sources, stack)

    def stack(self, caches: list[np.ndarray]) -> tuple[np.ndarray, list[int]]:
        """The caches (each of batch size 1, all of one shape) stacked, and the row of caches[i] in it.
        The stack has exactly len(caches) rows, in the kept stack's order, which need not be the
        batch's. It is only read until the next call."""
        if len({id(c) for c in caches}) != len(caches):  # two frames of one stream: a stack of its own
            return np.concatenate(caches, axis=self.axis), list(range(len(caches)))
        shape = caches[0].shape
        kept = self._stacks.get(shape)
        if kept is None or len(kept[0]) != len(caches):
            stacked = np.concatenate(caches, axis=self.axis)
            self._stacks[shape] = (list(caches), stacked)
            return stacked, list(range(len(caches)))
        sources, stacked = kept
        row_of = {id(c): r for r, c in enumerate(sources)}
        rows = [row_of.get(id(c), -1) for c in caches]
        free = iter(sorted(set(range(len(sources))) - set(rows)))
        for i, r in enumerate(rows):
            if r < 0:  # a stream whose prefix changed, or a new one: a row that no cache of this batch holds
                r = rows[i] = next(free)
                np.copyto(stacked[(slice(None),) * self.axis + (slice(r, r + 1),)], caches[i])
                sources[r] = caches[i]
        return stacked, rows
