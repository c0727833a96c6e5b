"""Tile-index benchmark: register and resolve with 100,000 regions.

    .venv/bin/python bench/registry.py [--regions 100000] [--queries 100000] [--seed 0]

Targets (issue 5): p99 resolve <= 50 us and registering a region <= 1 ms, at 100,000
regions. Regions are nested like real coverage: countries (about 5 degrees), cities
(0.1-0.5 degrees) inside them and campuses (0.002-0.01 degrees) inside those. Queries are
half inside a random campus (a deep, three-deep answer) and half uniform over the covered
latitudes. Each call is timed alone with perf_counter_ns; the cyclic GC is paused while
timing, so the figures are the index's and not the collector's.
"""

from __future__ import annotations

import argparse
import gc
import random
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from model_registry.index import TileIndex

TARGET_RESOLVE_P99_US = 50.0
TARGET_REGISTER_P99_US = 1000.0


def nested_regions(n: int, rng: random.Random) -> list[tuple[str, tuple[float, float, float, float]]]:
    n_countries = max(1, n // 400)
    n_cities = max(1, n // 10)
    regions = []
    countries = []
    for i in range(n_countries):
        lat, lon = rng.uniform(-50, 60), rng.uniform(-175, 165)
        b = (lat, lon, lat + rng.uniform(3, 8), lon + rng.uniform(3, 8))
        countries.append(b)
        regions.append((f"country-{i}", b))
    cities = []
    for i in range(n_cities):
        c = rng.choice(countries)
        lat, lon = rng.uniform(c[0], c[2] - 0.5), rng.uniform(c[1], c[3] - 0.5)
        b = (lat, lon, lat + rng.uniform(0.1, 0.5), lon + rng.uniform(0.1, 0.5))
        cities.append(b)
        regions.append((f"city-{i}", b))
    for i in range(n - n_countries - n_cities):
        c = rng.choice(cities)
        lat, lon = rng.uniform(c[0], c[2] - 0.01), rng.uniform(c[1], c[3] - 0.01)
        regions.append((f"campus-{i}", (lat, lon, lat + rng.uniform(0.002, 0.01), lon + rng.uniform(0.002, 0.01))))
    rng.shuffle(regions)  # registration order must not matter
    return regions


def percentile(sorted_values: list[float], q: float) -> float:
    return sorted_values[min(len(sorted_values) - 1, int(q * len(sorted_values)))]


def summarise(ns: list[int]) -> dict:
    """Nanosecond timings -> mean / p50 / p99 / p99.9 / max in microseconds."""
    us = sorted(v / 1000 for v in ns)
    return {"mean": statistics.fmean(us), "p50": percentile(us, 0.50), "p99": percentile(us, 0.99),
            "p99.9": percentile(us, 0.999), "max": us[-1]}


def measure(regions: int = 100_000, queries: int = 100_000, seed: int = 0, quiet: bool = False) -> dict:
    """Register `regions` nested regions, then time `queries` resolves; -> the figures (microseconds)."""
    rng = random.Random(seed)
    regs = nested_regions(regions, rng)
    campuses = [b for k, b in regs if k.startswith("campus")]
    qs = []
    for i in range(queries):
        if i % 2 == 0 and campuses:
            b = rng.choice(campuses)
            qs.append((rng.uniform(b[0], b[2]), rng.uniform(b[1], b[3])))
        else:
            qs.append((rng.uniform(-50, 68), rng.uniform(-175, 173)))

    ix = TileIndex()
    perf = time.perf_counter_ns
    gc.disable()
    try:
        reg_ns = []
        for key, b in regs:
            t0 = perf()
            ix.add(key, b, key)
            reg_ns.append(perf() - t0)
        res_ns = []
        hits = 0
        for lat, lon in qs:
            t0 = perf()
            found = ix.resolve(lat, lon)
            res_ns.append(perf() - t0)
            hits += bool(found)
        bbox_ns = []
        for lat, lon in qs[: min(2000, len(qs))]:
            t0 = perf()
            ix.resolve_bbox(lat, lon, min(lat + 0.2, 85.0), min(lon + 0.2, 180.0))
            bbox_ns.append(perf() - t0)
    finally:
        gc.enable()

    st = ix.stats()
    if not quiet:
        print(f"tile index: {st.regions} regions, {st.buckets} buckets, populated zooms {list(st.zooms)}; "
              f"python {sys.version.split()[0]}")
    out = {"regions": st.regions, "queries": len(qs), "buckets": st.buckets, "hit_rate": hits / len(qs)}
    for key, label, ns in (("register_us", "register (TileIndex.add)", reg_ns), ("resolve_us", "resolve(lat, lon)", res_ns),
                           ("resolve_bbox_us", "resolve_bbox (0.2 deg box)", bbox_ns)):
        out[key] = summarise(ns)
        if not quiet:
            print(f"{label:<28} n={len(ns):>7}  " + "  ".join(f"{k}={v:8.2f}us" for k, v in out[key].items()))
    out["resolve_target_met"] = out["resolve_us"]["p99"] <= TARGET_RESOLVE_P99_US
    out["register_target_met"] = out["register_us"]["p99"] <= TARGET_REGISTER_P99_US
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--regions", type=int, default=100_000)
    ap.add_argument("--queries", type=int, default=100_000)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    r = measure(args.regions, args.queries, args.seed)
    print(f"resolve hit rate: {r['hit_rate']:.1%}")
    print(f"target p99 resolve <= {TARGET_RESOLVE_P99_US:.0f} us: {'met' if r['resolve_target_met'] else 'MISSED'}; "
          f"target register <= {TARGET_REGISTER_P99_US:.0f} us (p99): {'met' if r['register_target_met'] else 'MISSED'}")
    return 0

if __name__ == "__main__":
    sys.exit(main())
