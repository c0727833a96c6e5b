"""Stream a video file (or a camera index) and print one fix per frame; survives replica loss.

    python examples/stream_video.py drive.mp4 --server 127.0.0.1:50051 --prior 48.01,11.01
    python examples/stream_video.py 0 --server a:50051,b:50051      # camera 0, two replicas
"""

import argparse

from strm_client import Client

p = argparse.ArgumentParser()
p.add_argument("source", help="video file, or a camera index")
p.add_argument("--server", default="127.0.0.1:50051", help="HOST:PORT, or several comma-separated replicas")
p.add_argument("--prior", help="LAT,LON")
p.add_argument("--every-s", type=float, default=1.0)
p.add_argument("--api-key", help="default: $STRM_API_KEY")
args = p.parse_args()

source = int(args.source) if args.source.isdigit() else args.source
prior = tuple(float(x) for x in args.prior.split(",")) if args.prior else None
with Client(args.server.split(","), api_key=args.api_key) as client:
    stream = client.stream(source, prior=prior, every_s=args.every_s,
                           on_event=lambda kind, info: print(f"[{kind}] {info['code']} -> {info['to']}"))
    for r in stream:
        if r.ok:
            print(f"#{r.sequence} {r.fix.lat:.6f} {r.fix.lon:.6f} ±{r.fix.horizontal_accuracy_m:.1f} m "
                  f"{r.model}{' (warming)' if r.warming else ''}")
        else:
            print(f"#{r.sequence} error {r.code}: {r.message}")
    print(f"session {stream.session_id}, {stream.reconnects} reconnects")
