"""How the in-process slots figure of `bench/suite.py` scales with inference workers, and why: 64 lock-step
sessions straight into the core (the paper-size slots model, one onnxruntime thread per worker), in
alternating rounds on the same warm machine.

    .venv/bin/python bench/workers.py [--rounds 2]

A session is pinned to one worker, so two workers split 64 lock-step sessions into two batches of 32.
The rows separate what that split costs from what the two workers cost each other (the GIL, the shared
cache and memory): one worker at 32 sessions is one of the two workers alone, at its own batch size.
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import service_stream as ss
import suite
from core_ab import median_line

# (label, sessions, max_batch, workers, onnxruntime threads per worker)
CONFIGS = [
    ("1 worker, 64 sessions, batch 64", 64, 64, 1, 1),
    ("1 worker, 32 sessions, batch 32 (one of two workers alone)", 32, 32, 1, 1),
    ("1 worker, 64 sessions, batch 32 (batches alternate between two halves)", 64, 32, 1, 1),
    ("1 worker with 2 onnxruntime threads, 64 sessions, batch 64", 64, 64, 1, 2),
    ("2 workers, 64 sessions (32 each)", 64, 64, 2, 1),
]


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--rounds", type=int, default=2)
    args = p.parse_args()
    frames = [suite.jpeg(f) for f in suite.drive_frames(240, size=(128, 128))]
    _, bundle = suite.paper_model_and_bundle("slots")
    work = Path(tempfile.mkdtemp(prefix="strm-workers-"))
    per_stream = suite.SEQ_LEN + 100
    fps: dict[str, list[float]] = {c[0]: [] for c in CONFIGS}
    try:
        ss.register(work / "registry", bundle)
        ss.core_only(work / "registry", frames, 64, per_stream, 64, 1, fps=suite.CAMERA_FPS, workers=1)  # warm-up
        for r in range(args.rounds):
            for label, sessions, max_batch, workers, threads in (CONFIGS if r % 2 == 0 else CONFIGS[::-1]):
                row = ss.core_only(work / "registry", frames, sessions, per_stream, max_batch, threads,
                                   fps=suite.CAMERA_FPS, workers=workers)
                fps[label].append(row["fps"])
                print(f"round {r}: {label}: {row['fps']:.1f} FPS, mean batch {row['batch']}", flush=True)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    base = statistics.median(fps[CONFIGS[0][0]])
    for label, values in fps.items():
        print(f"{label}: {median_line(values)}, {statistics.median(values) / base:.2f}x the first row")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
