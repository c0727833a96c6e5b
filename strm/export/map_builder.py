"""Give a bundle its latent map: the frames its model was trained on, encoded, with their RTK
positions, and the refinement's settings fitted on a validation drive (torch-free).

  add_latent_map(bundle_dir, dataset, exclude_drives, calibration_drives) -> LatentMapSpec

Fitting never sees the drives a model is evaluated on: they are excluded from the map, and
the calibration drive is left out of the map it is scored against, as a test drive would be.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from itertools import product
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from strm.bundle.manifest import LatentMapSpec, MapSettings, read_manifest, sha256_file, write_manifest
from strm.data.dataset import DriveDataset
from strm.evaluation.frames import encode_frames, frame_descriptors, frames_outside
from strm.evaluation.metrics import lpc_auc
from strm.runtime import Runtime, StreamLocalizer
from strm.runtime.geo import geodesic_distance_m
from strm.runtime.latent_map import (
    AGREE_GAP_INTERVALS,
    RADIUS_FLOOR_M,
    LatentMap,
    MapTrack,
    advanced,
    agreeing,
    jump_rates,
    radius_scales,
    similarity_growth,
)

MAP_FILE = "latent_map.npz"
# Tried on the calibration drive; the lowest median error wins. k = 1 is plain nearest-frame
# lookup inside the gate.
K_CHOICES = (1, 2, 4, 8)
TEMPERATURE_CHOICES = (0.002, 0.005, 0.02)
RADIUS_QUANTILE = 0.68


class HeadTrack(NamedTuple):
    """The head's fixes over one calibration drive, streamed without a map."""

    mu: np.ndarray  # (n, D) the frames' descriptors, of the map's kind (the encoder's mu by default)
    lat: np.ndarray  # (n,) head fix
    lon: np.ndarray
    h_acc_m: np.ndarray
    true_lat: np.ndarray  # (n,) RTK
    true_lon: np.ndarray
    t: np.ndarray | None = None  # (n,) the frames' times, ascending (None: no jump rates, every jump unknown)
    frame_interval_s: float | None = None  # the bundle's, for how old a previous fix may be (AGREE_GAP_INTERVALS)


def stream_head(runtime: Runtime, data: DriveDataset, indices: np.ndarray, mu: np.ndarray,
                query: np.ndarray | None = None) -> HeadTrack:
    """One drive's frames, in time order, through the same buffer a stream uses, without a map.
    `query` are their latent-map descriptors when these are not mu."""
    order = np.argsort(data.t[indices], kind="stable")
    indices, mu = indices[order], mu[order]
    query = mu if query is None else query[order]
    localizer = StreamLocalizer(runtime, latent_map=None, tracker=None)
    fixes = [localizer.push_mu(float(data.t[j]), m) for j, m in zip(indices, mu)]
    return HeadTrack(query, np.array([f.lat for f in fixes]), np.array([f.lon for f in fixes]),
                     np.array([f.h_acc_m for f in fixes]), data.lat[indices], data.lon[indices],
                     np.array([f.t for f in fixes]), runtime.frame_interval_s)


def refine_track(track: HeadTrack, latent_map: LatentMap,
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Errors (m), unscaled radii (hypot(spread, RADIUS_FLOOR_M)), best-match similarities (NaN: left
    alone, keeping the head's fix), jump rates (m/s, NaN: unknown) and wobbles (n, len(STEADY_DECAYS))
    (m, NaN: unknown; `wobbles`) of the refined fixes.

    A fix's jump rate is from the drive's previous fix in time order, refined or (where the map left
    it) the head's: the fix a stream was served before it by a bundle without a tracker, read by
    latent_map.jump_rates as the runtime reads it (unknown for the first fix and after a gap of more
    than AGREE_GAP_INTERVALS frame intervals)."""
    lat, lon, radius = track.lat.copy(), track.lon.copy(), track.h_acc_m.copy()
    similarity = np.full(len(lat), np.nan)
    for i, refined in enumerate(latent_map.refine_many(track.mu, track.lat, track.lon, track.h_acc_m)):
        if refined is not None:
            lat[i], lon[i], similarity[i] = refined.lat, refined.lon, refined.similarity
            radius[i] = math.hypot(refined.spread_m, RADIUS_FLOOR_M)
    jump = np.full(len(lat), np.nan)
    if track.t is not None and track.frame_interval_s is not None and len(lat) > 1:
        t = np.asarray(track.t, np.float64)
        jump[1:] = jump_rates(t[1:] - t[:-1], lat[:-1], lon[:-1], lat[1:], lon[1:],
                              AGREE_GAP_INTERVALS * track.frame_interval_s)
    return geodesic_distance_m(track.true_lat, track.true_lon, lat, lon), radius, similarity, jump, \
        wobbles(track, lat, lon)


def wobbles(track: HeadTrack, lat: np.ndarray, lon: np.ndarray) -> np.ndarray:
    """(n, len(STEADY_DECAYS)) metres each fix (lat, lon) of the drive and those before it stray from a
    steady course, for each decay: the root of the mean square latent_map.advanced keeps, as the
    runtime reads it over the fixes a stream is served (NaN: unknown)."""
    out = np.full((len(lat), len(STEADY_DECAYS)), np.nan)
    if track.t is None or track.frame_interval_s is None:
        return out
    max_gap_s = AGREE_GAP_INTERVALS * track.frame_interval_s
    for j, decay in enumerate(STEADY_DECAYS):
        course: MapTrack | None = None
        for i, (t, la, lo) in enumerate(zip(np.asarray(track.t, np.float64), lat, lon)):
            course = advanced(course, float(t), float(la), float(lo), max_gap_s, decay)
            out[i, j] = math.sqrt(course.wobble_ms)
    return out


# Candidate thresholds of a confident match: quantiles of the calibration drives' best-match similarity.
CONFIDENCE_QUANTILES = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6)
SPLIT_MARGIN = 0.8  # two radius scales replace one only where they lower its interval score this much
# Slopes tried for a scale that grows as the best match looks less alike (radius_similarity_slope).
SIMILARITY_SLOPES = (2.0, 5.0, 10.0, 20.0, 40.0)
# Candidate speeds up to which consecutive fixes agree (agree_speed_mps), m/s: a fixed list, doubling,
# from a walk at a frame a second to a car at ten. The right place's consecutive fixes move at the
# camera's speed plus their errors over the frame interval; a lookup on a look-alike street jumps tens to
# hundreds of metres. (Quantiles of the calibration jump rates fall on either side of the gap between
# the two: a fixed ladder has a rung in it.)
AGREE_SPEEDS_MPS = (2.0, 4.0, 8.0, 16.0, 32.0, 64.0, 128.0, 256.0, 512.0)
# Candidate weights of the newest fix in the course's wobble (steady_decay): from a memory of about ten
# fixes to the last fix's residual alone.
STEADY_DECAYS = (0.1, 0.3, 1.0)
# With this many calibration days a radius model is chosen by how well it covers a day it was not fitted on.
HELD_OUT_DAYS = 3
COVERAGE_MARGIN = 0.01  # and another model replaces one scale only where it misses by this much less
# The agreement models read the stream as well as the frame, and are many (each speed alone and with each
# slope): they replace the model kept from the others only where they miss by this many standard errors
# of a day's share less (sqrt(q (1 - q) / fixes a day), at least COVERAGE_MARGIN). Fitted to jumps that
# say nothing, the best of them came out under the model kept from the others by up to 1.2 standard
# errors in synthetic worlds of 600 fixes a day (30 worlds each of three kinds), and once by 2 in a
# world of 1,500 a day whose error the two-scale split fits only roughly (a random split with its own
# scales hedges between them); tests/strm/runtime/test_latent_map.py holds a few of those worlds.
AGREEMENT_MARGIN_SE = 1.5
# The MapSettings fields a radius model sets (every model sets all of them, None where it does not use one).
RADIUS_FIELDS = ("radius_scale", "confident_similarity", "unsure_radius_scale", "radius_similarity_slope",
                 "agree_speed_mps", "jump_radius_scale", "steady_radius_scale", "steady_decay", "steady_reads_spread")


AGREEMENT_PREFIX = "one scale where a fix agrees with the last"  # the agreement models' names begin so
STEADY_PREFIX = "a scale of the course's wobble"  # and the steady ones so


class RadiusFit(NamedTuple):
    scales: dict  # MapSettings' RADIUS_FIELDS
    model: str  # which radius model was kept
    held_out_coverage: dict  # {day: share within the radius fitted on the other days}, {} with too few days
    held_out_rms: dict | None = None  # {model: RMS of its held-out shares about RADIUS_QUANTILE}, None: too few days


def _scale(ratio: np.ndarray) -> float:
    """The scale that puts RADIUS_QUANTILE of these error-to-spread ratios within it (never 0: matches
    that land exactly still report a radius)."""
    return max(float(np.quantile(ratio, RADIUS_QUANTILE)), 1e-3)


def _model(**fields) -> dict:
    return {**dict.fromkeys(RADIUS_FIELDS), "steady_reads_spread": False, **fields}


class StreamReads(NamedTuple):
    """What a radius model may read of each refined fix's stream, beside its own match: (n,) arrays."""

    jump: np.ndarray  # m/s from the previous served fix (NaN: unknown)
    spread: np.ndarray  # m, the matches' spread
    wobble: np.ndarray  # (n, len(STEADY_DECAYS)) m, the course's wobble for each decay (NaN: unknown)

    def take(self, rows: np.ndarray) -> StreamReads:
        return StreamReads(self.jump[rows], self.spread[rows], self.wobble[rows])

    def wobble_of(self, scales: dict) -> np.ndarray | None:
        decay = scales.get("steady_decay")
        return None if decay is None else self.wobble[:, STEADY_DECAYS.index(decay)]


def _one_scale(ratio: np.ndarray, similarity: np.ndarray, reads: StreamReads) -> dict:
    return _model(radius_scale=_scale(ratio))


def _sloped_scale(slope: float):
    """The model whose scale grows by exp(slope x (1 - similarity)): a look-alike place's match is
    less alike than the right place's, by degrees rather than at one threshold."""
    def fit(ratio: np.ndarray, similarity: np.ndarray, reads: StreamReads) -> dict:
        return _model(radius_scale=_scale(ratio / similarity_growth(slope, similarity)), radius_similarity_slope=slope)
    return fit


def _two_scales(threshold: float):
    """The model that splits the fixes at this best-match similarity, each side with the scale that
    covers RADIUS_QUANTILE of its own."""
    def fit(ratio: np.ndarray, similarity: np.ndarray, reads: StreamReads) -> dict | None:
        sure = similarity >= threshold
        if sure.sum() < 10 or (~sure).sum() < 10:
            return None
        return _model(radius_scale=_scale(ratio[sure]), confident_similarity=threshold,
                      unsure_radius_scale=_scale(ratio[~sure]))
    return fit


def _agreement(speed: float, slope: float | None = None):
    """The model that splits the fixes at this jump rate from their stream's previous fix (an unknown
    jump counts as one over it), each side with the scale that covers RADIUS_QUANTILE of its own: a
    look-alike place's lookup rarely continues along the route. With `slope`, the scale of the fixes
    that jump grows by exp(slope x (1 - similarity)) as in _sloped_scale."""
    rule = MapSettings(agree_speed_mps=speed, jump_radius_scale=1.0)

    def fit(ratio: np.ndarray, similarity: np.ndarray, reads: StreamReads) -> dict | None:
        agree = agreeing(rule, reads.jump)
        if agree.sum() < 10 or (~agree).sum() < 10:
            return None
        growth = similarity_growth(slope, similarity)
        return _model(radius_scale=_scale(ratio[agree]), agree_speed_mps=speed,
                      jump_radius_scale=_scale((ratio / growth)[~agree]), radius_similarity_slope=slope)
    return fit


def _steady(decay: float, reads_spread: bool, slope: float | None = None):
    """The model whose radius is a scale of the course's wobble (hypot with the floor, and with the
    spread where `reads_spread`), for the fixes whose wobble is known; the rest get one scale of their
    spread: a look-alike place's lookup leaves the course, and the right place's fixes wobble about it
    by about their error, whatever the day's weather. With `slope`, both grow by exp(slope x (1 -
    similarity)) as in _sloped_scale: a look-alike street whose lookups continue along the route wobbles
    little, but its matches look less alike."""
    column = STEADY_DECAYS.index(decay)

    def fit(ratio: np.ndarray, similarity: np.ndarray, reads: StreamReads) -> dict | None:
        wobble = reads.wobble[:, column]
        known = np.isfinite(wobble)
        if known.sum() < 10:
            return None
        grown = ratio / similarity_growth(slope, similarity)
        base = np.hypot(RADIUS_FLOOR_M, wobble[known])
        if reads_spread:
            base = np.hypot(base, reads.spread[known])
        errors = grown[known] * np.hypot(reads.spread[known], RADIUS_FLOOR_M)
        rest = _scale(grown[~known]) if (~known).sum() >= 10 else _scale(grown)
        return _model(radius_scale=rest, steady_radius_scale=_scale(errors / base), steady_decay=decay,
                      steady_reads_spread=reads_spread, radius_similarity_slope=slope)
    return fit


def radius_models(similarity: np.ndarray, jump: np.ndarray | None = None, wobble: np.ndarray | None = None) -> dict:
    """The radius models tried, by name: one scale; two, split at each CONFIDENCE_QUANTILES of
    `similarity` (the thresholds fixed here, so that a model is the same on every subset it is fitted
    to); one that grows with each of SIMILARITY_SLOPES as the match looks less alike; and, given the
    fixes' `jump` rates (m/s, NaN: unknown), two split at each of AGREE_SPEEDS_MPS, alone and with each
    slope on the fixes that jump (where a side holds fewer than 10 fixes, the model is left out); and,
    given their course's `wobble`, a scale of it at each of STEADY_DECAYS, with and without the spread,
    alone and grown by each slope."""
    thresholds = np.clip(np.quantile(similarity, CONFIDENCE_QUANTILES), -1.0, 1.0) if len(similarity) else []
    models = {"one scale": _one_scale,
              **{f"two scales, split at similarity {t:.3f} (the {q:.0%} quantile)": _two_scales(float(t))
                 for q, t in zip(CONFIDENCE_QUANTILES, thresholds)},
              **{f"a scale growing as exp({b:g} x (1 - similarity))": _sloped_scale(b) for b in SIMILARITY_SLOPES}}
    if jump is not None and np.isfinite(jump).any():
        for v in AGREE_SPEEDS_MPS:
            agree = f"{AGREEMENT_PREFIX} (a jump of at most {v:g} m/s)"
            models[f"{agree}, another where not"] = _agreement(v)
            for b in SIMILARITY_SLOPES:
                models[f"{agree}, another growing as exp({b:g} x (1 - similarity)) where not"] = _agreement(v, b)
    if wobble is not None and np.isfinite(wobble).any():
        for decay in STEADY_DECAYS:
            for reads_spread in (False, True):
                spread = " and the spread" if reads_spread else ""
                course = f"{STEADY_PREFIX}{spread} (the newest fix weighing {decay:g})"
                models[course] = _steady(decay, reads_spread)
                for b in SIMILARITY_SLOPES:
                    models[f"{course}, growing as exp({b:g} x (1 - similarity))"] = _steady(decay, reads_spread, b)
    return models


def _reads_stream(name: str) -> bool:
    return name.startswith((AGREEMENT_PREFIX, STEADY_PREFIX))


def agreement_margin(days: np.ndarray) -> float:
    """How much less an agreement model must miss the held-out days by (RMS of their shares) than the
    model kept from the others: AGREEMENT_MARGIN_SE standard errors of a day's share at its median
    number of fixes, at least COVERAGE_MARGIN."""
    per_day = float(np.median(np.unique(days, return_counts=True)[1]))
    return max(COVERAGE_MARGIN, AGREEMENT_MARGIN_SE * math.sqrt(RADIUS_QUANTILE * (1.0 - RADIUS_QUANTILE) / per_day))


def _covered(scales: dict, ratio: np.ndarray, similarity: np.ndarray, reads: StreamReads) -> np.ndarray:
    return ratio <= radius_scales(MapSettings(**scales), similarity, reads.jump, reads.spread, reads.wobble_of(scales))


def fit_radius_scales(errors: np.ndarray, radii: np.ndarray, similarity: np.ndarray,
                      day: np.ndarray | None = None, jump: np.ndarray | None = None,
                      wobble: np.ndarray | None = None) -> RadiusFit:
    """The radius scale(s) that put RADIUS_QUANTILE of the refined fixes (finite `similarity`) within
    their radius: one for all; one for the fixes whose best match is at least `confident_similarity`
    alike and one for the rest (each covering RADIUS_QUANTILE of its own); one that grows as
    exp(radius_similarity_slope x (1 - similarity)); or one for the fixes whose `jump` rate from their
    stream's previous fix (m/s, NaN or None: unknown) is at most `agree_speed_mps` and another
    (`jump_radius_scale`, perhaps grown by the slope) for the rest; or one of each fix's course's
    `wobble` (n, len(STEADY_DECAYS)), m, NaN or None: unknown (`steady_radius_scale`; radius_models).

    With `day` (each fix's calibration drive) naming at least HELD_OUT_DAYS days, the model kept is the
    one whose scales, fitted on all days but one, best cover that day (the RMS of each left-out day's
    share within the radius about RADIUS_QUANTILE): what a new day gets, weather and all, not what the
    pooled days get; another model replaces one scale only where it misses by COVERAGE_MARGIN less, and an
    agreement model the model so kept only where it misses by AGREEMENT_MARGIN_SE standard errors less
    (`agreement_margin`). With fewer days, by the interval score (the radius, plus how far a fix lies outside
    it over 1 - RADIUS_QUANTILE), where two scales split by similarity must beat one by SPLIT_MARGIN: one
    or two days cannot show whether a sloped scale or the agreement split carries to a new day."""
    found = np.isfinite(similarity)
    ratio = (errors / np.maximum(radii, 1e-6))[found]
    similarity = similarity[found]
    jump = np.full(len(similarity), np.nan) if jump is None else np.asarray(jump, np.float64)[found]
    wobble = np.full((len(similarity), len(STEADY_DECAYS)), np.nan) if wobble is None \
        else np.asarray(wobble, np.float64).reshape(len(found), len(STEADY_DECAYS))[found]
    reads = StreamReads(jump, np.sqrt(np.maximum(radii[found] ** 2 - RADIUS_FLOOR_M ** 2, 0.0)), wobble)
    one = _one_scale(ratio, similarity, reads)
    if len(ratio) < 20:
        return RadiusFit(one, "one scale", {})
    days = None if day is None else np.asarray(day)[found]
    if days is not None and len(np.unique(days)) >= HELD_OUT_DAYS:
        coverage, misfit = {}, {}
        models = radius_models(similarity, jump, wobble)
        for name, model in models.items():
            shares = {}
            for d in np.unique(days):
                rest = days != d
                scales = model(ratio[rest], similarity[rest], reads.take(rest))
                if scales is None:
                    break
                shares[str(d)] = float(np.mean(_covered(scales, ratio[~rest], similarity[~rest], reads.take(~rest))))
            else:
                coverage[name] = shares
                misfit[name] = float(np.sqrt(np.mean((np.array(list(shares.values())) - RADIUS_QUANTILE) ** 2)))
        frame_only = {n: v for n, v in misfit.items() if not _reads_stream(n)}
        name = min(frame_only, key=frame_only.__getitem__)
        if misfit[name] > misfit["one scale"] - COVERAGE_MARGIN:
            name = "one scale"
        of_stream = {n: v for n, v in misfit.items() if _reads_stream(n)}
        if of_stream:
            best = min(of_stream, key=of_stream.__getitem__)
            if of_stream[best] < misfit[name] - agreement_margin(days):
                name = best
        return RadiusFit(models[name](ratio, similarity, reads), name, coverage[name], misfit)

    def score(scale: np.ndarray) -> float:
        reported = scale * radii[found]
        return float(np.mean(reported + np.maximum(errors[found] - reported, 0.0) / (1.0 - RADIUS_QUANTILE)))

    best, best_name = one, "one scale"
    # Two scales fit any sample a little better than one: they must earn it by a clear margin.
    best_size = SPLIT_MARGIN * score(np.full(len(ratio), one["radius_scale"]))
    # One or two days cannot show whether a sloped scale carries to a new day: only the split is tried.
    for name, model in [(n, m) for n, m in radius_models(similarity).items() if n.startswith("two scales")]:
        scales = model(ratio, similarity, reads)
        if scales is None:
            continue
        size = score(radius_scales(MapSettings(**scales), similarity))
        if size < best_size:
            best, best_name, best_size = scales, name, size
    return RadiusFit(best, best_name, {})


def retrieval_track(track: HeadTrack, latent_map: LatentMap) -> np.ndarray:
    """Errors (m) of the plain retrieval baseline over the track: the nearest frame anywhere."""
    nearest = np.array([latent_map.nearest(mu)[:2] for mu in track.mu])
    return geodesic_distance_m(track.true_lat, track.true_lon, nearest[:, 0], nearest[:, 1])


class Tried(NamedTuple):
    """One (k, temperature) over the calibration drives: the median error and refine_track's arrays."""

    median: float
    errors: np.ndarray
    radii: np.ndarray
    similarity: np.ndarray
    jump: np.ndarray
    wobble: np.ndarray


def calibrate(tracks: list[tuple[HeadTrack, LatentMap]], refine: bool | None = None,
              keep: Sequence[str] = ()) -> tuple[MapSettings, dict]:
    """Pick k and the temperature (those not named in `keep`: the maps' own values) by the median error
    over the calibration drives, then the radius scale that puts RADIUS_QUANTILE of them within the
    reported radius. With `refine` None the map refines fixes only if that beats the head's median there."""
    head_errors = np.concatenate([geodesic_distance_m(t.true_lat, t.true_lon, t.lat, t.lon) for t, _ in tracks])
    retrieval_errors = np.concatenate([retrieval_track(t, m) for t, m in tracks])
    tried: dict[tuple[int, float], Tried] = {}
    given = tracks[0][1].params
    k_choices = (given.k,) if "k" in keep else K_CHOICES
    temperatures = (given.temperature,) if "temperature" in keep else TEMPERATURE_CHOICES
    for k, temperature in product(k_choices, temperatures):
        if k == 1 and temperature != temperatures[0]:
            continue  # one match: the temperature changes nothing
        params = tracks[0][1].params.model_copy(update={"k": k, "temperature": temperature})
        runs = [refine_track(t, m.with_params(params)) for t, m in tracks]
        errors = np.concatenate([run[0] for run in runs])
        tried[(k, temperature)] = Tried(float(np.median(errors)), errors, *(np.concatenate([run[j] for run in runs])
                                                                           for j in (1, 2, 3, 4)))
    (k, temperature), (median, errors, radii, similarity, jump, wobble) = min(tried.items(),
                                                                               key=lambda kv: kv[1].median)
    day = np.concatenate([np.full(len(t.lat), i) for i, (t, _) in enumerate(tracks)])
    radius = fit_radius_scales(errors, radii, similarity, day if len(tracks) >= HELD_OUT_DAYS else None, jump, wobble)
    head_median = float(np.median(head_errors))
    report = {
        "frames": int(len(errors)),
        "head_median_m": round(head_median, 3),
        "retrieval_median_m": round(float(np.median(retrieval_errors)), 3),
        "refined_median_m": round(median, 3),
        "refined_auc": round(lpc_auc(errors), 4),
        "tried": {f"k={kk} t={tt:g}": round(v.median, 3) for (kk, tt), v in tried.items()},
        "radius_model": radius.model,
    }
    if radius.held_out_coverage:  # in the order of `tracks`, as report["drives"] names them
        report["held_out_day_coverage"] = [round(radius.held_out_coverage[str(i)], 3) for i in range(len(tracks))]
    if radius.held_out_rms:  # every model tried, as the held-out days scored it (the smallest is kept)
        report["held_out_rms"] = {name: round(v, 4) for name, v in sorted(radius.held_out_rms.items(),
                                                                          key=lambda kv: kv[1])}
    refine = median < head_median if refine is None else refine
    return tracks[0][1].params.model_copy(update={"k": k, "temperature": temperature, **radius.scales,
                                                  "refine": refine}), report


def calibration_drives(data: DriveDataset, extra: dict) -> list[str]:
    """The drives the served fix's settings are fitted on: held out of training, so that what is
    fitted there (the radius scales, the map's settings, keeping the tracker) is what a new day
    gets. The run's validation drives when validation held out whole drives; else its test drives
    that this dataset holds. None when the run trained on every drive of the dataset (the
    defaults are kept, and nothing is fitted)."""
    if extra.get("val_drives"):
        return [d for d in extra["val_drives"] if d in data.drives]
    return [d for d in extra.get("test_drives", []) if d in data.drives]


DESCRIPTORS = ("mu", "thumbnail", "place")


def add_latent_map(bundle_dir: str | Path, dataset: str | Path, exclude_drives: Sequence[str] = (),
                   calibration_drives: Sequence[str] = (), descriptor: str = "auto",
                   refine: bool | None = None, fixed: dict | None = None) -> LatentMapSpec:
    """Write `latent_map.npz` into the bundle and describe it in the manifest.

    The map holds every frame of the dataset outside `exclude_drives` (the test drives), looked
    up by `descriptor` ("mu", "thumbnail", "place" (the bundle's place.onnx), or "auto": whichever
    refines the calibration drives better by the AUC, of those the bundle has; mu without a calibration
    drive), with its RTK position and heading. It refines the head's fixes when
    `refine`, or with None when that beats the head on the calibration drives (otherwise it only
    seeds a tracker). `fixed` MapSettings fields (k, temperature, the gates) are kept as given and never
    fitted. With no calibration drive the defaults are kept, and the radius is not fitted."""
    bundle_dir = Path(bundle_dir)
    runtime = Runtime(bundle_dir)
    if descriptor not in DESCRIPTORS + ("auto",):
        raise ValueError(f"descriptor must be one of {DESCRIPTORS + ('auto',)}, got {descriptor!r}")
    if descriptor == "place" and runtime.manifest.place is None:  # before any frame is encoded
        raise ValueError("the place descriptor needs a place graph in the bundle (strm export --place RUN_DIR)")
    with DriveDataset(dataset) as data:
        mapped = frames_outside(data, exclude_drives)
        if len(mapped) == 0:
            raise ValueError(f"{dataset}: no frames left for a latent map once {list(exclude_drives)} are excluded")
        mu = encode_frames(runtime, data, mapped)
        heading = data.heading[mapped].astype(np.float64)
        heading = None if not np.isfinite(heading).all() else heading
        # Calibration drives the map holds are left out of it while they are streamed (a fold each);
        # drives held out of the map (and of training) are streamed against the whole map.
        calibration = [name for name in calibration_drives if name in data.drives
                       and len(data.indices_of_drive(name)) and int(np.sum(data.drive[mapped] != data.drives.index(name)))]
        held_out = {name: data.indices_of_drive(name) for name in calibration
                    if not np.any(data.drive[mapped] == data.drives.index(name))}
        held_mu = {name: encode_frames(runtime, data, idx) for name, idx in held_out.items()}
        available = tuple(k for k in DESCRIPTORS if k != "place" or runtime.manifest.place is not None)
        kinds = available if descriptor == "auto" and calibration else (("mu",) if descriptor == "auto" else (descriptor,))
        fitted = {}
        for kind in kinds:
            keys = frame_descriptors(runtime, data, mapped, kind, mu)
            base = MapSettings(**{**(fixed or {}), "descriptor": kind})
            params = base
            report: dict[str, Any] = {"drives": calibration}
            folds = []
            for name in calibration:
                inside = data.drive[mapped] == data.drives.index(name)
                if name in held_out:
                    idx, m = held_out[name], held_mu[name]
                    folds.append((stream_head(runtime, data, idx, m, frame_descriptors(runtime, data, idx, kind, m)),
                                  LatentMap(keys, data.lat[mapped], data.lon[mapped], base)))
                    continue
                folds.append((stream_head(runtime, data, mapped[inside], mu[inside], keys[inside]),
                              LatentMap(keys[~inside], data.lat[mapped[~inside]], data.lon[mapped[~inside]], base)))
            if folds:
                params, found = calibrate(folds, refine, keep=tuple(fixed or ()))
                report.update(found)
            elif refine is not None:
                params = params.model_copy(update={"refine": refine})
            fitted[kind] = (keys, params, report)
        # By the AUC rather than the median: a descriptor whose lookups jump now and then to a
        # look-alike place can have the better median and the worse fixes.
        kind = max(fitted, key=lambda k: fitted[k][2].get("refined_auc", 0.0))
        keys, params, report = fitted[kind]
        if len(fitted) > 1:
            report["descriptors_tried"] = {k: {"refined_median_m": v[2].get("refined_median_m"),
                                               "refined_auc": v[2].get("refined_auc")} for k, v in fitted.items()}
        latent_map = LatentMap(keys, data.lat[mapped], data.lon[mapped], params, heading)
    return attach_latent_map(bundle_dir, latent_map, report)


def attach_latent_map(bundle_dir: str | Path, latent_map: LatentMap, calibration: dict | None = None) -> LatentMapSpec:
    """Write the map into the bundle and list it, with its settings, in the manifest."""
    bundle_dir = Path(bundle_dir)
    path = latent_map.save(bundle_dir / MAP_FILE)
    spec = LatentMapSpec(file=MAP_FILE, frames=len(latent_map), **latent_map.params.model_dump(include=set(MapSettings.model_fields)),
                         calibration=calibration or {})
    manifest = read_manifest(bundle_dir)
    write_manifest(bundle_dir, manifest.model_copy(update={
        "latent_map": spec, "files": {**manifest.files, MAP_FILE: sha256_file(path)}}))
    return spec
