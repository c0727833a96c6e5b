"""Geo-referencing of base images (GeoTIFF in projected CRSs, PNG + bounds.json) and GMP crops."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest

from _data_fixtures import CENTRE, GEOD, make_region, offset
from strm.bundle.errors import DataFormatError
from strm.data.geo import load_base_image

RED = (255, 0, 0)


def test_utm_geotiff_known_coordinates(tmp_path):
    # On its central meridian (15 E for zone 33) UTM easting is exactly 500 000 m and the
    # grid is true north: build an image around lon 15 and check pixel positions by hand.
    from rasterio.transform import from_origin

    from strm.sim.writers import write_geotiff

    region = tmp_path / "utm"
    region.mkdir()
    northing_top = 5_340_000.0
    write_geotiff(region / "base.tif", np.zeros((400, 400, 3), np.uint8),
                  from_origin(499_900.0, northing_top, 0.5, 0.5), "EPSG:32633")
    base = load_base_image(region)
    col, row = base.to_pixel(48.19, 15.0)
    assert float(col) == pytest.approx(200.0, abs=1e-6)  # (500000 - 499900) / 0.5
    # UTM northing of 48.19 N on the central meridian: 0.9996 x meridian arc length.
    _, _, arc = GEOD.inv(15.0, 0.0, 15.0, 48.19)
    assert float(row) == pytest.approx((northing_top - 0.9996 * arc) / 0.5, abs=0.02)
    assert base.metres_per_pixel() == pytest.approx(0.5 / 0.9996, rel=1e-3)


def test_epsg31256_geotiff_metric_and_orientation(tmp_path):
    # MGI / Austria GK East: 100 m on the ground must be 200 px at 0.5 m/px, and a point
    # due north must sit straight "up" up to the meridian convergence (< 0.1 deg here).
    make_region(tmp_path / "gk", crs="EPSG:31256")
    base = load_base_image(tmp_path / "gk")
    assert "31256" in base.crs.to_string()
    lat0, lon0 = CENTRE
    north = offset(lat0, lon0, 0.0, 100.0)
    east = offset(lat0, lon0, 100.0, 0.0)
    c0, r0 = base.to_pixel(lat0, lon0)
    cn, rn = base.to_pixel(*north)
    ce, re = base.to_pixel(*east)
    assert math.hypot(cn - c0, rn - r0) == pytest.approx(200.0, rel=2e-4)
    assert math.hypot(ce - c0, re - r0) == pytest.approx(200.0, rel=2e-4)
    assert math.degrees(math.atan2(cn - c0, r0 - rn)) == pytest.approx(0.0, abs=0.1)
    assert math.degrees(math.atan2(re - r0, ce - c0)) == pytest.approx(0.0, abs=0.1)
    lat, lon = base.to_latlon(c0, r0)
    assert float(lat) == pytest.approx(lat0, abs=1e-7) and float(lon) == pytest.approx(lon0, abs=1e-7)  # ~1 cm
    b = base.bbox()
    assert b.min_lat < lat0 < b.max_lat and b.min_lon < lon0 < b.max_lon


def _marker_centre(gmp: np.ndarray) -> tuple[float, float]:
    m = (gmp[..., 0] > 200) & (gmp[..., 1] < 80) & (gmp[..., 2] < 80)
    assert m.any(), "marker not in crop"
    rows, cols = np.nonzero(m)
    return float(cols.mean()), float(rows.mean())


@pytest.mark.parametrize("crs", ["EPSG:31256", "EPSG:32633"])
def test_crop_centres_marker(tmp_path, crs):
    lat, lon = offset(*CENTRE, 17.3, -11.1)
    make_region(tmp_path / "r", crs=crs, markers=[(lat, lon, RED)])
    base = load_base_image(tmp_path / "r")
    gmp = base.crop(lat, lon, 64.0, 128)
    assert gmp.shape == (128, 128, 3)
    u, v = _marker_centre(gmp)
    assert u == pytest.approx(63.5, abs=1.0) and v == pytest.approx(63.5, abs=1.0)
    # 10 m north of the marker, the marker is 20 px below the centre (north-up) ...
    fix = offset(lat, lon, 0.0, 10.0)
    u, v = _marker_centre(base.crop(*fix, 64.0, 128))
    assert u == pytest.approx(63.5, abs=1.0) and v == pytest.approx(83.5, abs=1.0)
    # ... and heading east (east is up), north is to the left, so the marker is right.
    u, v = _marker_centre(base.crop(*fix, 64.0, 128, heading_deg=90.0))
    assert u == pytest.approx(83.5, abs=1.0) and v == pytest.approx(63.5, abs=1.0)


def test_crop_leaving_the_image_is_none(tmp_path):
    make_region(tmp_path / "r", size_m=100.0)
    base = load_base_image(tmp_path / "r")
    assert base.crop(*offset(*CENTRE, 40.0, 0.0), 64.0, 128) is None
    assert base.crop(*offset(*CENTRE, 10.0, 0.0), 64.0, 128) is not None


def test_png_with_bounds_json(tmp_path):
    region = tmp_path / "png"
    region.mkdir()
    img = np.zeros((200, 300, 3), np.uint8)
    img[99:102, 149:152] = (0, 0, 255)  # BGR red at the centre
    cv2.imwrite(str(region / "map.png"), img)
    with pytest.raises(DataFormatError, match="bounds.json"):
        load_base_image(region)
    (region / "bounds.json").write_text(json.dumps({"min_lat": 48.19, "min_lon": 16.36,
                                                    "max_lat": 48.20, "max_lon": 16.38}))
    base = load_base_image(region)
    col, row = base.to_pixel(48.195, 16.37)
    assert float(col) == pytest.approx(150.0) and float(row) == pytest.approx(100.0)
    mpp = base.metres_per_pixel()  # 0.02 deg lon / 300 px at 48.195 N ~ 4.95 m
    gmp = base.crop(48.195, 16.37, 64 * mpp, 64)
    u, v = _marker_centre(gmp)
    assert u == pytest.approx(31.5, abs=1.0) and v == pytest.approx(31.5, abs=1.0)


def test_region_folder_errors(tmp_path):
    with pytest.raises(DataFormatError, match="does not exist"):
        load_base_image(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DataFormatError, match="no base image"):
        load_base_image(tmp_path / "empty")
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "base.tif").write_bytes(b"not a tiff")
    with pytest.raises(DataFormatError) as err:
        load_base_image(tmp_path / "bad")
    assert "base.tif" in str(err.value)
