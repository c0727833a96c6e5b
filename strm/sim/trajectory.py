"""Routes along the street grid: a robot doing its rounds.

A drive strings together "rounds" (row serpentine, column serpentine, perimeter loop),
each mirrored, reversed or rotated at random, joined by shortest grid paths, until the
drive's length is covered. Different drives thus repeat the same streets in different
orders and directions. Corners are rounded and the vehicle keeps to the right.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from strm.sim.world import World


@dataclass(frozen=True)
class Path:
    """A smooth path sampled every `step_m` metres, with grid heading per sample."""

    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray  # degrees clockwise from grid north
    step_m: float

    @property
    def length_m(self) -> float:
        return (len(self.x) - 1) * self.step_m

    def at(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Position and heading at arc lengths s (clipped to the path)."""
        u = np.clip(np.asarray(s, float) / self.step_m, 0, len(self.x) - 1)
        i = np.minimum(u.astype(np.int64), len(self.x) - 2)
        w = u - i
        x = self.x[i] * (1 - w) + self.x[i + 1] * w
        y = self.y[i] * (1 - w) + self.y[i + 1] * w
        return x, y, self.heading[np.rint(u).astype(np.int64)]


def _rounds(n: int) -> list[list[tuple[int, int]]]:
    """Node-index tours on an n x n grid of intersections."""
    rows = [(i if j % 2 == 0 else n - 1 - i, j) for j in range(n) for i in range(n)]
    cols = [(i, j if i % 2 == 0 else n - 1 - j) for i in range(n) for j in range(n)]
    ring = ([(i, 0) for i in range(n)] + [(n - 1, j) for j in range(1, n)]
            + [(i, n - 1) for i in range(n - 2, -1, -1)] + [(0, j) for j in range(n - 2, -1, -1)])
    return [rows, cols, ring]


def _variant(tour: list[tuple[int, int]], n: int, rng: np.random.Generator) -> list[tuple[int, int]]:
    flip_x, flip_y, reverse = rng.random(3) < 0.5
    out = [((n - 1 - i) if flip_x else i, (n - 1 - j) if flip_y else j) for i, j in tour]
    return out[::-1] if reverse else out


def _join(a: tuple[int, int], b: tuple[int, int]) -> list[tuple[int, int]]:
    """Grid path from a to b (x first, then y), excluding a."""
    (i0, j0), (i1, j1) = a, b
    path = []
    step = 1 if i1 >= i0 else -1
    path += [(i, j0) for i in range(i0 + step, i1 + step, step)] if i1 != i0 else []
    step = 1 if j1 >= j0 else -1
    path += [(i1, j) for j in range(j0 + step, j1 + step, step)] if j1 != j0 else []
    return path


def plan_route(world: World, length_m: float, rng: np.random.Generator, step_m: float = 0.25,
               lateral_m: np.ndarray | float = 0.0) -> Path:
    """A drive of at least length_m over the street grid, keeping right, `lateral_m` further
    right of the lane's centre (a constant, or per `step_m` of arc length)."""
    nodes = world.nodes
    n = len(nodes)
    tours = _rounds(n)
    seq: list[tuple[int, int]] = [(int(rng.integers(0, n)), int(rng.integers(0, n)))]
    block = float(nodes[1] - nodes[0]) if n > 1 else 10.0
    while (len(seq) - 1) * block < length_m + 2 * block:
        tour = _variant(tours[int(rng.integers(0, len(tours)))], n, rng)
        seq += _join(seq[-1], tour[0]) + tour[1:]
    # Drop repeated nodes (a tour may start where the last ended).
    pts = [seq[0]] + [p for prev, p in zip(seq[:-1], seq[1:]) if p != prev]
    xy = np.array([[nodes[i], nodes[j]] for i, j in pts], float)
    dense = densify(xy, step_m)
    # Round the corners: a moving average over ~ one street width.
    k = max(1, int(world.preset.street_w_m * 0.8 / step_m))
    kernel = np.ones(2 * k + 1) / (2 * k + 1)
    pad = np.pad(dense, ((k, k), (0, 0)), mode="edge")
    smooth = np.column_stack([np.convolve(pad[:, c], kernel, mode="valid") for c in range(2)])
    smooth = densify(smooth, step_m)  # re-space evenly after smoothing
    d = np.gradient(smooth, axis=0)
    heading = np.degrees(np.arctan2(d[:, 0], d[:, 1])) % 360.0
    # Keep right: offset by a quarter street width to the right of travel.
    right = np.column_stack([np.cos(np.radians(heading)), -np.sin(np.radians(heading))])
    offset = np.asarray(lateral_m, np.float64)
    if offset.ndim:
        offset = np.interp(np.arange(len(smooth)), np.arange(len(offset)), offset)
    lane = smooth + right * (world.preset.street_w_m / 4 + offset)[..., None]
    return Path(lane[:, 0], lane[:, 1], heading, step_m)


def densify(xy: np.ndarray, step_m: float) -> np.ndarray:
    seg = np.hypot(*np.diff(xy, axis=0).T)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    keep = np.concatenate([[True], seg > 1e-9])
    s, xy = s[keep], xy[keep]
    grid = np.arange(0.0, s[-1], step_m)
    return np.column_stack([np.interp(grid, s, xy[:, 0]), np.interp(grid, s, xy[:, 1])])


def arc_length_at(t: np.ndarray, speed_mps: float, rng: np.random.Generator) -> np.ndarray:
    """Distance travelled at times t (from 0): cruise speed with slow +-15 % variation."""
    periods = rng.uniform(20, 90, 3)
    phases = rng.uniform(0, 2 * np.pi, 3)
    # Integral of speed * (1 + 0.05 * sum sin(2 pi t / P + phi)), so it is monotone.
    s = speed_mps * t
    for p, ph in zip(periods, phases):
        s += speed_mps * 0.05 * p / (2 * np.pi) * (np.cos(ph) - np.cos(2 * np.pi * t / p + ph))
    return s
