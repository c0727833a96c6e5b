"""strm export CHECKPOINT --out BUNDLE_DIR"""

from __future__ import annotations

import argparse
import sys


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("export", help="export a checkpoint to a bundle (3 ONNX graphs + manifest.json)")
    p.add_argument("checkpoint", help="a .safetensors checkpoint written by strm train")
    p.add_argument("--out", required=True, help="bundle directory to write")
    p.add_argument("--name", default="region", help="region slug for the manifest (default: region)")
    p.add_argument("--version", type=int, default=1, help="bundle version, a positive integer")
    p.add_argument("--dataset", help="frames for the latent map (default: the dataset the run trained on)")
    p.add_argument("--no-latent-map", action="store_true",
                   help="serve the head's fixes alone: no latent map of the training frames")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    from strm.export import export_checkpoint
    from strm.manifest import read_manifest

    try:
        out, model = export_checkpoint(args.checkpoint, args.out, name=args.name, version=args.version,
                                       latent_map=not args.no_latent_map, dataset=args.dataset)
    except (ValueError, FileNotFoundError) as exc:  # a bad name, version or dataset: the reason, not a traceback
        print(f"strm export: error: {exc}", file=sys.stderr)
        return 2
    spec = read_manifest(out).latent_map
    mapped = f", latent map of {spec.frames} frames" if spec else ", no latent map"
    print(f"wrote bundle {out} ({model.cfg.arch}, {model.num_parameters() / 1e6:.1f} M parameters{mapped})")
    return 0
