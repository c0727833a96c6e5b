"""An optional satellite preview in a bundle: `preview.png`, the region box seen from above.

The operator page draws each registered region over its own imagery. A bundle may carry
`preview.png`: an RGB image covering exactly the manifest's `region_bbox`, north up, columns
linear in longitude and rows linear in latitude (at a region's scale the difference from the
base image's projection is far below a pixel). It is an ordinary listed file of the manifest,
so the upload checks its sha256 like any other; bundles without one are served as before
(the page then draws the bare box). The service hands it out at `GET /v1/models/{ref}/preview.png`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from strm.bundle.manifest import read_manifest, sha256_file, write_manifest

PREVIEW_NAME = "preview.png"


def render_region_preview(region_dir: str | Path, bbox, max_px: int = 512) -> np.ndarray:
    """Resample the region folder's base image onto the bbox (min_lat, min_lon, max_lat, max_lon) grid."""
    import cv2

    from strm.data.geo import load_base_image

    base = load_base_image(region_dir)
    min_lat, min_lon, max_lat, max_lon = bbox
    aspect = (max_lon - min_lon) * np.cos(np.radians(0.5 * (min_lat + max_lat))) / (max_lat - min_lat)
    w, h = (max_px, max(1, round(max_px / aspect))) if aspect >= 1 else (max(1, round(max_px * aspect)), max_px)
    lon = np.linspace(min_lon, max_lon, w)
    lat = np.linspace(max_lat, min_lat, h)
    lon_g, lat_g = np.meshgrid(lon, lat)
    col, row = base.to_pixel(lat_g.ravel(), lon_g.ravel())
    map_x = np.asarray(col, np.float32).reshape(h, w)
    map_y = np.asarray(row, np.float32).reshape(h, w)
    return cv2.remap(base.rgb, map_x, map_y, cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_CONSTANT, borderValue=(0, 0, 0))


def add_preview(bundle_dir: str | Path, rgb: np.ndarray) -> Path:
    """Write `preview.png` into a bundle directory and list it in the manifest's files."""
    import cv2

    bundle_dir = Path(bundle_dir)
    path = bundle_dir / PREVIEW_NAME
    rgb = np.ascontiguousarray(rgb, dtype=np.uint8)
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"a preview is an HxWx3 RGB image, got {rgb.shape}")
    if not cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
        raise OSError(f"cannot write {path}")
    manifest = read_manifest(bundle_dir)
    write_manifest(bundle_dir, manifest.model_copy(update={"files": {**manifest.files, PREVIEW_NAME: sha256_file(path)}}))
    return path
