"""strm localize IMAGE... --server URL: localise an image sequence (or one video) over REST.

Images are sent in one POST /v1/localize with capture times from --timestamps or, by default,
0, --interval, 2·--interval, ... seconds. A single video file goes to POST /v1/localize:video,
which samples one frame per --interval seconds on the server.
"""

from __future__ import annotations

import argparse

from strm_cli.commands.stream import _latlon

VIDEO_SUFFIXES = (".mp4", ".avi", ".mkv", ".mov", ".webm", ".m4v")


def register(subparsers) -> None:
    p = subparsers.add_parser("localize", help="localise images (or a video) over the REST API",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("images", nargs="+", metavar="IMAGE", help="JPEG/PNG frames in capture order, or one video")
    p.add_argument("--server", required=True, help="base URL of the REST listener, e.g. http://127.0.0.1:8080")
    p.add_argument("--timestamps", help="comma-separated capture times in seconds, one per image")
    p.add_argument("--interval", type=float, default=1.0, help="seconds between images when --timestamps is absent")
    p.add_argument("--prior", type=_latlon, help="LAT,LON that picks the model")
    p.add_argument("--model", help="pin a model: name, name@version or name@alias")
    p.add_argument("--api-key", help="API key (default: $STRM_API_KEY)")
    p.add_argument("--json", action="store_true", help="print the results as JSON lines")
    p.add_argument("--geojson", metavar="OUT.json", help="write the track as GeoJSON")
    p.add_argument("--gpx", metavar="OUT.gpx", help="write the track as GPX")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    import dataclasses
    import json
    import sys

    from strm_client import RestClient
    from strm_client.tracks import write_geojson, write_gpx

    with RestClient(args.server, api_key=args.api_key) as rest:
        # A refusal (RestError) is strm_cli.main's to print: one line, with what to do about it.
        if len(args.images) == 1 and args.images[0].lower().endswith(VIDEO_SUFFIXES):
            results = rest.localize_video(args.images[0], args.interval, prior=args.prior, model=args.model)
        else:
            if args.timestamps:
                ts = [float(x) for x in args.timestamps.split(",") if x.strip()]
                if len(ts) != len(args.images):
                    raise ValueError(f"{len(args.images)} images but {len(ts)} timestamps")
            else:
                ts = [i * args.interval for i in range(len(args.images))]
            results = rest.localize(args.images, ts, prior=args.prior, model=args.model)
    for r in results:
        if args.json:
            d = dataclasses.asdict(r)
            d.pop("gmp", None)
            print(json.dumps(d))
        elif r.ok and r.fix is not None:
            print(f"{r.sequence:4d}  t={r.capture_time:10.3f}  {r.fix.lat:.6f} {r.fix.lon:.6f}  "
                  f"±{r.fix.horizontal_accuracy_m:.1f} m  {r.model}{'  warming' if r.warming else ''}")
        else:
            print(f"{r.sequence:4d}  error {r.code}: {r.message}")
    sparse = [r for r in results if r.warming_reason]
    if sparse:  # every fix of such a call is a one-frame window: say why, once
        print(f"note: {len(sparse)} of {len(results)} fixes were warming because {sparse[-1].warming_reason} "
              f"(--interval sets the spacing)", file=sys.stderr)
    if args.geojson:
        write_geojson(args.geojson, results)
    if args.gpx:
        write_gpx(args.gpx, results)
    return 0 if any(r.ok for r in results) else 1
