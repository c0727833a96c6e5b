"""One fix per frame: the step shared by `strm evaluate` and the service's sessions."""

from __future__ import annotations

import enum
import math
from typing import Final, NamedTuple, cast

import numpy as np

from strm.bundle.errors import ModelOutputNotFinite
from strm.runtime.buffer import Window, WindowBuffer
from strm.runtime.engine import Runtime
from strm.runtime.latent_map import AGREE_GAP_INTERVALS, LatentMap, MapTrack, RefinedFix, advanced, as_track
from strm.runtime.slots import SlotBuffer, SlotWindow, StepCaches
from strm.runtime.tracker import Prior, TrackedFix, Tracker, TrackerFrame, TrackerState


class Fix(NamedTuple):
    t: float
    lat: float
    lon: float
    h_acc_m: float  # radius expected to hold 68 % of fixes
    norm: tuple[float, float]  # normalised (lat, lon) in the model's box
    warming: bool
    fill: int  # frames in the window that produced this fix
    latent: np.ndarray  # (D,) decoder input for this fix's GMP
    # The head's own (lat, lon, h_acc_m) when the latent map or the tracker changed this fix, else None.
    head: tuple[float, float, float] | None = None
    # The fix before the tracker (the head's, refined by the latent map) when the tracker made this one.
    untracked: tuple[float, float, float] | None = None
    heading_deg: float | None = None  # the tracker's camera heading, clockwise from true north
    # The tracker has not (yet) found itself: the fix is its best guess, and h_acc_m covers where it may be.
    lost: bool = False
    warming_reason: str = ""  # the window's reason (Window.reason): frames too sparse to fill it


class FromBundle(enum.Enum):
    """The latent map or tracker the runtime's bundle carries, if any (`Runtime.latent_map`,
    `Runtime.tracker`): the default, where None means none at all."""

    BUNDLE = "bundle"


FROM_BUNDLE: Final = FromBundle.BUNDLE


def finite_fix(fix: Fix) -> bool:
    """Everything a fix carries out (position, accuracy, the decoder's latent) is finite."""
    return (math.isfinite(fix.lat) and math.isfinite(fix.lon) and math.isfinite(fix.h_acc_m)
            and math.isfinite(fix.norm[0]) and math.isfinite(fix.norm[1]) and bool(np.isfinite(fix.latent).all()))


def finite_rows(values: np.ndarray) -> np.ndarray:
    """(N, ...) -> (N,) bool: the rows with no NaN or infinity."""
    return np.isfinite(values.reshape(len(values), -1)).all(axis=1)


def new_buffer(runtime: Runtime, **overrides) -> WindowBuffer | SlotBuffer:
    """The history a stream keeps for this model: slots for a slots-mode head, else a sliding buffer."""
    kind = SlotBuffer if runtime.slots else WindowBuffer
    return kind(runtime.seq_len, runtime.frame_interval_s, runtime.latent_dim, **overrides)


def head_outputs(runtime: Runtime, windows: list[Window | SlotWindow], buffers: list | None = None,
                 step_caches: StepCaches | None = None) -> list[tuple]:
    """Per window, the head's (coords (2,), coord_logvar (2,), latent (D,)) for its last row.

    Sliding windows: one head call per window length. Slots-mode windows with slots: the slots'
    prefix comes from the window's buffer (`SlotBuffer.cached_prefix`) when it was computed from the same
    slots, else one prefix call per slot count for all that need one (and it is kept there); then
    one step call per slot count for all of them, over the caches stacked by `step_caches` (a
    worker's, kept between its batches) if given. Equal to head(slots + newest) (tests prove it)."""
    results: list[tuple | None] = [None] * len(windows)
    by_len: dict[int, list[int]] = {}
    for i, window in enumerate(windows):
        stepped = runtime.slots and window.fill > 1
        by_len.setdefault(window.fill if not stepped else -window.fill, []).append(i)
    for group, idx in by_len.items():
        if group > 0:  # the whole window through head.onnx
            offsets = np.stack([cast("SlotWindow", windows[i]).offsets for i in idx]) if runtime.slots else None
            out = runtime.head(np.stack([windows[i].mu for i in idx]), offsets)
            for b, i in enumerate(idx):
                results[i] = (out.coords[b, -1], out.coord_logvar[b, -1], out.latent[b, -1])
            continue
        stepped_windows = cast("list[SlotWindow]", [windows[i] for i in idx])  # slots-mode windows with slots
        caches = _prefixes(runtime, stepped_windows, [buffers[i] if buffers else None for i in idx])
        if step_caches is not None:
            cache, rows = step_caches.stack(caches)
        else:
            cache, rows = np.concatenate(caches, axis=runtime.cache_batch_axis), list(range(len(idx)))
        mu = np.empty((len(idx), runtime.latent_dim), np.float32)  # in the stack's row order
        offset = np.empty(len(idx), np.float32)
        for r, w in zip(rows, stepped_windows):
            mu[r], offset[r] = w.newest, w.offsets[-1]
        out = runtime.step(mu, offset, cache)
        for r, i in zip(rows, idx):
            results[i] = (out.coords[r, 0], out.coord_logvar[r, 0], out.latent[r, 0])
    return results  # type: ignore[return-value]  # each window's entry is filled above


def _prefixes(runtime: Runtime, windows: list[SlotWindow], buffers: list) -> list[np.ndarray]:
    """Each window's slot prefix, (..., 1, ...) on the cache's batch axis: reused from its buffer when
    the key matches; else, where the buffer built the prefix of all its slots but the newest ahead
    (build_ahead), that one extended by the newest slot, in one step call for all of them; else
    computed in one call for all the others (the same key once). The buffers keep what is built."""
    axis = runtime.cache_batch_axis
    caches: list[np.ndarray | None] = [None] * len(windows)
    todo: dict[tuple, list[int]] = {}
    extend: dict[int, list[int]] = {}  # id(buffer) -> its windows, whose prefix is its ahead + one slot
    ahead: dict[int, np.ndarray] = {}  # id(buffer) -> its prefix built ahead
    for i, (window, buf) in enumerate(zip(windows, buffers)):
        kept = buf.cached_prefix(window.key) if buf is not None else None
        if kept is not None:
            caches[i] = kept
            continue
        built_ahead = buf.ahead_prefix(window.key) if buf is not None and window.key is not None else None
        if built_ahead is not None:
            extend.setdefault(id(buf), []).append(i)
            ahead[id(buf)] = built_ahead
        else:
            todo.setdefault((id(buf), window.key) if buf is not None else (i,), []).append(i)
    if extend:
        first = [idx[0] for idx in extend.values()]
        built = runtime.extend(np.stack([windows[i].slot_mu[-1] for i in first]),
                               np.array([windows[i].offsets[-2] for i in first]),
                               np.concatenate([ahead[key] for key in extend], axis=axis))
        for b, idx in enumerate(extend.values()):
            one = np.take(built, [b], axis=axis)
            for i in idx:
                caches[i] = one
            buffers[idx[0]].keep_extended(windows[idx[0]].key, one)
    if todo:
        first = [idx[0] for idx in todo.values()]
        built = runtime.prefix(np.stack([windows[i].slot_mu for i in first]),
                               np.stack([windows[i].offsets[:-1] for i in first]))
        for b, idx in enumerate(todo.values()):
            one = np.take(built, [b], axis=axis)
            for i in idx:
                caches[i] = one
            buf = buffers[idx[0]]
            if buf is not None and windows[idx[0]].key is not None:
                buf.keep_prefix(windows[idx[0]].key, one)
    return caches  # type: ignore[return-value]  # each window's entry is filled above


def build_ahead(runtime: Runtime, buf) -> bool:
    """The next cell's prefix less its newest slot (SlotBuffer.ahead), in one prefix call, for a
    stream's idle time: the grid's advance then costs one step call for the new slot (_prefixes)
    instead of a prefix over every slot on the crossing frame. Returns whether it ran the model:
    False when the ahead prefix is already there, and for a buffer or a bundle with nothing to build
    ahead (sliding windows, a step without token_cache)."""
    if not (isinstance(buf, SlotBuffer) and runtime.slots and runtime.extends_cache):
        return False
    slots = buf.slots_to_build_ahead()
    if not slots:
        return False
    mu, offsets = buf.slot_rows(slots)
    buf.keep_ahead(slots, runtime.prefix(mu[None], offsets[None]))
    return True


def fixes_from_heads(runtime: Runtime, times, windows: list[Window | SlotWindow],
                     heads: list[tuple]) -> list[Fix | ModelOutputNotFinite]:
    """Per window, its head_outputs row (coords, logvar (2,), latent (D,)) -> Fix, or ModelOutputNotFinite
    where any of it is NaN or infinite. The box's arithmetic runs once for the whole batch."""
    if not heads:
        return []
    coords = np.stack([h[0] for h in heads]).astype(np.float64)  # (N, 2)
    lat, lon = runtime.to_latlon(coords)
    h_acc = runtime.accuracy_m(np.stack([h[1] for h in heads]))
    finite = (np.isfinite(lat) & np.isfinite(lon) & np.isfinite(h_acc) & np.isfinite(coords).all(axis=1)
              & finite_rows(np.stack([h[2] for h in heads])))
    return [Fix(t=float(times[i]), lat=float(lat[i]), lon=float(lon[i]), h_acc_m=float(h_acc[i]),
                norm=(float(coords[i, 0]), float(coords[i, 1])), warming=window.warming, fill=window.fill,
                latent=heads[i][2], warming_reason=window.reason)
            if finite[i] else ModelOutputNotFinite(runtime.ref, "head") for i, window in enumerate(windows)]


def _moved(runtime: Runtime, fix: Fix, lat: float, lon: float, h_acc_m: float, **extra) -> Fix:
    norm = runtime.from_latlon(lat, lon)
    return fix._replace(lat=float(lat), lon=float(lon), h_acc_m=float(h_acc_m), norm=(float(norm[0]), float(norm[1])),
                        head=fix.head or (fix.lat, fix.lon, fix.h_acc_m), **extra)


def tracker_frame(fix: Fix, state: TrackerState, pixels: np.ndarray, query: np.ndarray | None,
                  sims: np.ndarray | None, prior: Prior | None = None) -> TrackerFrame:
    """What the tracker takes for this frame: the fix's time and the head's fix beside the frame."""
    head = fix.head or (fix.lat, fix.lon, fix.h_acc_m)
    return TrackerFrame(state, fix.t, pixels, query, head, prior, sims)


def tracked_fix(runtime: Runtime, fix: Fix, tracked: TrackedFix | None) -> Fix:
    """The fix as the tracker has it after this frame (unchanged until the tracker has started)."""
    if tracked is None:
        return fix
    return _moved(runtime, fix, tracked.lat, tracked.lon, tracked.h_acc_m, heading_deg=tracked.heading_deg,
                  untracked=(fix.lat, fix.lon, fix.h_acc_m), lost=tracked.lost)


def fixes_for_windows(runtime: Runtime, times, windows: list[Window | SlotWindow],
                      latent_map: LatentMap | FromBundle | None = FROM_BUNDLE, pixels: np.ndarray | None = None,
                      trackers: list[TrackerState | None] | None = None,
                      tracker: Tracker | FromBundle | None = FROM_BUNDLE, buffers: list | None = None,
                      step_caches: StepCaches | None = None, priors: list[Prior | None] | None = None,
                      previous: list[tuple | None] | None = None) -> list[Fix | ModelOutputNotFinite]:
    """The head over many windows at once (e.g. of many sessions): head_outputs (with each window's
    buffer in `buffers`, a slots-mode head reuses the buffer's cached prefix; `step_caches`: see there),
    then each fix refined by the latent map (FROM_BUNDLE: the bundle's own, if any; None: none),
    then tracked by the tracker over each frame's encoder input `pixels` (N, 3, h, w) with its
    stream's state in `trackers` (updated in place; None entries are left alone), with the client's
    prior position for each frame, if any, in `priors`.

    `previous`: each window's stream's track before this batch (`followed_track` of its last served
    fix; or that fix, (t, lat, lon, ...); or None), which a map whose radius reads the stream
    (MapSettings.agree_speed_mps, steady_radius_scale) measures the refined fix's jump and wobble
    from (LatentMap.agreed; counted while at most AGREE_GAP_INTERVALS frame intervals old).
    Windows of one stream share their buffer (`buffers[i]` the same object): the later one's previous
    fix is the earlier one's served fix (after the tracker), as if they came one at a time.

    Equivalent to running each window alone; the service's micro-batcher uses it. The tracker updates
    the batch's streams side by side (Tracker.update_many: their poses projected and scored together),
    a round per frame of a stream in the batch.

    A window whose head, latent-map refinement or tracker gives NaN or infinity gets a
    ModelOutputNotFinite in its place instead of a Fix (naming the model and the stage); its
    tracker state is left as it was before that frame.
    """
    latent_map = runtime.latent_map if latent_map is FROM_BUNDLE else latent_map
    tracker = runtime.tracker if tracker is FROM_BUNDLE else tracker
    queries = sims = None
    if latent_map is not None:
        mu = np.stack([w.newest for w in windows]) if windows else np.zeros((0, runtime.latent_dim), np.float32)
        queries = runtime.descriptors(latent_map.params.descriptor, mu, pixels)
        if queries is not None and tracker is not None and trackers is not None and tracker.needs_similarities:
            # the tracker reads the frame's similarity to every mapped frame: one product per frame,
            # shared with the refinement; otherwise the gated search compares only the frames near
            # the fix, and the tracker's proposals ask the map's similarity index
            sims = [latent_map.similarities(q) for q in queries]
    fixes = fixes_from_heads(runtime, times, windows, head_outputs(runtime, windows, buffers, step_caches))
    refined: list[RefinedFix | None] = [None] * len(fixes)
    if queries is not None and latent_map is not None:
        # the whole batch's gated searches at once: their cost is array calls, not arithmetic
        heads = [(i, fix) for i, fix in enumerate(fixes) if isinstance(fix, Fix)]
        if heads:
            rows = [i for i, _ in heads]
            for i, r in zip(rows, latent_map.refine_many(queries[rows], [f.lat for _, f in heads],
                                                         [f.lon for _, f in heads], [f.h_acc_m for _, f in heads],
                                                         None if sims is None else [sims[i] for i in rows])):
                refined[i] = r
    tracking = tracker is not None and trackers is not None and pixels is not None
    max_gap_s = AGREE_GAP_INTERVALS * runtime.frame_interval_s
    served: dict[int, MapTrack] = {}  # id(buffer) -> its stream's track after its fix of an earlier round

    def _before(i: int):
        """Window i's stream's track before its fix: after its frame of an earlier round, else as the batch began."""
        stream = id(buffers[i]) if buffers is not None and buffers[i] is not None else None
        if stream is not None and stream in served:
            return served[stream]
        return previous[i] if previous is not None else None

    # Rounds: a stream's k-th frame of the batch goes in round k, after its earlier ones (a stream is its buffer
    # and its tracker state), so that each round's tracker updates run side by side, one frame per stream.
    rounds: dict[int, list[int]] = {}
    last: dict[tuple[str, int], int] = {}
    for i in range(len(fixes)):
        keys = [("buffer", id(buffers[i]))] if buffers is not None and buffers[i] is not None else []
        if tracking and trackers is not None and trackers[i] is not None:
            keys.append(("tracker", id(trackers[i])))
        k = max((last[key] + 1 for key in keys if key in last), default=0)
        for key in keys:
            last[key] = k
        rounds.setdefault(k, []).append(i)
    for k in sorted(rounds):
        updates: list[tuple[int, Fix, TrackerState]] = []
        for i in rounds[k]:
            fix = fixes[i]
            if not isinstance(fix, Fix):
                continue
            found = refined[i]
            if found is not None and latent_map is not None:
                r = latent_map.agreed(found, fix.t, _before(i), max_gap_s)
                fix = _moved(runtime, fix, r.lat, r.lon, r.h_acc_m)
                if not finite_fix(fix):
                    fixes[i] = ModelOutputNotFinite(runtime.ref, "latent map")
                    continue
            fixes[i] = fix
            state = trackers[i] if trackers is not None and tracking else None
            if state is not None:
                updates.append((i, fix, state))
        if updates and tracker is not None and pixels is not None:
            kept = [state.copy() for _, _, state in updates]  # a few small arrays each
            frames = [tracker_frame(fix, state, pixels[i], None if queries is None else queries[i],
                                    None if sims is None else sims[i], priors[i] if priors else None)
                      for i, fix, state in updates]
            for (i, fix, state), before_state, tracked in zip(updates, kept, tracker.update_many(frames)):
                moved = tracked_fix(runtime, fix, tracked)
                if not (finite_fix(moved) and _finite_state(state)):  # the filter is put back as it was
                    state.restore(before_state)
                    fixes[i] = ModelOutputNotFinite(runtime.ref, "tracker")
                else:
                    fixes[i] = moved
        for i in rounds[k]:
            fix = fixes[i]
            if isinstance(fix, Fix) and buffers is not None and buffers[i] is not None:
                served[id(buffers[i])] = followed_track(runtime, _before(i), fix, latent_map)
    return fixes


def followed_track(runtime: Runtime, previous, fix: Fix,
                   latent_map: LatentMap | FromBundle | None = FROM_BUNDLE) -> MapTrack:
    """The stream's track (`previous`: a MapTrack, its last served fix (t, lat, lon, ...), or None)
    after its served `fix`, as the map's radius reads it (LatentMap.followed): what a caller keeps
    and passes to its next batch's `fixes_for_windows(previous=...)`."""
    latent_map = runtime.latent_map if latent_map is FROM_BUNDLE else latent_map
    max_gap_s = AGREE_GAP_INTERVALS * runtime.frame_interval_s
    if latent_map is None:
        return advanced(as_track(previous), fix.t, fix.lat, fix.lon, max_gap_s, 1.0)
    return latent_map.followed(previous, fix.t, fix.lat, fix.lon, max_gap_s)


def _finite_state(state: TrackerState) -> bool:
    return all(v is None or bool(np.isfinite(v).all()) for v in (state.particles, state.logw, state.estimate))


def gmp_images(runtime: Runtime, fixes: list[Fix]) -> np.ndarray:
    """(N, Hg, Wg, 3) uint8 RGB reconstructions for the fixes, in one decoder call."""
    images = []
    for img in checked_gmp_images(runtime, fixes):
        if isinstance(img, ModelOutputNotFinite):
            raise img
        images.append(img)
    return np.stack(images)


def checked_gmp_images(runtime: Runtime, fixes: list[Fix]) -> list[np.ndarray | ModelOutputNotFinite]:
    """Per fix, its (Hg, Wg, 3) uint8 reconstruction, or ModelOutputNotFinite where the decoder gave NaN or infinity."""
    gmp = runtime.decode(np.stack([f.latent for f in fixes]))
    ok = finite_rows(gmp)
    images = runtime.gmp_to_uint8(np.where(ok[:, None, None, None], gmp, 0.0))
    return [img if good else ModelOutputNotFinite(runtime.ref, "decoder (GMP)") for img, good in zip(images, ok)]


class StreamLocalizer:
    """Runtime + WindowBuffer (+ the tracker's state) for one stream. `push` is the step after
    (batched) encoding; without the frame's pixels only the head and a mu-keyed latent map run."""

    def __init__(self, runtime: Runtime, buffer: WindowBuffer | SlotBuffer | None = None,
                 latent_map: LatentMap | FromBundle | None = FROM_BUNDLE,
                 tracker: Tracker | FromBundle | None = FROM_BUNDLE,
                 seed: int = 0):
        self.runtime = runtime
        self.buffer = buffer if buffer is not None else new_buffer(runtime)  # an empty buffer is falsy
        self.latent_map = runtime.latent_map if latent_map is FROM_BUNDLE else latent_map
        self.tracker = runtime.tracker if tracker is FROM_BUNDLE else tracker
        self.tracker_state = self.tracker.new_state(seed) if self.tracker is not None else None
        self.track: MapTrack | None = None  # the fixes served so far, as the map's radius reads them

    def push_frame(self, t: float, frame_rgb: np.ndarray, prior: Prior | None = None) -> Fix:
        pixels = self.runtime.preprocess([frame_rgb])
        return self.push(t, self.runtime.encode(pixels)[0], pixels[0], prior=prior)

    def push_mu(self, t: float, mu: np.ndarray) -> Fix:
        return self.push(t, mu)

    def push(self, t: float, mu: np.ndarray, pixels: np.ndarray | None = None, prior: Prior | None = None) -> Fix:
        """One frame by its mu (D,) and, for the tracker and thumbnail maps, its encoder input (3, h, w);
        `prior` is the client's belief of where it is, for the tracker.
        Raises ModelOutputNotFinite (and keeps nothing of the frame) where the model gives NaN or infinity."""
        if not np.isfinite(mu).all():
            raise ModelOutputNotFinite(self.runtime.ref, "encoder")
        self.buffer.add(t, mu)
        fix = fixes_for_windows(self.runtime, [t], [self.buffer.window_at(t)], self.latent_map,
                                pixels=None if pixels is None else pixels[None], trackers=[self.tracker_state],
                                tracker=self.tracker, buffers=[self.buffer], priors=[prior],
                                previous=[self.track])[0]
        if isinstance(fix, ModelOutputNotFinite):
            raise fix
        self.track = followed_track(self.runtime, self.track, fix, self.latent_map)
        return fix

    def gmp(self, fix: Fix) -> np.ndarray:
        """(Hg, Wg, 3) uint8 RGB reconstruction of the satellite view at this fix."""
        return gmp_images(self.runtime, [fix])[0]
