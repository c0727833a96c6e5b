"""Builders of small raw inputs (region GeoTIFFs, drive folders) for the data tests.

They write real files through the same writers the simulator uses.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from pyproj import Geod, Transformer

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

CENTRE = (48.2, 16.37)
T0 = 1_715_000_000.0
GEOD = Geod(ellps="WGS84")


def make_region(folder: Path, crs: str = "EPSG:32633", centre=CENTRE, size_m: float = 240.0,
                res: float = 0.5, seed: int = 0, markers=()) -> Path:
    """A textured GeoTIFF of size_m x size_m around centre in `crs`; markers = [(lat, lon, rgb)]."""
    from rasterio.transform import from_origin

    folder.mkdir(parents=True, exist_ok=True)
    fwd = Transformer.from_crs("EPSG:4326", crs, always_xy=True)
    x, y = fwd.transform(centre[1], centre[0])
    n = int(size_m / res)
    rng = np.random.default_rng(seed)
    rgb = (rng.random((n, n, 3)) * 120).astype(np.uint8)
    transform = from_origin(x - size_m / 2, y + size_m / 2, res, res)
    inv = ~transform
    for lat, lon, colour in markers:
        mx, my = fwd.transform(lon, lat)
        col, row = inv.a * mx + inv.b * my + inv.c, inv.d * mx + inv.e * my + inv.f
        c, r = int(col), int(row)
        rgb[r - 1:r + 2, c - 1:c + 2] = colour
    path = folder / "base.tif"
    write_geotiff(path, rgb, transform, crs)
    return path


def offset(lat, lon, east_m: float, north_m: float):
    """Move east then north along geodesics (scalars or arrays)."""
    lat, lon = np.broadcast_arrays(np.asarray(lat, float), np.asarray(lon, float))
    ones = np.ones(lat.shape)
    lon1, lat1, _ = GEOD.fwd(lon, lat, 90.0 * ones, east_m * ones)
    lon2, lat2, _ = GEOD.fwd(lon1, lat1, 0.0 * ones, north_m * ones)
    if lat.ndim == 0:
        return float(lat2), float(lon2)
    return np.asarray(lat2), np.asarray(lon2)


def straight_track(t: np.ndarray, speed: float = 1.0, centre=CENTRE, t0: float = T0):
    """Walk east through the centre: 30 m west of it at t0, then speed m/s."""
    east = -30.0 + speed * (np.asarray(t) - t0)
    lons, lats, _ = GEOD.fwd(np.full(len(t), centre[1]), np.full(len(t), centre[0]), np.full(len(t), 90.0), east)
    return np.asarray(lats), np.asarray(lons)


def make_drive(folder: Path, duration_s: float = 30.0, fps: float = 2.0, rtk: str = "csv",
               phone: str | None = "csv", bad: tuple[float, float] | None = None, t0: float = T0,
               rtk_hz: float = 5.0, size: int = 32, frames_csv: bool = True) -> Path:
    """A straight eastward drive with real video, frames.csv, RTK and phone logs.

    bad = (start, end) seconds after t0 where RTK h_acc is 8 m.
    """
    folder.mkdir(parents=True, exist_ok=True)
    n = int(duration_s * fps)
    frame_t = t0 + 0.25 + np.arange(n) / fps
    rng = np.random.default_rng(1)
    with VideoWriter(folder / VIDEO_NAME, fps, (size, size)) as video:
        for i in range(n):
            img = np.zeros((size, size, 3), np.uint8)
            img[:, :, 0] = (i * 7) % 256  # frame number encoded in red, to check which frame was taken
            img[:, :, 1:] = rng.integers(0, 50, (size, size, 2))
            video.write(img)
    if frames_csv:
        write_frames_csv(folder / "frames.csv", frame_t)
    t = t0 + np.arange(0.0, duration_s + 1.0, 1.0 / rtk_hz)
    lat, lon = straight_track(t, t0=t0)
    h_acc = np.full(len(t), 0.02)
    if bad is not None:
        h_acc[(t - t0 >= bad[0]) & (t - t0 < bad[1])] = 8.0
    heading = np.full(len(t), 90.0)
    if rtk == "csv":
        write_track_csv(folder / "rtk.csv", t, lat, lon, h_acc, alt=np.full(len(t), 180.0), heading=heading)
    else:
        write_nmea(folder / "rtk.nmea", (nmea_sentences(t[i], lat[i], lon[i], h_acc[i], 180.0, 90.0, 1.0)
                                         for i in range(len(t))))
    if phone is not None:
        pt = t0 + np.arange(0.0, duration_s + 1.0, 1.0)
        plat, plon = straight_track(pt, t0=t0)
        plat, plon = offset(plat, plon, 3.0, 0.0)  # a constant 3 m east bias
        if phone == "csv":
            write_track_csv(folder / "phone.csv", pt, plat, plon, np.full(len(pt), 4.0))
        else:
            write_gpx(folder / "phone.gpx", pt, plat, plon, np.full(len(pt), 4.0))
    return folder
