"""`strm dataset build REGION_DIR DRIVE_DIR... --out DATASET`: raw drives -> HDF5 dataset."""

from __future__ import annotations

import argparse

from strm_cli.commands.simulate import _size


def register(subparsers) -> None:
    p = subparsers.add_parser("dataset", help="build training datasets from raw drives (needs the [data] extra)", description=__doc__)
    sub = p.add_subparsers(dest="dataset_command", metavar="SUBCOMMAND")
    b = sub.add_parser("build", help="sync, filter, crop and store drives as one HDF5 file")
    b.add_argument("region_dir", metavar="REGION_DIR", help="folder with the base image")
    b.add_argument("drive_dirs", metavar="DRIVE_DIR", nargs="+", help="drive folders (their names are the drive ids)")
    b.add_argument("--out", required=True, metavar="DATASET", help="output .h5 file")
    b.add_argument("--interval-s", type=float, default=1.0, help="sample one frame every N seconds (default 1)")
    b.add_argument("--max-h-acc-m", type=float, default=5.0, help="drop fixes less accurate than this (default 5)")
    b.add_argument("--fpp-size", type=_size, default=(128, 128), help="stored FPP size N or WxH (default 128)")
    b.add_argument("--gmp-size", type=int, default=128, help="GMP crop side in pixels (default 128)")
    b.add_argument("--gmp-ground-m", type=float, default=64.0, help="GMP crop side on the ground (default 64 m)")
    b.add_argument("--heading-up", action="store_true", help="rotate GMP crops so the heading points up")
    b.add_argument("--rtk-max-gap-s", type=float, default=2.0, help="never interpolate RTK across a longer gap")
    b.add_argument("--quiet", action="store_true", help="no progress bar")
    b.set_defaults(handler=build)


def build(args: argparse.Namespace) -> int:
    from strm.data.pipeline import BuildConfig, build_dataset

    cfg = BuildConfig(interval_s=args.interval_s, max_h_acc_m=args.max_h_acc_m, fpp_size=args.fpp_size,
                      gmp_size_px=args.gmp_size, gmp_ground_m=args.gmp_ground_m, heading_up=args.heading_up,
                      rtk_max_gap_s=args.rtk_max_gap_s, progress=not args.quiet)
    summary = build_dataset(args.region_dir, args.drive_dirs, args.out, cfg)
    summary.render()
    return 0
