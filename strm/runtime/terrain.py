"""The ground's heights under a ground map: a bundle's DEM on the ground map's local metres.

Absent, the ground is flat at height 0 (`GroundHeights.flat`), which is what the tracker
assumed before a bundle could carry a DEM.
"""

from __future__ import annotations

import zipfile
from pathlib import Path

import cv2
import numpy as np

from strm.bundle.errors import BundleError
from strm.bundle.manifest import TerrainSpec

__all__ = ["GroundHeights", "MAX_TERRAIN_CELLS"]

MAX_TERRAIN_CELLS = 16_000_000  # 4000 x 4000: a served model's DEM stays small beside its ground map


class GroundHeights:
    def __init__(self, height: np.ndarray | None, spec: TerrainSpec | None):
        if height is None:
            self.height_grid, self.spec = None, None
            self.min_m = self.max_m = 0.0
            return
        if spec is None:
            raise ValueError("terrain heights need their TerrainSpec")
        height = np.asarray(height)
        if height.dtype != np.float32 or height.shape != (spec.height, spec.width):
            raise ValueError(f"terrain must be float32 {(spec.height, spec.width)}, got {height.dtype} {height.shape}")
        if not np.isfinite(height).all():
            raise ValueError("terrain holds NaN or infinite heights")
        self.height_grid, self.spec = height, spec
        self.min_m, self.max_m = float(height.min()), float(height.max())

    @staticmethod
    def flat() -> GroundHeights:
        return GroundHeights(None, None)

    @property
    def is_flat(self) -> bool:
        return self.height_grid is None

    @property
    def relief_m(self) -> float:
        return self.max_m - self.min_m

    @property
    def nbytes(self) -> int:
        return 0 if self.height_grid is None else self.height_grid.nbytes

    def at(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Heights (float32) at local metres, bilinear; the nearest edge's beyond the grid."""
        if self.height_grid is None or self.spec is None:
            return np.zeros(np.shape(x), np.float32)
        s = self.spec
        col = ((np.asarray(x) - s.x0) / s.res_m - 0.5).astype(np.float32)
        row = ((s.y0 - np.asarray(y)) / s.res_m - 0.5).astype(np.float32)
        shape = col.shape
        if col.ndim != 2 or max(shape) >= 32767:  # cv2.remap wants 2-D maps under 32767 a side
            n = col.size
            width = 1024
            rows = -(-n // width)
            c, r = np.zeros(rows * width, np.float32), np.zeros(rows * width, np.float32)
            c[:n], r[:n] = col.ravel(), row.ravel()
            out = cv2.remap(self.height_grid, c.reshape(rows, width), r.reshape(rows, width), cv2.INTER_LINEAR,
                            borderMode=cv2.BORDER_REPLICATE)
            return out.ravel()[:n].reshape(shape)
        return cv2.remap(self.height_grid, col, row, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)

    def at_cells(self, col: np.ndarray, row: np.ndarray) -> np.ndarray:
        """Heights at the grid's own cell coordinates (2-D float32 arrays under 32767 a side, OpenCV's
        integer centres), bilinear; the nearest edge's beyond the grid."""
        if self.height_grid is None:
            return np.zeros(np.shape(col), np.float32)
        return cv2.remap(self.height_grid, col, row, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)

    # -- the file in a bundle

    def save(self, path: str | Path) -> Path:
        if self.height_grid is None:
            raise ValueError("flat ground has no terrain file")
        path = Path(path)
        with open(path, "wb") as fh:
            np.savez_compressed(fh, height=self.height_grid)
        return path

    @classmethod
    def load(cls, path: str | Path, spec: TerrainSpec) -> GroundHeights:
        """Read a bundle's terrain, refusing anything but the one plain finite array it should hold."""
        path = Path(path)
        if spec.width * spec.height > MAX_TERRAIN_CELLS:
            raise BundleError(f"{path}: {spec.width}x{spec.height} cells, over {MAX_TERRAIN_CELLS}")
        try:
            with zipfile.ZipFile(path) as zf:
                inflated = sum(info.file_size for info in zf.infolist())
            if inflated > 4 * spec.width * spec.height + 4096:
                raise BundleError(f"{path}: inflates to {inflated} bytes, more than its {spec.width}x{spec.height} grid")
            with np.load(path, allow_pickle=False) as npz:
                if set(npz.files) != {"height"}:
                    raise BundleError(f"{path}: expected one array 'height', found {sorted(npz.files)}")
                height = npz["height"]
        except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
            raise BundleError(f"{path}: not a readable terrain: {exc}") from exc
        try:
            return cls(height, spec)
        except ValueError as exc:
            raise BundleError(f"{path}: {exc}") from exc
