"""Sequence windows (spacing, tolerance, gaps, drive boundaries) and split hygiene."""

from __future__ import annotations

import numpy as np
import pytest

from strm.data.sampler import build_windows
from strm.data.splits import TEST, TRAIN, VAL, split_windows


def frames(n_per_drive=(120, 120), dt=1.0, jitter=0.05, holes=(), seed=0):
    """Per-frame t and drive arrays (ordered by drive then time); holes = [(drive, t0, t1)] removed."""
    rng = np.random.default_rng(seed)
    t, d = [], []
    for k, n in enumerate(n_per_drive):
        tk = 1000.0 * k + np.arange(n) * dt + rng.uniform(-jitter, jitter, n)
        keep = np.ones(n, bool)
        for hk, a, b in holes:
            if hk == k:
                keep &= ~((tk - 1000.0 * k >= a) & (tk - 1000.0 * k < b))
        t.append(tk[keep])
        d.append(np.full(keep.sum(), k))
    return np.concatenate(t), np.concatenate(d)


def test_window_spacing_and_order():
    t, d = frames()
    w = build_windows(t, d, seq_len=6, frame_interval_s=10.0, tolerance_s=0.5, max_gap_s=3.0)
    assert w.shape[1] == 6 and len(w) > 0
    gaps = np.diff(t[w], axis=1)
    assert np.all(np.abs(gaps - 10.0) <= 1.0)  # each slot within tolerance of its target
    assert np.all(d[w] == d[w][:, :1])  # never across drives
    # Each drive of 120 s gives one window per anchor from t >= 50 s on.
    per_drive = [(d[w[:, 0]] == k).sum() for k in (0, 1)]
    assert all(65 <= n <= 71 for n in per_drive)


def test_tolerance_rejects_far_frames():
    t = np.array([0.0, 1.0, 2.0, 3.3, 4.0, 5.0])
    d = np.zeros(6, int)
    w = build_windows(t, d, seq_len=2, frame_interval_s=2.0, tolerance_s=0.2, max_gap_s=5.0)
    # Anchors: 2.0 -> 0.0 ok; 4.0 -> 2.0 ok; 5.0 -> 3.0 (nearest 3.3, off by 0.3) rejected.
    pairs = {tuple(t[row]) for row in w}
    assert (0.0, 2.0) in pairs and (2.0, 4.0) in pairs
    assert not any(b == 5.0 for _, b in pairs)


def test_windows_never_span_a_hole():
    t, d = frames(n_per_drive=(200,), holes=[(0, 80.0, 90.0)])
    w = build_windows(t, d, seq_len=4, frame_interval_s=5.0, tolerance_s=0.6, max_gap_s=3.0)
    t0, t1 = t[w[:, 0]], t[w[:, -1]]
    assert not np.any((t0 < 80.0) & (t1 >= 90.0))
    assert np.any(t1 < 80.0) and np.any(t0 >= 90.0)
    # Even when frames exist near every slot target, a hole between slots is not bridged.
    w_wide = build_windows(t, d, seq_len=2, frame_interval_s=15.0, tolerance_s=0.6, max_gap_s=3.0)
    assert not np.any((t[w_wide[:, 0]] < 80.0) & (t[w_wide[:, 1]] >= 90.0))
    # With a larger max gap the same windows are allowed.
    w_lax = build_windows(t, d, seq_len=2, frame_interval_s=15.0, tolerance_s=0.6, max_gap_s=12.0)
    assert np.any((t[w_lax[:, 0]] < 80.0) & (t[w_lax[:, 1]] >= 90.0))


def test_stride_and_short_drive():
    t, d = frames(n_per_drive=(100, 10))
    all_w = build_windows(t, d, seq_len=3, frame_interval_s=10.0, tolerance_s=0.5, max_gap_s=3.0)
    strided = build_windows(t, d, seq_len=3, frame_interval_s=10.0, tolerance_s=0.5, max_gap_s=3.0, stride=4)
    assert len(strided) == pytest.approx(len(all_w) / 4, abs=1)
    assert not np.any(d[all_w[:, 0]] == 1)  # a 10 s drive cannot hold a 20 s window


def _hygiene(split, d):
    tr, va, te = (set(split.train.ravel()), set(split.val.ravel()), set(split.test.ravel()))
    assert not (tr & va) and not (tr & te) and not (va & te)
    return tr, va, te


def test_split_by_test_drive_and_time_block_validation():
    t, d = frames(n_per_drive=(300, 300, 300))
    names = ["mon", "tue", "wed"]
    w = build_windows(t, d, seq_len=4, frame_interval_s=5.0, tolerance_s=0.5, max_gap_s=3.0)
    split = split_windows(w, t, d, names, test_drives=["tue"], seed=3)
    tr, va, te = _hygiene(split, d)
    assert split.val_mode == "time-block"
    assert set(d[list(te)]) == {1} and 1 not in set(d[list(tr)]) and 1 not in set(d[list(va)])
    # Validation is a contiguous time block in each training drive, about 10 % of windows.
    for k in (0, 2):
        val_frames = np.flatnonzero((split.roles == VAL) & (d == k))
        assert np.all(np.diff(val_frames) == 1)
    assert 0.07 <= len(split.val) / (len(split.train) + len(split.val)) <= 0.15
    assert np.all(split.roles[split.train] == TRAIN) and np.all(split.roles[split.test] == TEST)
    with pytest.raises(ValueError, match="unknown test drive"):
        split_windows(w, t, d, names, test_drives=["sunday"])


def test_split_validation_by_drive_with_many_drives():
    t, d = frames(n_per_drive=(60,) * 12, jitter=0.0)
    names = [f"d{k:02d}" for k in range(12)]
    w = build_windows(t, d, seq_len=3, frame_interval_s=5.0, tolerance_s=0.5, max_gap_s=3.0)
    split = split_windows(w, t, d, names, test_drives=["d00"], seed=1)
    tr, va, te = _hygiene(split, d)
    assert split.val_mode == "drives" and len(split.val_drives) == 1  # 10 % of 11 drives
    val_ids = {names.index(n) for n in split.val_drives}
    assert set(d[list(va)]) == val_ids and not (set(d[list(tr)]) & val_ids)
    assert len(split.train) + len(split.val) + len(split.test) == len(w)  # whole drives: nothing lost
