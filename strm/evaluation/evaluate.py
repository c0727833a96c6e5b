"""Stream-mode evaluation, as the paper measures: a held-out drive's video is fed frame by
frame through `strm.runtime` and the same window buffer the service uses; every streamed frame
gets a fix, scored against RTK with the geodesic distance.

Beside the model: phone GPS (when the drive has it) and retrieval baselines, each answering
with the RTK position of the most similar training frame: by the model's encoder mu, and by
a plain 32-pixel grey thumbnail (what a user would try first), whole or below its top quarter.
A model whose bundle has a latent map is also reported as "head only", and one with a tracker
as "no tracker" (head + latent map), all from the same stream.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np

from strm.data.drive import RawDrive, iter_frames, load_drive
from strm.data.sync import interpolate_track, stream_frames
from strm.runtime import Runtime, StreamLocalizer
from strm.runtime.geo import geodesic_distance_m
from strm.runtime.latent_map import LatentMap
from strm.runtime.thumbnail import GROUND_SKIP_TOP, thumbnails

# ----------------------------------------------------------------------------- retrieval baseline


# Thumbnail baselines: key in DriveResult.baselines -> the share of the frame's top dropped.
THUMBNAIL_BASELINES = {"thumbnail": 0.0, "thumbnail_ground": GROUND_SKIP_TOP}


class Lookup(NamedTuple):
    """A retrieval baseline: its database, how many matches it averages, and what it queries by."""

    database: LatentMap
    k: int
    by: str  # "mu", "place", or a key of THUMBNAIL_BASELINES


def retrieval_maps(runtime: Runtime, dataset_path: str | Path, exclude_drives: Sequence[str],
                   max_frames: int = 20_000) -> dict[str, LatentMap]:
    """The retrieval baselines' databases over the training frames outside `exclude_drives`:
    "retrieval" by encoder mu, "retrieval_place" by the bundle's place descriptor when it has one,
    and one per THUMBNAIL_BASELINES entry by grey thumbnail; each `nearest` answers the most similar
    frame's RTK position."""
    from strm.data.dataset import DriveDataset
    from strm.evaluation.frames import encode_frames, frame_descriptors, frames_outside

    with DriveDataset(dataset_path) as data:
        idx = frames_outside(data, exclude_drives, max_frames)
        out = {"retrieval": LatentMap(encode_frames(runtime, data, idx), data.lat[idx], data.lon[idx])}
        if runtime.manifest.place is not None:
            out["retrieval_place"] = LatentMap(frame_descriptors(runtime, data, idx, "place"), data.lat[idx], data.lon[idx])
        for key, skip in THUMBNAIL_BASELINES.items():
            thumbs = np.concatenate([thumbnails(runtime.preprocess(data.fpp(idx[i:i + 256])), skip)
                                     for i in range(0, len(idx), 256)])
            out[key] = LatentMap(thumbs, data.lat[idx], data.lon[idx])
        return out


# ----------------------------------------------------------------------------- streaming one drive


class Track(NamedTuple):
    """A baseline's answer for each streamed frame, and its error (NaN where not scored)."""

    lat: np.ndarray
    lon: np.ndarray
    error_m: np.ndarray


@dataclass
class DriveResult:
    drive: str
    t: np.ndarray
    rtk_lat: np.ndarray
    rtk_lon: np.ndarray
    rtk_h_acc: np.ndarray
    scored: np.ndarray  # bool: RTK valid and within the accuracy filter
    pred_lat: np.ndarray
    pred_lon: np.ndarray
    reported_m: np.ndarray
    warming: np.ndarray
    error_m: np.ndarray
    # By key: "phone" (when the drive has it), "retrieval", "retrieval_k" (retrieval with the
    # latent map's k-averaging but anywhere in the region, when the model has a map), and the
    # THUMBNAIL_BASELINES.
    baselines: dict[str, Track] = field(default_factory=dict)
    # The same stream scored on the head's own fixes, when the latent map refined the served ones.
    head_only: DriveResult | None = None
    # ... and on the fixes before the tracker (head + latent map), when the bundle has a tracker.
    untracked: DriveResult | None = None
    samples: list = field(default_factory=list)  # (t, fpp uint8, gmp reconstruction uint8, rtk lat, lon)
    simulated: bool = False  # the drive comes from `strm simulate` (its phone track is the simulator's error model)
    lost: np.ndarray | None = None  # bool per fix: the tracker said it was lost (all False without a tracker)


def stream_drive(runtime: Runtime, drive: RawDrive | str | Path, stream_interval_s: float = 1.0,
                 max_h_acc_m: float = 5.0, retrieval: dict[str, LatentMap] | None = None,
                 n_samples: int = 4) -> DriveResult:
    """Feed the drive's video as a continuous stream at `stream_interval_s`; one fix per frame.

    The buffer takes the window at the model's own interval from the frames seen so far,
    exactly as a service session does.
    """
    if not isinstance(drive, RawDrive):
        drive = load_drive(drive)
    wanted, times = stream_frames(drive, stream_interval_s)
    localizer = StreamLocalizer(runtime)
    n = len(wanted)
    served = np.full((n, 3), np.nan)  # lat, lon, reported radius
    head = np.full((n, 3), np.nan)
    untracked = np.full((n, 3), np.nan)
    warming = np.zeros(n, dtype=bool)
    lost = np.zeros(n, dtype=bool)
    lookups: dict[str, Lookup] = {}
    databases = retrieval or {}
    if "retrieval" in databases:
        lookups["retrieval"] = Lookup(databases["retrieval"], 1, "mu")
        if runtime.latent_map is not None and runtime.latent_map.params.descriptor == "mu":
            # So that what the head's prior adds is measured apart from what the averaging adds.
            params = runtime.latent_map.params
            lookups["retrieval_k"] = Lookup(databases["retrieval"].with_params(params), params.k, "mu")
    if "retrieval_place" in databases:
        lookups["retrieval_place"] = Lookup(databases["retrieval_place"], 1, "place")
    for key in THUMBNAIL_BASELINES:
        if key in databases:
            lookups[key] = Lookup(databases[key], 1, key)
    found = {key: np.full((n, 2), np.nan) for key in lookups}
    sample_at = set(np.linspace(n // 4, n - 1, n_samples).astype(int).tolist()) if n and n_samples else set()
    samples = []
    for i, (_, rgb) in enumerate(iter_frames(drive.video, wanted)):
        pixels = runtime.preprocess([rgb])
        mu = runtime.encode(pixels)[0]
        fix = localizer.push(float(times[i]), mu, pixels[0])
        served[i] = fix.lat, fix.lon, fix.h_acc_m
        head[i] = fix.head if fix.head is not None else served[i]
        untracked[i] = fix.untracked if fix.untracked is not None else served[i]
        warming[i] = fix.warming
        lost[i] = fix.lost
        for key, lookup in lookups.items():
            query = (mu if lookup.by == "mu" else runtime.place(pixels)[0] if lookup.by == "place"
                     else thumbnails(pixels, THUMBNAIL_BASELINES[lookup.by])[0])
            found[key][i] = lookup.database.nearest(query, k=lookup.k)[:2]
        if i in sample_at and runtime.manifest.with_recon:
            samples.append((float(times[i]), rgb, localizer.gmp(fix)))
    truth = interpolate_track(drive.rtk, times, max_gap_s=2.0)
    scored = truth.valid & (truth.h_acc <= max_h_acc_m)

    def errors(lat: np.ndarray, lon: np.ndarray, valid: np.ndarray = scored) -> np.ndarray:
        return np.where(valid, geodesic_distance_m(truth.lat, truth.lon, lat, lon), np.nan)

    def result(fixes: np.ndarray) -> DriveResult:
        return DriveResult(drive.name, times, truth.lat, truth.lon, truth.h_acc, scored, fixes[:, 0], fixes[:, 1],
                           fixes[:, 2], warming, errors(fixes[:, 0], fixes[:, 1]))

    out = result(served)
    out.simulated = simulated_drive(drive.folder)
    out.lost = lost
    out.samples = [(t, fpp, gmp, float(np.interp(t, times, truth.lat)), float(np.interp(t, times, truth.lon)))
                   for t, fpp, gmp in samples]
    if runtime.latent_map is not None or runtime.tracker is not None:
        out.head_only = result(head)
    if runtime.tracker is not None:
        out.untracked = result(untracked)
    if drive.phone is not None:
        phone = interpolate_track(drive.phone, times, max_gap_s=5.0)
        lat, lon = np.where(phone.valid, phone.lat, np.nan), np.where(phone.valid, phone.lon, np.nan)
        out.baselines["phone"] = Track(lat, lon, errors(phone.lat, phone.lon, scored & phone.valid))
    for key, latlon in found.items():
        out.baselines[key] = Track(latlon[:, 0], latlon[:, 1], errors(latlon[:, 0], latlon[:, 1]))
    return out


def simulated_drive(folder: Path) -> bool:
    """A drive of a world `strm simulate` wrote (its world.json beside drives/)."""
    world = Path(folder).parent.parent / "world.json"
    if not world.is_file():
        return False
    try:
        import json

        return isinstance(json.loads(world.read_text()).get("drives"), list)
    except (OSError, ValueError, AttributeError):
        return False


# ----------------------------------------------------------------------------- models


class ModelSource(NamedTuple):
    """A bundle to evaluate, the path it was named by (the bundle, or the run it was exported from),
    and what that run recorded (its training `dataset` and `test_drives`; empty for a bare bundle)."""

    path: str
    bundle: Path
    run: dict


@dataclass
class ModelRun:
    label: str  # group, e.g. "transformer"
    path: str
    bundle: Path
    results: list[DriveResult]


def evaluate_models(groups: dict[str, list[ModelSource]], drive_dirs: Sequence[str | Path],
                    stream_interval_s: float = 1.0, max_h_acc_m: float = 5.0, dataset: str | None = None,
                    retrieval: bool = True, progress: bool = True) -> list[ModelRun]:
    """Stream every drive through every model. The baselines (phone GPS, retrieval) ride on
    the first model's stream, so they are scored on exactly the same frames."""
    drives = [load_drive(d) for d in drive_dirs]
    runs: list[ModelRun] = []
    first = True
    for label, models in groups.items():
        for path, bundle, meta in models:
            runtime = Runtime(bundle)
            index = None
            data_path = dataset or meta.get("dataset")
            if first and retrieval and data_path:
                exclude = list(meta.get("test_drives", [])) + [d.name for d in drives]
                index = retrieval_maps(runtime, data_path, exclude)
            results = []
            for drive in _progress(drives, f"{label} {Path(path).name}", progress):
                results.append(stream_drive(runtime, drive, stream_interval_s, max_h_acc_m,
                                            retrieval=index, n_samples=4 if first else 0))
            runs.append(ModelRun(label, str(path), bundle, results))
            first = False
    # Each method with a tracker also without it, and each with a latent map or tracker as its
    # head alone, listed after all served methods.
    for suffix, attr in ((" (no tracker)", "untracked"), (" (head only)", "head_only")):
        for run in [r for r in runs if not r.label.endswith((" (no tracker)", " (head only)"))]:
            if all(getattr(r, attr) is not None for r in run.results):
                runs.append(ModelRun(f"{run.label}{suffix}", run.path, run.bundle, [getattr(r, attr) for r in run.results]))
    return runs


def _progress(items: Iterable, desc: str, enabled: bool):
    from strm.data.progress import progress_bar

    return progress_bar(items, enabled=enabled, desc=desc, leave=False)


def pooled(results: Sequence[DriveResult], attr: str = "error_m") -> np.ndarray:
    arrays = [getattr(r, attr) for r in results if getattr(r, attr) is not None]
    return np.concatenate(arrays) if arrays else np.zeros(0)


def pooled_baseline(results: Sequence[DriveResult], key: str) -> np.ndarray:
    """A baseline's errors over the drives that have it."""
    arrays = [r.baselines[key].error_m for r in results if key in r.baselines]
    return np.concatenate(arrays) if arrays else np.zeros(0)


def environment_diagonal_m(results: Sequence[DriveResult]) -> float:
    """Diagonal of the box the RTK tracks span: the environment actually driven. (The base
    image's box adds margins and would flatter the % figure.)"""
    lat, lon = pooled(results, "rtk_lat"), pooled(results, "rtk_lon")
    ok = np.isfinite(lat) & np.isfinite(lon)
    lat, lon = lat[ok], lon[ok]
    return float(geodesic_distance_m(lat.min(), lon.min(), lat.max(), lon.max()))


def nan_to_none(x: float) -> float | None:
    return None if x is None or (isinstance(x, float) and math.isnan(x)) else x
