"""strm export CHECKPOINT --out BUNDLE_DIR"""

from __future__ import annotations

import argparse
import sys


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("export", help="export a checkpoint to a bundle (3 ONNX graphs + manifest.json; "
                                           "needs the [train] extra)")
    p.add_argument("checkpoint", help="a .safetensors checkpoint written by strm train")
    p.add_argument("--out", required=True, help="bundle directory to write")
    p.add_argument("--name", default="region", help="region slug for the manifest (default: region)")
    p.add_argument("--version", type=int, default=1, help="bundle version, a positive integer")
    p.add_argument("--dataset", help="frames for the latent map (default: the dataset the run trained on)")
    p.add_argument("--no-latent-map", action="store_true",
                   help="serve the head's fixes alone: no latent map of the training frames (and no tracker)")
    p.add_argument("--map-descriptor", choices=["auto", "mu", "thumbnail", "place"], default="auto",
                   help="what the latent map looks frames up by: the encoder's mu, a grey thumbnail, the place "
                        "descriptor of --place, or (default) whichever refines the validation drive better")
    p.add_argument("--place", metavar="RUN_DIR",
                   help="carry this `strm place train` run's place descriptor (place.onnx), for the latent map")
    p.add_argument("--map-refine", action=argparse.BooleanOptionalAction, default=None,
                   help="refine the head's fixes by the latent map (default: when that beats the head on the "
                        "validation drive; otherwise the map only seeds the tracker)")
    p.add_argument("--tracker", action=argparse.BooleanOptionalAction, default=None,
                   help="track fixes over the region's image (default: when the drives had a camera.json and it "
                        "localises the validation drive better than the fixes without it)")
    p.add_argument("--tracker-profile", choices=["auto", "aerial", "street"], default="auto",
                   help="what the tracker starts from: the whole view as ground and global search (aerial), or "
                        "the road ahead only, finer, found by the place descriptor (street); default: both for a "
                        "camera 5 m or less above the ground, keeping the one that localises the validation drive "
                        "better")
    p.add_argument("--region", help="region folder for the tracker's ground map (default: the dataset's)")
    p.add_argument("--dem", metavar="GEOTIFF",
                   help="the ground's heights for the tracker: a DEM in any CRS, metres (default: the region "
                        "folder's dem.tif when it has one; without one the ground is taken as flat)")
    p.add_argument("--no-dem", action="store_true", help="take the ground as flat even when the region has a dem.tif")
    p.add_argument("--map-held-out", action="store_true",
                   help="the latent map also holds the drives the run held out of training (its validation day, "
                        "never a test day): the served fix is fitted on each against the map without it")
    p.add_argument("--fit-drives", nargs="+", metavar="DRIVE",
                   help="the dataset's drives to fit the served fix on (its map's settings, radius, tracker) "
                        "instead of the run's held-out drive: several days fit a radius that holds on another")
    p.add_argument("--serving", metavar="JSON",
                   help="the served fix's settings to use instead of the run's: a best.json of strm tune (its "
                        "\"serving\" object) or such an object, {\"map\": {...}, \"tracker\": {...}}; each field it "
                        "names wins, and only the rest is fitted on the validation drive")
    p.set_defaults(handler=run)


def read_serving(path: str) -> dict:
    """The "serving" object of a best.json, or the file's own object; ValueError names the file."""
    import json
    from pathlib import Path

    try:
        doc = json.loads(Path(path).read_text())
    except (OSError, ValueError) as exc:
        raise ValueError(f"--serving {path}: not a readable JSON file ({exc})") from None
    if isinstance(doc, dict) and "serving" in doc:
        doc = doc["serving"]
    from strm.bundle.manifest import serving_settings

    return serving_settings(doc, f"--serving {path}")


def run(args: argparse.Namespace) -> int:
    from strm.bundle.errors import DataFormatError
    from strm.bundle.manifest import read_manifest
    from strm.export.onnx_export import export_checkpoint

    try:
        serving = read_serving(args.serving) if args.serving else None
        out, model = export_checkpoint(args.checkpoint, args.out, name=args.name, version=args.version,
                                       latent_map=not args.no_latent_map, dataset=args.dataset,
                                       descriptor=args.map_descriptor,
                                       tracker=False if args.no_latent_map and args.tracker is None else args.tracker,
                                       region_dir=args.region, map_refine=args.map_refine, serving=serving,
                                       dem=False if args.no_dem else args.dem, place=args.place,
                                       tracker_profile=args.tracker_profile, map_held_out=args.map_held_out,
                                       fit_drives=args.fit_drives)
    except (ValueError, FileNotFoundError, DataFormatError) as exc:  # the reason, not a traceback
        print(f"strm export: error: {exc}", file=sys.stderr)
        return 2
    manifest = read_manifest(out)
    spec = manifest.latent_map
    mapped = (f", latent map of {spec.frames} frames ({spec.descriptor}{'' if spec.refine else ', not refining'})"
              if spec else ", no latent map")
    if manifest.tracker is not None and manifest.ground_map is not None:  # BundleManifest: a tracker has both
        profile = manifest.tracker.calibration.get("profile", "aerial")
        mapped += f", {profile} tracker over a {manifest.ground_map.width}x{manifest.ground_map.height} ground map"
        if manifest.terrain is not None:
            mapped += f" on terrain of {manifest.terrain.max_m - manifest.terrain.min_m:.1f} m relief ({manifest.terrain.source})"
    elif spec is not None and args.tracker is None:
        dropped = spec.calibration.get("tracker")
        mapped += (", no tracker (the drives had no camera.json)" if manifest.camera is None or not dropped else
                   f", no tracker (on the validation drive it reached AUC {dropped['tracked_auc']:.3f}, the fixes "
                   f"without it {dropped['untracked_auc']:.3f})")
    print(f"wrote bundle {out} ({model.cfg.arch}, {model.num_parameters() / 1e6:.1f} M parameters{mapped})")
    return 0
