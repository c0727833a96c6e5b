"""The tracker: a particle filter registering frames against the region's own image, on a
world rendered from a real orthophoto (a crop of Autzen) by the simulator's own camera, with what
a real flight adds (tracker_fixtures). The STRM here is untrained, so whatever localises comes
from the global search, the latent map's proposals and the ground map."""

from __future__ import annotations

import io

import numpy as np
import pytest

from strm.bundle.errors import BundleError
from strm.bundle.manifest import read_manifest
from strm.evaluation.evaluate import stream_drive
from strm.export.tracker_builder import fit_radius_scale
from strm.runtime import Runtime, StreamLocalizer
from strm.runtime.stream import fixes_for_windows, new_buffer
from strm.runtime.tracker import TrackerState


def test_the_tracker_localises_another_day_to_a_metre_or_two(tracked):
    """Another day, seen by a camera other than the one the bundle assumes: its mount rolled and turned
    off the direction of travel, its altitude off camera.json's height, over relief, against a map
    that is another year's survey shifted a metre."""
    import json

    world, _, bundle = tracked
    rt = Runtime(bundle)
    assert rt.tracker is not None and rt.latent_map.heading is not None and rt.terrain is not None
    truth = json.loads((world / "world.json").read_text())["drives"][2]["truth"]
    low, high = truth["height_above_ground_m"]
    assert abs(truth["mount_yaw_deg"]) > 5 and high - low > 3.0  # camera.json says 25 m and looking ahead
    assert rt.tracker.camera.roll_deg == 0.0 and rt.tracker.camera.yaw_offset_deg == 0.0
    result = stream_drive(rt, world / "drives" / "drive_002", n_samples=0)
    served = result.error_m[result.scored]
    untracked = result.untracked.error_m[result.scored]
    assert len(served) > 50
    assert np.median(served) < 2.0 and np.percentile(served, 75) < 4.0
    # The proposals alone (latent map, untrained head) are far worse than the registration.
    assert np.median(untracked) > 2 * np.median(served)


def test_a_cold_start_is_lost_until_found_and_its_radius_holds_the_truth(tracked):
    """From a cold start the fixes say they are lost until the filter has followed a few frames, and
    while lost their radius covers the truth; once found, the fixes are where the drive is."""
    world, _, bundle = tracked
    rt = Runtime(bundle)
    result = stream_drive(rt, world / "drives" / "drive_001", n_samples=0)
    lost, ok = result.lost, result.scored
    assert lost[0] and not lost.all()
    first_found = int(np.flatnonzero(~lost)[0])
    assert first_found <= 10  # found within ten frames, ten seconds at one a second
    assert np.all(result.error_m[ok & lost] <= result.reported_m[ok & lost])
    assert np.median(result.error_m[ok & ~lost]) < 2.0


@pytest.mark.slow  # a simulated flight, tracked
def test_a_fast_flight_is_tracked(tmp_path):
    """20-25 m/s (a car on a highway, a drone in transit), frames a second apart: each moves more than
    the view's depth between frames, and the filter follows by the capture times, not a speed prior."""
    from strm.data.dataset import open_dataset
    from strm.export.testing import make_tiny_bundle
    from strm.export.tracker_builder import add_tracker
    from strm_cli.main import main as cli
    from tracker_fixtures import simulate_crop_world

    world = simulate_crop_world(tmp_path / "w", 1, 5, 90, 200, 50, "--speed-mps", "20,25", "--fps", "1",
                                "--no-traffic")
    data = tmp_path / "ds.h5"
    assert cli(["dataset", "build", str(world / "region"), str(world / "drives" / "drive_000"), "--out", str(data),
                "--fpp-size", "64", "--gmp-size", "32", "--quiet"]) == 0
    with open_dataset(data) as ds:
        box = tuple(ds.info.norm_bbox)
    bundle = make_tiny_bundle(tmp_path / "b", name="fast", norm_bbox=box, region_bbox=box, fpp_size=(64, 64))
    add_tracker(bundle, data)
    result = stream_drive(Runtime(bundle), world / "drives" / "drive_000", n_samples=0)
    ok = result.scored
    steps = np.diff(result.t)
    assert np.median(steps) == pytest.approx(1.0, abs=0.1)
    assert ok.sum() > 40 and np.median(result.error_m[ok]) < 2.0 and np.percentile(result.error_m[ok], 80) < 4.0


@pytest.mark.parametrize("odometry", [False, True])
def test_a_stored_tracker_resumes_exactly(tracked, tmp_path, odometry):
    world, _, bundle = tracked
    if odometry:  # the state then also holds the last frame's road, top-down
        import shutil

        from strm.bundle.manifest import write_manifest

        shutil.copytree(bundle, tmp_path / "bundle")
        bundle = tmp_path / "bundle"
        m = read_manifest(bundle)
        write_manifest(bundle, m.model_copy(update={"tracker": m.tracker.model_copy(update={"odometry_gain": 25.0})}))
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
    assert (first.tracker_state.view is not None) == odometry
    blob = first.tracker_state.to_bytes()
    # 500 particles of 4 float32 and 5 float16 fields, and the road view as float16 (issue 33: 16 KB without it)
    assert len(blob) <= (24_000 if odometry else 16_384)
    resumed = StreamLocalizer(rt, buffer=first.buffer, seed=0)
    resumed.tracker_state = TrackerState.from_bytes(blob)
    for t, f, want in zip(times[12:], frames[12:], expected[12:]):
        got = resumed.push_frame(float(t), f)
        assert (got.lat, got.lon, got.h_acc_m) == pytest.approx((want.lat, want.lon, want.h_acc_m), abs=1e-7)
    with pytest.raises(ValueError, match="TrackerState"):
        TrackerState.from_bytes(blob[:-4])


def test_a_lost_fix_reaches_as_far_as_the_particles_it_was_drawn_from(tracked, monkeypatch):
    """A lost fix's reach is the weighted quantile of the particles that made it, with their own
    weights: read before they are resampled for the next frame (the resampled particles, paired with
    the weights of the ones they replaced, would say anything)."""
    import strm.runtime.tracker as tracker_module
    from strm.data.drive import iter_frames, load_drive

    world, _, bundle = tracked
    rt = Runtime(bundle)
    drive = load_drive(world / "drives" / "drive_001")
    idx = np.arange(0, 3 * 5, 5)
    frames = [rgb for _, rgb in iter_frames(drive.video, idx)]
    calls: list[tuple[str, np.ndarray]] = []
    quantile, resample = tracker_module._weighted_quantile, tracker_module.Tracker._resample

    def recorded_quantile(values, w, q):
        calls.append(("quantile", np.asarray(w).copy()))
        return quantile(values, w, q)

    def recorded_resample(self, P, w, rng):
        calls.append(("resample", np.asarray(w).copy()))
        return resample(self, P, w, rng)

    monkeypatch.setattr(tracker_module, "_weighted_quantile", recorded_quantile)
    monkeypatch.setattr(tracker_module.Tracker, "_resample", recorded_resample)
    loc = StreamLocalizer(rt, seed=3)
    for t, f in zip(drive.frame_times[idx], frames):
        calls.clear()
        fix = loc.push_frame(float(t), f)
        if fix.lost and any(name == "resample" for name, _ in calls):
            break
    else:
        pytest.fail("a cold start resamples while lost")
    names = [name for name, _ in calls]
    assert names.index("quantile") < names.index("resample")
    assert np.array_equal(calls[names.index("quantile")][1], calls[names.index("resample")][1])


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


def test_a_batch_with_two_frames_of_one_stream_tracks_them_in_order_beside_another_stream(tracked):
    """fixes_for_windows puts a stream's second frame of the batch in a later round of tracker updates
    than its first (the service's micro-batches hold such); each stream comes out as alone."""
    world, _, bundle = tracked
    rt = Runtime(bundle)
    from strm.data.drive import iter_frames, load_drive

    idx = np.arange(0, 5 * 12, 5)
    frames = [[rgb for _, rgb in iter_frames(load_drive(world / "drives" / name).video, idx)]
              for name in ("drive_001", "drive_002")]
    alone = [StreamLocalizer(rt, seed=s) for s in (1, 2)]
    buffers = [new_buffer(rt) for _ in range(2)]
    states = [rt.tracker.new_state(1), rt.tracker.new_state(2)]
    last: list = [None, None]
    for k in range(0, len(idx) - 1, 2):
        # stream 0: frames k and k + 1; stream 1: frame k, between them
        rows = [(0, k), (1, k), (0, k + 1)]
        times = [1000.0 + f for _, f in rows]
        pixels = rt.preprocess([frames[s][f] for s, f in rows])
        for (s, _), t, mu in zip(rows, times, rt.encode(pixels)):
            buffers[s].add(t, mu)
        batched = fixes_for_windows(rt, times, [buffers[s].window_at(t) for (s, _), t in zip(rows, times)],
                                    pixels=pixels, trackers=[states[s] for s, _ in rows],
                                    buffers=[buffers[s] for s, _ in rows], previous=[last[s] for s, _ in rows])
        for (s, f), t, got in zip(rows, times, batched):
            one = alone[s].push_frame(t, frames[s][f])
            assert (got.lat, got.lon, got.h_acc_m) == pytest.approx((one.lat, one.lon, one.h_acc_m), abs=1e-9)
            last[s] = (got.t, got.lat, got.lon)


def test_streams_updated_side_by_side_are_each_updated_alone(tracked):
    """Tracker.update_many over three streams (other drives, seeds, one with a prior, one starting late)
    scores all their poses together; each stream's fixes and filter come out as from its own updates."""
    from strm.data.drive import iter_frames, load_drive
    from strm.runtime.tracker import Prior, TrackerFrame

    world, _, bundle = tracked
    rt = Runtime(bundle)
    tr = rt.tracker
    idx = np.arange(0, 5 * 10, 5)
    frames = [[rt.preprocess([rgb])[0] for _, rgb in iter_frames(load_drive(world / "drives" / name).video, idx)]
              for name in ("drive_000", "drive_001", "drive_002")]
    prior = Prior(tr.ground_map.spec.centre_lat, tr.ground_map.spec.centre_lon, 80.0)  # the map's middle, roughly
    together = [tr.new_state(s) for s in (4, 5, 6)]
    alone = [tr.new_state(s) for s in (4, 5, 6)]
    for k in range(len(idx)):
        t = 2000.0 + k
        live = [s for s in range(3) if s != 2 or k >= 3]
        batched = tr.update_many([TrackerFrame(together[s], t, frames[s][k], prior=prior if s == 1 else None)
                                  for s in live])
        for s, got in zip(live, batched):
            want = tr.update(alone[s], t, frames[s][k], prior=prior if s == 1 else None)
            assert got == want
            assert np.array_equal(together[s].particles, alone[s].particles)
            assert np.array_equal(together[s].logw, alone[s].logw)
    assert sum(not s.lost for s in together) >= 1  # something was found: the batches did real work
    with pytest.raises(ValueError, match="twice"):
        tr.update_many([TrackerFrame(together[0], 3000.0, frames[0][0]), TrackerFrame(together[0], 3001.0, frames[0][1])])


def test_a_state_is_stored_compactly_and_read_back_as_kept_and_an_older_one_still_reads():
    import json
    import struct

    rng = np.random.default_rng(0)
    P = np.column_stack([rng.uniform(-300, 300, (500, 2)), rng.uniform(0, 360, 500), rng.uniform(30, 50, 500),
                         rng.uniform(-6, 6, 500), rng.uniform(20, 140, 500), rng.normal(0, 8, (500, 2))])
    logw = np.log(rng.dirichlet(np.ones(500)))
    state = TrackerState(seed=3, steps=9, t=12.5, lost=False, estimate=(1.0, 2.0, 3.0),
                         recent=rng.normal(0, 50, (16, 3)).astype(np.float32))
    state.keep(P, logw)
    # Rounded as stored: position and altitude to float32's centimetres and better, attitude and speed to float16's.
    assert np.abs(state.particles[:, :3] - P[:, :3]).max() < 1e-3 and np.abs(state.particles[:, 5] - P[:, 5]).max() < 1e-4
    assert np.abs(state.particles[:, [3, 4, 6, 7]] - P[:, [3, 4, 6, 7]]).max() < 0.02
    assert np.abs(np.exp(state.logw) - np.exp(logw)).max() < 1e-4
    blob = state.to_bytes()
    assert len(blob) <= 16_384
    back = TrackerState.from_bytes(blob)
    assert np.array_equal(back.particles, state.particles) and np.array_equal(back.logw, state.logw)
    assert np.array_equal(back.recent, state.recent) and back.estimate == state.estimate and not back.lost
    # A session stored before the compact format (every field float32) reads as it was.
    meta = json.loads(blob[12:12 + struct.unpack_from("<I", blob, 8)[0]])
    body = P.astype("<f4").tobytes() + logw.astype("<f4").tobytes() + state.recent.astype("<f4").tobytes()
    header = json.dumps(meta).encode()
    old = TrackerState.from_bytes(b"STRMTK2\n" + struct.pack("<I", len(header)) + header + body)
    assert np.array_equal(old.particles, P.astype(np.float32)) and np.array_equal(old.logw, logw.astype(np.float32))
    assert np.array_equal(old.recent, state.recent) and old.steps == 9
    with pytest.raises(ValueError, match="TrackerState"):
        TrackerState.from_bytes(b"STRMTK2\n" + struct.pack("<I", len(header)) + header + body[:-2])


def test_the_filter_spends_less_only_while_found_following_and_fitting_as_it_has_been():
    from strm.bundle.manifest import CameraModel, GroundMapSpec, TrackerSettings
    from strm.runtime.ground_map import GroundMap
    from strm.runtime.tracker import Tracker

    spec = GroundMapSpec(centre_lat=44.0, centre_lon=-123.0, res_m=0.5, x0=-50.0, y0=50.0, width=200, height=200)
    ground_map = GroundMap(np.random.default_rng(0).integers(0, 256, (200, 200), dtype=np.uint8), spec)
    camera = CameraModel(width=32, height=32, hfov_deg=80.0, height_m=25.0, pitch_deg=40.0)
    tracker = Tracker(TrackerSettings(found_after=3, global_search=False), camera, ground_map, None)
    well = TrackerState(lost=False, streak=3, typical_score=0.5, score=0.46)
    assert tracker.tracking_well(well)
    for change in ({"lost": True}, {"streak": 2}, {"score": 0.44}, {"typical_score": 0.0}):
        assert not tracker.tracking_well(TrackerState(**{**dict(lost=False, streak=3, typical_score=0.5, score=0.46),
                                                         **change})), change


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
    from model_registry.errors import ValidationFailed
    from strm.bundle.manifest import sha256_file, write_manifest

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

    from strm.export.tracker_builder import add_tracker

    _, data, bundle = tracked
    copy = tmp_path / "b"
    shutil.copytree(bundle, copy)
    spec = add_tracker(copy, data, exclude_drives=["drive_002"], calibration_drives=["drive_001"], force=False)
    cal = spec.calibration
    assert cal["drives"] == ["drive_001"] and cal["frames"] > 100
    assert cal["kept"] and cal["tracked_auc"] > cal["untracked_auc"]
    assert read_manifest(copy).tracker.radius_scale == spec.radius_scale != 1.0


@pytest.mark.parametrize("lens, roll_deg, relief_m", [((0.0, 0.0, 0.0, 0.0, 0.0), 0.0, 0.0),
                                                     ((-0.12, 0.03, 0.0005, -0.0005, 0.0), 3.0, 8.0)])
@pytest.mark.slow  # simulated frames
def test_a_frame_the_simulator_renders_registers_at_its_true_pose(tmp_path, lens, roll_deg, relief_m):
    """A frame rendered by the simulator's own camera (strm.sim.raycast: its own lens model, attitude
    and ray casting against the terrain; never strm.runtime.camera) correlates best, in each of the six
    pose dimensions, at the pose it was rendered from: for a flat world seen through a pinhole, and for
    rolling terrain (its DEM given to the tracker in another CRS) through a distorting, rolled lens."""
    import dataclasses

    from strm.bundle.manifest import CameraModel, TrackerSettings
    from strm.export.tracker_builder import build_ground_map, build_terrain
    from strm.runtime.tracker import ALT, DIMS, HEADING, PITCH, ROLL, Tracker, X, Y
    from strm.sim.aerial import AerialDay, AerialRenderer
    from strm.sim.ortho import write_region
    from strm.sim.ortho_region import load_ortho
    from strm.sim.raycast import Lens, Terrain
    from strm.sim.terrain import procedural_terrain, write_dem
    from tracker_fixtures import FIXTURE

    region = load_ortho(FIXTURE, None, 120.0, 80.0)
    write_region(region, 60.0, tmp_path)
    ground_map = build_ground_map(tmp_path)
    terrain, heights = Terrain.flat(), None
    if relief_m:
        terrain = procedural_terrain(region, relief_m, np.random.default_rng(1))
        write_dem(tmp_path / "dem.tif", terrain, region, 1.0, 0.0, np.random.default_rng(2))
        heights = build_terrain(tmp_path / "dem.tif", ground_map.spec)
    day = AerialDay.random(np.random.default_rng(0))
    plain = dataclasses.replace(day, cloud_cover=0.0, noise_sigma=0.0, blur_sigma_px=0.0, visibility_m=1e9)
    coefficients = dict(zip(("k1", "k2", "p1", "p2", "k3"), lens))
    renderer = AerialRenderer(region.rgb, region.res_m, region.top_left_m, Lens.from_fov(64, 64, 90.0, **coefficients),
                              plain, None, np.random.default_rng(0), terrain)
    camera = CameraModel(width=64, height=64, hfov_deg=90, height_m=25, pitch_deg=40, attitude_error_deg=5,
                         height_error_m=5, **coefficients)
    tracker = Tracker(TrackerSettings(), camera, ground_map, None, heights)
    for x, y, yaw, pitch in [(60.0, 50.0, 30.0, 41.0), (45.0, 75.0, 200.0, 37.5)]:
        z = float(terrain.height(x, y)) + 26.0
        frame = renderer.render(x, y, z, yaw, pitch, roll_deg, 0.0)
        values = tracker.frame_values(tracker.frame_grey(np.moveaxis(frame.astype(np.float32) / 255, -1, 0)))
        lat, lon = region.to_latlon(x, y)
        pose = np.zeros((1, DIMS))
        pose[0, :2] = ground_map.local.to_xy(np.array([float(lat)]), np.array([float(lon)]))[0]
        pose[0, HEADING], pose[0, PITCH], pose[0, ROLL], pose[0, ALT] = float(region.true_heading(yaw)), pitch, roll_deg, z
        # To a decimetre and a few tenths of a degree: about what a 64-pixel frame resolves at 30 m.
        for dim, span, tolerance in ((X, 1.0, 0.15), (Y, 1.0, 0.15), (HEADING, 2.0, 0.4), (PITCH, 2.0, 0.4),
                                     (ROLL, 2.0, 0.4), (ALT, 2.0, 0.3)):
            offsets = np.linspace(-span, span, 41)
            poses = np.repeat(pose, len(offsets), axis=0)
            poses[:, dim] += offsets
            peak = float(offsets[int(np.argmax(tracker.scores(values, poses)))])
            assert abs(peak) <= tolerance + 1e-9, (dim, peak)


def test_the_tracker_profiles_tried_follow_the_cameras_height():
    from strm.bundle.manifest import CameraModel
    from strm.export.tracker_builder import TRACKER_PROFILES, tracker_profiles

    car = CameraModel(width=64, height=64, hfov_deg=90.0, height_m=1.5, pitch_deg=0.0)
    drone = CameraModel(width=64, height=64, hfov_deg=90.0, height_m=25.0, pitch_deg=40.0)
    assert tracker_profiles("auto", car) == ["aerial", "street"] and tracker_profiles("auto", drone) == ["aerial"]
    assert tracker_profiles("street", drone) == ["street"]  # named, it wins over the height
    assert TRACKER_PROFILES["street"]["global_search"] is False and TRACKER_PROFILES["street"]["max_range_m"] < 60.0
    with pytest.raises(ValueError, match="unknown tracker profile"):
        tracker_profiles("underwater", car)


def test_a_map_with_a_similarity_index_proposes_what_a_scan_proposes(tracked, monkeypatch):
    """A map big enough for a similarity index hands the tracker's proposals to it instead of a
    frame's similarity to every mapped frame; here every list of the index is read, so the stream
    must come out as it does from the scan."""
    import strm.runtime.latent_map as latent_map
    from strm.data.drive import iter_frames, load_drive
    from strm.runtime.similarity_index import PROBES

    world, _, bundle = tracked
    scanned = Runtime(bundle)
    monkeypatch.setattr(latent_map, "INDEX_MIN_FRAMES", 0)
    indexed = Runtime(bundle)
    assert scanned.latent_map.similarity_index is None and scanned.tracker.needs_similarities
    assert indexed.latent_map.similarity_index is not None and indexed.latent_map.similarity_index.lists <= PROBES
    assert indexed.tracker.latent_map is indexed.latent_map and not indexed.tracker.needs_similarities
    drive = load_drive(world / "drives" / "drive_002")
    a, b = StreamLocalizer(scanned, seed=3), StreamLocalizer(indexed, seed=3)
    for k, (_, rgb) in enumerate(iter_frames(drive.video, np.arange(0, 60, 5))):
        one, other = a.push_frame(1000.0 + k, rgb), b.push_frame(1000.0 + k, rgb)
        assert (other.lat, other.lon, other.h_acc_m) == pytest.approx((one.lat, one.lon, one.h_acc_m), abs=1e-9)
