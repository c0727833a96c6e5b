"""The tracker's compared rays cast onto the ground for many poses at once (strm.runtime.projection),
against a plain float64 ray cast written here: the same fixed-point steps against the terrain, with
its own bilinear lookup, a ray and a pose at a time in metres."""

from __future__ import annotations

import numpy as np
import pytest

from strm.bundle.manifest import CameraModel, GroundMapSpec, TerrainSpec, TrackerSettings
from strm.runtime.ground_map import GroundMap
from strm.runtime.terrain import GroundHeights
from strm.runtime.tracker import ALT, DIMS, HEADING, PITCH, ROLL, TERRAIN_ITERATIONS, Tracker, X, Y

CAMERA = CameraModel(width=48, height=40, hfov_deg=80.0, height_m=25.0, pitch_deg=40.0, attitude_error_deg=5.0,
                     height_error_m=5.0, k1=-0.1, k2=0.02, p1=0.001, p2=-0.0005)


def _world(relief_m: float, terrain_res_m: float = 1.0):
    rng = np.random.default_rng(0)
    spec = GroundMapSpec(centre_lat=44.0, centre_lon=-123.0, res_m=0.5, x0=-80.0, y0=80.0, width=320, height=320)
    ground_map = GroundMap(rng.integers(0, 256, (320, 320), dtype=np.uint8), spec)
    if not relief_m:
        return ground_map, GroundHeights.flat()
    cells = int(160 / terrain_res_m)
    yy, xx = np.mgrid[0:cells, 0:cells] * terrain_res_m
    height = (relief_m * np.sin(xx / 17.0) * np.cos(yy / 23.0) + 0.05 * relief_m * xx / 10).astype(np.float32)
    t_spec = TerrainSpec(res_m=terrain_res_m, x0=-81.0, y0=79.5, width=cells, height=cells, min_m=float(height.min()),
                         max_m=float(height.max()))
    return ground_map, GroundHeights(height, t_spec)


def _poses(tracker: Tracker, n: int, flattest_deg: float = 30.0) -> np.ndarray:
    rng = np.random.default_rng(1)
    P = np.zeros((n, DIMS))
    P[:, X:Y + 1] = rng.uniform(-40, 40, (n, 2))
    P[:, HEADING] = rng.uniform(0, 360, n)
    P[:, PITCH] = rng.uniform(flattest_deg, 50, n)
    P[:, ROLL] = rng.uniform(-5, 5, n)
    P[:, ALT] = tracker.terrain.at(P[:, X], P[:, Y]) + rng.uniform(18, 32, n)
    return P


def _height(terrain: GroundHeights, x: float, y: float) -> float:
    """Bilinear, the edge's beyond the grid: the terrain's own definition, written out."""
    if terrain.height_grid is None or terrain.spec is None:
        return 0.0
    s, z = terrain.spec, terrain.height_grid.astype(np.float64)
    c, r = (x - s.x0) / s.res_m - 0.5, (s.y0 - y) / s.res_m - 0.5
    c, r = min(max(c, 0.0), s.width - 1.0), min(max(r, 0.0), s.height - 1.0)
    c0, r0 = min(int(c), s.width - 2), min(int(r), s.height - 2)
    a, b = c - c0, r - r0
    return float((1 - a) * (1 - b) * z[r0, c0] + a * (1 - b) * z[r0, c0 + 1] + (1 - a) * b * z[r0 + 1, c0]
                 + a * b * z[r0 + 1, c0 + 1])


def _cast(tracker: Tracker, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The compared rays of one pose to the ground: ray by ray, float64."""
    from strm.runtime.camera import rotations

    R = rotations(pose[HEADING], pose[PITCH], pose[ROLL])
    reach = 1.5 * tracker.settings.max_range_m
    gx, gy, ok = [], [], []
    for ray in tracker.rays:
        d = R @ ray
        x, y = pose[X], pose[Y]
        ground = _height(tracker.terrain, x, y)
        for _ in range(1 if tracker.terrain.is_flat else TERRAIN_ITERATIONS):
            t = max(pose[ALT] - ground, 0.05) / -d[2] if d[2] < -1e-3 else 0.0
            x, y = pose[X] + d[0] * t, pose[Y] + d[1] * t
            ground = _height(tracker.terrain, x, y)
        gx.append(x)
        gy.append(y)
        ok.append(d[2] < -1e-3 and t * np.hypot(d[0], d[1]) <= reach)
    return np.array(gx), np.array(gy), np.array(ok)


@pytest.mark.parametrize("relief_m, terrain_res_m", [(0.0, 1.0), (6.0, 1.0), (6.0, 0.7)])
def test_the_rays_meet_the_ground_where_a_plain_ray_cast_says(relief_m, terrain_res_m):
    ground_map, terrain = _world(relief_m, terrain_res_m)
    tracker = Tracker(TrackerSettings(max_range_m=40.0, global_search=False), CAMERA, ground_map, None, terrain)
    poses = _poses(tracker, 24, flattest_deg=2.0)  # flatter than the camera may be: some rays reach too far, or rise
    gx, gy, valid = tracker.ground_points(poses)
    assert gx.shape == (24, len(tracker.rays)) and 0.2 < valid.mean() < 0.95
    for k, pose in enumerate(poses):
        x, y, ok = _cast(tracker, pose)
        assert np.array_equal(valid[k], ok)
        # float32 metres a hundred metres from the origin resolve about 1e-5 m
        assert np.abs(gx[k][ok] - x[ok]).max() < 2e-4 and np.abs(gy[k][ok] - y[ok]).max() < 2e-4


def test_a_pose_scores_the_same_alone_and_in_any_batch_and_as_a_masked_correlation():
    ground_map, terrain = _world(6.0)
    tracker = Tracker(TrackerSettings(max_range_m=40.0, global_search=False), CAMERA, ground_map, None, terrain)
    poses = _poses(tracker, 600)
    rng = np.random.default_rng(2)
    values = tuple(v / np.linalg.norm(v) for v in rng.standard_normal((2, len(tracker.rays))).astype(np.float32))
    together = tracker.scores(values, poses)
    for lo, hi in ((0, 1), (5, 40), (255, 300), (599, 600)):
        assert np.array_equal(tracker.scores(values, poses[lo:hi]), together[lo:hi])
    # Another frame's requests in the same batch change nothing.
    other = tuple(rng.standard_normal((2, len(tracker.rays))).astype(np.float32))
    from strm.runtime.tracker import ScoreRequest

    mixed = tracker.score_many([ScoreRequest(other[0], poses[:70], 0), ScoreRequest(values[0], poses, 0),
                                ScoreRequest(values[1], poses[:9], 1)])
    assert np.array_equal(mixed[1], together) and np.array_equal(mixed[2], tracker.scores(values, poses[:9], level=1))
    # The correlation written out: the map sampled at the valid points (by metres, GroundMap.sample), less its
    # mean there, against the frame.
    gx, gy, valid = tracker.ground_points(poses[:50])
    for k in range(50):
        ok = valid[k]
        m = ground_map.sample(gx[k][ok][None], gy[k][ok][None])[0]
        m = m.astype(np.float64) - m.mean()
        want = float(m @ values[0][ok]) / max(float(np.linalg.norm(m)), 1e-6)
        assert together[k] == pytest.approx(want, abs=2e-5)


def test_the_global_search_finds_the_same_with_its_map_energies_kept_or_not(monkeypatch):
    import strm.runtime.tracker as tracker_module

    ground_map, terrain = _world(6.0)
    tracker = Tracker(TrackerSettings(max_range_m=40.0), CAMERA, ground_map, None, terrain)
    search = tracker._global
    assert search is not None
    grey = np.random.default_rng(3).uniform(0, 255, (CAMERA.height, CAMERA.width)).astype(np.float32)
    first = search.candidates(grey, tracker.nominal)
    assert search._spreads and search.candidates(grey, tracker.nominal) == first  # the second from what was kept
    monkeypatch.setattr(tracker_module, "ENERGY_CACHE_BYTES", 0)
    uncached = Tracker(TrackerSettings(max_range_m=40.0), CAMERA, ground_map, None, terrain)._global
    assert uncached is not None and uncached.candidates(grey, tracker.nominal) == first and not uncached._spreads
