"""A route graph over a region and the drives along it.

The graph is either a jittered grid of waypoints over the region's open area (edges only
where the straight line between two waypoints stays on open ground) or the lines of a
GeoJSON file. Each drive is a random walk over the same graph that never turns back unless
it must, so drives repeat the same stretches in other orders and directions. A drive keeps
its own lateral offset from the centre line (a day-to-day offset plus a slow wander), so no
two days fly exactly the same line.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from strm.bundle.errors import DataFormatError
from strm.sim.trajectory import Path as SampledPath
from strm.sim.trajectory import densify


@dataclass(frozen=True)
class RouteGraph:
    nodes: np.ndarray  # (N, 2) local metres
    edges: tuple[tuple[int, int], ...]

    def neighbours(self) -> list[list[int]]:
        adj: list[list[int]] = [[] for _ in range(len(self.nodes))]
        for a, b in self.edges:
            adj[a].append(b)
            adj[b].append(a)
        return adj

    @property
    def length_m(self) -> float:
        return float(sum(np.hypot(*(self.nodes[a] - self.nodes[b])) for a, b in self.edges))


def grid_graph(open_mask: np.ndarray, cell_m: float, top_left_m: tuple[float, float], extent_m: float,
               spacing_m: float, rng: np.random.Generator, min_open: float = 0.85) -> RouteGraph:
    """Waypoints every `spacing_m` (jittered by a fifth of it) inside the driven square
    [0, extent_m]^2, joined to their grid neighbours over open ground; the largest connected part."""
    n = max(2, int(round(extent_m / spacing_m)) + 1)
    margin = 0.08 * extent_m
    axis = np.linspace(margin, extent_m - margin, n)
    gx, gy = np.meshgrid(axis, axis)
    pts = np.column_stack([gx.ravel(), gy.ravel()]) + rng.uniform(-0.2, 0.2, (n * n, 2)) * spacing_m

    def is_open(xy: np.ndarray) -> np.ndarray:
        col = ((xy[:, 0] - top_left_m[0]) / cell_m).astype(np.int64)
        row = ((top_left_m[1] - xy[:, 1]) / cell_m).astype(np.int64)
        inside = (row >= 0) & (col >= 0) & (row < open_mask.shape[0]) & (col < open_mask.shape[1])
        out = np.zeros(len(xy), bool)
        out[inside] = open_mask[row[inside], col[inside]]
        return out

    usable = is_open(pts)
    edges = []
    for i in range(n):
        for j in range(n):
            a = i * n + j
            for b in ((i * n + j + 1) if j + 1 < n else None, ((i + 1) * n + j) if i + 1 < n else None):
                if b is None or not (usable[a] and usable[b]):
                    continue
                s = np.linspace(0.0, 1.0, max(2, int(spacing_m / cell_m)))[:, None]
                if is_open(pts[a] * (1 - s) + pts[b] * s).mean() >= min_open:
                    edges.append((a, b))
    return _largest_component(pts, edges)


def geojson_graph(path: str | Path, to_local) -> RouteGraph:
    """The LineStrings (and MultiLineStrings) of a GeoJSON file as a graph; vertices within
    1 m of each other are one node, so lines that share an end point connect."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise DataFormatError(path, f"is not readable GeoJSON: {exc}") from exc
    features = doc.get("features", [doc]) if isinstance(doc, dict) else []
    lines = []
    for feature in features:
        geom = feature.get("geometry", feature) if isinstance(feature, dict) else None
        if not isinstance(geom, dict):
            continue
        kind = geom.get("type")
        if kind == "LineString":
            lines.append(geom["coordinates"])
        elif kind == "MultiLineString":
            lines.extend(geom["coordinates"])
    if not lines:
        raise DataFormatError(path, "has no LineString or MultiLineString geometry")
    nodes: list[np.ndarray] = []
    edges = []

    def node_of(xy: np.ndarray) -> int:
        for k, other in enumerate(nodes):
            if np.hypot(*(other - xy)) < 1.0:
                return k
        nodes.append(xy)
        return len(nodes) - 1

    for line in lines:
        try:
            lonlat = np.asarray([(float(p[0]), float(p[1])) for p in line])
        except (TypeError, ValueError, IndexError) as exc:
            raise DataFormatError(path, f"a line has a coordinate that is not [lon, lat]: {exc}") from exc
        if len(lonlat) < 2 or not np.isfinite(lonlat).all():
            raise DataFormatError(path, "every line needs at least two finite [lon, lat] points")
        x, y = to_local(lonlat[:, 1], lonlat[:, 0])
        ids = [node_of(np.array([xi, yi])) for xi, yi in zip(np.atleast_1d(x), np.atleast_1d(y))]
        edges += [(a, b) for a, b in zip(ids[:-1], ids[1:]) if a != b]
    return _largest_component(np.asarray(nodes), edges)


def _largest_component(pts: np.ndarray, edges: list[tuple[int, int]]) -> RouteGraph:
    parent = list(range(len(pts)))

    def root(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for a, b in edges:
        parent[root(a)] = root(b)
    sizes: dict[int, int] = {}
    for a, _ in edges:
        sizes[root(a)] = sizes.get(root(a), 0) + 1
    if not sizes:
        raise ValueError("the route graph has no edge: the region has too little open ground (or the lines none)")
    best = max(sizes, key=lambda r: sizes[r])
    keep = sorted({i for e in edges for i in e if root(i) == best})
    remap = {old: new for new, old in enumerate(keep)}
    return RouteGraph(pts[keep], tuple((remap[a], remap[b]) for a, b in edges if root(a) == best))


def random_walk(graph: RouteGraph, length_m: float, rng: np.random.Generator) -> np.ndarray:
    """Waypoints (K, 2) of a walk at least `length_m` long that turns back only at dead ends."""
    adj = graph.neighbours()
    start = int(rng.choice([i for i, a in enumerate(adj) if a]))
    walk, prev, done = [start], -1, 0.0
    while done < length_m:
        here = walk[-1]
        options = [k for k in adj[here] if k != prev] or adj[here]
        nxt = int(rng.choice(options))
        done += float(np.hypot(*(graph.nodes[nxt] - graph.nodes[here])))
        prev = here
        walk.append(nxt)
    return graph.nodes[walk]


def smooth_path(waypoints: np.ndarray, turn_radius_m: float, lateral_m: np.ndarray | float,
                step_m: float = 0.25) -> SampledPath:
    """A walk's polyline with corners rounded over about `turn_radius_m`, offset to the right
    of travel by `lateral_m` (a constant, or a function of arc length sampled every `step_m`)."""
    dense = densify(waypoints, step_m)
    k = max(1, int(turn_radius_m / step_m))
    kernel = np.ones(2 * k + 1) / (2 * k + 1)
    pad = np.pad(dense, ((k, k), (0, 0)), mode="edge")
    smooth = np.column_stack([np.convolve(pad[:, c], kernel, mode="valid") for c in range(2)])
    smooth = densify(smooth, step_m)
    d = np.gradient(smooth, axis=0)
    heading = np.degrees(np.arctan2(d[:, 0], d[:, 1])) % 360.0
    right = np.column_stack([np.cos(np.radians(heading)), -np.sin(np.radians(heading))])
    offset = np.broadcast_to(np.asarray(lateral_m, np.float64), (len(smooth),)) if np.ndim(lateral_m) == 0 \
        else np.interp(np.arange(len(smooth)) * step_m, np.arange(np.size(lateral_m)) * step_m, lateral_m)
    lane = smooth + right * offset[:, None]
    return SampledPath(lane[:, 0], lane[:, 1], heading, step_m)
