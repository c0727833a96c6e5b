"""`strm dataset build`: raw drives + a region base image -> one HDF5 dataset file.

Per drive: sample the video at a regular interval, interpolate the RTK (and phone) track
to each sampled frame, drop frames that fail a check (each with its reason), resize the
FPP frame, crop the GMP around the fix, append to the HDF5 file. The file is written to
`<out>.partial` and renamed only once complete, so a half-built dataset never looks done.
"""

from __future__ import annotations

import json
import os
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from strm.bundle.errors import DataFormatError
from strm.data.drive import RawDrive, iter_frames, load_drive
from strm.data.geo import BaseImage, load_base_image
from strm.data.sync import course_at, fill_nan_forward, interpolate_track, sample_frames

if TYPE_CHECKING:
    from strm.bundle.manifest import CameraModel

FORMAT_NAME = "strm-dataset"
FORMAT_VERSION = 1

# Drop reasons, as the summary table names them.
DROP_NO_FRAME = "no frame"  # no video frame within tolerance of the sample time
DROP_RTK_GAP = "RTK gap"  # the RTK fixes around the frame are further apart than rtk_max_gap_s
DROP_H_ACC = "h_acc"  # RTK horizontal accuracy worse than max_h_acc_m
DROP_GMP_EDGE = "GMP off image"  # the GMP crop would leave the base image


@dataclass(frozen=True)
class BuildConfig:
    interval_s: float = 1.0  # sample one frame per interval
    max_h_acc_m: float = 5.0  # drop fixes whose horizontal accuracy is worse
    fpp_size: tuple[int, int] = (128, 128)  # (width, height) of stored FPP frames
    gmp_size_px: int = 128  # GMP crops are square
    gmp_ground_m: float = 64.0  # ground edge length covered by one GMP crop
    heading_up: bool = False  # rotate GMP so the heading points up (default north-up)
    rtk_max_gap_s: float = 2.0  # never interpolate the RTK track across a longer hole
    phone_max_gap_s: float = 5.0
    frame_tolerance_s: float | None = None  # nearest frame must be this close; default interval/2
    compression_level: int = 4  # gzip level for image datasets; 0 disables
    progress: bool = True


@dataclass
class DriveSummary:
    name: str
    samples: int = 0
    kept: int = 0
    dropped: Counter = field(default_factory=Counter)


@dataclass
class BuildSummary:
    out: Path
    frames: int
    drives: list[DriveSummary]
    notes: list[str]

    def render(self) -> None:
        """Print the kept/dropped table with rich."""
        from rich.console import Console
        from rich.table import Table

        reasons = sorted({r for d in self.drives for r, n in d.dropped.items() if n})
        table = Table(title=f"dataset {self.out} ({self.frames} frames)")
        for col in ["drive", "samples", "kept", *[f"dropped: {r}" for r in reasons]]:
            table.add_column(col, justify="left" if col == "drive" else "right")
        for d in self.drives:
            table.add_row(d.name, str(d.samples), str(d.kept), *[str(d.dropped.get(r, 0)) for r in reasons])
        console = Console(stderr=False)
        console.print(table)
        for note in self.notes:
            console.print(f"note: {note}")


@dataclass(frozen=True)
class _Selected:
    """The frames of one drive that passed every check except the GMP crop."""

    frame_index: np.ndarray
    t: np.ndarray
    lat: np.ndarray
    lon: np.ndarray
    h_acc: np.ndarray
    heading: np.ndarray
    phone_lat: np.ndarray
    phone_lon: np.ndarray


def select_frames(drive: RawDrive, cfg: BuildConfig, summary: DriveSummary) -> _Selected:
    """Sampling, synchronisation and the accuracy filter for one drive (no image work)."""
    start = max(drive.frame_times[0], drive.rtk.t[0])
    end = min(drive.frame_times[-1], drive.rtk.t[-1])
    tol = cfg.frame_tolerance_s if cfg.frame_tolerance_s is not None else cfg.interval_s / 2
    _, frame_index = sample_frames(drive.frame_times, start, end, cfg.interval_s, tol)
    summary.samples = len(frame_index)
    summary.dropped[DROP_NO_FRAME] += int(np.sum(frame_index < 0))
    frame_index = frame_index[frame_index >= 0]
    t = drive.frame_times[frame_index]

    rtk = interpolate_track(drive.rtk, t, cfg.rtk_max_gap_s)
    summary.dropped[DROP_RTK_GAP] += int(np.sum(~rtk.valid))
    accurate = rtk.valid & (rtk.h_acc <= cfg.max_h_acc_m)
    summary.dropped[DROP_H_ACC] += int(np.sum(rtk.valid & ~accurate))

    # Heading: the logger's when it has one, else course over ground; stand-still
    # frames keep the last known course.
    heading = np.where(np.isnan(rtk.heading), course_at(drive.rtk, t), rtk.heading)
    heading = fill_nan_forward(heading)

    if drive.phone is not None:
        phone = interpolate_track(drive.phone, t, cfg.phone_max_gap_s)
        phone_lat = np.where(phone.valid, phone.lat, np.nan)
        phone_lon = np.where(phone.valid, phone.lon, np.nan)
    else:
        phone_lat = phone_lon = np.full(len(t), np.nan)
    k = accurate
    return _Selected(frame_index[k], t[k], rtk.lat[k], rtk.lon[k], rtk.h_acc[k], heading[k],
                     phone_lat[k], phone_lon[k])


def check_coverage(base: BaseImage, drive: RawDrive, sel: _Selected) -> None:
    """Every accepted fix must lie on the base image; otherwise the region is wrong."""
    if len(sel.t) == 0:
        return
    col, row = base.to_pixel(sel.lat, sel.lon)
    outside = (col < 0) | (col > base.width) | (row < 0) | (row > base.height)
    if outside.any():
        i = int(np.argmax(outside))
        b = base.bbox()
        raise DataFormatError(base.path, f"does not cover the track of drive {drive.name}: "
                                         f"{int(outside.sum())} fixes outside, first at t={sel.t[i]:.3f} "
                                         f"lat={sel.lat[i]:.7f} lon={sel.lon[i]:.7f}; image covers "
                                         f"lat {b.min_lat:.6f}..{b.max_lat:.6f}, lon {b.min_lon:.6f}..{b.max_lon:.6f}")


def shared_camera(drives: Sequence[RawDrive]) -> CameraModel | None:
    """The drives' camera: one intrinsics and mount, the pitch as their median and range.
    None when no drive has a camera.json; an error when only some do or they disagree."""
    if all(d.camera is None for d in drives):
        return None
    missing = [d.name for d in drives if d.camera is None]
    if missing:
        raise DataFormatError(drives[0].folder.parent, f"drives {missing} have no camera.json but others do")
    cams = [d.camera for d in drives if d.camera is not None]  # every drive's
    fixed = {(c.width, c.height, c.hfov_deg, c.cy_frac, c.distortion, c.height_m, c.yaw_offset_deg) for c in cams}
    if len(fixed) > 1:
        raise DataFormatError(drives[0].folder.parent, f"the drives' camera.json files disagree on (width, height, "
                                                       f"hfov_deg, cy_frac, distortion, height_m, yaw_offset_deg): "
                                                       f"{sorted(fixed)}")
    pitches = [p for c in cams for p in c.pitch_bounds]
    return cams[0].model_copy(update={
        "pitch_deg": float(np.median([c.pitch_deg for c in cams])), "pitch_range_deg": (min(pitches), max(pitches)),
        "roll_deg": float(np.median([c.roll_deg for c in cams])),
        "height_error_m": max(c.height_error_m for c in cams),
        "attitude_error_deg": max(c.attitude_error_deg for c in cams),
        "yaw_offset_error_deg": max(c.yaw_offset_error_deg for c in cams)})


def _create_datasets(f, cfg: BuildConfig) -> dict:
    w, h = cfg.fpp_size
    g = cfg.gmp_size_px
    gz = {"compression": "gzip", "compression_opts": cfg.compression_level} if cfg.compression_level else {}
    # One image per chunk: windows are read frame by frame in random order.
    ds = {
        "fpp": f.create_dataset("fpp", (0, h, w, 3), np.uint8, maxshape=(None, h, w, 3), chunks=(1, h, w, 3), **gz),
        "gmp": f.create_dataset("gmp", (0, g, g, 3), np.uint8, maxshape=(None, g, g, 3), chunks=(1, g, g, 3), **gz),
    }
    for name, dtype in [("lat", np.float64), ("lon", np.float64), ("t", np.float64), ("h_acc", np.float32),
                        ("heading", np.float32), ("drive", np.int16), ("frame_index", np.int32),
                        ("phone_lat", np.float64), ("phone_lon", np.float64)]:
        ds[name] = f.create_dataset(name, (0,), dtype, maxshape=(None,), chunks=(4096,))
    return ds


def _append(ds: dict, batch: dict[str, list]) -> None:
    n = len(batch["lat"])
    if n == 0:
        return
    start = ds["lat"].shape[0]
    for name, values in batch.items():
        d = ds[name]
        d.resize(start + n, axis=0)
        d[start:start + n] = np.asarray(values, dtype=d.dtype)
        values.clear()


def build_dataset(region_dir: str | Path, drive_dirs: Sequence[str | Path], out: str | Path,
                  cfg: BuildConfig = BuildConfig()) -> BuildSummary:
    import cv2
    import h5py

    from strm.data.progress import progress_bar

    out = Path(out)
    base = load_base_image(region_dir)
    factor = int(np.floor(cfg.gmp_ground_m / cfg.gmp_size_px / base.metres_per_pixel() + 1e-6))
    base = base.downsampled(factor)
    # Parse and validate every drive before the slow part, so a bad log fails fast.
    drives = [load_drive(d) for d in drive_dirs]
    names = [d.name for d in drives]
    if len(set(names)) != len(names):
        raise DataFormatError(out, f"drive folder names must be unique (they are the drive ids): {names}")
    camera = shared_camera(drives)
    summaries = [DriveSummary(d.name) for d in drives]
    selections = [select_frames(d, cfg, s) for d, s in zip(drives, summaries)]
    for d, sel in zip(drives, selections):
        check_coverage(base, d, sel)

    tmp = out.with_name(out.name + ".partial")
    tmp.unlink(missing_ok=True)
    total = 0
    try:
        with h5py.File(tmp, "w") as f:
            ds = _create_datasets(f, cfg)
            bar = progress_bar(total=sum(len(s.t) for s in selections), unit="frame", desc="dataset build",
                               enabled=cfg.progress)
            for drive_id, (drive, sel, summ) in enumerate(zip(drives, selections, summaries)):
                batch: dict[str, list] = {k: [] for k in ds}
                for j, (frame_no, rgb) in enumerate(iter_frames(drive.video, sel.frame_index)):
                    bar.update(1)
                    heading = float(sel.heading[j]) if cfg.heading_up else None
                    gmp = base.crop(float(sel.lat[j]), float(sel.lon[j]), cfg.gmp_ground_m, cfg.gmp_size_px, heading)
                    if gmp is None:
                        summ.dropped[DROP_GMP_EDGE] += 1
                        continue
                    batch["fpp"].append(cv2.resize(rgb, cfg.fpp_size, interpolation=cv2.INTER_AREA))
                    batch["gmp"].append(gmp)
                    for key, src in [("lat", sel.lat), ("lon", sel.lon), ("t", sel.t), ("h_acc", sel.h_acc),
                                     ("heading", sel.heading), ("phone_lat", sel.phone_lat),
                                     ("phone_lon", sel.phone_lon)]:
                        batch[key].append(src[j])
                    batch["drive"].append(drive_id)
                    batch["frame_index"].append(frame_no)
                    summ.kept += 1
                    if len(batch["lat"]) >= 256:
                        _append(ds, batch)
                _append(ds, batch)
                total += summ.kept
            bar.close()
            if total == 0:
                raise DataFormatError(out, "no frame survived the checks; nothing to write "
                                           + "; ".join(f"{s.name}: {dict(s.dropped)}" for s in summaries))
            bbox = base.bbox()
            f.attrs.update({
                "format": FORMAT_NAME,
                "version": FORMAT_VERSION,
                "region_bbox": bbox.as_list(),
                "norm_bbox": bbox.as_list(),
                "gmp_ground_m": cfg.gmp_ground_m,
                "gmp_m_per_px": cfg.gmp_ground_m / cfg.gmp_size_px,
                "gmp_size": [cfg.gmp_size_px, cfg.gmp_size_px],
                "gmp_orientation": "heading-up" if cfg.heading_up else "north-up",
                "fpp_size": [cfg.fpp_size[1], cfg.fpp_size[0]],
                "sample_interval_s": cfg.interval_s,
                "max_h_acc_m": cfg.max_h_acc_m,
                "drives": json.dumps(names),
                "base_image": base.path.name,
                "base_crs": base.crs.to_string(),
                "region_dir": str(Path(region_dir).resolve()),
            })
            if camera is not None:
                f.attrs["camera"] = camera.model_dump_json()
        os.replace(tmp, out)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    notes = [n for d in drives for n in d.notes]
    return BuildSummary(out, total, summaries, notes)

