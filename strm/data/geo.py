"""The region's satellite base image and the geometry of GMP crops.

A base image is a raster with a pixel<->CRS affine transform and a CRS. Every crop is
one `cv2.warpAffine`: we linearise the CRS around the fix (pixel position plus the
pixel offsets of one metre east and one metre north, through pyproj), so projected
CRSs with grid convergence (UTM, EPSG:31256 Austria GK East) come out truly north-up
without reprojecting the whole image.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import NamedTuple

import numpy as np

from strm.bundle.errors import DataFormatError

GEOTIFF_EXTENSIONS = (".tif", ".tiff")
DEM_STEM = "dem"  # region/dem.tif: the ground's heights, not an image (strm export takes it for the tracker)
CREDIT_FILE = "CREDIT.txt"  # in a region folder: who to credit wherever its image is shown
PLAIN_EXTENSIONS = (".png", ".jpg", ".jpeg")


class BBox(NamedTuple):
    """WGS84 bounding box, in the order the dataset stores it (a tuple, so list(bbox) works)."""

    min_lat: float
    min_lon: float
    max_lat: float
    max_lon: float

    def contains(self, lat: float, lon: float) -> bool:
        return self.min_lat <= lat <= self.max_lat and self.min_lon <= lon <= self.max_lon

    def as_list(self) -> list[float]:
        return [self.min_lat, self.min_lon, self.max_lat, self.max_lon]


class BaseImage:
    """An RGB raster plus the mapping WGS84 lat/lon -> pixel (col, row)."""

    def __init__(self, rgb: np.ndarray, transform, crs, path: Path):
        from pyproj import CRS, Transformer

        self.rgb = np.ascontiguousarray(rgb)
        self.path = path
        self.transform = transform  # affine.Affine: pixel (col, row) -> CRS (x, y)
        self.inverse = ~transform
        self.crs = CRS.from_user_input(crs)
        self._to_crs = Transformer.from_crs("EPSG:4326", self.crs, always_xy=True)
        self._to_wgs = Transformer.from_crs(self.crs, "EPSG:4326", always_xy=True)
        from pyproj import Geod
        self._geod = Geod(ellps="WGS84")

    @property
    def height(self) -> int:
        return self.rgb.shape[0]

    @property
    def width(self) -> int:
        return self.rgb.shape[1]

    def to_pixel(self, lat, lon) -> tuple[np.ndarray, np.ndarray]:
        """Continuous pixel coordinates; (0.5, 0.5) is the centre of the top-left pixel."""
        x, y = self._to_crs.transform(np.asarray(lon, float), np.asarray(lat, float))
        return _apply(self.inverse, np.asarray(x), np.asarray(y))

    def to_latlon(self, col, row) -> tuple[np.ndarray, np.ndarray]:
        x, y = _apply(self.transform, np.asarray(col, float), np.asarray(row, float))
        lon, lat = self._to_wgs.transform(np.asarray(x), np.asarray(y))
        return np.asarray(lat), np.asarray(lon)

    def bbox(self) -> BBox:
        """WGS84 bbox of the whole image, sampled along its edges (projected edges curve)."""
        s = np.linspace(0.0, 1.0, 33)
        cols = np.concatenate([s * self.width, s * self.width, np.zeros_like(s), np.full_like(s, self.width)])
        rows = np.concatenate([np.zeros_like(s), np.full_like(s, self.height), s * self.height, s * self.height])
        lat, lon = self.to_latlon(cols, rows)
        return BBox(float(lat.min()), float(lon.min()), float(lat.max()), float(lon.max()))

    def contains(self, lat: float, lon: float) -> bool:
        col, row = self.to_pixel(lat, lon)
        return bool(0.0 <= col <= self.width and 0.0 <= row <= self.height)

    def local_frame(self, lat: float, lon: float, step_m: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
        """Pixel position of the fix and the 2x2 Jacobian d(col,row)/d(east,north) in px per metre."""
        lons, lats, _ = self._geod.fwd([lon, lon], [lat, lat], [90.0, 0.0], [step_m, step_m])
        col, row = self.to_pixel([lat, *lats], [lon, *lons])
        origin = np.array([col[0], row[0]])
        jac = np.array([[col[1] - col[0], col[2] - col[0]],
                        [row[1] - row[0], row[2] - row[0]]]) / step_m
        return origin, jac

    def metres_per_pixel(self) -> float:
        """Ground size of one pixel at the image centre (mean of both axes)."""
        lat, lon = self.to_latlon(self.width / 2, self.height / 2)
        _, jac = self.local_frame(float(lat), float(lon))
        return float(1.0 / math.sqrt(abs(np.linalg.det(jac))))

    def downsampled(self, factor: int) -> BaseImage:
        """The image averaged down by an integer factor, so crops at coarser resolution
        do not alias (warpAffine only interpolates, it does not low-pass)."""
        import cv2
        from affine import Affine

        if factor <= 1:
            return self
        w, h = self.width // factor, self.height // factor
        small = cv2.resize(self.rgb[: h * factor, : w * factor], (w, h), interpolation=cv2.INTER_AREA)
        return BaseImage(small, self.transform * Affine.scale(factor), self.crs, self.path)

    def crop(self, lat: float, lon: float, ground_m: float, size_px: int,
             heading_deg: float | None = None) -> np.ndarray | None:
        """A size_px x size_px RGB crop covering ground_m x ground_m centred on the fix.

        North-up when heading_deg is None; otherwise the heading points up. Returns None
        when any part of the crop falls outside the image.
        """
        import cv2

        origin, jac = self.local_frame(lat, lon)
        m = ground_m / size_px  # metres per output pixel
        h = math.radians(heading_deg or 0.0)
        # Output pixel (u right, v down) -> (east, north) metres around the fix:
        # "up" is the heading, "right" is 90 degrees clockwise of it.
        right = np.array([math.cos(h), -math.sin(h)])
        up = np.array([math.sin(h), math.cos(h)])
        c = size_px / 2.0  # centre of the crop in continuous pixel coordinates
        a = jac @ np.column_stack([right * m, -up * m])  # d(col,row)/d(u,v)
        # Continuous coordinates: pixel centres at +0.5; cv2 addresses pixel centres at 0.
        offset = origin - a @ np.array([c - 0.5, c - 0.5]) - 0.5
        corners = np.array([[0, 0], [size_px, 0], [0, size_px], [size_px, size_px]], float) - 0.5
        src = corners @ a.T + offset
        if src.min() < -0.5 or src[:, 0].max() > self.width - 0.5 or src[:, 1].max() > self.height - 0.5:
            return None
        matrix = np.hstack([a, offset[:, None]])
        return cv2.warpAffine(self.rgb, matrix, (size_px, size_px),
                              flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                              borderMode=cv2.BORDER_REPLICATE)


def _apply(t, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Apply an affine.Affine to arrays (spelled out: the operator changed across versions)."""
    return t.a * u + t.b * v + t.c, t.d * u + t.e * v + t.f


def region_dem(region_dir: str | Path) -> Path | None:
    """The region folder's DEM (dem.tif), when it has one."""
    for ext in GEOTIFF_EXTENSIONS:
        path = Path(region_dir) / f"{DEM_STEM}{ext}"
        if path.is_file():
            return path
    return None


def load_base_image(region_dir: str | Path) -> BaseImage:
    """Find and open the base image of a region folder (see docs/data-format.md)."""
    region_dir = Path(region_dir)
    if not region_dir.is_dir():
        raise DataFormatError(region_dir, "region folder does not exist")
    files = sorted(p for p in region_dir.iterdir() if p.suffix.lower() in GEOTIFF_EXTENSIONS + PLAIN_EXTENSIONS
                   and p.stem.lower() != DEM_STEM)
    tiffs = [p for p in files if p.suffix.lower() in GEOTIFF_EXTENSIONS]
    if tiffs:
        if len(tiffs) > 1:
            raise DataFormatError(region_dir, f"more than one GeoTIFF: {', '.join(p.name for p in tiffs)}")
        return _load_geotiff(tiffs[0])
    if files:
        if len(files) > 1:
            raise DataFormatError(region_dir, f"more than one base image: {', '.join(p.name for p in files)}")
        return _load_plain(files[0], region_dir / "bounds.json")
    raise DataFormatError(region_dir, "no base image (GeoTIFF, or PNG/JPEG with bounds.json)")


def _to_rgb(bands: np.ndarray, path: Path) -> np.ndarray:
    """(bands, H, W) -> (H, W, 3) uint8. Grey is replicated; alpha is dropped."""
    if bands.shape[0] in (1, 2):
        bands = np.repeat(bands[:1], 3, axis=0)
    elif bands.shape[0] >= 3:
        bands = bands[:3]
    else:
        raise DataFormatError(path, f"unsupported band count {bands.shape[0]}")
    if bands.dtype != np.uint8:
        # Stretch non-8-bit imagery (e.g. uint16 orthophotos) by its 0.5/99.5 percentiles.
        lo, hi = np.percentile(bands, [0.5, 99.5])
        bands = np.clip((bands.astype(np.float64) - lo) / max(hi - lo, 1e-9) * 255.0, 0, 255).astype(np.uint8)
    return np.moveaxis(bands, 0, -1)


def _load_geotiff(path: Path) -> BaseImage:
    import rasterio
    from rasterio.errors import RasterioIOError

    try:
        with rasterio.open(path) as src:
            if src.crs is None:
                raise DataFormatError(path, "GeoTIFF has no CRS")
            if src.transform.is_identity:
                raise DataFormatError(path, "GeoTIFF has no geotransform")
            rgb = _to_rgb(src.read(), path)
            return BaseImage(rgb, src.transform, src.crs.to_wkt(), path)
    except RasterioIOError as exc:
        raise DataFormatError(path, f"cannot be read by rasterio: {exc}") from exc


def _load_plain(path: Path, bounds_path: Path) -> BaseImage:
    import cv2
    from affine import Affine

    if not bounds_path.is_file():
        raise DataFormatError(bounds_path, f"missing; {path.name} needs a WGS84 bbox "
                                           '{"min_lat", "min_lon", "max_lat", "max_lon"}')
    try:
        b = json.loads(bounds_path.read_text())
        bbox = BBox(*(float(b[k]) for k in ("min_lat", "min_lon", "max_lat", "max_lon")))
    except (ValueError, KeyError, TypeError) as exc:
        raise DataFormatError(bounds_path, f"needs numeric min_lat, min_lon, max_lat, max_lon: {exc}") from None
    if not (bbox.min_lat < bbox.max_lat and bbox.min_lon < bbox.max_lon):
        raise DataFormatError(bounds_path, "min_* must be smaller than max_*")
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise DataFormatError(path, "cannot be decoded as an image")
    h, w = bgr.shape[:2]
    # North-up plate carree: lon linear in columns, lat linear in rows.
    transform = Affine((bbox.max_lon - bbox.min_lon) / w, 0.0, bbox.min_lon,
                       0.0, -(bbox.max_lat - bbox.min_lat) / h, bbox.max_lat)
    return BaseImage(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), transform, "EPSG:4326", path)
