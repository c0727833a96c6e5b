"""The ground's relief for a simulated world: a DEM read from a GeoTIFF (any CRS), or a
procedural one of a given relief, on the world's local metres; and the DEM a map team would
have of it, written as a GeoTIFF in another CRS and at a coarser resolution.

Heights are metres. The local frame is the OrthoRegion's (x east, y north along its CRS grid).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from strm.bundle.errors import DataFormatError
from strm.sim.ortho_region import OrthoRegion
from strm.sim.raycast import Terrain

__all__ = ["procedural_terrain", "read_dem", "write_dem"]


def _region_box(region: OrthoRegion) -> tuple[float, float, float, float]:
    """(x0, y0, width_m, height_m) of the region's image in local metres (x0, y0: top-left)."""
    x0, y0 = region.top_left_m
    h, w = region.rgb.shape[:2]
    return x0, y0, w * region.res_m, h * region.res_m


def procedural_terrain(region: OrthoRegion, relief_m: float, rng: np.random.Generator, scale_m: float = 150.0,
                       res_m: float = 2.0) -> Terrain:
    """Smooth rolling ground over the region's image: a Gaussian random field of correlation
    length about `scale_m`, stretched to `relief_m` from its lowest to its highest point."""
    x0, y0, w_m, h_m = _region_box(region)
    h, w = int(np.ceil(h_m / res_m)) + 1, int(np.ceil(w_m / res_m)) + 1
    noise = rng.normal(size=(h, w))
    fy, fx = np.fft.fftfreq(h)[:, None], np.fft.fftfreq(w)[None, :]
    k = scale_m / res_m
    field = np.real(np.fft.ifft2(np.fft.fft2(noise) * np.exp(-(fx ** 2 + fy ** 2) * k ** 2 * 2.0)))
    field = (field - field.min()) / max(float(np.ptp(field)), 1e-12)
    return Terrain(field * float(relief_m), x0, y0, res_m)


def read_dem(path: str | Path, region: OrthoRegion, res_m: float = 1.0) -> Terrain:
    """A DEM GeoTIFF in any CRS, resampled (bilinear) onto the region's local metres at res_m."""
    import rasterio
    import rasterio.warp
    from affine import Affine
    from rasterio.errors import RasterioIOError

    path = Path(path)
    x0, y0, w_m, h_m = _region_box(region)
    h, w = int(np.ceil(h_m / res_m)), int(np.ceil(w_m / res_m))
    gx0, gy0 = region.to_crs(x0, y0)
    step = res_m / region.unit_m
    out = np.full((h, w), np.nan, np.float32)
    try:
        with rasterio.open(path) as src:
            if src.crs is None:
                raise DataFormatError(path, "a DEM needs a CRS")
            rasterio.warp.reproject(rasterio.band(src, 1), out, dst_transform=Affine(step, 0, float(gx0), 0, -step, float(gy0)),
                                    dst_crs=region.crs_wkt, dst_nodata=np.nan,
                                    resampling=rasterio.warp.Resampling.bilinear)
    except RasterioIOError as exc:
        raise DataFormatError(path, f"cannot be read by rasterio: {exc}") from exc
    if not np.isfinite(out).any():
        raise DataFormatError(path, "does not cover the region")
    if not np.isfinite(out).all():
        from scipy import ndimage

        # Fill holes and the uncovered margin from the nearest known height.
        _, (rows, cols) = ndimage.distance_transform_edt(~np.isfinite(out), return_indices=True)
        out = out[rows, cols]
    return Terrain(out.astype(np.float64), x0, y0, res_m)


def write_dem(path: str | Path, terrain: Terrain, region: OrthoRegion, res_m: float, noise_m: float,
              rng: np.random.Generator, crs: str | None = None) -> Path:
    """The terrain as a survey would give it: a float32 GeoTIFF in `crs` (default the UTM zone of
    the region's centre) at res_m, area-averaged, with white height noise of noise_m."""
    import rasterio
    import rasterio.warp
    from affine import Affine
    from pyproj import CRS

    path = Path(path)
    if crs is None:
        lat, lon = region.to_latlon(region.extent_m / 2, region.extent_m / 2)
        zone = int((float(lon) + 180) // 6) + 1
        crs = CRS.from_epsg((32600 if float(lat) >= 0 else 32700) + zone).to_wkt()
    gx0, gy0 = region.to_crs(terrain.x0, terrain.y0)
    step = terrain.res_m / region.unit_m
    src_transform = Affine(step, 0, float(gx0), 0, -step, float(gy0))
    rows, cols = terrain.z.shape
    left, top = float(gx0), float(gy0)
    right, bottom = left + cols * step, top - rows * step
    bounds = rasterio.warp.transform_bounds(region.crs_wkt, crs, left, bottom, right, top)
    w = int(np.ceil((bounds[2] - bounds[0]) / res_m))
    h = int(np.ceil((bounds[3] - bounds[1]) / res_m))
    dst_transform = Affine(res_m, 0, bounds[0], 0, -res_m, bounds[3])
    out = np.full((h, w), np.nan, np.float32)
    rasterio.warp.reproject(terrain.z.astype(np.float32), out, src_transform=src_transform, src_crs=region.crs_wkt,
                            src_nodata=np.nan, dst_transform=dst_transform, dst_crs=crs, dst_nodata=np.nan,
                            resampling=rasterio.warp.Resampling.average)
    out = np.where(np.isfinite(out), out + rng.normal(0, noise_m, out.shape).astype(np.float32), -9999.0)
    path.parent.mkdir(parents=True, exist_ok=True)
    with rasterio.open(path, "w", driver="GTiff", height=h, width=w, count=1, dtype="float32", crs=crs,
                       transform=dst_transform, nodata=-9999.0, compress="deflate") as dst:
        dst.write(out.astype(np.float32), 1)
    return path
