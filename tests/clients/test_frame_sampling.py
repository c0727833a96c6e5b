"""strm_client.frames.nearest_to_grid: one frame per grid time of a jittered stream (`--every-s`)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from strm_client.frames import nearest_to_grid, video_frames


def _kept(times, every_s):
    return [i for _, i in nearest_to_grid(((float(t), i) for i, t in enumerate(times)), every_s)]


def test_a_jittered_2fps_drive_gives_one_frame_per_second():
    rng = np.random.default_rng(3)
    times = 1000.0 + np.concatenate([[0.0], np.cumsum(rng.uniform(0.492, 0.510, 599))])
    kept = _kept(times, 1.0)
    grid = times[0] + np.arange(len(kept))
    assert len(kept) == int((times[-1] - times[0]) // 1.0) + 1  # every grid second, none skipped
    assert kept == sorted(set(kept))
    # each kept frame is the one nearest its grid time
    nearest = [int(np.argmin(np.abs(times - g))) for g in grid]
    assert kept == nearest


def test_a_gap_in_the_video_skips_its_grid_times_and_reuses_no_frame():
    times = [0.0, 0.5, 1.0, 1.5, 5.2, 5.7, 6.1]
    kept = _kept(times, 1.0)
    assert kept == [0, 2, 3, 4, 6]  # grid 0, 1, 2 (1.5 is nearest), none for 3 and 4, 5.2 for 5, 6.1 for 6
    assert _kept(times, None) == list(range(len(times)))


def test_no_grid_time_after_the_last_frame():
    assert _kept([0.0, 0.4, 0.9], 1.0) == [0]
    assert _kept([0.0, 0.4, 0.9, 1.3], 1.0) == [0, 2]


@pytest.mark.parametrize("every_s, expected", [(0.4, 15), (1.0, 6), (None, 30)])
def test_video_frames_samples_a_real_file_by_its_presentation_times(tmp_path, every_s, expected):
    path = tmp_path / "v.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 5.0, (32, 24))
    for i in range(30):
        writer.write(np.full((24, 32, 3), i * 8, np.uint8))
    writer.release()
    frames = list(video_frames(path, every_s, start_time=0.0))
    assert len(frames) == expected
    if every_s:
        assert np.allclose(np.diff([f.t for f in frames]), every_s)
