"""Hierarchical quadkey tile index: which regions cover a point, in O(zoom levels).

Each region is put in the buckets of the few Web-Mercator tiles (at most `MAX_TILES`) that
cover its box at the deepest zoom where that many suffice: a campus lands near zoom 15, a
city near 10, a country near 4. A bucket is keyed by its tile; tile maths is mercantile's.

`resolve(lat, lon)` finds the point's tile once, at `MAX_ZOOM`, and reads the bucket of its
ancestor at every zoom that holds a region. The ancestor at zoom z is `(x >> d, y >> d)`
with d = MAX_ZOOM - z, which is `mercantile.parent(tile, zoom=z)` without building d
intermediate tiles (a test checks the two agree). Cost: one `mercantile.tile`, plus one
dict lookup per populated zoom, plus an exact box test per candidate; the number of
registered regions does not enter.

Thread safety: writers hold a lock; readers take none. Buckets are tuples replaced whole,
and Python dict reads and writes are atomic, so a reader sees a bucket before or after a
write, never half of one.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Iterable
from typing import Any, NamedTuple

import mercantile

MAX_ZOOM = 24  # tiles of about 2.4 m at the equator: deeper than any region needs
MAX_TILES = 4  # "a few tiles cover its bbox"
# mercantile's Web-Mercator limit; a box beyond it has no tiles
MAX_LAT = 85.0511287798066
MIN_SPAN_DEG = 1e-6  # about 0.1 m: anything thinner is a degenerate box

_ZSHIFT = 2 * MAX_ZOOM  # bucket key = zoom << 48 | x << 24 | y
# resolve_bbox also finds a region through its ancestor tiles this many zooms up, so a
# large query box over small regions enumerates 4**COARSE_STEP times fewer tiles
COARSE_STEP = 6
_DIRECT_TILES = 64  # up to this many query tiles per zoom, look them up one by one


class BBoxTuple(NamedTuple):
    min_lat: float
    min_lon: float
    max_lat: float
    max_lon: float


class IndexEntry(NamedTuple):
    key: str
    bbox: BBoxTuple
    area: float  # proportional to the area on the sphere: the "most specific" order
    zoom: int
    tiles: tuple[mercantile.Tile, ...]
    value: Any

    @property
    def quadkeys(self) -> tuple[str, ...]:
        return tuple(mercantile.quadkey(t) for t in self.tiles)


class IndexStats(NamedTuple):
    regions: int
    buckets: int
    zooms: tuple[int, ...]


def bbox_problems(min_lat: float, min_lon: float, max_lat: float, max_lon: float) -> list[str]:
    """Every reason the box cannot be indexed; [] if it can."""
    reasons: list[str] = []
    values = dict(min_lat=min_lat, min_lon=min_lon, max_lat=max_lat, max_lon=max_lon)
    for key, value in values.items():
        if not math.isfinite(value):
            reasons.append(f"{key} is not a finite number ({value})")
    if reasons:
        return reasons
    for key in ("min_lat", "max_lat"):
        if not -90 <= values[key] <= 90:
            reasons.append(f"{key} {values[key]} is outside [-90, 90]")
        elif abs(values[key]) > MAX_LAT:
            reasons.append(f"{key} {values[key]} is beyond the Web-Mercator limit of +-{MAX_LAT:.4f} degrees; "
                           "the tile index cannot hold it")
    for key in ("min_lon", "max_lon"):
        if not -180 <= values[key] <= 180:
            reasons.append(f"{key} {values[key]} is outside [-180, 180]")
    if min_lat >= max_lat:
        reasons.append(f"min_lat {min_lat} must be below max_lat {max_lat}")
    elif max_lat - min_lat < MIN_SPAN_DEG:
        reasons.append(f"the box is degenerate: {max_lat - min_lat:.2e} degrees of latitude")
    if min_lon >= max_lon:
        reasons.append(f"min_lon {min_lon} must be below max_lon {max_lon}; a box across the antimeridian "
                       "is not supported: register it as two regions")
    elif max_lon - min_lon < MIN_SPAN_DEG:
        reasons.append(f"the box is degenerate: {max_lon - min_lon:.2e} degrees of longitude")
    return reasons


def sphere_area(b: BBoxTuple) -> float:
    """Area of the box on the unit sphere (steradians): exact for lat/lon boxes."""
    return (math.sin(math.radians(b.max_lat)) - math.sin(math.radians(b.min_lat))) * math.radians(b.max_lon - b.min_lon)


def _corner_tiles(b: BBoxTuple, zoom: int) -> tuple[mercantile.Tile, mercantile.Tile]:
    # Closed box: a point on the east or south edge must land in a covering tile, so no
    # epsilon is taken off the far corner (mercantile.tiles does that, for open boxes).
    return mercantile.tile(b.min_lon, b.max_lat, zoom), mercantile.tile(b.max_lon, b.min_lat, zoom)


def tile_count(b: BBoxTuple, zoom: int) -> int:
    ul, lr = _corner_tiles(b, zoom)
    return (lr.x - ul.x + 1) * (lr.y - ul.y + 1)


def covering_tiles(b: BBoxTuple, zoom: int) -> tuple[mercantile.Tile, ...]:
    ul, lr = _corner_tiles(b, zoom)
    return tuple(mercantile.Tile(x, y, zoom) for x in range(ul.x, lr.x + 1) for y in range(ul.y, lr.y + 1))


def index_zoom(b: BBoxTuple, max_tiles: int = MAX_TILES) -> int:
    """The deepest zoom at which at most `max_tiles` tiles cover the box (binary search:
    the count never falls as the zoom rises)."""
    lo, hi = 0, MAX_ZOOM  # zoom 0 is one tile, so lo always qualifies
    while lo < hi:
        mid = (lo + hi + 1) // 2
        if tile_count(b, mid) <= max_tiles:
            lo = mid
        else:
            hi = mid - 1
    return lo


def bucket_key(tile: mercantile.Tile) -> int:
    return (tile.z << _ZSHIFT) | (tile.x << MAX_ZOOM) | tile.y


def coarse_key(entry_zoom: int, tile: mercantile.Tile) -> int:
    """Key of the coarse bucket holding regions indexed at `entry_zoom` under `tile`."""
    return (entry_zoom << 56) | bucket_key(tile)


def coarse_tiles(entry: IndexEntry) -> set[mercantile.Tile]:
    zc = max(entry.zoom - COARSE_STEP, 0)
    return {mercantile.parent(t, zoom=zc) if zc < t.z else t for t in entry.tiles}


def make_entry(key: str, bbox: Iterable[float], value: Any = None) -> IndexEntry:
    b = BBoxTuple(*map(float, bbox))
    reasons = bbox_problems(*b)
    if reasons:
        raise ValueError(f"region {key!r}: " + "; ".join(reasons))
    zoom = index_zoom(b)
    return IndexEntry(key, b, sphere_area(b), zoom, covering_tiles(b, zoom), value)


def _specific_first(entry: IndexEntry) -> tuple:
    # smallest area first; a deeper zoom breaks ties, then the key, so the order is total
    return (entry.area, -entry.zoom, entry.key)


class TileIndex:
    """key -> region box (+ a value returned by the queries). Adding a key again replaces it."""

    def __init__(self) -> None:
        self._entries: dict[str, IndexEntry] = {}
        self._buckets: dict[int, tuple[IndexEntry, ...]] = {}
        # for resolve_bbox only, which takes the lock: plain dicts, O(1) to add and remove
        self._coarse: dict[int, dict[str, IndexEntry]] = {}
        self._by_zoom: dict[int, dict[str, IndexEntry]] = {}  # zoom -> the regions indexed at it
        self._zooms: tuple[int, ...] = ()  # populated zooms, deepest first
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self._entries)

    def __contains__(self, key: str) -> bool:
        return key in self._entries

    def get(self, key: str) -> IndexEntry | None:
        return self._entries.get(key)

    def stats(self) -> IndexStats:
        return IndexStats(len(self._entries), len(self._buckets), self._zooms)

    # -- writes

    def add(self, key: str, bbox: Iterable[float], value: Any = None) -> IndexEntry:
        entry = make_entry(key, bbox, value)  # validate before touching anything
        with self._lock:
            self._remove_locked(key)
            for tile in entry.tiles:
                bk = bucket_key(tile)
                self._buckets[bk] = self._buckets.get(bk, ()) + (entry,)
            for tile in coarse_tiles(entry):
                self._coarse.setdefault(coarse_key(entry.zoom, tile), {})[key] = entry
            self._entries[key] = entry
            self._zoom_add(entry)
        return entry

    def remove(self, key: str) -> bool:
        with self._lock:
            return self._remove_locked(key)

    def clear(self) -> None:
        with self._lock:
            self._entries, self._buckets, self._coarse, self._by_zoom, self._zooms = {}, {}, {}, {}, ()

    def _remove_locked(self, key: str) -> bool:
        entry = self._entries.pop(key, None)
        if entry is None:
            return False
        for tile in entry.tiles:
            bk = bucket_key(tile)
            rest = tuple(e for e in self._buckets.get(bk, ()) if e.key != key)
            if rest:
                self._buckets[bk] = rest
            else:
                self._buckets.pop(bk, None)
        for tile in coarse_tiles(entry):
            ck = coarse_key(entry.zoom, tile)
            coarse = self._coarse[ck]
            del coarse[key]
            if not coarse:
                del self._coarse[ck]
        level = self._by_zoom[entry.zoom]
        del level[key]
        if not level:  # the zoom vanished
            del self._by_zoom[entry.zoom]
            self._zooms = tuple(sorted(self._by_zoom, reverse=True))
        return True

    def _zoom_add(self, entry: IndexEntry) -> None:
        level = self._by_zoom.get(entry.zoom)
        if level is None:  # a zoom appeared
            level = self._by_zoom[entry.zoom] = {}
            self._zooms = tuple(sorted(self._by_zoom, reverse=True))
        level[entry.key] = entry

    # -- reads

    def resolve_entries(self, lat: float, lon: float) -> list[IndexEntry]:
        """Entries whose box contains the point (edges included), most specific first."""
        if not (-MAX_LAT <= lat <= MAX_LAT and -180.0 <= lon <= 180.0):
            return []  # no region is indexed there (and NaN fails both tests)
        t = mercantile.tile(lon, lat, MAX_ZOOM)
        buckets = self._buckets
        found: list[IndexEntry] = []
        for z in self._zooms:
            d = MAX_ZOOM - z
            bucket = buckets.get((z << _ZSHIFT) | ((t.x >> d) << MAX_ZOOM) | (t.y >> d))
            if bucket:
                for e in bucket:
                    b = e.bbox
                    if b.min_lat <= lat <= b.max_lat and b.min_lon <= lon <= b.max_lon:
                        found.append(e)
        # a region sits in one bucket per zoom at most for a given point, so no duplicates
        if len(found) > 1:
            found.sort(key=_specific_first)
        return found

    def resolve(self, lat: float, lon: float) -> list[Any]:
        return [e.value for e in self.resolve_entries(lat, lon)]

    def overlapping_entries(self, min_lat: float, min_lon: float, max_lat: float, max_lon: float) -> list[IndexEntry]:
        """Entries whose box overlaps the query box (touching counts), most specific first.

        Per populated zoom it looks up the query's tiles when they are few, else the
        query's tiles COARSE_STEP zooms up in the coarse buckets, else (a continent over
        campuses) scans that zoom's regions: the cheapest of the three.
        """
        reasons = bbox_problems(min_lat, min_lon, max_lat, max_lon)
        if reasons:
            raise ValueError("query box: " + "; ".join(reasons))
        q = BBoxTuple(min_lat, min_lon, max_lat, max_lon)
        with self._lock:  # a listing, not the hot path: it may read the mutable structures
            seen = self._overlapping_locked(q)
        return sorted(seen.values(), key=_specific_first)

    def _overlapping_locked(self, q: BBoxTuple) -> dict[str, IndexEntry]:
        seen: dict[str, IndexEntry] = {}
        buckets = self._buckets
        for z in self._zooms:
            level = self._by_zoom.get(z, {})
            zc = max(z - COARSE_STEP, 0)
            if tile_count(q, z) <= min(_DIRECT_TILES, len(level) * MAX_TILES):
                candidates: Iterable[IndexEntry] = (
                    e for t in covering_tiles(q, z) for e in buckets.get(bucket_key(t), ()))
            elif tile_count(q, zc) <= len(level):
                coarse = self._coarse
                candidates = (e for t in covering_tiles(q, zc) for e in coarse.get(coarse_key(z, t), {}).values())
            else:
                candidates = list(level.values())
            for e in candidates:
                b = e.bbox
                if b.min_lat <= q.max_lat and q.min_lat <= b.max_lat and b.min_lon <= q.max_lon and q.min_lon <= b.max_lon:
                    seen[e.key] = e
        return seen

    def resolve_bbox(self, min_lat: float, min_lon: float, max_lat: float, max_lon: float) -> list[Any]:
        return [e.value for e in self.overlapping_entries(min_lat, min_lon, max_lat, max_lon)]
