"""strm demo: simulate, build, train, export, serve, upload, stream over gRPC, score. See strm_cli/demo.py."""

from __future__ import annotations

import argparse

from strm_cli.commands import demo_drives, positive_seconds


def register(subparsers) -> None:
    p = subparsers.add_parser("demo", help="the end-to-end demo: simulated world -> trained model -> live service -> "
                                           "streamed fixes -> accuracy table (needs the [train] extra)", description=__doc__)
    p.add_argument("--cache-dir", default=".strm-cache/demo", help="artifact cache (default .strm-cache/demo)")
    p.add_argument("--out", help="report folder (default: CACHE/<key>/report)")
    p.add_argument("--quick", action="store_true", help="a minute-scale variant (6 × 150 s drives)")
    p.add_argument("--fresh", action="store_true", help="ignore cached artifacts of this configuration")
    p.add_argument("--drives", type=demo_drives,
                   help="simulated drives, at least 3 (default 7: the last is the test drive, the one before it validation)")
    p.add_argument("--duration-s", type=positive_seconds, help="seconds per drive (default 300)")
    p.add_argument("--epochs", type=int, help="training epochs (default: the smoke preset's)")
    p.add_argument("--seed", type=int, help="world and training seed (default 0)")
    p.add_argument("--keep-serving", action="store_true",
                   help="after streaming, keep the service up (operator page at /) until Ctrl-C")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from strm_cli.demo import DemoConfig, run_demo

    cfg = DemoConfig.quick() if args.quick else DemoConfig()
    overrides = {k: v for k, v in (("drives", args.drives), ("duration_s", args.duration_s), ("epochs", args.epochs),
                                   ("seed", args.seed)) if v is not None}
    run_demo(replace(cfg, **overrides), args.cache_dir, args.out, fresh=args.fresh, keep_serving=args.keep_serving)
    return 0
