"""How fast a hostile unary message is refused, and what it costs everyone else (issue 32 item 1).

    .venv/bin/python bench/hostile_messages.py

A real `strm serve` with a tiny model. One gRPC `Localize` carrying 1 M, then 4 M empty frames (2 and
8 MB on the wire): the time to its refusal, REST /healthz's worst latency meanwhile (probed every
10 ms), and the server's RSS growth after it. Writes bench/results/hostile_messages.json.
"""

from __future__ import annotations

import datetime as dt
import json
import shutil
import sys
import tempfile
import threading
import time
from pathlib import Path

import grpc
import httpx

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "bench"))
sys.path.insert(0, str(REPO))

from strm_protos import localizer_pb2 as lpb
from support import CLIENT, bench_model, rss_bytes, serving


def main() -> None:
    work = Path(tempfile.mkdtemp(prefix="strm-hostile-"))
    rows = []
    try:
        bundle, name, *_ = bench_model("tiny", work)
        srv = serving(work, bundle, name, label="hostile")
        try:
            pid = srv.ports["pid"]
            with grpc.insecure_channel(srv.grpc_target, options=[("grpc.max_send_message_length", 64 << 20)]) as ch:
                # Sent as bytes serialized beforehand: serializing millions of frames would hold this
                # process's GIL and delay the probe thread, not the server.
                call = ch.unary_unary("/strm.v1.Localizer/Localize", request_serializer=None,
                                      response_deserializer=lpb.LocalizeResponse.FromString)
                for n in (1_000_000, 4_000_000):
                    raw = lpb.LocalizeRequest(frames=[lpb.Frame() for _ in range(n)], model="west").SerializeToString()
                    size = len(raw)
                    before = rss_bytes(pid)
                    worst, stop = [0.0], threading.Event()

                    def probe():
                        while not stop.is_set():
                            start = time.perf_counter()
                            httpx.get(f"{srv.rest}/healthz", timeout=30)
                            worst[0] = max(worst[0], time.perf_counter() - start)
                            time.sleep(0.01)

                    prober = threading.Thread(target=probe)
                    prober.start()
                    time.sleep(0.1)
                    start = time.perf_counter()
                    try:
                        call(raw, metadata=CLIENT, timeout=120)
                        answer = "OK"
                    except grpc.RpcError as exc:
                        answer = f"{exc.code().name}: {exc.details()[:120]}"
                    refused_s = time.perf_counter() - start
                    time.sleep(0.3)
                    stop.set()
                    prober.join()
                    rows.append({"frames": n, "message_bytes": size, "answer": answer, "refused_in_ms": refused_s * 1000,
                                 "healthz_worst_ms": worst[0] * 1000,
                                 "rss_growth_mib": (rss_bytes(pid) - before) / (1 << 20)})
                    print(json.dumps(rows[-1]), flush=True)
        finally:
            srv.stop()
    finally:
        shutil.rmtree(work, ignore_errors=True)
    out = REPO / "bench" / "results" / "hostile_messages.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"when": dt.datetime.now(dt.UTC).strftime("%Y-%m-%d %H:%MZ"), "rows": rows},
                              indent=2))


if __name__ == "__main__":
    main()
