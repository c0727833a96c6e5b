"""`strm place train DATASET --out RUN_DIR`: a place descriptor trained for place recognition (strm.models.place)."""

from __future__ import annotations

import argparse
import sys


def register(subparsers) -> None:
    p = subparsers.add_parser("place", help="train a place descriptor for the latent map (needs the [train] extra)",
                              description=__doc__)
    sub = p.add_subparsers(dest="place_command", metavar="COMMAND", required=True)
    t = sub.add_parser("train", help="train on a dataset's drives, validate on others")
    t.add_argument("dataset")
    t.add_argument("--out", required=True, help="run directory (place.pt, place.json, metrics.jsonl)")
    t.add_argument("--val-drives", nargs="+", default=[], help="drives to validate on (recall@1 of their frames "
                                                               "among the training frames); held out of training")
    t.add_argument("--test-drives", nargs="+", default=[], help="drives never used (the held-out test drives)")
    t.add_argument("--epochs", type=int, default=40)
    t.add_argument("--max-minutes", type=float, default=30.0)
    t.add_argument("--seed", type=int, default=0)
    t.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    from strm.data.dataset import DriveDataset
    from strm.models.place import PlaceConfig, train_place

    try:
        with DriveDataset(args.dataset) as data:
            unknown = [d for d in args.val_drives + args.test_drives if d not in data.drives]
            if unknown:
                raise ValueError(f"unknown drive(s) {unknown}; the dataset has {list(data.drives)}")
            train = [d for d in data.drives if d not in args.val_drives and d not in args.test_drives]
        summary = train_place(args.dataset, args.out, train, args.val_drives,
                              PlaceConfig(epochs=args.epochs, seed=args.seed), max_minutes=args.max_minutes)
    except (ValueError, FileNotFoundError) as exc:
        print(f"strm place: error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {args.out}: recall@1 {summary['val_recall_at_1']:.3f} on {summary['val_drives']} after "
          f"{summary['epochs']} epochs ({summary['parameters'] / 1e3:.0f} k parameters)")
    return 0
