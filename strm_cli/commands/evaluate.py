"""strm evaluate MODEL DRIVE_DIR... --region REGION_DIR --out REPORT_DIR"""

from __future__ import annotations

import argparse
from pathlib import Path

from strm_cli.commands import positive_seconds


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "evaluate", help="stream held-out drives through models; LPC/AUC report with baselines "
                "(needs the [data] extra; [train] for a run dir)",
        description="MODEL is a bundle or a run directory; several comma-separated paths (seeds) form one "
                    "method with a mean curve and a min-max band. --compare adds more methods.")
    p.add_argument("model", help="bundle or run dir, or several comma-separated (seeds of one method)")
    p.add_argument("drives", nargs="+", metavar="DRIVE_DIR", help="held-out raw drive folders")
    p.add_argument("--region", required=True, help="region folder with the satellite base image")
    p.add_argument("--out", required=True, help="report folder")
    p.add_argument("--label", default=None, help="name of MODEL's method in the report (default: its arch)")
    p.add_argument("--compare", action="append", default=[], metavar="LABEL=PATH[,PATH...]",
                   help="another method, e.g. rnn=runs/rnn-s0,runs/rnn-s1 (repeatable)")
    p.add_argument("--dataset", help="training dataset for the retrieval baseline (default: the run's own)")
    p.add_argument("--no-retrieval", action="store_true")
    p.add_argument("--t-max", type=float, default=20.0, help="AUC threshold range in metres (default 20)")
    p.add_argument("--stream-interval", type=positive_seconds, default=1.0, help="seconds between streamed frames")
    p.add_argument("--max-h-acc", type=float, default=5.0, help="score only frames whose RTK h_acc is within this")
    p.set_defaults(handler=run)


def resolve_model(path: str | Path, cache_dir: Path | None = None) -> tuple[Path, dict]:
    """A bundle directory as is; a run directory is exported (once) from its best checkpoint.

    Returns (bundle_dir, run metadata such as the training dataset and test drives)."""
    import json

    path = Path(path)
    if (path / "manifest.json").is_file():
        return path, {}
    ckpt = path / "best.safetensors"
    if not ckpt.is_file():
        raise FileNotFoundError(f"{path} is neither a bundle (manifest.json) nor a run directory (best.safetensors)")
    bundle = path / "bundle"
    from strm.models.checkpoint import read_checkpoint_metadata
    _, extra = read_checkpoint_metadata(ckpt)
    stale = not (bundle / "manifest.json").is_file() or (bundle / "manifest.json").stat().st_mtime < ckpt.stat().st_mtime
    if stale:
        from strm.export.onnx_export import export_checkpoint

        export_checkpoint(ckpt, bundle, name=_slug(path.name))
    if (path / "config.json").is_file():
        extra = {**json.loads((path / "config.json").read_text()).get("split", {}), **extra}
    return bundle, extra


def _slug(text: str) -> str:
    import re

    slug = re.sub(r"[^a-z0-9-]+", "-", text.lower()).strip("-")
    return slug[:63] or "model"


def _label_for(path: str) -> str:
    from strm.bundle.manifest import read_manifest

    bundle, _ = resolve_model(path)
    m = read_manifest(bundle)
    return m.arch + ("" if m.with_recon else " (no recon)")


def run(args: argparse.Namespace) -> int:
    from strm.evaluation.evaluate import ModelSource, evaluate_models
    from strm.evaluation.report import table, write_report

    paths = [p for p in args.model.split(",") if p]
    groups = {args.label or _label_for(paths[0]): paths}
    for spec in args.compare:
        label, _, rest = spec.partition("=")
        if not rest:
            raise SystemExit(f"--compare wants LABEL=PATH[,PATH...], got {spec!r}")
        groups[label] = [p for p in rest.split(",") if p]
    models = {label: [ModelSource(p, *resolve_model(p)) for p in group] for label, group in groups.items()}
    runs = evaluate_models(models, args.drives, stream_interval_s=args.stream_interval, max_h_acc_m=args.max_h_acc,
                           dataset=args.dataset, retrieval=not args.no_retrieval)
    metrics = write_report(args.out, runs, args.region, t_max_m=args.t_max)
    print(table(metrics["methods"], args.t_max))
    print(f"report: {args.out}/report.md")
    return 0
