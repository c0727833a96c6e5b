"""The served (tracked) fix's accuracy on the bench bundle's held-out drive, per seed: what a change to
the tracker's spending must leave as it was (issue 33), within the seed-to-seed spread.

The bundle and world are bench/tracked.py's (the test suite's tracked world over the committed
orthophoto crop); each seed streams the held-out drive a frame a second through strm.evaluation's
stream_drive, its StreamLocalizer seeded. Per seed: the scored fixes' median and p90 error, the AUC
(T_max 20 m), how many lie within the reported radius and within twice it, and the lost share.

    python bench/tracker_accuracy.py --seeds 0 1 2 3 4 [--out acc.json]
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "bench"))
sys.path.insert(0, str(REPO))


def seed_row(runtime, drive: Path, seed: int) -> dict:
    import strm.evaluation.evaluate as ev
    from strm.evaluation.metrics import lpc_auc
    from strm.runtime import StreamLocalizer

    plain = ev.StreamLocalizer
    ev.StreamLocalizer = functools.partial(StreamLocalizer, seed=seed)  # stream_drive builds its own
    try:
        start = time.perf_counter()
        r = ev.stream_drive(runtime, drive, n_samples=0)
        took = time.perf_counter() - start
    finally:
        ev.StreamLocalizer = plain
    ok = r.scored
    e, radius = r.error_m[ok], r.reported_m[ok]
    return {"fixes": int(ok.sum()), "median_m": float(np.median(e)), "p90_m": float(np.percentile(e, 90)),
            "auc": float(lpc_auc(e)), "within_radius": float(np.mean(e <= radius)),
            "within_2radius": float(np.mean(e <= 2 * radius)), "lost_share": float(np.mean(r.lost[ok])),
            "s_per_frame": took / len(r.error_m)}


def main() -> int:
    import tracked as tk
    from strm.runtime import Runtime

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    t = tk.tracked_bundle(REPO / "artifacts" / "bench-suite")
    runtime = Runtime(t.bundle, intra_op_threads=1)
    drive = t.bundle.parent / "world" / "drives" / tk.STREAMED
    out: dict = {"load_avg_at_start": list(os.getloadavg()), "drive": tk.STREAMED, "seeds": {}}
    for seed in args.seeds:
        out["seeds"][seed] = row = seed_row(runtime, drive, seed)
        print(seed, {k: round(v, 4) for k, v in row.items()}, flush=True)
    rows = list(out["seeds"].values())
    out["mean"] = {k: float(np.mean([r[k] for r in rows])) for k in rows[0]}
    out["spread"] = {k: [float(min(r[k] for r in rows)), float(max(r[k] for r in rows))] for k in rows[0]}
    out["load_avg_at_end"] = list(os.getloadavg())
    print("mean", {k: round(v, 4) for k, v in out["mean"].items()})
    if args.out:
        Path(args.out).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
