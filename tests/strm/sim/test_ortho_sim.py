"""`strm simulate --ortho`: a world from a real orthophoto (a crop of Autzen, in feet), end to
end through the raw formats and `strm dataset build`; the simulator's own camera and terrain,
and what a real flight adds (--real-flight)."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from strm.bundle.manifest import CameraModel
from strm.data.dataset import open_dataset
from strm.data.drive import load_drive
from strm.data.geo import load_base_image
from strm.sim.aerial import AerialDay, AerialRenderer
from strm.sim.ortho_region import load_ortho
from strm.sim.raycast import Lens, Terrain, attitude, cast
from strm_cli.main import main as cli
from tracker_fixtures import FIXTURE, simulate_crop_world

pytestmark = pytest.mark.slow  # a simulated world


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
    from strm.evaluation.report import region_credit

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
    renderer = AerialRenderer(region.rgb, region.res_m, region.top_left_m, Lens.from_fov(128, 128, 90.0), plain, None,
                              np.random.default_rng(0))
    from affine import Affine

    from strm.data.geo import BaseImage

    base = BaseImage(region.rgb, Affine.from_gdal(*region.transform), region.crs_wkt, FIXTURE)
    for x, y in [(30.0, 40.0), (90.0, 70.0)]:
        # Heading up = true north: the crop below is north-up.
        img = renderer.render(x, y, 25.0, -region.convergence_deg, 90.0, 0.0, 0.0).astype(float)
        lat, lon = region.to_latlon(x, y)
        crop = base.crop(float(lat), float(lon), 50.0, 128).astype(float)  # 25 m up, 90 degrees: 50 m across
        inner = (slice(8, -8), slice(8, -8))
        err = np.abs(img[inner] - crop[inner]).mean()
        shifted = np.abs(img[inner] - np.roll(crop, 3, axis=1)[inner]).mean()
        assert err < 6.0 and shifted > err + 2.0  # aligned to about a pixel (0.4 m), and a 3-pixel shift is worse


def test_the_simulators_camera_and_the_trackers_agree_though_written_apart():
    """strm.sim.raycast (Newton's method, scipy's Euler angles) and strm.runtime.camera (OpenCV's
    undistortPoints and projectPoints, rotations by hand) are two implementations of one camera:
    the same lens gives the same rays, the same attitude the same rotation, and a ray cast against
    the terrain projects back to the pixel it left from."""
    from strm.runtime.camera import CameraGeometry, rotations

    k = dict(k1=-0.12, k2=0.03, p1=0.0005, p2=-0.0005, k3=0.001)
    camera = CameraModel(width=64, height=48, hfov_deg=80, cy_frac=0.5, height_m=20.0, pitch_deg=38.0, **k)
    lens = Lens.from_fov(64, 48, 80, **k)
    geo = CameraGeometry(camera)
    u, v = np.meshgrid(np.arange(0.5, 64, 7), np.arange(0.5, 48, 5))
    assert geo.rays(u.ravel(), v.ravel()) == pytest.approx(lens.rays(u, v).reshape(-1, 3), abs=1e-9)
    for yaw, pitch, roll in [(57.0, 38.0, 0.0), (301.0, 20.0, -4.0), (12.0, 89.0, 7.5)]:
        assert rotations(yaw, pitch, roll) == pytest.approx(attitude(yaw, pitch, roll), abs=1e-12)
    terrain = Terrain(np.add.outer(np.linspace(0, 6, 40), np.linspace(0, 3, 40)), -50.0, 250.0, 5.0)
    origin = np.array([100.0, 200.0, 30.0])
    rays = lens.rays(u, v).reshape(-1, 3) @ attitude(57.0, 38.0, 2.0).T
    ground, hit = cast(terrain, origin, rays)
    assert hit.all()
    assert ground[:, 2] == pytest.approx(terrain.height(ground[:, 0], ground[:, 1]), abs=0.02)
    uv, depth = geo.project(ground, *origin, 57.0, 38.0, 2.0)
    assert (depth > 0).all()
    assert uv == pytest.approx(np.column_stack([u.ravel(), v.ravel()]), abs=0.02)


@pytest.mark.e2e  # a fresh interpreter
def test_the_simulator_never_imports_the_trackers_camera():
    """A world rendered through the tracker's own camera code agrees with the tracker by
    construction: no module of strm.sim imports strm.runtime.camera (or the tracker), and importing
    the whole simulator does not load it."""
    import ast
    import subprocess
    import sys
    from pathlib import Path

    import strm.sim

    banned = ("strm.runtime.camera", "strm.runtime.tracker")
    for path in Path(strm.sim.__file__).parent.glob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module:
                names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
            elif isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            else:
                continue
            assert not any(n.startswith(b) for n in names for b in banned), f"{path.name} imports {names}"
    code = ("import sys, strm.sim.ortho, strm.sim.aerial, strm.sim.raycast, strm.sim.terrain, strm.sim.another_year; "
            f"print(sorted(m for m in sys.modules if m in {banned!r}))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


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


def test_a_real_flight_adds_terrain_altitude_error_lens_mount_speed_and_another_map(tmp_path):
    """--real-flight: the map is another year's survey (another CRS and resolution, shifted about a
    metre, not the render source), a DEM comes in a third CRS, camera.json carries the lens and
    states errors that hold what was flown, and the speed is the drive's own."""
    import rasterio
    from pyproj import Geod

    world = tmp_path / "w"
    assert cli(["simulate", str(world), "--ortho", str(FIXTURE), "--extent-m", "120", "--drives", "2",
                "--duration-s", "30", "--fps", "2", "--size", "64", "--real-flight", "--speed-mps", "12,20",
                "--quiet"]) == 0
    with rasterio.open(world / "region" / "base.tif") as m, rasterio.open(world / "truth" / "source.tif") as src:
        assert m.crs.to_epsg() == 32610 and src.crs.to_epsg() == 2994  # the survey's UTM, the source's feet
        assert 0.4 <= m.res[0] <= 0.6
    with rasterio.open(world / "region" / "dem.tif") as dem:
        assert dem.crs.to_epsg() == 32610 and dem.res == (1.0, 1.0)
        heights = dem.read(1, masked=True)
        assert 6.0 < float(heights.max() - heights.min()) < 10.0
    meta = json.loads((world / "world.json").read_text())
    assert 0.99 < math.hypot(*meta["map"]["shift_m"]) < 1.01
    base = load_base_image(world / "region")  # the DEM beside the map is not taken for a second image
    assert base.crs.to_epsg() == 32610
    for d, truth in zip(sorted((world / "drives").iterdir()), meta["drives"]):
        cam = load_drive(d).camera
        assert cam.distortion == pytest.approx((-0.12, 0.03, 0.0005, -0.0005, 0.0))
        lo, hi = truth["truth"]["height_above_ground_m"]
        assert cam.height_m - cam.height_error_m <= lo <= hi <= cam.height_m + cam.height_error_m
        assert abs(truth["truth"]["mount_roll_deg"]) <= 3.0 <= cam.attitude_error_deg
        assert abs(truth["truth"]["mount_yaw_deg"]) <= 15.0 <= cam.yaw_offset_error_deg
        assert 12.0 <= truth["truth"]["cruise_mps"] <= 20.0
        drive = load_drive(d)
        good = drive.rtk.h_acc < 1
        _, _, step = Geod(ellps="WGS84").inv(drive.rtk.lon[good][:-1], drive.rtk.lat[good][:-1],
                                             drive.rtk.lon[good][1:], drive.rtk.lat[good][1:])
        assert np.max(step / np.diff(drive.rtk.t[good])) < 25.0  # slowed for the turns, never over the cap
