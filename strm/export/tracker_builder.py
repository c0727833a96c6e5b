"""Give a bundle its tracker: the region's image as a ground map, the training drives' camera,
the ground's heights from a DEM (any CRS), and the tracker's settings with the radius fitted on
a drive held out of training (torch-free).

  add_tracker(bundle_dir, dataset, region_dir, exclude_drives, calibration_drives, dem=...) -> TrackerSettings

As for the latent map, fitting never sees the drives a model is evaluated on, and the
calibration drive is left out of the latent map the tracker draws its proposals from.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from strm.bundle.errors import DataFormatError
from strm.bundle.manifest import (
    GroundMapSpec,
    TerrainSpec,
    TrackerSettings,
    TrackerSpec,
    read_manifest,
    sha256_file,
    write_manifest,
)
from strm.data.dataset import DriveDataset
from strm.data.drive import iter_frames, load_drive
from strm.data.sync import interpolate_track, stream_frames
from strm.evaluation.frames import frames_outside
from strm.evaluation.metrics import lpc_auc
from strm.export.map_builder import MAP_FILE
from strm.runtime import Runtime, StreamLocalizer
from strm.runtime.geo import geodesic_distance_m
from strm.runtime.ground_map import GroundMap
from strm.runtime.latent_map import LatentMap
from strm.runtime.terrain import GroundHeights
from strm.runtime.tracker import Tracker

# What a camera's height makes of the ground it registers (strm export --tracker-profile):
# - aerial: the whole view is ground, and the whole map is searched when lost;
# - street: a camera a metre or two up sees the road ahead in a thin band, and buildings, cars and
#   people above it. Only the road within max_range_m is compared (what lies further is mostly not
#   road, and each pixel spans metres of it), on a finer grid (the markings' correlation peak is
#   under a metre wide), and the map is never searched whole: a street's markings look alike across
#   the city. Where the camera is, and which way it looks along a street, comes from the place
#   descriptor instead: the latent map's proposals and the appearance likelihood (sequence matching).
TRACKER_PROFILES: dict[str, dict] = {
    "aerial": {},
    "street": {"global_search": False, "max_range_m": 20.0, "sample_step_px": 2, "search_step_m": 1.0,
               "appearance_gain": 10.0},
}
STREET_LEVEL_M = 5.0  # auto: cameras this close to the ground or closer try the street profile too


def tracker_profiles(name: str, camera) -> list[str]:
    """The profiles export tries, on the validation drive, for a profile name or "auto": the aerial one,
    and for a camera STREET_LEVEL_M or less above the ground the street one too."""
    if name == "auto":
        return ["aerial", "street"] if camera is not None and camera.height_m <= STREET_LEVEL_M else ["aerial"]
    if name not in TRACKER_PROFILES:
        raise ValueError(f"unknown tracker profile {name!r}; choose from auto, {', '.join(TRACKER_PROFILES)}")
    return [name]


def calibrated_auc(bundle_dir: str | Path) -> float:
    """The validation drive's AUC as add_tracker measured it for the bundle's tracker (kept or dropped); -1 if none."""
    m = read_manifest(bundle_dir)
    calibration = m.tracker.calibration if m.tracker is not None else \
        (m.latent_map.calibration.get("tracker") if m.latent_map is not None else None)
    return float(calibration.get("tracked_auc", -1.0)) if calibration else -1.0


GROUND_MAP_FILE = "ground_map.npz"
TERRAIN_FILE = "terrain.npz"
GROUND_MAP_RES_M = 0.5
TERRAIN_RES_M = 1.0
RADIUS_QUANTILE = 0.68


def build_ground_map(region_dir: str | Path, res_m: float = GROUND_MAP_RES_M) -> GroundMap:
    """The region's base image, grey, reprojected (rasterio, area-averaged) onto the azimuthal
    equidistant projection about its centre at res_m metres per pixel."""
    import cv2
    import rasterio.warp
    from affine import Affine
    from rasterio.crs import CRS

    from strm.data.geo import load_base_image

    base = load_base_image(region_dir)
    box = base.bbox()
    lat0, lon0 = (box.min_lat + box.max_lat) / 2, (box.min_lon + box.max_lon) / 2
    local = CRS.from_proj4(f"+proj=aeqd +lat_0={lat0} +lon_0={lon0} +datum=WGS84 +units=m")
    src_crs = CRS.from_wkt(base.crs.to_wkt())
    left, bottom = base.transform @ (0, base.height)
    right, top = base.transform @ (base.width, 0)
    x0, y_min, x_max, y0 = rasterio.warp.transform_bounds(src_crs, local, min(left, right), min(bottom, top),
                                                          max(left, right), max(bottom, top))
    width, height = int(np.ceil((x_max - x0) / res_m)), int(np.ceil((y0 - y_min) / res_m))
    grey = cv2.cvtColor(base.rgb, cv2.COLOR_RGB2GRAY)
    out = np.zeros((height, width), np.uint8)
    rasterio.warp.reproject(grey, out, src_transform=base.transform, src_crs=src_crs,
                            dst_transform=Affine(res_m, 0.0, x0, 0.0, -res_m, y0), dst_crs=local,
                            resampling=rasterio.warp.Resampling.average)
    spec = GroundMapSpec(file=GROUND_MAP_FILE, centre_lat=lat0, centre_lon=lon0, res_m=res_m, x0=x0, y0=y0,
                         width=width, height=height)
    return GroundMap(out, spec)


def build_terrain(dem: str | Path, spec: GroundMapSpec, res_m: float = TERRAIN_RES_M) -> GroundHeights:
    """A DEM GeoTIFF in any CRS (heights in metres), resampled (rasterio, bilinear) onto the ground
    map's local metres at res_m, over the ground map's extent; holes are filled from the nearest
    known height. A DEM that misses the ground map's extent altogether is refused."""
    import rasterio
    import rasterio.warp
    from affine import Affine
    from rasterio.crs import CRS
    from rasterio.errors import RasterioIOError

    dem = Path(dem)
    local = CRS.from_proj4(f"+proj=aeqd +lat_0={spec.centre_lat} +lon_0={spec.centre_lon} +datum=WGS84 +units=m")
    width = int(np.ceil(spec.width * spec.res_m / res_m))
    height = int(np.ceil(spec.height * spec.res_m / res_m))
    out = np.full((height, width), np.nan, np.float32)
    try:
        with rasterio.open(dem) as src:
            if src.crs is None:
                raise DataFormatError(dem, "a DEM needs a CRS")
            source = f"{dem.name} ({src.crs.to_string()})"
            rasterio.warp.reproject(rasterio.band(src, 1), out, dst_transform=Affine(res_m, 0, spec.x0, 0, -res_m, spec.y0),
                                    dst_crs=local, dst_nodata=np.nan, resampling=rasterio.warp.Resampling.bilinear)
    except RasterioIOError as exc:
        raise DataFormatError(dem, f"cannot be read by rasterio: {exc}") from exc
    known = np.isfinite(out)
    if not known.any():
        raise DataFormatError(dem, "does not cover the ground map")
    if not known.all():
        from scipy import ndimage

        _, (rows, cols) = ndimage.distance_transform_edt(~known, return_indices=True)
        out = out[rows, cols]
    terrain = TerrainSpec(file=TERRAIN_FILE, res_m=res_m, x0=spec.x0, y0=spec.y0, width=width, height=height,
                          min_m=float(out.min()), max_m=float(out.max()), source=source)
    return GroundHeights(out.astype(np.float32), terrain)


def fit_radius(errors_m: np.ndarray, spread_m: np.ndarray, fixed_m: np.ndarray,
               quantiles: tuple[float, float] = (RADIUS_QUANTILE, 0.95)) -> tuple[float, float]:
    """(scale, floor) for found fixes' radius = scale x hypot(spread, floor), so that `quantiles[0]`
    of all fixes lie within 1 x their radius and, as nearly as the floor allows, `quantiles[1]`
    within 2 x. Fixes with a finite `fixed_m` (the lost ones) keep that radius."""
    fixed = np.isfinite(fixed_m)
    best: tuple[float, float, float] | None = None
    for floor in np.geomspace(0.05, 10.0, 41):
        base = np.hypot(spread_m, floor)
        scale = fit_radius_scale(errors_m, np.where(fixed, 1.0, base), fixed, 0.0, quantiles[0],
                                 fixed_m=np.where(fixed, fixed_m, np.nan))
        radius = np.where(fixed, fixed_m, scale * base)
        miss = abs(float(np.mean(errors_m <= 2 * radius)) - quantiles[1])
        if best is None or miss < best[0] - 1e-9:
            best = (miss, scale, float(floor))
    assert best is not None  # the grid of floors is not empty
    return best[1], best[2]


def fit_radius_scale(errors_m: np.ndarray, spread_m: np.ndarray, lost: np.ndarray, lost_radius_m: float,
                     quantile: float = RADIUS_QUANTILE, fixed_m: np.ndarray | None = None) -> float:
    """The scale that puts `quantile` of the fixes within their reported radius
    (radius = scale x spread, at least lost_radius_m while lost, or `fixed_m` where that is
    finite), by bisection."""
    def share(scale: float) -> float:
        radius = np.where(lost, np.maximum(scale * spread_m, lost_radius_m), scale * spread_m)
        if fixed_m is not None:
            radius = np.where(np.isfinite(fixed_m), fixed_m, radius)
        return float(np.mean(errors_m <= radius))

    lo, hi = 1e-3, 1e4
    for _ in range(60):
        mid = np.sqrt(lo * hi)
        lo, hi = (mid, hi) if share(mid) < quantile else (lo, mid)
    return float(hi)


def _track(runtime: Runtime, latent_map: LatentMap | None, tracker: Tracker, times: np.ndarray,
           images) -> tuple[np.ndarray, ...]:
    """Frames (time order, RGB or dataset FPP) through head, latent map and tracker as a stream:
    lat, lon, spread, radius, lost and the (lat, lon) before the tracker, per frame."""
    localizer = StreamLocalizer(runtime, latent_map=latent_map, tracker=tracker)
    lat, lon, spread, radius = (np.full(len(times), np.nan) for _ in range(4))
    lost = np.ones(len(times), bool)
    before = np.full((len(times), 2), np.nan)
    for i, image in enumerate(images):
        pixels = runtime.preprocess([image])
        fix = localizer.push(float(times[i]), runtime.encode(pixels)[0], pixels[0])
        state = localizer.tracker_state
        assert state is not None, "the localizer has the tracker"
        lat[i], lon[i], radius[i] = fix.lat, fix.lon, fix.h_acc_m
        before[i] = fix.untracked[:2] if fix.untracked is not None else (fix.lat, fix.lon)
        spread[i] = state.spread_m if fix.untracked is not None else np.nan
        lost[i] = fix.untracked is None or tracker.is_lost(state)
    return lat, lon, spread, radius, lost, before


def _scored(true_lat, true_lon, tracked: tuple[np.ndarray, ...], keep: np.ndarray | slice = slice(None)) -> dict:
    lat, lon, spread, radius, lost, before = (a[keep] for a in tracked)
    return {"errors": geodesic_distance_m(true_lat, true_lon, lat, lon), "spread": spread, "lost": lost,
            "radius": radius, "untracked_errors": geodesic_distance_m(true_lat, true_lon, before[:, 0], before[:, 1])}


def track_drive(runtime: Runtime, data: DriveDataset, indices: np.ndarray, latent_map: LatentMap | None,
                tracker: Tracker) -> dict[str, np.ndarray]:
    """One drive's dataset frames in time order through head, latent map and tracker, as a stream."""
    order = indices[np.argsort(data.t[indices], kind="stable")]
    tracked = _track(runtime, latent_map, tracker, data.t[order], (data.fpp([j])[0] for j in order))
    return _scored(data.lat[order], data.lon[order], tracked)


def raw_drive_folder(data: DriveDataset, drive: str) -> Path | None:
    """The recorded drive a dataset's drive was built from, where the world keeps its usual layout
    (WORLD/region beside WORLD/drives/NAME, docs/data-format.md); None when it is not at hand."""
    if not data.info.region_dir:
        return None
    folder = Path(data.info.region_dir).parent / "drives" / drive
    return folder if (folder / "frames.csv").is_file() else None


def track_raw_drive(runtime: Runtime, folder: Path, interval_s: float, latent_map: LatentMap | None,
                    tracker: Tracker, max_h_acc_m: float = 5.0) -> dict[str, np.ndarray]:
    """As track_drive, from the drive's video as a stream sends it: every frame at `interval_s`,
    also those a dataset drops (RTK worse than `max_h_acc_m`), which are fed but not scored. The
    tracker must come through the stretches without a fix as it will when served."""
    drive = load_drive(folder)
    wanted, times = stream_frames(drive, interval_s)
    tracked = _track(runtime, latent_map, tracker, times, (rgb for _, rgb in iter_frames(drive.video, wanted)))
    truth = interpolate_track(drive.rtk, times, max_gap_s=2.0)
    scored = truth.valid & (truth.h_acc <= max_h_acc_m)
    return _scored(truth.lat[scored], truth.lon[scored], tracked, scored)


def add_tracker(bundle_dir: str | Path, dataset: str | Path, region_dir: str | Path | None = None,
                exclude_drives: Sequence[str] = (), calibration_drives: Sequence[str] = (),
                settings: TrackerSettings = TrackerSettings(), force: bool = True,
                dem: str | Path | None = None, profile: str = "aerial") -> TrackerSpec | None:
    """Write `ground_map.npz` (and, with a DEM, `terrain.npz`) into the bundle and add camera,
    ground map, terrain and tracker to the manifest.

    The camera is the dataset's (its drives' camera.json); the region folder is `region_dir`,
    by default the one the dataset was built from. On the calibration drives (held out of
    training) the radius is fitted, and without `force` the tracker is kept only if it localises
    them better (AUC at 20 m) than the fixes before it (`profile` names where `settings` started,
    TRACKER_PROFILES); otherwise the bundle is left without it
    (the figures go into the latent map's `calibration` as "tracker") and None returned."""
    bundle_dir = Path(bundle_dir)
    with DriveDataset(dataset) as data:
        camera = data.info.camera
        if camera is None:
            raise DataFormatError(Path(dataset), "has no camera model: its drives had no camera.json, so the tracker "
                                                 "cannot project frames onto the ground")
        region = Path(region_dir or data.info.region_dir or "")
        if not region.is_dir():
            raise DataFormatError(region, "region folder not found (pass --region)")
        ground_map = build_ground_map(region)
        ground_map.save(bundle_dir / GROUND_MAP_FILE)
        files = {GROUND_MAP_FILE: sha256_file(bundle_dir / GROUND_MAP_FILE)}
        terrain = None
        if dem is not None:
            terrain = build_terrain(dem, ground_map.spec)
            terrain.save(bundle_dir / TERRAIN_FILE)
            files[TERRAIN_FILE] = sha256_file(bundle_dir / TERRAIN_FILE)
        before = read_manifest(bundle_dir)
        write_manifest(bundle_dir, before.model_copy(update={
            "camera": camera, "ground_map": ground_map.spec, "tracker": TrackerSpec(**settings.model_dump()),
            "terrain": None if terrain is None else terrain.spec, "files": {**before.files, **files}}))
        runs, streamed = [], []
        runtime = Runtime(bundle_dir)
        assert runtime.tracker is not None and runtime.ground_map is not None, "the manifest written above has both"
        for name in calibration_drives:
            if name not in data.drives:
                continue
            inside = data.indices_of_drive(name)
            if len(inside) == 0:
                continue
            latent_map = _map_without(runtime, data, exclude_drives, name)
            tracker = Tracker(settings, runtime.tracker.camera, runtime.ground_map, latent_map, runtime.terrain)
            folder = raw_drive_folder(data, name)
            streamed += [name] if folder is not None else []
            runs.append((name, track_drive(runtime, data, inside, latent_map, tracker) if folder is None else
                         track_raw_drive(runtime, folder, data.info.sample_interval_s, latent_map, tracker)))
    if not runs:
        return read_manifest(bundle_dir).tracker
    joined = {key: np.concatenate([r[key] for _, r in runs]) for key in runs[0][1]}
    ok = np.isfinite(joined["errors"])
    errors, untracked, lost = joined["errors"][ok], joined["untracked_errors"][ok], joined["lost"][ok]
    spread = np.where(np.isfinite(joined["spread"][ok]), joined["spread"][ok], settings.lost_radius_m)
    # A found fix's radius is scale x hypot(spread, floor), both fitted here; a lost fix reports its own
    # (which covers where the particles are), and counts with it.
    fixed = np.where(lost, joined["radius"][ok], np.nan)
    scale, floor = fit_radius(errors, spread, fixed) if (~lost).any() else (settings.radius_scale,
                                                                            settings.radius_floor_m)
    radius = np.where(lost, fixed, scale * np.hypot(spread, floor))
    calibration: dict[str, Any] = {"profile": profile, "drives": [name for name, _ in runs], "frames": int(ok.sum()),
                   "streamed_from_video": streamed,
                   "tracked_median_m": round(float(np.median(errors)), 3), "tracked_auc": round(lpc_auc(errors), 4),
                   "untracked_median_m": round(float(np.median(untracked)), 3),
                   "untracked_auc": round(lpc_auc(untracked), 4),
                   "tracked_p90_m": round(float(np.quantile(errors, 0.9)), 3),
                   "untracked_p90_m": round(float(np.quantile(untracked, 0.9)), 3),
                   "lost_share": round(float(np.mean(lost)), 4),
                   "within_1x": round(float(np.mean(errors <= radius)), 4),
                   "within_2x": round(float(np.mean(errors <= 2 * radius)), 4)}
    calibration["kept"] = bool(force or calibration["tracked_auc"] >= calibration["untracked_auc"])
    if not calibration["kept"]:
        # The camera stays (a fact about the drives), and so does the evidence, beside the latent
        # map's own calibration: why this bundle has no tracker.
        (bundle_dir / GROUND_MAP_FILE).unlink()
        (bundle_dir / TERRAIN_FILE).unlink(missing_ok=True)
        update = {"camera": camera}
        if before.latent_map is not None:
            update["latent_map"] = before.latent_map.model_copy(
                update={"calibration": {**before.latent_map.calibration, "tracker": calibration}})
        write_manifest(bundle_dir, before.model_copy(update=update))
        return None
    spec = TrackerSpec(**{**settings.model_dump(), "radius_scale": scale, "radius_floor_m": floor,
                          "calibration": calibration})
    write_manifest(bundle_dir, read_manifest(bundle_dir).model_copy(update={"tracker": spec}))
    return spec


def _map_without(runtime: Runtime, data: DriveDataset, exclude_drives: Sequence[str], drive: str) -> LatentMap | None:
    """The bundle's latent map less one drive's frames (its rows are the dataset's frames outside
    the test drives, in dataset order); the whole map when the drive is not in it (a drive held out
    of the map, or of another dataset than the map's)."""
    lm = runtime.latent_map
    if lm is None or not (runtime.bundle_dir / MAP_FILE).is_file():
        return None
    mapped = frames_outside(data, exclude_drives)
    if drive not in data.drives or not np.any(data.drive[mapped] == data.drives.index(drive)):
        return lm
    if len(mapped) != len(lm):
        raise ValueError(f"the latent map holds {len(lm)} frames, the dataset {len(mapped)} outside the test drives")
    keep = data.drive[mapped] != data.drives.index(drive)
    return LatentMap(lm.descriptors[keep], lm.lat[keep], lm.lon[keep], lm.params,
                     None if lm.heading is None else lm.heading[keep])
