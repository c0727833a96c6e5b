"""The tracker: a particle filter registering frames against the region's own image, on a
world rendered from a real orthophoto (a crop of Autzen). The STRM here is untrained, so
whatever localises comes from the latent map's proposals and the ground map."""

from __future__ import annotations

import io

import numpy as np
import pytest

from strm.errors import BundleError
from strm.evaluate import stream_drive
from strm.manifest import read_manifest
from strm.runtime import Runtime, StreamLocalizer
from strm.runtime.stream import fixes_for_windows, new_buffer
from strm.runtime.tracker import TrackerState
from strm.tracker_builder import fit_radius_scale


def test_the_tracker_localises_another_day_to_a_metre_or_two(tracked):
    world, _, bundle = tracked
    rt = Runtime(bundle)
    assert rt.tracker is not None and rt.latent_map.heading is not None
    result = stream_drive(rt, world / "drives" / "drive_002", n_samples=0)
    served = result.error_m[result.scored]
    untracked = result.untracked.error_m[result.scored]
    assert len(served) > 50
    assert np.median(served) < 2.0 and np.percentile(served, 75) < 4.0
    # The proposals alone (latent map, untrained head) are far worse than the registration.
    assert np.median(untracked) > 2 * np.median(served)


def test_a_stored_tracker_resumes_exactly(tracked):
    world, _, bundle = tracked
    rt = Runtime(bundle)
    from strm.data.drive import iter_frames, load_drive

    drive = load_drive(world / "drives" / "drive_002")
    idx = np.arange(0, 5 * 24, 5)
    frames = [rgb for _, rgb in iter_frames(drive.video, idx)]
    times = drive.frame_times[idx]
    whole = StreamLocalizer(rt, seed=7)
    expected = [whole.push_frame(float(t), f) for t, f in zip(times, frames)]
    first = StreamLocalizer(rt, seed=7)
    for t, f in zip(times[:12], frames[:12]):
        first.push_frame(float(t), f)
    blob = first.tracker_state.to_bytes()
    assert len(blob) < 20_000  # 500 particles of 5 floats and their weights, as float32
    resumed = StreamLocalizer(rt, buffer=first.buffer, seed=0)
    resumed.tracker_state = TrackerState.from_bytes(blob)
    for t, f, want in zip(times[12:], frames[12:], expected[12:]):
        got = resumed.push_frame(float(t), f)
        assert (got.lat, got.lon, got.h_acc_m) == pytest.approx((want.lat, want.lon, want.h_acc_m), abs=1e-7)
    with pytest.raises(ValueError, match="TrackerState"):
        TrackerState.from_bytes(blob[:-4])


def test_batched_streams_are_tracked_as_each_alone(tracked):
    world, _, bundle = tracked
    rt = Runtime(bundle)
    from strm.data.drive import iter_frames, load_drive

    drives = [load_drive(world / "drives" / name) for name in ("drive_001", "drive_002")]
    idx = np.arange(0, 5 * 8, 5)
    frames = [[rgb for _, rgb in iter_frames(d.video, idx)] for d in drives]
    alone = [StreamLocalizer(rt, seed=s) for s in (1, 2)]
    buffers = [new_buffer(rt) for _ in range(2)]
    states = [rt.tracker.new_state(1), rt.tracker.new_state(2)]
    for k in range(len(idx)):
        t = 1000.0 + k
        pixels = rt.preprocess([frames[0][k], frames[1][k]])
        mus = rt.encode(pixels)
        for b, mu in zip(buffers, mus):
            b.add(t, mu)
        batched = fixes_for_windows(rt, [t, t], [b.window_at(t) for b in buffers], pixels=pixels, trackers=states)
        for s in range(2):
            one = alone[s].push_frame(t, frames[s][k])
            assert (batched[s].lat, batched[s].lon) == pytest.approx((one.lat, one.lon), abs=1e-9)


def test_the_radius_scale_puts_the_quantile_inside():
    rng = np.random.default_rng(0)
    spread = rng.uniform(0.5, 2.0, 2000)
    errors = spread * np.abs(rng.normal(0, 1.5, 2000))
    lost = np.zeros(2000, bool)
    scale = fit_radius_scale(errors, spread, lost, lost_radius_m=25.0)
    assert np.mean(errors <= scale * spread) == pytest.approx(0.68, abs=0.01)
    lost[:500] = True  # lost fixes report at least 25 m, which already covers them
    assert fit_radius_scale(errors, spread, lost, 25.0) < scale


def test_a_corrupt_ground_map_is_refused(tracked, tmp_path):
    import shutil

    from model_registry import Registry
    from strm.errors import ValidationFailed
    from strm.manifest import sha256_file, write_manifest

    _, _, bundle = tracked
    copy = tmp_path / "b"
    shutil.copytree(bundle, copy)
    buf = io.BytesIO()
    np.savez(buf, image=np.zeros((3, 3), np.uint8))
    (copy / "ground_map.npz").write_bytes(buf.getvalue())
    with pytest.raises(BundleError, match="ground_map.npz: sha256"):
        Runtime(copy)
    m = read_manifest(copy)
    write_manifest(copy, m.model_copy(update={"files": {**m.files, "ground_map.npz": sha256_file(copy / "ground_map.npz")}}))
    with pytest.raises(BundleError, match="ground map image must be uint8"):
        Runtime(copy)
    reg = Registry(tmp_path / "registry", durable=False)
    try:
        with pytest.raises(ValidationFailed) as info:
            reg.upload(copy)
        assert any("ground_map.npz" in r for r in info.value.reasons), info.value.reasons
        assert reg.list(include_retired=True) == []
    finally:
        reg.close()


def test_export_fits_the_radius_and_keeps_the_tracker_only_when_it_helps(tracked, tmp_path):
    import shutil

    from strm.tracker_builder import add_tracker

    _, data, bundle = tracked
    copy = tmp_path / "b"
    shutil.copytree(bundle, copy)
    spec = add_tracker(copy, data, exclude_drives=["drive_002"], calibration_drives=["drive_001"], force=False)
    cal = spec.calibration
    assert cal["drives"] == ["drive_001"] and cal["frames"] > 100
    assert cal["kept"] and cal["tracked_auc"] > cal["untracked_auc"]
    assert read_manifest(copy).tracker.radius_scale == spec.radius_scale != 1.0


@pytest.mark.parametrize("pitch_off_deg", [0.0, 0.25])
def test_a_frame_seen_from_a_pose_registers_at_that_pose_for_even_and_odd_strides(tracked, pitch_off_deg):
    """A frame made from the ground map through the camera (each pixel from its centre, as the renderer
    has it) correlates best at the pose it was made at, to the 5 cm of the search, for an even and an odd
    compared-pixel stride and for a pitch between the tracker's pitch bins: the value compared at a
    ground point is the pixel's that sees it, projected at the pose's own pitch. (Reading the pixel half
    a pixel off, as even strides once did, put the peak 0.45 m ahead and 0.3 m aside; rounding the pitch
    to its 0.5-degree bin put it 0.15 m ahead.)"""
    from strm.runtime.tracker import PITCH_BIN_DEG, Tracker

    _, _, bundle = tracked
    rt = Runtime(bundle)
    cam = rt.tracker.camera
    pitch, heading = float(cam.pitch_deg) + pitch_off_deg, 35.0
    assert abs((pitch - rt.tracker.pitch_range[0]) / PITCH_BIN_DEG % 1.0 - 0.5) < 0.45  # off the bins
    s = rt.ground_map.spec
    x, y = s.x0 + 0.5 * s.width * s.res_m, s.y0 - 0.5 * s.height * s.res_m  # the map's centre
    h = np.radians(heading)
    uu, vv = np.meshgrid(np.arange(cam.width) + 0.5, np.arange(cam.height) + 0.5)
    right, forward, valid = rt.tracker.geometry.ground_offsets(uu, vv, pitch)
    gx = x + np.nan_to_num(right) * np.cos(h) + np.nan_to_num(forward) * np.sin(h)
    gy = y - np.nan_to_num(right) * np.sin(h) + np.nan_to_num(forward) * np.cos(h)
    ground = np.where(valid, rt.ground_map.sample(gx.astype(np.float32), gy.astype(np.float32), 0), 0.0)
    frame = np.repeat(((ground - ground.min()) / (ground.max() - ground.min()))[None].astype(np.float32), 3, axis=0)
    shifts = np.arange(-0.6, 0.6001, 0.05)  # metres

    def peak(step: int) -> tuple[float, float]:
        tracker = Tracker(rt.tracker.settings.model_copy(update={"sample_step_px": step}), cam, rt.ground_map, None)
        values = tracker.frame_values(frame)
        found = []
        for ex, ey in ((np.sin(h), np.cos(h)), (np.cos(h), -np.sin(h))):  # along the heading, then across it
            poses = np.column_stack([x + shifts * ex, y + shifts * ey, np.full_like(shifts, heading),
                                     np.full_like(shifts, pitch)])
            found.append(float(shifts[int(np.argmax(tracker.scores(values, poses)))]))
        return found[0], found[1]

    even, odd = peak(2), peak(3)
    assert max(map(abs, even + odd)) <= 0.05 + 1e-9, (even, odd)
