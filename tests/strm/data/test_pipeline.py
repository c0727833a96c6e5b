"""`strm dataset build` on hand-made drives: layout, sync, and clear errors on bad input."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest
from pyproj import Geod

from _data_fixtures import CENTRE, T0, make_drive, make_region, offset, straight_track
from strm.bundle.errors import DataFormatError
from strm.data.dataset import open_dataset
from strm.data.drive import load_drive
from strm.data.pipeline import DROP_H_ACC, BuildConfig, build_dataset

CFG = BuildConfig(fpp_size=(32, 32), gmp_size_px=64, gmp_ground_m=32.0, progress=False)


@pytest.fixture
def region(tmp_path):
    make_region(tmp_path / "region", crs="EPSG:31256")
    return tmp_path / "region"


def test_build_layout_sync_and_filter(tmp_path, region):
    a = make_drive(tmp_path / "a", rtk="csv", phone="csv", bad=(10.0, 14.0))
    b = make_drive(tmp_path / "b", rtk="nmea", phone="gpx", t0=T0 + 86400)
    out = tmp_path / "ds.h5"
    summary = build_dataset(region, [a, b], out, CFG)
    assert out.exists() and not (tmp_path / "ds.h5.partial").exists()
    da, db = summary.drives
    assert da.dropped[DROP_H_ACC] >= 4 and db.dropped[DROP_H_ACC] == 0
    with open_dataset(out) as ds:
        assert ds.drives == ("a", "b") and len(ds) == summary.frames == da.kept + db.kept
        assert ds.fpp(np.arange(3)).shape == (3, 32, 32, 3) and ds.gmp([0]).shape == (1, 64, 64, 3)
        assert ds.info.gmp_m_per_px == 0.5 and ds.info.sample_interval_s == 1.0
        assert ds.info.gmp_orientation == "north-up" and ds.info.fpp_size == (32, 32)
        b_ = ds.info.region_bbox
        assert b_.min_lat < CENTRE[0] < b_.max_lat and list(ds.info.norm_bbox) == list(b_)
        assert (ds.h_acc <= 5.0).all()
        # Positions are the RTK track interpolated at each frame's own time.
        t0 = np.where(ds.drive == 0, T0, T0 + 86400)
        lat, lon = straight_track(ds.t - t0 + T0)
        np.testing.assert_allclose(ds.lat, lat, atol=2e-7)
        np.testing.assert_allclose(ds.lon, lon, atol=3e-7)
        # Frames come from the right video frame: red encodes frame number * 7.
        with h5py.File(out) as f:
            idx = f["frame_index"][:]
        red = ds.fpp(np.arange(len(ds)))[:, :, :, 0].mean(axis=(1, 2))
        np.testing.assert_allclose(red, (idx * 7) % 256, atol=6)
        # Phone: 3 m east of RTK, for both CSV and GPX.
        azimuth, _, dist = Geod(ellps="WGS84").inv(ds.lon, ds.lat, ds.phone_lon, ds.phone_lat)
        east = dist * np.sin(np.radians(azimuth))
        np.testing.assert_allclose(east, 3.0, atol=0.05)
        assert set(ds.drive.tolist()) == {0, 1} and np.all(np.diff(ds.drive) >= 0)
        # Frames of a drive are 1 s apart (every second frame of a 2 fps video).
        t_a = ds.t[ds.indices_of_drive("a")]
        assert np.all(np.abs(np.diff(t_a)[np.diff(t_a) < 1.5] - 1.0) < 0.01)


def test_missing_and_corrupt_video(tmp_path, region):
    d = make_drive(tmp_path / "d")
    (d / "video.avi").unlink()
    with pytest.raises(DataFormatError, match="no video file"):
        build_dataset(region, [d], tmp_path / "x.h5", CFG)
    (d / "video.avi").write_bytes(b"\x00garbage" * 100)
    with pytest.raises(DataFormatError) as err:
        build_dataset(region, [d], tmp_path / "x.h5", CFG)
    assert "video.avi" in str(err.value)
    assert not (tmp_path / "x.h5").exists() and not (tmp_path / "x.h5.partial").exists()


def test_no_time_overlap(tmp_path, region):
    d = make_drive(tmp_path / "d")
    other = make_drive(tmp_path / "other", t0=T0 + 3600)
    (d / "rtk.csv").write_text((other / "rtk.csv").read_text())
    with pytest.raises(DataFormatError, match="no time overlap") as err:
        load_drive(d)
    assert "rtk.csv" in str(err.value)


def test_malformed_rtk_row_names_line(tmp_path, region):
    d = make_drive(tmp_path / "d")
    lines = (d / "rtk.csv").read_text().splitlines()
    lines[6] = lines[6].replace(",", ";", 1)
    (d / "rtk.csv").write_text("\n".join(lines) + "\n")
    with pytest.raises(DataFormatError) as err:
        build_dataset(region, [d], tmp_path / "x.h5", CFG)
    assert err.value.line == 7 and "rtk.csv:7" in str(err.value)


def test_base_image_not_covering_track(tmp_path):
    far = make_region(tmp_path / "far", centre=offset(*CENTRE, 0.0, 500.0)).parent
    d = make_drive(tmp_path / "d")
    with pytest.raises(DataFormatError, match="does not cover the track") as err:
        build_dataset(far, [d], tmp_path / "x.h5", CFG)
    assert "base.tif" in str(err.value)
    assert not (tmp_path / "x.h5").exists()


def test_nmea_checksum_summary_reaches_the_build(tmp_path, region):
    d = make_drive(tmp_path / "d", rtk="nmea")
    lines = (d / "rtk.nmea").read_text().splitlines()
    for i in (3, 10, 20):
        lines[i] = lines[i][:-1] + ("0" if lines[i][-1] != "0" else "1")
    (d / "rtk.nmea").write_text("\n".join(lines) + "\n")
    summary = build_dataset(region, [d], tmp_path / "x.h5", CFG)
    assert any("3 checksum errors" in n and "rtk.nmea" in n for n in summary.notes)


def test_container_timestamps_without_frames_csv(tmp_path, region):
    d = make_drive(tmp_path / "d", frames_csv=False)
    (d / "video.json").write_text(json.dumps({"t_start_unix_s": T0 + 0.25}))
    drive = load_drive(d)
    np.testing.assert_allclose(drive.frame_times, T0 + 0.25 + np.arange(60) / 2.0, atol=1e-3)


def test_heading_up_rotates_gmp(tmp_path, region):
    d = make_drive(tmp_path / "d")
    north = build_dataset(region, [d], tmp_path / "n.h5", CFG)
    up = build_dataset(region, [d], tmp_path / "h.h5", BuildConfig(**{**CFG.__dict__, "heading_up": True}))
    assert north.frames == up.frames
    with open_dataset(tmp_path / "n.h5") as n, open_dataset(tmp_path / "h.h5") as h:
        assert h.info.gmp_orientation == "heading-up"
        # Driving east: the heading-up crop is the north-up crop turned 90 deg anticlockwise.
        a, b = n.gmp([5])[0].astype(float), h.gmp([5])[0].astype(float)
        assert np.abs(np.rot90(a, 1) - b).mean() < 0.3 * np.abs(a - b).mean()
