"""Soak (not in CI): N concurrent streams against one `strm serve` for a long time.

    .venv/bin/python bench/soak.py                       # 10 minutes, 32 streams, paper-size model
    .venv/bin/python bench/soak.py --minutes 3 --model tiny

Pass criteria (issue 8): the server's RSS grows <= 5 % between the end of the warm-up and the end
of the run, and there are zero error responses (per-frame statuses and stream-level errors). Each
stream sends frames one model interval apart in capture time (full windows once warm), paced at
--fps per stream in wall time; a stream reconnects (new session) every --frames-per-session frames,
so sessions are opened and closed all the time, as in a fleet. RSS is read from /proc/<pid>/status
every --sample-s seconds. Writes bench/results/soak.json and prints the figures.
"""

from __future__ import annotations

import argparse
import asyncio
import datetime as dt
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "bench"))
sys.path.insert(0, str(REPO))

from support import CLIENT, bench_model, drive_frames, frame_msg, jpeg, rss_bytes, serving


async def stream_loop(target, frames, k, stop_at, fps, per_session, interval, prior, counters):
    import grpc

    from strm_protos import localizer_pb2 as lpb
    from strm_protos import localizer_pb2_grpc

    period = 1.0 / fps
    async with grpc.aio.insecure_channel(target) as channel:
        stub = localizer_pb2_grpc.LocalizerStub(channel)
        session = 0
        while time.monotonic() < stop_at:
            call = stub.StreamLocalize(metadata=CLIENT)
            try:
                await call.write(lpb.StreamLocalizeRequest(open=lpb.SessionOpen(prior=lpb.Prior(lat=prior[0], lon=prior[1]))))
                t0 = 1e6 * (k + 1) + 1e4 * session
                next_send = time.monotonic()
                for i in range(per_session):
                    if time.monotonic() >= stop_at:
                        break
                    await asyncio.sleep(max(0.0, next_send - time.monotonic()))
                    next_send += period
                    await call.write(lpb.StreamLocalizeRequest(frame=frame_msg(frames[(k + i) % len(frames)],
                                                                               t0 + interval * i, i)))
                    resp = await call.read()
                    r = resp.result
                    counters["frames"] += 1
                    if r.status.code != 0:
                        counters["frame_errors"] += 1
                        counters.setdefault("examples", []).append(r.status.message[:200])
                await call.done_writing()
                while await call.read() is not grpc.aio.EOF:
                    pass
                await call.wait_for_connection()
                if (await call.code()) != grpc.StatusCode.OK:
                    counters["stream_errors"] += 1
                    counters.setdefault("examples", []).append(f"{(await call.code()).name}: {await call.details()}"[:200])
                counters["sessions"] += 1
            except grpc.aio.AioRpcError as exc:
                counters["stream_errors"] += 1
                counters.setdefault("examples", []).append(f"{exc.code().name}: {exc.details()}"[:200])
            session += 1


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--warmup-s", type=float, default=60.0)
    ap.add_argument("--streams", type=int, default=32)
    ap.add_argument("--fps", type=float, default=2.0, help="frames per second per stream (wall time)")
    ap.add_argument("--frames-per-session", type=int, default=120)
    ap.add_argument("--model", choices=["paper", "tiny"], default="paper")
    ap.add_argument("--sample-s", type=float, default=10.0)
    ap.add_argument("--out", default=str(REPO / "bench" / "results" / "soak.json"))
    args = ap.parse_args()

    work = Path(tempfile.mkdtemp(prefix="strm-soak-"))
    try:
        bundle, name, prior, interval, size = bench_model(args.model, work)
        frames = [jpeg(f) for f in drive_frames(64, size=size)]
        srv = serving(work, bundle, name, {"STRM_MAX_SESSIONS": "1000", "STRM_QUEUE_MAX_FRAMES": "4096"}, label="soak")
        pid = srv.ports["pid"]
        counters = {"frames": 0, "frame_errors": 0, "stream_errors": 0, "sessions": 0}
        samples: list[tuple[float, int, int]] = []
        start = time.monotonic()
        stop_at = start + args.minutes * 60

        async def sampler():
            while time.monotonic() < stop_at:
                samples.append((round(time.monotonic() - start, 1), rss_bytes(pid), counters["frames"]))
                await asyncio.sleep(args.sample_s)
            samples.append((round(time.monotonic() - start, 1), rss_bytes(pid), counters["frames"]))

        async def run():
            await asyncio.gather(sampler(), *[
                stream_loop(srv.grpc_target, frames, k, stop_at, args.fps, args.frames_per_session, interval, prior, counters)
                for k in range(args.streams)])

        try:
            asyncio.run(run())
            time.sleep(args.sample_s / 2)
            samples.append((round(time.monotonic() - start, 1), rss_bytes(pid), counters["frames"]))
        finally:
            report = srv.stop()
        warm = [s for s in samples if s[0] >= args.warmup_s]
        base = warm[0][1] if warm else samples[0][1]
        end = samples[-1][1]
        peak = max(s[1] for s in warm or samples)
        wall = samples[-1][0]
        result = {
            "date": dt.datetime.now(dt.UTC).replace(microsecond=0).isoformat(), "host": __import__("platform").node(),
            "model": args.model, "streams": args.streams, "minutes": args.minutes, "warmup_s": args.warmup_s,
            "fps_per_stream_target": args.fps, "frames": counters["frames"], "aggregate_fps": counters["frames"] / wall,
            "sessions_completed": counters["sessions"], "frame_errors": counters["frame_errors"],
            "stream_errors": counters["stream_errors"], "error_examples": counters.get("examples", [])[:5],
            "rss_after_warmup_mb": base / 1e6, "rss_end_mb": end / 1e6, "rss_peak_after_warmup_mb": peak / 1e6,
            "rss_growth_after_warmup": (end - base) / base, "rss_samples": samples,
            "torch_imported": report.get("torch_imported"),
        }
        result["pass"] = (result["rss_growth_after_warmup"] <= 0.05 and result["frame_errors"] == 0
                          and result["stream_errors"] == 0)
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(result, indent=2))
        print(json.dumps({k: v for k, v in result.items() if k != "rss_samples"}, indent=2))
        return 0 if result["pass"] else 1
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
