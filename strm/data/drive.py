"""One drive folder: its video, frame times, RTK log and optional phone log."""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from strm.bundle.errors import DataFormatError
from strm.data.formats import (
    VIDEO_EXTENSIONS,
    NmeaSummary,
    Track,
    read_frames_csv,
    read_gpx,
    read_nmea,
    read_track_csv,
)

if TYPE_CHECKING:
    from strm.bundle.manifest import CameraModel

CAMERA_FILE = "camera.json"


@dataclass(frozen=True)
class RawDrive:
    name: str
    folder: Path
    video: Path
    frame_times: np.ndarray  # unix seconds of every decoded frame, in decode order
    rtk: Track
    phone: Track | None
    nmea_summary: NmeaSummary | None
    notes: tuple[str, ...]  # human-readable remarks for the build summary
    camera: CameraModel | None = None  # from camera.json, when the drive folder has one


def find_video(folder: Path) -> Path:
    videos = sorted(p for p in folder.iterdir() if p.suffix.lower() in VIDEO_EXTENSIONS)
    if not videos:
        raise DataFormatError(folder, f"no video file ({'/'.join(VIDEO_EXTENSIONS)}) in drive folder")
    if len(videos) > 1:
        raise DataFormatError(folder, f"more than one video: {', '.join(p.name for p in videos)}")
    return videos[0]


def _open_capture(path: Path):
    import cv2

    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise DataFormatError(path, "cannot be opened by OpenCV (missing codec or corrupt file)")
    return cap


def container_times(path: Path) -> np.ndarray:
    """Presentation times (seconds from the first frame) of every decodable frame."""
    import cv2

    cap = _open_capture(path)
    times = []
    try:
        while cap.grab():
            times.append(cap.get(cv2.CAP_PROP_POS_MSEC) / 1000.0)
    finally:
        cap.release()
    if not times:
        raise DataFormatError(path, "no decodable frames (corrupt or empty video)")
    t = np.asarray(times)
    return t - t[0]


def count_frames(path: Path) -> int:
    cap = _open_capture(path)
    n = 0
    try:
        while cap.grab():
            n += 1
    finally:
        cap.release()
    if n == 0:
        raise DataFormatError(path, "no decodable frames (corrupt or empty video)")
    return n


def iter_frames(path: Path, wanted: np.ndarray) -> Iterator[tuple[int, np.ndarray]]:
    """Yield (frame_index, RGB uint8 image) for the sorted frame indices in `wanted`.

    Decodes sequentially: `grab()` skips frames cheaply and seeking is unreliable for
    variable-frame-rate files, so we never seek.
    """
    import cv2

    cap = _open_capture(path)
    try:
        index = 0
        for target in wanted:
            while index <= target:
                if not cap.grab():
                    raise DataFormatError(path, f"video ended at frame {index}, expected frame {target}")
                index += 1
            ok, bgr = cap.retrieve()
            if not ok or bgr is None:
                raise DataFormatError(path, f"frame {target} cannot be decoded")
            yield int(target), cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    finally:
        cap.release()


def _first_existing(folder: Path, names: tuple[str, ...]) -> Path | None:
    return next((folder / n for n in names if (folder / n).is_file()), None)


def video_frame_times(folder: Path, video: Path, fallback_t0: float | None = None) -> tuple[np.ndarray, str | None]:
    """The capture time (Unix s) of each frame of a drive's video, from frames.csv, else the container's
    times from video.json's start, else from `fallback_t0` (the first RTK fix; 0 when None), with a note
    saying so. Needs no RTK log: streaming a drive needs only its video and times."""
    frames_csv = folder / "frames.csv"
    if frames_csv.is_file():
        frame_times = read_frames_csv(frames_csv)
        n_video = count_frames(video)
        if n_video != len(frame_times):
            raise DataFormatError(frames_csv, f"lists {len(frame_times)} frames but {video.name} "
                                              f"decodes to {n_video}")
        return frame_times, None
    # Container times are relative; the absolute start comes from video.json when the recorder wrote
    # one, else we assume video and RTK logger started together.
    rel = container_times(video)
    meta = folder / "video.json"
    if meta.is_file():
        try:
            t0 = float(json.loads(meta.read_text())["t_start_unix_s"])
        except (ValueError, KeyError, TypeError) as exc:
            raise DataFormatError(meta, f"needs a numeric 't_start_unix_s': {exc}") from None
        return t0 + rel, None
    start = "the first RTK fix" if fallback_t0 is not None else "0"
    return (fallback_t0 or 0.0) + rel, f"{folder.name}: no frames.csv or video.json; video start taken as {start}"


def load_drive(folder: str | Path) -> RawDrive:
    """Parse every log of a drive folder and check that they fit together in time."""
    folder = Path(folder)
    if not folder.is_dir():
        raise DataFormatError(folder, "drive folder does not exist")
    video = find_video(folder)
    notes: list[str] = []

    rtk_path = _first_existing(folder, ("rtk.csv", "rtk.nmea"))
    if rtk_path is None:
        raise DataFormatError(folder, "no RTK log (rtk.csv or rtk.nmea)")
    nmea_summary = None
    if rtk_path.suffix == ".nmea":
        rtk, nmea_summary = read_nmea(rtk_path)
        if nmea_summary.checksum_error_lines or nmea_summary.unparsable_lines:
            notes.append(nmea_summary.describe())
    else:
        rtk = read_track_csv(rtk_path)

    phone_path = _first_existing(folder, ("phone.csv", "phone.gpx"))
    phone = None
    if phone_path is not None:
        phone = read_gpx(phone_path) if phone_path.suffix == ".gpx" else read_track_csv(phone_path)

    frame_times, note = video_frame_times(folder, video, fallback_t0=float(rtk.t[0]))
    if note:
        notes.append(note)

    camera = read_camera(folder / CAMERA_FILE) if (folder / CAMERA_FILE).is_file() else None

    _check_overlap(rtk, frame_times, video)
    if phone is not None and (phone.t[-1] < frame_times[0] or phone.t[0] > frame_times[-1]):
        raise DataFormatError(phone.source, f"no time overlap with the video {video.name} "
                                            f"({_span(frame_times)} vs log {_span(phone.t)})")
    return RawDrive(folder.name, folder, video, frame_times, rtk, phone, nmea_summary, tuple(notes), camera)


def read_camera(path: Path) -> CameraModel:
    """`camera.json`: the camera's intrinsics and mounting (strm.bundle.manifest.CameraModel)."""
    from pydantic import ValidationError

    from strm.bundle.manifest import CameraModel

    try:
        return CameraModel.model_validate_json(path.read_bytes())
    except (OSError, ValidationError) as exc:
        raise DataFormatError(path, f"is not a valid camera model: {exc}") from None


def _span(t: np.ndarray) -> str:
    return f"{t[0]:.3f}..{t[-1]:.3f} s"


def _check_overlap(track: Track, frame_times: np.ndarray, video: Path) -> None:
    if track.t[-1] < frame_times[0] or track.t[0] > frame_times[-1]:
        raise DataFormatError(track.source, f"no time overlap with the video {video.name} "
                                            f"(video {_span(frame_times)}, log {_span(track.t)})")
