"""The tracker: a particle filter that follows one stream over the region's ground map.

Each particle is a camera pose and velocity hypothesis: (x, y) in the ground map's local
metres, heading, pitch, roll, altitude, and the velocity in the camera's heading frame
(forward, right), so that a camera looking off the direction of travel (a drone's crab, a
side mount) moves as it does. Per frame:
  1. predict   - move every particle by its velocity over the capture-time gap, with noise;
                 a share of them may turn sharply (corners, U-turns) and brake or speed up;
                 pitch, roll and altitude walk within the camera's stated errors;
  2. propose   - while lost (and every `recheck_every` frames while tracking, twice that while tracking
                 well), search the whole ground map for the frame: its ground projection, on a
                 coarse grid, correlated with the map at every place and heading
                 (cv2.matchTemplate); add the latent map's most similar frames (not while
                 tracking well) and the client's prior; refine the best on the full map and put
                 them in as fresh particles (fewer climbed to their peaks while tracking well);
  3. measure   - meet the rays of a grid of the frame's pixels with the ground (the bundle's
                 terrain, else flat) through the camera model (lens distortion included) and
                 correlate the frame with the ground map there (local-contrast normalised, so
                 the day's light and colour drop out); weight by exp(gain x correlation); with a
                 latent map, also by how much the frame looks like the frames recorded near each
                 particle (AppearanceGrid), and for a street-level camera by how well the road
                 ahead moved as the particle did since the last frame (strm.runtime.odometry);
  4. estimate  - the densest cell of particles by weight, its weighted mean and spread;
  5. decide    - found only after the fix has followed its own motion while fitting the map
                 for `found_after` frames; lost otherwise, with a radius that covers the
                 particles (and, before it was ever found, the whole map);
  6. resample  - when the weights have collapsed onto few particles.
The state is a few arrays, so a session can store it and resume on another replica.
"""

from __future__ import annotations

import copy
import math
import threading
from collections.abc import Generator, Sequence
from dataclasses import dataclass, field, fields
from typing import NamedTuple, TypeVar

import cv2
import numpy as np

from strm.bundle.manifest import CameraModel, TrackerSettings
from strm.runtime import framing
from strm.runtime.camera import CameraGeometry, rotations
from strm.runtime.geo import CEP68_PER_SIGMA
from strm.runtime.ground_map import COARSE_FACTOR, GroundMap, local_contrast
from strm.runtime.latent_map import LatentMap
from strm.runtime.odometry import GroundOdometry
from strm.runtime.projection import GroundProjection
from strm.runtime.terrain import GroundHeights
from strm.runtime.thumbnail import luma

__all__ = ["Pose", "Prior", "ScoreRequest", "TrackedFix", "Tracker", "TrackerFrame", "TrackerState"]

NEIGHBOURS = np.ones((3, 3), np.uint8)  # a cell and the eight around it (AppearanceGrid)
SCORE_CHUNK = 256  # poses projected and scored at once: their (poses, compared pixels) arrays stay in cache
X, Y, HEADING, PITCH, ROLL, ALT, VF, VR = range(8)
DIMS = 8
TERRAIN_ITERATIONS = 3  # a ray meets the terrain by this many fixed-point steps from the ground below the camera
ENERGY_CACHE_BYTES = 8 << 20  # the global search's map energies kept per tracker (a few attitudes' worth)
RECENT = 16  # searched poses kept for the next frame's velocities
POLISHED = 8  # searched poses and best particles climbed to their peak each frame
# While the filter tracks well (found a while, following its motion, the frame fitting the map about as well as
# frames have been), it spends less: it climbs half as many poses, searches the whole map half as often, and
# searches around no latent-map matches.
WELL_SCORE = 0.9  # ... fitting at least this share of the typical score
POLISHED_WELL = 4
FRESH_PENALTY = 4.0  # log weight a fresh particle starts below the best one while the filter is tracking
FRESH_PENALTY_LOST = 1.0  # ... and while it is lost
DRIFT_MPS = 3.0  # how fast a lost track's true position drifts from its prediction (speed changes, turns)
LOSE_AFTER = 2  # frames in a row that do not follow or fit before a found fix counts as lost
MIN_SHARE = 0.7  # a fix whose densest cluster holds less of the weight than this is ambiguous: lost
# A particle's fields as a session stores them: position, heading and altitude need float32 (hundreds of metres
# to a centimetre, 360 degrees to a hundredth); pitch and roll (tens of degrees), the velocity (tens of m/s) and
# the log weight fit float16 to a few hundredths. The filter keeps them so rounded, so a resumed session goes on
# exactly as the one it was stored from.
WIDE = [X, Y, HEADING, ALT]
NARROW = [PITCH, ROLL, VF, VR]


class TrackedFix(NamedTuple):
    lat: float
    lon: float
    h_acc_m: float
    heading_deg: float
    score: float  # weighted mean correlation of the frame with the map under the particles
    lost: bool


class ScoreRequest(NamedTuple):
    """What a step of a frame's update asks to have scored: poses against the frame's values at a level."""

    values: np.ndarray  # (P,) the frame's normalised values at `level`
    poses: np.ndarray  # (n, >= 6)
    level: int


R = TypeVar("R")
# A step of a frame's update that yields what it needs scored and is sent the scores, request by request,
# until it returns its result: Tracker.run_scoring drives many side by side, their poses scored together.
Scoring = Generator[list[ScoreRequest], list[np.ndarray], R]


class Prior(NamedTuple):
    """A position the client believes in: WGS84 degrees and its 68 % radius in metres."""

    lat: float
    lon: float
    accuracy_m: float


class TrackerFrame(NamedTuple):
    """One stream's frame for `Tracker.update_many`: its state and what `Tracker.update` takes."""

    state: TrackerState
    t: float
    pixels: np.ndarray
    query: np.ndarray | None = None
    head: tuple[float, float, float] | None = None
    prior: Prior | None = None
    sims: np.ndarray | None = None


@dataclass
class TrackerState:
    """One stream's filter. `particles` is None until the first frame with a proposal."""

    seed: int = 0
    steps: int = 0
    t: float | None = None
    score: float = 0.0
    typical_score: float = 0.0  # a running mean of the score while tracking: what "well" looks like here
    spread_m: float = 0.0  # the last fix's particle spread (radius-68), before the floor, the scale and the lost radius
    estimate: tuple[float, float, float] | None = None  # x, y, heading of the last fix
    streak: int = 0  # frames in a row the fix followed its motion and fitted the map
    misses: int = 0  # frames in a row it did not, while tracking
    found_t: float | None = None  # capture time of the last fix that counted as found (since the restart)
    last_search: int = -(10 ** 9)  # `steps` at the last global search
    lost: bool = True
    # The last frame's searched poses (k, 3: x, y, heading) at time t: a fresh pose this frame takes its
    # velocity from the one it most plausibly moved from.
    recent: np.ndarray | None = None  # (k, 3) float32
    particles: np.ndarray | None = None  # (N, 8) float32: x, y, heading, pitch, roll, altitude, v_forward, v_right
    logw: np.ndarray | None = field(default=None, repr=False)  # (N,) float32 log weights
    view: np.ndarray | None = field(default=None, repr=False)  # the last frame's road, top-down (odometry), float16

    _MAGIC = b"STRMTK3\n"
    _MAGIC_V2 = b"STRMTK2\n"  # every particle field and weight float32: read, never written
    _MAGIC_V1 = b"STRMTK1\n"  # (x, y, heading, pitch, speed) particles: read as a filter to start afresh

    def copy(self) -> TrackerState:
        """A copy that shares no array with this state (to put it back with `restore`)."""
        return copy.deepcopy(self)

    def restore(self, saved: TrackerState) -> None:
        """Become `saved` again (a `copy` taken before a frame whose update is not kept), field by field."""
        for f in fields(self):
            setattr(self, f.name, getattr(saved, f.name))

    @property
    def nbytes(self) -> int:
        return (0 if self.particles is None or self.logw is None else self.particles.nbytes + self.logw.nbytes) + \
            (0 if self.recent is None else self.recent.nbytes) + (0 if self.view is None else self.view.nbytes)

    def keep(self, particles: np.ndarray, logw: np.ndarray) -> None:
        """Hold the filter's particles (N, 8) and log weights (N,) as they are stored."""
        P = particles.astype(np.float32)
        P[:, NARROW] = P[:, NARROW].astype(np.float16)
        self.particles, self.logw = P, logw.astype(np.float16).astype(np.float32)

    def to_bytes(self) -> bytes:
        n = 0 if self.particles is None else len(self.particles)
        meta = {"seed": self.seed, "steps": self.steps, "t": self.t, "score": self.score,
                "typical_score": self.typical_score, "spread_m": self.spread_m, "estimate": self.estimate,
                "streak": self.streak, "misses": self.misses, "found_t": self.found_t, "last_search": self.last_search, "lost": self.lost,
                "recent": 0 if self.recent is None else len(self.recent), "n": n,
                "view": None if self.view is None else list(self.view.shape)}
        body = b"" if self.particles is None or self.logw is None else (
            self.particles[:, WIDE].astype("<f4").tobytes() + self.particles[:, NARROW].astype("<f2").tobytes()
            + self.logw.astype("<f2").tobytes())
        if self.recent is not None:
            body += self.recent.astype("<f4").tobytes()
        if self.view is not None:
            body += self.view.astype("<f2").tobytes()
        return framing.pack(self._MAGIC, meta, body)

    @classmethod
    def from_bytes(cls, blob: bytes) -> TrackerState:
        if blob[:len(cls._MAGIC_V1)] == cls._MAGIC_V1:
            meta, _ = framing.unpack(cls._MAGIC_V1, blob, "TrackerState")
            return cls(seed=int(meta["seed"]), steps=int(meta["steps"]))
        v2 = blob[:len(cls._MAGIC_V2)] == cls._MAGIC_V2
        meta, off = framing.unpack(cls._MAGIC_V2 if v2 else cls._MAGIC, blob, "TrackerState")
        n, k = int(meta.pop("n")), int(meta.pop("recent"))
        view = meta.pop("view", None)
        view_shape = (int(view[0]), int(view[1])) if view else None
        per_particle = (DIMS + 1) * 4 if v2 else len(WIDE) * 4 + (len(NARROW) + 1) * 2
        expected = off + n * per_particle + k * 3 * 4 + (0 if view_shape is None else view_shape[0] * view_shape[1] * 2)
        if len(blob) != expected:
            raise ValueError(f"serialised TrackerState has {len(blob)} bytes, expected {expected}")
        state = cls(seed=int(meta["seed"]), steps=int(meta["steps"]), t=meta["t"], score=float(meta["score"]),
                    typical_score=float(meta["typical_score"]), spread_m=float(meta["spread_m"]),
                    estimate=tuple(meta["estimate"]) if meta["estimate"] is not None else None,
                    streak=int(meta["streak"]), misses=int(meta["misses"]), found_t=meta["found_t"], last_search=int(meta["last_search"]),
                    lost=bool(meta["lost"]))
        if n and v2:
            state.particles = np.frombuffer(blob, "<f4", n * DIMS, off).reshape(n, DIMS).astype(np.float32)
            state.logw = np.frombuffer(blob, "<f4", n, off + n * DIMS * 4).astype(np.float32)
        elif n:
            P = np.empty((n, DIMS), np.float32)
            P[:, WIDE] = np.frombuffer(blob, "<f4", n * len(WIDE), off).reshape(n, len(WIDE))
            at = off + n * len(WIDE) * 4
            P[:, NARROW] = np.frombuffer(blob, "<f2", n * len(NARROW), at).reshape(n, len(NARROW))
            state.particles = P
            state.logw = np.frombuffer(blob, "<f2", n, at + n * len(NARROW) * 2).astype(np.float32)
        at = off + n * per_particle
        if k:
            state.recent = np.frombuffer(blob, "<f4", k * 3, at).reshape(k, 3).astype(np.float32)
        if view_shape is not None:
            at += k * 3 * 4
            state.view = np.frombuffer(blob, "<f2", view_shape[0] * view_shape[1], at).reshape(view_shape).astype(np.float16)
        return state


class Pose(NamedTuple):
    x: float
    y: float
    heading_deg: float


class Attitude(NamedTuple):
    """What a searched pose takes from the filter (or the camera's nominal values): pitch, roll, height above ground."""

    pitch_deg: float
    roll_deg: float
    agl_m: float


class Tracker:
    """Shared by every stream of one bundle (it holds no per-stream state)."""

    def __init__(self, settings: TrackerSettings, camera: CameraModel, ground_map: GroundMap,
                 latent_map: LatentMap | None, terrain: GroundHeights | None = None):
        self.settings = settings
        self.camera = camera
        self.ground_map = ground_map
        self.latent_map = latent_map
        self.terrain = terrain if terrain is not None else GroundHeights.flat()
        self.geometry = CameraGeometry(camera)
        s = settings
        att = camera.attitude_error_deg
        lo, hi = camera.pitch_bounds
        self.pitch_bounds = (lo - att, hi + att)
        self.roll_bounds = (camera.roll_deg - att, camera.roll_deg + att)
        h, e = camera.height_m, max(camera.height_error_m, 0.03 * camera.height_m)
        self.agl_bounds = (max(0.3, h - e), h + e)
        self.nominal = Attitude(float(np.mean(camera.pitch_bounds)), camera.roll_deg, h)
        # Compared pixels: every step-th pixel whose ray meets the ground, within max_range_m, at the
        # flattest and most rolled attitude the camera may have at its nominal height.
        step = s.sample_step_px
        cols, rows = np.meshgrid(np.arange(step // 2, camera.width, step), np.arange(step // 2, camera.height, step))
        rays = self.geometry.rays(cols.ravel() + 0.5, rows.ravel() + 0.5)  # (P, 3)
        keep = np.ones(len(rays), bool)
        for roll in (self.roll_bounds[0], self.roll_bounds[1]):
            world = rays @ rotations(0.0, self.pitch_bounds[0], roll).T
            down = world[:, 2] < -0.02
            reach = np.where(down, h / np.maximum(-world[:, 2], 1e-6), np.inf) * np.hypot(world[:, 0], world[:, 1])
            keep &= down & (reach <= s.max_range_m)
        if keep.sum() < 16:
            raise ValueError(f"the camera sees fewer than 16 compared ground points within {s.max_range_m} m")
        self.rays = rays[keep]
        self.projection = GroundProjection(self.rays, ground_map, self.terrain, 1.5 * s.max_range_m, TERRAIN_ITERATIONS)
        self._rows, self._cols = rows.ravel()[keep], cols.ravel()[keep]
        if latent_map is not None:
            self._map_xy = ground_map.local.to_xy(latent_map.lat, latent_map.lon)  # (M, 2) in the tracker's frame
        grid = np.arange(-s.search_m, s.search_m + 1e-6, s.search_step_m)
        gx, gy = np.meshgrid(grid, grid)
        self._search = np.column_stack([gx.ravel(), gy.ravel()])
        spec = ground_map.spec
        self.map_radius_m = 0.5 * math.hypot(spec.width, spec.height) * spec.res_m  # covers the map from its centre
        self._global = GlobalSearch(self, s.search_res_m, s.search_headings) if s.global_search else None
        self._odometry = GroundOdometry(camera) if s.odometry_gain > 0 else None
        self._appearance = (AppearanceGrid(self._map_xy, latent_map.heading, s.appearance_radius_m)
                            if latent_map is not None and s.appearance_gain > 0 else None)

    def new_state(self, seed: int = 0) -> TrackerState:
        return TrackerState(seed=int(seed))

    def is_lost(self, state: TrackerState) -> bool:
        """The last fix is not (yet) to be trusted."""
        return state.lost

    def tracking_well(self, state: TrackerState) -> bool:
        """The filter has been found for a while, following its motion, and the last frame fitted the map
        about as well as frames have been fitting: this frame may spend less (fewer poses climbed to
        their peaks, rarer searches of the whole map, none around the latent map's matches)."""
        return (not state.lost and state.streak >= self.settings.found_after and state.typical_score > 0
                and state.score >= WELL_SCORE * state.typical_score)

    def fits_badly(self, score: float, typical: float) -> bool:
        """A frame fitted the map badly: in absolute terms, or against how well frames fitted while
        the filter was tracking (textureless ground fits less well everywhere)."""
        s = self.settings
        return score < max(s.lost_score, s.lost_drop * typical)

    # -- measurement

    def frame_grey(self, pixels: np.ndarray) -> np.ndarray:
        if pixels.shape[1:] != (self.camera.height, self.camera.width):
            raise ValueError(f"frame is {pixels.shape[1:]}, the tracker's camera {self.camera.height}x{self.camera.width}")
        return luma(pixels) * np.float32(255.0)

    def frame_values(self, grey: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(h, w) grey frame -> (P,) normalised grey values at the compared pixels, at level 0 and
        at the coarse level 1 (as the ground map's levels)."""
        sigma = self.settings.lcn_sigma_px
        coarse = cv2.GaussianBlur(grey, (0, 0), sigma * (COARSE_FACTOR - 1))
        out = []
        for image, s in ((grey, sigma), (coarse, sigma * COARSE_FACTOR)):
            values = local_contrast(image, s)[self._rows, self._cols]
            values = values - values.mean()
            out.append(values / max(float(np.linalg.norm(values)), 1e-6))
        return out[0], out[1]

    def ground_points(self, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Where the compared pixels' rays meet the ground for poses (n, >= 6) -> gx, gy (n, P) float32
        local metres and valid (n, P): the ray goes down and meets the ground within 1.5 x max_range_m."""
        cols, rows, valid = self.projection.pixels(poses)
        gx, gy = self.projection.metres(cols, rows)
        return gx.astype(np.float32), gy.astype(np.float32), valid

    def scores(self, values: tuple[np.ndarray, np.ndarray], poses: np.ndarray, level: int = 0) -> np.ndarray:
        """Correlation of the frame with the map for each pose (n, >= 6) -> (n,)."""
        return self.score_many([ScoreRequest(values[level], poses, level)])[0]

    def score_many(self, requests: Sequence[ScoreRequest]) -> list[np.ndarray]:
        """Every request's scores, (n_i,) each, from as few projections as their levels allow: the poses of
        all of them (of one stream's frame or of many) stacked, each row with its own frame's values."""
        out = [np.zeros(len(r.poses)) for r in requests]
        for level in sorted({r.level for r in requests}):
            chosen = [i for i, r in enumerate(requests) if r.level == level and len(r.poses)]
            if not chosen:
                continue
            poses = np.concatenate([requests[i].poses[:, :ALT + 1] for i in chosen]).astype(np.float64)
            counts = [len(requests[i].poses) for i in chosen]
            values = np.repeat(np.stack([requests[i].values for i in chosen]).astype(np.float32), counts, axis=0)
            scores = np.empty(len(poses))
            for lo in range(0, len(poses), SCORE_CHUNK):
                cols, rows, valid = self.projection.pixels(poses[lo:lo + SCORE_CHUNK])
                scores[lo:lo + SCORE_CHUNK] = self.projection.correlations(cols, rows, valid,
                                                                           values[lo:lo + SCORE_CHUNK], level)
            for i, part in zip(chosen, np.split(scores, np.cumsum(counts)[:-1])):
                out[i] = part
        return out

    def run_scoring(self, steps: Sequence[Scoring[R]]) -> list[R]:
        """Drive steps side by side: each round, what every unfinished step asks is scored in one
        `score_many`, and each is sent its own scores. -> each step's result."""
        results: dict[int, R] = {}
        pending: dict[int, list[ScoreRequest]] = {}

        def advance(i: int, sent: list[np.ndarray] | None) -> None:
            try:
                pending[i] = steps[i].send(sent)  # type: ignore[arg-type]  # None starts a generator
            except StopIteration as done:
                results[i] = done.value
                pending.pop(i, None)

        for i in range(len(steps)):
            advance(i, None)
        while pending:
            order = list(pending)
            scored = self.score_many([r for i in order for r in pending[i]])
            at = 0
            for i in order:
                k = len(pending[i])
                advance(i, scored[at:at + k])
                at += k
        return [results[i] for i in range(len(steps))]

    def _scored(self, values: tuple[np.ndarray, np.ndarray], poses: np.ndarray, level: int = 0) -> Scoring[np.ndarray]:
        (scores,) = yield [ScoreRequest(values[level], poses, level)]
        return scores

    # -- proposals

    @property
    def needs_similarities(self) -> bool:
        """Whether a frame's similarity to every mapped frame is worth computing for `update`: the
        appearance likelihood reads them all, and a map without a similarity index would scan them
        for the proposals anyway (computed once, they serve the refinement too)."""
        lm = self.latent_map
        return lm is not None and (self._appearance is not None or lm.similarity_index is None)

    def proposals(self, query: np.ndarray | None, sims: np.ndarray | None, head: tuple[float, float, float] | None,
                  lost: bool) -> list[Pose]:
        """Recorded poses of the latent map's frames most like this one (`query`: its descriptor for
        the map; `sims`: its similarity to each mapped frame, when at hand): near the head's fix
        (within the latent map's gate) and anywhere."""
        lm = self.latent_map
        if lm is None or (query is None and sims is None) or lm.heading is None:
            return []
        n = self.settings.proposals_lost if lost else self.settings.proposals
        if n == 0:
            return []
        picked = list(lm.ranked(query, n, sims=sims))
        if head is not None and np.isfinite(head[0]):
            picked += list(lm.ranked(query, max(1, n // 2), lm.within(head[0], head[1], lm.gate_m(head[2])), sims=sims))
        seen, out = set(), []
        for i in picked:
            if i not in seen:
                seen.add(i)
                out.append(Pose(float(self._map_xy[i, 0]), float(self._map_xy[i, 1]), float(lm.heading[i])))
        return out

    def full_poses(self, xy: np.ndarray, headings: np.ndarray, att: Attitude) -> np.ndarray:
        """Every position of xy (n, 2) with every heading, at attitude `att` -> (n * len(headings), 8)."""
        n, k = len(xy), len(headings)
        out = np.zeros((n * k, DIMS))
        out[:, X:Y + 1] = np.repeat(xy, k, axis=0)
        out[:, HEADING] = np.tile(headings, n)
        out[:, PITCH], out[:, ROLL] = att.pitch_deg, att.roll_deg
        out[:, ALT] = self.terrain.at(out[:, X], out[:, Y]).astype(np.float64) + att.agl_m
        return out

    def _search_around(self, values: tuple[np.ndarray, np.ndarray], centres: list[tuple[Pose, np.ndarray, float]],
                       att: Attitude, keep: int, refine: int = 8) -> Scoring[np.ndarray]:
        """The `keep` best poses (k, 8) near the centres: a position grid (scaled by each centre's
        factor) x heading offsets around each, then a finer grid around the `refine` best (the
        correlation peak is about a metre and a few degrees wide, narrower than the grid). A wide
        grid (factor > 1) is scored on the coarse level, whose peak is as much wider, and its
        `refine` best go on to level 0."""
        if not centres:
            return np.zeros((0, DIMS))
        grids = [self.full_poses(self._search * scale + np.array([pose.x, pose.y]), pose.heading_deg + headings, att)
                 for pose, headings, scale in centres]
        wide = [k for k, (_, _, scale) in enumerate(centres) if scale > 1]
        if wide:
            coarse = yield [ScoreRequest(values[1], grids[k], 1) for k in wide]
            for k, c in zip(wide, coarse):
                grids[k] = grids[k][np.argsort(-c)[:refine]]
        scores = yield [ScoreRequest(values[0], g, 0) for g in grids]
        steps = []
        for (_, headings, scale), g in zip(centres, grids):
            step_h = float(np.min(np.diff(headings))) if len(headings) > 1 else 10.0
            steps.append(np.tile([self.settings.search_step_m * scale, step_h], (len(g), 1)))
        cand, step, score = np.concatenate(grids), np.concatenate(steps), np.concatenate(scores)
        fine = []
        for k in np.argsort(-score)[:refine]:
            dxy, dh = step[k] / 2
            grid = np.array([(a, b) for a in (-dxy, 0.0, dxy) for b in (-dxy, 0.0, dxy) if a or b])
            fine.append(self.full_poses(cand[k, :2] + grid, cand[k, HEADING] + np.array([-dh, 0.0, dh]), att))
            fine.append(self.full_poses(cand[k, None, :2], cand[k, HEADING] + np.array([-dh, dh]), att))
        if fine:
            polished = np.concatenate(fine)
            extra = yield from self._scored(values, polished)
            cand, score = np.concatenate([cand, polished]), np.concatenate([score, extra])
        return cand[np.argsort(-score)[:keep]]

    def polish(self, values: tuple[np.ndarray, np.ndarray], poses: np.ndarray, iterations: int = 8) -> np.ndarray:
        """`_polish` alone."""
        return self.run_scoring([self._polish(values, poses, iterations)])[0]

    def _polish(self, values: tuple[np.ndarray, np.ndarray], poses: np.ndarray, iterations: int = 8) -> Scoring[np.ndarray]:
        """Each pose (k, 8) climbed to the nearest correlation peak over position, heading, pitch,
        roll and altitude (a pattern search, all k at once): every iteration tries a step up and down
        each of them and takes the best; a pose that found nothing better halves its steps. The
        filter's grid searches fix the attitude; this is what finds it, to the fraction of a degree
        and of a metre the correlation peak allows."""
        poses = np.array(poses, np.float64)
        if len(poses) == 0:
            return poses
        # Moves: x, y (m), heading, pitch, roll (deg), altitude (m), and pitch and altitude each with the
        # camera moved along its heading to keep the ground under the image centre where it was: the
        # correlation peak is a ridge along those, which steps of one coordinate at a time cannot climb.
        steps = np.tile(np.array([1.0, 1.0, 2.0, 1.0, 1.0, 1.0, 1.0, 1.0]), (len(poses), 1))
        best = yield from self._scored(values, poses)
        rows = np.arange(len(poses))
        for _ in range(iterations):
            trial = np.repeat(poses[:, None, :], 2 * steps.shape[1], axis=1)  # (k, 16, 8)
            for j, dim in enumerate((X, Y, HEADING, PITCH, ROLL, ALT)):
                trial[:, 2 * j, dim] += steps[:, j]
                trial[:, 2 * j + 1, dim] -= steps[:, j]
            agl = np.maximum(poses[:, ALT] - self.terrain.at(poses[:, X], poses[:, Y]), 0.5)
            pitch = np.radians(np.clip(poses[:, PITCH], 5.0, 89.0))
            h = np.radians(poses[:, HEADING])
            centre = agl / np.tan(pitch)  # ground distance ahead of the image centre
            for j, sign in ((12, 1.0), (13, -1.0)):  # pitch about the centre point
                p2 = np.radians(np.clip(poses[:, PITCH] + sign * steps[:, 6], 5.0, 89.0))
                ahead = centre - agl / np.tan(p2)
                trial[:, j, PITCH] = poses[:, PITCH] + sign * steps[:, 6]
                trial[:, j, X] += ahead * np.sin(h)
                trial[:, j, Y] += ahead * np.cos(h)
            for j, sign in ((14, 1.0), (15, -1.0)):  # altitude along the ray through the centre
                ahead = -sign * steps[:, 7] / np.tan(pitch)
                trial[:, j, ALT] += sign * steps[:, 7]
                trial[:, j, X] += ahead * np.sin(h)
                trial[:, j, Y] += ahead * np.cos(h)
            flat = trial.reshape(-1, DIMS)
            self._clamp(flat)
            sc = (yield from self._scored(values, flat)).reshape(len(poses), -1)
            k = np.argmax(sc, axis=1)
            better = sc[rows, k] > best + 1e-4
            poses[better] = flat.reshape(trial.shape)[np.flatnonzero(better), k[better]]
            best = np.where(better, sc[rows, k], best)
            steps[~better] *= 0.5
        return poses

    # -- one frame

    def update(self, state: TrackerState, t: float, pixels: np.ndarray, query: np.ndarray | None = None,
               head: tuple[float, float, float] | None = None, prior: Prior | None = None,
               sims: np.ndarray | None = None) -> TrackedFix | None:
        """One stream's frame: `update_many` of it alone."""
        return self.update_many([TrackerFrame(state, t, pixels, query, head, prior, sims)])[0]

    def update_many(self, frames: Sequence[TrackerFrame]) -> list[TrackedFix | None]:
        """A frame of each of many streams (each its own state), their updates side by side: every
        round of scoring one projection of all their poses. The same as updating each alone."""
        if len({id(f.state) for f in frames}) != len(frames):
            raise ValueError("update_many takes one frame per stream: a state appears twice")
        return self.run_scoring([self._update(*f) for f in frames])

    def _update(self, state: TrackerState, t: float, pixels: np.ndarray, query: np.ndarray | None = None,
                head: tuple[float, float, float] | None = None, prior: Prior | None = None,
                sims: np.ndarray | None = None) -> Scoring[TrackedFix | None]:
        """Advance the filter to the frame at time t. `query` is the frame's descriptor for the latent
        map, `sims` its similarity to each mapped frame (when `needs_similarities`: the appearance
        likelihood reads them) and `head` the sequence head's (lat, lon, radius), all for proposals;
        `prior` the client's own belief, if any. Returns None while the filter has nothing to start
        from (no proposal yet)."""
        s = self.settings
        rng = np.random.default_rng([state.seed, state.steps])
        state.steps += 1
        grey = self.frame_grey(pixels)
        values = self.frame_values(grey)
        restart = state.particles is None or state.t is None or not (0.0 <= t - state.t <= s.max_gap_s)
        if restart:
            state.streak, state.misses, state.found_t, state.lost = 0, 0, None, True
        lost = state.lost
        well = not restart and self.tracking_well(state)
        polished = POLISHED_WELL if well else POLISHED
        recheck = s.recheck_every * (2 if well else 1)
        prior_xy = None
        if prior is not None and all(math.isfinite(v) for v in prior) and prior.accuracy_m > 0:
            px, py = self.ground_map.local.to_xy(np.array([prior.lat]), np.array([prior.lon]))[0]
            prior_xy = (float(px), float(py), float(prior.accuracy_m))
        att = self.nominal if restart else self._attitude(state)
        # While tracking well the filter's own neighbourhood and the rarer global search hold the track: the latent
        # map's matches are for finding it again.
        candidates = [] if well else self.proposals(query, sims, head, lost)
        # Search the whole map while lost, every recheck_every frames while tracking (a look-alike may hold the
        # track), and whenever a frame fits much worse than frames have been fitting.
        doubtful = state.typical_score > 0 and state.score < 0.8 * state.typical_score
        if self._global is not None and (lost or doubtful or (
                recheck and state.steps - state.last_search >= recheck)):
            candidates = self._global.candidates(grey, att, prior_xy) + candidates
            state.last_search = state.steps
        near = np.arange(-10.0, 10.1, 5.0)
        centres = [(p, near, 1.0) for p in candidates]
        if prior_xy is not None:
            centres.append((Pose(prior_xy[0], prior_xy[1], 0.0), np.arange(0.0, 360.0, 30.0), 2.0))
        if restart:
            if not centres:
                state.particles = None
                return None
            seeds = yield from self._search_around(values, centres, att, keep=max(8, s.particles // 20))
            seeds[:POLISHED] = yield from self._polish(values, seeds[:POLISHED])
            P = self._seed(seeds, s.particles, rng)
            logw = np.zeros(s.particles)
            state.recent = seeds[:RECENT, :HEADING + 1].astype(np.float32)
        else:
            assert state.particles is not None and state.logw is not None and state.t is not None, "a running filter"
            P = state.particles.astype(np.float64)
            logw = state.logw.astype(np.float64)
            dt = t - state.t
            # Each particle's heading at the last frame, for the odometry's turn between the frames.
            turned_from = P[:, HEADING].copy() if self._odometry is not None else None
            self._predict(P, dt, rng)
            # Where the filter expects the fix, and how sure it is: the predicted particles' weighted mean and spread.
            w = _normalised(logw)
            expected = w @ P[:, :2]
            expected_spread = math.sqrt(max(float(w @ np.sum((P[:, :2] - expected) ** 2, axis=1)), 0.0))
            if state.estimate is not None:
                ex, ey, eh = state.estimate
                w = _normalised(logw)
                vx, vy = _world_velocity(P, w)
                ahead = Pose(ex + vx * dt, ey + vy * dt, eh)
                if lost:  # it may have turned anywhere since: every heading, on a wider grid about the last fix
                    centres.append((Pose(ex, ey, eh), np.arange(0.0, 360.0, 30.0), 2.0))
                centres.append((ahead, np.arange(-60.0, 60.1, 15.0), 1.0))
                # A corner taken between two frames turns the camera by up to a right angle or more, and slows
                # it: every heading, on a wider grid, halfway to where it would be had it gone straight on.
                halfway = Pose(ex + vx * dt / 2, ey + vy * dt / 2, eh)
                centres.append((halfway, np.arange(0.0, 360.0, 30.0), 1.5))
            if s.injected and centres:
                fresh = yield from self._search_around(values, centres, att, keep=s.injected * (2 if lost else 1))
                # The best few, and the filter's own best particles, climbed to their peaks in all six pose dimensions.
                top = P[np.argsort(-logw)[:polished]]
                climbed = yield from self._polish(values, np.concatenate([fresh[:polished], top]))
                fresh = np.concatenate([climbed, fresh])
                # Each fresh pose twice: moving as the filter's particles do, and as it moved from the last
                # frame's searched pose it most plausibly came from (when there is one).
                moved = self._velocities_from(fresh, state.recent, dt)
                has = np.isfinite(moved[:, 0])
                fresh = np.concatenate([fresh, fresh[has]])
                w = _normalised(logw)
                donors = rng.choice(len(P), len(fresh), p=w)
                weakest = np.argsort(logw)[:len(fresh)]
                fresh, donors = fresh[:len(weakest)], donors[:len(weakest)]
                # The pose as searched (at the filter's attitude, or climbed to its own); the velocity a donor's.
                P[weakest, :ALT + 1] = fresh[:, :ALT + 1]
                if turned_from is not None:
                    turned_from[weakest] = np.nan  # a fresh pose's turn since the last frame is not known
                P[weakest, VF:VR + 1] = P[donors, VF:VR + 1]
                second = np.arange(len(weakest)) >= len(weakest) - int(has.sum())
                if second.any():
                    P[weakest[second], VF:VR + 1] = moved[has][:int(second.sum())]
                # Fresh particles start below the filter's belief: they must fit better than the particles they
                # join to take the fix over (while lost the belief is worth little, and they compete almost equally).
                logw[weakest] = float(np.max(logw)) - self._fresh_penalty(state, t, lost)
                if state.found_t is not None:
                    # A place far from where the track was going must fit better the further it is, unless the
                    # track was found long ago: the camera can only have gone so far since.
                    reach = 2.0 * s.consistency_m + DRIFT_MPS * max(t - state.found_t, 0.0)
                    d = np.hypot(P[weakest, X] - expected[0], P[weakest, Y] - expected[1])
                    logw[weakest] -= 0.5 * (d / reach) ** 2
                state.recent = fresh[:RECENT, :HEADING + 1].astype(np.float32)
            if prior_xy is not None:
                d = np.hypot(P[:, X] - prior_xy[0], P[:, Y] - prior_xy[1])
                logw = logw - 0.5 * np.minimum((np.maximum(d - 2.0 * prior_xy[2], 0.0) / prior_xy[2]) ** 2, 50.0)

        score = yield from self._scored(values, P)
        logw = logw + s.likelihood_gain * score
        view = None
        if self._odometry is not None:
            view = self._odometry.view(grey)
            dt = 0.0 if restart or state.t is None else t - state.t
            profile = None if state.view is None or dt <= 0 else self._odometry.profile(
                state.view.astype(np.float32), view, s.max_speed_mps * dt)
            if profile is not None:  # a particle moved as the road did between the frames fits better
                turn = (P[:, HEADING] - turned_from + 180.0) % 360.0 - 180.0
                logw = logw + s.odometry_gain * self._odometry.likelihood(profile, P[:, VF] * dt, P[:, VR] * dt, turn)
        if self._appearance is not None and sims is not None:
            logw = logw + s.appearance_gain * self._appearance.likelihood(sims, P)
        w = _normalised(logw)
        fix_xy, heading, spread, share = self._estimate(P, w)
        # The fix is the correlation peak nearest the particles' estimate (their mean sits where the
        # motion noise spread them, a fraction of a metre off the peak); a peak further than the cluster
        # is not the cluster's, and the mean stands.
        centre = P[int(np.argmax(w))].copy()
        centre[X:Y + 1], centre[HEADING] = fix_xy, heading
        peak = (yield from self._polish(values, centre[None]))[0]
        if float(np.hypot(*(peak[:2] - fix_xy))) < 2.0:
            fix_xy = peak[:2].copy()
        state.score = float(w @ score)
        # The fix follows its motion when it lands where the predicted particles said it would.
        follows = not restart and state.estimate is not None and float(np.hypot(*(fix_xy - expected))) <= \
            s.consistency_m + 2.0 * min(expected_spread, 10.0)
        fits = not self.fits_badly(state.score, state.typical_score)
        good = follows and fits
        if state.lost:  # acquiring: found once the fix has followed its motion, fitting the map, for found_after frames
            state.streak = state.streak + 1 if good else (1 if fits and restart else 0)
            state.misses = 0
            state.lost = state.streak < s.found_after or share < MIN_SHARE
        else:  # tracking: one bad frame (a passing car, a blurred turn) widens the radius but keeps the track
            state.misses = 0 if good else state.misses + 1
            state.lost = state.misses >= LOSE_AFTER or share < MIN_SHARE
            state.streak = state.streak + 1 if good else 0
        if not state.lost:
            state.typical_score = state.score if state.typical_score == 0 else 0.9 * state.typical_score + 0.1 * state.score
            state.found_t = float(t)
        state.estimate = (float(fix_xy[0]), float(fix_xy[1]), heading)
        state.t = float(t)
        state.view = None if view is None else view.astype(np.float16)
        # A lost fix reaches as far as the particles it was drawn from (weighed as they were, before resampling).
        reach = _weighted_quantile(np.hypot(P[:, X] - fix_xy[0], P[:, Y] - fix_xy[1]), w, 0.95) if state.lost else 0.0
        if 1.0 / float(np.sum(w * w)) < s.particles / 2:
            P, logw = self._resample(P, w, rng)
        else:
            logw = np.log(np.maximum(w, 1e-300))
        self._clamp(P)
        # Kept as it is stored, so that a session resumed from its bytes goes on exactly as this one.
        state.keep(P, logw)
        state.spread_m = spread
        radius = s.radius_scale * math.hypot(spread, s.radius_floor_m)
        if state.lost:
            floor = self.map_radius_m if state.found_t is None else \
                s.lost_radius_m + s.max_speed_mps * 0.5 * max(t - state.found_t, 0.0)
            radius = max(radius, reach, min(floor, self.map_radius_m))
        lat, lon = self.ground_map.local.to_latlon(fix_xy)
        return TrackedFix(lat, lon, float(radius), heading, state.score, state.lost)

    @staticmethod
    def _fresh_penalty(state: TrackerState, t: float, lost: bool) -> float:
        """How far below the filter's belief fresh particles start: well below while it tracks; while
        it is lost, less the longer ago it was last found (a track lost a moment ago, on ground the frame
        cannot tell apart, is still the best guess; one lost long ago is worth little)."""
        if not lost:
            return FRESH_PENALTY
        if state.found_t is None:
            return FRESH_PENALTY_LOST
        return FRESH_PENALTY_LOST + (FRESH_PENALTY - FRESH_PENALTY_LOST) * math.exp(-max(t - state.found_t, 0.0) / 15.0)

    def _velocities_from(self, fresh: np.ndarray, recent: np.ndarray | None, dt: float) -> np.ndarray:
        """(k, 2) velocity (forward, right) in each fresh pose's heading frame, from the last frame's
        searched pose it most plausibly came from: reachable at max_speed_mps, its heading within
        45 degrees, and moving as the camera's yaw offset allows; NaN where none is."""
        out = np.full((len(fresh), 2), np.nan)
        if recent is None or len(recent) == 0 or dt <= 0:
            return out
        s, cam = self.settings, self.camera
        dx = fresh[:, None, X] - recent[None, :, 0]  # (k, m)
        dy = fresh[:, None, Y] - recent[None, :, 1]
        dist = np.hypot(dx, dy)
        turn = np.abs((fresh[:, None, HEADING] - recent[None, :, 2] + 180.0) % 360.0 - 180.0)
        course = np.degrees(np.arctan2(dx, dy))
        offset = np.abs((fresh[:, None, HEADING] - course - cam.yaw_offset_deg + 180.0) % 360.0 - 180.0)
        slow = dist < 1.0 * dt
        ok = (dist <= s.max_speed_mps * dt) & (turn <= 45.0) & (slow | (offset <= cam.yaw_offset_error_deg + 15.0))
        cost = np.where(ok, turn / 45.0 + offset / 90.0, np.inf)
        best = np.argmin(cost, axis=1)
        rows = np.flatnonzero(np.isfinite(cost[np.arange(len(fresh)), best]))
        for i in rows:
            j = best[i]
            vx, vy = dx[i, j] / dt, dy[i, j] / dt
            h = math.radians(fresh[i, HEADING])
            out[i] = (vx * math.sin(h) + vy * math.cos(h), vx * math.cos(h) - vy * math.sin(h))
        return out

    def _attitude(self, state: TrackerState) -> Attitude:
        """The filter's weighted pitch, roll and height above the ground: searched poses take them."""
        assert state.particles is not None and state.logw is not None, "a running filter"
        P, w = state.particles.astype(np.float64), _normalised(state.logw.astype(np.float64))
        agl = P[:, ALT] - self.terrain.at(P[:, X], P[:, Y])
        return Attitude(float(w @ P[:, PITCH]), float(w @ P[:, ROLL]), float(w @ agl))

    def _seed(self, seeds: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
        """n particles about the seed poses, each with its own attitude, height and velocity drawn
        from what the camera says of itself."""
        s, cam = self.settings, self.camera
        P = np.empty((n, DIMS))
        P[:] = seeds[rng.integers(0, len(seeds), n)]
        P[:, X:Y + 1] += rng.normal(0, s.search_step_m / 2, (n, 2))
        P[:, HEADING] += rng.normal(0, 3.0, n)
        P[:, PITCH] = rng.uniform(*self.pitch_bounds, n)
        P[:, ROLL] = rng.uniform(*self.roll_bounds, n)
        P[:, ALT] = self.terrain.at(P[:, X], P[:, Y]) + rng.uniform(*self.agl_bounds, n)
        speed = rng.uniform(0.0, s.max_speed_mps, n)
        # The camera's heading minus the direction of travel, within its stated error.
        offset = np.radians(cam.yaw_offset_deg + rng.uniform(-1, 1, n) * cam.yaw_offset_error_deg)
        P[:, VF], P[:, VR] = speed * np.cos(offset), -speed * np.sin(offset)
        return P

    def _predict(self, P: np.ndarray, dt: float, rng: np.random.Generator) -> None:
        s, n = self.settings, len(P)
        root = math.sqrt(max(dt, 0.0))
        # A share of the particles may manoeuvre: turn sharply and brake or speed up (corners, U-turns).
        turning = rng.random(n) < s.turn_share
        P[:, HEADING] += rng.normal(0, 1, n) * np.where(turning, s.turn_noise_deg, s.heading_noise_deg) * root
        v_noise = np.where(turning, s.manoeuvre_speed_noise_mps, s.speed_noise_mps) * root
        P[:, VF] += rng.normal(0, 1, n) * v_noise
        P[:, VR] += rng.normal(0, 1, n) * v_noise * 0.5
        P[:, PITCH] += rng.normal(0, s.pitch_noise_deg * root, n)
        P[:, ROLL] += rng.normal(0, s.pitch_noise_deg * root, n)
        P[:, ALT] += rng.normal(0, s.height_noise_m * root, n)
        self._clamp(P)
        h = np.radians(P[:, HEADING])
        sh, ch = np.sin(h), np.cos(h)
        P[:, X] += (P[:, VF] * sh + P[:, VR] * ch) * dt + rng.normal(0, s.position_noise_m * root, n)
        P[:, Y] += (P[:, VF] * ch - P[:, VR] * sh) * dt + rng.normal(0, s.position_noise_m * root, n)
        self._clamp_height(P)

    def _clamp(self, P: np.ndarray) -> None:
        P[:, HEADING] %= 360.0
        P[:, PITCH] = np.clip(P[:, PITCH], *self.pitch_bounds)
        P[:, ROLL] = np.clip(P[:, ROLL], *self.roll_bounds)
        speed = np.hypot(P[:, VF], P[:, VR])
        over = speed > self.settings.max_speed_mps
        if over.any():
            P[over, VF:VR + 1] *= (self.settings.max_speed_mps / speed[over])[:, None]
        self._clamp_height(P)

    def _clamp_height(self, P: np.ndarray) -> None:
        ground = self.terrain.at(P[:, X], P[:, Y])
        P[:, ALT] = ground + np.clip(P[:, ALT] - ground, *self.agl_bounds)

    def _estimate(self, P: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, float, float, float]:
        """The weighted mean of the densest cell's neighbourhood: (x, y), heading, radius-68 spread,
        and the share of the weight it holds."""
        cell = np.floor(P[:, :2] / self.settings.cluster_m).astype(np.int64)
        _, inverse = np.unique(cell[:, 0] * 1_000_003 + cell[:, 1], return_inverse=True)
        best = np.argmax(np.bincount(inverse, weights=w))
        centre = P[inverse == best, :2].mean(axis=0)
        near = np.hypot(P[:, X] - centre[0], P[:, Y] - centre[1]) < 1.5 * self.settings.cluster_m
        wn = w[near] / w[near].sum()
        xy = wn @ P[near, :2]
        d = P[near, :2] - xy
        spread = CEP68_PER_SIGMA * math.sqrt(max(float(wn @ np.sum(d * d, axis=1)) / 2.0, 0.0))
        h = np.radians(P[near, HEADING])
        heading = math.degrees(math.atan2(float(wn @ np.sin(h)), float(wn @ np.cos(h)))) % 360.0
        return xy, heading, spread, float(w[near].sum())

    def _resample(self, P: np.ndarray, w: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Systematic resampling, with a little jitter so copies spread out again."""
        n = len(P)
        positions = (rng.random() + np.arange(n)) / n
        idx = np.minimum(np.searchsorted(np.cumsum(w), positions), n - 1)
        out = P[idx].copy()
        out[:, X:Y + 1] += rng.normal(0, 0.2, (n, 2))
        out[:, HEADING] += rng.normal(0, 1.0, n)
        out[:, PITCH] += rng.normal(0, 0.2, n)
        out[:, ROLL] += rng.normal(0, 0.2, n)
        out[:, ALT] += rng.normal(0, 0.1, n)
        out[:, VF:VR + 1] += rng.normal(0, 0.2, (n, 2))
        return out, np.zeros(n)


class AppearanceGrid:
    """Sequence matching over the latent map, as the particle filter's second measurement: a particle
    weighs how much the frame looks like the mapped frames recorded near it (within radius_m, and
    within 45 degrees of its heading when the map has headings). Over frames the weights multiply, so
    a place whose frames keep looking like the stream's, in the order the motion allows, wins.

    Mapped frames go into cells of radius_m and heading bins of 45 degrees; per frame, each cell keeps
    the highest similarity in it and its neighbours (cv2.dilate), and a particle reads its cell's."""

    BINS = 8

    def __init__(self, xy: np.ndarray, heading: np.ndarray | None, radius_m: float):
        self.cell = float(radius_m)
        self.x0, self.y0 = float(xy[:, 0].min()) - 2 * self.cell, float(xy[:, 1].min()) - 2 * self.cell
        self.cols = int((xy[:, 0].max() - self.x0) / self.cell) + 3
        self.rows = int((xy[:, 1].max() - self.y0) / self.cell) + 3
        self.c = ((xy[:, 0] - self.x0) / self.cell).astype(np.int64)
        self.r = ((xy[:, 1] - self.y0) / self.cell).astype(np.int64)
        self.headed = heading is not None
        self.b = ((np.asarray(heading) % 360.0) / (360.0 / self.BINS)).astype(np.int64) % self.BINS if self.headed \
            else np.zeros(len(xy), np.int64)
        self.shape = (self.BINS if self.headed else 1, self.rows, self.cols)
        self.cells = np.ravel_multi_index((self.b, self.r, self.c), self.shape)  # each mapped frame's cell, once

    def likelihood(self, sims: np.ndarray, P: np.ndarray) -> np.ndarray:
        """(N,) per particle: the best similarity of the frame to a mapped frame near it, and
        the frame's median similarity where no mapped frame is near (no evidence either way)."""
        floor = float(np.median(sims))
        grid = np.full(self.shape, floor, np.float32)
        np.maximum.at(grid.reshape(-1), self.cells, sims.astype(np.float32))
        spread = np.stack([cv2.dilate(g, NEIGHBOURS) for g in grid])
        if self.headed:  # a particle's heading bin and the two beside it
            spread = np.maximum(spread, np.maximum(np.roll(spread, 1, axis=0), np.roll(spread, -1, axis=0)))
        c = np.clip(((P[:, X] - self.x0) / self.cell).astype(np.int64), 0, self.cols - 1)
        r = np.clip(((P[:, Y] - self.y0) / self.cell).astype(np.int64), 0, self.rows - 1)
        b = ((P[:, HEADING] % 360.0) / (360.0 / self.BINS)).astype(np.int64) % self.BINS if self.headed else 0
        return spread[b, r, c].astype(np.float64)


class GlobalSearch:
    """The frame's ground projection on a coarse grid, correlated with the whole ground map at
    every position and `headings` headings (cv2.matchTemplate, which correlates by DFT)."""

    def __init__(self, tracker: Tracker, res_m: float, headings: int):
        self.tracker = tracker
        self.headings = np.arange(headings) * (360.0 / headings)
        gm = tracker.ground_map
        self.image, self.x0, self.y0, self.res_m = gm.search_level(float(res_m))
        self.image_sq = self.image * self.image
        self.sigma = gm.spec.lcn_sigma_m * COARSE_FACTOR / self.res_m
        self.half = int(math.ceil(tracker.settings.max_range_m / self.res_m))
        self._tables: dict[tuple, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        self._spreads: dict[tuple, np.ndarray] = {}  # (attitude key, heading) -> the map's spread under the mask
        self._spreads_lock = threading.Lock()  # inference workers are threads sharing a bundle's tracker

    def tables(self, att: Attitude) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per heading, the frame pixel (u, v) under each template cell, and whether there is one: (K, S, S)."""
        key = (round(att.pitch_deg), round(att.roll_deg), round(att.agl_m))
        if key in self._tables:
            return self._tables[key]
        tr, S, c = self.tracker, 2 * self.half + 1, self.half
        cam = tr.camera
        j, i = np.meshgrid(np.arange(S), np.arange(S))
        east, north = (j - c) * self.res_m, (c - i) * self.res_m
        ground = np.stack([east.ravel(), north.ravel(), np.full(S * S, -float(key[2]))], axis=1)
        us, vs, oks = [], [], []
        for heading in self.headings:
            R = rotations(heading, key[0], key[1])
            camera = ground @ R  # (S*S, 3) in the camera frame
            front = camera[:, 2] > 0.5
            uv = np.full((S * S, 2), -1.0)
            uv[front] = tr.geometry.to_pixels(camera[front])
            ok = front & (np.hypot(east, north).ravel() <= tr.settings.max_range_m) & \
                (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cam.height)
            us.append(uv[:, 0].reshape(S, S) - 0.5)
            vs.append(uv[:, 1].reshape(S, S) - 0.5)
            oks.append(ok.reshape(S, S))
        out = (np.stack(us).astype(np.float32), np.stack(vs).astype(np.float32), np.stack(oks))
        if len(self._tables) > 64:
            self._tables.clear()
        self._tables[key] = out
        return out

    def _spread(self, att: Attitude, k: int, mask: np.ndarray, n: float) -> np.ndarray:
        """The map's root energy under heading k's mask at every place: the frame's own template changes
        every frame, its mask only with the attitude, so this is kept (within ENERGY_CACHE_BYTES)."""
        key = (round(att.pitch_deg), round(att.roll_deg), round(att.agl_m), k)
        kept = self._spreads.get(key)
        if kept is not None:
            return kept
        spread = np.sqrt(np.maximum(cv2.matchTemplate(self.image_sq, mask, cv2.TM_CCORR), 1e-3 * n))
        with self._spreads_lock:
            while self._spreads and (len(self._spreads) + 1) * spread.nbytes > ENERGY_CACHE_BYTES:
                self._spreads.pop(next(iter(self._spreads)))  # the oldest first
            if spread.nbytes <= ENERGY_CACHE_BYTES:
                self._spreads[key] = spread
        return spread

    def candidates(self, grey: np.ndarray, att: Attitude, prior_xy: tuple[float, float, float] | None = None,
                   per_heading: int = 3, separation_m: float = 10.0) -> list[Pose]:
        """The best `search_candidates` places and headings for the frame, at least
        `separation_m` apart; near the prior (within 3 x its radius + 20 m) when one is given."""
        us, vs, oks = self.tables(att)
        tr = self.tracker
        blurred = cv2.GaussianBlur(grey, (0, 0), max(0.5, self.sigma * 0.3))
        found = []
        c = self.half
        allowed = None
        if prior_xy is not None:
            H, W = self.image.shape[0] - 2 * c, self.image.shape[1] - 2 * c
            cols, rows = np.meshgrid(np.arange(W), np.arange(H))
            x = self.x0 + (cols + c + 0.5) * self.res_m
            y = self.y0 - (rows + c + 0.5) * self.res_m
            allowed = np.hypot(x - prior_xy[0], y - prior_xy[1]) <= 3.0 * prior_xy[2] + 20.0
        for k, heading in enumerate(self.headings):
            mask = oks[k].astype(np.float32)
            n = float(mask.sum())
            if n < 16:
                continue
            template = cv2.remap(blurred, us[k], vs[k], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT) * mask
            template = _masked_local_contrast(template, mask, self.sigma)
            template -= mask * (template.sum() / n)
            norm = float(np.linalg.norm(template))
            if norm < 1e-6:
                continue
            num = cv2.matchTemplate(self.image, template, cv2.TM_CCORR)
            response = num / (norm * self._spread(att, k, mask, n))
            if allowed is not None:
                response = np.where(allowed, response, -1.0)
            peaks = (response >= cv2.dilate(response, np.ones((5, 5), np.uint8))) & (response > 0)
            peak_rows, peak_cols = np.nonzero(peaks)
            if len(peak_rows) == 0:
                continue
            top = np.argsort(-response[peak_rows, peak_cols])[:per_heading]
            for r, col in zip(peak_rows[top], peak_cols[top]):
                x = self.x0 + (col + c + 0.5) * self.res_m
                y = self.y0 - (r + c + 0.5) * self.res_m
                found.append((float(response[r, col]), x, y, float(heading)))
        found.sort(key=lambda f: -f[0])
        out: list[Pose] = []
        for _, x, y, heading in found:
            if all(math.hypot(x - p.x, y - p.y) >= separation_m for p in out):
                out.append(Pose(x, y, heading))
            if len(out) >= tr.settings.search_candidates:
                break
        return out


def _masked_local_contrast(image: np.ndarray, mask: np.ndarray, sigma: float, floor: float = 4.0) -> np.ndarray:
    """local_contrast over the masked cells only (normalised convolution), 0 outside the mask."""
    weight = cv2.GaussianBlur(mask, (0, 0), sigma) + 1e-6
    mean = cv2.GaussianBlur(image * mask, (0, 0), sigma) / weight
    d = (image - mean) * mask
    spread = np.sqrt(cv2.GaussianBlur(d * d, (0, 0), sigma) / weight)
    return d / (spread + np.float32(floor))


def _world_velocity(P: np.ndarray, w: np.ndarray) -> tuple[float, float]:
    h = np.radians(P[:, HEADING])
    vx = P[:, VF] * np.sin(h) + P[:, VR] * np.cos(h)
    vy = P[:, VF] * np.cos(h) - P[:, VR] * np.sin(h)
    return float(w @ vx), float(w @ vy)


def _weighted_quantile(values: np.ndarray, w: np.ndarray, q: float) -> float:
    order = np.argsort(values)
    cum = np.cumsum(w[order])
    return float(values[order][min(int(np.searchsorted(cum, q * cum[-1])), len(values) - 1)])


def _normalised(logw: np.ndarray) -> np.ndarray:
    w = np.exp(logw - logw.max())
    return w / w.sum()
