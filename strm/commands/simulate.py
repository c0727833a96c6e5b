"""`strm simulate WORLD_DIR`: write a synthetic region and raw drives (docs/data-format.md)."""

from __future__ import annotations

import argparse


def _size(text: str) -> tuple[int, int]:
    """'128' -> (128, 128); '160x120' -> (160, 120) as (width, height)."""
    try:
        parts = [int(p) for p in text.lower().split("x")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected N or WxH, got {text!r}") from None
    if len(parts) == 1:
        parts *= 2
    if len(parts) != 2 or min(parts) < 8:
        raise argparse.ArgumentTypeError(f"expected N or WxH with sides >= 8, got {text!r}")
    return parts[0], parts[1]


def register(subparsers) -> None:
    p = subparsers.add_parser("simulate", help="simulate a world: region GeoTIFF + raw drives",
                              description=__doc__)
    p.add_argument("world_dir", metavar="WORLD_DIR")
    p.add_argument("--preset", choices=["campus", "downtown", "tiny"], default="campus")
    p.add_argument("--drives", type=int, default=4, help="number of drives (one per simulated day)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--duration-s", type=float, default=None, help="seconds per drive (default: preset)")
    p.add_argument("--fps", type=float, default=None, help="video frame rate (default: preset)")
    p.add_argument("--size", type=_size, default=(128, 128), help="render size N or WxH (default 128)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing region/ and drives/")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    from strm.sim.simulate import SimConfig, simulate

    if args.drives < 1:
        raise SystemExit("strm simulate: --drives must be >= 1")
    cfg = SimConfig(preset=args.preset, drives=args.drives, seed=args.seed, duration_s=args.duration_s,
                    fps=args.fps, size=args.size, progress=not args.quiet)
    try:
        meta = simulate(args.world_dir, cfg, overwrite=args.overwrite)
    except FileExistsError as exc:
        raise SystemExit(f"strm simulate: {exc}") from None
    for d in meta["drives"]:
        print(f"{d['name']}: {d['frames']} frames, {d['duration_s']:.0f} s, {d['rtk']} + {d['phone']}, "
              f"RTK h_acc>5 m {100 * d['rtk_bad_fraction']:.0f} %, phone median error "
              f"{d['phone_median_error_m']:.1f} m")
    print(f"wrote {args.world_dir}/region and {len(meta['drives'])} drives in {meta['seconds']:.1f} s")
    return 0
