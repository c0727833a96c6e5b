"""`strm simulate WORLD_DIR --ortho GEOTIFF`: a world rendered from a real orthophoto.

WORLD_DIR/
  region/base.tif      the driven square plus a margin, cut from the orthophoto in its own CRS
  drives/drive_000/    video.avi, frames.csv, rtk.csv | rtk.nmea, phone.csv | phone.gpx, camera.json
  world.json           what was simulated (informational; the pipeline never reads it)

Every drive is another day (light, season, haze, clouds, traffic, a lateral offset from
the route's centre line) on one shared route graph, seen by an oblique aerial camera.
The logs are the ones the procedural simulator writes, so every other command takes the
world unchanged.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from strm.data.drive import CAMERA_FILE
from strm.manifest import CameraModel
from strm.sim import sensors
from strm.sim.aerial import AerialDay, AerialMovers, AerialRenderer
from strm.sim.ortho_region import OrthoRegion, load_ortho
from strm.sim.routes import geojson_graph, grid_graph, random_walk, smooth_path
from strm.sim.trajectory import arc_length_at
from strm.sim.simulate import clear_world_dir, write_gnss_logs
from strm.sim.writers import VIDEO_NAME, VideoWriter, write_frames_csv

FIRST_DAY_UNIX_S = 1714975200.0  # as the procedural simulator: drive k is recorded on day k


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


def write_region(region: OrthoRegion, margin_m: float, region_dir: Path) -> Path:
    """The driven square plus `margin_m`, pixel for pixel from the orthophoto, in its CRS."""
    import rasterio
    from affine import Affine

    from strm.sim.writers import write_geotiff

    lo, hi = -margin_m, region.extent_m + margin_m
    x_tl, y_tl = region.top_left_m
    h, w = region.rgb.shape[:2]
    x_br, y_br = x_tl + w * region.res_m, y_tl - h * region.res_m
    rgb, gt = region.window_rgb(max(lo, x_tl), max(lo, y_br), min(hi, x_br), min(hi, y_tl))
    region_dir.mkdir(parents=True, exist_ok=True)
    path = region_dir / "base.tif"
    write_geotiff(path, rgb, Affine.from_gdal(*gt), rasterio.crs.CRS.from_wkt(region.crs_wkt))
    return path


def drive_camera(cfg: OrthoSimConfig, rng: np.random.Generator) -> CameraModel:
    return CameraModel(width=cfg.size[0], height=cfg.size[1], hfov_deg=cfg.hfov_deg, height_m=cfg.altitude_m,
                       pitch_deg=round(float(rng.uniform(*cfg.pitch_deg)), 2))


def _ou(rng: np.random.Generator, n: int, dt: float, sigma: float, tau_s: float) -> np.ndarray:
    return sensors.ou_process(rng, np.arange(n) * dt, sigma, tau_s)


def simulate_ortho_drive(region: OrthoRegion, graph, index: int, folder: Path, cfg: OrthoSimConfig) -> dict:
    from strm.progress import progress_bar

    rng = np.random.default_rng([cfg.seed, index, 7])
    folder.mkdir(parents=True, exist_ok=True)
    t0 = FIRST_DAY_UNIX_S + 86400.0 * index + float(rng.integers(0, 10 * 3600))
    camera = drive_camera(cfg, rng)

    step = 0.25
    waypoints = random_walk(graph, cfg.speed_mps * cfg.duration_s * 1.25 + 100.0, rng)
    n_path = int(np.sum(np.hypot(*np.diff(waypoints, axis=0).T)) / step) + 2
    lateral = rng.normal(0.0, cfg.lateral_sigma_m) + _ou(rng, n_path, step / cfg.speed_mps, 0.8, 20.0)
    path = smooth_path(waypoints, turn_radius_m=6.0, lateral_m=lateral, step_m=step)

    def pose(t_rel: np.ndarray):
        return path.at(arc_length_at(t_rel, cfg.speed_mps, np.random.default_rng([cfg.seed, index, 11])))

    motion_rng = np.random.default_rng([cfg.seed, index, 13])
    n_frames = max(2, int(round(cfg.duration_s * cfg.fps)))
    frame_rel = 0.5 + np.arange(n_frames) / cfg.fps + motion_rng.normal(0, 0.002, n_frames)
    frame_rel = np.maximum.accumulate(frame_rel + np.arange(n_frames) * 1e-6)
    fx, fy, fh = pose(frame_rel)
    dt = 1.0 / cfg.fps
    fh = (fh + _ou(motion_rng, n_frames, dt, 1.5, 3.0)) % 360.0  # yaw wobble
    pitch = camera.pitch_deg + _ou(motion_rng, n_frames, dt, 0.6, 2.0)
    altitude = cfg.altitude_m + _ou(motion_rng, n_frames, dt, 0.5, 30.0)

    day = AerialDay.random(rng)
    movers = AerialMovers.random(graph, region.extent_m, rng) if cfg.traffic else None
    renderer = AerialRenderer(region.rgb, region.res_m, region.top_left_m, camera, day, movers,
                              np.random.default_rng([cfg.seed, index, 17]))
    with VideoWriter(folder / VIDEO_NAME, cfg.fps, cfg.size) as video:
        for i in progress_bar(range(n_frames), desc=f"render {folder.name}", unit="frame", enabled=cfg.progress,
                              leave=False):
            video.write(renderer.render(float(fx[i]), float(fy[i]), float(fh[i]), float(pitch[i]),
                                        float(altitude[i]), float(frame_rel[i])))
    write_frames_csv(folder / "frames.csv", t0 + frame_rel)
    (folder / CAMERA_FILE).write_text(camera.model_dump_json(indent=2) + "\n")

    logs = write_gnss_logs(folder, index, t0, float(frame_rel[-1]), pose, region.to_latlon, region.true_heading,
                           cfg.speed_mps, cfg.rtk_hz, rng, alt_m=120.0 + cfg.altitude_m)
    return {"name": folder.name, "t_start_unix_s": t0, "duration_s": float(frame_rel[-1]), "fps": cfg.fps,
            "frames": n_frames, **logs,
            "path_length_m": float(path.length_m), "pitch_deg": camera.pitch_deg,
            "day": {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in asdict(day).items()}}


def simulate_ortho(world_dir: str | Path, cfg: OrthoSimConfig, overwrite: bool = False) -> dict:
    """Write the region folder and cfg.drives drives under world_dir; returns world.json's content."""
    world_dir = clear_world_dir(world_dir, overwrite)
    start = time.perf_counter()
    region = load_ortho(cfg.ortho, cfg.centre, cfg.extent_m, cfg.view_margin_m)
    base = write_region(region, cfg.region_margin_m, world_dir / "region")
    if cfg.credit:
        from strm.report import CREDIT_FILE

        (world_dir / "region" / CREDIT_FILE).write_text(cfg.credit.strip() + "\n")
    graph_rng = np.random.default_rng([cfg.seed, 3])
    if cfg.route_geojson:
        graph = geojson_graph(cfg.route_geojson, region.from_latlon)
    else:
        mask, cell = region.open_mask()
        graph = grid_graph(mask, cell, region.top_left_m, region.extent_m, cfg.spacing_m, graph_rng)
    drives = [simulate_ortho_drive(region, graph, i, world_dir / "drives" / f"drive_{i:03d}", cfg)
              for i in range(cfg.drives)]
    lat, lon = region.to_latlon(graph.nodes[:, 0], graph.nodes[:, 1])
    meta = {"source": "ortho", "config": {**asdict(cfg), "size": list(cfg.size)},
            "orthophoto": str(Path(cfg.ortho).resolve()), "base_image": str(base.relative_to(world_dir)),
            "crs": region.crs_wkt, "metres_per_pixel": region.res_m, "extent_m": region.extent_m,
            "route_graph": {"nodes": [[float(a), float(b)] for a, b in zip(lat, lon)],
                            "edges": [list(e) for e in graph.edges], "length_m": graph.length_m},
            "drives": drives, "seconds": round(time.perf_counter() - start, 2)}
    (world_dir / "world.json").write_text(json.dumps(meta, indent=2))
    return meta
