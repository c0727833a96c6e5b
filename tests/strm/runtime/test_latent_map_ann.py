"""The latent map's similarity index: a big map's whole-map lookups read the frames the index names
and answer as a scan of the whole map would; a small map has no index and scans."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from strm.bundle.manifest import MapSettings
from strm.runtime.latent_map import INDEX_CANDIDATES, INDEX_MIN_FRAMES, LatentMap

LAT0, LON0 = 48.2, 16.37
PLACES, PER_PLACE, DIM = 6_000, 10, 32  # 60,000 frames: over INDEX_MIN_FRAMES
QUERIES = 200
NOISE = 0.3 / np.sqrt(DIM)  # per value: a frame's descriptor lies about 0.3 from its place's (unit) one


def _region(places: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A region's frames as drives record them: runs of PER_PLACE look-alikes (a place's descriptor
    and noise) a metre apart, the places scattered over a 2 km square. Returns descriptors, lat,
    lon and each place's descriptor."""
    look = rng.standard_normal((places, DIM)).astype(np.float32)
    look /= np.linalg.norm(look, axis=1, keepdims=True)
    desc = np.repeat(look, PER_PLACE, axis=0) + NOISE * rng.standard_normal((places * PER_PLACE, DIM)).astype(np.float32)
    centre = rng.uniform(-1000.0, 1000.0, (places, 2))
    xy = np.repeat(centre, PER_PLACE, axis=0) + np.tile(np.arange(PER_PLACE, dtype=float), places)[:, None] * [0.0, 1.0]
    return desc, LAT0 + xy[:, 1] / 111_200.0, LON0 + xy[:, 0] / 74_100.0, look


def _scan(m: LatentMap) -> LatentMap:
    """The same map without its index: every lookup scans the whole map."""
    exact = copy.copy(m)
    exact.similarity_index = None
    return exact


@pytest.fixture(scope="module")
def big():
    rng = np.random.default_rng(0)
    desc, lat, lon, look = _region(PLACES, rng)
    m = LatentMap(desc, lat, lon, MapSettings(k=4, min_gate_m=10_000.0))  # a gate that covers the whole map
    places = rng.choice(PLACES, QUERIES, replace=False)
    # a new frame at each place: its true neighbours are that place's mapped frames
    queries = look[places] + NOISE * rng.standard_normal((QUERIES, DIM)).astype(np.float32)
    return m, queries, places


def test_a_map_at_the_threshold_scans_and_one_over_it_builds_its_index_once():
    rng = np.random.default_rng(1)
    desc, lat, lon, _ = _region(INDEX_MIN_FRAMES // PER_PLACE, rng)
    small = LatentMap(desc, lat, lon)
    assert len(small) == INDEX_MIN_FRAMES and small.similarity_index is None
    more = LatentMap(np.concatenate([desc, desc[:1]]), np.append(lat, lat[0]), np.append(lon, lon[0]))
    assert more.similarity_index is not None
    # derived at load, counted in memory, shared by a copy under other settings
    assert more.nbytes >= small.nbytes + more.similarity_index.nbytes > small.nbytes
    assert more.with_params(MapSettings(k=2)).similarity_index is more.similarity_index


def test_a_small_map_answers_exactly_as_a_scan():
    rng = np.random.default_rng(2)
    desc, lat, lon, look = _region(200, rng)
    m = LatentMap(desc, lat, lon, MapSettings(k=4, min_gate_m=10_000.0))
    assert m.similarity_index is None
    for q in look[:20] + NOISE * rng.standard_normal((20, DIM)).astype(np.float32):
        sims = m.descriptors @ (q / np.linalg.norm(q))
        order = np.argsort(-sims, kind="stable")
        assert m.ranked(q, 10).tolist() == order[:10].tolist()
        assert m.nearest(q).similarity == pytest.approx(float(sims[order[0]]), abs=1e-6)
        assert m.nearest(q).candidates == len(m)


def test_the_index_finds_the_top_k_of_a_scan(big):
    m, queries, places = big
    assert m.similarity_index is not None
    exact = _scan(m)
    hits1 = hits10 = 0
    for q, place in zip(queries, places):
        truth = exact.ranked(q, 10)
        assert set(truth.tolist()) <= set(range(place * PER_PLACE, (place + 1) * PER_PLACE))  # the look-alikes
        got = m.ranked(q, 10)
        hits1 += int(got[0] == truth[0])
        hits10 += len(set(got.tolist()) & set(truth.tolist()))
    assert hits1 / QUERIES >= 0.99 and hits10 / (10 * QUERIES) >= 0.99


def test_whole_map_lookups_and_refined_fixes_answer_as_a_scan(big):
    m, queries, places = big
    queries, places = queries[:100], places[:100]  # each a scan of the whole map, twice
    exact = _scan(m)
    rows = places * PER_PLACE
    lat, lon, radius = m.lat[rows] + 2e-4, m.lon[rows], np.full(QUERIES, 5.0)  # 20 m off, a gate over everything
    indexed, scanned = m.refine_many(queries, lat, lon, radius), exact.refine_many(queries, lat, lon, radius)
    same_fix = same_nearest = 0
    for b, q in enumerate(queries):
        a, s = m.nearest(q, k=4), exact.nearest(q, k=4)
        assert a.candidates == INDEX_CANDIDATES and s.candidates == len(m)
        same_nearest += int(a[:4] == s[:4])  # the same frames: the same answer, similarity and all
        same_fix += int(indexed[b] == scanned[b])
        assert indexed[b].similarity <= scanned[b].similarity + 1e-6  # the scan's is the best there is
    assert same_nearest / len(queries) >= 0.99 and same_fix / len(queries) >= 0.99


def test_a_gate_that_leaves_the_look_alikes_out_is_searched_as_a_scan(big):
    m, queries, places = big
    exact = _scan(m)
    # A gate over most of the map, but not where the frame's look-alikes lie: what is best inside it
    # is none of what the index was asked for, so the map scans the disk.
    xy = m.xy[places * PER_PLACE]
    far = -np.sign(xy) * 600.0  # across the region from each place
    lat, lon = m.local.to_latlon_many(far[:, 0].tolist(), far[:, 1].tolist())
    keep = np.flatnonzero(np.hypot(*(xy - far).T) > 1_300.0)[:30]  # places that the 1,200 m gate leaves out
    assert len(keep) == 30
    q, lat, lon = queries[keep], np.array(lat)[keep], np.array(lon)[keep]
    radius = np.full(len(q), 1_200.0 / m.params.gate_factor)
    indexed = m.with_params(m.params.model_copy(update={"min_gate_m": 0.0})).refine_many(q, lat, lon, radius)
    scanned = exact.with_params(exact.params.model_copy(update={"min_gate_m": 0.0})).refine_many(q, lat, lon, radius)
    assert indexed == scanned


def test_the_file_holds_the_arrays_alone(big, tmp_path):
    m, queries, _ = big
    path = m.save(tmp_path / "latent_map.npz")
    assert set(np.load(path).files) == {"descriptors", "lat", "lon"}
    again = LatentMap.load(path, DIM)
    assert again.similarity_index is not None
    assert [again.ranked(q, 10).tolist() for q in queries[:20]] == [m.ranked(q, 10).tolist() for q in queries[:20]]
