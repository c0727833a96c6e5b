"""The latent map: a region's training frames as (encoder mu, RTK position) pairs.

One structure, two uses:
  nearest(mu)                  - the retrieval baseline: the most similar frame anywhere
  refine(mu, lat, lon, radius) - the served fix: the most similar frames near the sequence
                                 head's fix (a gate that grows with its reported radius),
                                 softmax-averaged; refine_many does a micro-batch's fixes at once

A map of more than INDEX_MIN_FRAMES frames answers its whole-map lookups (`nearest`, `ranked` over
the whole map, a gate that covers most of it) from a SimilarityIndex built at load: the index names
INDEX_CANDIDATES frames, and their similarities are computed exactly. A smaller map scans, exactly.

Why refine: a regressor interpolates a position from appearance and lands about a metre off;
a lookup among frames recorded with RTK at the same place lands within the spacing of those
frames, but alone it jumps across the region whenever two places look alike. The head's fix
bounds the search, which removes the jumps, and the map sharpens the fix. (Localisation
pipelines pair a coarse prior with retrieval for the same reason.)
"""

from __future__ import annotations

import copy
import math
import zipfile
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pyproj

from strm.bundle.errors import BundleError
from strm.bundle.manifest import MapSettings
from strm.runtime.geo import geodesic_distance_m
from strm.runtime.similarity_index import SimilarityIndex

WGS84_A, WGS84_E2 = 6_378_137.0, 6.69437999014e-3  # semi-major axis (m), first eccentricity squared

MAX_MAP_BYTES = 1 << 30  # uncompressed; refuses a map that would inflate past this in memory

# Matches whose spread sizes the reported radius (at least k).
SPREAD_MATCHES = 8

# The smallest radius the refined fix reports: matches that coincide still only know the
# position to about the spacing of the mapped frames.
RADIUS_FLOOR_M = 0.1

# A batch's gated searches run in groups of at most this many candidate frames (a fix with more
# alone), so that fixes whose gates each cover a big map hold one gate's arrays at a time.
GROUP_CANDIDATES = 1 << 16

# Cell size of the spatial index `within` searches: a gated search reads the frames of the cells
# its disk touches, so its cost follows the frames near the fix, not the size of the map.
CELL_M = 25.0

# Maps with more frames than this build a SimilarityIndex at load for their whole-map lookups.
# Smaller ones scan, exactly: the maps bundles are evaluated with (and the retrieval baselines',
# at most 20,000 frames) answer as they always have.
INDEX_MIN_FRAMES = 50_000

# Frames a whole-map lookup takes from the index and compares exactly: several times the matches an
# answer reads (SPREAD_MATCHES), so that a gate which drops some of them still keeps enough.
INDEX_CANDIDATES = 64

# A stream's previous served fix counts for the agreement radius (MapSettings.agree_speed_mps) only
# while it is at most this many of the bundle's frame intervals older than the fix: over a longer gap
# a jump to a look-alike place divides down to the speed of a car. An older one, one at the same time
# or later (a resent or out-of-order frame), or none (a stream's first fix) leaves the jump unknown,
# and an unknown jump counts as one that does not agree.
AGREE_GAP_INTERVALS = 3


def jump_rates(dt_s, prev_lat, prev_lon, lat, lon, max_gap_s: float) -> np.ndarray:
    """(n,) m/s from each previous served fix (prev_lat, prev_lon) to its fix (lat, lon) dt_s seconds
    later: the geodesic distance over dt_s; NaN (unknown) where dt_s is not in (0, max_gap_s] or a
    position is not finite. The runtime (LatentMap.agreed) and export (map_builder.refine_track) both
    read a jump here, so that the fit sees what a stream is served."""
    dt_s, prev_lat, prev_lon, lat, lon = np.broadcast_arrays(
        *(np.asarray(a, np.float64) for a in (dt_s, prev_lat, prev_lon, lat, lon)))
    known = (dt_s > 0) & (dt_s <= max_gap_s) & np.isfinite(prev_lat) & np.isfinite(prev_lon) \
        & np.isfinite(lat) & np.isfinite(lon)
    rates = np.full(dt_s.shape, np.nan)
    if known.any():
        rates[known] = geodesic_distance_m(prev_lat[known], prev_lon[known], lat[known], lon[known]) / dt_s[known]
    return rates


class MapTrack(NamedTuple):
    """A stream's served fixes as the map's radius reads them (MapSettings.agree_speed_mps,
    steady_radius_scale): the last one, the one before it, and the exponentially weighted mean square
    of the fixes' wobble about a steady course (NaN: unknown)."""

    t: float
    lat: float
    lon: float
    t0: float = math.nan
    lat0: float = math.nan
    lon0: float = math.nan
    wobble_ms: float = math.nan  # m^2


def as_track(previous) -> MapTrack | None:
    """A stream's previous fix as a MapTrack: a MapTrack, a served fix (t, lat, lon, ...), or None."""
    if previous is None or isinstance(previous, MapTrack):
        return previous
    return MapTrack(float(previous[0]), float(previous[1]), float(previous[2]))


def course_residual_m(track: MapTrack | None, t: float, lat: float, lon: float, max_gap_s: float) -> float:
    """Metres from (lat, lon) at time t to where the track's last two fixes, held at their velocity,
    put it; NaN (unknown) with fewer than two fixes, after a gap of more than max_gap_s, or where a
    position is not finite."""
    if track is None or not (0 < t - track.t <= max_gap_s and 0 < track.t - track.t0 <= max_gap_s):
        return math.nan
    if not all(math.isfinite(v) for v in (lat, lon, track.lat, track.lon, track.lat0, track.lon0)):
        return math.nan
    before, now = _east_north(track, track.lat0, track.lon0), _east_north(track, lat, lon)
    predicted = -before * ((t - track.t) / (track.t - track.t0))
    return float(np.hypot(*(now - predicted)))


def _east_north(origin: MapTrack, lat: float, lon: float) -> np.ndarray:
    """East, north metres of (lat, lon) from the track's last fix, on the WGS84 ellipsoid's tangent
    plane there (its radii of curvature): a course residual is a few metres to a few hundred, where
    this is far finer than the fixes, and a stream's every fix reads it (a projection built per fix
    would cost more than the lookup)."""
    phi = math.radians(origin.lat)
    w = 1.0 - WGS84_E2 * math.sin(phi) ** 2
    prime_vertical, meridian = WGS84_A / math.sqrt(w), WGS84_A * (1.0 - WGS84_E2) / w ** 1.5
    return np.array([math.radians(lon - origin.lon) * prime_vertical * math.cos(phi),
                     math.radians(lat - origin.lat) * meridian])


def advanced(track: MapTrack | None, t: float, lat: float, lon: float, max_gap_s: float,
             decay: float) -> MapTrack:
    """The track after its stream's fix (t, lat, lon): the wobble's mean square takes the fix's course
    residual with weight `decay` (the first known one alone), and is unknown again after a gap. A fix
    no later than the track's last (a resent or out-of-order frame) leaves it as it is."""
    if track is not None and not t > track.t:
        return track
    residual = course_residual_m(track, t, lat, lon, max_gap_s)
    if track is None or not math.isfinite(residual):
        ms = math.nan
    elif math.isfinite(track.wobble_ms):
        ms = decay * residual ** 2 + (1.0 - decay) * track.wobble_ms
    else:
        ms = residual ** 2
    if track is None:
        return MapTrack(float(t), float(lat), float(lon))
    return MapTrack(float(t), float(lat), float(lon), track.t, track.lat, track.lon, ms)


def agreeing(params: MapSettings, jump_mps) -> np.ndarray:
    """(n,) bool: the fixes whose jump rate (m/s, NaN: unknown) agrees with their stream's previous fix
    under `params` (at most agree_speed_mps); none where `params` do not read agreement."""
    jump_mps = np.asarray(jump_mps, np.float64)
    if params.agree_speed_mps is None:
        return np.zeros(jump_mps.shape, bool)
    with np.errstate(invalid="ignore"):
        return np.isfinite(jump_mps) & (jump_mps <= params.agree_speed_mps)


def similarity_growth(slope: float | None, similarity: np.ndarray) -> np.ndarray:
    """(n,) how a radius grows as the best match looks less alike: exp(slope x (1 - similarity)), ones
    without a slope; an unknown similarity counts as none at all."""
    similarity = np.asarray(similarity, np.float64)
    if slope is None:
        return np.ones(similarity.shape)
    return np.exp(slope * (1.0 - np.clip(np.nan_to_num(similarity, nan=0.0), -1.0, 1.0)))


def radius_scales(params: MapSettings, similarity: np.ndarray, jump_mps: np.ndarray | None = None,
                  spread_m: np.ndarray | None = None, wobble_m: np.ndarray | None = None) -> np.ndarray:
    """(n,) the scale from each match's spread to its reported radius (which is the scale x
    hypot(spread, RADIUS_FLOOR_M)), for best matches this similar (n,): one scale; one that grows as
    the match looks less alike (`radius_similarity_slope`); or, where `params` set a confident
    similarity, another below it. Where `params` read agreement (`agree_speed_mps`), a fix whose jump
    rate `jump_mps` (n,) (None or NaN: unknown) agrees reports radius_scale and any other
    jump_radius_scale, grown by the slope where one is given. Where they read the course
    (`steady_radius_scale`), a fix of known wobble `wobble_m` (n,) and spread `spread_m` (n,) reports
    steady_radius_scale x hypot(RADIUS_FLOOR_M, wobble[, spread]), any other radius_scale x the spread,
    both grown by the slope where one is given."""
    similarity = np.asarray(similarity, np.float64)
    if params.reads_course and params.steady_radius_scale is not None:
        nan = np.full(similarity.shape, np.nan)
        wobble = nan if wobble_m is None else np.asarray(wobble_m, np.float64)
        spread = nan if spread_m is None else np.asarray(spread_m, np.float64)
        known = np.isfinite(wobble) & np.isfinite(spread)
        base = np.hypot(RADIUS_FLOOR_M, np.where(known, wobble, 0.0))
        if params.steady_reads_spread:
            base = np.hypot(base, np.where(known, spread, 0.0))
        steady = params.steady_radius_scale * base / np.hypot(np.where(known, spread, 0.0), RADIUS_FLOOR_M)
        return np.where(known, steady, params.radius_scale) * similarity_growth(params.radius_similarity_slope, similarity)
    if params.agree_speed_mps is not None and params.jump_radius_scale is not None:
        jump_mps = np.full(similarity.shape, np.nan) if jump_mps is None else np.asarray(jump_mps, np.float64)
        jumping = params.jump_radius_scale * similarity_growth(params.radius_similarity_slope, similarity)
        return np.where(agreeing(params, jump_mps), params.radius_scale, jumping)
    if params.radius_similarity_slope is not None:
        return params.radius_scale * similarity_growth(params.radius_similarity_slope, similarity)
    if params.confident_similarity is None or params.unsure_radius_scale is None:
        return np.full(similarity.shape, params.radius_scale)
    return np.where(similarity >= params.confident_similarity, params.radius_scale, params.unsure_radius_scale)


class RefinedFix(NamedTuple):
    lat: float
    lon: float
    h_acc_m: float
    similarity: float = math.nan  # of the best match (its confidence, MapSettings.confident_similarity)
    spread_m: float = math.nan  # of the matches (MapMatch.spread_m): h_acc_m is a scale x hypot(spread, floor)
    # m/s from the stream's previous served fix (LatentMap.agreed); NaN: unknown, or not read by this map
    jump_mps: float = math.nan
    # metres the stream's fixes stray from a steady course, this one included (LatentMap.agreed); NaN: unknown
    wobble_m: float = math.nan


class MapMatch(NamedTuple):
    lat: float
    lon: float
    spread_m: float  # RMS distance of the SPREAD_MATCHES best matches from the answer
    similarity: float  # cosine similarity of the best match
    candidates: int  # mapped frames searched


class LocalMetres:
    """East/north metres about a centre: pyproj's azimuthal equidistant projection, exact in
    distance from the centre and far finer than a metre over any region a model covers."""

    def __init__(self, lat0: float, lon0: float):
        local = pyproj.CRS.from_proj4(f"+proj=aeqd +lat_0={lat0} +lon_0={lon0} +datum=WGS84 +units=m")
        self._to_xy = pyproj.Transformer.from_crs("EPSG:4326", local, always_xy=True)

    def to_xy(self, lat, lon) -> np.ndarray:
        """(..., 2) east, north metres."""
        lat, lon = np.asarray(lat, np.float64), np.asarray(lon, np.float64)
        if lat.size == 1 and lon.size == 1:
            # one point: pyproj's scalar call is about 6x cheaper than its array path
            x, y = self._to_xy.transform(float(lon.flat[0]), float(lat.flat[0]))
            return np.array([x, y]).reshape((lat if lat.ndim >= lon.ndim else lon).shape + (2,))
        x, y = self._to_xy.transform(lon, lat)
        return np.stack([x, y], axis=-1)

    def to_latlon(self, xy: np.ndarray | tuple[float, float]) -> tuple[float, float]:
        lon, lat = self._to_xy.transform(float(xy[0]), float(xy[1]), direction="INVERSE")
        return float(lat), float(lon)

    def to_latlon_many(self, x: list[float], y: list[float]) -> tuple[list[float], list[float]]:
        """B east, north metres -> B lat, lon."""
        if len(x) == 1:  # see to_xy
            lat, lon = self.to_latlon((x[0], y[0]))
            return [lat], [lon]
        lon, lat = self._to_xy.transform(np.array(x), np.array(y), direction="INVERSE")
        return lat.tolist(), lon.tolist()


class LatentMap:
    def __init__(self, descriptors: np.ndarray, lat: np.ndarray, lon: np.ndarray, params: MapSettings = MapSettings(),
                 heading: np.ndarray | None = None):
        descriptors = np.asarray(descriptors, dtype=np.float32)
        lat, lon = np.asarray(lat, np.float64), np.asarray(lon, np.float64)
        if descriptors.ndim != 2 or len(descriptors) == 0 or lat.shape != (len(descriptors),) or lon.shape != lat.shape:
            raise ValueError(f"a latent map needs descriptors (N, D) and lat, lon (N,), got {descriptors.shape}, "
                             f"{lat.shape}, {lon.shape}")
        if not (np.isfinite(descriptors).all() and np.isfinite(lat).all() and np.isfinite(lon).all()):
            raise ValueError("a latent map's descriptors and positions must be finite")
        if heading is not None:
            heading = np.asarray(heading, np.float64)
            if heading.shape != lat.shape or not np.isfinite(heading).all():
                raise ValueError(f"a latent map's headings must be finite (N,), got {heading.shape}")
        self.heading = heading  # (N,) degrees clockwise from true north, or None
        norms = np.linalg.norm(descriptors, axis=1, keepdims=True)
        # Stored as float16 (half the file); held as those float16 values widened to float32, because
        # numpy has no fast float16 product and widening the whole map per query costs more than
        # the query (a global search over 7,000 thumbnails: 20 ms against 2 ms).
        self.descriptors = (descriptors / np.maximum(norms, 1e-12)).astype(np.float16).astype(np.float32)  # (N, D)
        self.lat, self.lon = lat, lon
        self.params = params
        self.local = LocalMetres(float(np.median(lat)), float(np.median(lon)))
        self.xy = self.local.to_xy(lat, lon)  # (N, 2)
        self.index = GridIndex(self.xy, CELL_M)
        # derived from the descriptors, never stored: the file stays the arrays above
        self.similarity_index = SimilarityIndex(self.descriptors) if len(self) > INDEX_MIN_FRAMES else None

    def __len__(self) -> int:
        return len(self.lat)

    def with_params(self, params: MapSettings) -> LatentMap:
        """The same frames (arrays and similarity index shared, not copied) under other settings."""
        other = copy.copy(self)
        other.params = params
        return other

    @property
    def dim(self) -> int:
        return self.descriptors.shape[1]

    @property
    def nbytes(self) -> int:
        extra = (self.heading.nbytes if self.heading is not None else 0) + (
            self.similarity_index.nbytes if self.similarity_index is not None else 0)
        return self.descriptors.nbytes + self.xy.nbytes + self.lat.nbytes + self.lon.nbytes + extra

    # -- queries

    def nearest(self, mu: np.ndarray, k: int = 1) -> MapMatch:
        """The most similar frame of the whole map (k > 1: the k best, softmax-averaged)."""
        if self.similarity_index is None:
            idx = np.arange(len(self))
            found = self._matches(idx, np.zeros(len(idx), np.intp), 1, k, self._similarities(mu))[0]
        else:
            idx = self.similarity_index.top(self._unit(mu), max(INDEX_CANDIDATES, k))
            found = self._matches(idx, np.zeros(len(idx), np.intp), 1, k, self._similarities(mu, idx))[0]
        if found is None:
            raise ValueError("the latent map holds no frame")
        return found

    def within(self, lat: float, lon: float, radius_m: float) -> np.ndarray:
        """Indices of the mapped frames within radius_m of (lat, lon), ascending."""
        centre = self.local.to_xy(lat, lon)
        inside, _ = self._gated(centre[None], [float(radius_m)], [self.index.candidates(centre, radius_m)])
        return inside

    def gate_m(self, head_radius_m: float) -> float:
        """The search radius around a head fix that reports head_radius_m."""
        p = self.params
        return max(p.gate_factor * float(head_radius_m), p.min_gate_m) if np.isfinite(head_radius_m) else p.min_gate_m

    def similarities(self, mu: np.ndarray) -> np.ndarray:
        """(N,) cosine similarity of a frame's descriptor with every mapped frame: compute once per
        frame and hand to `ranked` and `refine`, which otherwise compute their own."""
        return self._similarities(mu)

    def ranked(self, mu: np.ndarray | None, n: int, candidates: np.ndarray | None = None,
               sims: np.ndarray | None = None) -> np.ndarray:
        """Indices of the n most similar mapped frames (among `candidates`, default all), best first.
        `sims`: the frame's `similarities`, when already at hand (else `mu` is compared)."""
        if sims is not None:
            sims = sims if candidates is None else sims[candidates]
        else:
            if mu is None:
                raise ValueError("ranked needs the frame's descriptor (mu) or its similarities (sims)")
            if candidates is None and self.similarity_index is not None and n > 0:
                candidates = self.similarity_index.top(self._unit(mu), max(INDEX_CANDIDATES, n))
            sims = self._similarities(mu, candidates)
        candidates = np.arange(len(self)) if candidates is None else np.asarray(candidates)
        if len(candidates) == 0 or n <= 0:
            return np.zeros(0, np.int64)
        n = min(n, len(candidates))
        top = np.argpartition(-sims, n - 1)[:n] if n < len(candidates) else np.arange(len(candidates))
        return candidates[top[np.argsort(-sims[top], kind="stable")]]

    def search(self, mu: np.ndarray, lat: float, lon: float, radius_m: float,
               sims: np.ndarray | None = None) -> MapMatch | None:
        """The softmax-weighted mean position of the k most similar frames within radius_m of
        (lat, lon); None when no mapped frame lies that close."""
        return self.search_many(np.asarray(mu)[None], [lat], [lon], [radius_m], None if sims is None else [sims])[0]

    def search_many(self, queries: np.ndarray, lat, lon, radius_m, sims: list[np.ndarray] | None = None,
                    ) -> list[MapMatch | None]:
        """`search` for B fixes at once: queries (B, D), lat, lon, radius_m (B,); `sims`: each query's
        `similarities`, or None. Each fix's answer is the one it gets alone; a micro-batch costs a
        few array calls per fix instead of a dozen."""
        centres = self.local.to_xy(np.asarray(lat, np.float64), np.asarray(lon, np.float64)).reshape(-1, 2)  # (B, 2)
        radii = [float(r) for r in radius_m]
        if sims is None:
            q = np.asarray(queries, np.float32).reshape(len(centres), -1)
            if q.shape[1] != self.dim:
                raise ValueError(f"the query descriptor has {q.shape[1]} values, the map's descriptors {self.dim}")
            q = q / np.maximum(np.sqrt(np.einsum("ij,ij->i", q, q)), 1e-12)[:, None]  # (B, D)
        near = [self.index.candidates(c, r) for c, r in zip(centres, radii)]  # None: the disk covers most of the map
        if sims is None and self.similarity_index is not None:
            enough = max(self.params.k, SPREAD_MATCHES)  # the matches an answer reads
            for b in [b for b, n in enumerate(near) if n is None]:
                # The index finds a frame's look-alikes, not the best of what is left once they are
                # gated out: its candidates answer only when its best matches all lie in the disk.
                top = self.similarity_index.top(q[b], INDEX_CANDIDATES)
                best = top[np.argsort(-(self.descriptors[top] @ q[b]), kind="stable")[:enough]]
                d = self.xy[best] - centres[b]
                if len(best) == enough and bool((np.einsum("ij,ij->i", d, d) <= radii[b] * radii[b]).all()):
                    near[b] = top
        sizes = [len(self) if n is None else len(n) for n in near]
        matches: list[MapMatch | None] = []
        lo = 0
        while lo < len(near):
            hi, total = lo + 1, sizes[lo]
            while hi < len(near) and total + sizes[hi] <= GROUP_CANDIDATES:
                total, hi = total + sizes[hi], hi + 1
            idx, seg = self._gated(centres[lo:hi], radii[lo:hi], near[lo:hi])
            bounds = seg.searchsorted(range(hi - lo + 1)).tolist()
            parts = [idx[bounds[b]:bounds[b + 1]] for b in range(hi - lo)]
            s = [self.descriptors[part] @ q[lo + b] if sims is None else sims[lo + b][part]
                 for b, part in enumerate(parts)]  # each fix's own product, as alone
            matches += self._matches(idx, seg, hi - lo, self.params.k, s[0] if len(s) == 1 else np.concatenate(s))
            lo = hi
        return matches

    def refine(self, mu: np.ndarray, lat: float, lon: float, head_radius_m: float,
               sims: np.ndarray | None = None) -> RefinedFix | None:
        """The head's fix (lat, lon, reported radius) refined by the frames around it; None when no
        mapped frame is near, or when this map does not refine (`params.refine` False)."""
        return self.refine_many(np.asarray(mu)[None], [lat], [lon], [head_radius_m],
                                None if sims is None else [sims])[0]

    def refine_many(self, queries: np.ndarray, lat, lon, head_radius_m, sims: list[np.ndarray] | None = None,
                    ) -> list[RefinedFix | None]:
        """`refine` for B fixes at once (a micro-batch of many streams): queries (B, D), lat, lon,
        head_radius_m (B,); `sims`: each query's `similarities`, or None. The map is stateless: each
        fix's radius is that of a fix with no previous one (under an agreement model, one that does
        not agree); `agreed` gives it the radius of its jump from its stream's previous fix."""
        if not self.params.refine:
            return [None] * len(lat)
        matches = self.search_many(queries, lat, lon, [self.gate_m(r) for r in head_radius_m], sims)
        return [None if m is None else RefinedFix(m.lat, m.lon, self.radius_scale_of(m.similarity)
                                                  * math.hypot(m.spread_m, RADIUS_FLOOR_M), m.similarity, m.spread_m)
                for m in matches]

    @property
    def reads_agreement(self) -> bool:
        """Whether a refined fix's radius depends on its stream's previous fix (`agreed`)."""
        return self.params.agree_speed_mps is not None and self.params.jump_radius_scale is not None

    @property
    def reads_stream(self) -> bool:
        """Whether a refined fix's radius depends on its stream's earlier fixes (`agreed`)."""
        return self.reads_agreement or self.params.reads_course

    def followed(self, previous, t: float, lat: float, lon: float, max_gap_s: float) -> MapTrack:
        """The stream's track (`previous`: a MapTrack, a served fix (t, lat, lon, ...) or None) after
        its served fix (t, lat, lon), as this map's radius reads it."""
        return advanced(as_track(previous), t, lat, lon, max_gap_s, self.params.steady_decay or 1.0)

    def agreed(self, fix: RefinedFix, t: float, previous, max_gap_s: float) -> RefinedFix:
        """The refined fix at time t with the radius its stream's earlier fixes give it: its jump from
        the previous served fix (`previous`: a MapTrack, a served fix (t, lat, lon, ...), or None),
        which counts when at most max_gap_s older (jump_rates), and its course's wobble (`followed`).
        Unchanged where this map's radius reads neither."""
        if not self.reads_stream:
            return fix
        track = as_track(previous)
        jump = wobble = math.nan
        if track is not None:
            jump = float(jump_rates(float(t) - track.t, track.lat, track.lon, fix.lat, fix.lon, max_gap_s))
        if self.params.reads_course:
            wobble = math.sqrt(self.followed(track, t, fix.lat, fix.lon, max_gap_s).wobble_ms)
        return fix._replace(h_acc_m=self.radius_scale_of(fix.similarity, jump, fix.spread_m, wobble)
                            * math.hypot(fix.spread_m, RADIUS_FLOOR_M), jump_mps=jump, wobble_m=wobble)

    def radius_scale_of(self, similarity: float, jump_mps: float = math.nan, spread_m: float = math.nan,
                        wobble_m: float = math.nan) -> float:
        """The scale from a match's spread to its reported radius, for a best match this similar, a
        fix that jumped this fast from its stream's previous one and whose course wobbles this much
        (NaN: unknown)."""
        return float(radius_scales(self.params, np.array([similarity]), np.array([jump_mps]),
                                   np.array([spread_m]), np.array([wobble_m]))[0])

    def _unit(self, mu: np.ndarray) -> np.ndarray:
        """The query descriptor (D,) scaled to unit length."""
        q = np.asarray(mu, dtype=np.float32).ravel()
        if q.shape != (self.dim,):
            raise ValueError(f"the query descriptor has {q.size} values, the map's descriptors {self.dim}")
        return q / max(float(np.linalg.norm(q)), 1e-12)

    def _similarities(self, mu: np.ndarray, candidates: np.ndarray | None = None) -> np.ndarray:
        """Cosine similarity of the query with the mapped frames at `candidates` (None: all)."""
        q = self._unit(mu)
        rows = self.descriptors if candidates is None else self.descriptors[candidates]
        return rows @ q  # (C,)

    def _gated(self, centres: np.ndarray, radii: list[float], near: list[np.ndarray | None],
               ) -> tuple[np.ndarray, np.ndarray]:
        """The mapped frames among near[b] (None: all) within radii[b] of centres[b] (local metres,
        (B, 2)): their indices, ascending within each b, and b for each (M,), grouped by b in order."""
        near_all = [np.arange(len(self)) if n is None else n for n in near]
        if len(near_all) == 1:
            idx, seg = near_all[0], np.zeros(len(near_all[0]), np.intp)
            d = self.xy[idx] - centres[0]  # (M, 2)
            keep = np.einsum("ij,ij->i", d, d) <= radii[0] * radii[0]
        else:
            idx, seg = np.concatenate(near_all), np.repeat(np.arange(len(near_all)), [len(n) for n in near_all])
            d = self.xy[idx] - centres[seg]  # (M, 2)
            r = np.asarray(radii, np.float64)
            keep = np.einsum("ij,ij->i", d, d) <= (r * r)[seg]
        return idx[keep], seg[keep]

    def _matches(self, idx: np.ndarray, seg: np.ndarray, n_queries: int, k: int, sims: np.ndarray,
                 ) -> list[MapMatch | None]:
        """For each query b, the softmax-weighted mean position of the k most similar of its candidates
        (idx where seg == b, grouped by b in order, `sims` their similarities), with the spread of the
        SPREAD_MATCHES best; None for a query without candidates."""
        n_spread = max(k, SPREAD_MATCHES)
        counts = searched = np.bincount(seg, minlength=n_queries)  # (B,)
        many = counts > 4 * n_spread
        if len(idx) > 4 * n_spread and many.any():
            # A query that searches much of a big map: its best by partition first, so that what
            # is sorted below stays the size of the answers.
            starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
            keep = np.ones(len(idx), bool)
            for b in np.flatnonzero(many).tolist():
                lo, hi = int(starts[b]), int(starts[b] + counts[b])
                keep[lo:hi] = False
                keep[lo + np.argpartition(-sims[lo:hi], n_spread - 1)[:n_spread]] = True
            idx, sims = idx[keep], sims[keep]
            counts = np.where(many, n_spread, counts)
        # A few matches per query: Python floats beat a dozen numpy calls on (8, 2) arrays.
        s, points = sims.tolist(), self.xy[idx].tolist()  # (M,), M [x, y]
        found, answers, hi, temperature = [], [], 0, self.params.temperature
        for b, count in enumerate(counts.tolist()):
            lo, hi = hi, hi + count
            if count == 0:
                continue
            # The answer averages the k best; the spread looks a little wider, at the frames that
            # look almost as alike, because how far apart they lie is what makes a match uncertain.
            best = sorted(range(lo, hi), key=s.__getitem__, reverse=True)[:n_spread]  # ties in index order
            top = s[best[0]]
            w = [math.exp((s[j] - top) / temperature) for j in best[:k]]
            total = math.fsum(w)
            cx = math.fsum(wi * points[j][0] for wi, j in zip(w, best)) / total
            cy = math.fsum(wi * points[j][1] for wi, j in zip(w, best)) / total
            spread = math.sqrt(math.fsum((points[j][0] - cx) ** 2 + (points[j][1] - cy) ** 2 for j in best) / len(best))
            found.append(b)
            answers.append((cx, cy, spread, top))
        matches: list[MapMatch | None] = [None] * n_queries
        if found:
            lat, lon = self.local.to_latlon_many([a[0] for a in answers], [a[1] for a in answers])
            for b, la, lo_, (_, _, spread, similarity) in zip(found, lat, lon, answers):
                matches[b] = MapMatch(la, lo_, spread, similarity, int(searched[b]))
        return matches

    # -- the file in a bundle

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        arrays = {"descriptors": self.descriptors.astype(np.float16), "lat": self.lat, "lon": self.lon}
        if self.heading is not None:
            arrays["heading"] = self.heading.astype(np.float32)
        with open(path, "wb") as fh:  # np.savez would append ".npz" to a name without it
            np.savez(fh, **arrays)
        return path

    @staticmethod
    def inspect(path: str | Path, latent_dim: int, frames: int | None = None, chunk_bytes: int = 8 << 20) -> int:
        """What `load` checks, without holding the map: each array's header read from the archive, its
        shape and type against what the manifest says, its size against what that shape needs, and its
        values checked finite a chunk at a time. Memory stays within a few chunks whatever the map
        inflates to (an upload gate must not be made to hold a bomb). Returns the number of frames."""
        path = Path(path)
        wanted = {"descriptors": ((np.float16, np.float32), 2), "lat": ((np.float64,), 1), "lon": ((np.float64,), 1),
                  "heading": ((np.float32, np.float64), 1)}
        try:
            with zipfile.ZipFile(path) as zf:
                members = {info.filename.removesuffix(".npy"): info for info in zf.infolist()}
                if sum(info.file_size for info in members.values()) > MAX_MAP_BYTES:
                    raise BundleError(f"{path}: inflates to {sum(i.file_size for i in members.values())} bytes, "
                                      f"over {MAX_MAP_BYTES}")
                if set(members) not in ({"descriptors", "lat", "lon"}, {"descriptors", "lat", "lon", "heading"}):
                    raise BundleError(f"{path}: expected arrays descriptors, lat, lon (and heading); found "
                                      f"{sorted(members)}")
                n = None
                for name in ("descriptors", "lat", "lon", "heading"):
                    if name not in members:
                        continue
                    with zf.open(members[name]) as fh:
                        version = np.lib.format.read_magic(fh)
                        read_header = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                                       else np.lib.format.read_array_header_2_0)
                        shape, fortran, dtype = read_header(fh)
                        dtypes, ndim = wanted[name]
                        if dtype.type not in dtypes or len(shape) != ndim or fortran or dtype.hasobject:
                            raise BundleError(f"{path}: {name} is {dtype} {shape}, not a plain {ndim}-d array of "
                                              f"{' or '.join(np.dtype(t).name for t in dtypes)}")
                        if name == "descriptors":
                            n = shape[0]
                            if shape[1] != latent_dim:
                                raise BundleError(f"{path}: descriptors have shape {shape}, the model's latent_dim is "
                                                  f"{latent_dim}")
                            if frames is not None and n != frames:
                                raise BundleError(f"{path}: holds {n} frames, the manifest says {frames}")
                        elif shape != (n,):
                            raise BundleError(f"{path}: {name} has shape {shape}, the descriptors {n} rows")
                        size = int(np.prod(shape)) * dtype.itemsize
                        if members[name].file_size != fh.tell() + size:
                            raise BundleError(f"{path}: {name} holds {members[name].file_size - fh.tell()} bytes of "
                                              f"data, its shape {shape} needs {size}")
                        step = max(dtype.itemsize, chunk_bytes // dtype.itemsize * dtype.itemsize)
                        for _ in range(0, size, step):
                            block = np.frombuffer(fh.read(step), dtype)
                            if not np.isfinite(block).all():
                                raise BundleError(f"{path}: {name} holds NaN or infinite values")
        except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
            raise BundleError(f"{path}: not a readable latent map: {exc}") from exc
        if not n:
            raise BundleError(f"{path}: holds no frames")
        return int(n)

    @classmethod
    def load(cls, path: str | Path, latent_dim: int, frames: int | None = None,
             params: MapSettings = MapSettings()) -> LatentMap:
        """Read a bundle's map, refusing anything but the plain arrays it should hold.
        latent_dim is the width its descriptors must have."""
        path = Path(path)
        try:
            with zipfile.ZipFile(path) as zf:
                inflated = sum(info.file_size for info in zf.infolist())
            if inflated > MAX_MAP_BYTES:
                raise BundleError(f"{path}: inflates to {inflated} bytes, over {MAX_MAP_BYTES}")
            with np.load(path, allow_pickle=False) as npz:
                names = set(npz.files)
                if names not in ({"descriptors", "lat", "lon"}, {"descriptors", "lat", "lon", "heading"}):
                    raise BundleError(f"{path}: expected arrays descriptors, lat, lon (and heading); found {sorted(names)}")
                descriptors, lat, lon = npz["descriptors"], npz["lat"], npz["lon"]
                heading = npz["heading"] if "heading" in names else None
        except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
            raise BundleError(f"{path}: not a readable latent map: {exc}") from exc
        if descriptors.ndim != 2 or descriptors.shape[1] != latent_dim:
            raise BundleError(f"{path}: descriptors have shape {descriptors.shape}, the model's latent_dim is {latent_dim}")
        if frames is not None and len(descriptors) != frames:
            raise BundleError(f"{path}: holds {len(descriptors)} frames, the manifest says {frames}")
        try:
            return cls(descriptors, lat, lon, params, heading)
        except ValueError as exc:
            raise BundleError(f"{path}: {exc}") from exc


class GridIndex:
    """The mapped frames bucketed by a square grid of `cell_m` (local metres): the frames whose cell
    meets a disk, in ascending index order, without looking at the others."""

    def __init__(self, xy: np.ndarray, cell_m: float):
        self.cell_m = cell_m
        cells = np.floor(xy / cell_m).astype(np.int64)  # (N, 2)
        self.lo = cells.min(axis=0) if len(cells) else np.zeros(2, np.int64)
        self.shape = (cells.max(axis=0) - self.lo + 1) if len(cells) else np.ones(2, np.int64)
        keys = (cells[:, 0] - self.lo[0]) * self.shape[1] + (cells[:, 1] - self.lo[1])
        self.order = np.argsort(keys, kind="stable")  # frame indices by cell
        self.keys = keys[self.order]
        self.lo_cell, self.n_cells = self.lo.tolist(), self.shape.tolist()  # read once per query

    def candidates(self, centre: np.ndarray, radius_m: float) -> np.ndarray | None:
        point = np.asarray(centre, np.float64).reshape(-1).tolist()
        if len(point) != 2:
            return None
        # Once per fix over a handful of cells: plain Python arithmetic, then one searchsorted,
        # cost a fraction of the same on 2-element arrays.
        (cx, cy), r, c = point, float(radius_m), self.cell_m
        if not (math.isfinite(cx) and math.isfinite(cy) and math.isfinite(r)):
            return None
        (lo_x, lo_y), (n_x, n_y) = self.lo_cell, self.n_cells
        x0, x1 = max(math.floor((cx - r) / c) - lo_x, 0), min(math.floor((cx + r) / c) - lo_x, n_x - 1)
        y0, y1 = max(math.floor((cy - r) / c) - lo_y, 0), min(math.floor((cy + r) / c) - lo_y, n_y - 1)
        if x1 < x0 or y1 < y0:
            return np.zeros(0, np.int64)
        if (x1 - x0 + 1) * (y1 - y0 + 1) * 4 > n_x * n_y:
            return None  # most of the map: a plain scan is as cheap
        columns = [x * n_y for x in range(x0, x1 + 1)]
        bounds = self.keys.searchsorted([col + y0 for col in columns] + [col + y1 + 1 for col in columns]).tolist()
        starts, ends = bounds[:len(columns)], bounds[len(columns):]
        parts = [self.order[a:b] for a, b in zip(starts, ends) if b > a]
        if not parts:
            return np.zeros(0, np.int64)
        return np.sort(parts[0] if len(parts) == 1 else np.concatenate(parts))
