"""Frames per second of bundles streaming a drive through strm.runtime, one frame at a time as a session
does (decode excluded: the frames are decoded first), on one onnxruntime thread by default.

    .venv/bin/python bench/stream_fps.py BUNDLE [BUNDLE ...] --drive world/drives/drive_005 [--frames 300]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from strm.data.drive import iter_frames, load_drive
from strm.runtime import Runtime, StreamLocalizer


def stream_fps(bundle: str, frames: list[np.ndarray], times: np.ndarray, threads: int) -> dict:
    runtime = Runtime(bundle, intra_op_threads=threads)
    localizer = StreamLocalizer(runtime)
    warm = min(len(frames) // 4, runtime.manifest.seq_len * 2)
    for t, rgb in zip(times[:warm], frames[:warm]):
        localizer.push_frame(float(t), rgb)
    start = time.perf_counter()
    for t, rgb in zip(times[warm:], frames[warm:]):
        localizer.push_frame(float(t), rgb)
    elapsed = time.perf_counter() - start
    n = len(frames) - warm
    return {"bundle": bundle, "frames": n, "fps": n / elapsed, "ms_per_frame": 1000 * elapsed / n,
            "threads": threads, "latent_map": runtime.latent_map is not None, "tracker": runtime.tracker is not None}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("bundles", nargs="+")
    ap.add_argument("--drive", required=True)
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--interval", type=float, default=1.0, help="seconds between streamed frames")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", help="write the figures as JSON here")
    args = ap.parse_args()
    drive = load_drive(args.drive)
    step = max(1, int(round(args.interval * (len(drive.frame_times) - 1) / (drive.frame_times[-1] - drive.frame_times[0]))))
    wanted = np.arange(0, len(drive.frame_times), step)[: args.frames]
    frames = [rgb for _, rgb in iter_frames(drive.video, wanted)]
    times = drive.frame_times[wanted]
    rows = [stream_fps(b, frames, times, args.threads) for b in args.bundles]
    for r in rows:
        print(f"{r['bundle']}: {r['fps']:.1f} FPS ({r['ms_per_frame']:.2f} ms/frame, {r['frames']} frames, "
              f"{r['threads']} thread(s), map {r['latent_map']}, tracker {r['tracker']})")
    if args.out:
        with open(args.out, "w") as f:
            json.dump(rows, f, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
