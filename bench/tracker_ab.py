"""An older tracker against this one, in one process, on the same inputs (timings on a loaded machine
are only comparable so): the bench bundle's held-out drive lock-step through StreamLocalizer records
what the tracker is given each frame; both trackers are then fed those frames, interleaved frame by
frame, each with the stages of its own time (bench/suite.py's StageTimer). Then many sessions (each
its own seed, the recorded frames from its own offset, timed after `--warm` frames): the older one a
session at a time, this one a session at a time and through Tracker.update_many, which must agree.

    git show af69cb9:strm/runtime/tracker.py > /tmp/old_tracker.py
    python bench/tracker_ab.py /tmp/old_tracker.py --frames 60 --sessions 64 --timed 5 --warm 10
    # an older projection too: --old-projection /tmp/old_projection.py (git show REV:strm/runtime/projection.py)

The older module is loaded beside strm.runtime's own (it imports the same camera, ground map and
terrain modules), so it must be one these still serve.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "bench"))
sys.path.insert(0, str(REPO))


def load_module(name: str, path: str):
    spec = importlib.util.spec_from_file_location(name, path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def load_old(path: str, projection_path: str | None = None):
    """The older tracker module; with `projection_path`, importing the older strm/runtime/projection.py
    in place of this one's (restored after)."""
    if projection_path is None:
        return load_module("old_tracker", path)
    import strm.runtime.projection as current

    sys.modules["strm.runtime.projection"] = load_module("old_projection", projection_path)
    try:
        return load_module("old_tracker", path)
    finally:
        sys.modules["strm.runtime.projection"] = current


def main() -> int:
    import suite
    import tracked as tk
    from strm.runtime import Runtime, StreamLocalizer
    from strm.runtime.projection import GroundProjection
    from strm.runtime.tracker import GlobalSearch, Tracker

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("old_tracker", help="an older strm/runtime/tracker.py")
    ap.add_argument("--old-projection", help="the older strm/runtime/projection.py it imports, where this one's differs")
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--sessions", type=int, default=64)
    ap.add_argument("--timed", type=int, default=5, help="frames timed per session")
    ap.add_argument("--warm", type=int, default=10, help="frames per session before the timed ones")
    args = ap.parse_args()
    old_mod = load_old(args.old_tracker, args.old_projection)
    t = tk.tracked_bundle(REPO / "artifacts" / "bench-suite")
    rt = Runtime(t.bundle, intra_op_threads=1)
    new = rt.tracker
    old = old_mod.Tracker(new.settings, new.camera, new.ground_map, rt.latent_map, new.terrain)
    out: dict = {"load_avg_at_start": list(os.getloadavg())}

    recorded = []
    plain = Tracker.update_many

    def recording(self, frames):
        recorded.extend(f._replace(state=None) for f in frames)
        return plain(self, frames)

    Tracker.update_many = recording
    try:
        loc = StreamLocalizer(rt)
        for when, frame in zip(t.times[:args.frames], t.rgb[:args.frames]):
            loc.push_frame(when, frame)
    finally:
        Tracker.update_many = plain

    stages = {(old_mod.Tracker, "ground_points"): "old: projection", (old_mod.Tracker, "scores"): "old: correlation",
              (old_mod.GlobalSearch, "candidates"): "old: global search", (old_mod.Tracker, "update"): "old: the rest",
              (GroundProjection, "pixels"): "new: projection", (GroundProjection, "correlations"): "new: correlation",
              (Tracker, "score_many"): "new: correlation", (GlobalSearch, "candidates"): "new: global search",
              (Tracker, "update_many"): "new: the rest"}
    timer = suite.StageTimer(stages).install()
    old_state, new_state = old.new_state(0), new.new_state(0)
    took = {"old": [], "new": []}
    try:
        for f in recorded:
            given = (f.t, f.pixels, f.query, f.head, f.prior, f.sims)
            a = time.perf_counter()
            old.update(old_state, *given)
            b = time.perf_counter()
            new.update(new_state, *given)
            took["old"].append(b - a)
            took["new"].append(time.perf_counter() - b)
    finally:
        timer.remove()
    w = suite.TRACKER_WARM
    lock = {k: np.array(v) * 1000.0 for k, v in took.items()}
    out["lock_step"] = {"frames": len(recorded), **{f"{k}_mean_ms": float(v.mean()) for k, v in lock.items()},
                        **{f"{k}_p50_ms_after_{w}": float(np.median(v[w:])) for k, v in lock.items()},
                        **{f"{k}_p99_ms_after_{w}": float(np.percentile(v[w:], 99)) for k, v in lock.items()},
                        "stages_ms_per_fix": {k: v / len(recorded) * 1000.0 for k, v in sorted(timer.seconds.items())}}

    def sessions(tracker, batched: bool):
        states = [tracker.new_state(s) for s in range(args.sessions)]
        seconds, fixes = 0.0, []
        for k in range(args.warm + args.timed):
            frames = [recorded[(k + 3 * s) % len(recorded)]._replace(state=states[s], t=1000.0 + k)
                      for s in range(args.sessions)]
            a = time.perf_counter()
            fixes = tracker.update_many(frames) if batched else [tracker.update(*f) for f in frames]
            if k >= args.warm:
                seconds += time.perf_counter() - a
        return seconds / (args.sessions * args.timed) * 1000.0, fixes, states

    if args.sessions:
        old_ms, _, _ = sessions(old, False)
        alone_ms, alone, alone_states = sessions(new, False)
        many_ms, many, many_states = sessions(new, True)
        out["sessions"] = {"sessions": args.sessions, "warm": args.warm, "timed": args.timed,
                           "old_one_at_a_time_ms_per_frame": old_ms, "one_at_a_time_ms_per_frame": alone_ms,
                           "update_many_ms_per_frame": many_ms, "identical": alone == many and all(
                               np.array_equal(a.particles, b.particles) for a, b in zip(alone_states, many_states))}
    out["load_avg_at_end"] = list(os.getloadavg())
    print(json.dumps(out, indent=1, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
