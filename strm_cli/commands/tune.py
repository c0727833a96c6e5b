"""strm tune DATASET --val-drives DRIVE_DIR... [--space SPACE.yaml] --out TUNE_DIR"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from strm_cli.commands import positive_seconds


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "tune", help="search hyperparameters the paper's way on Ray Tune (needs the [tune] extra)",
        description="TPE (Optuna via Ray Tune's OptunaSearch) over a YAML space; ASHA stops poor trials on the "
                    "validation loss of each epoch; each configuration trains with N seeds on a stratified "
                    "subsample and is scored by its stream-mode error on the validation drives. Writes "
                    "TUNE_DIR/best.json (for `strm train --config`), trials.csv/.md, plots and report.md.")
    p.add_argument("dataset", help="HDF5 dataset from `strm dataset build`")
    p.add_argument("--out", required=True, help="search folder (Ray Tune's experiment under TUNE_DIR/search)")
    p.add_argument("--val-drives", nargs="+", required=True, metavar="DRIVE_DIR",
                   help="raw drive folders that score each configuration; the dataset's drives of these names "
                        "never train")
    p.add_argument("--space", help="search space YAML (default: the paper's parameters, strm/tuning/default_space.yaml)")
    p.add_argument("--test-drives", default="", help="comma-separated dataset drives held out of every trial")
    p.add_argument("--samples", type=int, default=20, help="configurations to try (default 20)")
    p.add_argument("--seeds", type=int, default=5, help="seeds per configuration (default 5, as the paper)")
    p.add_argument("--metric", choices=["median_m", "auc"], default="median_m",
                   help="objective: the stream-mode median error (minimised) or the LPC AUC (maximised)")
    p.add_argument("--score", choices=["served", "head"], default="served",
                   help="which fix the objective scores: the served one (the head refined and tracked over the "
                        "latent map of the training frames, at default settings; default) or the head's alone")
    p.add_argument("--tracker", action=argparse.BooleanOptionalAction, default=None,
                   help="the served score's tracker, as strm export --tracker / --no-tracker: with --no-tracker the "
                        "served fix is the head refined by the map, as export serves a region whose validation "
                        "drive the tracker does not help (default: tracked whenever the dataset has a camera)")
    p.add_argument("--stop-on", choices=["val_loss", "score"], default="val_loss",
                   help="what ASHA compares trials by at its rungs: the validation loss (default), or the objective "
                        "itself (each trial is scored at every rung); the served fix's map and tracker settings "
                        "never move the loss")
    p.add_argument("--subsample", type=float, default=0.1, help="share of the training frames (default 0.1)")
    p.add_argument("--cell-m", type=float, default=50.0, help="the subsample's spatial strata, metres (default 50)")
    p.add_argument("--threads-per-trial", type=int, default=1, help="torch and onnxruntime threads per trial")
    p.add_argument("--cpus", type=int, help="CPUs of the local Ray (default: every core)")
    p.add_argument("--max-concurrent", type=int, help="trials at once (default: CPUs / threads per trial)")
    p.add_argument("--address", help="join an existing Ray cluster (e.g. auto, or ray://head:10001) instead of a "
                                     "local one")
    p.add_argument("--resume", action="store_true", help="go on with the search in TUNE_DIR")
    p.add_argument("--budget-minutes", type=float, help="stop the whole search after this long")
    p.add_argument("--trial-minutes", type=float, help="wall-clock budget of each seed's training")
    p.add_argument("--epochs", type=int, dest="max_epochs", help="maximum epochs per trial (default: the preset's)")
    p.add_argument("--grace-epochs", type=int, default=2, help="epochs before ASHA may stop a trial (default 2)")
    p.add_argument("--eval-every", type=int, default=0,
                   help="also score the best checkpoint on the validation drives every N epochs (default 0: "
                        "only where it can be the trial's last score, at the end and at ASHA's rungs)")
    p.add_argument("--stream-interval", type=positive_seconds, default=1.0, dest="stream_interval_s",
                   help="seconds between the frames each configuration's score streams (as strm evaluate's)")
    p.add_argument("--search-seed", type=int, default=0)
    p.add_argument("--no-progress", dest="progress", action="store_false", help="no live table of the trials")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    from strm.tuning.report import rows_from_results, write_outputs
    from strm.tuning.scheduler import STOPPED_FILE, read_stopped
    from strm.tuning.search import SearchError, SearchSettings, run_search
    from strm.tuning.space import SearchSpaceError

    settings = SearchSettings(
        dataset=args.dataset, out=args.out, val_drive_dirs=tuple(args.val_drives), space_path=args.space,
        test_drives=tuple(d for d in args.test_drives.split(",") if d), samples=args.samples, seeds=args.seeds,
        metric=args.metric, score=args.score, tracker=args.tracker, stop_on=args.stop_on, subsample=args.subsample,
        cell_m=args.cell_m,
        search_seed=args.search_seed, threads_per_trial=args.threads_per_trial, cpus=args.cpus,
        max_concurrent=args.max_concurrent,
        address=args.address, resume=args.resume, budget_minutes=args.budget_minutes,
        trial_minutes=args.trial_minutes, max_epochs=args.max_epochs, grace_epochs=args.grace_epochs,
        eval_every=args.eval_every, stream_interval_s=args.stream_interval_s, progress=args.progress)
    try:
        results, space, subsample = run_search(settings)
    except (SearchError, SearchSpaceError, FileNotFoundError) as exc:
        print(f"strm tune: error: {exc}", file=sys.stderr)
        return 2
    from dataclasses import asdict

    rows = rows_from_results(results, settings.metric, read_stopped(Path(args.out) / STOPPED_FILE))
    summary = write_outputs(args.out, rows, space, settings.metric, subsample, asdict(settings))
    for row in rows:
        if row.status == "error":
            print(f"trial {row.trial_id} failed: {row.error}", file=sys.stderr)
    print(f"{summary['trials']} configurations, {summary['completed']} completed, {summary['errors']} failed; "
          + (f"best: trial {summary['best']} -> {args.out}/best.json" if summary["best"] else "no best.json")
          + f"; report: {args.out}/report.md")
    return 0 if summary["best"] else 1
