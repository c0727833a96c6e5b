"""Tracks of fixes as GeoJSON (no dependencies) or GPX (gpxpy, the `gpx` extra)."""

from __future__ import annotations

import json
from collections.abc import Iterable
from datetime import datetime, timezone
from pathlib import Path

from strm_client.types import Fix, FrameResult


def _ok(results: Iterable[FrameResult]) -> list[tuple[FrameResult, Fix]]:
    return [(r, r.fix) for r in results if r.ok and r.fix is not None]


def to_geojson(results: Iterable[FrameResult], name: str = "strm track") -> dict:
    """A FeatureCollection: the track as a LineString, and one Point per fix with its properties."""
    fixes = _ok(results)
    line = {"type": "Feature", "properties": {"name": name, "fixes": len(fixes)},
            "geometry": {"type": "LineString", "coordinates": [[f.lon, f.lat] for _, f in fixes]}}
    points = [{"type": "Feature",
               "geometry": {"type": "Point", "coordinates": [f.lon, f.lat]},
               "properties": {"sequence": r.sequence, "t": r.capture_time,
                              "time": datetime.fromtimestamp(r.capture_time, timezone.utc).isoformat(),
                              "horizontal_accuracy_m": f.horizontal_accuracy_m, "model": r.model,
                              "warming": r.warming, "session_id": r.session_id}}
              for r, f in fixes]
    return {"type": "FeatureCollection", "features": [line, *points]}


def write_geojson(path: str | Path, results: Iterable[FrameResult], name: str = "strm track") -> Path:
    path = Path(path)
    path.write_text(json.dumps(to_geojson(results, name), indent=1))
    return path


def to_gpx(results: Iterable[FrameResult], name: str = "strm track") -> str:
    import gpxpy.gpx

    gpx = gpxpy.gpx.GPX()
    gpx.creator = "strm"
    track = gpxpy.gpx.GPXTrack(name=name)
    seg = gpxpy.gpx.GPXTrackSegment()
    for r, f in _ok(results):
        p = gpxpy.gpx.GPXTrackPoint(f.lat, f.lon, time=datetime.fromtimestamp(r.capture_time, timezone.utc))
        p.horizontal_dilution = None
        p.comment = f"seq {r.sequence} ±{f.horizontal_accuracy_m:.1f} m {r.model}"
        seg.points.append(p)
    track.segments.append(seg)
    gpx.tracks.append(track)
    return gpx.to_xml()


def write_gpx(path: str | Path, results: Iterable[FrameResult], name: str = "strm track") -> Path:
    path = Path(path)
    path.write_text(to_gpx(results, name))
    return path
