"""One tenant floods, another streams lock-step: the second's latency (issue 32 item 2).

    .venv/bin/python bench/tenant_flood.py [--model paper|tiny] [--flood-streams 6] [--frames 1200] [--rounds 4] \
        [--flood-encoding jpeg|png] [--flood-size WxH]

A real `strm serve` with the paper-size model (or the test suite's tiny one). Tenant B (the `client` key) sends one frame over a gRPC stream
and waits for its answer before the next, `--frames` times: first with the server idle, then while
tenant A (the `other` key) floods over `--flood-streams` gRPC streams with flat-colour frames of what the
limits admit at most, as fast as the server takes them: JPEGs of 4096x3072 (about 200 KB; decoded reduced,
12.6 Mpx of entropy decoding each) or, with `--flood-encoding png`, PNGs, decoded whole.
The idle and flooded runs alternate over `--rounds` rounds (each `--frames` / rounds frames), so that
the machine drifting (another job, the server's own warm-up) weighs on both alike; the latencies are
pooled over the rounds. Reports B's p50 / p99 / max latency idle and flooded (and per round; also as the server measured it), its
errors, A's answers, the server's RSS growth and whether /readyz said at_capacity during the flood;
writes bench/results/tenant_flood.json. Target: B's flooded p99 within 2x its idle p99.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import multiprocessing
import os
import shutil
import sys
import tempfile
import threading
import time
from pathlib import Path

import grpc
import httpx
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "bench"))
sys.path.insert(0, str(REPO))

from service import images
from strm_protos import localizer_pb2 as lpb
from strm_protos import localizer_pb2_grpc as lgrpc
from support import KEYS, bench_model, drive_frames, frame_msg, jpeg, rss_bytes, serving


def lock_step(target: str, frames: list[bytes], n: int, model: str, interval: float,
              server: list[float] | None = None) -> tuple[list[float], int]:
    """n frames, one at a time over one stream: each frame's round trip (s) and the non-OK answers;
    `server` gets each frame's server_latency (s), as the server measured it."""
    import queue

    requests: queue.Queue = queue.Queue()
    requests.put(lpb.StreamLocalizeRequest(open=lpb.SessionOpen(model=model)))
    latencies, errors = [], 0
    with grpc.insecure_channel(target) as channel:
        stub = lgrpc.LocalizerStub(channel)
        answers = stub.StreamLocalize(iter(requests.get, None), metadata=KEYS.metadata(KEYS.client), timeout=600)
        for i in range(n):
            sent = time.perf_counter()
            requests.put(lpb.StreamLocalizeRequest(frame=frame_msg(frames[i % len(frames)], interval * (1 + i), i + 1)))
            answer = next(answers)
            latencies.append(time.perf_counter() - sent)
            errors += answer.result.status.code != 0
            if server is not None:
                server.append(answer.result.server_latency.ToTimedelta().total_seconds())
        requests.put(None)
    return latencies, errors


def flood(target: str, frame: bytes, stop, counts: dict, model: str, metadata) -> None:
    """As many frames as the stream may have in flight, until stopped; counts its answers by code."""
    import queue

    requests: queue.Queue = queue.Queue()
    requests.put(lpb.StreamLocalizeRequest(open=lpb.SessionOpen(model=model)))
    seq = 0
    try:
        with grpc.insecure_channel(target, options=[("grpc.max_send_message_length", 64 << 20)]) as channel:
            stub = lgrpc.LocalizerStub(channel)
            answers = stub.StreamLocalize(iter(requests.get, None), metadata=metadata, timeout=600)
            for _ in range(8):  # stream_max_inflight
                seq += 1
                requests.put(lpb.StreamLocalizeRequest(frame=frame_msg(frame, float(seq), seq)))
            for answer in answers:
                code = answer.result.status.code
                counts[code] = counts.get(code, 0) + 1
                if stop.is_set():
                    break
                seq += 1
                requests.put(lpb.StreamLocalizeRequest(frame=frame_msg(frame, float(seq), seq)))
            requests.put(None)
    except grpc.RpcError as exc:
        counts[f"stream {exc.code().name}"] = counts.get(f"stream {exc.code().name}", 0) + 1


def flood_process(target: str, frame: bytes, streams: int, stop, results, model: str, metadata, nice: int) -> None:
    """Tenant A, a client of its own: `streams` flooding streams in one process, so that its client
    threads never hold the GIL that B's client needs (a separate fleet would not). `nice` lowers its
    priority: on one small machine A's client otherwise takes the cores the server and B share, which
    A's own fleet would not."""
    if nice:
        os.nice(nice)
    counts: dict = {}
    threads = [threading.Thread(target=flood, args=(target, frame, stop, counts, model, metadata), daemon=True)
               for _ in range(streams)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    results.put(counts)


def summary(latencies: list[float]) -> dict:
    ms = np.asarray(latencies) * 1000
    return {"p50_ms": float(np.percentile(ms, 50)), "p99_ms": float(np.percentile(ms, 99)), "max_ms": float(ms.max()),
            "frames": len(ms)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", choices=["paper", "tiny"], default="paper")
    ap.add_argument("--flood-streams", type=int, default=6)
    ap.add_argument("--flood-nice", type=int, default=0, help="A's client process runs this much nicer (0: as B's)")
    ap.add_argument("--flood-encoding", choices=["jpeg", "png"], default="jpeg",
                    help="A's frames' format (a PNG is decoded whole: libpng has no reduced decode)")
    ap.add_argument("--flood-size", default="4096x3072", help="A's frames, WxH of flat colour (default: what the "
                                                              "limits admit at most)")
    ap.add_argument("--env", nargs="*", default=[], help="STRM_*=VALUE settings of the server")
    ap.add_argument("--frames", type=int, default=1200, help="B's lock-step frames, idle and flooded each")
    ap.add_argument("--rounds", type=int, default=4, help="idle and flooded runs alternate this many times")
    ap.add_argument("--out", default=str(REPO / "bench" / "results" / "tenant_flood.json"))
    args = ap.parse_args()

    load_at_start = os.getloadavg()
    work = Path(tempfile.mkdtemp(prefix="strm-flood-"))
    try:
        bundle, name, _, interval, size = bench_model(args.model, work)
        srv = serving(work, bundle, name, dict(e.split("=", 1) for e in args.env), label="flood")
        try:
            b_frames = [jpeg(f) for f in drive_frames(8, seed=3, size=size)]
            width, height = (int(v) for v in args.flood_size.split("x"))
            flat = np.full((height, width, 3), 90, np.uint8)
            big = jpeg(flat) if args.flood_encoding == "jpeg" else images.encode(flat, images.PNG)
            lock_step(srv.grpc_target, b_frames, 30, name, interval)  # warm: full windows from here on
            pid = srv.ports["pid"]
            rss_before = rss_bytes(pid)
            per_round = max(1, args.frames // args.rounds)
            idle, flooded, idle_errors, flooded_errors, rounds = [], [], 0, 0, []
            idle_server: list[float] = []
            flooded_server: list[float] = []
            counts: dict = {}
            at_capacity, peak_rss = [], [rss_before]
            context = multiprocessing.get_context("spawn")
            for _ in range(args.rounds):
                lat, err = lock_step(srv.grpc_target, b_frames, per_round, name, interval, idle_server)
                idle += lat
                idle_errors += err
                stop, results = context.Event(), context.Queue()
                flooder = context.Process(target=flood_process, args=(srv.grpc_target, big, args.flood_streams, stop,
                                                                     results, name, KEYS.metadata(KEYS.other),
                                                                     args.flood_nice), daemon=True)
                flooder.start()
                time.sleep(2.0)  # the flood is under way

                def watch(stop=stop):  # this round's flag: a late watcher must not outlive its round
                    while not stop.is_set():
                        r = httpx.get(f"{srv.rest}/readyz", timeout=10).json()
                        at_capacity.append(bool(r.get("at_capacity")))
                        peak_rss.append(rss_bytes(pid))
                        time.sleep(0.5)

                watcher = threading.Thread(target=watch, daemon=True)
                watcher.start()
                flat, ferr = lock_step(srv.grpc_target, b_frames, per_round, name, interval, flooded_server)
                flooded += flat
                flooded_errors += ferr
                stop.set()
                for code, n in results.get(timeout=120).items():
                    counts[code] = counts.get(code, 0) + n
                flooder.join(60)
                watcher.join(10)
                rounds.append({"idle_p99_ms": summary(lat)["p99_ms"], "flooded_p99_ms": summary(flat)["p99_ms"]})
        finally:
            srv.stop()
    finally:
        shutil.rmtree(work, ignore_errors=True)
    idle_s, flooded_s = summary(idle), summary(flooded)
    result = {
        "when": dt.datetime.now(dt.UTC).strftime("%Y-%m-%d %H:%MZ"), "model": args.model,
        "load_avg": {"start": [round(v, 2) for v in load_at_start], "end": [round(v, 2) for v in os.getloadavg()]},
        "flood": {"streams": args.flood_streams, "client_nice": args.flood_nice,
                  "frame": f"{args.flood_size} flat {args.flood_encoding.upper()}",
                  "frame_bytes": len(big),
                  "answers_by_code": {str(k): v for k, v in counts.items()}},
        "b_idle": {**idle_s, "errors": idle_errors}, "b_flooded": {**flooded_s, "errors": flooded_errors},
        "rounds": rounds,
        "b_server_latency": {"idle": summary(idle_server), "flooded": summary(flooded_server)},
        "p99_ratio": flooded_s["p99_ms"] / idle_s["p99_ms"],
        "rss_growth_mib": (max(peak_rss) - rss_before) / (1 << 20),
        "readyz_at_capacity_share": float(np.mean(at_capacity)) if at_capacity else None,
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2))
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
