"""strm train DATASET --arch transformer|rnn [--no-recon] [--config best.json] --out RUN_DIR"""

from __future__ import annotations

import argparse
import sys

# Flags left out of the command line take their value from --config, else from TrainConfig (its
# defaults are the ones shown in --help): every option defaults to None here so that the two can tell.
CONFIG_HELP = ("a configuration file, e.g. `strm tune`'s TUNE_DIR/best.json ({\"train\": {...}, \"model\": {...}}); "
               "flags given on the command line win over it")


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("train", help="train an STRM on a built dataset (needs the [train] extra)",
                              description="Train as the paper does. Launch under `torchrun --nproc_per_node N` "
                                          "for DistributedDataParallel (NCCL on GPUs, gloo on CPUs).")
    p.add_argument("dataset", help="HDF5 dataset from `strm dataset build`")
    p.add_argument("--out", required=True, help="run directory (checkpoints, metrics.jsonl, config.json)")
    p.add_argument("--config", help=CONFIG_HELP)
    p.add_argument("--arch", choices=["transformer", "rnn"], help="default transformer")
    p.add_argument("--rnn-cell", choices=["gru", "lstm"], help="default gru")
    p.add_argument("--window-mode", choices=["sliding", "slots"],
                   help="sliding (default): each frame's own window, recomputed per frame; slots: past frames on a "
                        "fixed grid plus the frame itself with its offset, so serving caches the grid (O(1) per frame)")
    p.add_argument("--no-recon", dest="with_recon", action="store_false", default=None,
                   help="the paper's ablation: no decoder, no reconstruction loss")
    p.add_argument("--preset", choices=["smoke", "medium", "paper"], help="model and loop sizes (default smoke)")
    p.add_argument("--test-drives", help="comma-separated drive ids of the dataset held out of training (never trained on)")
    p.add_argument("--lr", type=float, help="Adam learning rate (default: the preset's)")
    p.add_argument("--batch-size", type=int, help="default 16")
    p.add_argument("--epochs", type=int, dest="max_epochs", help="maximum epochs (default: the preset's)")
    p.add_argument("--kl-anneal-steps", type=int, help="steps for beta to rise from 0 to 1")
    p.add_argument("--patience", type=int, help="early-stopping patience in epochs (default 5)")
    p.add_argument("--lr-plateau-patience", type=int,
                   help="cut the learning rate x0.3 after this many epochs without a better validation loss "
                        "(default 0: a constant rate, as in the paper)")
    p.add_argument("--decode-steps", type=int, help="timesteps per sequence decoded to a GMP (0 = all)")
    p.add_argument("--max-minutes", type=float, help="wall-clock budget")
    p.add_argument("--min-epochs", type=int, help="epochs the wall-clock budget never cuts (default 0)")
    p.add_argument("--stride", type=int, help="keep every N-th training window")
    p.add_argument("--seed", type=int, help="default 0")
    p.add_argument("--workers", type=int, dest="num_workers", help="DataLoader workers (default 0)")
    p.add_argument("--device", help="auto (default), cpu or cuda")
    p.add_argument("--resume", action="store_true", default=None, help="continue from RUN_DIR/last.*")
    p.set_defaults(handler=run)


FIELDS = ("arch", "rnn_cell", "window_mode", "with_recon", "preset", "lr", "batch_size", "max_epochs",
          "kl_anneal_steps", "patience", "lr_plateau_patience", "decode_steps", "seed", "max_minutes", "min_epochs",
          "stride", "num_workers", "device", "resume")


def run(args: argparse.Namespace) -> int:
    from strm.training.train import TrainConfig, train

    given = {name: getattr(args, name) for name in FIELDS if getattr(args, name) is not None}
    if args.test_drives is not None:
        given["test_drives"] = tuple(d for d in args.test_drives.split(",") if d)
    try:
        if args.config:
            cfg = TrainConfig.from_file(args.config, dataset=args.dataset, out=args.out, **given)
        else:
            cfg = TrainConfig(dataset=args.dataset, out=args.out, **given)
        train(cfg)
    except (ValueError, FileNotFoundError) as exc:  # bad flags or data: the reason, not a traceback
        print(f"strm train: error: {exc}", file=sys.stderr)
        return 2
    return 0
