"""A DEM for the tracker: any CRS in, the ground map's local metres out, holes filled, bad files refused."""

from __future__ import annotations

import io

import numpy as np
import pytest

from strm.bundle.errors import BundleError, DataFormatError
from strm.bundle.manifest import TerrainSpec
from strm.export.tracker_builder import build_ground_map, build_terrain
from strm.runtime.terrain import GroundHeights
from strm.sim.ortho import write_region
from strm.sim.ortho_region import load_ortho
from strm.sim.terrain import procedural_terrain, write_dem
from tracker_fixtures import FIXTURE


@pytest.fixture(scope="module")
def region_and_map(tmp_path_factory):
    root = tmp_path_factory.mktemp("terrain")
    region = load_ortho(FIXTURE, None, 120.0, 80.0)
    write_region(region, 60.0, root)
    return root, region, build_ground_map(root)


def test_a_dem_in_another_crs_gives_the_heights_where_the_map_says(region_and_map):
    root, region, ground_map = region_and_map
    truth = procedural_terrain(region, 12.0, np.random.default_rng(3))
    dem = write_dem(root / "dem.tif", truth, region, res_m=1.0, noise_m=0.0, rng=np.random.default_rng(0))
    import rasterio

    with rasterio.open(dem) as src:
        assert src.crs.to_epsg() == 32610  # UTM: neither the orthophoto's feet nor the tracker's local grid
    heights = build_terrain(dem, ground_map.spec)
    assert heights.spec.min_m < heights.spec.max_m and "EPSG:32610" in heights.spec.source
    rng = np.random.default_rng(1)
    x, y = rng.uniform(10, 110, 50), rng.uniform(10, 110, 50)  # the simulator's local metres
    lat, lon = region.to_latlon(x, y)
    local = ground_map.local.to_xy(np.asarray(lat), np.asarray(lon))
    got = heights.at(local[:, 0].astype(np.float32)[None], local[:, 1].astype(np.float32)[None])[0]
    assert got == pytest.approx(truth.height(x, y), abs=0.15)


def test_holes_are_filled_and_a_dem_elsewhere_is_refused(region_and_map, tmp_path):
    import rasterio
    from affine import Affine

    root, region, ground_map = region_and_map
    lat, lon = region.to_latlon(60.0, 60.0)
    from pyproj import Transformer

    e, n = Transformer.from_crs("EPSG:4326", "EPSG:32610", always_xy=True).transform(float(lon), float(lat))
    z = np.full((300, 300), 40.0, np.float32)
    z[100:140, 100:140] = -9999.0  # a hole in the survey
    holed = tmp_path / "holed.tif"
    with rasterio.open(holed, "w", driver="GTiff", width=300, height=300, count=1, dtype="float32", crs="EPSG:32610",
                       transform=Affine(1.0, 0, e - 150, 0, -1.0, n + 150), nodata=-9999.0) as dst:
        dst.write(z, 1)
    heights = build_terrain(holed, ground_map.spec)
    assert np.isfinite(heights.height_grid).all() and heights.spec.min_m == heights.spec.max_m == 40.0
    far = tmp_path / "far.tif"
    with rasterio.open(far, "w", driver="GTiff", width=10, height=10, count=1, dtype="float32", crs="EPSG:32610",
                       transform=Affine(1.0, 0, e + 50_000, 0, -1.0, n), nodata=-9999.0) as dst:
        dst.write(np.ones((10, 10), np.float32), 1)
    with pytest.raises(DataFormatError, match="does not cover the ground map"):
        build_terrain(far, ground_map.spec)


def test_a_terrain_file_with_nan_or_extra_arrays_is_refused(tmp_path):
    spec = TerrainSpec(res_m=1.0, x0=0.0, y0=10.0, width=4, height=3, min_m=0.0, max_m=1.0)
    bad = np.zeros((3, 4), np.float32)
    bad[1, 1] = np.nan
    for arrays, message in (({"height": bad}, "NaN"), ({"height": np.zeros((3, 4), np.float32), "x": np.zeros(2)},
                                                      "expected one array")):
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        (tmp_path / "terrain.npz").write_bytes(buf.getvalue())
        with pytest.raises(BundleError, match=message):
            GroundHeights.load(tmp_path / "terrain.npz", spec)
