"""The quadkey tile index: nesting order, edges, boxes, limits, and agreement with brute force."""

from __future__ import annotations

import random

import mercantile
import pytest

from model_registry.index import (
    MAX_LAT,
    MAX_TILES,
    MAX_ZOOM,
    BBoxTuple,
    TileIndex,
    bbox_problems,
    bucket_key,
    covering_tiles,
    index_zoom,
    tile_count,
)
from registry_fixtures import CAMPUS, CAMPUS_POINT, CITY, CITY_POINT, COUNTRY, COUNTRY_POINT


@pytest.fixture
def nested() -> TileIndex:
    ix = TileIndex()
    # registered broadest first, so the order of the answers is the index's doing
    ix.add("country", COUNTRY, "country")
    ix.add("city", CITY, "city")
    ix.add("campus", CAMPUS, "campus")
    return ix


def test_nested_regions_most_specific_first(nested):
    assert nested.resolve(*CAMPUS_POINT) == ["campus", "city", "country"]
    assert nested.resolve(*CITY_POINT) == ["city", "country"]
    assert nested.resolve(*COUNTRY_POINT) == ["country"]
    assert nested.resolve(40.0, 3.0) == []  # Spain
    assert nested.resolve(float("nan"), 11.0) == []


def test_each_region_sits_at_a_zoom_where_a_few_tiles_cover_it(nested):
    zooms = {key: nested.get(key).zoom for key in ("country", "city", "campus")}
    assert zooms["country"] < zooms["city"] < zooms["campus"]
    for key in zooms:
        entry = nested.get(key)
        assert 1 <= len(entry.tiles) <= MAX_TILES
        # one zoom deeper would need more tiles (unless already at the deepest)
        assert entry.zoom == MAX_ZOOM or tile_count(entry.bbox, entry.zoom + 1) > MAX_TILES
        # the tiles really cover the box: every corner falls in one of them
        b = entry.bbox
        for lat, lon in ((b.min_lat, b.min_lon), (b.min_lat, b.max_lon), (b.max_lat, b.min_lon), (b.max_lat, b.max_lon)):
            assert mercantile.tile(lon, lat, entry.zoom) in entry.tiles


def test_box_edges_are_inclusive(nested):
    b = BBoxTuple(*CAMPUS)
    for lat, lon in ((b.min_lat, b.min_lon), (b.max_lat, b.max_lon), (b.min_lat, b.max_lon), (b.max_lat, b.min_lon)):
        assert nested.resolve(lat, lon)[0] == "campus"


def test_parent_by_shift_is_mercantile_parent():
    rng = random.Random(3)
    for _ in range(200):
        lat, lon = rng.uniform(-MAX_LAT, MAX_LAT), rng.uniform(-180, 180)
        deep = mercantile.tile(lon, lat, MAX_ZOOM)
        qk = mercantile.quadkey(deep)
        for z in (0, 1, 5, 11, 17, 23):
            d = MAX_ZOOM - z
            parent = mercantile.parent(deep, zoom=z) if z < MAX_ZOOM else deep
            assert (deep.x >> d, deep.y >> d) == (parent.x, parent.y)
            assert mercantile.quadkey(parent) == qk[:z]
            assert mercantile.tile(lon, lat, z) == parent


def test_resolve_bbox_lists_overlapping_regions(nested):
    assert nested.resolve_bbox(48.14, 11.56, 48.16, 11.58) == ["campus", "city", "country"]
    assert nested.resolve_bbox(48.0, 11.0, 48.1, 11.4) == ["city", "country"]  # touches the city's corner
    assert nested.resolve_bbox(30.0, -10.0, 40.0, 0.0) == []
    # a continent-sized query over small regions scans buckets instead of tiles
    assert nested.resolve_bbox(30.0, -20.0, 70.0, 40.0) == ["campus", "city", "country"]


def test_replace_and_remove(nested):
    nested.add("city", (10.0, 10.0, 11.0, 11.0), "moved")
    assert nested.resolve(*CITY_POINT) == ["country"]
    assert nested.resolve(10.5, 10.5) == ["moved"]
    assert nested.remove("campus") and not nested.remove("campus")
    assert nested.resolve(*CAMPUS_POINT) == ["country"]
    assert len(nested) == 2
    nested.remove("city")
    nested.remove("country")
    assert nested.stats().buckets == 0 and nested.stats().zooms == ()


@pytest.mark.parametrize("bbox, words", [
    ((10.0, 170.0, 11.0, -170.0), "antimeridian"),
    ((84.0, 0.0, 86.0, 10.0), "Web-Mercator"),
    ((-89.0, 0.0, -80.0, 10.0), "Web-Mercator"),
    ((10.0, 0.0, 10.0, 1.0), "below"),
    ((10.0, 0.0, 10.0000001, 1.0), "degenerate"),
    ((91.0, 0.0, 92.0, 1.0), "[-90, 90]"),
    ((0.0, -181.0, 1.0, 1.0), "[-180, 180]"),
    ((float("nan"), 0.0, 1.0, 1.0), "finite"),
])
def test_unindexable_boxes_are_refused_with_a_clear_reason(bbox, words):
    reasons = bbox_problems(*bbox)
    assert reasons and any(words in r for r in reasons), reasons
    with pytest.raises(ValueError, match="region 'x'"):
        TileIndex().add("x", bbox)


def test_whole_world_box_and_the_mercator_edge():
    ix = TileIndex()
    ix.add("world", (-MAX_LAT, -180.0, MAX_LAT, 180.0), "world")
    assert ix.get("world").zoom in (0, 1)
    assert ix.resolve(MAX_LAT, 180.0) == ["world"]
    assert ix.resolve(-MAX_LAT, -180.0) == ["world"]
    assert ix.resolve(89.0, 0.0) == []  # beyond the projection: nothing can be registered there


def test_agrees_with_brute_force():
    rng = random.Random(7)
    ix = TileIndex()
    boxes = {}
    for i in range(3000):
        lat, lon = rng.uniform(-60, 60), rng.uniform(-170, 170)
        h = 10 ** rng.uniform(-3.5, 1.0)
        w = 10 ** rng.uniform(-3.5, 1.0)
        boxes[f"r{i}"] = b = (lat, lon, min(lat + h, 80.0), min(lon + w, 179.0))
        ix.add(f"r{i}", b, f"r{i}")
    for i in range(0, 3000, 3):  # and some removals
        ix.remove(f"r{i}")
        del boxes[f"r{i}"]
    for _ in range(2000):
        # half the queries inside some region, half anywhere
        if rng.random() < 0.5:
            b = boxes[rng.choice(list(boxes))]
            lat, lon = rng.uniform(b[0], b[2]), rng.uniform(b[1], b[3])
        else:
            lat, lon = rng.uniform(-70, 70), rng.uniform(-180, 180)
        want = {k for k, b in boxes.items() if b[0] <= lat <= b[2] and b[1] <= lon <= b[3]}
        got = ix.resolve(lat, lon)
        assert set(got) == want and len(got) == len(want)
        areas = [ix.get(k).area for k in got]
        assert areas == sorted(areas)
    for _ in range(50):
        lat, lon = rng.uniform(-60, 60), rng.uniform(-170, 170)
        q = (lat, lon, lat + rng.uniform(0.01, 5), lon + rng.uniform(0.01, 5))
        want = {k for k, b in boxes.items() if b[0] <= q[2] and q[0] <= b[2] and b[1] <= q[3] and q[1] <= b[3]}
        assert set(ix.resolve_bbox(*q)) == want


def test_index_zoom_is_the_deepest_with_few_tiles():
    b = BBoxTuple(*CITY)
    z = index_zoom(b)
    assert tile_count(b, z) <= MAX_TILES < tile_count(b, z + 1)
    assert len(covering_tiles(b, z)) == tile_count(b, z)
    assert bucket_key(mercantile.Tile(1, 2, 3)) != bucket_key(mercantile.Tile(2, 1, 3))
