"""Service benchmark: a paper-size STRM (STRMConfig defaults, 128x128) behind `strm serve`, over gRPC loopback.

    .venv/bin/python bench/service_stream.py            # full run, prints a table
    .venv/bin/python bench/service_stream.py --quick    # fewer frames

Measures, with the client on the same machine (so it shares the cores with the server):
  * single stream, GMP off and on: FPS and p50/p99 latency, lock-step (one frame in flight)
    and pipelined (up to --inflight frames in flight, the way a vehicle streams); capture times
    one model interval (10 s) apart, so once warm every window is full (24 frames, the costliest head);
  * 64 concurrent streams: aggregate FPS with micro-batching (max_batch 32, max_wait 2 ms)
    and without (max_batch 1);
  * bytes per session: the serialised state of a session with a full window.
The server process is checked to never import torch.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "bench"))

from support import CLIENT, Server, drive_frames, frame_msg, jpeg

NORM = (37.70, -122.52, 37.82, -122.35)
SEQ_LEN = 24  # the paper-size STRMConfig


def paper_bundle(cache: Path) -> Path:
    out = cache / "paper-bundle"
    if (out / "manifest.json").exists():
        return out
    import torch

    from strm.export.onnx_export import export_bundle
    from strm.models.model import STRM, STRMConfig

    torch.manual_seed(0)
    model = STRM(STRMConfig(norm_bbox=NORM)).eval()
    print(f"exporting a paper-size STRM ({model.num_parameters() / 1e6:.1f} M parameters)", flush=True)
    return export_bundle(model, out, name="sf", version=1)


def register(root: Path, bundle: Path) -> None:
    from model_registry import Registry

    reg = Registry(root)
    try:
        if not reg.list():
            reg.upload(bundle, aliases=["production"])
    finally:
        reg.close()


def grid_times(n: int, t0: float, fps: float | None, warm: int = SEQ_LEN, interval: float = 10.0) -> list[float]:
    """Capture times of n frames: `warm` frames one interval apart (a full window at once), then, with
    `fps`, frames 1/fps apart (a camera at its own rate: a slots-mode grid advances once per interval);
    without, every frame one interval after the last (each frame a full window of its own)."""
    return [t0 + interval * i if fps is None or i < warm else t0 + interval * (warm - 1) + (i - warm + 1) / fps
            for i in range(n)]


def pct(values, q):
    return float(np.percentile(np.asarray(values) * 1000.0, q))


PRIOR = (37.76, -122.44)  # inside the paper-size bundle's box


async def one_stream(target: str, frames: list[bytes], t0: float, gmp: bool, inflight: int, session_id: str = "",
                     spacing: float = 10.0, fps: float | None = None, times: list[float] | None = None,
                     prior: tuple[float, float] | None = PRIOR):
    """-> (latencies, wall_s, responses, session_id). With `fps`: grid_times (after a full window); with
    `times`, the frames' own capture times (a recorded drive's); `prior`: the open's, None for none."""
    if times is None:
        times = grid_times(len(frames), t0, fps) if fps else [t0 + spacing * i for i in range(len(frames))]
    import grpc

    from strm_protos import localizer_pb2 as lpb
    from strm_protos import localizer_pb2_grpc

    policy = lpb.GmpPolicy(mode=lpb.GMP_MODE_EVERY_N if gmp else lpb.GMP_MODE_NEVER, every_n=1)
    async with grpc.aio.insecure_channel(target) as channel:
        stub = localizer_pb2_grpc.LocalizerStub(channel)
        call = stub.StreamLocalize(metadata=CLIENT)
        await call.write(lpb.StreamLocalizeRequest(open=lpb.SessionOpen(
            session_id=session_id, prior=None if prior is None else lpb.Prior(lat=prior[0], lon=prior[1]),
            gmp_policy=policy)))
        sent: dict[int, float] = {}
        lat: list[float] = []
        recv: list[float] = []
        slots = asyncio.Semaphore(inflight)
        sid = ""

        async def writer():
            for i, data in enumerate(frames):
                await slots.acquire()
                sent[i] = time.perf_counter()
                await call.write(lpb.StreamLocalizeRequest(frame=frame_msg(data, times[i], i)))
            await call.done_writing()

        start = time.perf_counter()
        task = asyncio.create_task(writer())
        n = 0
        async for resp in call:
            r = resp.result
            now = time.perf_counter()
            lat.append(now - sent[r.sequence])
            recv.append(now)
            assert r.status.code == 0, r.status.message
            assert (len(r.gmp.data) > 0) == gmp
            sid = r.session_id
            n += 1
            slots.release()
        wall = time.perf_counter() - start
        await task
        return lat, wall, n, sid, recv


def single(server: Server, frames, gmp: bool, inflight: int, spacing: float = 10.0, fps: float | None = None,
           times: list[float] | None = None, prior: tuple[float, float] | None = PRIOR, warm: int = SEQ_LEN):
    lat, wall, n, _, recv = asyncio.run(one_stream(server.grpc_target, frames, 1000.0, gmp, inflight, spacing=spacing,
                                                   fps=fps, times=times, prior=prior))
    warm = max(warm, len(lat) // 10)  # measured on full windows (seq_len frames at the interval) only
    return {"fps": (n - 1 - warm) / (recv[-1] - recv[warm]), "p50": pct(lat[warm:], 50), "p99": pct(lat[warm:], 99)}


def many(server: Server, frames, streams: int, per_stream: int, inflight: int, fps: float | None = None,
         times: list[float] | None = None, prior: tuple[float, float] | None = PRIOR, warm: int = SEQ_LEN):
    """`streams` concurrent streams of `per_stream` frames (each its own session; with `times`, every
    stream the same drive), counted once every stream has had `warm` answers."""
    async def run():
        t = time.perf_counter()
        results = await asyncio.gather(*[
            one_stream(server.grpc_target, frames[:per_stream], 5000.0 + 1000 * k, False, inflight, fps=fps,
                       times=None if times is None else times[:per_stream], prior=prior)
            for k in range(streams)
        ])
        return results, time.perf_counter() - t

    # warm-up round, then the measured one; counted once every stream has full windows
    asyncio.run(one_stream(server.grpc_target, frames[:20], 1.0, False, 1, times=None if times is None else times[:20],
                           prior=prior))
    results, wall = asyncio.run(run())
    start = max(r[4][warm - 1] for r in results)
    recv = sorted(t for r in results for t in r[4] if t > start)
    lat = [x for r in results for x, t in zip(r[0], r[4]) if t > start]
    return {"fps": (len(recv) - 1) / (recv[-1] - recv[0]), "p50": pct(lat, 50), "p99": pct(lat, 99)}


def core_only(root: Path, frames, streams: int, per_stream: int, max_batch: int, threads: int,
              fps: float | None = None, workers: int = 1, times: list[float] | None = None,
              prior: tuple[float, float] | None = PRIOR, warm: int = SEQ_LEN, frame_deadline_ms: float = 5000.0) -> dict:
    """The same load straight into the core (no gRPC, no client): what inference alone sustains, and
    each frame's submit-to-answer time (p50/p99) once every stream has had `warm` answers."""
    from service.auth import ANONYMOUS
    from service.core import LocalizationCore
    from service.frames import FrameIn, SessionSpec
    from service.registry_port import open_registry
    from service.settings import ServiceSettings

    settings = ServiceSettings(registry_root=root, allow_anonymous=True, max_batch=max_batch,
                               max_wait_ms=2 if max_batch > 1 else 0, queue_max_frames=100_000, max_sessions=10_000,
                               inference_threads=threads, inference_workers=workers,
                               frame_deadline_ms=frame_deadline_ms)

    async def run():
        core = LocalizationCore(settings, lambda cb: open_registry(settings, cb))
        await asyncio.to_thread(core.load)
        spec = SessionSpec(prior=None if prior is None else (prior[0], prior[1], 0.0))
        atts = [await core.open(spec, principal=ANONYMOUS) for _ in range(streams)]
        stamps = grid_times(per_stream, 0.0, fps) if times is None else times

        async def drive(k, att):
            recv, lat = [], []
            for i in range(per_stream):
                sent = time.perf_counter()
                out = await core.submit(att, FrameIn(frames[i % len(frames)], stamps[i], i))
                assert out.error is None, out.error
                recv.append(time.perf_counter())
                lat.append(recv[-1] - sent)
            return recv, lat

        results = await asyncio.gather(*[drive(k, a) for k, a in enumerate(atts)])
        for att in atts:
            await core.close_attachment(att)
        sample = core.metrics.registry.get_sample_value
        batch = sample("strm_batch_size_sum") / max(1.0, sample("strm_batch_size_count"))
        await core.close()
        return results, batch

    results, batch = asyncio.run(run())
    start = max(r[warm - 1] for r, _ in results)
    recv = sorted(t for r, _ in results for t in r if t > start)
    lat = [x for r, lats in results for x, t in zip(lats, r) if t > start]
    return {"fps": (len(recv) - 1) / (recv[-1] - recv[0]), "p50": pct(lat, 50), "p99": pct(lat, 99), "batch": f"{batch:.1f}"}


def batch_stats(server: Server) -> tuple[float, float]:
    """(frames, batches) so far, from the server's strm_batch_size histogram."""
    import httpx

    text = httpx.get(f"{server.rest}/metrics").text
    count = total = 0.0
    for line in text.splitlines():
        if line.startswith("strm_batch_size_count"):
            count = float(line.split()[-1])
        elif line.startswith("strm_batch_size_sum"):
            total = float(line.split()[-1])
    return total, count


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--frames", type=int, default=600)
    ap.add_argument("--inflight", type=int, default=8)
    ap.add_argument("--streams", type=int, default=64)
    ap.add_argument("--cache", default=str(REPO / "artifacts" / "bench-service"))
    ap.add_argument("--inference-threads", type=int, default=1, help="STRM_INFERENCE_THREADS of the server")
    args = ap.parse_args()
    n = 150 if args.quick else args.frames
    cache = Path(args.cache)
    cache.mkdir(parents=True, exist_ok=True)
    bundle = paper_bundle(cache)
    work = Path(tempfile.mkdtemp(prefix="strm-bench-"))
    try:
        register(work / "registry", bundle)
        frames = [jpeg(f) for f in drive_frames(max(n, 64), size=(128, 128))]
        rows = []
        env = {"STRM_WARM_MODELS": json.dumps(["sf"]), "STRM_MAX_SESSIONS": "1000", "STRM_QUEUE_MAX_FRAMES": "4096",
               "STRM_INFERENCE_THREADS": str(args.inference_threads), "STRM_STREAM_MAX_INFLIGHT": "16"}
        per = SEQ_LEN + (8 if args.quick else 24)

        def row(name, r):
            rows.append((name, r))
            print(rows[-1], flush=True)

        def multi(srv, label):
            before = batch_stats(srv)
            r = many(srv, frames, args.streams, per, 1)
            after = batch_stats(srv)
            r["batch"] = f"{(after[0] - before[0]) / max(1.0, after[1] - before[1]):.1f}"
            row(f"{args.streams} streams, {label}", r)

        srv = Server(work, work / "registry", env={**env, "STRM_MAX_BATCH": "32", "STRM_MAX_WAIT_MS": "2"},
                     name="batched").start(timeout=180)
        try:
            for gmp in (False, True):
                for inflight in (1, args.inflight):
                    mode = "lock-step" if inflight == 1 else f"pipelined x{inflight}"
                    row(f"1 stream, GMP {'on ' if gmp else 'off'}, {mode}", single(srv, frames[:n], gmp, inflight))
            for inflight in (1, args.inflight):
                mode = "lock-step" if inflight == 1 else f"pipelined x{inflight}"
                row(f"1 stream, GMP off, {mode}, 10 Hz (windows <= {int(n * 0.1 / 10) + 1})",
                    single(srv, frames[:n], False, inflight, 0.1))
            multi(srv, "micro-batching (max 32, 2 ms)")
            state = session_bytes(srv, frames)
        finally:
            report = srv.stop()
        assert report.get("torch_imported") is False, report
        for label, extra in (("micro-batching, 2 workers", {"STRM_MAX_BATCH": "32", "STRM_MAX_WAIT_MS": "2",
                                                            "STRM_INFERENCE_WORKERS": "2"}),
                             ("no micro-batching (max 1)", {"STRM_MAX_BATCH": "1", "STRM_MAX_WAIT_MS": "0"})):
            srv = Server(work, work / "registry", env={**env, **extra}, name=label.split()[0]).start(timeout=180)
            try:
                multi(srv, label)
            finally:
                srv.stop()
        for mb in (32, 1):
            row(f"{args.streams} sessions in-process (no transport), max_batch {mb}",
                core_only(work / "registry", frames, args.streams, per, mb, args.inference_threads))
        print_table(rows, state)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return 0


def session_bytes(server: Server, frames) -> dict:
    """A session fed 3 minutes of drive at 10 Hz against a 10 s interval, 24-frame window."""
    import httpx

    _, _, _, sid, _ = asyncio.run(one_stream(server.grpc_target, (frames * 40)[:1800], 0.0, False, 8, spacing=0.1))
    info = httpx.get(f"{server.rest}/v1/sessions/{sid}", headers=dict(CLIENT)).json()
    return info


def print_table(rows, state) -> None:
    print()
    print(f"{'scenario (paper-size STRM, 128x128, full 24-frame windows)':<58} {'FPS':>8} {'p50 ms':>8} {'p99 ms':>8} {'batch':>6}")
    print("-" * 92)
    for name, r in rows:
        print(f"{name:<58} {r['fps']:>8.1f} {r['p50']:>8.2f} {r['p99']:>8.2f} {r.get('batch', ''):>6}")
    print()
    print(f"bytes per session (serialised, full window): {state['state_bytes']:,} "
          f"({state['buffer_entries']} buffer entries, {state['recent_frames']} recent frames kept for handoff)")


if __name__ == "__main__":
    sys.exit(main())
