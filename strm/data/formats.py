"""Parsers for the raw drive formats documented in docs/data-format.md.

Each parser is strict: a malformed row is a `DataFormatError` naming the file and line,
never a silently skipped fix. The one exception is NMEA, where receivers routinely
emit sentences with bad checksums; those are counted, skipped and reported.
"""

from __future__ import annotations

import csv
import datetime as dt
import math
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TextIO

import numpy as np

from strm.bundle.errors import DataFormatError

VIDEO_EXTENSIONS = (".mp4", ".avi", ".mov", ".mkv", ".m4v")

TRACK_REQUIRED = ("t_unix_s", "lat", "lon", "h_acc_m")
TRACK_OPTIONAL = ("alt_m", "heading_deg")


@dataclass(frozen=True)
class Track:
    """A time-ordered GNSS track. Missing optional values are NaN."""

    t: np.ndarray  # float64 unix seconds, strictly increasing
    lat: np.ndarray  # float64 degrees WGS84
    lon: np.ndarray
    h_acc: np.ndarray  # float64 metres (1-sigma horizontal); inf when unknown
    alt: np.ndarray
    heading: np.ndarray  # degrees clockwise from true north
    source: str  # the file it came from, for error messages

    def __len__(self) -> int:
        return len(self.t)


@dataclass
class NmeaSummary:
    """What `read_nmea` skipped and why; the pipeline prints it."""

    path: str
    lines: int = 0
    epochs: int = 0
    checksum_error_lines: list[int] = field(default_factory=list)
    unparsable_lines: list[int] = field(default_factory=list)
    no_fix_epochs: int = 0

    def describe(self) -> str:
        parts = [f"{self.path}: {self.epochs} fixes from {self.lines} lines"]
        if self.checksum_error_lines:
            parts.append(f"{len(self.checksum_error_lines)} checksum errors skipped "
                         f"(lines {_line_list(self.checksum_error_lines)})")
        if self.unparsable_lines:
            parts.append(f"{len(self.unparsable_lines)} unparsable lines skipped "
                         f"(lines {_line_list(self.unparsable_lines)})")
        if self.no_fix_epochs:
            parts.append(f"{self.no_fix_epochs} epochs without a fix skipped")
        return ", ".join(parts)


def _line_list(lines: list[int], limit: int = 8) -> str:
    head = ",".join(str(n) for n in lines[:limit])
    return head + (",..." if len(lines) > limit else "")


def _track(path: Path, rows: dict[str, list[float]]) -> Track:
    n = len(rows["t_unix_s"])
    def col(name: str, default: float) -> np.ndarray:
        return np.asarray(rows.get(name) or [default] * n, dtype=np.float64)
    return Track(
        t=col("t_unix_s", math.nan), lat=col("lat", math.nan), lon=col("lon", math.nan),
        h_acc=col("h_acc_m", math.inf), alt=col("alt_m", math.nan),
        heading=col("heading_deg", math.nan), source=str(path),
    )


def _check_fix(path: Path, line: int | None, lat: float, lon: float, h_acc: float) -> None:
    if not (-90.0 <= lat <= 90.0) or not (-180.0 <= lon <= 180.0):
        raise DataFormatError(path, f"lat/lon out of range: {lat}, {lon}", line=line)
    if not h_acc >= 0.0:  # also rejects NaN
        raise DataFormatError(path, f"h_acc_m must be >= 0, got {h_acc}", line=line)


def _check_increasing(path: Path, t: float, prev: float | None, line: int | None) -> None:
    if prev is not None and not t > prev:
        raise DataFormatError(path, f"timestamps must increase ({t} after {prev})", line=line)


def _open_csv(path: Path, required: tuple[str, ...]) -> tuple[Iterator[list[str]], list[str], TextIO]:
    try:
        handle = open(path, newline="", encoding="utf-8")
    except OSError as exc:
        raise DataFormatError(path, f"cannot open: {exc.strerror}") from exc
    reader = csv.reader(handle)
    try:
        header = [h.strip() for h in next(_rows(path, reader), [])]
    except DataFormatError:
        handle.close()
        raise
    missing = [c for c in required if c not in header]
    if missing:
        handle.close()
        raise DataFormatError(path, f"header lacks column(s) {', '.join(missing)}; "
                                    f"expected {','.join(required)}", line=1)
    return reader, header, handle


def _rows(path: Path, reader):
    """The reader's rows; undecodable bytes or broken CSV become a DataFormatError, not a crash."""
    while True:
        try:
            row = next(reader)
        except StopIteration:
            return
        except UnicodeDecodeError as exc:
            raise DataFormatError(path, f"not UTF-8 text: byte 0x{exc.object[exc.start]:02x} is invalid") from None
        except csv.Error as exc:
            raise DataFormatError(path, f"malformed CSV: {exc}", line=reader.line_num) from None
        yield row


def _parse_row(path: Path, row: list[str], header: list[str], line: int) -> dict[str, float]:
    if len(row) != len(header):
        raise DataFormatError(path, f"expected {len(header)} fields, got {len(row)}", line=line)
    values = {}
    for name, text in zip(header, row):
        text = text.strip()
        if text == "" and name not in TRACK_REQUIRED and name != "frame_index":
            values[name] = math.nan  # optional column left empty
            continue
        try:
            values[name] = float(text)
        except ValueError:
            raise DataFormatError(path, f"column {name!r}: not a number: {text!r}", line=line) from None
        if not math.isfinite(values[name]):
            raise DataFormatError(path, f"column {name!r}: not finite: {text!r}", line=line)
    return values


def read_track_csv(path: str | Path) -> Track:
    """`rtk.csv` / `phone.csv`: t_unix_s,lat,lon,h_acc_m[,alt_m][,heading_deg]."""
    path = Path(path)
    reader, header, handle = _open_csv(path, TRACK_REQUIRED)
    columns = [c for c in header if c in TRACK_REQUIRED + TRACK_OPTIONAL]
    rows: dict[str, list[float]] = {c: [] for c in columns}
    prev = None
    with handle:
        for line, row in enumerate(_rows(path, reader), start=2):
            if not row or all(not cell.strip() for cell in row):
                continue
            v = _parse_row(path, row, header, line)
            _check_fix(path, line, v["lat"], v["lon"], v["h_acc_m"])
            _check_increasing(path, v["t_unix_s"], prev, line)
            prev = v["t_unix_s"]
            for c in columns:
                rows[c].append(v[c])
    if not rows["t_unix_s"]:
        raise DataFormatError(path, "no fixes")
    return _track(path, rows)


def read_frames_csv(path: str | Path) -> np.ndarray:
    """`frames.csv`: frame_index,t_unix_s for every frame of the video, in order.

    Returns t_unix_s indexed by frame index. Indices must be 0..N-1 without holes,
    because they address the frames as the decoder returns them.
    """
    path = Path(path)
    reader, header, handle = _open_csv(path, ("frame_index", "t_unix_s"))
    times: list[float] = []
    with handle:
        for line, row in enumerate(_rows(path, reader), start=2):
            if not row or all(not cell.strip() for cell in row):
                continue
            v = _parse_row(path, row, header, line)
            if v["frame_index"] != len(times):
                raise DataFormatError(path, f"frame_index {v['frame_index']:g} out of order; "
                                            f"expected {len(times)}", line=line)
            _check_increasing(path, v["t_unix_s"], times[-1] if times else None, line)
            times.append(v["t_unix_s"])
    if not times:
        raise DataFormatError(path, "no frames")
    return np.asarray(times, dtype=np.float64)


def read_nmea(path: str | Path) -> tuple[Track, NmeaSummary]:
    """`rtk.nmea`: NMEA 0183 with GGA (position), RMC (date) and GST (accuracy).

    Sentences are grouped into epochs by their UTC time-of-day. RMC supplies the date;
    an epoch before the first RMC takes the date of the first RMC, and a time-of-day that
    goes backwards means midnight passed. h_acc_m = sqrt(sd_lat^2 + sd_lon^2) from GST;
    an epoch without GST has unknown accuracy (inf), which the accuracy filter drops.
    """
    import pynmea2

    path = Path(path)
    summary = NmeaSummary(path=str(path))
    # time-of-day string -> partial epoch; insertion order is file order.
    epochs: dict[str, dict] = {}
    order: list[str] = []
    try:
        text = path.read_text(encoding="ascii", errors="replace")
    except OSError as exc:
        raise DataFormatError(path, f"cannot open: {exc.strerror}") from exc
    for line_no, raw in enumerate(text.splitlines(), start=1):
        raw = raw.strip()
        if not raw:
            continue
        summary.lines += 1
        try:
            msg = pynmea2.parse(raw, check=True)
        except pynmea2.ChecksumError:
            summary.checksum_error_lines.append(line_no)
            continue
        except (pynmea2.ParseError, ValueError, TypeError):
            summary.unparsable_lines.append(line_no)
            continue
        kind = msg.sentence_type
        if kind not in ("GGA", "RMC", "GST"):
            continue
        stamp = getattr(msg, "timestamp", None)
        if not isinstance(stamp, dt.time):
            summary.unparsable_lines.append(line_no)
            continue
        key = stamp.isoformat()
        if key not in epochs or kind in epochs[key]:
            # A repeated sentence type at the same time-of-day starts a new epoch
            # (the next day, in a log longer than 24 h).
            key = f"{key}#{line_no}" if key in epochs else key
            epochs[key] = {"tod": stamp, "line": line_no}
            order.append(key)
        try:
            epochs[key][kind] = _nmea_fields(msg)
        except (ValueError, TypeError, AttributeError):
            summary.unparsable_lines.append(line_no)
    rows = _nmea_rows(path, [epochs[k] for k in order], summary)
    summary.epochs = len(rows["t_unix_s"])
    if not rows["t_unix_s"]:
        raise DataFormatError(path, "no usable fixes (need GGA or RMC with a fix, and an RMC date); "
                                    + summary.describe())
    return _track(path, rows), summary


def _nmea_fields(msg) -> dict:
    kind = msg.sentence_type
    if kind == "GGA":
        return {"lat": msg.latitude, "lon": msg.longitude, "ok": int(msg.gps_qual or 0) > 0,
                "alt": float(msg.altitude) if msg.altitude not in (None, "") else math.nan}
    if kind == "RMC":
        heading = float(msg.true_course) if msg.true_course not in (None, "") else math.nan
        return {"lat": msg.latitude, "lon": msg.longitude, "ok": msg.status == "A",
                "date": msg.datestamp, "heading": heading}
    sd_lat = float(msg.std_dev_latitude) if msg.std_dev_latitude not in (None, "") else math.nan
    sd_lon = float(msg.std_dev_longitude) if msg.std_dev_longitude not in (None, "") else math.nan
    return {"h_acc": math.hypot(sd_lat, sd_lon)}


def _nmea_rows(path: Path, epochs: list[dict], summary: NmeaSummary) -> dict[str, list[float]]:
    rows: dict[str, list[float]] = {c: [] for c in TRACK_REQUIRED + TRACK_OPTIONAL}
    first_date = next((e["RMC"]["date"] for e in epochs if "RMC" in e and e["RMC"]["date"]), None)
    if first_date is None:
        return rows
    date, prev_tod = first_date, None
    for e in epochs:
        if "RMC" in e and e["RMC"]["date"]:
            date = e["RMC"]["date"]
        elif prev_tod is not None and e["tod"] < prev_tod:
            date = date + dt.timedelta(days=1)
        prev_tod = e["tod"]
        pos = e.get("GGA") or e.get("RMC")
        if pos is None or not pos["ok"]:
            summary.no_fix_epochs += 1
            continue
        stamp = dt.datetime.combine(date, e["tod"])
        if stamp.tzinfo is None:
            stamp = stamp.replace(tzinfo=dt.UTC)
        t = stamp.timestamp()
        if rows["t_unix_s"] and not t > rows["t_unix_s"][-1]:
            raise DataFormatError(path, f"epoch time {stamp.isoformat()} does not increase", line=e["line"])
        h_acc = e["GST"]["h_acc"] if "GST" in e else math.inf
        if math.isnan(h_acc):
            h_acc = math.inf
        _check_fix(path, e["line"], pos["lat"], pos["lon"], h_acc)
        rows["t_unix_s"].append(t)
        rows["lat"].append(pos["lat"])
        rows["lon"].append(pos["lon"])
        rows["h_acc_m"].append(h_acc)
        rows["alt_m"].append(e["GGA"]["alt"] if "GGA" in e else math.nan)
        rows["heading_deg"].append(e["RMC"]["heading"] if "RMC" in e else math.nan)
    return rows


def read_gpx(path: str | Path) -> Track:
    """`phone.gpx`: GPX 1.0/1.1 track points with <time>; all tracks and segments, in order.

    GPX has no accuracy field: h_acc_m is 5 m x <hdop> when the point has one, else inf
    (unknown). Phone tracks are interpolated and stored, never accuracy-filtered.
    """
    import gpxpy
    import gpxpy.gpx

    path = Path(path)
    try:
        with open(path, encoding="utf-8") as handle:
            gpx = gpxpy.parse(handle)
    except OSError as exc:
        raise DataFormatError(path, f"cannot open: {exc.strerror}") from exc
    except gpxpy.gpx.GPXException as exc:
        raise DataFormatError(path, f"not valid GPX: {exc}") from exc
    rows: dict[str, list[float]] = {c: [] for c in TRACK_REQUIRED + ("alt_m",)}
    number = 0
    for track in gpx.tracks:
        for segment in track.segments:
            for point in segment.points:
                number += 1
                if point.time is None:
                    raise DataFormatError(path, f"track point {number} has no <time>")
                stamp = point.time if point.time.tzinfo else point.time.replace(tzinfo=dt.UTC)
                t = stamp.timestamp()
                h_acc = 5.0 * point.horizontal_dilution if point.horizontal_dilution else math.inf
                try:
                    _check_fix(path, None, point.latitude, point.longitude, h_acc)
                    _check_increasing(path, t, rows["t_unix_s"][-1] if rows["t_unix_s"] else None, None)
                except DataFormatError as exc:
                    raise DataFormatError(path, f"track point {number}: {exc}".replace(f"{path}: ", "")) from None
                rows["t_unix_s"].append(t)
                rows["lat"].append(point.latitude)
                rows["lon"].append(point.longitude)
                rows["h_acc_m"].append(h_acc)
                rows["alt_m"].append(point.elevation if point.elevation is not None else math.nan)
    if not rows["t_unix_s"]:
        raise DataFormatError(path, "no track points")
    return _track(path, rows)
