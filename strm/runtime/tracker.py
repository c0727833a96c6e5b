"""The tracker: a particle filter that follows one stream over the region's ground map.

Each particle is a camera pose hypothesis (x, y, heading, pitch, speed) in the ground map's
local metres. Per frame:
  1. predict   - move every particle by its speed and heading over the time since the last
                 frame, with noise; a share of them may turn sharply (corners, U-turns);
  2. propose   - search a small grid of poses around a few places and keep the best as fresh
                 particles: where the filter expects to be, and the latent map's most similar
                 frames (their recorded pose); while lost, more of them and every heading;
  3. measure   - project a grid of the frame's pixels onto the ground through the camera model
                 and correlate them with the ground map there (local-contrast normalised, so
                 the day's light and colour drop out); weight by exp(gain x correlation);
  4. estimate  - the densest cell of particles by weight, its weighted mean and spread;
  5. resample  - when the weights have collapsed onto few particles.
The proposals make recovery global: a filter that has lost the track re-acquires it as
soon as the latent map offers a match near the truth. The state is a few arrays, so a
session can store it and resume on another replica.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import cv2
import numpy as np

from strm.manifest import CameraModel, TrackerSettings
from strm.runtime import framing
from strm.runtime.camera import CameraGeometry
from strm.runtime.geo import CEP68_PER_SIGMA
from strm.runtime.ground_map import COARSE_FACTOR, GroundMap, local_contrast
from strm.runtime.latent_map import LatentMap
from strm.runtime.thumbnail import luma

PITCH_BIN_DEG = 0.5  # offsets are precomputed per bin and interpolated between bins
SCORE_CHUNK = 2048  # poses scored at once: bounds the (poses, compared pixels) arrays
X, Y, HEADING, PITCH, SPEED = range(5)


class TrackedFix(NamedTuple):
    lat: float
    lon: float
    h_acc_m: float
    heading_deg: float
    score: float  # weighted mean correlation of the frame with the map under the particles
    lost: bool


@dataclass
class TrackerState:
    """One stream's filter. `particles` is None until the first frame with a proposal."""

    seed: int = 0
    steps: int = 0
    t: float | None = None
    score: float = 0.0
    typical_score: float = 0.0  # a running mean of the score while tracking: what "well" looks like here
    spread_m: float = 0.0  # the last fix's radius before radius_scale (and before the lost radius)
    estimate: tuple[float, float, float] | None = None  # x, y, heading of the last fix
    particles: np.ndarray | None = None  # (N, 5) float32: x, y, heading_deg, pitch_deg, speed_mps
    logw: np.ndarray | None = field(default=None, repr=False)  # (N,) log weights

    _MAGIC = b"STRMTK1\n"

    @property
    def nbytes(self) -> int:
        return 0 if self.particles is None else self.particles.nbytes + self.logw.nbytes

    def to_bytes(self) -> bytes:
        n = 0 if self.particles is None else len(self.particles)
        meta = {"seed": self.seed, "steps": self.steps, "t": self.t, "score": self.score,
                "typical_score": self.typical_score, "spread_m": self.spread_m, "estimate": self.estimate, "n": n}
        body = b"" if n == 0 else (self.particles.astype("<f4").tobytes() + self.logw.astype("<f4").tobytes())
        return framing.pack(self._MAGIC, meta, body)

    @classmethod
    def from_bytes(cls, blob: bytes) -> "TrackerState":
        meta, off = framing.unpack(cls._MAGIC, blob, "TrackerState")
        n = int(meta.pop("n"))
        if len(blob) != off + n * 6 * 4:
            raise ValueError(f"serialised TrackerState has {len(blob)} bytes, expected {off + n * 24}")
        state = cls(seed=int(meta["seed"]), steps=int(meta["steps"]), t=meta["t"], score=float(meta["score"]),
                    typical_score=float(meta["typical_score"]), spread_m=float(meta["spread_m"]), estimate=tuple(meta["estimate"]) if meta["estimate"] is not None else None)
        if n:
            state.particles = np.frombuffer(blob, "<f4", n * 5, off).reshape(n, 5).astype(np.float32)
            state.logw = np.frombuffer(blob, "<f4", n, off + n * 20).astype(np.float64)
        return state


class Pose(NamedTuple):
    x: float
    y: float
    heading_deg: float


class Tracker:
    """Shared by every stream of one bundle (it holds no per-stream state)."""

    def __init__(self, settings: TrackerSettings, camera: CameraModel, ground_map: GroundMap,
                 latent_map: LatentMap | None):
        self.settings = settings
        self.camera = camera
        self.ground_map = ground_map
        self.latent_map = latent_map
        self.geometry = CameraGeometry(camera)
        lo, hi = camera.pitch_bounds
        self.pitch_range = (lo - 2.0, hi + 2.0)
        # Compared pixels: every step-th pixel below the horizon (for the flattest pitch) out to max_range_m,
        # each projected from its centre (pixel i spans [i, i + 1), as the camera model and the renderer
        # have it), so that the value read and the ground point it is compared at are the same pixel's.
        s = settings
        step = s.sample_step_px
        cols, rows = np.meshgrid(np.arange(step // 2, camera.width, step), np.arange(step // 2, camera.height, step))
        uu, vv = cols + 0.5, rows + 0.5
        right, forward, valid = self.geometry.ground_offsets(uu, vv, self.pitch_range[0])
        keep = valid & (np.hypot(right, forward) <= s.max_range_m)
        if keep.sum() < 16:
            raise ValueError(f"the camera sees fewer than 16 compared ground points within {s.max_range_m} m")
        self.u, self.v = uu[keep], vv[keep]
        self._rows, self._cols = rows[keep], cols[keep]
        bins = np.arange(self.pitch_range[0], self.pitch_range[1] + 1e-6, PITCH_BIN_DEG)
        self._pitch_bins = bins
        offsets = [self.geometry.ground_offsets(self.u, self.v, float(p)) for p in bins]
        self._right = np.stack([np.nan_to_num(r) for r, _, _ in offsets]).astype(np.float32)  # (bins, P)
        self._forward = np.stack([np.nan_to_num(f) for _, f, _ in offsets]).astype(np.float32)
        # Per bin, the change to the next: a pose's offsets are interpolated at its own pitch, since a
        # pitch rounded to the bin moves every ground point (0.2 degrees put the peak 0.15 m ahead).
        self._right_step = np.diff(self._right, axis=0, append=self._right[-1:])
        self._forward_step = np.diff(self._forward, axis=0, append=self._forward[-1:])
        if latent_map is not None:
            self._map_xy = ground_map.local.to_xy(latent_map.lat, latent_map.lon)  # (M, 2) in the tracker's frame
        grid = np.arange(-s.search_m, s.search_m + 1e-6, s.search_step_m)
        gx, gy = np.meshgrid(grid, grid)
        self._search = np.column_stack([gx.ravel(), gy.ravel()])

    def new_state(self, seed: int = 0) -> TrackerState:
        return TrackerState(seed=int(seed))

    def is_lost(self, state: TrackerState) -> bool:
        """The last frame fitted the map badly: in absolute terms, or against how well frames
        fitted while the filter was tracking (textureless ground fits less well everywhere)."""
        s = self.settings
        return state.score < max(s.lost_score, s.lost_drop * state.typical_score)

    # -- measurement

    def frame_values(self, pixels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(3, h, w) encoder input in [0, 1] -> (P,) normalised grey values at the compared pixels,
        at level 0 and at the coarse level 1 (as the ground map's levels)."""
        if pixels.shape[1:] != (self.camera.height, self.camera.width):
            raise ValueError(f"frame is {pixels.shape[1:]}, the tracker's camera {self.camera.height}x{self.camera.width}")
        grey = luma(pixels) * np.float32(255.0)
        sigma = self.settings.lcn_sigma_px
        coarse = cv2.GaussianBlur(grey, (0, 0), sigma * (COARSE_FACTOR - 1))
        out = []
        for image, s in ((grey, sigma), (coarse, sigma * COARSE_FACTOR)):
            values = local_contrast(image, s)[self._rows, self._cols]
            values = values - values.mean()
            out.append(values / max(float(np.linalg.norm(values)), 1e-6))
        return out[0], out[1]

    def scores(self, values: tuple[np.ndarray, np.ndarray], poses: np.ndarray, level: int = 0) -> np.ndarray:
        """Correlation of the frame with the map for each pose (n, >=4: x, y, heading, pitch) -> (n,)."""
        v = values[level]
        out = np.zeros(len(poses))
        last = len(self._pitch_bins) - 1
        for lo in range(0, len(poses), SCORE_CHUNK):
            chunk = poses[lo:lo + SCORE_CHUNK]
            pitch = chunk[:, PITCH]
            if pitch.min() == pitch.max():  # a search grid: one pitch, one row of offsets for every pose
                pitch = pitch[:1]
            at = np.clip((pitch - self._pitch_bins[0]) / PITCH_BIN_DEG, 0.0, last)
            k = np.minimum(at.astype(np.int64), last - 1)
            frac = (at - k).astype(np.float32)[:, None]  # (n or 1, 1)
            r = self._right[k] + frac * self._right_step[k]  # (n or 1, P) metres right of the camera
            f = self._forward[k] + frac * self._forward_step[k]  # (n or 1, P) metres ahead
            h = np.radians(chunk[:, HEADING])[:, None]
            c, s = np.cos(h), np.sin(h)
            gx = chunk[:, X, None] + r * c + f * s  # (n, P)
            gy = chunk[:, Y, None] - r * s + f * c
            m = self.ground_map.sample(gx, gy, level)
            m = m - m.mean(axis=1, keepdims=True)
            out[lo:lo + SCORE_CHUNK] = (m @ v) / np.maximum(np.linalg.norm(m, axis=1), 1e-6)
        return out

    # -- proposals

    def proposals(self, sims: np.ndarray | None, head: tuple[float, float, float] | None, lost: bool) -> list[Pose]:
        """Recorded poses of the latent map's frames most like this one (`sims`: the frame's
        similarity to each mapped frame): near the head's fix (within the latent map's gate) and anywhere."""
        lm = self.latent_map
        if lm is None or sims is None or lm.heading is None:
            return []
        n = self.settings.proposals_lost if lost else self.settings.proposals
        picked = list(lm.ranked(None, n, sims=sims))
        if head is not None and np.isfinite(head[0]):
            picked += list(lm.ranked(None, max(1, n // 2), lm.within(head[0], head[1], lm.gate_m(head[2])), sims=sims))
        seen, out = set(), []
        for i in picked:
            if i not in seen:
                seen.add(i)
                out.append(Pose(float(self._map_xy[i, 0]), float(self._map_xy[i, 1]), float(lm.heading[i])))
        return out

    def _search_around(self, values: tuple[np.ndarray, np.ndarray], centres: list[tuple[Pose, np.ndarray, float]],
                       pitch: float, keep: int, refine: int = 8) -> np.ndarray:
        """The `keep` best poses (k, 4) near the centres: a position grid (scaled by each centre's
        factor) x heading offsets around each, then a finer grid around the `refine` best (the
        correlation peak is about a metre and a few degrees wide, narrower than the grid). A wide
        grid (factor > 1) is scored on the coarse level, whose peak is as much wider, and its
        `refine` best go on to level 0."""
        if not centres:
            return np.zeros((0, 4))
        cands, steps, scores = [], [], []
        for pose, headings, scale in centres:
            poses = _poses(self._search * scale + np.array([pose.x, pose.y]), pose.heading_deg + headings, pitch)
            step_h = float(np.min(np.diff(headings))) if len(headings) > 1 else 10.0
            if scale > 1:
                coarse = self.scores(values, poses, level=1)
                poses = poses[np.argsort(-coarse)[:refine]]
            cands.append(poses)
            scores.append(self.scores(values, poses))
            steps.append(np.tile([self.settings.search_step_m * scale, step_h], (len(poses), 1)))
        cand, step, score = np.concatenate(cands), np.concatenate(steps), np.concatenate(scores)
        fine = []
        for k in np.argsort(-score)[:refine]:
            dxy, dh = step[k] / 2
            grid = np.array([(a, b) for a in (-dxy, 0.0, dxy) for b in (-dxy, 0.0, dxy) if a or b])
            fine.append(_poses(cand[k, :2] + grid, cand[k, HEADING] + np.array([-dh, 0.0, dh]), pitch))
            fine.append(_poses(cand[k, None, :2], cand[k, HEADING] + np.array([-dh, dh]), pitch))
        if fine:
            fine = np.concatenate(fine)
            cand, score = np.concatenate([cand, fine]), np.concatenate([score, self.scores(values, fine)])
        return cand[np.argsort(-score)[:keep]]

    # -- one frame

    def update(self, state: TrackerState, t: float, pixels: np.ndarray, sims: np.ndarray | None = None,
               head: tuple[float, float, float] | None = None) -> TrackedFix | None:
        """Advance the filter to the frame at time t. `sims` is the frame's similarity to each
        frame of the latent map and `head` the sequence head's (lat, lon, radius), both for proposals.
        Returns None while the filter has nothing to start from (no proposal yet)."""
        s = self.settings
        rng = np.random.default_rng([state.seed, state.steps])
        state.steps += 1
        values = self.frame_values(pixels)
        restart = state.particles is None or state.t is None or not (0.0 <= t - state.t <= s.max_gap_s)
        lost = restart or self.is_lost(state)
        props = self.proposals(sims, head, lost)
        wide = np.arange(-30.0, 30.1, 15.0) if lost else np.arange(-20.0, 20.1, 10.0)
        if restart:
            if not props:
                state.particles = None
                return None
            pitch = float(np.mean(self.camera.pitch_bounds))
            seeds = self._search_around(values, [(p, wide, 1.0) for p in props], pitch, keep=max(8, s.particles // 20))
            pick = rng.integers(0, len(seeds), s.particles)
            P = np.empty((s.particles, 5))
            P[:, :4] = seeds[pick]
            P[:, X:Y + 1] += rng.normal(0, s.search_step_m / 2, (s.particles, 2))
            P[:, HEADING] += rng.normal(0, 5.0, s.particles)
            P[:, PITCH] = rng.uniform(*self.camera.pitch_bounds, s.particles) if self.camera.pitch_range_deg \
                else self.camera.pitch_deg
            P[:, SPEED] = rng.uniform(0.0, s.max_speed_mps * 0.75, s.particles)
            logw = np.zeros(s.particles)
        else:
            P = state.particles.astype(np.float64)
            logw = state.logw.astype(np.float64)
            self._predict(P, t - state.t, rng)
            centres = []
            if state.estimate is not None:
                ex, ey, eh = state.estimate
                w = _normalised(logw)
                speed, dt = float(w @ P[:, SPEED]), t - state.t
                ahead = Pose(ex + speed * dt * math.sin(math.radians(eh)), ey + speed * dt * math.cos(math.radians(eh)), eh)
                if lost:  # it may have turned anywhere since: every heading, on a wider grid about the last fix
                    centres.append((Pose(ex, ey, eh), np.arange(0.0, 360.0, 30.0), 2.0))
                centres.append((ahead, np.arange(-60.0, 60.1, 15.0), 1.0))
            centres += [(p, wide, 1.0) for p in props]
            if s.injected and centres:
                w = _normalised(logw)
                pitch = float(w @ P[:, PITCH])
                fresh = self._search_around(values, centres, pitch, keep=s.injected)
                weakest = np.argsort(logw)[:len(fresh)]
                P[weakest, :4] = fresh
                P[weakest, SPEED] = float(np.median(P[:, SPEED]))
                logw[weakest] = float(np.median(logw))

        score = self.scores(values, P)
        logw = logw + s.likelihood_gain * score
        w = _normalised(logw)
        fix_xy, heading, spread = self._estimate(P, w)
        state.score = float(w @ score)
        lost_now = self.is_lost(state)
        if not lost_now:
            state.typical_score = state.score if state.typical_score == 0 else 0.9 * state.typical_score + 0.1 * state.score
        state.estimate = (float(fix_xy[0]), float(fix_xy[1]), heading)
        state.t = float(t)
        if 1.0 / float(np.sum(w * w)) < s.particles / 2:
            P, logw = self._resample(P, w, rng)
        else:
            logw = np.log(np.maximum(w, 1e-300))
        state.particles, state.logw = P.astype(np.float32), logw
        state.spread_m = math.hypot(spread, s.radius_floor_m)
        radius = s.radius_scale * state.spread_m
        if lost_now:
            radius = max(radius, s.lost_radius_m)
        lat, lon = self.ground_map.local.to_latlon(fix_xy)
        return TrackedFix(lat, lon, float(radius), heading, state.score, lost_now)

    def _predict(self, P: np.ndarray, dt: float, rng: np.random.Generator) -> None:
        s, n = self.settings, len(P)
        root = math.sqrt(max(dt, 0.0))
        # A share of the particles may manoeuvre: turn sharply and brake or speed up (corners, U-turns).
        turning = rng.random(n) < s.turn_share
        P[:, HEADING] += rng.normal(0, 1, n) * np.where(turning, s.turn_noise_deg, s.heading_noise_deg) * root
        speed_noise = np.where(turning, s.manoeuvre_speed_noise_mps, s.speed_noise_mps) * root
        P[:, SPEED] = np.clip(P[:, SPEED] + rng.normal(0, 1, n) * speed_noise, 0.0, s.max_speed_mps)
        P[:, PITCH] = np.clip(P[:, PITCH] + rng.normal(0, s.pitch_noise_deg * root, n), *self.pitch_range)
        h = np.radians(P[:, HEADING])
        P[:, X] += P[:, SPEED] * dt * np.sin(h) + rng.normal(0, s.position_noise_m * root, n)
        P[:, Y] += P[:, SPEED] * dt * np.cos(h) + rng.normal(0, s.position_noise_m * root, n)
        P[:, HEADING] %= 360.0

    def _estimate(self, P: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, float, float]:
        """The weighted mean of the densest cell's neighbourhood: (x, y), heading, radius-68 spread."""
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
        return xy, heading, spread

    def _resample(self, P: np.ndarray, w: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Systematic resampling, with a little jitter so copies spread out again."""
        n = len(P)
        positions = (rng.random() + np.arange(n)) / n
        idx = np.minimum(np.searchsorted(np.cumsum(w), positions), n - 1)
        out = P[idx].copy()
        out[:, X:Y + 1] += rng.normal(0, 0.2, (n, 2))
        out[:, HEADING] += rng.normal(0, 1.0, n)
        return out, np.zeros(n)


def _poses(xy: np.ndarray, headings: np.ndarray, pitch: float) -> np.ndarray:
    """Every position of xy (n, 2) with every heading: (n * len(headings), 4) x, y, heading, pitch."""
    return np.column_stack([np.repeat(xy, len(headings), axis=0), np.tile(headings, len(xy)),
                            np.full(len(xy) * len(headings), pitch)])


def _normalised(logw: np.ndarray) -> np.ndarray:
    w = np.exp(logw - logw.max())
    return w / w.sum()
