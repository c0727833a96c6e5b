"""The course radius: a refined fix's radius from how far its stream's fixes stray from a steady course
(MapSettings.steady_radius_scale), in the runtime, the stored session and the export's fit."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pyproj import Geod

from registry_fixtures import CITY
from strm.bundle.manifest import MapSettings
from strm.export.map_builder import (
    SIMILARITY_SLOPES,
    STEADY_DECAYS,
    STEADY_PREFIX,
    attach_latent_map,
    fit_radius_scales,
)
from strm.runtime import Runtime, StreamLocalizer
from strm.runtime.latent_map import RADIUS_FLOOR_M, LatentMap, advanced, course_residual_m

GEOD = Geod(ellps="WGS84")
LAT0, LON0 = 48.2, 11.4


def _offset(lat: float, lon: float, east_m: float, north_m: float) -> tuple[float, float]:
    """(lat, lon) moved east_m, north_m along the ellipsoid: pyproj's geodesic, not the code under test."""
    dist, az = math.hypot(east_m, north_m), math.degrees(math.atan2(east_m, north_m))
    lon2, lat2, _ = GEOD.fwd(lon, lat, az, dist)
    return lat2, lon2


def _east_north(lat0: float, lon0: float, lat: float, lon: float) -> np.ndarray:
    az, _, dist = GEOD.inv(lon0, lat0, lon, lat)
    return dist * np.array([math.sin(math.radians(az)), math.cos(math.radians(az))])


def _residual(fixes: list[tuple[float, float, float]], i: int) -> float:
    """Metres from fix i to the constant-velocity prediction of the two before it, by geodesics."""
    (t0, la0, lo0), (t1, la1, lo1), (t, la, lo) = fixes[i - 2], fixes[i - 1], fixes[i]
    before, now = _east_north(la1, lo1, la0, lo0), _east_north(la1, lo1, la, lo)
    return float(np.hypot(*(now + before * (t - t1) / (t1 - t0))))


def test_a_steady_course_has_no_residual_and_a_step_aside_has_its_length():
    fixes = [(float(t), *_offset(LAT0, LON0, 0.0, 10.0 * t)) for t in range(3)]
    track = None
    for t, lat, lon in fixes[:2]:
        track = advanced(track, t, lat, lon, max_gap_s=3.0, decay=0.5)
    assert track is not None and math.isnan(track.wobble_ms)  # two fixes: no course yet
    assert course_residual_m(track, *fixes[2], max_gap_s=3.0) == pytest.approx(0.0, abs=0.01)
    aside = _offset(*fixes[2][1:], 3.0, 0.0)
    assert course_residual_m(track, 2.0, *aside, max_gap_s=3.0) == pytest.approx(3.0, abs=0.01)
    ahead = _offset(*fixes[2][1:], 0.0, -4.0)  # 4 m short of where 10 m/s puts it
    assert course_residual_m(track, 2.0, *ahead, max_gap_s=3.0) == pytest.approx(4.0, abs=0.01)
    # a later frame of the same course after twice the interval: still steady
    far = _offset(LAT0, LON0, 0.0, 30.0)
    assert course_residual_m(track, 3.0, *far, max_gap_s=3.0) == pytest.approx(0.0, abs=0.01)
    # unknown after a gap, and a frame from the past leaves the track as it was
    assert math.isnan(course_residual_m(track, 5.0, *fixes[2][1:], max_gap_s=3.0))
    assert advanced(track, 0.5, *fixes[2][1:], max_gap_s=3.0, decay=0.5) == track
    assert math.isnan(advanced(track, 5.0, *fixes[2][1:], max_gap_s=3.0, decay=0.5).wobble_ms)


def test_the_wobble_weighs_the_newest_residual_by_the_decay():
    lateral = [0.0, 0.0, 3.0, 0.0, 0.0]  # metres east of a 10 m/s northward course
    fixes = [(float(t), *_offset(LAT0, LON0, e, 10.0 * t)) for t, e in enumerate(lateral)]
    decay, ms, track = 0.3, math.nan, None
    for i, fix in enumerate(fixes):
        track = advanced(track, *fix, max_gap_s=3.0, decay=decay)
        if i >= 2:
            r = _residual(fixes, i)
            ms = r * r if math.isnan(ms) else decay * r * r + (1 - decay) * ms
            assert track.wobble_ms == pytest.approx(ms, rel=1e-4, abs=1e-6)
    assert math.sqrt(track.wobble_ms) > 1.0  # the step aside and back is remembered


def test_course_settings_are_a_model_of_their_own_and_finite():
    MapSettings(steady_radius_scale=2.0, steady_decay=0.3, steady_reads_spread=True)
    with pytest.raises(ValueError, match="radius model of its own"):
        MapSettings(steady_radius_scale=2.0, steady_decay=0.3, agree_speed_mps=8.0, jump_radius_scale=3.0)
    with pytest.raises(ValueError, match="radius model of its own"):
        MapSettings(steady_radius_scale=2.0, steady_decay=0.3, confident_similarity=0.9, unsure_radius_scale=3.0)
    MapSettings(steady_radius_scale=2.0, steady_decay=0.3, radius_similarity_slope=10.0)  # the course grown by the slope
    for bad in (float("nan"), float("inf"), 0.0, -1.0):
        with pytest.raises(ValueError):
            MapSettings(steady_radius_scale=bad, steady_decay=0.3)
    for text in ('{"steady_radius_scale": NaN, "steady_decay": 0.3}', '{"steady_radius_scale": 2.0, "steady_decay": 1e400}',
                 '{"steady_radius_scale": 2.0, "steady_decay": 1.5}'):
        with pytest.raises(ValueError):
            MapSettings.model_validate_json(text)


def _days(rng, per_day=600):
    day = np.repeat(np.arange(5), per_day)
    radii = rng.uniform(2.0, 6.0, day.size)  # hypot(spread, floor): says nothing of the error here
    similarity = np.clip(rng.normal(0.9, 0.02, day.size), -1.0, 1.0)
    return day, radii, similarity


@pytest.mark.parametrize("seed", [0, 3])
def test_the_course_radius_is_kept_where_the_error_follows_the_wobble_day_by_day(seed):
    rng = np.random.default_rng(seed)
    day, radii, similarity = _days(rng)
    # each day its own error level (weather), which its fixes' wobble shows and the spread does not
    level = np.array([0.7, 1.0, 1.5, 2.5, 4.0])[rng.permutation(5)][day]
    wobble = level[:, None] * rng.uniform(0.8, 1.25, (day.size, len(STEADY_DECAYS)))
    wobble[rng.uniform(size=day.size) < 0.05] = np.nan  # streams' first fixes
    errors = level * rng.rayleigh(1.0, day.size)
    fit = fit_radius_scales(errors, radii, similarity, day, wobble=wobble)
    assert fit.model.startswith(STEADY_PREFIX), fit.model
    params = MapSettings(**fit.scales)
    assert params.reads_course
    shares = list(fit.held_out_coverage.values())
    assert max(abs(s - 0.68) for s in shares) < 0.06, shares
    # as the runtime applies it: covers about 68 % of the pooled fixes
    from strm.runtime.latent_map import radius_scales

    spread = np.sqrt(radii ** 2 - RADIUS_FLOOR_M ** 2)
    scale = radius_scales(params, similarity, None, spread, wobble[:, STEADY_DECAYS.index(params.steady_decay)])
    assert np.mean(errors <= scale * radii) == pytest.approx(0.68, abs=0.04)


@pytest.mark.parametrize("seed", [1, 4])
def test_a_wobble_that_says_nothing_of_the_error_leaves_the_radius_to_the_frame(seed):
    rng = np.random.default_rng(seed)
    day, radii, similarity = _days(rng)
    errors = rng.uniform(0.0, 3.0, day.size) * radii
    wobble = rng.uniform(0.1, 30.0, (day.size, len(STEADY_DECAYS)))
    fit = fit_radius_scales(errors, radii, similarity, day, wobble=wobble)
    assert not fit.model.startswith(STEADY_PREFIX), fit.model
    assert fit.scales["steady_radius_scale"] is None
    tried = sum(name.startswith(STEADY_PREFIX) for name in fit.held_out_rms)
    assert tried == 2 * len(STEADY_DECAYS) * (1 + len(SIMILARITY_SLOPES))
    assert (fit.model, fit.scales) == (lambda f: (f.model, f.scales))(fit_radius_scales(errors, radii, similarity, day))


def _course_bundle(bundles, tmp_path):
    """A map of eight frames 5 m apart along a northward street and two on a look-alike street 400 m east."""
    rng = np.random.default_rng(21)
    frames = rng.integers(0, 256, (10, 32, 32, 3), dtype=np.uint8)
    places = [_offset(LAT0, LON0, 0.0, 5.0 * i) for i in range(8)] + [_offset(LAT0, LON0, 400.0, 0.0),
                                                                         _offset(LAT0, LON0, 400.0, 5.0)]
    lat, lon = np.array([p[0] for p in places]), np.array([p[1] for p in places])
    bundle = bundles.make("course", 1, CITY, dest=tmp_path / "course")
    mu = Runtime(bundle).encode_frames(list(frames))
    settings = MapSettings(k=1, min_gate_m=200_000.0, radius_scale=1.5, steady_radius_scale=2.0, steady_decay=0.5)
    attach_latent_map(bundle, LatentMap(mu, lat, lon, settings), {"drives": ["test"]})
    return bundle, frames, lat, lon


def test_a_stream_reports_the_scale_of_its_courses_wobble(bundles, tmp_path):
    bundle, frames, lat, lon = _course_bundle(bundles, tmp_path)
    rt = Runtime(bundle)
    dt = rt.frame_interval_s
    loc = StreamLocalizer(rt)
    # along the street, a lookup on the look-alike street, back, on; then a gap of five intervals
    plan = [(0, 0), (1, 1), (2, 2), (3, 3), (4, 8), (5, 5), (6, 6), (7, 7), (12, 7)]
    served, reported, ms = [], [], math.nan
    for n, (step, j) in enumerate(plan):
        t = step * dt
        fix = loc.push_frame(t, frames[j])
        assert (fix.lat, fix.lon) == pytest.approx((lat[j], lon[j]), abs=1e-9)
        served.append((t, fix.lat, fix.lon))
        known = n >= 2 and served[-1][0] - served[-2][0] <= 3 * dt and served[-2][0] - served[-3][0] <= 3 * dt
        if known:
            r = _residual(served, n)
            ms = r * r if math.isnan(ms) else 0.5 * r * r + 0.5 * ms
            want = 2.0 * math.hypot(RADIUS_FLOOR_M, math.sqrt(ms))
        else:
            ms = math.nan
            spread = rt.latent_map.search(rt.encode_frames([frames[j]])[0], lat[j], lon[j], 200_000.0).spread_m
            want = 1.5 * math.hypot(spread, RADIUS_FLOOR_M)
        assert fix.h_acc_m == pytest.approx(want, rel=1e-3), (n, fix.h_acc_m, want)
        reported.append(fix.h_acc_m)
    # the steady fixes report the floor; the jump to the look-alike street and back, hundreds of metres
    assert max(reported[2:4]) < 1.0 and min(reported[4:6]) > 100.0


def test_a_batch_holding_two_frames_of_a_stream_reads_its_course_as_one_at_a_time(bundles, tmp_path):
    from strm.runtime.stream import fixes_for_windows, followed_track, new_buffer

    bundle, frames, lat, lon = _course_bundle(bundles, tmp_path)
    rt = Runtime(bundle)
    dt = rt.frame_interval_s
    plan = {"A": [0, 1, 2, 8, 4, 5], "B": [7, 6, 5, 4, 3, 2]}
    batches = [[("A", 0), ("B", 0), ("A", 1)], [("B", 1), ("A", 2), ("B", 2), ("A", 3)],
               [("A", 4), ("B", 3), ("B", 4), ("A", 5), ("B", 5)]]
    alone = {}
    for s, js in plan.items():
        loc = StreamLocalizer(rt)
        alone[s] = [loc.push_frame(i * dt, frames[j]) for i, j in enumerate(js)]
    buffers = {s: new_buffer(rt) for s in plan}
    tracks: dict = {s: None for s in plan}
    for batch in batches:
        windows, times = [], []
        for s, i in batch:
            buffers[s].add(i * dt, rt.encode_frames([frames[plan[s][i]]])[0])
            windows.append(buffers[s].window_at(i * dt))
            times.append(i * dt)
        fixes = fixes_for_windows(rt, times, windows, buffers=[buffers[s] for s, _ in batch],
                                  previous=[tracks[s] for s, _ in batch])
        for (s, i), fix in zip(batch, fixes):
            want = alone[s][i]
            assert (fix.lat, fix.lon, fix.h_acc_m) == pytest.approx((want.lat, want.lon, want.h_acc_m), abs=1e-9)
            tracks[s] = followed_track(rt, tracks[s], fix)  # as the service keeps state.map_track
    assert len({round(f.h_acc_m, 6) for f in alone["A"]}) >= 3  # the radius did follow the course


@pytest.mark.parametrize("seed", [2, 5])
def test_the_course_grown_by_the_similarity_covers_a_look_alike_day_the_course_alone_misses(seed):
    """Four days whose error follows their wobble and one (a hazy day on look-alike streets) whose
    lookups continue along the route: it wobbles little, but its matches look less alike."""
    rng = np.random.default_rng(seed)
    day, radii, similarity = _days(rng)
    level = np.array([0.7, 1.0, 1.5, 2.5, 1.2])[day]
    wobble = level[:, None] * rng.uniform(0.8, 1.25, (day.size, len(STEADY_DECAYS)))
    errors = level * rng.rayleigh(1.0, day.size)
    hazy = day == 4
    similarity[hazy] = np.clip(rng.normal(0.75, 0.02, hazy.sum()), -1.0, 1.0)
    errors[hazy] *= 20.0  # tens of metres off, wobbling as little as the rest
    fit = fit_radius_scales(errors, radii, similarity, day, wobble=wobble)
    course_alone = [n for n in fit.held_out_rms if n.startswith(STEADY_PREFIX) and "growing" not in n]
    assert fit.model.startswith(STEADY_PREFIX) and "growing" in fit.model, fit.model
    assert fit.held_out_rms[fit.model] < min(fit.held_out_rms[n] for n in course_alone) - 0.05
    params = MapSettings(**fit.scales)
    assert params.reads_course and params.radius_similarity_slope in SIMILARITY_SLOPES
    # as the runtime applies it, computed here from the manifest's words: the course's scale x the
    # growth, so the hazy day's radius is its wobble's scale times exp(slope x (1 - similarity))
    from strm.runtime.latent_map import radius_scales

    spread = np.sqrt(radii ** 2 - RADIUS_FLOOR_M ** 2)
    w = wobble[:, STEADY_DECAYS.index(params.steady_decay)]
    base = np.hypot(RADIUS_FLOOR_M, w)
    if params.steady_reads_spread:
        base = np.hypot(base, spread)
    expected = params.steady_radius_scale * base * np.exp(params.radius_similarity_slope * (1.0 - similarity))
    reported = radius_scales(params, similarity, None, spread, w) * radii
    np.testing.assert_allclose(reported, expected, rtol=1e-9)
    assert np.mean(errors[hazy] <= reported[hazy]) > 0.4
