"""Per-fix CPU cost and memory of the latent map's refinement (numpy only).

    python bench/latent_map.py [--frames 10000 100000] [--dim 1000] [--repeats 200]
    python bench/latent_map.py --global [--frames 100000 1000000] [--dim 64]

Mapped frames lie along a simulated loop in a 120 m square, as a region's training drives
would; each query refines a head fix near one of them. Rows: frames, D, resident size, the
median and p99 time of `refine` (gate + search + average), the median per fix of `refine_many` over
the 64 fixes at once (as the service refines a micro-batch of 64 streams), and of `nearest` (the
whole map).

--global: a whole-map lookup (the tracker's proposals: the 10 most similar frames anywhere) by a scan
(`similarities`, then `ranked`) and by the map's similarity index (`ranked` alone), p50 and p99, the
index's build time and size, and its recall@1 and @10 against the scan. The frames come in runs of
10 look-alikes (a place's descriptor and noise) whose places drift along drives, as consecutive
frames do; each query is a new frame at a mapped place.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from strm.bundle.manifest import MapSettings
from strm.runtime.latent_map import LatentMap


def loop_positions(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """n positions on a square loop of side 120 m (at 48.2 N), a few metres of scatter."""
    s = rng.uniform(0, 480, n)
    side, along = (s // 120).astype(int), s % 120
    x = np.choose(side, [along, np.full(n, 120.0), 120 - along, np.zeros(n)]) + rng.normal(0, 2, n)
    y = np.choose(side, [np.zeros(n), along, np.full(n, 120.0), 120 - along]) + rng.normal(0, 2, n)
    return 48.2 + y / 111_200.0, 16.37 + x / 74_100.0


def timings(fn, args: list, repeats: int) -> tuple[float, float]:
    fn(*args[0])  # warm-up
    samples = []
    for i in range(repeats):
        start = time.perf_counter()
        fn(*args[i % len(args)])
        samples.append(time.perf_counter() - start)
    samples.sort()
    return statistics.median(samples) * 1e3, samples[int(0.99 * (len(samples) - 1))] * 1e3


def drive_descriptors(n: int, dim: int, rng: np.random.Generator) -> np.ndarray:
    """(n, dim) descriptors in runs of 10 look-alikes; the places drift along drives of 100 places."""
    places = -(-n // 10)
    step = rng.standard_normal((places, dim)).astype(np.float32) / np.sqrt(dim)
    step[::100] *= 10.0  # a new drive starts somewhere else
    look = np.cumsum(step, axis=0)
    look /= np.linalg.norm(look, axis=1, keepdims=True)
    noise = 0.3 / np.sqrt(dim)
    return np.repeat(look, 10, axis=0)[:n] + noise * rng.standard_normal((n, dim)).astype(np.float32)


def global_lookups(frames: list[int], dim: int, repeats: int) -> None:
    rng = np.random.default_rng(0)
    print("| frames | D | index build s | index MB | scan p50 ms | scan p99 ms | index p50 ms | index p99 ms "
          "| recall@1 | recall@10 |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for n in frames:
        desc = drive_descriptors(n, dim, rng)
        lat, lon = loop_positions(n, rng)
        start = time.perf_counter()
        m = LatentMap(desc, lat, lon)
        built = time.perf_counter() - start
        picks = rng.integers(0, n, repeats)
        queries = [(m.descriptors[j] + 0.3 / np.sqrt(dim) * rng.standard_normal(dim).astype(np.float32),)
                   for j in picks]
        scan = timings(lambda q: m.ranked(None, 10, sims=m.similarities(q)), queries, repeats)
        index = timings(lambda q: m.ranked(q, 10), queries, repeats)
        hits1 = hits10 = 0
        for (q,) in queries:
            truth, got = m.ranked(None, 10, sims=m.similarities(q)), m.ranked(q, 10)
            hits1 += int(got[0] == truth[0])
            hits10 += len(set(got.tolist()) & set(truth.tolist()))
        print(f"| {n} | {dim} | {built:.1f} | {m.similarity_index.nbytes / 1e6:.0f} | {scan[0]:.3f} | {scan[1]:.3f} | "
              f"{index[0]:.3f} | {index[1]:.3f} | {hits1 / repeats:.3f} | {hits10 / (10 * repeats):.4f} |")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--frames", type=int, nargs="+")
    p.add_argument("--dim", type=int, help="latent size D (the paper's: 1000; --global: 64, thumbnails)")
    p.add_argument("--repeats", type=int, default=200)
    p.add_argument("--global", dest="global_", action="store_true",
                   help="whole-map lookups, scan against the similarity index")
    args = p.parse_args()
    if args.global_:
        global_lookups(args.frames or [100_000, 1_000_000], args.dim or 64, args.repeats)
        return
    args.frames, args.dim = args.frames or [10_000, 100_000], args.dim or 1000
    rng = np.random.default_rng(0)
    print("| frames | D | resident MB | refine p50 ms | refine p99 ms | refine_many x64, per fix p50 ms | nearest p50 ms |")
    print("|---:|---:|---:|---:|---:|---:|---:|")
    for n in args.frames:
        lat, lon = loop_positions(n, rng)
        m = LatentMap(rng.standard_normal((n, args.dim)).astype(np.float32), lat, lon, MapSettings(k=4))
        picks = rng.integers(0, n, 64)
        queries = [(m.descriptors[j] + 0.1 * rng.standard_normal(args.dim).astype(np.float32),
                    lat[j] + 1e-5, lon[j], 1.5) for j in picks]
        refine = timings(m.refine, queries, args.repeats)
        batch = [np.stack([q[0] for q in queries])] + [np.array([q[i] for q in queries]) for i in (1, 2, 3)]
        many = timings(m.refine_many, [batch], max(10, args.repeats // 10))
        nearest = timings(m.nearest, [(q[0],) for q in queries], max(10, args.repeats // 10))
        print(f"| {n} | {args.dim} | {m.nbytes / 1e6:.0f} | {refine[0]:.3f} | {refine[1]:.3f} | "
              f"{many[0] / len(queries):.3f} | {nearest[0]:.2f} |")


if __name__ == "__main__":
    main()
