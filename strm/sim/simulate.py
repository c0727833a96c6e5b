"""`strm simulate`: a world's region folder plus N raw drives, in the documented formats.

WORLD_DIR/
  region/base.tif           GeoTIFF, UTM (EPSG:326xx), RGB
  drives/drive_000/         video.avi, frames.csv, rtk.csv | rtk.nmea, phone.csv | phone.gpx
  world.json                what was simulated (informational; the pipeline never reads it)

Drives alternate between the CSV and the NMEA/GPX logs so both parsers see real input.
"""

from __future__ import annotations

import json
import math
import shutil
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from itertools import repeat
from pathlib import Path

import numpy as np

from strm.data.drive import CAMERA_FILE
from strm.sim import sensors
from strm.sim.presets import PRESETS, Preset
from strm.sim.render import Appearance, Camera, Movers
from strm.sim.trajectory import arc_length_at, plan_route
from strm.sim.world import World, generate_world
from strm.sim.writers import (
    VIDEO_NAME,
    VideoWriter,
    nmea_sentences,
    write_frames_csv,
    write_geotiff,
    write_gpx,
    write_nmea,
    write_track_csv,
)

FIRST_DAY_UNIX_S = 1714975200.0  # 2024-05-06 06:00 UTC; drive k is recorded on day k


@dataclass(frozen=True)
class SimConfig:
    preset: str = "campus"
    drives: int = 4
    seed: int = 0
    duration_s: float | None = None  # per drive; default from the preset
    fps: float | None = None  # video frame rate; default from the preset
    size: tuple[int, int] = (128, 128)  # (width, height) of the rendered video
    centre_lat: float = 48.2
    centre_lon: float = 16.37
    progress: bool = True
    another_map: bool = False  # region/base.tif as another year's survey, not the rendered ground (strm.sim.another_year)
    workers: int = 1  # drives rendered at once, one process each (a drive depends on its index alone)


@dataclass(frozen=True)
class GeoRef:
    """World metres (x east, y north from the SW corner) <-> UTM <-> WGS84."""

    epsg: int
    easting0: float
    northing0: float
    grid_north_azimuth_deg: float  # true azimuth of grid north (meridian convergence)

    @staticmethod
    def around(lat: float, lon: float, size_m: float) -> GeoRef:
        from pyproj import Geod, Transformer

        zone = int((lon + 180) // 6) + 1
        epsg = (32600 if lat >= 0 else 32700) + zone
        fwd = Transformer.from_crs("EPSG:4326", f"EPSG:{epsg}", always_xy=True)
        inv = Transformer.from_crs(f"EPSG:{epsg}", "EPSG:4326", always_xy=True)
        e, n = fwd.transform(lon, lat)
        e0, n0 = round(e - size_m / 2), round(n - size_m / 2)
        lon1, lat1 = inv.transform(e, n + 100.0)
        az, _, _ = Geod(ellps="WGS84").inv(lon, lat, lon1, lat1)
        return GeoRef(epsg, float(e0), float(n0), float(az))

    def to_latlon(self, x, y) -> tuple[np.ndarray, np.ndarray]:
        from pyproj import Transformer

        inv = Transformer.from_crs(f"EPSG:{self.epsg}", "EPSG:4326", always_xy=True)
        lon, lat = inv.transform(self.easting0 + np.asarray(x), self.northing0 + np.asarray(y))
        return np.asarray(lat), np.asarray(lon)

    def true_heading(self, grid_heading_deg) -> np.ndarray:
        return (np.asarray(grid_heading_deg) + self.grid_north_azimuth_deg) % 360.0


def write_region(world: World, geo: GeoRef, region_dir: Path, change=None, rng: np.random.Generator | None = None,
                 name: str = "base.tif") -> Path:
    """The world seen from above as a GeoTIFF in its UTM zone: as rendered, or as another year's survey
    (`change`, a strm.sim.another_year.MapChange)."""
    from rasterio.crs import CRS
    from rasterio.transform import from_origin

    region_dir.mkdir(parents=True, exist_ok=True)
    path = region_dir / name
    transform = from_origin(geo.easting0, geo.northing0 + world.size_m, world.res, world.res)
    if change is None:
        write_geotiff(path, world.top, transform, f"EPSG:{geo.epsg}")
        return path
    from strm.sim.another_year import write_survey

    utm = CRS.from_epsg(geo.epsg).to_wkt()
    return write_survey(path, world.top, transform, CRS.from_epsg(geo.epsg), world.res, change,
                        rng if rng is not None else np.random.default_rng(0), utm)


def simulate_drive(world: World, geo: GeoRef, index: int, folder: Path, cfg: SimConfig,
                   preset: Preset) -> dict:
    """Render one drive and write its raw logs; returns a description for world.json."""
    from strm.data.progress import progress_bar

    rng = np.random.default_rng([cfg.seed, index, 7])
    duration = cfg.duration_s or preset.duration_s
    fps = cfg.fps or preset.fps
    folder.mkdir(parents=True, exist_ok=True)
    t0 = FIRST_DAY_UNIX_S + 86400.0 * index + float(rng.integers(0, 10 * 3600))

    # Another day, another line: a constant offset from the lane's centre plus a slow wander.
    lateral_rng = np.random.default_rng([cfg.seed, index, 19])
    route_m = preset.speed_mps * duration * 1.25
    steps = np.arange(int(route_m / 0.25) + 400) * 0.25 / max(preset.speed_mps, 1e-6)
    lateral = (lateral_rng.normal(0.0, preset.lateral_sigma_m)
               + sensors.ou_process(lateral_rng, steps, 0.5 * preset.lateral_sigma_m, 20.0))
    path = plan_route(world, route_m, rng, lateral_m=lateral)
    motion_rng = np.random.default_rng([cfg.seed, index, 11])

    def pose(t_rel: np.ndarray):
        return path.at(arc_length_at(t_rel, preset.speed_mps, np.random.default_rng([cfg.seed, index, 11])))

    # Video: nominal fps with a few ms of jitter (variable frame rate), starting just
    # after the loggers so every frame has RTK around it.
    n_frames = max(2, int(round(duration * fps)))
    frame_rel = 0.5 + np.arange(n_frames) / fps + motion_rng.normal(0, 0.002, n_frames)
    frame_rel = np.maximum.accumulate(frame_rel + np.arange(n_frames) * 1e-6)
    fx, fy, fh = pose(frame_rel)
    fh = (fh + motion_rng.normal(0, 1.0, n_frames)) % 360.0  # the camera wobbles a little
    look = Appearance.random(rng)
    movers = Movers.random(world, rng)
    camera = Camera(world, cfg.size[0], cfg.size[1])
    noise_rng = np.random.default_rng([cfg.seed, index, 13])
    with VideoWriter(folder / VIDEO_NAME, fps, cfg.size) as video:
        for i in progress_bar(range(n_frames), desc=f"render {folder.name}", unit="frame", enabled=cfg.progress,
                              leave=False):
            video.write(camera.render(float(fx[i]), float(fy[i]), float(fh[i]), look, movers,
                                      float(frame_rel[i]), noise_rng))
    write_frames_csv(folder / "frames.csv", t0 + frame_rel)
    (folder / CAMERA_FILE).write_text(camera.model.model_dump_json(indent=2) + "\n")

    logs = write_gnss_logs(folder, index, t0, float(frame_rel[-1]), pose, geo.to_latlon, geo.true_heading,
                           preset.speed_mps, preset.rtk_hz, rng, alt_m=180.0,
                           canyon=lambda x, y: sensors.canyon_height(world, x, y))
    return {"name": folder.name, "t_start_unix_s": t0, "duration_s": float(frame_rel[-1]), "fps": fps,
            "frames": n_frames, **logs,
            "path_length_m": float(path.length_m)}


def write_gnss_logs(folder: Path, index: int, t0: float, end_rel_s: float, pose, to_latlon, true_heading,
                    speed_mps: float, rtk_hz: float, rng: np.random.Generator, alt_m: float,
                    canyon=None) -> dict:
    """The RTK and phone logs of one drive, in the formats the pipeline reads; returns their
    names and error figures for world.json.

    `pose(t_rel)` -> (x, y, grid heading) in world metres, `to_latlon(x, y)`, `true_heading(grid)`;
    `canyon(x, y)` -> the tallest building near each point (None: open sky). Even drives
    write rtk.csv + phone.csv, odd ones rtk.nmea + phone.gpx, so both parsers see real input.
    """
    # RTK on a fixed receiver clock: multiples of 1/rtk_hz from t0 (t0 is whole seconds).
    rtk_rel = np.arange(0.0, end_rel_s + 1.0, 1.0 / rtk_hz)
    rx, ry, rh = pose(rtk_rel)
    meas = sensors.rtk(rng, rtk_rel, rx, ry)
    lat, lon = to_latlon(meas.x[meas.keep], meas.y[meas.keep])
    t_rtk = t0 + rtk_rel[meas.keep]
    heading = true_heading(rh[meas.keep])
    alt = alt_m + 0.5 * np.sin(rtk_rel[meas.keep] / 60.0)
    h_acc = meas.h_acc[meas.keep]
    if index % 2 == 0:
        write_track_csv(folder / "rtk.csv", t_rtk, lat, lon, h_acc, alt=alt, heading=heading)
    else:
        write_nmea(folder / "rtk.nmea", (nmea_sentences(float(t_rtk[i]), float(lat[i]), float(lon[i]),
                                                        float(h_acc[i]), float(alt[i]), float(heading[i]),
                                                        speed_mps, 4 if h_acc[i] < 1 else 2)
                                         for i in range(len(t_rtk))))

    # Phone: 1 Hz, its own error model.
    ph_rel = np.arange(0.0, end_rel_s + 1.0, 1.0)
    px, py, _ = pose(ph_rel)
    pm = sensors.phone(rng, ph_rel, px, py, None if canyon is None else canyon(px, py))
    plat, plon = to_latlon(pm.x, pm.y)
    if index % 2 == 0:
        write_track_csv(folder / "phone.csv", t0 + ph_rel, plat, plon, pm.h_acc)
    else:
        write_gpx(folder / "phone.gpx", t0 + ph_rel, plat, plon, pm.h_acc, alt=np.full(len(ph_rel), alt_m))
    return {"rtk": "rtk.csv" if index % 2 == 0 else "rtk.nmea", "phone": "phone.csv" if index % 2 == 0 else "phone.gpx",
            "rtk_bad_fraction": float(np.mean(meas.h_acc > 5.0)),
            "phone_median_error_m": float(np.median(np.hypot(pm.x - px, pm.y - py)))}


def clear_world_dir(world_dir: str | Path, overwrite: bool) -> Path:
    """Make room for a world: an existing region/ or drives/ is an error, or removed with `overwrite`."""
    world_dir = Path(world_dir)
    for sub in ("region", "drives", "truth"):
        if (world_dir / sub).exists():
            if not overwrite:
                raise FileExistsError(f"{world_dir / sub} exists; pass --overwrite to replace it")
            shutil.rmtree(world_dir / sub)
    return world_dir


def simulate(world_dir: str | Path, cfg: SimConfig = SimConfig(), overwrite: bool = False) -> dict:
    """Write the region folder and cfg.drives drives under world_dir; returns world.json's content."""
    if cfg.preset not in PRESETS:
        raise ValueError(f"unknown preset {cfg.preset!r}; choose from {', '.join(PRESETS)}")
    preset = PRESETS[cfg.preset]
    world_dir = clear_world_dir(world_dir, overwrite)
    start = time.perf_counter()
    world = generate_world(preset, cfg.seed)
    geo = GeoRef.around(cfg.centre_lat, cfg.centre_lon, world.size_m)
    change = None
    if cfg.another_map:
        from strm.sim.another_year import MapChange

        change = MapChange.random(np.random.default_rng([cfg.seed, 31]))
        write_region(world, geo, world_dir / "truth", name="source.tif")
    base = write_region(world, geo, world_dir / "region", change, np.random.default_rng([cfg.seed, 37]))
    folders = [world_dir / "drives" / f"drive_{i:03d}" for i in range(cfg.drives)]
    if cfg.workers > 1 and cfg.drives > 1:
        with ProcessPoolExecutor(max_workers=min(cfg.workers, cfg.drives)) as pool:
            drives = list(pool.map(simulate_drive, repeat(world), repeat(geo), range(cfg.drives), folders,
                                   repeat(cfg), repeat(preset)))
    else:
        drives = [simulate_drive(world, geo, i, folder, cfg, preset) for i, folder in enumerate(folders)]
    meta = {"preset": asdict(preset), "config": {**asdict(cfg), "size": list(cfg.size)},
            "base_image": str(base.relative_to(world_dir)), "crs": f"EPSG:{geo.epsg}",
            "map": None if change is None else asdict(change),
            "world_size_m": world.size_m, "drives": drives,
            "seconds": round(time.perf_counter() - start, 2)}
    (world_dir / "world.json").write_text(json.dumps(meta, indent=2))
    return meta


def diagonal_m(preset: Preset) -> float:
    return preset.extent_m * math.sqrt(2.0)
