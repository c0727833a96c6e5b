"""Street-level camera: a vectorised voxel-space ray caster over the 2.5-D world.

For each image column we march a ray over the height map at geometrically growing
distances. A sample at depth d with height h projects its top to row
horizon - f (h - camera_h) / d; walking outward, a pixel row shows the first (nearest)
sample whose running-minimum top reaches it. All columns and rows are resolved at once
with one searchsorted, so a 128x128 frame costs a few milliseconds of numpy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from strm.bundle.manifest import CameraModel
from strm.sim.world import BUILDING, LANDMARK, TREE, World

# Vegetation's colour through the year, as RGB gains: lush, dry, autumn. A day mixes them.
SEASONS = (np.array([0.92, 1.06, 0.92]), np.array([1.12, 1.04, 0.82]), np.array([1.2, 0.94, 0.72]))


@dataclass(frozen=True)
class Appearance:
    """One day's look: light, tint, sky, sun, haze and sensor noise."""

    gain: float
    tint: np.ndarray  # per-channel RGB gain
    sky_top: np.ndarray
    sky_horizon: np.ndarray
    sun_azimuth_deg: float
    haze: float  # 0 = clear
    noise_sigma: float  # camera noise in 8-bit units
    season: np.ndarray = field(default_factory=lambda: np.ones(3))  # RGB gain on vegetation: lush, dry or autumn

    @staticmethod
    def random(rng: np.random.Generator) -> Appearance:
        overcast = rng.random() < 0.35
        sky_top = np.array([150, 155, 165]) if overcast else np.array([70, 120, 200]) * rng.uniform(0.85, 1.1)
        sky_hor = np.array([200, 200, 205]) if overcast else np.array([185, 205, 230]) * rng.uniform(0.9, 1.05)
        return Appearance(
            gain=float(rng.uniform(0.7, 1.15)) * (0.9 if overcast else 1.0),
            tint=rng.uniform(0.9, 1.1, 3) * (np.array([1.08, 1.0, 0.9]) if rng.random() < 0.3 else 1.0),
            sky_top=sky_top, sky_horizon=sky_hor,
            sun_azimuth_deg=float(rng.uniform(90, 270)),
            haze=float(rng.uniform(0.2, 0.6) if overcast else rng.uniform(0.05, 0.3)),
            noise_sigma=float(rng.uniform(2.0, 6.0)),
            season=np.asarray(sum(w * g for w, g in zip(rng.dirichlet([1.0, 1.0, 0.6]), SEASONS))),
        )


@dataclass(frozen=True)
class Movers:
    """Pedestrians and vehicles as upright discs moving along the streets.

    Each mover runs back and forth along one street line: position(t) is a triangle wave,
    so it stays on the street forever without any path planning.
    """

    axis: np.ndarray  # 0: moves along x (on a horizontal street), 1: along y
    line: np.ndarray  # the fixed coordinate (street centre + lateral offset)
    start: np.ndarray  # lower end of its beat
    length: np.ndarray
    speed: np.ndarray
    phase: np.ndarray
    radius: np.ndarray
    height: np.ndarray
    colour: np.ndarray  # (k, 3)

    @staticmethod
    def random(world: World, rng: np.random.Generator) -> Movers:
        p = world.preset
        n_ped, n_veh, n_park = p.pedestrians, p.vehicles, p.parked
        k = n_ped + n_veh + n_park
        ped = np.arange(k) < n_ped
        parked = np.arange(k) >= n_ped + n_veh
        half = p.street_w_m / 2
        side = rng.choice([-1, 1], k)
        lateral = np.where(ped, side * (half + 0.75), np.where(parked, side * (half - 0.9), side * half * 0.45))
        lo, hi = world.nodes[0] - 10, world.nodes[-1] + 10
        return Movers(
            axis=rng.integers(0, 2, k), line=rng.choice(world.streets, k) + lateral,
            start=np.where(parked, rng.uniform(lo, hi, k), lo), length=np.where(parked, 1e-3, hi - lo),
            speed=np.where(ped, rng.uniform(0.8, 1.6, k), np.where(parked, 0.0, rng.uniform(3.0, 8.0, k))),
            phase=rng.uniform(0, 1000, k) * ~parked,
            radius=np.where(ped, 0.35, 1.1), height=np.where(ped, rng.uniform(1.5, 1.9, k), 1.5),
            colour=rng.uniform(30, 230, (k, 3)),
        )

    def positions(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        s = (self.phase + self.speed * t) % (2 * self.length)
        along = self.start + np.where(s < self.length, s, 2 * self.length - s)
        x = np.where(self.axis == 0, along, self.line)
        y = np.where(self.axis == 0, self.line, along)
        return x, y


HORIZON_FRAC = 0.45  # the horizon's row / height: a lens shifted up shows more street


class Camera:
    """Renders RGB uint8 frames of a world from (x, y, heading) poses."""

    def __init__(self, world: World, width: int = 128, height: int = 128, fov_deg: float = 90.0,
                 steps: int = 160, near_m: float = 0.4):
        self.world, self.w, self.h = world, width, height
        self.fov_deg = fov_deg
        self.f = (width / 2) / math.tan(math.radians(fov_deg) / 2)
        self.horizon = height * HORIZON_FRAC
        self.cam_z = world.preset.camera_h_m
        far = world.preset.view_range_m
        self.dist = near_m * (far / near_m) ** (np.arange(steps) / (steps - 1))  # (S,)
        offsets = np.arctan(((np.arange(width) + 0.5) - width / 2) / self.f)
        self.col_angle = offsets  # (W,) relative to heading
        self.cos_off = np.cos(offsets)
        rows = np.arange(height) + 0.5
        self.rows = rows
        self.sky_mix = np.clip((self.horizon - rows) / self.horizon, 0, 1)  # 0 at horizon, 1 at top
        self._col_offset = np.arange(width)[:, None] * (4 * height + 16)
        # The ground is drawn from where each pixel's ray meets it exactly, filtered to the pixel's
        # footprint: sampling it at the ray caster's distance steps would draw rings of constant
        # distance, which follow the camera and tell a lookup where it is better than the scene does.
        import cv2

        levels: list[np.ndarray] = [world.top.astype(np.float32)]
        while len(levels) < 6 and min(levels[-1].shape[:2]) > 8:
            levels.append(cv2.pyrDown(levels[-1]))
        self._ground_levels = levels
        below = np.maximum(rows - self.horizon, 1e-3)  # rows below the horizon
        self._ground_depth = self.f * self.cam_z / below  # (H,) perpendicular distance of the ground at each row
        footprint = np.sqrt(self._ground_depth / self.f * self._ground_depth ** 2 / (self.f * self.cam_z))
        self._ground_level = np.clip(np.floor(np.log2(np.maximum(footprint / world.res, 1.0))), 0,
                                     len(levels) - 1).astype(np.int64)

    def _ground_colour(self, x: float, y: float, ang: np.ndarray, look: Appearance) -> np.ndarray:
        """(W, H, 3) the ground texture where each pixel's ray meets flat ground (rows below the
        horizon), bilinear from the pyramid level of the pixel's footprint, in the day's season."""
        import cv2

        wd = self.world
        along = self._ground_depth[None, :] / self.cos_off[:, None]  # (W, H) distance along each ray
        gx = x + np.sin(ang)[:, None] * along
        gy = y + np.cos(ang)[:, None] * along
        out = np.empty((self.w, self.h, 3), np.float32)
        for level in np.unique(self._ground_level):
            rows = np.flatnonzero(self._ground_level == level)
            scale = 1.0 / (wd.res * 2 ** level)
            mx = (gx[:, rows] * scale - 0.5).astype(np.float32)
            my = ((wd.size_m - gy[:, rows]) * scale - 0.5).astype(np.float32)
            out[:, rows] = cv2.remap(self._ground_levels[level], mx, my, cv2.INTER_LINEAR,
                                     borderMode=cv2.BORDER_REPLICATE)
        green = (out[..., 1] > 1.1 * out[..., 0]) & (out[..., 1] > 1.1 * out[..., 2])
        out[green] *= look.season.astype(np.float32)
        return out

    @property
    def model(self) -> CameraModel:
        """This camera as a pinhole over flat ground (what a drive's camera.json records): a level
        optical axis with the principal point at the horizon's row."""
        return CameraModel(width=self.w, height=self.h, hfov_deg=self.fov_deg, cy_frac=HORIZON_FRAC,
                           height_m=self.cam_z, pitch_deg=0.0)

    def _facade_detail(self, colour: np.ndarray, built: np.ndarray, rows: np.ndarray, cols: np.ndarray,
                       z: np.ndarray, along: np.ndarray) -> np.ndarray:
        """Each building's own facade: its window grid (floor height, window width and pitch), and on
        the ground floor its shop front (display windows in the shop's colour) under its sign."""
        wd = self.world
        assert wd.style is not None and wd.shop is not None and wd.sign is not None, "a world with buildings"
        style = wd.style[rows, cols].astype(np.float32) / 10.0  # (W, H, 3) metres
        floor, win, pitch = np.maximum(style[..., 0], 2.0), style[..., 1], np.maximum(style[..., 2], 0.5)
        shop = wd.shop[rows, cols].astype(np.float32)
        sign = wd.sign[rows, cols].astype(np.float32)
        has_shop = built & (shop.sum(axis=-1) > 0)
        upper = built & ~(has_shop & (z < 4.0))
        window = upper & ((z % floor) > 0.35 * floor) & ((z % floor) < 0.8 * floor) & ((along % pitch) < win)
        out = np.where(window[..., None], colour * 0.45 + np.array([40, 55, 75], np.float32), colour)
        front = has_shop & (z < 3.2)
        display = front & (z > 0.4) & (z < 2.6) & ((along % 4.0) < 3.2)
        out = np.where(front[..., None], shop, out)
        out = np.where(display[..., None], shop * 0.35 + np.array([30, 35, 45], np.float32), out)
        board = has_shop & (z >= 3.2) & (z < 4.0)
        return np.where(board[..., None], sign, out)

    def render(self, x: float, y: float, heading_deg: float, look: Appearance,
               movers: Movers | None, t: float, rng: np.random.Generator) -> np.ndarray:
        wd = self.world
        S = len(self.dist)
        ang = math.radians(heading_deg) + self.col_angle  # (W,)
        xs = x + np.sin(ang)[:, None] * self.dist[None, :]  # (W, S) east
        ys = y + np.cos(ang)[:, None] * self.dist[None, :]  # north
        row, col = wd.cell(xs, ys)
        hgt = wd.height[row, col].astype(np.float64)
        kind = wd.kind[row, col]
        top = wd.top[row, col].astype(np.float32)
        fac = wd.facade[row, col].astype(np.float32)
        for surface in (top, fac):  # the season on whatever is green: grass, trees
            green = (surface[..., 1] > 1.1 * surface[..., 0]) & (surface[..., 1] > 1.1 * surface[..., 2])
            surface[green] *= look.season.astype(np.float32)
        outside = (xs < 0) | (ys < 0) | (xs >= wd.size_m) | (ys >= wd.size_m)
        hgt[outside] = 0.0

        if movers is not None:
            mx, my = movers.positions(t)
            near = (mx - x) ** 2 + (my - y) ** 2 < self.dist[-1] ** 2
            for i in np.flatnonzero(near):
                hit = (xs - mx[i]) ** 2 + (ys - my[i]) ** 2 < movers.radius[i] ** 2
                if hit.any():
                    hgt[hit] = np.maximum(hgt[hit], movers.height[i])
                    top[hit] = movers.colour[i]
                    fac[hit] = movers.colour[i]
                    kind[hit] = BUILDING

        depth = self.dist[None, :] * self.cos_off[:, None]  # perpendicular depth, no fisheye
        r_top = self.horizon - self.f * (hgt - self.cam_z) / depth
        r_top = np.clip(r_top, -1.0, self.h + 1.0)
        reach = np.minimum.accumulate(r_top, axis=1)  # non-increasing along the ray
        # First sample s with reach[s] <= row: searchsorted on -reach (non-decreasing),
        # made globally sorted by a per-column offset.
        keys = (-reach + self._col_offset).ravel()
        queries = (-self.rows[None, :] + self._col_offset).ravel()
        s_hit = np.searchsorted(keys, queries, side="left").reshape(self.w, self.h)
        s_hit -= np.arange(self.w)[:, None] * S
        sky = s_hit >= S
        s_idx = np.minimum(s_hit, S - 1)
        cols = np.arange(self.w)[:, None]

        # World height seen at each pixel decides wall vs top surface.
        d_pix = depth[cols, s_idx]
        z_pix = self.cam_z + (self.horizon - self.rows[None, :]) * d_pix / self.f
        h_pix = hgt[cols, s_idx]
        k_pix = kind[cols, s_idx]
        # A wall needs height: at ground level a sample just past the ground point (the distance
        # steps are coarse) would otherwise count as a wall of the cell's empty facade colour.
        wall = (z_pix < h_pix - 0.05) & (h_pix > 0.05)
        colour = np.where(wall[..., None], fac[cols, s_idx], top[cols, s_idx])
        ground = ~wall & ~sky & (h_pix < 0.05) & (self.rows[None, :] > self.horizon)
        if ground.any():
            colour[ground] = self._ground_colour(x, y, ang, look)[ground]

        # Walls: windows in rows of floors, and sun/shade by which face the ray entered.
        built = wall & ((k_pix == BUILDING) | (k_pix == LANDMARK))
        xh, yh = xs[cols, s_idx], ys[cols, s_idx]
        s_prev = np.maximum(s_idx - 1, 0)
        x_face = col[cols, s_idx] != col[cols, s_prev]
        along = np.where(x_face, yh, xh)
        if wd.style is None:
            window = built & ((z_pix % 3.2) > 1.1) & ((z_pix % 3.2) < 2.4) & ((along % 3.0) < 1.8) & (k_pix == BUILDING)
            colour = np.where(window[..., None], colour * 0.45 + np.array([40, 55, 75], np.float32), colour)
        else:
            colour = self._facade_detail(colour, built & (k_pix == BUILDING), row[cols, s_idx], col[cols, s_idx],
                                         z_pix, along)
        sun = math.radians(look.sun_azimuth_deg)
        face_light = np.where(x_face, 0.78 + 0.22 * abs(math.sin(sun)), 0.78 + 0.22 * abs(math.cos(sun)))
        colour = np.where(wall[..., None], colour * face_light[..., None], colour)
        leaves = wall & (k_pix == TREE)
        if leaves.any():
            colour[leaves] *= rng.uniform(0.75, 1.15, (int(leaves.sum()), 1))

        # Haze with depth, sky above everything.
        fog = (1.0 - np.exp(-look.haze * 3.0 * d_pix / self.dist[-1]))[..., None]
        colour = colour * (1 - fog) + look.sky_horizon * fog
        sky_colour = look.sky_horizon[None, :] * (1 - self.sky_mix[:, None]) + look.sky_top[None, :] * self.sky_mix[:, None]
        colour = np.where(sky[..., None], sky_colour[None, :, :], colour)

        img = colour.transpose(1, 0, 2) * (look.gain * look.tint)  # (H, W, 3)
        img += rng.normal(0.0, look.noise_sigma, img.shape)
        return np.clip(img, 0, 255).astype(np.uint8)
