"""A/B of two checkouts on the in-process slots figure of `bench/suite.py` (64 sessions straight into
the core, a worker per core, the paper-size slots model): rounds alternating between the checkouts on
the same warm machine, so that a change to the serving path is measured against the VM's own drift.

    .venv/bin/python bench/core_ab.py OLD_CHECKOUT [NEW_CHECKOUT (default: this one)] [--rounds 3]

e.g. `git worktree add /tmp/old REV` for OLD_CHECKOUT. Each round runs in a fresh process with that
checkout first on sys.path; both use the same exported bundle (the suite's cache).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent

ROUND = r"""
import json, shutil, sys, tempfile
from pathlib import Path
tree, cache = Path(sys.argv[1]), Path(sys.argv[2])
sys.path[:0] = [str(tree / "bench"), str(tree)]
import service_stream as ss, suite
suite.CACHE = cache
frames = [suite.jpeg(f) for f in suite.drive_frames(240, size=(128, 128))]
_, bundle = suite.paper_model_and_bundle("slots")
work = Path(tempfile.mkdtemp(prefix="strm-core-ab-"))
try:
    ss.register(work / "registry", bundle)
    per = suite.SEQ_LEN + 100
    ss.core_only(work / "registry", frames, 64, per, suite.SLOTS_MAX_BATCH, 1, fps=suite.CAMERA_FPS, workers=0)  # warm-up
    rows = [ss.core_only(work / "registry", frames, 64, per, suite.SLOTS_MAX_BATCH, 1, fps=suite.CAMERA_FPS, workers=0)
            for _ in range(2)]
finally:
    shutil.rmtree(work, ignore_errors=True)
print(json.dumps({"fps": max(r["fps"] for r in rows), "batch": rows[0]["batch"]}))
"""


def median_line(fps: list[float]) -> str:
    """Rounds' frames/s -> "median of N rounds X FPS, Y ms a frame"."""
    med = statistics.median(fps)
    return f"median of {len(fps)} rounds {med:.1f} FPS, {1000.0 / med:.3f} ms a frame"


def one_round(tree: Path) -> dict:
    env = {**os.environ, "PYTHONPATH": str(tree), "OMP_NUM_THREADS": "1"}
    out = subprocess.run([sys.executable, "-c", ROUND, str(tree), str(REPO / "artifacts" / "bench-suite")], env=env,
                         check=True, capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("old", type=Path)
    p.add_argument("new", type=Path, nargs="?", default=REPO)
    p.add_argument("--rounds", type=int, default=3)
    args = p.parse_args()
    results: dict[str, list[float]] = {"old": [], "new": []}
    for r in range(args.rounds):
        for name in (("old", "new") if r % 2 == 0 else ("new", "old")):
            row = one_round(getattr(args, name).resolve())
            results[name].append(row["fps"])
            print(f"round {r} {name}: {row['fps']:.1f} FPS ({1000.0 / row['fps']:.3f} ms a frame), batch {row['batch']}",
                  flush=True)
    for name, fps in results.items():
        print(f"{name} ({getattr(args, name)}): {median_line(fps)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
