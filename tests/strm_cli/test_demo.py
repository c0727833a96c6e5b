"""`strm demo --quick`: the whole loop end to end (simulate, build, train, export, serve, upload, stream
over gRPC, score), then a repeat run that reuses every cached artifact.

The full demo (`make demo`: 7 × 300 s drives) takes minutes; the quick variant runs the same code on
6 × 150 s drives.

How well the quick demo's model localises is not asserted here: on four training days of the demo's
grid town the served fix is sub-metre for some world seeds and, for others, locks onto a street a block
or two away (bench/results/NOTES.md, 2026-12-25), so a bar on one seed's figure would test the seed.
That a trained model streams far better than the region's centre is `tests/strm/test_train_eval.py`'s.
What is asserted is that the demo runs the whole loop and that its table and verdict say what the
fixes it streamed were: the figures are recomputed from `predictions.csv` here, by other code.
"""

from __future__ import annotations

import csv
import json
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from pyproj import Geod

from strm_cli.demo import DemoConfig

pytestmark = pytest.mark.e2e  # the demo's processes

REPO = Path(__file__).resolve().parents[2]


def _demo(cache: Path, *extra) -> tuple[str, float]:
    t0 = time.perf_counter()
    out = subprocess.run([sys.executable, "-m", "strm_cli", "demo", "--quick", "--cache-dir", str(cache), *extra],
                         capture_output=True, text=True, timeout=600, cwd=REPO, env={"COLUMNS": "200", **_env()})
    assert out.returncode == 0, f"{out.stdout[-4000:]}\n{out.stderr[-4000:]}"
    return out.stdout, time.perf_counter() - t0


def _env():
    import os

    return {k: v for k, v in os.environ.items() if k != "COLUMNS"}


def _row(text: str, label: str) -> list[str]:
    line = next(ln for ln in text.splitlines() if ln.startswith(f"| {label} |"))
    return [c.strip() for c in line.strip("|").split("|")]


def test_cache_key_follows_the_configuration():
    assert DemoConfig().key() != DemoConfig.quick().key() != DemoConfig(seed=1).key()
    assert DemoConfig().key() == DemoConfig().key()


def test_quick_demo_end_to_end_then_cached(tmp_path):
    cache = tmp_path / "cache"
    first, t_first = _demo(cache)
    header = next(ln for ln in first.splitlines() if ln.startswith("| method |"))
    for col in ("median m", "median % diag", "AUC (T_max 20 m)", "p90 m"):
        assert col in header
    served, phone = _row(first, "transformer (served, gRPC)"), _row(first, "phone GPS (simulated error model)")
    said = next(line for line in first.splitlines() if line.startswith("verdict: "))
    assert re.match(r"verdict: transformer \(served, gRPC\) .* phone GPS", said), first[-3000:]
    # the verdict reads the table: median and p90 lower, AUC higher is better
    wins = sum([float(served[1]) < float(phone[1]), float(served[3]) > float(phone[3]), float(served[4]) < float(phone[4])])
    opening = said.removeprefix("verdict: transformer (served, gRPC) ")
    if wins == 3:
        assert opening.startswith("beats") and "loses" not in said, (said, wins)
    elif wins == 0:
        assert opening.startswith("is worse than"), (said, wins)
    else:
        assert opening.startswith("beats") and " but loses on " in said, (said, wins)
    assert "rows:" in first and re.search(r"^total [\d.]+ s against an estimate of \d+ s", first, re.M)
    # the fixes the service streamed back are exactly the offline stream-mode fixes
    assert _row(first, "transformer")[1:] == _row(first, "transformer (served, gRPC)")[1:]
    assert re.search(r"max difference 0\.000 m over \d+ frames", first)
    assert "the serving process imported torch: False" in first
    assert "demo-town@1" in first and "stream drive_005 over gRPC" in first
    report = Path(re.search(r"report: (\S+)/report\.md", first).group(1))
    for name in ("report.md", "metrics.json", "lpc.png", "deviation.png", "tracks.png", "gmp_grid.png"):
        assert (report / name).is_file(), name
    metrics = json.loads((report / "metrics.json").read_text())
    assert {"transformer", "transformer (served, gRPC)", "phone GPS (simulated error model)", "retrieval"} <= set(metrics["methods"])
    # the served row's figures are those of the fixes predictions.csv holds, against their RTK
    with open(report / "predictions.csv", newline="") as f:
        scored = [r for r in csv.DictReader(f) if r["method"] == "transformer (served, gRPC)" and r["scored"] == "1"]
    assert len(scored) == int(served[-1]) > 100
    column = {k: np.array([float(r[k]) for r in scored]) for k in ("rtk_lat", "rtk_lon", "pred_lat", "pred_lon")}
    errors = Geod(ellps="WGS84").inv(column["pred_lon"], column["pred_lat"], column["rtk_lon"], column["rtk_lat"])[2]
    assert abs(np.median(errors) - float(served[1])) <= 0.006
    assert abs(100 * np.median(errors) / metrics["environment_diagonal_m"] - float(served[2])) <= 0.006
    assert abs(np.quantile(errors, 0.9) - float(served[4])) <= 0.006
    thresholds = np.linspace(0.0, 20.0, 20001)  # the LPC curve's area, by the trapezoid rule
    share = (errors[None, :] <= thresholds[:, None]).mean(axis=1)
    assert abs(np.trapezoid(share, thresholds) / 20.0 - float(served[3])) <= 0.002
    key_dir = cache / DemoConfig.quick().key()
    assert (key_dir / "bundle" / "preview.png").is_file()

    second, t_second = _demo(cache)
    assert "cached: simulate the world, build the dataset, train" in second
    assert _row(second, "transformer")[1:] == _row(first, "transformer")[1:]  # the same model, the same table
    assert t_second < 60 and t_second < t_first
    print(f"quick demo: first {t_first:.1f} s, repeat {t_second:.1f} s")
