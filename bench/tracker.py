"""What does the tracker cost per fix? A bundle with a tracker streams a drive through
`StreamLocalizer` (one thread), timing the whole step and the tracker's share of it.

    .venv/bin/python bench/tracker.py BUNDLE DRIVE_DIR [--frames 300] [--every-s 1]

Prints p50/p99 milliseconds per fix with and without the tracker (the same frames through the
same bundle), and the tracker state's serialised size.
"""

from __future__ import annotations

import argparse
import json
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")


def measure(bundle: str, drive_dir: str, frames: int = 300, every_s: float = 1.0) -> dict:
    import numpy as np

    from strm.data.drive import iter_frames, load_drive
    from strm.data.sync import sample_frames
    from strm.runtime import FROM_BUNDLE, Runtime, StreamLocalizer

    rt = Runtime(bundle, intra_op_threads=1)
    if rt.tracker is None:
        raise SystemExit(f"{bundle} has no tracker")
    drive = load_drive(drive_dir)
    _, idx = sample_frames(drive.frame_times, drive.frame_times[0], drive.frame_times[-1], every_s, every_s / 2)
    idx = idx[idx >= 0][:frames]
    rgb = [f for _, f in iter_frames(drive.video, idx)]
    times = drive.frame_times[idx]
    out = {"bundle": bundle, "frames": len(idx), "particles": rt.tracker.settings.particles,
           "compared_points": int(len(rt.tracker.rays))}
    for label, tracker in (("with_tracker", FROM_BUNDLE), ("without_tracker", None)):
        loc = StreamLocalizer(rt, tracker=tracker)
        ms = []
        for t, frame in zip(times, rgb):
            start = time.perf_counter()
            loc.push_frame(float(t), frame)
            ms.append((time.perf_counter() - start) * 1000)
        ms = np.array(ms[10:])  # the filter's first frames search wider
        out[label] = {"p50_ms": round(float(np.percentile(ms, 50)), 2), "p99_ms": round(float(np.percentile(ms, 99)), 2),
                      "mean_ms": round(float(ms.mean()), 2)}
        if tracker is not None:
            out["state_bytes"] = len(loc.tracker_state.to_bytes())
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("bundle")
    ap.add_argument("drive")
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--every-s", type=float, default=1.0)
    args = ap.parse_args()
    print(json.dumps(measure(args.bundle, args.drive, args.frames, args.every_s), indent=2))


if __name__ == "__main__":
    main()
