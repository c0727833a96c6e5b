"""An oblique aerial camera over a real orthophoto, one day at a time.

The ground is the orthophoto on the plane z = 0 (no relief: what a planar homography
gives, which is exact for flat ground and what a drone 25 m up sees of a flat campus).
A frame is a few `cv2.warpPerspective` calls, one per band of rows, each band from the
level of a Gaussian pyramid whose pixels match the band's ground footprint, so distant
rows do not alias. On top of the ground: the day's colour grade and season (set once per
day on the whole image), drifting cloud shadows, parked and moving cars and people with
their shadows, haze with distance, a sky above the horizon, blur and sensor noise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from strm.manifest import CameraModel
from strm.runtime.camera import CameraGeometry
from strm.sim.routes import RouteGraph

PYRAMID_LEVELS = 6
COARSE_STEP_PX = 8  # haze and cloud shadows are smooth: computed on a grid this coarse, then resized


@dataclass(frozen=True)
class AerialDay:
    """One day's look: light, colour, season, haze, clouds and the camera's noise."""

    gain: float
    gamma: float
    tint: np.ndarray  # (3,) RGB gain
    saturation: float
    vegetation: np.ndarray  # (3,) RGB gain on vegetation: lush, dry or autumn
    haze_rgb: np.ndarray
    sky_top_rgb: np.ndarray
    visibility_m: float  # haze reaches 63 % at this distance
    cloud_cover: float  # share of the ground in cloud shadow
    cloud_darkness: float  # light left in a shadow
    cloud_scale_m: float
    wind_mps: np.ndarray  # (2,) east, north drift of the clouds
    noise_sigma: float
    blur_sigma_px: float
    sun_azimuth_deg: float

    @staticmethod
    def random(rng: np.random.Generator) -> "AerialDay":
        overcast = rng.random() < 0.3
        season = [np.array([0.92, 1.06, 0.92]), np.array([1.12, 1.04, 0.82]), np.array([1.2, 0.94, 0.72])]
        mix = rng.dirichlet([1.0, 1.0, 0.6])
        haze = np.array([205.0, 210.0, 218.0]) if overcast else np.array([190.0, 205.0, 228.0]) * rng.uniform(0.92, 1.04)
        return AerialDay(
            gain=float(rng.uniform(0.7, 1.15) * (0.85 if overcast else 1.0)),
            gamma=float(rng.uniform(0.8, 1.25)),
            tint=rng.uniform(0.92, 1.08, 3) * (np.array([1.06, 1.0, 0.9]) if rng.random() < 0.3 else 1.0),
            saturation=float(rng.uniform(0.6, 1.2) * (0.8 if overcast else 1.0)),
            vegetation=sum(w * s for w, s in zip(mix, season)),
            haze_rgb=haze,
            sky_top_rgb=np.array([150.0, 155.0, 165.0]) if overcast else np.array([70.0, 120.0, 200.0]),
            visibility_m=float(rng.uniform(180.0, 350.0) if overcast else rng.uniform(300.0, 900.0)),
            cloud_cover=float(0.0 if overcast else rng.choice([0.0, rng.uniform(0.15, 0.5)], p=[0.3, 0.7])),
            cloud_darkness=float(rng.uniform(0.45, 0.75)),
            cloud_scale_m=float(rng.uniform(40.0, 120.0)),
            wind_mps=rng.normal(0.0, 3.0, 2),
            noise_sigma=float(rng.uniform(2.0, 7.0)),
            blur_sigma_px=float(rng.uniform(0.0, 0.9)),
            sun_azimuth_deg=float(rng.uniform(100.0, 260.0)),
        )


def grade(rgb: np.ndarray, day: AerialDay) -> np.ndarray:
    """The day's colour on the whole orthophoto: season on vegetation, saturation, tint,
    gain and gamma. uint8 in, uint8 out."""
    img = rgb.astype(np.float32) * np.float32(1.0 / 255.0)
    s = img.sum(axis=-1)
    exg = (2 * img[..., 1] - img[..., 0] - img[..., 2]) / np.maximum(s, 1e-3)
    veg = np.clip(exg * 10.0, 0.0, 1.0)[..., None]  # 0 on grey ground, 1 on clearly green cover
    img *= 1.0 + veg * (day.vegetation.astype(np.float32) - 1.0)
    grey = img.mean(axis=-1, keepdims=True)
    img = grey + (img - grey) * np.float32(day.saturation)
    img *= (day.tint * day.gain).astype(np.float32)
    np.clip(img, 0.0, 1.0, out=img)
    img **= np.float32(day.gamma)
    return (img * 255.0 + 0.5).astype(np.uint8)


@dataclass(frozen=True)
class AerialMovers:
    """Cars and people, each running back and forth along a segment (speed 0: parked).

    Position at t: a triangle wave along the segment, so it never leaves it."""

    start: np.ndarray  # (k, 2) local metres
    direction: np.ndarray  # (k, 2) unit vectors
    length: np.ndarray  # (k,)
    speed: np.ndarray
    phase: np.ndarray
    size: np.ndarray  # (k, 2) along, across metres
    height: np.ndarray
    colour: np.ndarray  # (k, 3)

    @staticmethod
    def random(graph: RouteGraph, extent_m: float, rng: np.random.Generator, cars: int = 60, parked: int = 80,
               people: int = 120) -> "AerialMovers":
        edges = np.asarray(graph.edges)
        a, b = graph.nodes[edges[:, 0]], graph.nodes[edges[:, 1]]

        def on_edges(n: int, side_m: tuple[float, float]):
            e = rng.integers(0, len(edges), n)
            d = b[e] - a[e]
            length = np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-6)
            u = d / length[:, None]
            normal = np.column_stack([u[:, 1], -u[:, 0]])
            lateral = rng.choice([-1.0, 1.0], n) * rng.uniform(*side_m, n)
            return a[e] + normal * lateral[:, None], u, length

        s_car, u_car, l_car = on_edges(cars, (1.5, 4.0))
        s_park, u_park, _ = on_edges(parked, (4.0, 12.0))
        s_park = s_park + u_park * rng.uniform(0, 40, parked)[:, None]
        ang = rng.uniform(0, 2 * np.pi, people)
        u_ped = np.column_stack([np.cos(ang), np.sin(ang)])
        s_ped = rng.uniform(0.0, extent_m, (people, 2))
        car_colours = rng.choice(np.array([[235, 235, 235], [25, 25, 28], [150, 150, 155], [160, 30, 30],
                                           [30, 60, 140], [200, 200, 190]], float), cars + parked)
        k_car = cars + parked
        return AerialMovers(
            start=np.concatenate([s_car, s_park, s_ped]),
            direction=np.concatenate([u_car, u_park, u_ped]),
            length=np.concatenate([l_car, np.ones(parked), rng.uniform(10, 40, people)]),
            speed=np.concatenate([rng.uniform(3.0, 9.0, cars), np.zeros(parked), rng.uniform(0.8, 1.6, people)]),
            phase=rng.uniform(0, 1000, k_car + people),
            size=np.concatenate([np.column_stack([rng.uniform(4.0, 5.2, k_car), rng.uniform(1.7, 2.0, k_car)]),
                                 np.full((people, 2), 0.55)]),
            height=np.concatenate([rng.uniform(1.4, 1.9, k_car), rng.uniform(1.5, 1.9, people)]),
            colour=np.concatenate([car_colours * rng.uniform(0.9, 1.1, (k_car, 1)),
                                   rng.uniform(30, 230, (people, 3))]),
        )

    def positions(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """(k, 2) centres and (k, 2) unit headings at time t."""
        span = np.maximum(self.length, 1e-6)
        s = (self.phase + self.speed * t) % (2 * span)
        along = np.where(s < span, s, 2 * span - s)
        sign = np.where(s < span, 1.0, -1.0)[:, None]
        return self.start + self.direction * along[:, None], self.direction * sign


class AerialRenderer:
    """Renders (H, W, 3) uint8 RGB frames of one day over a graded orthophoto."""

    def __init__(self, ortho_rgb: np.ndarray, res_m: float, top_left_m: tuple[float, float], camera: CameraModel,
                 day: AerialDay, movers: AerialMovers | None, rng: np.random.Generator):
        self.camera = camera
        self.geometry = CameraGeometry(camera)
        self.day = day
        self.movers = movers
        self.res_m = float(res_m)
        self.top_left = top_left_m
        graded = grade(ortho_rgb, day)
        self.levels = [graded]
        for _ in range(PYRAMID_LEVELS - 1):
            self.levels.append(cv2.pyrDown(self.levels[-1]))
        self.haze = day.haze_rgb.astype(np.float32)
        self._border = tuple(float(v) for v in day.haze_rgb)
        self._clouds = self._cloud_field(ortho_rgb.shape[:2], rng)
        self._noise = [rng.normal(0.0, day.noise_sigma, (camera.height, camera.width, 3)).astype(np.float32)
                       for _ in range(6)]
        self._rng = rng
        step = COARSE_STEP_PX
        self._coarse_u = (np.arange(camera.width // step) + 0.5) * step
        self._coarse_v = (np.arange(camera.height // step) + 0.5) * step
        rows = np.arange(camera.height) + 0.5
        self._rows = rows
        sky_mix = np.clip(1.0 - rows / camera.height * 2.0, 0.0, 1.0)[:, None]
        self._sky = (self.haze[None, :] * (1 - sky_mix) + day.sky_top_rgb.astype(np.float32)[None, :] * sky_mix)

    def _cloud_field(self, shape: tuple[int, int], rng: np.random.Generator) -> np.ndarray | None:
        """Light left by cloud shadows on a 4 m grid over the image (tiles seamlessly)."""
        d = self.day
        if d.cloud_cover <= 0:
            return None
        cell = 4.0
        h = int(shape[0] * self.res_m / cell) + 1
        w = int(shape[1] * self.res_m / cell) + 1
        noise = rng.normal(size=(h, w)).astype(np.float32)
        k = d.cloud_scale_m / cell
        spectrum = np.fft.fft2(noise)
        fy, fx = np.fft.fftfreq(h)[:, None], np.fft.fftfreq(w)[None, :]
        spectrum *= np.exp(-((fx ** 2 + fy ** 2) * (k ** 2) * 2.0))
        field = np.real(np.fft.ifft2(spectrum))
        field = (field - field.mean()) / (field.std() + 1e-9)
        threshold = float(np.quantile(field, 1.0 - d.cloud_cover))
        shade = np.clip((field - threshold) * 3.0, 0.0, 1.0)  # soft edges
        return (1.0 - shade * (1.0 - d.cloud_darkness)).astype(np.float32)

    # -- geometry

    def _band_levels(self, pitch_deg: float, height_m: float) -> np.ndarray:
        """Pyramid level per image row (-1: at or above the horizon)."""
        f = self.camera.focal_px
        cy = self.camera.height * self.camera.cy_frac
        below = math.radians(pitch_deg) + np.arctan((self._rows - cy) / f)  # angle below the horizontal
        ok = below > math.radians(0.2)
        rng_m = height_m / np.sin(np.where(ok, below, 1.0))
        across = rng_m / f
        along = across / np.sin(np.where(ok, below, 1.0))
        footprint = np.sqrt(across * along)
        level = np.floor(np.log2(np.maximum(footprint / self.res_m, 1.0))).astype(np.int64)
        return np.where(ok, np.clip(level, 0, PYRAMID_LEVELS - 1), -1)

    def _ground_warp(self, H: np.ndarray, levels: np.ndarray) -> np.ndarray:
        """Every ground row from its pyramid level; rows above the horizon stay haze-coloured."""
        W, Hh = self.camera.width, self.camera.height
        out = np.empty((Hh, W, 3), np.uint8)
        out[:] = np.asarray(self._border, np.uint8)
        x0, y0 = self.top_left
        v = 0
        while v < Hh:
            lev = int(levels[v])
            v1 = v + 1
            while v1 < Hh and levels[v1] == lev:
                v1 += 1
            if lev >= 0:
                r = self.res_m * (2 ** lev)
                A = np.array([[r, 0.0, x0 + 0.5 * r], [0.0, -r, y0 - 0.5 * r], [0.0, 0.0, 1.0]])
                S = np.array([[1.0, 0.0, -0.5], [0.0, 1.0, -0.5 - v], [0.0, 0.0, 1.0]])
                out[v:v1] = cv2.warpPerspective(self.levels[lev], S @ H @ A, (W, v1 - v), flags=cv2.INTER_LINEAR,
                                                borderMode=cv2.BORDER_CONSTANT, borderValue=self._border)
            v = v1
        return out

    def _coarse_ground(self, x: float, y: float, heading_deg: float, pitch_deg: float, height_m: float):
        uu, vv = np.meshgrid(self._coarse_u, self._coarse_v)
        right, forward, valid = self.geometry.ground_offsets(uu, vv, pitch_deg, height_m)
        h = math.radians(heading_deg)
        gx = x + right * math.cos(h) + forward * math.sin(h)
        gy = y - right * math.sin(h) + forward * math.cos(h)
        dist = np.sqrt(right ** 2 + forward ** 2 + height_m ** 2)
        return gx, gy, np.where(valid, dist, np.inf)

    # -- one frame

    def render(self, x: float, y: float, heading_deg: float, pitch_deg: float, height_m: float,
               t: float) -> np.ndarray:
        cam, day = self.camera, self.day
        H = self.geometry.plane_to_image(x, y, heading_deg, pitch_deg, height_m)
        levels = self._band_levels(pitch_deg, height_m)
        ground = self._ground_warp(H, levels).astype(np.float32)
        if self.movers is not None:
            self._draw_movers(ground, x, y, heading_deg, pitch_deg, height_m, t)

        gx, gy, dist = self._coarse_ground(x, y, heading_deg, pitch_deg, height_m)
        size = (cam.width, cam.height)
        light = np.ones_like(dist, dtype=np.float32)
        if self._clouds is not None:
            cell = 4.0
            x0, y0 = self.top_left
            col = ((gx - day.wind_mps[0] * t - x0) / cell).astype(np.float32)
            row = ((y0 - (gy - day.wind_mps[1] * t)) / cell).astype(np.float32)
            col = np.where(np.isfinite(col), col, 0).astype(np.float32)
            row = np.where(np.isfinite(row), row, 0).astype(np.float32)
            light = cv2.remap(self._clouds, col, row, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
        fog = (1.0 - np.exp(-dist / day.visibility_m)).astype(np.float32)
        light = cv2.resize(light, size, interpolation=cv2.INTER_LINEAR)[..., None]
        fog = cv2.resize(fog, size, interpolation=cv2.INTER_LINEAR)[..., None]
        img = ground * light * (1.0 - fog) + self.haze * fog

        horizon = self.geometry.horizon_v(pitch_deg)
        sky_rows = self._rows < horizon + 1.0
        if sky_rows.any():
            img[sky_rows] = self._sky[sky_rows][:, None, :]
        if day.blur_sigma_px > 0.3:
            img = cv2.GaussianBlur(img, (0, 0), day.blur_sigma_px)
        img += self._noise[int(self._rng.integers(0, len(self._noise)))]
        return np.clip(img, 0, 255).astype(np.uint8)

    def _draw_movers(self, img: np.ndarray, x: float, y: float, heading_deg: float, pitch_deg: float,
                     height_m: float, t: float, max_range_m: float = 160.0) -> None:
        mv = self.movers
        centre, direction = mv.positions(t)
        h = math.radians(heading_deg)
        rel = centre - np.array([x, y])
        ahead = rel @ np.array([math.sin(h), math.cos(h)])
        near = np.flatnonzero((ahead > 2.0) & (np.einsum("ij,ij->i", rel, rel) < max_range_m ** 2))
        if len(near) == 0:
            return
        u = direction[near]  # (k, 2)
        n = np.column_stack([u[:, 1], -u[:, 0]])
        a, c = mv.size[near, :1] / 2, mv.size[near, 1:] / 2
        corners = centre[near][:, None, :] + np.stack([u * a + n * c, u * a - n * c, -u * a - n * c, -u * a + n * c],
                                                      axis=1)  # (k, 4, 2)
        sun = math.radians(self.day.sun_azimuth_deg)
        lift = -np.array([math.sin(sun), math.cos(sun)]) * 0.7  # shadows point away from the sun
        k = len(near)
        hgt = mv.height[near][:, None, None]
        shadow_xy = np.concatenate([corners, corners + lift * hgt], axis=1)  # (k, 8, 2)
        pts = np.concatenate([
            np.concatenate([shadow_xy, np.zeros((k, 8, 1))], axis=2),
            np.concatenate([corners, np.broadcast_to(hgt, (k, 4, 1))], axis=2)], axis=1)  # (k, 12, 3)
        uv, depth = self.geometry.project(pts.reshape(-1, 3), x, y, heading_deg, pitch_deg, height_m)
        uv, depth = (uv - 0.5).reshape(k, 12, 2), depth.reshape(k, 12)
        limit = 4 * max(self.camera.width, self.camera.height)
        ok = (depth > 0.5).all(axis=1) & (np.abs(uv) < limit).all(axis=(1, 2))
        uv = np.rint(np.where(np.isfinite(uv), uv, 0)).astype(np.int32)
        shadow = np.zeros(img.shape[:2], np.uint8)
        for i in np.flatnonzero(ok):
            cv2.fillConvexPoly(shadow, cv2.convexHull(uv[i, :8]), 1)
        if shadow.any():
            img[shadow.astype(bool)] *= 0.55
        for i in np.flatnonzero(ok):
            cv2.fillConvexPoly(img, uv[i, 8:], tuple(float(v) for v in mv.colour[near[i]]))
