"""Windows of seq_len frames spaced frame_interval_s apart, within one drive (numpy only).

A window is anchored at its last frame e, at time t_e. Slot k (k = 0 .. seq_len-1, oldest
first) wants the frame nearest to t_e - (seq_len-1-k) * frame_interval_s, which must lie
within tolerance_s of that time. The same rule as the runtime window buffer, so training
sees what the service sees. A window is rejected if, anywhere between its first and last
frame, consecutive frames of the drive are more than max_gap_s apart: a hole (dropped
fixes, a bad RTK stretch) never sits inside a window.
"""

from __future__ import annotations

import numpy as np


def build_windows(t: np.ndarray, drive: np.ndarray, seq_len: int = 24, frame_interval_s: float = 10.0,
                  tolerance_s: float = 0.5, max_gap_s: float = 3.0, stride: int = 1) -> np.ndarray:
    """All valid windows as an int64 array (n_windows, seq_len) of frame indices, oldest first.

    t and drive are per-frame arrays ordered by drive, then time (as the dataset stores them).
    stride keeps every stride-th valid anchor of each drive.
    """
    t = np.asarray(t, dtype=np.float64)
    drive = np.asarray(drive)
    if seq_len < 1:
        raise ValueError("seq_len must be >= 1")
    if frame_interval_s < 0 or tolerance_s < 0 or max_gap_s <= 0:
        raise ValueError("frame_interval_s and tolerance_s must be >= 0, max_gap_s > 0")
    out = []
    offsets = frame_interval_s * np.arange(seq_len - 1, -1, -1)  # oldest slot first
    for d in np.unique(drive):
        idx = np.flatnonzero(drive == d)
        td = t[idx]
        if np.any(np.diff(td) <= 0):
            raise ValueError(f"frame times of drive {d} are not strictly increasing")
        n = len(td)
        # gap_count[i] = number of holes among the first i intervals; a window from
        # frame a to b is hole-free iff gap_count[b] == gap_count[a].
        gap_count = np.concatenate([[0], np.cumsum(np.diff(td) > max_gap_s)])
        wanted = td[:, None] - offsets[None, :]  # (n anchors, seq_len)
        right = np.clip(np.searchsorted(td, wanted), 1, max(n - 1, 1)) if n > 1 else np.zeros(wanted.shape, np.int64)
        left = np.maximum(right - 1, 0)
        nearest = np.where(np.abs(td[left] - wanted) <= np.abs(td[right] - wanted), left, right)
        ok = np.all(np.abs(td[nearest] - wanted) <= tolerance_s, axis=1)
        ok &= gap_count[nearest[:, -1]] == gap_count[nearest[:, 0]]
        if seq_len > 1:
            ok &= np.all(np.diff(nearest, axis=1) > 0, axis=1)  # no frame used twice
        anchors = np.flatnonzero(ok)[::stride]
        out.append(idx[nearest[anchors]])
    if not out:
        return np.zeros((0, seq_len), dtype=np.int64)
    return np.concatenate(out).astype(np.int64)


def default_tolerances(sample_interval_s: float) -> tuple[float, float]:
    """(tolerance_s, max_gap_s) that suit a dataset sampled every sample_interval_s."""
    return 0.5 * sample_interval_s, 3.0 * sample_interval_s


def slot_window(t: np.ndarray, first: int, anchor: int, seq_len: int, frame_interval_s: float, delta_s: float,
                tolerance_s: float) -> tuple[np.ndarray, np.ndarray] | None:
    """The slots-mode window of the frame `anchor` (model window_mode "slots"), or None where its
    drive does not reach back far enough.

    The newest token is the anchor itself, `delta_s` in [0, interval) after the last grid time
    g = t_anchor - delta_s; slot k (k = 0 .. seq_len-2, oldest first) is the newest frame at or
    before g - (seq_len-2-k) * interval and no more than tolerance_s before it: the rule of the
    runtime's SlotBuffer. `t` holds the frame times of the anchor's drive from index `first` on.

    Returns (indices (seq_len,), offsets (seq_len,)): each token's offset from its grid time in
    intervals (slots: <= 0; the newest: delta_s / interval).
    """
    t = np.asarray(t, dtype=np.float64)
    grid = t[anchor] - delta_s - frame_interval_s * np.arange(seq_len - 2, -1, -1)  # (S,) oldest first
    holders = np.searchsorted(t[first:anchor + 1], grid, side="right") - 1 + first  # newest frame <= g
    if (holders < first).any() or (grid - t[holders] > tolerance_s).any():
        return None
    if seq_len > 2 and (np.diff(holders) <= 0).any():
        return None
    indices = np.append(holders, anchor)
    offsets = np.append((t[holders] - grid) / frame_interval_s, delta_s / frame_interval_s)
    return indices.astype(np.int64), offsets.astype(np.float32)
