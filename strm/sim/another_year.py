"""The map a bundle carries is not the world the camera sees: the region image as another
year's orthophoto would show it.

The drives are rendered from the source orthophoto; the region folder (the map that datasets
crop their GMPs from and bundles register frames against) gets a copy changed as a later
survey would be:
- vegetation in another season, and canopy that has grown or been cut back;
- tree shadows cast at another sun angle;
- parked cars where there were none (and the render's own cars are absent from it);
- resampled into another CRS at another resolution, JPEG-compressed;
- its georeferencing shifted by about a metre.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["MapChange", "another_year", "write_survey"]


def _rgb(gains: np.ndarray) -> tuple[float, float, float]:
    r, g, b = (float(v) for v in gains)
    return r, g, b


@dataclass(frozen=True)
class MapChange:
    season_gain: tuple[float, float, float]  # RGB gain on vegetation
    canopy_growth_px: int  # > 0 grown, < 0 cut back
    sun_azimuth_deg: float
    sun_elevation_deg: float
    tree_height_m: float
    parked_cars: int
    shift_m: tuple[float, float]  # east, north error of the georeferencing
    res_m: float  # the other survey's ground resolution
    jpeg_quality: int

    @staticmethod
    def random(rng: np.random.Generator, shift_m: float = 1.0) -> MapChange:
        angle = rng.uniform(0, 2 * math.pi)
        return MapChange(
            season_gain=_rgb(rng.choice([[0.9, 1.08, 0.9], [1.12, 1.02, 0.8], [1.2, 0.95, 0.75]])
                             * rng.uniform(0.95, 1.05, 3)),
            canopy_growth_px=int(rng.choice([-2, -1, 1, 2, 3])),
            sun_azimuth_deg=float(rng.uniform(100, 260)),
            sun_elevation_deg=float(rng.uniform(30, 60)),
            tree_height_m=float(rng.uniform(8, 15)),
            parked_cars=int(rng.integers(150, 300)),
            shift_m=(float(shift_m * math.sin(angle)), float(shift_m * math.cos(angle))),
            res_m=float(rng.uniform(0.4, 0.6)),
            jpeg_quality=int(rng.integers(60, 85)),
        )


def _masks(rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(vegetation weight in [0, 1], tree canopy bool, paved bool) of an RGB uint8 image."""
    img = rgb.astype(np.float32)
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    s = np.maximum(r + g + b, 1.0)
    exg = (2 * g - r - b) / s
    value = img.max(axis=-1)
    veg = np.clip(exg * 10.0, 0.0, 1.0)
    canopy = (exg > 0.04) & (value < 105)
    canopy = cv2.morphologyEx(canopy.astype(np.uint8), cv2.MORPH_OPEN, np.ones((3, 3), np.uint8)).astype(bool)
    sat = (img.max(axis=-1) - img.min(axis=-1)) / np.maximum(value, 1.0)
    grey = img.mean(axis=-1)
    mean = cv2.blur(grey, (9, 9))
    texture = np.sqrt(np.maximum(cv2.blur(grey * grey, (9, 9)) - mean * mean, 0.0))
    paved = (sat < 0.12) & (value > 70) & (value < 200) & (texture < 8.0)  # smooth grey: a lot, a road
    paved = cv2.morphologyEx(paved.astype(np.uint8), cv2.MORPH_OPEN, np.ones((9, 9), np.uint8)).astype(bool)
    return veg, canopy, paved


def another_year(rgb: np.ndarray, res_m: float, change: MapChange, rng: np.random.Generator) -> np.ndarray:
    """The changed image, on the same pixel grid as `rgb` (resampling and the shift are the
    writer's: strm.sim.ortho.write_region)."""
    rgb = np.ascontiguousarray(rgb)
    veg, canopy, paved = _masks(rgb)
    img = rgb.astype(np.float32)
    # Canopy grown or cut back: the canopy's edge moves, and what it covers takes the canopy's colour.
    k = abs(change.canopy_growth_px)
    if k:
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * k + 1, 2 * k + 1))
        tree_colour = (cv2.blur(img * canopy[..., None], (15, 15))
                       / np.maximum(cv2.blur(canopy.astype(np.float32), (15, 15)), 1e-3)[..., None])
        if change.canopy_growth_px > 0:
            grown = cv2.dilate(canopy.astype(np.uint8), kernel).astype(bool) & ~canopy
            img[grown] = tree_colour[grown]
            canopy = canopy | grown
        else:
            kept = cv2.erode(canopy.astype(np.uint8), kernel).astype(bool)
            cut = canopy & ~kept
            img[cut] = cv2.medianBlur(rgb, 2 * k + 3).astype(np.float32)[cut] * 1.1
            canopy = kept
    # The season on vegetation.
    gain = np.asarray(change.season_gain, np.float32)
    img *= 1.0 + veg[..., None] * (gain - 1.0)
    # Tree shadows at this survey's sun: a canopy pixel shadows the ground behind it, out to
    # tree height / tan(elevation).
    reach_m = change.tree_height_m / math.tan(math.radians(change.sun_elevation_deg))
    az = math.radians(change.sun_azimuth_deg)
    away = np.array([-math.sin(az), math.cos(az)])  # in image (col, row): east, and south, away from the sun
    shadow = np.zeros(canopy.shape, bool)
    c8 = canopy.astype(np.uint8)
    for d in np.arange(res_m, reach_m, max(res_m, 0.5)):
        dx, dy = away[0] * d / res_m, away[1] * d / res_m
        M = np.array([[1, 0, dx], [0, 1, dy]], np.float32)
        shadow |= cv2.warpAffine(c8, M, (c8.shape[1], c8.shape[0]), flags=cv2.INTER_NEAREST).astype(bool)
    shadow &= ~canopy
    soft = cv2.GaussianBlur(shadow.astype(np.float32), (0, 0), 0.6 / res_m)
    img *= (1.0 - 0.45 * soft)[..., None]
    # Parked cars on paved ground, with their shadows.
    rows, cols = np.nonzero(paved)
    if len(rows):
        pick = rng.integers(0, len(rows), change.parked_cars)
        colours = np.array([[235, 235, 235], [25, 25, 28], [150, 150, 155], [160, 30, 30], [30, 60, 140],
                            [200, 200, 190]], np.float32)
        for i in pick:
            centre = (float(cols[i]), float(rows[i]))
            size = (rng.uniform(4.0, 5.2) / res_m, rng.uniform(1.7, 2.0) / res_m)
            angle = float(rng.choice([0.0, 90.0]) + rng.normal(0, 5))
            box = cv2.boxPoints((centre, size, angle))
            off = away * 0.8 / res_m
            cv2.fillConvexPoly(img, np.rint(box + np.array([off[0], off[1]])).astype(np.int32),
                               tuple(float(v) for v in img[rows[i], cols[i]] * 0.55), lineType=cv2.LINE_AA)
            colour = colours[rng.integers(0, len(colours))] * rng.uniform(0.9, 1.1)
            cv2.fillConvexPoly(img, np.rint(box).astype(np.int32), tuple(float(v) for v in colour),
                               lineType=cv2.LINE_AA)
    return np.clip(img, 0, 255).astype(np.uint8)


def jpeg_round_trip(rgb: np.ndarray, quality: int) -> np.ndarray:
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    bgr = cv2.imdecode(buf, cv2.IMREAD_COLOR)
    if bgr is None:
        raise RuntimeError("JPEG decoding failed")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def write_survey(path, rgb: np.ndarray, transform, crs, res_m: float, change: MapChange, rng: np.random.Generator,
                 utm_wkt: str):
    """The image `rgb` (georeferenced by the rasterio `transform` in `crs`, `res_m` ground metres a
    pixel) written to `path` as another year's survey: changed (another_year), resampled into
    `utm_wkt` at the survey's resolution (cubic), JPEG-compressed, and georeferenced `change.shift_m` off."""
    import rasterio
    import rasterio.warp
    from affine import Affine

    from strm.sim.writers import write_geotiff

    changed = another_year(rgb, res_m, change, rng)
    dst_transform, dw, dh = rasterio.warp.calculate_default_transform(
        crs, utm_wkt, rgb.shape[1], rgb.shape[0], *rasterio.transform.array_bounds(rgb.shape[0], rgb.shape[1], transform),
        resolution=change.res_m)
    out = np.zeros((3, dh, dw), np.uint8)
    rasterio.warp.reproject(np.moveaxis(changed, -1, 0), out, src_transform=transform, src_crs=crs,
                            dst_transform=dst_transform, dst_crs=utm_wkt, resampling=rasterio.warp.Resampling.cubic)
    out = jpeg_round_trip(np.ascontiguousarray(np.moveaxis(out, 0, -1)), change.jpeg_quality)
    # The survey's georeferencing error: the image is where the map says it is, give or take a metre.
    write_geotiff(path, out, Affine.translation(*change.shift_m) @ dst_transform, rasterio.crs.CRS.from_wkt(utm_wkt))
    return path
