"""Writers for the raw formats, used by the simulator (and by tests building fixtures).

They go through the same libraries a real toolchain would: rasterio for the GeoTIFF,
OpenCV for the video, pynmea2 for NMEA sentences, gpxpy for GPX.
"""

from __future__ import annotations

import datetime as dt
from collections.abc import Iterable
from pathlib import Path

import numpy as np

VIDEO_FOURCC = "MJPG"  # in .avi: written and read back by opencv-python-headless everywhere
VIDEO_NAME = "video.avi"


def write_geotiff(path: Path, rgb: np.ndarray, transform, crs: str) -> None:
    import rasterio

    h, w, _ = rgb.shape
    with rasterio.open(path, "w", driver="GTiff", height=h, width=w, count=3, dtype="uint8",
                       crs=crs, transform=transform, compress="deflate", tiled=True,
                       blockxsize=256, blockysize=256, photometric="RGB") as dst:
        dst.write(np.moveaxis(rgb, -1, 0))


class VideoWriter:
    """cv2.VideoWriter taking RGB frames; raises if OpenCV cannot open the codec."""

    def __init__(self, path: Path, fps: float, size: tuple[int, int]):
        import cv2

        self._cv2 = cv2
        self._w = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*VIDEO_FOURCC), float(fps), size)
        if not self._w.isOpened():
            raise RuntimeError(f"OpenCV cannot write {VIDEO_FOURCC} video to {path}")

    def write(self, rgb: np.ndarray) -> None:
        self._w.write(self._cv2.cvtColor(rgb, self._cv2.COLOR_RGB2BGR))

    def close(self) -> None:
        self._w.release()

    def __enter__(self) -> VideoWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def write_frames_csv(path: Path, times: np.ndarray) -> None:
    with open(path, "w") as f:
        f.write("frame_index,t_unix_s\n")
        f.writelines(f"{i},{t:.6f}\n" for i, t in enumerate(times))


def write_track_csv(path: Path, t, lat, lon, h_acc, alt=None, heading=None) -> None:
    cols = ["t_unix_s", "lat", "lon", "h_acc_m"] + (["alt_m"] if alt is not None else []) \
        + (["heading_deg"] if heading is not None else [])
    with open(path, "w") as f:
        f.write(",".join(cols) + "\n")
        for i in range(len(t)):
            row = [f"{t[i]:.3f}", f"{lat[i]:.9f}", f"{lon[i]:.9f}", f"{h_acc[i]:.3f}"]
            if alt is not None:
                row.append(f"{alt[i]:.3f}")
            if heading is not None:
                row.append(f"{heading[i]:.2f}")
            f.write(",".join(row) + "\n")


def _nmea_angle(value: float, lat: bool) -> tuple[str, str]:
    hemi = ("N" if value >= 0 else "S") if lat else ("E" if value >= 0 else "W")
    a = abs(value)
    deg = int(a)
    minutes = (a - deg) * 60.0
    # 7 decimals of a minute ~ 0.2 mm: RTK precision survives the text format.
    return (f"{deg:02d}{minutes:010.7f}" if lat else f"{deg:03d}{minutes:010.7f}"), hemi


def nmea_sentences(t: float, lat: float, lon: float, h_acc: float, alt: float, heading: float,
                   speed_mps: float, quality: int = 4) -> list[str]:
    """RMC + GGA + GST for one epoch, rendered (with checksums) by pynmea2."""
    import pynmea2

    stamp = dt.datetime.fromtimestamp(t, dt.UTC)
    hms = stamp.strftime("%H%M%S") + f".{stamp.microsecond // 10000:02d}"
    la, ns = _nmea_angle(lat, True)
    lo, ew = _nmea_angle(lon, False)
    sd = h_acc / np.sqrt(2.0)  # h_acc = hypot(sd_lat, sd_lon)
    rmc = pynmea2.RMC("GN", "RMC", (hms, "A", la, ns, lo, ew, f"{speed_mps * 1.943844:.3f}",
                                    f"{heading:.2f}", stamp.strftime("%d%m%y"), "", "", "D"))
    gga = pynmea2.GGA("GN", "GGA", (hms, la, ns, lo, ew, str(quality), "14", "0.8", f"{alt:.3f}", "M",
                                    "43.500", "M", "1.0", "0000"))
    gst = pynmea2.GST("GN", "GST", (hms, f"{sd:.3f}", f"{sd * 1.1:.3f}", f"{sd * 0.9:.3f}", "0.0",
                                    f"{sd:.4f}", f"{sd:.4f}", f"{sd * 1.5:.4f}"))
    return [str(rmc), str(gga), str(gst)]


def write_nmea(path: Path, epochs: Iterable[list[str]]) -> None:
    with open(path, "w", newline="\r\n") as f:
        for sentences in epochs:
            f.write("\n".join(sentences) + "\n")


def write_gpx(path: Path, t, lat, lon, h_acc, alt=None, name: str = "phone") -> None:
    import gpxpy.gpx

    gpx = gpxpy.gpx.GPX()
    track = gpxpy.gpx.GPXTrack(name=name)
    segment = gpxpy.gpx.GPXTrackSegment()
    gpx.tracks.append(track)
    track.segments.append(segment)
    for i in range(len(t)):
        p = gpxpy.gpx.GPXTrackPoint(float(lat[i]), float(lon[i]),
                                    elevation=float(alt[i]) if alt is not None else None,
                                    time=dt.datetime.fromtimestamp(float(t[i]), dt.UTC))
        p.horizontal_dilution = round(float(h_acc[i]) / 5.0, 2)
        segment.points.append(p)
    path.write_text(gpx.to_xml(version="1.1"))
