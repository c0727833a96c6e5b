"""The tracker's compared pixels cast onto the ground for many poses at once, and scored there.

A compared pixel's ray is fixed in the camera (its lens undistorted once, when the tracker is
built), so for a pose it is R @ ray, and where it meets the ground is the camera's position plus
the ray times the drop to the ground over its downward component. For every pose and point at
once that is one matrix product (the poses' rotations stacked over the rays) and a few array
operations; over terrain, the drop is found by fixed-point steps against the height grid from
the drop to the ground below the camera. The result is kept in the ground map's pixel grid (what
cv2.remap samples), so no conversion from metres is paid per point.

The correlation of a pose's points with the frame, with the map values' mean over the valid
points taken out, is written through sums (of m, m^2, m.v, and v over the valid points), which
need no masked copy of the sampled values.
"""

from __future__ import annotations

import cv2
import numpy as np

from strm.runtime.camera import rotations
from strm.runtime.ground_map import GroundMap
from strm.runtime.terrain import GroundHeights

__all__ = ["GroundProjection", "OFF_MAP"]

X, Y, HEADING, PITCH, ROLL, ALT = range(6)
OFF_MAP = np.float32(-1e4)  # a pixel coordinate off any map: cv2.remap reads the constant border (0) there
MIN_DROP_M = 0.05  # a camera at or below the ground still casts its rays from just above it
MIN_DOWN = 1e-3  # a ray must fall at least this much per unit length to meet the ground


class GroundProjection:
    """Shared by every stream of a tracker: the compared rays, the ground map's grid and the terrain's."""

    def __init__(self, rays: np.ndarray, ground_map: GroundMap, terrain: GroundHeights, max_reach_m: float,
                 iterations: int):
        self.rays = np.ascontiguousarray(np.asarray(rays, np.float64).T, np.float32)  # (3, P)
        self.ground_map = ground_map
        self.terrain = terrain
        self.iterations = 0 if terrain.is_flat else max(int(iterations) - 1, 0)  # terrain lookups after the flat step
        g = ground_map.spec
        # The grid the drop is found on: the terrain's, else the map's; the map's pixels are `zoom` of its cells.
        if terrain.spec is None:
            self.grid = (g.x0, g.y0, g.res_m)
        else:
            self.grid = (terrain.spec.x0, terrain.spec.y0, terrain.spec.res_m)
        gx0, gy0, cell = self.grid
        self.zoom = cell / g.res_m
        # map pixel = zoom * grid cell + offset (both with OpenCV's integer centres)
        self.offset = ((gx0 - g.x0) / g.res_m + 0.5 * self.zoom - 0.5, (g.y0 - gy0) / g.res_m + 0.5 * self.zoom - 0.5)
        self.max_reach_cells2 = float((max_reach_m / cell) ** 2)

    @property
    def points(self) -> int:
        return self.rays.shape[1]

    def pixels(self, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Poses (n, >= 6) -> the compared points on the ground, in the ground map's pixels: cols, rows
        (n, P) float32, and valid (n, P): the ray falls and meets the ground within max_reach_m of the
        point below the camera. An invalid point's coordinates are OFF_MAP."""
        n, p = len(poses), self.points
        gx0, gy0, cell = self.grid
        R = rotations(poses[:, HEADING], poses[:, PITCH], poses[:, ROLL])  # (n, 3, 3)
        # World east, north (as grid rows: down) in cells per metre, and up, component-major so that each is
        # contiguous: one product for every pose and ray (einsum, whose rows do not depend on how many there are,
        # so a pose scores the same in any batch).
        R = (R * np.array([1.0 / cell, -1.0 / cell, 1.0])[None, :, None]).transpose(1, 0, 2)  # (3, n, 3)
        d = np.einsum("nk,kp->np", R.astype(np.float32).reshape(3 * n, 3), self.rays).reshape(3, n, p)
        du, dv, dz = d[0], d[1], d[2]  # (n, P) each, contiguous; written over in place below (no new arrays)
        valid = dz < -MIN_DOWN
        inv = np.minimum(dz, -MIN_DOWN, out=dz)
        np.divide(-1.0, inv, out=inv)  # metres of ray per metre of drop (positive)
        du *= inv  # cells moved per metre of drop
        dv *= inv
        u0 = ((poses[:, X] - gx0) / cell - 0.5).astype(np.float32)[:, None]  # (n, 1): the camera, in grid cells
        v0 = ((gy0 - poses[:, Y]) / cell - 0.5).astype(np.float32)[:, None]
        z0 = poses[:, ALT].astype(np.float32)[:, None]
        below = self.terrain.at(poses[:, X, None].astype(np.float32), poses[:, Y, None].astype(np.float32))
        drop = np.maximum(z0 - below, np.float32(MIN_DROP_M))  # (n, 1), then (n, P)
        col, row = np.empty_like(du), np.empty_like(du)
        for _ in range(self.iterations):
            np.multiply(drop, du, out=col)
            col += u0
            np.multiply(drop, dv, out=row)
            row += v0
            if drop.shape != col.shape:
                drop = np.empty_like(col)
            np.subtract(z0, self.terrain.at_cells(col, row), out=drop)
            np.maximum(drop, np.float32(MIN_DROP_M), out=drop)
        reach2 = np.multiply(du, du, out=col)
        reach2 += np.multiply(dv, dv, out=row)
        reach2 *= np.multiply(drop, drop, out=row if drop.shape == row.shape else None)
        valid &= reach2 <= np.float32(self.max_reach_cells2)
        scale = drop * np.float32(self.zoom)  # map pixels per cell of the ray's run, (n, 1) or (n, P)
        cols = np.multiply(du, scale, out=du)
        cols += u0 * np.float32(self.zoom) + np.float32(self.offset[0])
        rows = np.multiply(dv, scale, out=dv)
        rows += v0 * np.float32(self.zoom) + np.float32(self.offset[1])
        if not valid.all():  # most poses see every compared point
            cols[~valid] = OFF_MAP
            rows[~valid] = OFF_MAP
        return cols, rows, valid

    def metres(self, cols: np.ndarray, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Ground map pixels -> local metres (x east, y north)."""
        g = self.ground_map.spec
        return g.x0 + (cols + 0.5) * g.res_m, g.y0 - (rows + 0.5) * g.res_m

    def correlations(self, cols: np.ndarray, rows: np.ndarray, valid: np.ndarray, values: np.ndarray,
                     level: int) -> np.ndarray:
        """(n,) the correlation over each pose's valid points of the map (level) with the frame's
        values, (P,) or per pose (n, P): the map values less their mean over the valid points, against
        the frame's. Each row's arithmetic is its own (no BLAS product), so a pose scores the same in
        any batch."""
        m = cv2.remap(self.ground_map.levels[level], cols, rows, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                      borderValue=0)  # (n, P): 0 where invalid (OFF_MAP) or off the map
        everywhere = bool(valid.all())  # most poses see every compared point: the masks change nothing then
        v = np.broadcast_to(np.asarray(values, np.float32), m.shape) if everywhere else \
            np.where(valid, np.asarray(values, np.float32), np.float32(0.0))  # (n, P)
        count = np.full(len(m), float(m.shape[1])) if everywhere else \
            np.maximum(np.count_nonzero(valid, axis=1), 1).astype(np.float64)
        total = m.sum(axis=1, dtype=np.float64)
        squares = np.einsum("ij,ij->i", m, m, dtype=np.float64)
        dot = np.einsum("ij,ij->i", m, v, dtype=np.float64)
        v_valid = v.sum(axis=1, dtype=np.float64)
        mean = total / count
        spread = np.sqrt(np.maximum(squares - total * mean, 0.0))
        return (dot - mean * v_valid) / np.maximum(spread, 1e-6)
