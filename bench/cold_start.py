"""How long does a served stream take to find itself from a cold start, and is it honest meanwhile?

    .venv/bin/python bench/cold_start.py BUNDLE DRIVE_DIR [--places 20] [--max-s 60] [--prior-m 0] [--out F.json]

At `places` start times spread evenly along the drive, a fresh stream (new window buffer, new
tracker state, no prior unless --prior-m gives one: the RTK position off by that much, with that
accuracy) is fed the drive's frames at 1 s, as `strm evaluate` and the service feed them, for up
to `max-s` seconds. Per start it records, against RTK (frames with h_acc <= 5 m):
  - the time to the first fix within 5 m;
  - the time to the first fix that says it is found (not lost), and whether that one is within 5 m;
  - the time from which every fix stays within 5 m to the end of the window ("locked");
  - while lost, the share of fixes whose reported radius holds the truth.
Prints the medians over the starts and writes everything as JSON.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")


def cold_starts(bundle: str, drive_dir: str, places: int = 20, max_s: float = 60.0, prior_m: float = 0.0,
                within_m: float = 5.0, seed: int = 0) -> dict:
    import numpy as np

    from strm.data.drive import iter_frames, load_drive
    from strm.data.sync import interpolate_track, sample_frames
    from strm.runtime import Runtime, StreamLocalizer
    from strm.runtime.geo import geodesic_distance_m
    from strm.runtime.tracker import Prior

    rt = Runtime(bundle, intra_op_threads=1)
    if rt.tracker is None:
        raise SystemExit(f"{bundle} has no tracker")
    drive = load_drive(drive_dir)
    start = max(drive.frame_times[0], drive.rtk.t[0])
    end = min(drive.frame_times[-1], drive.rtk.t[-1])
    _, idx = sample_frames(drive.frame_times, start, end, 1.0, 0.5)
    idx = idx[idx >= 0]
    times = drive.frame_times[idx]
    truth = interpolate_track(drive.rtk, times, max_gap_s=2.0)
    scored = truth.valid & (truth.h_acc <= 5.0)
    span = int(max_s)
    starts = np.linspace(0, max(len(idx) - span - 1, 0), places).astype(int)
    rng = np.random.default_rng(seed)
    runs = []
    clock = time.perf_counter()
    for k, first in enumerate(starts):
        loc = StreamLocalizer(rt, seed=k)
        window = list(range(first, min(first + span, len(idx))))
        rows = []
        for i, (_, rgb) in zip(window, iter_frames(drive.video, idx[window])):
            prior = None
            if prior_m > 0 and scored[i]:
                angle = rng.uniform(0, 2 * math.pi)
                north, east = prior_m * math.cos(angle), prior_m * math.sin(angle)
                lat = truth.lat[i] + north / 111_320.0
                lon = truth.lon[i] + east / (111_320.0 * math.cos(math.radians(truth.lat[i])))
                prior = Prior(float(lat), float(lon), float(prior_m))
            pixels = rt.preprocess([rgb])
            fix = loc.push(float(times[i]), rt.encode(pixels)[0], pixels[0], prior=prior)
            err = float(geodesic_distance_m(truth.lat[i], truth.lon[i], fix.lat, fix.lon)) if scored[i] else math.nan
            rows.append((float(times[i] - times[first]), err, float(fix.h_acc_m), bool(fix.lost)))
        t, err, radius, lost = (np.array(c) for c in zip(*rows))
        ok = np.isfinite(err)
        close = ok & (err <= within_m)
        found = ~lost
        first_close = float(t[close][0]) if close.any() else math.inf
        first_found = float(t[found][0]) if found.any() else math.inf
        found_close = bool(close[found][0]) if found.any() else False
        bad = ok & ~close
        locked = float(t[np.flatnonzero(bad)[-1] + 1]) if bad.any() and np.flatnonzero(bad)[-1] + 1 < len(t) else (
            0.0 if not bad.any() else math.inf)
        lost_ok = ok & lost
        runs.append({"start_s": float(times[first] - times[0]), "first_within_s": first_close,
                     "first_found_s": first_found, "first_found_within": found_close, "locked_s": locked,
                     "lost_fixes": int(lost_ok.sum()),
                     "lost_within_radius": float(np.mean(err[lost_ok] <= radius[lost_ok])) if lost_ok.any() else None})
    def median(key):
        return float(np.median([r[key] for r in runs]))
    lost_n = sum(r["lost_fixes"] for r in runs)
    lost_in = sum((r["lost_within_radius"] or 0.0) * r["lost_fixes"] for r in runs)
    return {"bundle": bundle, "drive": str(drive_dir), "places": len(runs), "max_s": max_s, "prior_m": prior_m,
            "within_m": within_m, "seconds": round(time.perf_counter() - clock, 1),
            "median_first_within_s": median("first_within_s"), "median_first_found_s": median("first_found_s"),
            "first_found_within_share": float(np.mean([r["first_found_within"] for r in runs])),
            "median_locked_s": median("locked_s"),
            "lost_within_radius": (lost_in / lost_n) if lost_n else None, "runs": runs}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("bundle")
    ap.add_argument("drive")
    ap.add_argument("--places", type=int, default=20)
    ap.add_argument("--max-s", type=float, default=60.0)
    ap.add_argument("--prior-m", type=float, default=0.0, help="give each frame a prior this far off, with this accuracy")
    ap.add_argument("--out", help="write the JSON here")
    args = ap.parse_args()
    out = cold_starts(args.bundle, args.drive, args.places, args.max_s, args.prior_m)
    if args.out:
        with open(args.out, "w") as f:
            json.dump(out, f, indent=2)
    summary = {k: v for k, v in out.items() if k != "runs"}
    print(json.dumps(summary, indent=2))


if __name__ == "__main__":
    main()
