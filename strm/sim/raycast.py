"""The simulator's own camera: a lens, a mount, a pose, and rays cast against the terrain.

Written apart from the runtime's camera model on purpose (the tracker must never agree with
the renderer by construction; tests/strm/sim/test_ortho_sim.py fails if this package imports
the runtime's camera module or the tracker). Conventions:

- world: local metres, x east, y north, z up (the terrain's heights in the same metres);
- camera: x right, y down, z along the optical axis (OpenCV's);
- attitude: yaw clockwise from grid north, pitch down from the horizontal, roll about the
  optical axis, positive when the image's right side goes down; applied yaw, then pitch, then
  roll, each about the camera's own axes (scipy's intrinsic Euler angles);
- pixels: continuous coordinates, pixel (i, j) covers [i, i + 1) x [j, j + 1), so its centre is
  (i + 0.5, j + 0.5); the principal point is at (cx, cy) in the same coordinates;
- lens: Brown-Conrady (OpenCV's k1, k2, p1, p2, k3) on normalised coordinates.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

__all__ = ["Lens", "Terrain", "attitude", "cast"]

# The level camera looking north: its right is east, its down is -up, its forward is north.
_LEVEL_NORTH = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])


@dataclass(frozen=True)
class Lens:
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    k1: float = 0.0
    k2: float = 0.0
    p1: float = 0.0
    p2: float = 0.0
    k3: float = 0.0

    @staticmethod
    def from_fov(width: int, height: int, hfov_deg: float, cy_frac: float = 0.5, **distortion: float) -> Lens:
        f = (width / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)
        return Lens(width, height, f, f, width / 2.0, height * cy_frac, **distortion)

    def scaled(self, factor: float) -> Lens:
        """The same lens for an image `factor` times as large (distortion is on normalised coordinates)."""
        return Lens(int(round(self.width * factor)), int(round(self.height * factor)), self.fx * factor,
                    self.fy * factor, self.cx * factor, self.cy * factor, self.k1, self.k2, self.p1, self.p2, self.k3)

    @property
    def distorted(self) -> bool:
        return any((self.k1, self.k2, self.p1, self.p2, self.k3))

    def distort(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Ideal normalised coordinates -> where the lens puts them (normalised)."""
        r2 = x * x + y * y
        radial = 1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3))
        xd = x * radial + 2.0 * self.p1 * x * y + self.p2 * (r2 + 2.0 * x * x)
        yd = y * radial + self.p1 * (r2 + 2.0 * y * y) + 2.0 * self.p2 * x * y
        return xd, yd

    def undistort(self, xd: np.ndarray, yd: np.ndarray, iterations: int = 12) -> tuple[np.ndarray, np.ndarray]:
        """Inverse of `distort` by Newton's method on the 2x2 Jacobian (numerical)."""
        x, y = np.array(xd, np.float64), np.array(yd, np.float64)
        if not self.distorted:
            return x, y
        eps = 1e-6
        for _ in range(iterations):
            fx, fy = self.distort(x, y)
            ex, ey = fx - xd, fy - yd
            ax, ay = self.distort(x + eps, y)
            bx, by = self.distort(x, y + eps)
            j11, j21 = (ax - fx) / eps, (ay - fy) / eps
            j12, j22 = (bx - fx) / eps, (by - fy) / eps
            det = j11 * j22 - j12 * j21
            det = np.where(np.abs(det) < 1e-12, 1e-12, det)
            x = x - (j22 * ex - j12 * ey) / det
            y = y - (-j21 * ex + j11 * ey) / det
        return x, y

    def rays(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """(..., 3) unit rays in the camera frame through continuous pixel coordinates (u, v)."""
        x, y = self.undistort((np.asarray(u, np.float64) - self.cx) / self.fx,
                              (np.asarray(v, np.float64) - self.cy) / self.fy)
        d = np.stack([x, y, np.ones_like(x)], axis=-1)
        return d / np.linalg.norm(d, axis=-1, keepdims=True)

    def pixels(self, cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Camera-frame points (..., 3) with z > 0 -> continuous pixel coordinates (u, v)."""
        z = cam[..., 2]
        xd, yd = self.distort(cam[..., 0] / z, cam[..., 1] / z)
        return self.fx * xd + self.cx, self.fy * yd + self.cy


def attitude(yaw_deg: float, pitch_deg: float, roll_deg: float = 0.0) -> np.ndarray:
    """(3, 3) world-from-camera rotation; its columns are the camera's x (right), y (down), z (forward)."""
    body = Rotation.from_euler("ZXY", [-yaw_deg, -pitch_deg, roll_deg], degrees=True).as_matrix()
    return body @ _LEVEL_NORTH


@dataclass(frozen=True)
class Terrain:
    """Heights (rows north to south) on a grid of `res_m`; (x0, y0) is the top-left corner's
    local metres. Flat ground is a 1 x 1 grid, and heights off the grid are the nearest edge's."""

    z: np.ndarray
    x0: float
    y0: float
    res_m: float

    @staticmethod
    def flat(height_m: float = 0.0) -> Terrain:
        return Terrain(np.full((1, 1), float(height_m)), -1e9, 1e9, 2e9)

    @property
    def flat_height(self) -> float | None:
        lo, hi = float(self.z.min()), float(self.z.max())
        return lo if hi - lo < 1e-9 else None

    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Bilinear heights at local metres (cell centres at half a cell from the corner)."""
        rows, cols = self.z.shape
        c = np.clip((np.asarray(x, np.float64) - self.x0) / self.res_m - 0.5, 0.0, cols - 1.0)
        r = np.clip((self.y0 - np.asarray(y, np.float64)) / self.res_m - 0.5, 0.0, rows - 1.0)
        c0 = np.minimum(c.astype(np.int64), max(cols - 2, 0))
        r0 = np.minimum(r.astype(np.int64), max(rows - 2, 0))
        c1, r1 = np.minimum(c0 + 1, cols - 1), np.minimum(r0 + 1, rows - 1)
        fc, fr = c - c0, r - r0
        z = self.z
        top = z[r0, c0] * (1 - fc) + z[r0, c1] * fc
        bottom = z[r1, c0] * (1 - fc) + z[r1, c1] * fc
        return top * (1 - fr) + bottom * fr


def cast(terrain: Terrain, origin: np.ndarray, rays: np.ndarray, max_range_m: float = 3000.0,
         steps: int = 32, refine: int = 10) -> tuple[np.ndarray, np.ndarray]:
    """Where world rays (N, 3) from `origin` (3,) first meet the terrain: (N, 3) points and (N,)
    bool hit. A ray is marched through the band of heights the terrain spans (the first sample
    below the ground brackets the crossing), then the crossing is bisected."""
    rays = np.asarray(rays, np.float64)
    ox, oy, oz = (float(v) for v in origin)
    dz = rays[:, 2]
    down = dz < -1e-9
    flat = terrain.flat_height
    if flat is not None:
        t = np.where(down, (oz - flat) / np.where(down, -dz, 1.0), np.inf)
        hit = down & (t <= max_range_m) & (t > 0)
        t = np.where(hit, t, 0.0)
        return origin[None, :] + rays * t[:, None], hit
    zmin, zmax = float(terrain.z.min()), float(terrain.z.max())
    points = np.zeros((len(rays), 3))
    hit = np.zeros(len(rays), bool)
    idx = np.flatnonzero(down)
    d = rays[idx]
    t_in = np.maximum((oz - zmax) / -d[:, 2], 0.0)
    t_out = np.minimum((oz - zmin) / -d[:, 2], max_range_m)
    keep = t_out > t_in
    idx, d, t_in, t_out = idx[keep], d[keep], t_in[keep], t_out[keep]

    def below(t: np.ndarray, d: np.ndarray) -> np.ndarray:
        return oz + d[:, 2] * t <= terrain.height(ox + d[:, 0] * t, oy + d[:, 1] * t)

    # March: the first sample under the ground; rays found leave the march.
    lo, hi = np.zeros(len(idx)), np.full(len(idx), np.nan)
    todo = np.arange(len(idx))
    prev = t_in.copy()
    for k in range(1, steps + 1):
        if len(todo) == 0:
            break
        t = t_in[todo] + (t_out[todo] - t_in[todo]) * (k / steps)
        under = below(t, d[todo])
        lo[todo[under]], hi[todo[under]] = prev[todo[under]], t[under]
        prev[todo] = t
        todo = todo[~under]
    found = np.isfinite(hi)
    idx, d, lo, hi = idx[found], d[found], lo[found], hi[found]
    for _ in range(refine):
        mid = 0.5 * (lo + hi)
        under = below(mid, d)
        hi = np.where(under, mid, hi)
        lo = np.where(under, lo, mid)
    t = 0.5 * (lo + hi)
    points[idx] = origin[None, :] + d * t[:, None]
    hit[idx] = True
    return points, hit
