"""A real orthophoto as a simulated world: its pixels in local metres, and back to WGS84.

Any GeoTIFF rasterio opens will do. A projected, north-up raster is used pixel for pixel
(its linear unit, feet included, and the projection's scale factor are accounted for); a
geographic or rotated one is resampled once into the UTM zone of its centre.

Local frame: metres, x east and y north along the CRS grid, origin at the south-west
corner of the driven square. Headings in this frame are grid headings; `true_heading`
adds the meridian convergence.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from strm.bundle.errors import DataFormatError


@dataclass(frozen=True)
class OrthoRegion:
    rgb: np.ndarray  # (H, W, 3) uint8: everything the camera may see
    crs_wkt: str
    transform: tuple[float, float, float, float, float, float]  # GDAL order of `rgb`: c, a, b, f, d, e
    unit_m: float  # true ground metres per CRS unit (linear unit / scale factor)
    origin: tuple[float, float]  # CRS coordinates of the local origin
    extent_m: float  # side of the driven square
    convergence_deg: float  # true azimuth of grid north at the centre
    source: Path

    @property
    def res_m(self) -> float:
        """Ground metres per pixel of `rgb`."""
        return abs(self.transform[1]) * self.unit_m

    @property
    def top_left_m(self) -> tuple[float, float]:
        """Local metres of the top-left corner of `rgb`."""
        c, _, _, f, _, _ = self.transform
        return ((c - self.origin[0]) * self.unit_m, (f - self.origin[1]) * self.unit_m)

    def to_pixel(self, x, y) -> tuple[np.ndarray, np.ndarray]:
        """Continuous (col, row) in `rgb` of local metres; (0.5, 0.5) is the first pixel's centre."""
        x0, y0 = self.top_left_m
        return (np.asarray(x) - x0) / self.res_m, (y0 - np.asarray(y)) / self.res_m

    def to_crs(self, x, y) -> tuple[np.ndarray, np.ndarray]:
        return (self.origin[0] + np.asarray(x, np.float64) / self.unit_m,
                self.origin[1] + np.asarray(y, np.float64) / self.unit_m)

    def to_latlon(self, x, y) -> tuple[np.ndarray, np.ndarray]:
        from pyproj import Transformer

        to_wgs = Transformer.from_crs(self.crs_wkt, "EPSG:4326", always_xy=True)
        lon, lat = to_wgs.transform(*self.to_crs(x, y))
        return np.asarray(lat), np.asarray(lon)

    def from_latlon(self, lat, lon) -> tuple[np.ndarray, np.ndarray]:
        from pyproj import Transformer

        to_crs = Transformer.from_crs("EPSG:4326", self.crs_wkt, always_xy=True)
        gx, gy = to_crs.transform(np.asarray(lon, np.float64), np.asarray(lat, np.float64))
        return (np.asarray(gx) - self.origin[0]) * self.unit_m, (np.asarray(gy) - self.origin[1]) * self.unit_m

    def true_heading(self, grid_heading_deg) -> np.ndarray:
        return (np.asarray(grid_heading_deg) + self.convergence_deg) % 360.0

    def window_rgb(self, x0: float, y0: float, x1: float, y1: float) -> tuple[np.ndarray, tuple]:
        """The pixels covering local box [x0, x1] x [y0, y1] and their GDAL geotransform."""
        left, top = self.to_pixel(x0, y1)
        right, bottom = self.to_pixel(x1, y0)
        c0, r0 = int(math.floor(left)), int(math.floor(top))
        c1, r1 = int(math.ceil(right)), int(math.ceil(bottom))
        if c0 < 0 or r0 < 0 or c1 > self.rgb.shape[1] or r1 > self.rgb.shape[0]:
            raise ValueError("window leaves the orthophoto")
        c, a, b, f, d, e = self.transform
        return self.rgb[r0:r1, c0:c1], (c + c0 * a, a, b, f + r0 * e, d, e)

    def open_mask(self, cell_m: float = 1.0) -> tuple[np.ndarray, float]:
        """Where a route may run: (rows, cols) bool on a `cell_m` grid aligned with `rgb`.
        Open is anything but tree canopy and water: dark, green-dominated or dark, blue-dominated
        cells (a lawn is bright enough to count as open)."""
        import cv2

        factor = max(1, int(round(cell_m / self.res_m)))
        h, w = self.rgb.shape[0] // factor, self.rgb.shape[1] // factor
        small = cv2.resize(self.rgb[: h * factor, : w * factor], (w, h), interpolation=cv2.INTER_AREA).astype(np.float32)
        r, g, b = small[..., 0], small[..., 1], small[..., 2]
        value = small.max(axis=-1)
        exg = (2 * g - r - b) / np.maximum(r + g + b, 1.0)
        canopy = (exg > 0.04) & (value < 105)
        water = (b > r) & (value < 110) & (exg < 0.1)
        blocked = cv2.morphologyEx((canopy | water).astype(np.uint8), cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
        return blocked == 0, factor * self.res_m


def load_ortho(path: str | Path, centre_latlon: tuple[float, float] | None, extent_m: float | None,
               view_margin_m: float) -> OrthoRegion:
    """Open `path`, choose the driven square (centred on `centre_latlon`, default the image
    centre; `extent_m` on a side, default the largest that fits) and keep it plus
    `view_margin_m` around it (clipped to the image)."""
    import rasterio
    from pyproj import CRS, Proj, Transformer
    from rasterio.errors import RasterioIOError
    from rasterio.vrt import WarpedVRT
    from rasterio.windows import Window

    path = Path(path)
    try:
        src = rasterio.open(path)
    except RasterioIOError as exc:
        raise DataFormatError(path, f"cannot be read by rasterio: {exc}") from exc
    with src:
        if src.crs is None or src.transform.is_identity:
            raise DataFormatError(path, "needs a CRS and a geotransform (a GeoTIFF, or an image with .aux.xml/.wld)")
        if src.count < 3:
            raise DataFormatError(path, f"needs 3 bands (RGB), has {src.count}")
        crs = CRS.from_user_input(src.crs.to_wkt())
        dataset = src
        vrt = None
        t = src.transform
        if crs.is_geographic or t.b != 0 or t.d != 0 or t.a <= 0 or t.e >= 0:
            lon_c, lat_c = Transformer.from_crs(crs, "EPSG:4326", always_xy=True).transform(
                *(src.xy(src.height / 2, src.width / 2)))
            zone = int((lon_c + 180) // 6) + 1
            crs = CRS.from_epsg((32600 if lat_c >= 0 else 32700) + zone)
            vrt = WarpedVRT(src, crs=crs.to_wkt(), resampling=rasterio.enums.Resampling.bilinear)
            dataset = vrt
        try:
            t = dataset.transform
            unit = crs.axis_info[0].unit_conversion_factor or 1.0
            to_wgs = Transformer.from_crs(crs, "EPSG:4326", always_xy=True)
            width_u, height_u = dataset.width * t.a, dataset.height * -t.e
            if centre_latlon is None:
                gx_c, gy_c = t.c + width_u / 2, t.f - height_u / 2
            else:
                gx_c, gy_c = Transformer.from_crs("EPSG:4326", crs, always_xy=True).transform(
                    centre_latlon[1], centre_latlon[0])
            lon_c, lat_c = to_wgs.transform(gx_c, gy_c)
            factors = Proj(crs).get_factors(lon_c, lat_c)
            unit_m = unit / factors.meridional_scale
            half_fit_m = min(gx_c - t.c, t.c + width_u - gx_c, gy_c - (t.f - height_u), t.f - gy_c) * unit_m
            if half_fit_m <= 0:
                raise DataFormatError(path, f"the centre {centre_latlon} is not on the image")
            extent = float(extent_m) if extent_m is not None else 2 * half_fit_m * 0.8
            if extent / 2 > half_fit_m:
                raise DataFormatError(path, f"a {extent:.0f} m square around the centre does not fit on the image "
                                            f"(at most {2 * half_fit_m:.0f} m)")
            half_u = extent / 2 / unit_m
            origin = (gx_c - half_u, gy_c - half_u)
            keep_u = half_u + view_margin_m / unit_m
            col0 = max(0, int(math.floor((gx_c - keep_u - t.c) / t.a)))
            row0 = max(0, int(math.floor((t.f - (gy_c + keep_u)) / -t.e)))
            col1 = min(dataset.width, int(math.ceil((gx_c + keep_u - t.c) / t.a)))
            row1 = min(dataset.height, int(math.ceil((t.f - (gy_c - keep_u)) / -t.e)))
            window = Window(col0, row0, col1 - col0, row1 - row0)
            bands = dataset.read([1, 2, 3], window=window)
            wt = dataset.window_transform(window)
        finally:
            if vrt is not None:
                vrt.close()
    if bands.dtype != np.uint8:
        lo, hi = np.percentile(bands, [0.5, 99.5])
        bands = np.clip((bands.astype(np.float64) - lo) / max(hi - lo, 1e-9) * 255.0, 0, 255).astype(np.uint8)
    north = to_wgs.transform(gx_c, gy_c + 100.0 / unit_m)
    from pyproj import Geod

    convergence, _, _ = Geod(ellps="WGS84").inv(lon_c, lat_c, north[0], north[1])
    return OrthoRegion(np.ascontiguousarray(np.moveaxis(bands, 0, -1)), crs.to_wkt(), wt.to_gdal(),
                       float(unit_m), (float(origin[0]), float(origin[1])), extent, float(convergence), path)
