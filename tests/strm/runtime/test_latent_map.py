"""The latent map: retrieval near the head's fix, its file in a bundle, and its use in a stream."""

from __future__ import annotations

import io
import json
from typing import Any

import numpy as np
import pytest

from model_registry import Registry
from model_registry.errors import ValidationFailed
from registry_fixtures import CITY
from strm.bundle.errors import BundleError
from strm.bundle.manifest import MANIFEST_NAME, MapSettings, read_manifest
from strm.export.map_builder import attach_latent_map
from strm.runtime import Runtime, StreamLocalizer
from strm.runtime.geo import geodesic_distance_m
from strm.runtime.latent_map import RADIUS_FLOOR_M, LatentMap

LAT0, LON0 = 48.2, 16.37
M_PER_DEG_LAT = 111_200.0  # near enough at 48 degrees for test geometry


def _along_north(metres) -> tuple[np.ndarray, np.ndarray]:
    metres = np.asarray(metres, float)
    return LAT0 + metres / M_PER_DEG_LAT, np.full(len(metres), LON0)


def _unit(v) -> np.ndarray:
    v = np.asarray(v, np.float32)
    return v / np.linalg.norm(v)


# ----------------------------------------------------------------------------- queries


def test_nearest_answers_the_most_similar_frame_anywhere():
    rng = np.random.default_rng(0)
    desc = rng.standard_normal((50, 16)).astype(np.float32)
    lat, lon = _along_north(np.arange(50) * 3.0)
    m = LatentMap(desc, lat, lon)
    for j in (0, 17, 49):
        match = m.nearest(desc[j] * 5.0 + 0.01 * rng.standard_normal(16))  # scale does not matter: cosine
        assert (match.lat, match.lon) == pytest.approx((lat[j], lon[j]), abs=1e-9)
        assert match.similarity > 0.99 and match.candidates == 50


def test_the_gate_keeps_a_look_alike_place_elsewhere_out():
    # Two places 100 m apart look the same; the head's fix says which one we are at.
    look = _unit([1, 0, 0, 0])
    other = _unit([0, 1, 0, 0])
    desc = np.stack([look, other, look, other])
    lat, lon = _along_north([0.0, 2.0, 100.0, 102.0])
    m = LatentMap(desc, lat, lon, MapSettings(k=1, min_gate_m=10.0))
    near_far = m.refine(look, *_along_north([98.0]), head_radius_m=1.0)
    near_start = m.refine(look, *_along_north([1.5]), head_radius_m=1.0)
    assert near_far.lat == pytest.approx(lat[2]) and near_start.lat == pytest.approx(lat[0])
    # Nothing mapped within the gate: the head's fix stands.
    assert m.refine(look, *_along_north([50.0]), head_radius_m=1.0) is None
    # The gate grows with the head's reported radius: 3 x 20 m reaches the frame 48 m away.
    assert m.refine(look, *_along_north([50.0]), head_radius_m=20.0) is not None


def test_a_map_that_does_not_refine_still_ranks_for_the_tracker():
    desc = np.stack([_unit([1, 0, 0]), _unit([0, 1, 0]), _unit([0, 0, 1])])
    lat, lon = _along_north([0.0, 10.0, 20.0])
    m = LatentMap(desc, lat, lon, MapSettings(refine=False, min_gate_m=100.0), heading=np.array([0.0, 90.0, 180.0]))
    assert m.refine(_unit([0, 1, 0]), lat[0], lon[0], 5.0) is None
    assert list(m.ranked(_unit([0, 1, 0.1]), 2)) == [1, 2]


def test_calibration_turns_refining_off_where_the_map_is_worse_than_the_head():
    from strm.export.map_builder import HeadTrack, calibrate

    rng = np.random.default_rng(3)
    true_lat, true_lon = _along_north(np.arange(40) * 5.0)
    queries = rng.standard_normal((40, 8)).astype(np.float32)
    # The head is exact; the map holds other frames whose look says nothing about their place.
    exact = HeadTrack(queries, true_lat, true_lon, np.full(40, 2.0), true_lat, true_lon)
    noise = LatentMap(rng.standard_normal((200, 8)), *_along_north(rng.uniform(0, 200, 200)), MapSettings(min_gate_m=30.0))
    params, report = calibrate([(exact, noise)])
    assert not params.refine and report["refined_median_m"] > report["head_median_m"] == 0.0
    # A map that knows every place (its frames are the queries) refines a head 8 m off.
    off_lat, off_lon = _along_north(np.arange(40) * 5.0 + 8.0)
    off = HeadTrack(queries, off_lat, off_lon, np.full(40, 5.0), true_lat, true_lon)
    params, report = calibrate([(off, LatentMap(queries, true_lat, true_lon, MapSettings()))])
    assert params.refine and report["refined_median_m"] < 1.0 < report["head_median_m"]
    assert not calibrate([(off, LatentMap(queries, true_lat, true_lon, MapSettings()))], refine=False)[0].refine


def test_k_matches_are_softmax_averaged_by_similarity():
    desc = np.stack([_unit([1, 0]), _unit([1, 0]), _unit([0, 1])])
    lat, lon = _along_north([0.0, 2.0, 1.0])
    equal = LatentMap(desc, lat, lon, MapSettings(k=2, temperature=0.02, min_gate_m=50.0))
    fix = equal.refine(_unit([1, 0]), lat[0], lon[0], 1.0)
    assert geodesic_distance_m(fix.lat, fix.lon, *_along_north([1.0])) < 0.01  # halfway between the two

    desc = np.stack([_unit([1, 0]), _unit([1, 0.3]), _unit([0, 1])])
    sharp = LatentMap(desc, lat, lon, MapSettings(k=2, temperature=0.001, min_gate_m=50.0))
    fix = sharp.refine(_unit([1, 0]), lat[0], lon[0], 1.0)
    assert geodesic_distance_m(fix.lat, fix.lon, lat[0], lon[0]) < 0.01  # the clearly better match wins


def test_reported_radius_grows_with_how_far_apart_the_look_alikes_lie():
    rng = np.random.default_rng(3)
    base = _unit(rng.standard_normal(8))
    near = np.stack([_unit(base + 0.01 * rng.standard_normal(8)) for _ in range(8)])
    tight = LatentMap(near, *_along_north(np.linspace(0, 0.5, 8)), MapSettings(k=1, min_gate_m=100.0, radius_scale=2.0))
    loose = LatentMap(near, *_along_north(np.linspace(0, 20, 8)), MapSettings(k=1, min_gate_m=100.0, radius_scale=2.0))
    r_tight = tight.refine(base, *_along_north([0.2]), 1.0).h_acc_m
    r_loose = loose.refine(base, *_along_north([10.0]), 1.0).h_acc_m
    assert r_tight >= 2.0 * RADIUS_FLOOR_M and r_loose > 10 * r_tight


# ----------------------------------------------------------------------------- the file


def test_save_and_load_round_trip_in_float16(tmp_path):
    rng = np.random.default_rng(1)
    desc = rng.standard_normal((30, 12)).astype(np.float32)
    lat, lon = _along_north(np.arange(30.0))
    path = LatentMap(desc, lat, lon).save(tmp_path / "m.npz")
    back = LatentMap.load(path, latent_dim=12, frames=30)
    np.testing.assert_allclose(back.descriptors, desc / np.linalg.norm(desc, axis=1, keepdims=True), atol=2e-3)
    np.testing.assert_array_equal(back.lat, lat)
    assert back.nearest(desc[7]).lat == lat[7]


def _npz(path, **arrays) -> None:
    with open(path, "wb") as fh:
        np.savez(fh, **arrays)


@pytest.mark.parametrize("case,words", [
    ("wrong_dim", "latent_dim is 12"),
    ("extra_array", "found ['descriptors', 'evil', 'lat', 'lon']"),
    ("pickled", "not a readable latent map"),
    ("not_zip", "not a readable latent map"),
    ("count", "the manifest says 31"),
    ("nan", "must be finite"),
])
def test_a_bad_map_file_is_refused_with_the_reason(tmp_path, case, words):
    path = tmp_path / "m.npz"
    desc = np.ones((30, 12), np.float16)
    lat, lon = _along_north(np.arange(30.0))
    if case == "wrong_dim":
        _npz(path, descriptors=np.ones((30, 8), np.float16), lat=lat, lon=lon)
    elif case == "extra_array":
        _npz(path, descriptors=desc, lat=lat, lon=lon, evil=np.zeros(1))
    elif case == "pickled":
        _npz(path, descriptors=np.array([{"x": 1}] * 30, dtype=object), lat=lat, lon=lon)
    elif case == "not_zip":
        path.write_bytes(b"this is no zip archive")
    elif case == "nan":
        _npz(path, descriptors=desc, lat=np.where(np.arange(30) == 3, np.nan, lat), lon=lon)
    else:
        _npz(path, descriptors=desc, lat=lat, lon=lon)
    with pytest.raises(BundleError) as info:
        LatentMap.load(path, latent_dim=12, frames=31 if case == "count" else 30)
    assert words in str(info.value) and str(path) in str(info.value)


# ----------------------------------------------------------------------------- in a bundle and a stream


def _mapped_bundle(bundles, tmp_path, frames_rgb, lat, lon, **params):
    bundle = bundles.make("mapped", 1, CITY, dest=tmp_path / "mapped")
    rt = Runtime(bundle)
    mu = rt.encode_frames(list(frames_rgb))
    attach_latent_map(bundle, LatentMap(mu, lat, lon, MapSettings(**params)), {"drives": ["test"]})
    return bundle


def test_a_mapped_frame_streams_to_its_mapped_position(bundles, tmp_path):
    rng = np.random.default_rng(5)
    frames = rng.integers(0, 256, (6, 32, 32, 3), dtype=np.uint8)
    # Mapped positions around the box's centre; the gate is wide enough for an untrained head.
    lat, lon = 48.2 + 1e-4 * np.arange(6), np.full(6, 11.4)
    bundle = _mapped_bundle(bundles, tmp_path, frames, lat, lon, k=1, min_gate_m=200_000.0, radius_scale=1.5)
    manifest = read_manifest(bundle)
    assert manifest.latent_map.frames == 6 and "latent_map.npz" in manifest.files

    rt = Runtime(bundle)
    plain = StreamLocalizer(rt, latent_map=None)
    mapped = StreamLocalizer(rt)
    for i, j in enumerate([3, 0, 5]):
        head_fix = plain.push_frame(10.0 * i, frames[j])
        fix = mapped.push_frame(10.0 * i, frames[j])
        assert (fix.lat, fix.lon) == pytest.approx((lat[j], lon[j]), abs=1e-9)
        assert fix.head == pytest.approx((head_fix.lat, head_fix.lon, head_fix.h_acc_m))
        assert head_fix.head is None
        assert fix.h_acc_m == pytest.approx(1.5 * np.hypot(rt.latent_map.search(
            rt.encode_frames([frames[j]])[0], lat[j], lon[j], 200_000.0).spread_m, RADIUS_FLOOR_M), rel=1e-6)
        assert rt.to_latlon(np.array(fix.norm))[0] == pytest.approx(fix.lat, abs=1e-9)


def test_batched_fixes_are_refined_as_one_stream_would_be(bundles, tmp_path):
    # The service's micro-batcher calls fixes_for_windows over many sessions' windows at once.
    from strm.runtime.stream import fixes_for_windows, new_buffer

    rng = np.random.default_rng(9)
    frames = rng.integers(0, 256, (5, 32, 32, 3), dtype=np.uint8)
    lat, lon = 48.2 + 2e-5 * np.arange(5), np.full(5, 11.4)
    rt = Runtime(_mapped_bundle(bundles, tmp_path, frames, lat, lon, k=2, min_gate_m=200_000.0))
    buffers = [new_buffer(rt) for _ in range(3)]
    alone = [StreamLocalizer(rt) for _ in range(3)]
    for step in range(3):
        t = 10.0 * step
        picks = [(step + s) % 5 for s in range(3)]
        mus = rt.encode_frames([frames[j] for j in picks])
        for b, mu in zip(buffers, mus):
            b.add(t, mu)
        batched = fixes_for_windows(rt, [t] * 3, [b.window_at(t) for b in buffers])
        for fix, loc, j in zip(batched, alone, picks):
            one = loc.push_frame(t, frames[j])
            assert fix.head is not None
            assert (fix.lat, fix.lon, fix.h_acc_m) == pytest.approx((one.lat, one.lon, one.h_acc_m), abs=1e-9)


def test_runtime_refuses_a_bundle_whose_map_was_swapped(bundles, tmp_path):
    frames = np.random.default_rng(6).integers(0, 256, (4, 32, 32, 3), dtype=np.uint8)
    bundle = _mapped_bundle(bundles, tmp_path, frames, np.full(4, 48.25), np.full(4, 11.4))
    LatentMap(np.ones((4, read_manifest(bundle).latent_dim)), np.full(4, 48.3), np.full(4, 11.4)).save(
        bundle / "latent_map.npz")
    with pytest.raises(BundleError, match="latent_map.npz: sha256"):
        Runtime(bundle)


def test_registry_refuses_an_unreadable_map_and_keeps_nothing(bundles, tmp_path):
    frames = np.random.default_rng(7).integers(0, 256, (4, 32, 32, 3), dtype=np.uint8)
    bundle = _mapped_bundle(bundles, tmp_path, frames, np.full(4, 48.25), np.full(4, 11.4))
    buf = io.BytesIO()
    np.savez(buf, descriptors=np.ones((4, 3), np.float16), lat=np.zeros(4), lon=np.zeros(4))
    (bundle / "latent_map.npz").write_bytes(buf.getvalue())
    bundles.rehash(bundle)  # the sha256 matches: only the content check can catch it
    reg = Registry(tmp_path / "registry", durable=False)
    try:
        with pytest.raises(ValidationFailed) as info:
            reg.upload(bundle)
        assert any("latent_map.npz" in r and "latent_dim" in r for r in info.value.reasons), info.value.reasons
        assert reg.list(include_retired=True) == []
    finally:
        reg.close()


def test_manifest_must_list_the_map_it_names(bundles, tmp_path):
    frames = np.random.default_rng(8).integers(0, 256, (3, 32, 32, 3), dtype=np.uint8)
    bundle = _mapped_bundle(bundles, tmp_path, frames, np.full(3, 48.25), np.full(3, 11.4))
    manifest = json.loads((bundle / MANIFEST_NAME).read_text())
    del manifest["files"]["latent_map.npz"]
    (bundle / MANIFEST_NAME).write_text(json.dumps(manifest))
    with pytest.raises(BundleError, match="latent_map.file 'latent_map.npz' must be listed in files"):
        Runtime(bundle)


def test_the_gated_search_reads_the_frames_near_the_fix_and_finds_what_a_scan_finds():
    from strm.runtime.latent_map import LatentMap

    rng = np.random.default_rng(5)
    n = 20_000
    lm = LatentMap(rng.standard_normal((n, 8), dtype=np.float32), 37.76 + rng.uniform(-0.0045, 0.0045, n),
                   -122.44 + rng.uniform(-0.0057, 0.0057, n))
    for lat, lon, r in [(37.76, -122.44, 5.0), (37.7601, -122.4402, 40.0), (37.764, -122.435, 300.0),
                        (37.70, -122.44, 5.0), (37.76, -122.44, 1e5)]:
        d = lm.xy - lm.local.to_xy(lat, lon)
        scan = np.flatnonzero(np.einsum("ij,ij->i", d, d) <= r * r)
        assert np.array_equal(lm.within(lat, lon, r), scan)
    near = lm.index.candidates(lm.local.to_xy(37.76, -122.44), 5.0)
    assert near is not None and len(near) < n / 100  # a 5 m gate looks at a few cells, not the map


@pytest.mark.parametrize("given_sims", [False, True])
def test_a_batch_of_fixes_is_refined_as_each_alone_and_as_a_scan_would(given_sims):
    from strm.bundle.manifest import MapSettings
    from strm.runtime.latent_map import RADIUS_FLOOR_M, SPREAD_MATCHES, LatentMap

    rng = np.random.default_rng(11)
    n, b = 20_000, 48
    desc = rng.standard_normal((n, 8), dtype=np.float32)
    lm = LatentMap(desc, 37.76 + rng.uniform(-0.0045, 0.0045, n), -122.44 + rng.uniform(-0.0057, 0.0057, n),
                   MapSettings(k=3, temperature=0.1, gate_factor=2.0, min_gate_m=0.5, radius_scale=1.3))
    queries = desc[rng.integers(0, n, b)] + 0.5 * rng.standard_normal((b, 8), dtype=np.float32)
    lat, lon = 37.76 + rng.uniform(-0.005, 0.005, b), -122.44 + rng.uniform(-0.006, 0.006, b)
    # gates from a fraction of a metre (most find nothing) to the whole map (searched without the index)
    radii = rng.choice([0.01, 2.0, 20.0, 150.0, 1e5, np.inf], b)
    sims = [lm.similarities(q) for q in queries] if given_sims else None

    batch = lm.refine_many(queries, lat, lon, radii, sims)
    assert any(f is None for f in batch) and sum(f is not None for f in batch) > b // 2
    for i in range(b):
        assert batch[i] == lm.refine(queries[i], lat[i], lon[i], radii[i], None if sims is None else sims[i])
        gate = lm.gate_m(radii[i])
        d = lm.xy - lm.local.to_xy(lat[i], lon[i])
        inside = np.flatnonzero(np.einsum("ij,ij->i", d, d) <= gate * gate)
        if len(inside) == 0:
            assert batch[i] is None
            continue
        q = queries[i] / np.linalg.norm(queries[i])
        s = (lm.descriptors[inside] @ q).astype(np.float64)
        order = np.argsort(-s, kind="stable")[:max(3, SPREAD_MATCHES)]
        w = np.exp((s[order[:3]] - s[order[0]]) / 0.1)
        centre = w @ lm.xy[inside[order[:3]]] / w.sum()
        spread = np.sqrt(np.mean(np.sum((lm.xy[inside[order]] - centre) ** 2, axis=1)))
        want_lat, want_lon = lm.local.to_latlon(centre)
        assert batch[i].lat == pytest.approx(want_lat, abs=1e-8)
        assert batch[i].lon == pytest.approx(want_lon, abs=1e-8)
        assert batch[i].h_acc_m == pytest.approx(1.3 * np.hypot(spread, RADIUS_FLOOR_M), rel=1e-5)


def test_the_radius_scale_follows_how_alike_the_best_match_looks_where_that_sharpens_it():
    from strm.export.map_builder import RADIUS_QUANTILE, fit_radius_scales

    rng = np.random.default_rng(3)
    n = 400
    radii = rng.uniform(2.0, 6.0, n)
    similarity = rng.uniform(0.5, 1.0, n)
    # Alike matches are right to about their spread; the others are look-alike places, far off.
    errors = np.where(similarity >= 0.8, rng.uniform(0.0, 1.0, n), rng.uniform(5.0, 100.0, n)) * radii
    fit = fit_radius_scales(errors, radii, similarity).scales
    assert fit["confident_similarity"] is not None and 0.75 <= fit["confident_similarity"] <= 0.85
    assert fit["radius_scale"] < 1.5 < fit["unsure_radius_scale"]
    sure = similarity >= fit["confident_similarity"]
    scale = np.where(sure, fit["radius_scale"], fit["unsure_radius_scale"])
    for group in (sure, ~sure):  # each covers its share
        assert np.mean(errors[group] <= scale[group] * radii[group]) == pytest.approx(RADIUS_QUANTILE, abs=0.03)
    # Where similarity says nothing of the error, one scale for all
    flat = fit_radius_scales(rng.uniform(0, 3, n) * radii, radii, similarity).scales
    assert flat["confident_similarity"] is None and flat["unsure_radius_scale"] is None
    assert np.mean(rng.uniform(0, 3, n) <= flat["radius_scale"]) == pytest.approx(RADIUS_QUANTILE, abs=0.08)


def test_a_refined_fix_reports_the_scale_of_its_confidence():
    d = _unit([1.0, 0.0, 0.0])
    lat, lon = _along_north([0.0, 1.0, 2.0, 3.0])
    m = LatentMap(np.stack([d, d, d, _unit([0.0, 1.0, 0.0])]), lat, lon,
                  MapSettings(k=2, radius_scale=1.0, confident_similarity=0.9, unsure_radius_scale=10.0,
                              min_gate_m=100.0))
    sure = m.refine(d, lat[0], lon[0], 1.0)
    unsure = m.refine(_unit([0.6, 0.8, 0.0]), lat[0], lon[0], 1.0)  # 0.8 alike at best: below 0.9
    assert sure.similarity == pytest.approx(1.0, abs=1e-3) and unsure.similarity < 0.9
    spread_sure = m.search(d, lat[0], lon[0], 100.0).spread_m
    spread_unsure = m.search(_unit([0.6, 0.8, 0.0]), lat[0], lon[0], 100.0).spread_m
    assert sure.h_acc_m == pytest.approx(1.0 * np.hypot(spread_sure, RADIUS_FLOOR_M), rel=1e-6)
    assert unsure.h_acc_m == pytest.approx(10.0 * np.hypot(spread_unsure, RADIUS_FLOOR_M), rel=1e-6)


def test_the_radius_model_is_chosen_by_how_it_covers_a_day_it_was_not_fitted_on():
    from strm.export.map_builder import RADIUS_QUANTILE, fit_radius_scales
    from strm.runtime.latent_map import radius_scales

    rng = np.random.default_rng(5)
    per_day = 500
    # Five days: four clear ones where most lookups find the right place, one hazy where most find
    # a look-alike. Right matches look alike and lie within about their spread; wrong ones neither.
    right_share = np.array([0.95, 0.9, 0.95, 0.4, 0.9])
    day = np.repeat(np.arange(5), per_day)
    right = rng.uniform(size=day.size) < right_share[day]
    radii = rng.uniform(2.0, 6.0, day.size)
    similarity = np.where(right, rng.uniform(0.8, 1.0, day.size), rng.uniform(0.4, 0.8, day.size))
    errors = np.where(right, rng.uniform(0.0, 1.0, day.size), rng.uniform(5.0, 100.0, day.size)) * radii

    fit = fit_radius_scales(errors, radii, similarity, day)
    assert fit.model != "one scale"  # two scales, or one that grows as the match looks less alike
    shares = np.array(list(fit.held_out_coverage.values()))
    assert len(shares) == 5 and np.all(np.abs(shares - RADIUS_QUANTILE) < 0.06)
    # One scale for the pooled days would have told every clear day far too wide
    pooled = fit_radius_scales(errors, radii, similarity).scales
    if pooled["confident_similarity"] is None:
        clear = day != 3
        assert np.mean(errors[clear] <= pooled["radius_scale"] * radii[clear]) > RADIUS_QUANTILE + 0.1
    scale = radius_scales(MapSettings(**fit.scales), similarity)
    for d in range(5):  # the kept model, fitted on all days, covers each day about alike
        inside = day == d
        assert np.mean(errors[inside] <= scale[inside] * radii[inside]) == pytest.approx(RADIUS_QUANTILE, abs=0.06)

    # Days alike, and similarity that says nothing of the error: one scale
    flat_errors = rng.uniform(0.0, 3.0, day.size) * radii
    flat = fit_radius_scales(flat_errors, radii, rng.uniform(0.5, 1.0, day.size), day)
    assert flat.model == "one scale" and flat.scales["confident_similarity"] is None
    assert np.mean(flat_errors <= flat.scales["radius_scale"] * radii) == pytest.approx(RADIUS_QUANTILE, abs=0.01)


def test_a_radius_that_grows_as_the_match_looks_less_alike_is_kept_where_the_error_grows_so():
    from strm.export.map_builder import RADIUS_QUANTILE, fit_radius_scales
    from strm.runtime.latent_map import radius_scales

    rng = np.random.default_rng(7)
    per_day = 600
    # Five days whose matches look alike to different degrees (a hazy day's less so); the error grows
    # smoothly as the match looks less alike, with no one threshold between right and wrong.
    centre = np.array([0.95, 0.93, 0.94, 0.80, 0.92])
    day = np.repeat(np.arange(5), per_day)
    similarity = np.clip(centre[day] + rng.normal(0.0, 0.04, day.size), 0.5, 1.0)
    radii = rng.uniform(2.0, 6.0, day.size)
    errors = rng.exponential(1.0, day.size) * np.exp(10.0 * (1.0 - similarity)) * radii

    fit = fit_radius_scales(errors, radii, similarity, day)
    assert fit.model.startswith("a scale growing") and fit.scales["radius_similarity_slope"] == 10.0
    shares = np.array(list(fit.held_out_coverage.values()))
    assert np.all(np.abs(shares - RADIUS_QUANTILE) < 0.05), shares
    # One scale for the pooled days would tell the hazy day far too narrow
    one = np.quantile(errors / radii, RADIUS_QUANTILE)
    assert np.mean(errors[day == 3] <= one * radii[day == 3]) < RADIUS_QUANTILE - 0.2
    scale = radius_scales(MapSettings(**fit.scales), similarity)
    assert np.mean(errors <= scale * radii) == pytest.approx(RADIUS_QUANTILE, abs=0.02)


def test_a_manifest_gives_one_radius_model():
    with pytest.raises(ValueError, match="two radius models"):
        MapSettings(confident_similarity=0.9, unsure_radius_scale=2.0, radius_similarity_slope=10.0)


# ----------------------------------------------------------------------------- the radius of a stream's fixes


def _drive(rng, right_share, per_day, radii):
    """Days of fixes one second apart from a car at 8-14 m/s along a street: a right lookup lies within
    about its radius of the truth, a wrong one on a look-alike street 50-300 m away. Returns each fix's
    error (m), day and jump rate from the previous fix of its day (m/s, NaN for a day's first)."""
    day = np.repeat(np.arange(len(right_share)), per_day)
    right = rng.uniform(size=day.size) < np.asarray(right_share)[day]
    along = np.concatenate([np.cumsum(np.full(per_day, v)) for v in rng.uniform(8.0, 14.0, len(right_share))])
    error = np.where(right, rng.uniform(0.0, 1.0, day.size) * radii, rng.uniform(50.0, 300.0, day.size))
    theta = rng.uniform(0.0, 2 * np.pi, day.size)
    fix = np.stack([error * np.cos(theta), along + error * np.sin(theta)], axis=1)
    jump = np.full(day.size, np.nan)
    same = day[1:] == day[:-1]
    jump[1:][same] = np.linalg.norm(fix[1:] - fix[:-1], axis=1)[same]  # over 1 s
    return error, day, jump


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_radius_reads_whether_consecutive_fixes_agree_where_a_look_alike_place_jumps(seed):
    from strm.export.map_builder import AGREEMENT_PREFIX, RADIUS_QUANTILE, fit_radius_scales
    from strm.runtime.latent_map import agreeing, radius_scales

    rng = np.random.default_rng(seed)
    per_day = 500
    radii = rng.uniform(2.0, 6.0, 5 * per_day)
    # Five days, one hazy where nearly half the lookups find a look-alike street. Every match looks alike
    # to the same degree (the look-alike is a twin): the similarity says nothing of right or wrong; whether
    # the fix continues along the route from the last one does.
    errors, day, jump = _drive(rng, [0.95, 0.9, 0.95, 0.55, 0.9], per_day, radii)
    similarity = rng.uniform(0.85, 0.95, day.size)

    fit = fit_radius_scales(errors, radii, similarity, day, jump)
    assert fit.model.startswith(AGREEMENT_PREFIX), fit.model
    params = MapSettings(**fit.scales)
    # the speed between the right place's steps (up to about 26 m/s) and a look-alike's (50 m/s and up)
    assert 16.0 <= params.agree_speed_mps <= 64.0 and params.confident_similarity is None
    scale = radius_scales(params, similarity, jump)  # as the runtime applies it
    agree = agreeing(params, jump)
    assert np.median(scale[~agree]) > 10 * params.radius_scale  # a fix that jumps may be a look-alike
    shares = np.array(list(fit.held_out_coverage.values()))
    assert len(shares) == 5 and np.all(np.abs(shares - RADIUS_QUANTILE) < 0.08), shares
    # the models of one frame miss: one scale tells the clear days too wide and the hazy one too narrow
    frame_only = {name: rms for name, rms in fit.held_out_rms.items() if not name.startswith(AGREEMENT_PREFIX)}
    assert min(frame_only.values()) > 0.1 > 0.045 > fit.held_out_rms[fit.model]
    one = np.quantile(errors / radii, RADIUS_QUANTILE)
    assert np.mean(errors[day == 3] <= one * radii[day == 3]) < RADIUS_QUANTILE - 0.2
    # the kept model, fitted on all days, covers each day about alike
    for d in range(5):
        inside = day == d
        assert np.mean(errors[inside] <= scale[inside] * radii[inside]) == pytest.approx(RADIUS_QUANTILE, abs=0.08)


# Worlds where, without the margin an agreement model must win by, one of them would be kept: the best
# of many models fitted to noise covers the held-out days a little better by chance.
@pytest.mark.parametrize("world, seed", [("sloped", 1), ("sloped", 8), ("flat", 5), ("flat", 11)])
def test_jumps_that_say_nothing_of_the_error_leave_the_radius_to_the_frame(world, seed):
    from strm.export.map_builder import AGREEMENT_PREFIX, fit_radius_scales

    rng = np.random.default_rng(seed)
    per_day = 600
    day = np.repeat(np.arange(5), per_day)
    radii = rng.uniform(2.0, 6.0, day.size)
    if world == "sloped":  # the error grows as the match looks less alike (a hazy day's less so)
        similarity = np.clip(np.array([0.95, 0.93, 0.94, 0.80, 0.92])[day] + rng.normal(0.0, 0.04, day.size), 0.5, 1.0)
        errors = rng.exponential(1.0, day.size) * np.exp(10.0 * (1.0 - similarity)) * radii
    else:  # days alike, and nothing says anything of the error
        similarity = rng.uniform(0.5, 1.0, day.size)
        errors = rng.uniform(0.0, 3.0, day.size) * radii
    # jumps of any rate, a tenth unknown, whatever the error
    jump = np.where(rng.uniform(size=day.size) < 0.1, np.nan, rng.uniform(0.0, 300.0, day.size))

    fit = fit_radius_scales(errors, radii, similarity, day, jump)
    assert not fit.model.startswith(AGREEMENT_PREFIX), fit.model
    assert fit.scales["agree_speed_mps"] is None and fit.scales["jump_radius_scale"] is None
    assert sum(name.startswith(AGREEMENT_PREFIX) for name in fit.held_out_rms) >= 40  # they were tried
    if world == "sloped":
        assert fit.model.startswith("a scale growing") and fit.scales["radius_similarity_slope"] == 10.0
    # the model kept is the one kept without the stream
    without = fit_radius_scales(errors, radii, similarity, day)
    assert (without.model, without.scales) == (fit.model, fit.scales)


def test_the_agreement_radius_grows_by_the_slope_only_where_a_fix_jumps():
    from strm.runtime.latent_map import radius_scales

    agree = MapSettings(radius_scale=0.7, agree_speed_mps=20.0, jump_radius_scale=3.0)
    similarity = np.array([0.9, 0.9, 0.9, 0.9, 0.6])
    jump = np.array([5.0, 20.0, 21.0, np.nan, 1.0])  # at most 20 m/s agrees; unknown does not
    assert radius_scales(agree, similarity, jump) == pytest.approx([0.7, 0.7, 3.0, 3.0, 0.7])
    assert radius_scales(agree, similarity) == pytest.approx([3.0] * 5)  # no stream: none agrees
    sloped = agree.model_copy(update={"radius_similarity_slope": 10.0})
    assert radius_scales(sloped, similarity, jump) == pytest.approx(
        [0.7, 0.7, 3.0 * np.exp(1.0), 3.0 * np.exp(1.0), 0.7])


def test_one_radius_model_and_finite_agreement_settings():
    for pair in ({"agree_speed_mps": 20.0, "jump_radius_scale": 3.0}, {"steady_radius_scale": 2.0, "steady_decay": 0.3}):
        MapSettings(**pair)
        for alone in pair.items():
            with pytest.raises(ValueError, match="give both or neither"):
                MapSettings(**dict([alone]))
    with pytest.raises(ValueError, match="two radius models"):
        MapSettings(agree_speed_mps=20.0, jump_radius_scale=3.0, confident_similarity=0.9, unsure_radius_scale=2.0)
    MapSettings(agree_speed_mps=20.0, jump_radius_scale=3.0, radius_similarity_slope=10.0)  # the jumping fixes' slope
    for bad in (float("nan"), float("inf"), -float("inf"), 0.0, -1.0):
        with pytest.raises(ValueError):
            MapSettings(agree_speed_mps=bad, jump_radius_scale=3.0)
        with pytest.raises(ValueError):
            MapSettings(agree_speed_mps=20.0, jump_radius_scale=bad)
    for text in ('{"agree_speed_mps": NaN, "jump_radius_scale": 3.0}', '{"agree_speed_mps": 20.0, "jump_radius_scale": 1e400}',
                 '{"agree_speed_mps": Infinity, "jump_radius_scale": 3.0}'):
        with pytest.raises(ValueError):
            MapSettings.model_validate_json(text)


def _agreement_bundle(bundles, tmp_path):
    """A bundle whose map holds six frames: four 5 m apart along a street, two on a look-alike street
    400 m away; fixes that move at most 2 m/s from the last report 1.5 x the spread, others 6 x."""
    rng = np.random.default_rng(12)
    frames = rng.integers(0, 256, (6, 32, 32, 3), dtype=np.uint8)
    lat = 48.2 + np.array([0.0, 5.0, 10.0, 15.0, 400.0, 405.0]) / M_PER_DEG_LAT
    lon = np.full(6, 11.4)
    bundle = _mapped_bundle(bundles, tmp_path, frames, lat, lon, k=1, min_gate_m=200_000.0, radius_scale=1.5,
                            agree_speed_mps=2.0, jump_radius_scale=6.0)
    return bundle, frames, lat, lon


def _expected_radius(rt, frame, lat, lon, previous, t) -> tuple[float, bool]:
    """What the fit assumed: the agreeing scale where the fix moved at most agree_speed_mps from the
    stream's previous fix at most 3 frame intervals before it, else the jumping one, x hypot(spread, floor)."""
    p = rt.latent_map.params
    spread = rt.latent_map.search(rt.encode_frames([frame])[0], lat, lon, 200_000.0).spread_m
    agrees = False
    if previous is not None and 0 < t - previous[0] <= 3 * rt.frame_interval_s:
        agrees = float(geodesic_distance_m(previous[1], previous[2], lat, lon)) / (t - previous[0]) <= p.agree_speed_mps
    return (p.radius_scale if agrees else p.jump_radius_scale) * np.hypot(spread, RADIUS_FLOOR_M), agrees


def test_a_stream_reports_the_scale_of_its_agreement_with_the_previous_fix(bundles, tmp_path):
    bundle, frames, lat, lon = _agreement_bundle(bundles, tmp_path)
    manifest = read_manifest(bundle)
    assert (manifest.latent_map.agree_speed_mps, manifest.latent_map.jump_radius_scale) == (2.0, 6.0)
    rt = Runtime(bundle)
    assert rt.frame_interval_s == 10.0
    loc = StreamLocalizer(rt)
    # along the street, onto the look-alike one and back, then a gap of five frame intervals, a step on,
    # a frame resent at the same time, and one step back in time (out of order)
    steps = [(0.0, 0), (10.0, 1), (20.0, 2), (30.0, 4), (40.0, 3), (90.0, 2), (100.0, 3), (100.0, 3), (95.0, 2)]
    previous, agreed = None, []
    for t, j in steps:
        fix = loc.push_frame(t, frames[j])
        assert (fix.lat, fix.lon) == pytest.approx((lat[j], lon[j]), abs=1e-9)
        radius, agrees = _expected_radius(rt, frames[j], lat[j], lon[j], previous, t)
        assert fix.h_acc_m == pytest.approx(radius, rel=1e-6)
        agreed.append(agrees)
        previous = (fix.t, fix.lat, fix.lon)
    assert agreed == [False, True, True, False, False, False, True, False, False]
    # the track keeps the latest fix in time: the frame from the past does not move it
    assert loc.track is not None and tuple(loc.track[:3]) == pytest.approx((100.0, lat[3], lon[3]))
    assert previous[0] == 95.0


def test_a_batch_holding_two_frames_of_a_stream_agrees_as_one_at_a_time(bundles, tmp_path):
    from strm.runtime.stream import fixes_for_windows, followed_track, new_buffer

    bundle, frames, lat, lon = _agreement_bundle(bundles, tmp_path)
    rt = Runtime(bundle)
    # Stream A starts on the look-alike street and comes back: its second frame of the second batch agrees
    # with its first there, not with the fix it had before the batch. B walks the street.
    plan = {"A": [(0.0, 4), (10.0, 0), (20.0, 1), (30.0, 2)], "B": [(0.0, 0), (10.0, 1), (20.0, 2), (30.0, 5)]}
    batches = [[("A", 0), ("B", 0)], [("A", 1), ("B", 1), ("A", 2)], [("B", 2), ("A", 3), ("B", 3)]]
    alone = {}
    for s, steps in plan.items():
        loc = StreamLocalizer(rt)
        alone[s] = [loc.push_frame(t, frames[j]) for t, j in steps]
    buffers = {s: new_buffer(rt) for s in plan}
    last: dict[str, Any] = {s: None for s in plan}
    for batch in batches:
        windows, times = [], []
        for s, i in batch:  # as the service does: each frame's window right after it joins its buffer
            t, j = plan[s][i]
            buffers[s].add(t, rt.encode_frames([frames[j]])[0])
            windows.append(buffers[s].window_at(t))
            times.append(t)
        fixes = fixes_for_windows(rt, times, windows, buffers=[buffers[s] for s, _ in batch],
                                  previous=[last[s] for s, _ in batch])
        for (s, i), fix in zip(batch, fixes):
            want = alone[s][i]
            assert (fix.lat, fix.lon, fix.h_acc_m) == pytest.approx((want.lat, want.lon, want.h_acc_m), abs=1e-9)
            last[s] = followed_track(rt, last[s], fix)  # the service's state.map_track
    # A's third frame agreed with its second (in the same batch), which had jumped from its first
    agreed = []
    for s, steps in plan.items():
        previous = None
        for fix, (t, j) in zip(alone[s], steps):
            agreed.append(_expected_radius(rt, frames[j], lat[j], lon[j], previous, t)[1])
            previous = (fix.t, fix.lat, fix.lon)
    assert agreed == [False, False, True, True] + [False, True, True, False]


def test_export_reads_each_fixs_jump_from_the_fix_served_before_it_as_a_stream_would():
    from strm.export.map_builder import HeadTrack, refine_track

    desc = np.eye(6, dtype=np.float32)
    lat, lon = _along_north([0.0, 4.0, 8.0, 12.0, 16.0, 20.0])
    m = LatentMap(desc, lat, lon, MapSettings(k=1, gate_factor=1.0, min_gate_m=3.0))
    # Each frame looks like one mapped frame; the head is a metre off, but for the fourth frame, which it
    # puts 1 km away, where nothing is mapped: that fix stays the head's. The fifth comes after a gap.
    t = np.array([0.0, 1.0, 2.0, 3.0, 10.0, 11.0])
    head_lat, head_lon = _along_north([1.0, 5.0, 9.0, 1000.0, 17.0, 21.0])
    track = HeadTrack(desc, head_lat, head_lon, np.full(6, 1.0), lat, lon, t, 1.0)
    errors, radii, similarity, jump, _ = refine_track(track, m)
    served_lat = np.where(np.arange(6) == 3, head_lat, lat)
    assert np.isnan(similarity[3]) and radii[3] == 1.0 and errors[3] == pytest.approx(988.0, abs=0.5)
    assert errors[[0, 1, 2, 4, 5]] == pytest.approx(0.0, abs=1e-6)
    for i in (0, 1, 2, 4, 5):
        spread = m.search(desc[i], head_lat[i], head_lon[i], 3.0).spread_m
        assert radii[i] == pytest.approx(np.hypot(spread, RADIUS_FLOOR_M), rel=1e-9)
    want = [np.nan] + [float(geodesic_distance_m(served_lat[i - 1], LON0, served_lat[i], LON0)) / (t[i] - t[i - 1])
                       for i in range(1, 6)]
    want[4] = np.nan  # 7 s after the one before it: more than 3 frame intervals
    np.testing.assert_allclose(jump, want, rtol=1e-9)
    assert jump[1] == pytest.approx(4.0, rel=1e-3) and jump[3] > 900 and jump[5] == pytest.approx(4.0, rel=1e-3)
    # Without the frames' times every jump is unknown
    assert np.isnan(refine_track(track._replace(t=None), m)[3]).all()


def test_the_agreement_settings_round_trip_through_a_manifest_and_a_non_finite_one_is_refused(bundles, tmp_path):
    bundle, *_ = _agreement_bundle(bundles, tmp_path)
    spec = read_manifest(bundle).latent_map
    assert spec.settings == MapSettings(k=1, min_gate_m=200_000.0, radius_scale=1.5, agree_speed_mps=2.0,
                                        jump_radius_scale=6.0)
    assert Runtime(bundle).latent_map.params == spec.settings
    text = (bundle / MANIFEST_NAME).read_text()
    for field in ("agree_speed_mps", "jump_radius_scale"):
        value = json.dumps(getattr(spec, field))
        assert f'"{field}": {value}' in text
        (bundle / MANIFEST_NAME).write_text(text.replace(f'"{field}": {value}', f'"{field}": 1e400'))
        with pytest.raises(BundleError, match=field):
            Runtime(bundle)
    (bundle / MANIFEST_NAME).write_text(text.replace('"jump_radius_scale": 6.0', '"jump_radius_scale": null'))
    with pytest.raises(BundleError, match="give both or neither"):
        Runtime(bundle)
