"""The ground map: a region's own satellite image on a local metric grid, for registering
camera frames against it.

The image is grey, north-up, on pyproj's azimuthal equidistant projection about the
region's centre (the same local frame as the latent map's `LocalMetres`), `res_m` metres per
pixel. The runtime keeps it local-contrast normalised (each pixel minus its neighbourhood
mean, over the neighbourhood's spread), which takes out what changes from day to day and
between the satellite and the camera: overall light, colour, soft shadows.
"""

from __future__ import annotations

import zipfile
from pathlib import Path

import cv2
import numpy as np

from strm.bundle.errors import BundleError
from strm.bundle.manifest import GroundMapSpec
from strm.runtime.latent_map import LocalMetres

COARSE_FACTOR = 2.5  # level 1 of the map and the frame: this many times the level-0 neighbourhood
MAX_GROUND_MAP_PIXELS = 64_000_000  # 8000 x 8000: refuses a map that would not fit a served model's memory


def local_contrast(image: np.ndarray, sigma_px: float, floor: float = 4.0) -> np.ndarray:
    """(H, W) float32: (image - local mean) / (local std + floor), Gaussian neighbourhoods of sigma_px.

    `floor` (in grey levels) keeps flat areas from being blown up into noise."""
    img = np.asarray(image, np.float32)
    mean = cv2.GaussianBlur(img, (0, 0), sigma_px)
    d = img - mean
    spread = np.sqrt(cv2.GaussianBlur(d * d, (0, 0), sigma_px))
    return d / (spread + np.float32(floor))


class GroundMap:
    def __init__(self, image: np.ndarray, spec: GroundMapSpec):
        image = np.asarray(image)
        if image.dtype != np.uint8 or image.shape != (spec.height, spec.width):
            raise ValueError(f"a ground map image must be uint8 {(spec.height, spec.width)}, got {image.dtype} {image.shape}")
        self.image = image
        self.spec = spec
        self.local = LocalMetres(spec.centre_lat, spec.centre_lon)
        sigma_px = spec.lcn_sigma_m / spec.res_m
        # Level 0 for registration; level 1, blurred by COARSE_FACTOR, has a correlation peak as
        # many times wider, for searching a wide area on a coarse grid before refining at level 0.
        coarse = cv2.GaussianBlur(image.astype(np.float32), (0, 0), sigma_px * (COARSE_FACTOR - 1))
        self.levels = (local_contrast(image, sigma_px), local_contrast(coarse, sigma_px * COARSE_FACTOR))

        self._search: dict[float, tuple[np.ndarray, float, float]] = {}

    @property
    def nbytes(self) -> int:
        return self.image.nbytes + sum(level.nbytes for level in self.levels) + sum(
            level.nbytes for level, _, _ in self._search.values())

    def search_level(self, res_m: float) -> tuple[np.ndarray, float, float, float]:
        """The map on a coarse grid for the tracker's global search: (image, x0, y0, res), local-contrast
        normalised over the coarse level's neighbourhood; its cells are an integer number of map pixels."""
        s = self.spec
        factor = max(1, int(round(res_m / s.res_m)))
        if factor not in self._search:
            h, w = (self.image.shape[0] // factor) * factor, (self.image.shape[1] // factor) * factor
            small = cv2.resize(self.image[:h, :w].astype(np.float32), (w // factor, h // factor),
                               interpolation=cv2.INTER_AREA)
            sigma = s.lcn_sigma_m * COARSE_FACTOR / (factor * s.res_m)
            self._search[factor] = (local_contrast(small, sigma), s.x0, s.y0)
        image, x0, y0 = self._search[factor]
        return image, x0, y0, factor * s.res_m

    def sample(self, x: np.ndarray, y: np.ndarray, level: int = 0) -> np.ndarray:
        """Normalised values at local metres (x east, y north), bilinear; 0 off the map."""
        s = self.spec
        col = ((np.asarray(x) - s.x0) / s.res_m - 0.5).astype(np.float32)
        row = ((s.y0 - np.asarray(y)) / s.res_m - 0.5).astype(np.float32)
        return cv2.remap(self.levels[level], col, row, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)

    def contains(self, x: float, y: float, margin_m: float = 0.0) -> bool:
        s = self.spec
        return (s.x0 + margin_m <= x <= s.x0 + s.width * s.res_m - margin_m
                and s.y0 - s.height * s.res_m + margin_m <= y <= s.y0 - margin_m)

    # -- the file in a bundle

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        with open(path, "wb") as fh:
            np.savez_compressed(fh, image=self.image)
        return path

    @classmethod
    def load(cls, path: str | Path, spec: GroundMapSpec) -> GroundMap:
        """Read a bundle's ground map, refusing anything but the one plain array it should hold."""
        path = Path(path)
        if spec.width * spec.height > MAX_GROUND_MAP_PIXELS:
            raise BundleError(f"{path}: {spec.width}x{spec.height} pixels, over {MAX_GROUND_MAP_PIXELS}")
        try:
            with zipfile.ZipFile(path) as zf:
                inflated = sum(info.file_size for info in zf.infolist())
            if inflated > spec.width * spec.height + 4096:
                raise BundleError(f"{path}: inflates to {inflated} bytes, more than its {spec.width}x{spec.height} image")
            with np.load(path, allow_pickle=False) as npz:
                if set(npz.files) != {"image"}:
                    raise BundleError(f"{path}: expected one array 'image', found {sorted(npz.files)}")
                image = npz["image"]
        except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
            raise BundleError(f"{path}: not a readable ground map: {exc}") from exc
        try:
            return cls(image, spec)
        except ValueError as exc:
            raise BundleError(f"{path}: {exc}") from exc
