"""`strm demo --quick`: the whole loop end to end (simulate, build, train, export, serve, upload, stream
over gRPC, score), then a repeat run that reuses every cached artifact.

The full demo (`make demo`: 7 × 300 s drives, at most 15 epochs) takes minutes; the quick variant runs
the same code on 4 × 90 s drives with 2 epochs.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest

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
    # Two epochs on two 90 s days: far from the full demo, but the served fix must already be of the
    # place (a fix anywhere in the region sits near half its diagonal) and better than the head alone.
    served, head = _row(first, "transformer (served, gRPC)"), _row(first, "transformer (head only)")
    assert float(served[2]) < 35.0 and float(served[1]) < float(head[1]), (served, head)
    assert float(served[3]) > float(head[3]), (served, head)  # AUC
    assert re.search(r"^verdict: transformer \(served, gRPC\) .* phone GPS", first, re.M)
    assert "rows:" in first and re.search(r"^total [\d.]+ s against an estimate of \d+ s", first, re.M)
    # the fixes the service streamed back are exactly the offline stream-mode fixes
    assert _row(first, "transformer")[1:] == _row(first, "transformer (served, gRPC)")[1:]
    assert re.search(r"max difference 0\.000 m over \d+ frames", first)
    assert "the serving process imported torch: False" in first
    assert "demo-town@1" in first and "stream drive_003 over gRPC" in first
    report = Path(re.search(r"report: (\S+)/report\.md", first).group(1))
    for name in ("report.md", "metrics.json", "lpc.png", "deviation.png", "tracks.png", "gmp_grid.png"):
        assert (report / name).is_file(), name
    metrics = json.loads((report / "metrics.json").read_text())
    assert {"transformer", "transformer (served, gRPC)", "phone GPS (simulated error model)", "retrieval"} <= set(metrics["methods"])
    key_dir = cache / DemoConfig.quick().key()
    assert (key_dir / "bundle" / "preview.png").is_file()

    second, t_second = _demo(cache)
    assert "cached: simulate the world, build the dataset, train" in second
    assert _row(second, "transformer")[1:] == _row(first, "transformer")[1:]  # the same model, the same table
    assert t_second < 60 and t_second < t_first
    print(f"quick demo: first {t_first:.1f} s, repeat {t_second:.1f} s")
