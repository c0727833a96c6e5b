"""The window buffer: the (t, mu) history of one stream, for one model.

A pure data structure (numpy only, no I/O) so that the service's memory and Redis session
stores and `strm evaluate` all share it. `window_at(t)` answers the sequence the head sees:
the entries nearest to t - k*interval for k = seq_len-1 ... 0, within a tolerance.
"""

from __future__ import annotations

import bisect
from typing import Any, NamedTuple

import numpy as np

from strm.bundle.errors import InvalidFrame
from strm.runtime import framing


class Window(NamedTuple):
    mu: np.ndarray  # (L, D) float32, oldest first, last row = the frame nearest to t
    times: np.ndarray  # (L,) float64 capture times of the rows
    warming: bool  # True while L < seq_len
    fill: int  # L
    # A slots-mode window (strm.runtime.slots): each row's offset from its grid time, in intervals
    # (L,) float32, and the key of the prefix its first L-1 rows give (None: no slots).
    offsets: np.ndarray | None = None
    key: Any = None
    # Set while warming when the gap before the frame is too wide for the window to reach past it
    # (short_window_reason): frames this sparse never fill a window, which a client should be told.
    reason: str = ""

    @property
    def newest(self) -> np.ndarray:
        """(D,) the frame's own row, the last."""
        return self.mu[-1]

    @property
    def slot_mu(self) -> np.ndarray:
        """(L-1, D) the rows before the frame's."""
        return self.mu[:-1]


def short_window_reason(gap_s: float | None, interval_s: float, tolerance_s: float, max_gap_s: float) -> str:
    """Why a frame's window stops at the frame itself, when the gap since the stream's previous frame
    (`gap_s`, None for a first frame) is the cause; '' when it is not (the stream is still filling)."""
    if gap_s is None or gap_s <= interval_s + tolerance_s:
        return ""
    widest = interval_s + tolerance_s
    if gap_s > max_gap_s:
        what = f"more than the {max_gap_s:g} s a window bridges, so the window started again"
    else:
        what = f"wider than the model's frame interval of {interval_s:g} s (±{tolerance_s:g} s)"
    return (f"this frame came {gap_s:.3g} s after the previous one, {what}: the window fills only "
            f"while frames come at most {widest:g} s apart")


def checked_entry(t: float, mu: np.ndarray, latent_dim: int) -> np.ndarray:
    """A frame's latent as a buffer stores it, (latent_dim,) float32, after the checks every buffer makes."""
    mu = np.asarray(mu, dtype=np.float32).reshape(-1)
    if mu.shape[0] != latent_dim:
        raise ValueError(f"latent has {mu.shape[0]} values, the buffer holds {latent_dim}")
    if not np.isfinite(t):
        raise InvalidFrame(f"timestamp {t!r} is not finite")
    return mu


class WindowBuffer:
    """Bounded in time (seq_len*interval) and in count (max_entries), whatever the frame rate."""

    _MAGIC = b"STRMWB1\n"

    def __init__(
        self,
        seq_len: int,
        interval_s: float,
        latent_dim: int,
        tolerance_s: float | None = None,
        max_gap_s: float | None = None,
        max_entries: int | None = None,
    ):
        if seq_len < 1 or interval_s <= 0:
            raise ValueError("seq_len must be >= 1 and interval_s > 0")
        self.seq_len = seq_len
        self.interval_s = float(interval_s)
        self.latent_dim = latent_dim
        self.tolerance_s = float(tolerance_s if tolerance_s is not None else 0.5 * interval_s)
        # A pause longer than this leaves nothing a window could use; start afresh.
        self.max_gap_s = float(max_gap_s if max_gap_s is not None else 3.0 * interval_s)
        # Four entries per interval keep every target within interval/8 of an entry after thinning.
        self.max_entries = int(max_entries if max_entries is not None else 4 * seq_len)
        self._times: list[float] = []
        self._mus: list[np.ndarray] = []
        # The newest frame's distance from the newest before it (None: it was the first), for its
        # window's reason; a frame's window is taken right after it is added, so this is never stored.
        self.gap_s: float | None = None

    def __len__(self) -> int:
        return len(self._times)

    @property
    def span_s(self) -> float:
        return (self.seq_len - 1) * self.interval_s + self.tolerance_s

    @property
    def newest_t(self) -> float | None:
        return self._times[-1] if self._times else None

    @property
    def nbytes(self) -> int:
        return len(self._mus) * self.latent_dim * 4 + len(self._times) * 8

    @property
    def max_nbytes(self) -> int:
        return self.max_entries * (self.latent_dim * 4 + 8)

    def clear(self) -> None:
        self._times.clear()
        self._mus.clear()

    def add(self, t: float, mu: np.ndarray) -> bool:
        """Insert one frame's latent. Returns True when a long gap reset the history first.

        Out-of-order frames are inserted in time order; a frame at an existing timestamp
        replaces it (a resumed client may resend); one older than the window span is refused.
        """
        mu = checked_entry(t, mu, self.latent_dim)
        reset = False
        newest = self.newest_t
        if newest is None or t > newest:
            self.gap_s = None if newest is None else t - newest
        if newest is not None:
            if t - newest > self.max_gap_s:
                self.clear()
                reset = True
            elif newest - t > self.span_s:
                raise InvalidFrame(
                    f"frame at t={t:.3f} is {newest - t:.1f} s older than the newest ({newest:.3f}); "
                    f"the buffer keeps {self.span_s:.1f} s"
                )
        i = bisect.bisect_left(self._times, t)
        if i < len(self._times) and self._times[i] == t:
            self._mus[i] = mu
        else:
            self._times.insert(i, float(t))
            self._mus.insert(i, mu)
        self._evict()
        return reset

    def _evict(self) -> None:
        horizon = self._times[-1] - self.span_s
        drop = bisect.bisect_left(self._times, horizon)
        if drop:
            del self._times[:drop], self._mus[:drop]
        # Over the count bound: drop the entry closest to its predecessor, which keeps the
        # survivors spread evenly over the span (never the newest).
        while len(self._times) > self.max_entries:
            gaps = np.diff(self._times[:-1]) if len(self._times) > 2 else np.array([0.0])
            j = int(np.argmin(gaps)) + 1
            del self._times[j], self._mus[j]

    def _nearest(self, target: float) -> int | None:
        i = bisect.bisect_left(self._times, target)
        best = None
        for j in (i - 1, i):
            if 0 <= j < len(self._times):
                if best is None or abs(self._times[j] - target) < abs(self._times[best] - target):
                    best = j
        if best is None or abs(self._times[best] - target) > self.tolerance_s:
            return None
        return best

    def window_at(self, t: float) -> Window:
        """The longest unbroken run of k = 0, 1, ... back from t, at most seq_len long."""
        picked: list[int] = []
        for k in range(self.seq_len):
            j = self._nearest(t - k * self.interval_s)
            if j is None or (picked and j >= picked[-1]):
                break
            picked.append(j)
        picked.reverse()
        if not picked:
            return Window(np.zeros((0, self.latent_dim), np.float32), np.zeros(0), True, 0)
        mu = np.stack([self._mus[j] for j in picked])
        times = np.array([self._times[j] for j in picked])
        warming = len(picked) < self.seq_len
        reason = (short_window_reason(self.gap_s, self.interval_s, self.tolerance_s, self.max_gap_s)
                  if warming and len(picked) == 1 and t == self.newest_t else "")
        return Window(mu, times, warming, len(picked), reason=reason)

    def newest_fill(self) -> tuple[int, bool]:
        """(fill, warming) of the newest frame's window."""
        if self.newest_t is None:  # no frame yet
            return 0, True
        w = self.window_at(self.newest_t)
        return w.fill, w.warming

    # -- serialisation for shared session stores

    def to_bytes(self) -> bytes:
        meta = {
            "seq_len": self.seq_len,
            "interval_s": self.interval_s,
            "latent_dim": self.latent_dim,
            "tolerance_s": self.tolerance_s,
            "max_gap_s": self.max_gap_s,
            "max_entries": self.max_entries,
            "n": len(self._times),
        }
        times = np.asarray(self._times, dtype="<f8").tobytes()
        mus = (np.stack(self._mus) if self._mus else np.zeros((0, self.latent_dim), np.float32)).astype("<f4").tobytes()
        return framing.pack(self._MAGIC, meta, times + mus)

    @classmethod
    def from_bytes(cls, blob: bytes) -> WindowBuffer:
        meta, off = framing.unpack(cls._MAGIC, blob, "WindowBuffer")
        n, d = meta.pop("n"), meta["latent_dim"]
        buf = cls(**meta)
        expected = off + n * 8 + n * d * 4
        if len(blob) != expected:
            raise ValueError(f"serialised WindowBuffer has {len(blob)} bytes, expected {expected}")
        times = np.frombuffer(blob, dtype="<f8", count=n, offset=off)
        mus = np.frombuffer(blob, dtype="<f4", count=n * d, offset=off + n * 8).reshape(n, d)
        buf._times = [float(x) for x in times]
        buf._mus = [row.copy() for row in mus]
        return buf
