"""strm smoke: build a model, export it, and stream frames through the torch-free runtime."""

from __future__ import annotations

import argparse


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("smoke", help="model smoke run: build, export, stream random frames via onnxruntime "
                                          "(needs the [train] extra)")
    p.add_argument("--arch", choices=["transformer", "rnn"], default="transformer")
    p.add_argument("--out", default=".strm-cache/smoke-bundle", help="where to write the bundle")
    p.add_argument("--frames", type=int, default=30)
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    import time

    import numpy as np

    from strm.export.onnx_export import export_bundle
    from strm.models.model import STRM, STRMConfig
    from strm.runtime import Runtime, StreamLocalizer

    cfg = STRMConfig(arch=args.arch, norm_bbox=(48.20, 16.36, 48.21, 16.38))
    model = STRM(cfg).eval()
    print(f"STRM {cfg.arch}: {model.num_parameters() / 1e6:.2f} M parameters")
    bundle = export_bundle(model, args.out, name="smoke")
    localizer = StreamLocalizer(Runtime(bundle))
    rng = np.random.default_rng(0)
    start = time.perf_counter()
    for i in range(args.frames):
        frame = rng.integers(0, 256, size=(240, 320, 3), dtype=np.uint8)
        fix = localizer.push_frame(i * cfg.frame_interval_s, frame)
    elapsed = time.perf_counter() - start
    print(f"streamed {args.frames} frames in {elapsed:.2f} s ({args.frames / elapsed:.1f} FPS); "
          f"last fix lat={fix.lat:.6f} lon={fix.lon:.6f} ±{fix.h_acc_m:.1f} m warming={fix.warming} fill={fix.fill}")
    return 0
