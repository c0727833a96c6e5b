"""`strm simulate --ortho`: a world from a real orthophoto (a crop of Autzen, in feet), end to
end through the raw formats and `strm dataset build`."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from strm_cli.main import main as cli
from strm.data.dataset import open_dataset
from strm.data.drive import load_drive
from strm.data.geo import load_base_image
from strm.manifest import CameraModel
from strm.runtime.camera import CameraGeometry
from strm.sim.aerial import AerialDay, AerialRenderer
from strm.sim.ortho_region import load_ortho
from tracker_fixtures import FIXTURE, simulate_crop_world


@pytest.fixture(scope="module")
def ortho_world(tmp_path_factory):
    root = tmp_path_factory.mktemp("ortho")
    return simulate_crop_world(root / "world", 2, 3, 40, 120, 30, "--credit", "PDAL contributors, PDAL/data (CC BY 4.0)")


def test_writes_the_documented_raw_formats_and_the_camera(ortho_world):
    d0, d1 = ortho_world / "drives" / "drive_000", ortho_world / "drives" / "drive_001"
    assert {p.name for p in d0.iterdir()} == {"video.avi", "frames.csv", "rtk.csv", "phone.csv", "camera.json"}
    assert {p.name for p in d1.iterdir()} == {"video.avi", "frames.csv", "rtk.nmea", "phone.gpx", "camera.json"}
    cams = [CameraModel.model_validate_json((d / "camera.json").read_text()) for d in (d0, d1)]
    assert all(c.width == c.height == 64 and c.height_m == 25.0 and 35 <= c.pitch_deg <= 45 for c in cams)
    assert cams[0].pitch_deg != cams[1].pitch_deg  # each day its own mount pitch
    meta = json.loads((ortho_world / "world.json").read_text())
    assert meta["source"] == "ortho" and meta["route_graph"]["edges"]
    from strm.report import region_credit

    assert region_credit(ortho_world / "region") == "PDAL contributors, PDAL/data (CC BY 4.0)"
    assert meta["metres_per_pixel"] == pytest.approx(0.3048, rel=1e-3)  # one foot, not one metre


def test_tracks_are_in_metres_inside_the_driven_square(ortho_world):
    drive = load_drive(ortho_world / "drives" / "drive_000")
    from pyproj import Geod

    _, _, step = Geod(ellps="WGS84").inv(drive.rtk.lon[:-1], drive.rtk.lat[:-1], drive.rtk.lon[1:], drive.rtk.lat[1:])
    dt = np.diff(drive.rtk.t)
    good = (drive.rtk.h_acc[:-1] < 1) & (drive.rtk.h_acc[1:] < 1) & (dt < 0.3)
    # 4 m/s +- 15 %: a reader that took the CRS's feet for metres would be off by 3.28x.
    assert 3.0 < np.median(step[good] / dt[good]) < 5.0
    base = load_base_image(ortho_world / "region")
    assert base.crs.to_epsg() == 2994  # the orthophoto's own CRS
    assert all(base.contains(la, lo) for la, lo in zip(drive.rtk.lat[::25], drive.rtk.lon[::25]))
    assert drive.camera is not None and drive.camera.pitch_deg > 30


def test_a_camera_looking_straight_down_sees_the_base_image_at_the_rtk_fix():
    region = load_ortho(FIXTURE, None, 120.0, 100.0)
    day = AerialDay.random(np.random.default_rng(0))
    plain = dataclasses.replace(day, gain=1.0, gamma=1.0, tint=np.ones(3), saturation=1.0, vegetation=np.ones(3),
                                cloud_cover=0.0, noise_sigma=0.0, blur_sigma_px=0.0, visibility_m=1e9)
    camera = CameraModel(width=128, height=128, hfov_deg=90, height_m=25.0, pitch_deg=90.0)
    renderer = AerialRenderer(region.rgb, region.res_m, region.top_left_m, camera, plain, None, np.random.default_rng(0))
    from strm.data.geo import BaseImage
    from affine import Affine

    base = BaseImage(region.rgb, Affine.from_gdal(*region.transform), region.crs_wkt, FIXTURE)
    for x, y in [(30.0, 40.0), (90.0, 70.0)]:
        # Heading up = true north: the crop below is north-up.
        img = renderer.render(x, y, -region.convergence_deg, 90.0, 25.0, 0.0).astype(float)
        lat, lon = region.to_latlon(x, y)
        crop = base.crop(float(lat), float(lon), 50.0, 128).astype(float)  # 25 m up, 90 degrees: 50 m across
        inner = (slice(8, -8), slice(8, -8))
        err = np.abs(img[inner] - crop[inner]).mean()
        shifted = np.abs(img[inner] - np.roll(crop, 3, axis=1)[inner]).mean()
        assert err < 6.0 and shifted > err + 2.0  # aligned to about a pixel (0.4 m), and a 3-pixel shift is worse


def test_the_camera_geometry_round_trips():
    camera = CameraModel(width=64, height=48, hfov_deg=80, cy_frac=0.5, height_m=20.0, pitch_deg=38.0)
    geo = CameraGeometry(camera)
    u, v = np.meshgrid(np.arange(0.5, 64, 7), np.arange(geo.horizon_v() + 2, 48, 5))
    right, forward, valid = geo.ground_offsets(u.ravel(), v.ravel())
    assert valid.all() and (forward > 0).all()
    heading = 57.0
    h = math.radians(heading)
    gx = 100 + right * math.cos(h) + forward * math.sin(h)
    gy = 200 - right * math.sin(h) + forward * math.cos(h)
    uv, depth = geo.project(np.column_stack([gx, gy, np.zeros_like(gx)]), 100.0, 200.0, heading)
    assert (depth > 0).all()
    assert uv == pytest.approx(np.column_stack([u.ravel(), v.ravel()]), abs=1e-6)
    H = geo.plane_to_image(100.0, 200.0, heading)
    p = np.column_stack([gx, gy, np.ones_like(gx)]) @ H.T
    assert p[:, :2] / p[:, 2:] == pytest.approx(uv, abs=1e-6)
    # Above the horizon no ray meets the ground.
    assert not geo.ground_offsets(np.array([32.0]), np.array([geo.horizon_v() - 1]))[2].any()


def test_dataset_build_keeps_the_drives_camera(ortho_world, tmp_path):
    out = tmp_path / "ds.h5"
    drives = sorted(str(p) for p in (ortho_world / "drives").iterdir())
    assert cli(["dataset", "build", str(ortho_world / "region"), *drives, "--out", str(out),
                "--fpp-size", "64", "--gmp-size", "64", "--quiet"]) == 0
    with open_dataset(out) as ds:
        cam = ds.info.camera
        pitches = [load_drive(d).camera.pitch_deg for d in drives]
        assert cam.pitch_range_deg == (min(pitches), max(pitches))
        assert cam.width == 64 and ds.info.region_dir == str((ortho_world / "region").resolve())


def test_bad_ortho_input_gets_a_clear_error(tmp_path):
    not_geo = tmp_path / "plain.tif"
    import rasterio

    with rasterio.open(not_geo, "w", driver="GTiff", width=8, height=8, count=3, dtype="uint8") as dst:
        dst.write(np.zeros((3, 8, 8), np.uint8))
    with pytest.raises(SystemExit, match="needs a CRS and a geotransform"):
        cli(["simulate", str(tmp_path / "w"), "--ortho", str(not_geo), "--quiet"])
    with pytest.raises(SystemExit, match="does not fit on the image"):
        cli(["simulate", str(tmp_path / "w"), "--ortho", str(FIXTURE), "--extent-m", "5000", "--quiet"])
    route = tmp_path / "route.geojson"
    route.write_text(json.dumps({"type": "FeatureCollection", "features": []}))
    with pytest.raises(SystemExit, match="no LineString"):
        cli(["simulate", str(tmp_path / "w"), "--ortho", str(FIXTURE), "--extent-m", "100", "--route", str(route),
             "--quiet"])


def test_a_geojson_route_is_flown(tmp_path):
    region = load_ortho(FIXTURE, None, 120.0, 100.0)
    lat, lon = region.to_latlon(np.array([20.0, 100.0, 100.0]), np.array([20.0, 20.0, 100.0]))
    route = tmp_path / "route.geojson"
    route.write_text(json.dumps({"type": "Feature", "properties": {},
                                 "geometry": {"type": "LineString", "coordinates": [[lo, la] for la, lo in zip(lat, lon)]}}))
    world = tmp_path / "w"
    assert cli(["simulate", str(world), "--ortho", str(FIXTURE), "--extent-m", "120", "--route", str(route),
                "--drives", "1", "--duration-s", "20", "--fps", "2", "--size", "32", "--no-traffic", "--quiet"]) == 0
    drive = load_drive(world / "drives" / "drive_000")
    x, y = region.from_latlon(drive.rtk.lat, drive.rtk.lon)
    good = drive.rtk.h_acc < 1
    # On the L-shaped line (within the day's lateral offset): either on y = 20 or on x = 100.
    off = np.minimum(np.abs(y[good] - 20.0) + np.maximum(0, x[good] - 100.0), np.abs(x[good] - 100.0) + np.maximum(0, 20.0 - y[good]))
    assert np.median(off) < 8.0
