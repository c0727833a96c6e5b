"""A/B of the next prefix built ahead (service/ahead.py) for one lock-step stream over gRPC: the
paper-size slots model, rounds alternating STRM_BUILD_AHEAD on and off on the same warm machine.

    .venv/bin/python bench/ahead_ab.py [--rounds 4] [--frames 600]

A lone stream's grid crossing (one frame in 100 at a 10 fps camera) costs a prefix over all 23
slots unless the worker built it ahead; the figure it moves is the p99 of the lock-step latency.
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import service_stream as ss
import suite
from support import Server


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--rounds", type=int, default=4)
    p.add_argument("--frames", type=int, default=600)
    args = p.parse_args()
    frames = [suite.jpeg(f) for f in suite.drive_frames(240, size=(128, 128))]
    _, bundle = suite.paper_model_and_bundle("slots")
    work = Path(tempfile.mkdtemp(prefix="strm-ahead-ab-"))
    results: dict[str, list[dict]] = {"on": [], "off": []}
    try:
        ss.register(work / "registry", bundle)
        for r in range(args.rounds):
            for ahead in (("on", "off") if r % 2 == 0 else ("off", "on")):
                env = {"STRM_WARM_MODELS": json.dumps(["sf"]), "STRM_BUILD_AHEAD": "true" if ahead == "on" else "false",
                       "STRM_MAX_BATCH": str(suite.SLOTS_MAX_BATCH), "STRM_MAX_WAIT_MS": "2"}
                srv = Server(work, work / "registry", env=env, name=f"ahead-{ahead}").start(timeout=240)
                try:
                    row = ss.single(srv, (frames * 4)[:args.frames], False, 1, fps=suite.CAMERA_FPS)
                finally:
                    srv.stop()
                results[ahead].append(row)
                print(f"round {r} ahead {ahead}: {row['fps']:.1f} FPS, p50 {row['p50']:.2f} ms, p99 {row['p99']:.2f} ms",
                      flush=True)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    for ahead, rows in results.items():
        print(f"ahead {ahead}: median of {len(rows)} rounds {statistics.median(r['fps'] for r in rows):.1f} FPS, "
              f"p50 {statistics.median(r['p50'] for r in rows):.2f} ms, p99 {statistics.median(r['p99'] for r in rows):.2f} ms")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
