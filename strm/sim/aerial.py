"""An oblique aerial camera over a real orthophoto draped on terrain, one day at a time.

Each frame is ray cast (strm.sim.raycast, the simulator's own lens and attitude) against the
terrain on a coarse grid of supersampled pixels; between grid rays the ground points are
interpolated, and where a grid cell straddles the horizon every pixel casts its own ray. Each
supersampled pixel reads the level of a Gaussian pyramid whose pixels match its ground
footprint, and the frame is then averaged down, so distant ground does not alias. On top of
the ground: the day's colour grade and season (set once per day on the whole image),
drifting cloud shadows, parked and moving cars and people with their shadows, haze with
distance, a sky where rays miss the ground, blur and sensor noise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from strm.sim.raycast import Lens, Terrain, attitude, cast
from strm.sim.routes import RouteGraph

PYRAMID_LEVELS = 6
SUPERSAMPLE = 2  # rays per output pixel along each axis
GRID_STEP_PX = 4  # supersampled pixels between the rays cast against the terrain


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
    def random(rng: np.random.Generator) -> AerialDay:
        overcast = rng.random() < 0.3
        season = [np.array([0.92, 1.06, 0.92]), np.array([1.12, 1.04, 0.82]), np.array([1.2, 0.94, 0.72])]
        mix = rng.dirichlet([1.0, 1.0, 0.6])
        haze = np.array([205.0, 210.0, 218.0]) if overcast else np.array([190.0, 205.0, 228.0]) * rng.uniform(0.92, 1.04)
        return AerialDay(
            gain=float(rng.uniform(0.7, 1.15) * (0.85 if overcast else 1.0)),
            gamma=float(rng.uniform(0.8, 1.25)),
            tint=rng.uniform(0.92, 1.08, 3) * (np.array([1.06, 1.0, 0.9]) if rng.random() < 0.3 else 1.0),
            saturation=float(rng.uniform(0.6, 1.2) * (0.8 if overcast else 1.0)),
            vegetation=np.asarray(sum(w * s for w, s in zip(mix, season))),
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
               people: int = 120, per_extent_m: float = 500.0) -> AerialMovers:
        """`cars`, `parked` and `people` per square of side `per_extent_m`: as many over the driven square
        as its area holds at that density (at least one of each)."""
        area = (extent_m / per_extent_m) ** 2
        cars, parked, people = (max(1, int(round(n * area))) for n in (cars, parked, people))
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


def _gather(image: np.ndarray, col: np.ndarray, row: np.ndarray, border: tuple) -> np.ndarray:
    """Bilinear samples of `image` at n scattered pixel coordinates -> (n, channels) float32
    (through cv2.remap, whose maps must be under 32767 wide)."""
    n = len(col)
    width = 1024
    rows = -(-n // width)
    c = np.zeros(rows * width, np.float32)
    r = np.zeros(rows * width, np.float32)
    c[:n], r[:n] = col, row
    out = cv2.remap(image, c.reshape(rows, width), r.reshape(rows, width), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_CONSTANT, borderValue=border)
    return out.reshape(rows * width, -1)[:n].astype(np.float32)


class AerialRenderer:
    """Renders (H, W, 3) uint8 RGB frames of one day over a graded orthophoto on `terrain`."""

    def __init__(self, ortho_rgb: np.ndarray, res_m: float, top_left_m: tuple[float, float], lens: Lens,
                 day: AerialDay, movers: AerialMovers | None, rng: np.random.Generator,
                 terrain: Terrain | None = None):
        self.lens = lens
        self.fine = lens.scaled(SUPERSAMPLE)
        self.terrain = terrain if terrain is not None else Terrain.flat()
        self.day = day
        self.movers = movers
        self.res_m = float(res_m)
        self.top_left = top_left_m
        graded = grade(ortho_rgb, day)
        self.levels = [graded]
        for _ in range(PYRAMID_LEVELS - 1):
            self.levels.append(cv2.pyrDown(self.levels[-1]))
        self.haze = day.haze_rgb.astype(np.float32)
        self._clouds = self._cloud_field(ortho_rgb.shape[:2], rng)
        self._noise = [rng.normal(0.0, day.noise_sigma, (lens.height, lens.width, 3)).astype(np.float32)
                       for _ in range(6)]
        self._rng = rng
        W, H, g = self.fine.width, self.fine.height, GRID_STEP_PX
        # Grid rays through the centres of every g-th supersampled pixel, one step beyond the last
        # row and column, so that fine pixel i sits at grid coordinate i / g.
        gu = np.arange(W // g + 1) * g + 0.5
        gv = np.arange(H // g + 1) * g + 0.5
        self._grid_rays = self.fine.rays(*np.meshgrid(gu, gv))  # (Gh, Gw, 3)
        fu, fv = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
        self._to_grid = (fu / g, fv / g)
        self._fine_rays = self.fine.rays(fu + 0.5, fv + 0.5).astype(np.float32)  # (H, W, 3), for the horizon and sky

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

    def ground(self, origin: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per supersampled pixel, the ground point its ray meets, (H, W, 3) float32, and whether it meets it."""
        Gh, Gw, _ = self._grid_rays.shape
        pts, hit = cast(self.terrain, origin, self._grid_rays.reshape(-1, 3) @ R.T)
        grid = np.concatenate([pts.reshape(Gh, Gw, 3), hit.reshape(Gh, Gw, 1)], axis=2).astype(np.float32)
        fine = cv2.remap(grid, *self._to_grid, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        points, share = fine[..., :3], fine[..., 3]
        hit = share > 0.999
        mixed = (share > 1e-3) & ~hit
        if mixed.any():  # cells across the horizon: every pixel its own ray
            exact, ok = cast(self.terrain, origin, self._fine_rays[mixed].astype(np.float64) @ R.T)
            points[mixed] = exact.astype(np.float32)
            hit[mixed] = ok
        return points, hit

    def _texture(self, gx: np.ndarray, gy: np.ndarray, hit: np.ndarray) -> np.ndarray:
        """(H, W, 3) float32 ground colour, each pixel from the pyramid level of its footprint."""
        x0, y0 = self.top_left
        col = (gx - x0) / self.res_m
        row = (y0 - gy) / self.res_m
        dcu, dcv = np.gradient(col, axis=1), np.gradient(col, axis=0)
        dru, drv = np.gradient(row, axis=1), np.gradient(row, axis=0)
        footprint = np.sqrt(np.maximum(np.abs(dcu * drv - dcv * dru), 1e-12))  # source pixels per pixel, per side
        level = np.clip(np.floor(np.log2(np.maximum(footprint, 1.0))), 0, PYRAMID_LEVELS - 1).astype(np.int64)
        out = np.zeros(gx.shape + (3,), np.float32)
        border = tuple(float(v) for v in self.day.haze_rgb)
        level = np.where(hit, level, -1)
        for lev in np.flatnonzero(np.bincount(level.ravel() + 1, minlength=PYRAMID_LEVELS + 1)[1:]):
            sel = level == lev
            scale = 2.0 ** -lev
            out[sel] = _gather(self.levels[lev], col[sel] * scale - 0.5, row[sel] * scale - 0.5, border)
        return out

    # -- one frame

    def render(self, x: float, y: float, z: float, yaw_deg: float, pitch_deg: float, roll_deg: float,
               t: float) -> np.ndarray:
        """The frame of a camera at local metres (x, y) and altitude z (the terrain's heights), at time t."""
        day = self.day
        origin = np.array([x, y, z], np.float64)
        R = attitude(yaw_deg, pitch_deg, roll_deg)
        points, hit = self.ground(origin, R)
        gx, gy = points[..., 0], points[..., 1]
        img = self._texture(gx, gy, hit)
        if self.movers is not None:
            self._draw_movers(img, origin, R, t)
        light: np.ndarray = np.ones(gx.shape, np.float32)
        if self._clouds is not None:
            cell = 4.0
            x0, y0 = self.top_left
            col = ((gx - day.wind_mps[0] * t - x0) / cell).astype(np.float32)
            row = ((y0 - (gy - day.wind_mps[1] * t)) / cell).astype(np.float32)
            light = cv2.remap(self._clouds, col, row, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
        d = points - origin.astype(np.float32)
        dist = np.sqrt(np.einsum("ijk,ijk->ij", d, d))
        fog = -np.expm1(dist * np.float32(-1.0 / day.visibility_m))[..., None]
        img = img * light[..., None] * (1.0 - fog) + self.haze * fog
        if not hit.all():
            up = self._fine_rays @ R[2].astype(np.float32)  # sine of each ray's elevation
            sky_mix = np.clip(up * 4.0, 0.0, 1.0)[..., None].astype(np.float32)
            sky = self.haze * (1 - sky_mix) + day.sky_top_rgb.astype(np.float32) * sky_mix
            img[~hit] = sky[~hit]
        img = cv2.resize(img, (self.lens.width, self.lens.height), interpolation=cv2.INTER_AREA)
        if day.blur_sigma_px > 0.3:
            img = cv2.GaussianBlur(img, (0, 0), day.blur_sigma_px)
        img += self._noise[int(self._rng.integers(0, len(self._noise)))]
        return np.clip(img, 0, 255).astype(np.uint8)

    def _draw_movers(self, img: np.ndarray, origin: np.ndarray, R: np.ndarray, t: float,
                     max_range_m: float = 160.0) -> None:
        mv = self.movers
        if mv is None:
            return
        centre, direction = mv.positions(t)
        rel = centre - origin[:2]
        forward = R[:2, 2] / max(float(np.linalg.norm(R[:2, 2])), 1e-9)
        near = np.flatnonzero((rel @ forward > 2.0) & (np.einsum("ij,ij->i", rel, rel) < max_range_m ** 2))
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
        base = self.terrain.height(centre[near, 0], centre[near, 1])[:, None, None]  # (k, 1, 1)
        shadow_xy = np.concatenate([corners, corners + lift * hgt], axis=1)  # (k, 8, 2)
        pts = np.concatenate([
            np.concatenate([shadow_xy, np.broadcast_to(base, (k, 8, 1))], axis=2),
            np.concatenate([corners, base + np.broadcast_to(hgt, (k, 4, 1))], axis=2)], axis=1)  # (k, 12, 3)
        cam = (pts.reshape(-1, 3) - origin) @ R  # camera frame
        depth = cam[:, 2]
        u_px, v_px = self.fine.pixels(np.where(depth[:, None] > 0.1, cam, 1.0))
        uv = (np.stack([u_px, v_px], axis=-1) - 0.5).reshape(k, 12, 2)
        depth = depth.reshape(k, 12)
        limit = 4 * max(self.fine.width, self.fine.height)
        ok = (depth > 0.5).all(axis=1) & (np.abs(uv) < limit).all(axis=(1, 2))
        uv = np.rint(np.where(np.isfinite(uv), uv, 0)).astype(np.int32)
        shadow = np.zeros(img.shape[:2], np.uint8)
        for i in np.flatnonzero(ok):
            cv2.fillConvexPoly(shadow, cv2.convexHull(uv[i, :8]), 1)
        if shadow.any():
            img[shadow.astype(bool)] *= 0.55
        for i in np.flatnonzero(ok):
            cv2.fillConvexPoly(img, cv2.convexHull(uv[i, 8:]), tuple(float(v) for v in mv.colour[near[i]]))
