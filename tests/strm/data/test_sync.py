"""Frame sampling, track interpolation and the accuracy filter."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from strm.data.drive import RawDrive
from strm.data.formats import Track
from strm.data.pipeline import DROP_H_ACC, DROP_NO_FRAME, DROP_RTK_GAP, BuildConfig, DriveSummary, select_frames
from strm.data.sync import course_at, fill_nan_forward, interpolate_track, sample_frames


def track(t, lat, lon, h_acc=None, heading=None) -> Track:
    t = np.asarray(t, float)
    nan = np.full(len(t), np.nan)
    return Track(t, np.asarray(lat, float), np.asarray(lon, float),
                 np.asarray(h_acc if h_acc is not None else np.full(len(t), 0.02), float), nan,
                 np.asarray(heading, float) if heading is not None else nan, "mem")


def test_sample_frames_nearest_within_tolerance():
    frames = np.array([0.0, 0.49, 1.02, 1.51, 2.6, 3.0])
    targets, idx = sample_frames(frames, 0.0, 3.0, 1.0, 0.3)
    assert targets.tolist() == [0.0, 1.0, 2.0, 3.0]
    assert idx.tolist() == [0, 2, -1, 5]  # 2.0: nearest frame 1.51/2.6 is too far


def test_sample_frames_slow_video_does_not_reuse_frames():
    frames = np.array([0.0, 2.0, 4.0])
    _, idx = sample_frames(frames, 0.0, 4.0, 1.0, 1.0)
    assert (idx[idx >= 0] == np.unique(idx[idx >= 0])).all()
    assert (idx >= 0).sum() == 3


def test_interpolation_values_gaps_and_accuracy():
    tr = track([0, 1, 2, 10, 11], [0, 1, 2, 10, 11], [5, 5, 5, 5, 5], h_acc=[0.1, 0.1, 7.0, 0.1, 0.1])
    out = interpolate_track(tr, np.array([0.25, 1.5, 5.0, 10.5, 11.0, 12.0, -1.0]), max_gap_s=2.0)
    np.testing.assert_allclose(out.lat[:2], [0.25, 1.5])
    assert out.valid.tolist() == [True, True, False, True, True, False, False]
    assert out.h_acc[1] == 7.0  # worse neighbour, not the average
    assert out.h_acc[0] == pytest.approx(0.1)


def test_heading_interpolates_across_north():
    tr = track([0, 1], [0, 0], [0, 0], heading=[350.0, 10.0])
    assert interpolate_track(tr, np.array([0.5]), 2.0).heading[0] == pytest.approx(0.0, abs=1e-6) or \
        interpolate_track(tr, np.array([0.5]), 2.0).heading[0] == pytest.approx(360.0, abs=1e-6)


def test_course_from_positions_and_fill():
    t = np.arange(0, 10, 0.2)
    tr = track(t, 48.2 + 1e-5 * t, np.full(len(t), 16.37))  # northward ~1.1 m/s
    course = course_at(tr, np.array([2.0, 5.0]))
    np.testing.assert_allclose(course, 0.0, atol=0.5)
    still = track(t, np.full(len(t), 48.2), np.full(len(t), 16.37))
    assert np.isnan(course_at(still, np.array([3.0]))).all()
    assert fill_nan_forward(np.array([np.nan, 1.0, np.nan, 3.0, np.nan])).tolist() == [1.0, 1.0, 1.0, 3.0, 3.0]


def _raw(frame_times, rtk, phone=None) -> RawDrive:
    return RawDrive("d", Path("."), Path("video.avi"), np.asarray(frame_times, float), rtk, phone, None, ())


def test_accuracy_filter_and_reasons():
    rtk_t = np.arange(0.0, 20.01, 0.2)
    h = np.where((rtk_t > 5.1) & (rtk_t < 7.9), 6.0, 0.03)  # fixes 5.2 .. 7.8 are bad
    keep = (rtk_t < 11.9) | (rtk_t > 15.1)  # an outage from 11.8 to 15.2 s
    rtk = track(rtk_t[keep], 48.2 + 1e-6 * rtk_t[keep], np.full(keep.sum(), 16.37), h_acc=h[keep])
    frames = np.arange(0.0, 20.0, 0.5)
    s = DriveSummary("d")
    sel = select_frames(_raw(frames, rtk), BuildConfig(max_h_acc_m=5.0), s)
    assert s.samples == 20 and s.dropped[DROP_NO_FRAME] == 0
    # Frames at 5 (next to the bad 5.2), 6 and 7 go; 8 sits between good fixes 8.0 and 8.2.
    assert s.dropped[DROP_H_ACC] == 3
    assert s.dropped[DROP_RTK_GAP] == 4  # 12, 13, 14, 15 fall in the hole
    assert sorted(set(np.round(sel.t)) & {5.0, 6.0, 7.0, 12.0, 13.0, 14.0, 15.0}) == []
    assert 8.0 in np.round(sel.t)
    assert (sel.h_acc <= 5.0).all() and len(sel.t) == 13
    # Raising the limit keeps the degraded frames.
    s2 = DriveSummary("d")
    assert len(select_frames(_raw(frames, rtk), BuildConfig(max_h_acc_m=10.0), s2).t) == 16


def test_phone_interpolated_or_nan():
    rtk = track(np.arange(0, 10.01, 0.2), np.full(51, 48.2), 16.37 + 1e-6 * np.arange(51))
    phone = track([0.0, 1.0, 2.0, 3.0], [48.3, 48.4, 48.5, 48.6], [16.0, 16.0, 16.0, 16.0])
    sel = select_frames(_raw(np.arange(0, 10.0, 0.5), rtk, phone), BuildConfig(), DriveSummary("d"))
    assert sel.phone_lat[:4] == pytest.approx([48.3, 48.4, 48.5, 48.6])
    assert np.isnan(sel.phone_lat[4:]).all()
