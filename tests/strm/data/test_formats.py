"""Parsing of the raw text logs: CSV, NMEA (pynmea2) and GPX (gpxpy), including bad lines."""

from __future__ import annotations

import datetime as dt

import numpy as np
import pytest

from strm.bundle.errors import DataFormatError
from strm.data.formats import read_frames_csv, read_gpx, read_nmea, read_track_csv
from strm.sim.writers import nmea_sentences, write_gpx


def write(path, text):
    path.write_text(text)
    return path


def test_track_csv_reads_required_and_optional_columns(tmp_path):
    p = write(tmp_path / "rtk.csv", "t_unix_s,lat,lon,h_acc_m,heading_deg\n"
                                    "100.0,48.2,16.37,0.02,90\n100.2,48.2000018,16.3700027,0.03,\n")
    tr = read_track_csv(p)
    assert tr.t.tolist() == [100.0, 100.2]
    assert tr.lat[1] == pytest.approx(48.2000018)
    assert tr.h_acc.tolist() == [0.02, 0.03]
    assert tr.heading[0] == 90.0 and np.isnan(tr.heading[1])  # empty optional cell
    assert np.isnan(tr.alt).all()  # absent optional column


@pytest.mark.parametrize("row, line, words", [
    ("100.0,48.2,abc,0.02", 3, "not a number"),
    ("100.0,48.2,16.37", 3, "expected 4 fields"),
    ("99.0,48.2,16.37,0.02", 3, "increase"),
    ("101.0,95.0,16.37,0.02", 3, "out of range"),
    ("101.0,48.2,16.37,-1", 3, "h_acc_m"),
])
def test_track_csv_malformed_row_names_file_and_line(tmp_path, row, line, words):
    p = write(tmp_path / "rtk.csv", f"t_unix_s,lat,lon,h_acc_m\n100.0,48.2,16.37,0.02\n{row}\n")
    with pytest.raises(DataFormatError) as err:
        read_track_csv(p)
    assert err.value.path == str(p) and err.value.line == line
    assert words in str(err.value) and f"rtk.csv:{line}" in str(err.value)


def test_track_csv_missing_column(tmp_path):
    p = write(tmp_path / "phone.csv", "t_unix_s,lat,lon\n1,2,3\n")
    with pytest.raises(DataFormatError, match="h_acc_m"):
        read_track_csv(p)


def test_frames_csv(tmp_path):
    good = write(tmp_path / "frames.csv", "frame_index,t_unix_s\n0,10.0\n1,10.5\n2,11.01\n")
    assert read_frames_csv(good).tolist() == [10.0, 10.5, 11.01]
    bad = write(tmp_path / "f2.csv", "frame_index,t_unix_s\n0,10.0\n2,10.5\n")
    with pytest.raises(DataFormatError) as err:
        read_frames_csv(bad)
    assert err.value.line == 3


def _nmea_lines(n=5, t0=1_715_000_000.0, h_acc=0.02):
    lines = []
    for i in range(n):
        lines += nmea_sentences(t0 + 0.2 * i, 48.2 + 1e-6 * i, 16.37 + 2e-6 * i, h_acc, 180.0, 45.0, 1.0)
    return lines


def test_nmea_epochs_time_position_accuracy(tmp_path):
    p = write(tmp_path / "rtk.nmea", "\r\n".join(_nmea_lines(h_acc=0.5)) + "\r\n")
    tr, summary = read_nmea(p)
    assert len(tr) == 5 and summary.epochs == 5 and not summary.checksum_error_lines
    # 1_715_000_000 = 2024-05-06 12:53:20 UTC: date from RMC, time from GGA.
    assert dt.datetime.fromtimestamp(tr.t[0], dt.UTC) == dt.datetime(2024, 5, 6, 12, 53, 20, tzinfo=dt.UTC)
    np.testing.assert_allclose(np.diff(tr.t), 0.2, atol=1e-6)
    np.testing.assert_allclose(tr.lat, 48.2 + 1e-6 * np.arange(5), atol=1e-8)
    np.testing.assert_allclose(tr.lon, 16.37 + 2e-6 * np.arange(5), atol=1e-8)
    np.testing.assert_allclose(tr.h_acc, 0.5, atol=0.01)  # hypot of the GST lat/lon sigmas
    assert tr.heading[0] == pytest.approx(45.0) and tr.alt[0] == pytest.approx(180.0)


def test_nmea_checksum_errors_counted_and_skipped(tmp_path):
    lines = _nmea_lines()
    lines[4] = lines[4][:-2] + ("00" if not lines[4].endswith("00") else "11")  # GGA of epoch 2
    lines[7] = lines[7].replace("4812", "4813")  # tampered payload, checksum no longer matches
    lines.insert(9, "garbage that is not nmea")
    p = write(tmp_path / "rtk.nmea", "\n".join(lines) + "\n")
    tr, summary = read_nmea(p)
    assert summary.checksum_error_lines == [5, 8]
    assert summary.unparsable_lines == [10]
    # Epoch 2 lost its GGA but RMC still gives the position; nothing else lost.
    assert len(tr) == 5
    text = summary.describe()
    assert "2 checksum errors" in text and "lines 5,8" in text and str(p) in text


def test_nmea_without_date_is_an_error(tmp_path):
    lines = [line for line in _nmea_lines() if "RMC" not in line]
    p = write(tmp_path / "rtk.nmea", "\n".join(lines))
    with pytest.raises(DataFormatError, match="RMC date"):
        read_nmea(p)


def test_gpx_roundtrip_and_errors(tmp_path):
    t = 1_715_000_000.0 + np.arange(4.0)
    lat, lon = 48.2 + 1e-5 * np.arange(4), np.full(4, 16.37)
    p = tmp_path / "phone.gpx"
    write_gpx(p, t, lat, lon, np.full(4, 5.0))
    tr = read_gpx(p)
    np.testing.assert_allclose(tr.t, t)
    np.testing.assert_allclose(tr.lat, lat, atol=1e-9)
    np.testing.assert_allclose(tr.h_acc, 5.0)  # 5 m x hdop
    broken = write(tmp_path / "broken.gpx", p.read_text()[:-40])
    with pytest.raises(DataFormatError) as err:
        read_gpx(broken)
    assert "broken.gpx" in str(err.value)
    no_time = write(tmp_path / "notime.gpx", p.read_text().replace("<time>", "<!--").replace("</time>", "-->"))
    with pytest.raises(DataFormatError, match="track point 1 has no <time>"):
        read_gpx(no_time)
