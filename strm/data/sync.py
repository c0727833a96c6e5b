"""Time synchronisation: regular sampling of video frames and track interpolation.

Pure numpy, so the rules (what counts as a gap, how accuracy is interpolated) are easy
to test on their own.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pyproj import Geod

from strm.data.formats import Track

_GEOD = Geod(ellps="WGS84")


def stream_frames(drive, interval_s: float) -> tuple[np.ndarray, np.ndarray]:
    """The frames a stream at `interval_s` sends of a recorded drive (strm.data.drive.RawDrive), over the
    span its video and RTK share: (frame indices, their times)."""
    start = max(drive.frame_times[0], drive.rtk.t[0])
    end = min(drive.frame_times[-1], drive.rtk.t[-1])
    _, idx = sample_frames(drive.frame_times, start, end, interval_s, 0.5 * interval_s)
    wanted = idx[idx >= 0]
    return wanted, drive.frame_times[wanted]


def sample_frames(frame_times: np.ndarray, start: float, end: float, interval_s: float,
                  tolerance_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Regular sample times start, start+interval, ... <= end, and the nearest frame of each.

    Returns (targets, frame_index) with frame_index = -1 where no frame lies within
    tolerance_s of the target, or where the nearest frame was already taken by the
    previous target (a video slower than the sampling rate).
    """
    if end < start:
        return np.zeros(0), np.zeros(0, dtype=np.int64)
    targets = start + interval_s * np.arange(int(np.floor((end - start) / interval_s + 1e-9)) + 1)
    right = (np.clip(np.searchsorted(frame_times, targets), 1, len(frame_times) - 1) if len(frame_times) > 1
             else np.zeros(len(targets), dtype=np.int64))
    left = np.maximum(right - 1, 0)
    pick_left = np.abs(frame_times[left] - targets) <= np.abs(frame_times[right] - targets)
    nearest = np.where(pick_left, left, right)
    ok = np.abs(frame_times[nearest] - targets) <= tolerance_s
    duplicate = np.zeros(len(targets), dtype=bool)
    duplicate[1:] = nearest[1:] == nearest[:-1]
    return targets, np.where(ok & ~duplicate, nearest, -1)


@dataclass(frozen=True)
class Interpolated:
    lat: np.ndarray
    lon: np.ndarray
    h_acc: np.ndarray  # the worse (larger) of the two bracketing fixes
    heading: np.ndarray  # degrees, NaN where unknown
    valid: np.ndarray  # bool: bracketed by fixes no more than max_gap_s apart


def interpolate_track(track: Track, t: np.ndarray, max_gap_s: float) -> Interpolated:
    """Linear interpolation of the track at times t.

    A time outside the track, or between two fixes more than max_gap_s apart, is invalid:
    we would be guessing the position across a hole. Accuracy is not interpolated but
    takes the worse neighbour, so a frame next to a bad fix is never called good.
    """
    t = np.asarray(t, dtype=np.float64)
    n = len(track.t)
    if n < 2:
        valid = np.isclose(t, track.t[0]) if n else np.zeros(len(t), bool)
        idx = np.zeros(len(t), dtype=np.int64)
        return Interpolated(track.lat[idx], track.lon[idx], track.h_acc[idx], track.heading[idx], valid)
    hi = np.clip(np.searchsorted(track.t, t, side="right"), 1, n - 1)
    lo = hi - 1
    # A time exactly on the last fix belongs to the last interval.
    span = track.t[hi] - track.t[lo]
    w = np.clip((t - track.t[lo]) / span, 0.0, 1.0)
    inside = (t >= track.t[0]) & (t <= track.t[-1])
    valid = inside & (span <= max_gap_s)
    lat = track.lat[lo] + w * (track.lat[hi] - track.lat[lo])
    lon = track.lon[lo] + w * (track.lon[hi] - track.lon[lo])
    h_acc = np.maximum(track.h_acc[lo], track.h_acc[hi])
    heading = _interp_angle(track.heading[lo], track.heading[hi], w)
    return Interpolated(lat, lon, h_acc, heading, valid)


def _interp_angle(a: np.ndarray, b: np.ndarray, w: np.ndarray) -> np.ndarray:
    ra, rb = np.radians(a), np.radians(b)
    s = (1 - w) * np.sin(ra) + w * np.sin(rb)
    c = (1 - w) * np.cos(ra) + w * np.cos(rb)
    return np.degrees(np.arctan2(s, c)) % 360.0  # NaN in, NaN out


def course_at(track: Track, t: np.ndarray, half_window_s: float = 1.0, min_move_m: float = 0.3) -> np.ndarray:
    """Course over ground at times t from the positions half_window_s before and after.

    Differencing over a window (not neighbouring fixes) keeps cm-level RTK noise from
    turning into heading noise at walking speed. NaN where the vehicle barely moved.
    """
    t = np.asarray(t, float)

    def clip(x: np.ndarray) -> np.ndarray:
        return np.clip(x, track.t[0], track.t[-1])

    a = interpolate_track(track, clip(t - half_window_s), np.inf)
    b = interpolate_track(track, clip(t + half_window_s), np.inf)
    known = np.isfinite(a.lat) & np.isfinite(b.lat)
    course = np.full(t.shape, np.nan)
    azimuth, _, moved_m = _GEOD.inv(a.lon[known], a.lat[known], b.lon[known], b.lat[known])
    course[known] = np.where(np.asarray(moved_m) < min_move_m, np.nan, np.asarray(azimuth) % 360.0)
    return course


def fill_nan_forward(x: np.ndarray) -> np.ndarray:
    """Carry the last known value forward (and the first known one backward)."""
    x = np.asarray(x, float).copy()
    known = np.flatnonzero(~np.isnan(x))
    if len(known) == 0:
        return x
    idx = np.maximum.accumulate(np.where(~np.isnan(x), np.arange(len(x)), 0))
    x = x[idx]
    x[: known[0]] = x[known[0]]
    return x
