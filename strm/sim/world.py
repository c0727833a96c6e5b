"""A procedural 2.5-D city on a raster: height, satellite colour and facade colour per cell.

Coordinates are metres, x east and y north, origin at the south-west corner of the world.
Raster row 0 is the northern edge (as in the GeoTIFF), so cell (row, col) covers
x in [col*res, (col+1)*res), y in [size - (row+1)*res, size - row*res).
"""

from __future__ import annotations

import colorsys
from dataclasses import dataclass

import numpy as np

from strm.sim.presets import Preset

GROUND, BUILDING, TREE, LANDMARK, WATER, FURNITURE = 0, 1, 2, 3, 4, 5

ROAD = np.array([78, 80, 84])
SIDEWALK = np.array([168, 164, 156])
GRASS = np.array([86, 128, 62])
PLAZA = np.array([196, 176, 140])
POOL = np.array([60, 110, 170])
MARKING = np.array([235, 235, 225])
KERB = np.array([198, 196, 190])
MANHOLE = np.array([52, 50, 48])
POLE = np.array([70, 74, 78])


@dataclass
class World:
    preset: Preset
    size_m: float  # the world is square
    res: float  # metres per cell
    height: np.ndarray  # float32 (n, n) metres above ground
    top: np.ndarray  # uint8 (n, n, 3) RGB seen from above: the satellite image
    facade: np.ndarray  # uint8 (n, n, 3) RGB of vertical surfaces of the cell
    kind: np.ndarray  # uint8 (n, n): GROUND, BUILDING, TREE, LANDMARK, WATER
    streets: np.ndarray  # street centre-line coordinates (same for x and y), metres
    nodes: np.ndarray  # coordinates of the street lines that bound the driven area
    # Per cell of a building (street_detail worlds): its facade's window grid (floor height, window width
    # and window pitch, decimetres) and its shop front's colour, the sign above it; None elsewhere.
    style: np.ndarray | None = None  # uint8 (n, n, 3)
    shop: np.ndarray | None = None  # uint8 (n, n, 3); 0 where a building has no shop front
    sign: np.ndarray | None = None  # uint8 (n, n, 3)

    @property
    def n(self) -> int:
        return self.height.shape[0]

    def cell(self, x, y) -> tuple[np.ndarray, np.ndarray]:
        """(row, col) of points, clipped to the world."""
        col = np.clip((np.asarray(x) / self.res).astype(np.int64), 0, self.n - 1)
        row = np.clip(((self.size_m - np.asarray(y)) / self.res).astype(np.int64), 0, self.n - 1)
        return row, col


def _colour(rng: np.random.Generator, sat: tuple[float, float], val: tuple[float, float],
            hue: float | None = None) -> np.ndarray:
    h = rng.random() if hue is None else hue
    r, g, b = colorsys.hsv_to_rgb(h, rng.uniform(*sat), rng.uniform(*val))
    return np.array([r, g, b]) * 255.0


def generate_world(preset: Preset, seed: int) -> World:
    rng = np.random.default_rng(seed)
    res = preset.m_per_px
    size = preset.extent_m + 2 * preset.margin_m
    n = int(round(size / res))
    size = n * res
    centres = (np.arange(n) + 0.5) * res
    xx, yy = np.meshgrid(centres, size - centres)  # yy decreases down the rows

    height = np.zeros((n, n), np.float32)
    kind = np.zeros((n, n), np.uint8)
    top = np.empty((n, n, 3), np.float64)
    top[:] = GRASS
    facade = np.zeros((n, n, 3), np.float64)

    # Street grid: lines every block_m, aligned to the driven area, extended over the margin.
    first = preset.margin_m - np.floor(preset.margin_m / preset.block_m) * preset.block_m
    streets = np.arange(first, size + 1e-6, preset.block_m)
    nodes = streets[(streets >= preset.margin_m - 1e-6) & (streets <= preset.margin_m + preset.extent_m + 1e-6)]
    half = preset.street_w_m / 2
    # Distance to the nearest street line depends on one coordinate only: compute in 1-D.
    d1 = np.min(np.abs(centres[:, None] - streets[None, :]), axis=1)
    dx = np.broadcast_to(d1[None, :], (n, n))
    d1_rows = np.min(np.abs((size - centres)[:, None] - streets[None, :]), axis=1)
    dy = np.broadcast_to(d1_rows[:, None], (n, n))
    walk = 1.5
    sidewalk = (np.minimum(dx, dy) < half + walk)
    road = np.minimum(dx, dy) < half
    top[sidewalk] = SIDEWALK
    top[road] = ROAD
    # Dashed centre lines (not inside intersections) give the ground some structure.
    line_w = max(0.15, res / 2) if preset.street_detail else 0.15
    dash_x = (dx < line_w) & (dy > half) & ((yy % 4.0) < 2.0)
    dash_y = (dy < line_w) & (dx > half) & ((xx % 4.0) < 2.0)
    top[(dash_x | dash_y) & road] = MARKING
    detail = StreetDetail.empty(n) if preset.street_detail else None
    if detail is not None:
        street_markings(rng, preset, res, xx, yy, dx, dy, half, walk, top, height, kind, facade)

    # Blocks: each is one of: buildings, park with trees, plaza with a pool.
    edges = np.concatenate([[-preset.block_m], streets, [size + preset.block_m]])
    trees: list[tuple[float, float, float, float]] = []
    for bx0, bx1 in zip(edges[:-1], edges[1:]):
        for by0, by1 in zip(edges[:-1], edges[1:]):
            x0, x1 = max(bx0 + half + walk, 0.0), min(bx1 - half - walk, size)
            y0, y1 = max(by0 + half + walk, 0.0), min(by1 - half - walk, size)
            if x1 - x0 < 3 or y1 - y0 < 3:
                continue
            u = rng.random()
            sub = _window(x0, x1, y0, y1, res, size, n)
            bxx, byy = xx[sub], yy[sub]
            bheight, bkind, btop, bfacade = height[sub], kind[sub], top[sub], facade[sub]
            if u < 0.62:
                _buildings(rng, preset, x0, x1, y0, y1, bxx, byy, bheight, bkind, btop, bfacade,
                           None if detail is None else detail.window(sub))
            elif u < 0.85:
                for _ in range(int(rng.integers(3, 9))):
                    trees.append((rng.uniform(x0 + 2, x1 - 2), rng.uniform(y0 + 2, y1 - 2),
                                  rng.uniform(1.5, 3.2), rng.uniform(4.0, 9.0)))
            else:
                m = (bxx >= x0) & (bxx < x1) & (byy >= y0) & (byy < y1)
                btop[m] = PLAZA + rng.normal(0, 6, 3)
                tiles = m & (((bxx // 2) + (byy // 2)) % 2 == 0)
                btop[tiles] *= 0.9
                cx, cy, r = (x0 + x1) / 2, (y0 + y1) / 2, min(x1 - x0, y1 - y0) * 0.25
                pool = m & ((bxx - cx) ** 2 + (byy - cy) ** 2 < r * r)
                btop[pool] = POOL
                bkind[pool] = WATER
    # Street trees along some sidewalks.
    for s in streets:
        if rng.random() < 0.4:
            side = s + (half + walk * 0.6) * rng.choice([-1, 1])
            along = np.arange(rng.uniform(0, 8), size, rng.uniform(7, 11))
            vertical = rng.random() < 0.5
            for a in along:
                if np.min(np.abs(a - streets)) > half + walk + 1.5:
                    x, y = (side, a) if vertical else (a, side)
                    trees.append((x, y, rng.uniform(1.2, 2.2), rng.uniform(4.5, 7.5)))
    for x, y, r, h in trees:
        _tree(rng, x, y, r, h, res, size, height, kind, top, facade)
    _landmarks(rng, preset, nodes, res, size, xx, yy, height, kind, top, facade)

    # Mild texture so flat areas are not perfectly flat in either view.
    top += rng.normal(0, 5, top.shape)
    top = np.clip(top, 0, 255).astype(np.uint8)
    facade = np.clip(facade, 0, 255).astype(np.uint8)
    if detail is None:
        return World(preset, size, res, height, top, facade, kind, streets, nodes)
    return World(preset, size, res, height, top, facade, kind, streets, nodes, detail.style, detail.shop, detail.sign)


@dataclass
class StreetDetail:
    """The facade rasters of a street_detail world, filled block by block."""

    style: np.ndarray
    shop: np.ndarray
    sign: np.ndarray

    @staticmethod
    def empty(n: int) -> StreetDetail:
        return StreetDetail(np.zeros((n, n, 3), np.uint8), np.zeros((n, n, 3), np.uint8), np.zeros((n, n, 3), np.uint8))

    def window(self, sub: tuple[slice, slice]) -> StreetDetail:
        return StreetDetail(self.style[sub], self.shop[sub], self.sign[sub])


def street_markings(rng, preset, res, xx, yy, dx, dy, half, walk, top, height, kind, facade) -> None:
    """What a real street has on and beside its surface, as a map shows it from above: solid lane
    edges, kerbs, zebra crosswalks and stop lines at every arm of an intersection, manholes, and street
    furniture (lamp posts, bins, benches) on the sidewalks."""
    near = np.minimum(dx, dy)
    road = near < half
    cell = max(res, 0.3)
    # Kerb: the sidewalk's edge; lane edge lines a lane-width in from it.
    kerb = (near >= half) & (near < half + cell)
    top[kerb] = KERB
    edge_x = (np.abs(dx - (half - 0.8)) < cell / 2) & (dy > half + walk)
    edge_y = (np.abs(dy - (half - 0.8)) < cell / 2) & (dx > half + walk)
    top[(edge_x | edge_y) & road] = MARKING
    # Crosswalks: stripes along the street's direction, across its width, just outside the intersection;
    # a stop line behind them on the approaching lane.
    band = (half + walk + 0.5, half + walk + 3.5)
    cross_x = road & (dx < half) & (dy >= band[0]) & (dy < band[1]) & ((xx % 1.2) < 0.6)  # a north-south street
    cross_y = road & (dy < half) & (dx >= band[0]) & (dx < band[1]) & ((yy % 1.2) < 0.6)
    top[cross_x | cross_y] = MARKING
    stop_x = road & (dx < half) & (np.abs(dy - (band[1] + 1.0)) < cell / 2)
    stop_y = road & (dy < half) & (np.abs(dx - (band[1] + 1.0)) < cell / 2)
    top[stop_x | stop_y] = MARKING
    # Manholes and drain covers: dark discs, about one every 25 m of road, placed at random.
    n = top.shape[0]
    candidates = np.flatnonzero(road.ravel() & ~(cross_x | cross_y).ravel())
    count = int(road.sum() * res * res / (25.0 * preset.street_w_m))
    for idx in rng.choice(candidates, size=min(count, len(candidates)), replace=False):
        r, c = divmod(int(idx), n)
        radius = int(round(rng.uniform(0.4, 0.7) / res))
        r0, r1, c0, c1 = max(r - radius, 0), min(r + radius + 1, n), max(c - radius, 0), min(c + radius + 1, n)
        rr, cc = np.ogrid[r0:r1, c0:c1]
        disc = (rr - r) ** 2 + (cc - c) ** 2 <= radius * radius
        top[r0:r1, c0:c1][disc] = MANHOLE * rng.uniform(0.8, 1.2)
    # Street furniture on the sidewalks: lamp posts every 20-30 m, now and then a bin or a bench.
    side = (near >= half + cell) & (near < half + walk) & ~(dx < half + walk) | (near >= half + cell) & (
        near < half + walk) & ~(dy < half + walk)
    spots = np.flatnonzero(side.ravel())
    count = int(len(spots) * res / 12.0)
    for idx in rng.choice(spots, size=min(count, len(spots)), replace=False):
        r, c = divmod(int(idx), n)
        if kind[r, c] != GROUND:
            continue
        lamp = rng.random() < 0.55
        kind[r, c] = FURNITURE
        height[r, c] = rng.uniform(4.5, 7.0) if lamp else rng.uniform(0.8, 1.2)
        facade[r, c] = POLE if lamp else _colour(rng, (0.3, 0.8), (0.3, 0.7))
        top[r, c] = POLE * 0.8 if lamp else facade[r, c]



def _window(x0: float, x1: float, y0: float, y1: float, res: float, size: float, n: int) -> tuple[slice, slice]:
    """Raster rows/cols covering a rectangle (plus one cell), for working on views."""
    c0, c1 = max(int(x0 / res) - 1, 0), min(int(x1 / res) + 2, n)
    r0, r1 = max(int((size - y1) / res) - 1, 0), min(int((size - y0) / res) + 2, n)
    return slice(r0, r1), slice(c0, c1)


def _buildings(rng, preset, x0, x1, y0, y1, xx, yy, height, kind, top, facade, detail=None) -> None:
    """Split a block into 1-4 buildings, each with its own height, facade and roof colour (and, with
    `detail`, its own window grid and material, a shop front and a sign)."""
    split_x = (x1 - x0) > 14 and rng.random() < 0.7
    split_y = (y1 - y0) > 14 and rng.random() < 0.7
    xs = [x0, rng.uniform(x0 + 0.4 * (x1 - x0), x0 + 0.6 * (x1 - x0)), x1] if split_x else [x0, x1]
    ys = [y0, rng.uniform(y0 + 0.4 * (y1 - y0), y0 + 0.6 * (y1 - y0)), y1] if split_y else [y0, y1]
    for a0, a1 in zip(xs[:-1], xs[1:]):
        for b0, b1 in zip(ys[:-1], ys[1:]):
            inset = rng.uniform(0.5, 2.5)
            m = (xx >= a0 + inset) & (xx < a1 - inset) & (yy >= b0 + inset) & (yy < b1 - inset)
            if not m.any():
                continue
            h = rng.uniform(*preset.building_h_m)
            height[m] = h
            kind[m] = BUILDING
            facade[m] = _colour(rng, (0.25, 0.7), (0.45, 0.9))
            if detail is not None:
                material = rng.choice(["brick", "render", "glass", "concrete"], p=[0.3, 0.35, 0.15, 0.2])
                base = {"brick": _colour(rng, (0.45, 0.75), (0.45, 0.7), hue=rng.uniform(0.0, 0.06)),
                        "render": _colour(rng, (0.1, 0.5), (0.6, 0.95)),
                        "glass": _colour(rng, (0.2, 0.5), (0.3, 0.55), hue=rng.uniform(0.5, 0.65)),
                        "concrete": _colour(rng, (0.0, 0.1), (0.45, 0.75))}[material]
                facade[m] = base
                floor = {"glass": rng.uniform(3.4, 4.2)}.get(material, rng.uniform(2.8, 3.6))
                win = {"glass": rng.uniform(1.6, 2.4), "brick": rng.uniform(0.8, 1.3)}.get(material, rng.uniform(1.0, 1.8))
                pitch = win + (rng.uniform(0.2, 0.5) if material == "glass" else rng.uniform(0.8, 2.2))
                detail.style[m] = (int(round(floor * 10)), int(round(win * 10)), int(round(pitch * 10)))
                if rng.random() < 0.6:  # a shop front on the ground floor, and its sign
                    detail.shop[m] = np.clip(_colour(rng, (0.4, 0.95), (0.35, 0.95)), 1, 255)
                    detail.sign[m] = np.clip(_colour(rng, (0.7, 1.0), (0.7, 1.0)), 1, 255)
            roof = _colour(rng, (0.05, 0.35), (0.35, 0.7), hue=rng.choice([0.05, 0.08, 0.6, 0.0]))
            top[m] = roof
            # A roof outline and a rooftop box: visible structure in the satellite view.
            edge = m & ~((xx >= a0 + inset + 0.8) & (xx < a1 - inset - 0.8) & (yy >= b0 + inset + 0.8) & (yy < b1 - inset - 0.8))
            top[edge] = roof * 0.7
            cx = rng.uniform(a0 + inset + 2, max(a0 + inset + 2, a1 - inset - 2))
            cy = rng.uniform(b0 + inset + 2, max(b0 + inset + 2, b1 - inset - 2))
            box = m & (np.abs(xx - cx) < 1.2) & (np.abs(yy - cy) < 1.2)
            top[box] = roof * 1.25


def _tree(rng, x, y, r, h, res, size, height, kind, top, facade) -> None:
    n = height.shape[0]
    c0, c1 = int(max((x - r) / res, 0)), int(min((x + r) / res + 1, n))
    r0, r1 = int(max((size - y - r) / res, 0)), int(min((size - y + r) / res + 1, n))
    if c0 >= c1 or r0 >= r1:
        return
    cx = (np.arange(c0, c1) + 0.5) * res
    cy = size - (np.arange(r0, r1) + 0.5) * res
    d2 = (cx[None, :] - x) ** 2 + (cy[:, None] - y) ** 2
    m = d2 < r * r
    sub = (slice(r0, r1), slice(c0, c1))
    # Canopies are domes: taller in the middle, so they read as round from the street.
    dome = h * (0.75 + 0.25 * np.sqrt(np.clip(1 - d2 / (r * r), 0, 1)))
    free = m & (kind[sub] != BUILDING) & (kind[sub] != LANDMARK)
    height[sub][free] = np.maximum(height[sub][free], dome[free])
    kind[sub][free] = TREE
    green = np.array([40, 95, 35]) * rng.uniform(0.8, 1.25) + rng.normal(0, 5, 3)
    shade = 0.75 + 0.35 * np.sqrt(np.clip(1 - d2 / (r * r), 0, 1))
    top[sub][free] = green * shade[free, None] + rng.normal(0, 8, (int(free.sum()), 3))
    facade[sub][free] = green * 0.9


def _landmarks(rng, preset, nodes, res, size, xx, yy, height, kind, top, facade) -> None:
    """A few tall round towers in saturated colours near corners of the driven area."""
    count = max(2, int(round(len(nodes) ** 2 / 12)))
    palette = [(0.0, 0.9), (0.58, 0.9), (0.15, 0.95), (0.83, 0.8), (0.33, 0.9), (0.08, 0.95)]
    lo, hi = preset.building_h_m
    for i in range(count):
        bx = rng.choice(nodes[:-1]) + preset.block_m / 2 if len(nodes) > 1 else nodes[0] + 8
        by = rng.choice(nodes[:-1]) + preset.block_m / 2 if len(nodes) > 1 else nodes[0] + 8
        ox = bx + rng.uniform(-0.2, 0.2) * preset.block_m
        oy = by + rng.uniform(-0.2, 0.2) * preset.block_m
        r = min(preset.block_m * 0.18, 6.0)
        sub = _window(ox - r, ox + r, oy - r, oy + r, res, size, xx.shape[0])
        lxx, lyy, lheight, lkind, ltop, lfacade = xx[sub], yy[sub], height[sub], kind[sub], top[sub], facade[sub]
        m = (lxx - ox) ** 2 + (lyy - oy) ** 2 < r * r
        hue, sat = palette[i % len(palette)]
        col = np.array(colorsys.hsv_to_rgb(hue, sat, 0.95)) * 255
        lheight[m] = hi * rng.uniform(1.6, 2.4)
        lkind[m] = LANDMARK
        lfacade[m] = col
        ltop[m] = col * 0.85
        ring = m & ((lxx - ox) ** 2 + (lyy - oy) ** 2 > (0.6 * r) ** 2)
        ltop[ring] = col * 0.6
