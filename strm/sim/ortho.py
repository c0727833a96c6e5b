"""`strm simulate WORLD_DIR --ortho GEOTIFF`: a world rendered from a real orthophoto.

WORLD_DIR/
  region/base.tif      the map: the driven square plus a margin, from the orthophoto (in its own CRS,
                       or, with `another_map`, as another year's survey would show it: strm.sim.another_year)
  region/dem.tif       the ground's heights as a survey gives them (another CRS, coarser, noisy), with relief
  drives/drive_000/    video.avi, frames.csv, rtk.csv | rtk.nmea, phone.csv | phone.gpx, camera.json
  truth/               what only a simulation knows, for ablations: the render source (source.tif) and the
                       rendered terrain (terrain.npz); a real survey has no such folder
  world.json           what was simulated (informational; the pipeline never reads it)

Every drive is another day (light, season, haze, clouds, traffic, a lateral offset from
the route's centre line) on one shared route graph, seen by an oblique aerial camera that
the simulator ray casts against the terrain (strm.sim.raycast, its own camera code). What a
real flight adds is switched on by `Flight`: relief, an altitude off its plan and a height
in camera.json with a stated error, lens distortion, mount offsets, gimbal noise, speed.
The logs are the ones the procedural simulator writes, so every other command takes the
world unchanged.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from strm.bundle.manifest import CameraModel
from strm.data.drive import CAMERA_FILE
from strm.sim import sensors
from strm.sim.aerial import AerialDay, AerialMovers, AerialRenderer
from strm.sim.another_year import MapChange, write_survey
from strm.sim.ortho_region import OrthoRegion, load_ortho
from strm.sim.raycast import Lens, Terrain
from strm.sim.routes import geojson_graph, grid_graph, random_walk, smooth_path
from strm.sim.simulate import clear_world_dir, write_gnss_logs
from strm.sim.terrain import procedural_terrain, read_dem, write_dem
from strm.sim.writers import VIDEO_NAME, VideoWriter, write_frames_csv

FIRST_DAY_UNIX_S = 1714975200.0  # as the procedural simulator: drive k is recorded on day k
WALK_SPEED_MPS = 25.0
TURN_SMOOTHING_M = 12.0


@dataclass(frozen=True)
class Flight:
    """What a real flight adds to the closed loop of a flat world seen through an exact camera
    (every field at its default: that closed loop). `real()` switches everything on."""

    terrain_relief_m: float = 0.0  # procedural relief, lowest to highest point (ignored with dem)
    dem: str | None = None  # the ground's heights from this GeoTIFF (any CRS), metres
    altitude_error_m: float = 0.0  # camera.json's height is off by up to this (each drive draws its own)
    altitude_wander_m: float = 0.5  # the altitude's slow wander about its plan (std)
    lens: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)  # OpenCV k1, k2, p1, p2, k3
    mount_roll_deg: float = 0.0  # each drive's mount roll is drawn within +- this
    mount_yaw_deg: float = 0.0  # ... and its heading's offset from the direction of travel
    gimbal_noise_deg: float = 0.0  # attitude noise (std, about 2 s correlation) on yaw, pitch and roll
    speed_mps: tuple[float, float] | None = None  # each drive's cruise speed within this range (default: cruise)
    another_map: bool = False  # the region image as another year's survey (strm.sim.another_year)
    map_shift_m: float = 1.0  # ... with its georeferencing off by this much

    @staticmethod
    def real(dem: str | None = None) -> Flight:
        return Flight(terrain_relief_m=8.0, dem=dem, altitude_error_m=3.0, altitude_wander_m=1.0,
                      lens=(-0.12, 0.03, 0.0005, -0.0005, 0.0), mount_roll_deg=3.0, mount_yaw_deg=15.0,
                      gimbal_noise_deg=1.0, speed_mps=(4.0, 20.0), another_map=True)

    @property
    def has_terrain(self) -> bool:
        return self.dem is not None or self.terrain_relief_m > 0


@dataclass(frozen=True)
class OrthoSimConfig:
    ortho: str
    drives: int = 8
    seed: int = 0
    duration_s: float = 1200.0
    fps: float = 5.0
    size: tuple[int, int] = (256, 256)  # (width, height)
    centre: tuple[float, float] | None = None  # (lat, lon) of the driven square; default the image centre
    extent_m: float | None = 500.0  # side of the driven square; None = the largest that fits
    altitude_m: float = 25.0
    pitch_deg: tuple[float, float] = (35.0, 45.0)  # each drive's mount pitch is drawn from this range
    hfov_deg: float = 90.0
    speed_mps: float = 4.0
    spacing_m: float = 50.0  # between waypoints of the route graph
    route_geojson: str | None = None  # fly these lines instead of a graph over the open area
    lateral_sigma_m: float = 2.0  # day-to-day offset from the route's centre line
    rtk_hz: float = 5.0
    region_margin_m: float = 100.0  # base image beyond the driven square
    view_margin_m: float = 300.0  # orthophoto the camera may see beyond the driven square
    traffic: bool = True
    credit: str | None = None  # written to region/CREDIT.txt; reports print it wherever the image shows
    progress: bool = True
    flight: Flight = field(default_factory=Flight)
    first_drive: int = 0  # drives are numbered from this (a drive of another flight re-rendered alone)


def write_region(region: OrthoRegion, margin_m: float, region_dir: Path, change: MapChange | None = None,
                 rng: np.random.Generator | None = None, name: str = "base.tif") -> Path:
    """The driven square plus `margin_m` from the orthophoto: pixel for pixel in its CRS, or
    changed as another year's survey (`change`), resampled into the UTM zone of the region at
    its own resolution with its georeferencing shifted."""
    import rasterio
    from affine import Affine

    from strm.sim.writers import write_geotiff

    lo, hi = -margin_m, region.extent_m + margin_m
    x_tl, y_tl = region.top_left_m
    h, w = region.rgb.shape[:2]
    x_br, y_br = x_tl + w * region.res_m, y_tl - h * region.res_m
    rgb, gt = region.window_rgb(max(lo, x_tl), max(lo, y_br), min(hi, x_br), min(hi, y_tl))
    region_dir.mkdir(parents=True, exist_ok=True)
    path = region_dir / name
    crs = rasterio.crs.CRS.from_wkt(region.crs_wkt)
    transform = Affine.from_gdal(*gt)
    if change is None:
        write_geotiff(path, rgb, transform, crs)
        return path
    from pyproj import CRS

    lat, lon = region.to_latlon(region.extent_m / 2, region.extent_m / 2)
    utm = CRS.from_epsg((32600 if float(lat) >= 0 else 32700) + int((float(lon) + 180) // 6) + 1).to_wkt()
    return write_survey(path, rgb, transform, crs, region.res_m, change,
                        rng if rng is not None else np.random.default_rng(0), utm)


def drive_camera(cfg: OrthoSimConfig, rng: np.random.Generator) -> CameraModel:
    """What the drive's camera.json says: the flight log's nominal values and their stated errors."""
    f = cfg.flight
    k1, k2, p1, p2, k3 = f.lens
    return CameraModel(width=cfg.size[0], height=cfg.size[1], hfov_deg=cfg.hfov_deg, height_m=cfg.altitude_m,
                       pitch_deg=round(float(rng.uniform(*cfg.pitch_deg)), 2), k1=k1, k2=k2, p1=p1, p2=p2, k3=k3)


def stated_errors(cfg: OrthoSimConfig, relief_m: float) -> dict:
    """camera.json's stated errors, as a flight log and the site's relief bound them."""
    f = cfg.flight
    wander = 2.0 * f.altitude_wander_m
    return {"height_error_m": round(f.altitude_error_m + wander + relief_m, 2),
            "attitude_error_deg": round(f.mount_roll_deg + 2.0 * f.gimbal_noise_deg + 1.0, 2),
            "yaw_offset_error_deg": round(max(10.0, f.mount_yaw_deg + 5.0), 2)}


def _ou(rng: np.random.Generator, n: int, dt: float, sigma: float, tau_s: float) -> np.ndarray:
    return sensors.ou_process(rng, np.arange(n) * dt, sigma, tau_s)


def travelled(path, t_rel: np.ndarray, cruise_mps: float, rng: np.random.Generator, lateral_accel_mps2: float = 3.0,
              accel_mps2: float = 2.5, dt: float = 0.05) -> np.ndarray:
    """Arc length at times t_rel: the cruise speed, varying slowly by about 15 %, slowed for the
    turns (lateral acceleration at most `lateral_accel_mps2`), braking ahead of them and speeding up
    after them at no more than `accel_mps2`, from standstill at t = 0."""
    heading = np.unwrap(np.radians(path.heading))
    curvature = np.abs(np.gradient(heading, path.step_m))
    k = max(1, int(1.0 / path.step_m))
    curvature = np.convolve(curvature, np.ones(2 * k + 1) / (2 * k + 1), mode="same")
    limit = np.sqrt(lateral_accel_mps2 / np.maximum(curvature, 1e-6))
    # Brake in time: the speed at each point is at most what braking at accel_mps2 reaches the next limit from.
    reach = 2.0 * accel_mps2 * path.step_m
    for i in range(len(limit) - 2, -1, -1):
        limit[i] = min(limit[i], math.sqrt(limit[i + 1] ** 2 + reach))
    steps = int(math.ceil(float(np.max(t_rel)) / dt)) + 2
    variation = 1.0 + _ou(rng, steps, dt, 0.15, 30.0)
    s = np.zeros(steps)
    v = 0.0
    for i in range(1, steps):
        at = min(int(s[i - 1] / path.step_m), len(limit) - 1)
        target = min(cruise_mps * max(variation[i], 0.3), limit[at])
        v = min(target, v + accel_mps2 * dt) if target > v else max(target, v - 2.0 * accel_mps2 * dt)
        s[i] = s[i - 1] + v * dt
    return np.interp(t_rel, np.arange(steps) * dt, s)


def simulate_ortho_drive(region: OrthoRegion, graph, index: int, folder: Path, cfg: OrthoSimConfig,
                         terrain: Terrain, relief_m: float) -> dict:
    from strm.data.progress import progress_bar

    f = cfg.flight
    rng = np.random.default_rng([cfg.seed, index, 7])
    folder.mkdir(parents=True, exist_ok=True)
    t0 = FIRST_DAY_UNIX_S + 86400.0 * index + float(rng.integers(0, 10 * 3600))
    camera = drive_camera(cfg, rng)
    # What the flight adds draws from streams of its own, so that each factor alone leaves the rest of
    # the drive (route, day, traffic) as it is.
    real_rng = np.random.default_rng([cfg.seed, index, 21])
    cruise = float(real_rng.uniform(*f.speed_mps)) if f.speed_mps else cfg.speed_mps
    mount_roll = float(real_rng.uniform(-1, 1) * f.mount_roll_deg)
    mount_yaw = float(real_rng.uniform(-1, 1) * f.mount_yaw_deg)
    altitude_error = float(real_rng.uniform(-1, 1) * f.altitude_error_m)

    step = 0.25
    # Long enough for the fastest flight, whatever this one's speed, so that a drive re-rendered at another
    # speed keeps its route, day and traffic.
    waypoints = random_walk(graph, max(WALK_SPEED_MPS, cfg.speed_mps, cruise) * cfg.duration_s * 1.3 + 100.0, rng)
    n_path = int(np.sum(np.hypot(*np.diff(waypoints, axis=0).T)) / step) + 2
    lateral = rng.normal(0.0, cfg.lateral_sigma_m) + _ou(rng, n_path, step / cfg.speed_mps, 0.8, 20.0)
    # Corners rounded over 12 m: the tightest turn comes out about 6 m in radius, which the speed limit
    # for the turn then takes at a yaw rate a car or a drone on a mission flies (tens of degrees a second).
    path = smooth_path(waypoints, turn_radius_m=TURN_SMOOTHING_M, lateral_m=lateral, step_m=step)
    timing_rng = np.random.default_rng([cfg.seed, index, 11])

    motion_rng = np.random.default_rng([cfg.seed, index, 13])
    n_frames = max(2, int(round(cfg.duration_s * cfg.fps)))
    frame_rel = 0.5 + np.arange(n_frames) / cfg.fps + motion_rng.normal(0, 0.002, n_frames)
    frame_rel = np.maximum.accumulate(frame_rel + np.arange(n_frames) * 1e-6)
    horizon = np.arange(0.0, float(frame_rel[-1]) + 2.0, 0.1)
    s_horizon = travelled(path, horizon, cruise, timing_rng)

    def pose(t_rel: np.ndarray):
        return path.at(np.interp(t_rel, horizon, s_horizon))

    fx, fy, fh = pose(frame_rel)
    dt = 1.0 / cfg.fps
    gimbal_rng = np.random.default_rng([cfg.seed, index, 23])
    gimbal = [_ou(gimbal_rng, n_frames, dt, f.gimbal_noise_deg, 2.0) for _ in range(3)] if f.gimbal_noise_deg \
        else [np.zeros(n_frames)] * 3
    yaw = (fh + mount_yaw + _ou(motion_rng, n_frames, dt, 1.5, 3.0) + gimbal[0]) % 360.0  # yaw wobble
    pitch = camera.pitch_deg + _ou(motion_rng, n_frames, dt, 0.6, 2.0) + gimbal[1]
    roll = mount_roll + gimbal[2]
    wander = _ou(motion_rng, n_frames, dt, f.altitude_wander_m, 30.0)
    # Constant altitude above the take-off point (as a barometric altimeter holds it), off by the drive's error.
    ground0 = float(terrain.height(fx[0], fy[0]))
    altitude = ground0 + cfg.altitude_m + altitude_error + wander

    day = AerialDay.random(rng)
    movers = AerialMovers.random(graph, region.extent_m, rng) if cfg.traffic else None
    lens = Lens.from_fov(cfg.size[0], cfg.size[1], cfg.hfov_deg, **dict(zip(("k1", "k2", "p1", "p2", "k3"), f.lens)))
    renderer = AerialRenderer(region.rgb, region.res_m, region.top_left_m, lens, day, movers,
                              np.random.default_rng([cfg.seed, index, 17]), terrain)
    with VideoWriter(folder / VIDEO_NAME, cfg.fps, cfg.size) as video:
        for i in progress_bar(range(n_frames), desc=f"render {folder.name}", unit="frame", enabled=cfg.progress,
                              leave=False):
            video.write(renderer.render(float(fx[i]), float(fy[i]), float(altitude[i]), float(yaw[i]),
                                        float(pitch[i]), float(roll[i]), float(frame_rel[i])))
    write_frames_csv(folder / "frames.csv", t0 + frame_rel)
    write_true_poses(folder.parent.parent / "truth" / f"{folder.name}.csv", t0 + frame_rel, region, fx, fy,
                     altitude, yaw, pitch, np.broadcast_to(roll, yaw.shape), terrain)
    logged = camera.model_copy(update=stated_errors(cfg, relief_m))
    (folder / CAMERA_FILE).write_text(logged.model_dump_json(indent=2) + "\n")

    logs = write_gnss_logs(folder, index, t0, float(frame_rel[-1]), pose, region.to_latlon, region.true_heading,
                           cruise, cfg.rtk_hz, rng, alt_m=120.0 + cfg.altitude_m)
    above = altitude - terrain.height(fx, fy)
    return {"name": folder.name, "t_start_unix_s": t0, "duration_s": float(frame_rel[-1]), "fps": cfg.fps,
            "frames": n_frames, **logs,
            "path_length_m": float(path.length_m), "pitch_deg": camera.pitch_deg,
            "truth": {"cruise_mps": cruise, "mean_speed_mps": float(s_horizon[-1] / horizon[-1]),
                      "mount_roll_deg": mount_roll, "mount_yaw_deg": mount_yaw, "altitude_error_m": altitude_error,
                      "height_above_ground_m": [float(above.min()), float(above.max())]},
            "day": {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in asdict(day).items()}}


def write_true_poses(path: Path, t, region: OrthoRegion, x, y, z, yaw, pitch, roll, terrain: Terrain) -> None:
    """Each frame's true camera pose, for analysis only (no command reads it): WGS84, the altitude and
    the height above the ground in metres, the true heading, pitch and roll in degrees."""
    lat, lon = region.to_latlon(x, y)
    agl = z - terrain.height(x, y)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w") as f:
        f.write("t_unix_s,lat,lon,alt_m,agl_m,heading_deg,pitch_deg,roll_deg\n")
        for row in zip(t, lat, lon, z, agl, region.true_heading(yaw), pitch, roll):
            f.write("{:.3f},{:.8f},{:.8f},{:.3f},{:.3f},{:.3f},{:.3f},{:.3f}\n".format(*row))


def world_terrain(region: OrthoRegion, cfg: OrthoSimConfig) -> Terrain:
    f = cfg.flight
    if f.dem is not None:
        return read_dem(f.dem, region)
    if f.terrain_relief_m > 0:
        return procedural_terrain(region, f.terrain_relief_m, np.random.default_rng([cfg.seed, 5]))
    return Terrain.flat()


def simulate_ortho(world_dir: str | Path, cfg: OrthoSimConfig, overwrite: bool = False) -> dict:
    """Write the region folder and cfg.drives drives under world_dir; returns world.json's content."""
    world_dir = clear_world_dir(world_dir, overwrite)
    start = time.perf_counter()
    f = cfg.flight
    region = load_ortho(cfg.ortho, cfg.centre, cfg.extent_m, cfg.view_margin_m)
    change = MapChange.random(np.random.default_rng([cfg.seed, 31]), f.map_shift_m) if f.another_map else None
    base = write_region(region, cfg.region_margin_m, world_dir / "region", change, np.random.default_rng([cfg.seed, 37]))
    truth = world_dir / "truth"
    write_region(region, cfg.region_margin_m, truth, name="source.tif")
    terrain = world_terrain(region, cfg)
    relief_m = 0.0
    if f.has_terrain:
        write_dem(world_dir / "region" / "dem.tif", terrain, region, res_m=1.0, noise_m=0.15,
                  rng=np.random.default_rng([cfg.seed, 41]))
        np.savez_compressed(truth / "terrain.npz", z=terrain.z, x0=terrain.x0, y0=terrain.y0, res_m=terrain.res_m)
        inner = terrain.z  # the relief a flight over the driven square may see under it
        relief_m = float(np.ptp(inner))
    if cfg.credit:
        from strm.data.geo import CREDIT_FILE

        (world_dir / "region" / CREDIT_FILE).write_text(cfg.credit.strip() + "\n")
    graph_rng = np.random.default_rng([cfg.seed, 3])
    if cfg.route_geojson:
        graph = geojson_graph(cfg.route_geojson, region.from_latlon)
    else:
        mask, cell = region.open_mask()
        graph = grid_graph(mask, cell, region.top_left_m, region.extent_m, cfg.spacing_m, graph_rng)
    drives = [simulate_ortho_drive(region, graph, i, world_dir / "drives" / f"drive_{i:03d}", cfg, terrain, relief_m)
              for i in range(cfg.first_drive, cfg.first_drive + cfg.drives)]
    lat, lon = region.to_latlon(graph.nodes[:, 0], graph.nodes[:, 1])
    config = asdict(cfg)
    config["size"] = list(cfg.size)
    meta = {"source": "ortho", "config": config,
            "orthophoto": str(Path(cfg.ortho).resolve()), "base_image": str(base.relative_to(world_dir)),
            "map": None if change is None else asdict(change),
            "crs": region.crs_wkt, "metres_per_pixel": region.res_m, "extent_m": region.extent_m,
            "relief_m": relief_m,
            "route_graph": {"nodes": [[float(a), float(b)] for a, b in zip(lat, lon)],
                            "edges": [list(e) for e in graph.edges], "length_m": graph.length_m},
            "drives": drives, "seconds": round(time.perf_counter() - start, 2)}
    (world_dir / "world.json").write_text(json.dumps(meta, indent=2))
    return meta
