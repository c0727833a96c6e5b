"""strm train DATASET --arch transformer|rnn [--no-recon] --out RUN_DIR"""

from __future__ import annotations

import argparse
import sys


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("train", help="train an STRM on a built dataset (needs the [train] extra)",
                              description="Train as the paper does. Launch under `torchrun --nproc_per_node N` "
                                          "for DistributedDataParallel (NCCL on GPUs, gloo on CPUs).")
    p.add_argument("dataset", help="HDF5 dataset from `strm dataset build`")
    p.add_argument("--out", required=True, help="run directory (checkpoints, metrics.jsonl, config.json)")
    p.add_argument("--arch", choices=["transformer", "rnn"], default="transformer")
    p.add_argument("--rnn-cell", choices=["gru", "lstm"], default="gru")
    p.add_argument("--window-mode", choices=["sliding", "slots"], default="sliding",
                   help="sliding: each frame's own window, recomputed per frame; slots: past frames on a fixed "
                        "grid plus the frame itself with its offset, so serving caches the grid (O(1) per frame)")
    p.add_argument("--no-recon", action="store_true", help="the paper's ablation: no decoder, no reconstruction loss")
    p.add_argument("--preset", choices=["smoke", "medium", "paper"], default="smoke")
    p.add_argument("--test-drives", default="",
                   help="comma-separated drive ids of the dataset held out of training (never trained on)")
    p.add_argument("--lr", type=float, help="Adam learning rate (default: the preset's)")
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--epochs", type=int, dest="max_epochs", help="maximum epochs (default: the preset's)")
    p.add_argument("--kl-anneal-steps", type=int, help="steps for beta to rise from 0 to 1")
    p.add_argument("--patience", type=int, default=5, help="early-stopping patience in epochs")
    p.add_argument("--lr-plateau-patience", type=int, default=0,
                   help="cut the learning rate x0.3 after this many epochs without a better validation loss "
                        "(default 0: a constant rate, as in the paper)")
    p.add_argument("--decode-steps", type=int, help="timesteps per sequence decoded to a GMP (0 = all)")
    p.add_argument("--max-minutes", type=float, help="wall-clock budget")
    p.add_argument("--min-epochs", type=int, default=0, help="epochs the wall-clock budget never cuts (default 0)")
    p.add_argument("--stride", type=int, help="keep every N-th training window")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=0, dest="num_workers")
    p.add_argument("--device", default="auto", help="auto, cpu or cuda")
    p.add_argument("--resume", action="store_true", help="continue from RUN_DIR/last.*")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    from strm.train import TrainConfig, train

    cfg = TrainConfig(
        dataset=args.dataset, out=args.out, preset=args.preset, arch=args.arch, rnn_cell=args.rnn_cell,
        window_mode=args.window_mode, with_recon=not args.no_recon,
        test_drives=tuple(d for d in args.test_drives.split(",") if d),
        lr=args.lr, batch_size=args.batch_size, max_epochs=args.max_epochs, kl_anneal_steps=args.kl_anneal_steps,
        patience=args.patience, lr_plateau_patience=args.lr_plateau_patience, decode_steps=args.decode_steps,
        seed=args.seed, max_minutes=args.max_minutes, min_epochs=args.min_epochs,
        stride=args.stride, num_workers=args.num_workers, device=args.device, resume=args.resume,
    )
    try:
        train(cfg)
    except (ValueError, FileNotFoundError) as exc:  # bad flags or data: the reason, not a traceback
        print(f"strm train: error: {exc}", file=sys.stderr)
        return 2
    return 0
