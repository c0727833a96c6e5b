"""Per-frame CPU cost of the paper-size STRM, torch eager vs onnxruntime.

    python bench/model_cpu.py [--arch transformer|rnn] [--repeats 20]

Rows: encoder (one frame), head over a 24-frame window, decoder (one GMP), and the
full-window recompute a naive server does per frame (24 encodes + head + decode).
"""

from __future__ import annotations

import argparse
import platform
import statistics
import tempfile
import time

import numpy as np
import torch

from strm.export.onnx_export import export_bundle
from strm.models.model import STRM, STRMConfig
from strm.runtime import Runtime


def timed(fn, repeats: int) -> float:
    fn()  # warm-up
    samples = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        samples.append(time.perf_counter() - start)
    return statistics.median(samples) * 1e3


def part_timings(model, rt, repeats: int = 20) -> list[tuple[str, float, float]]:
    """(part, torch eager ms, onnxruntime ms) for one frame's parts, on the same weights."""
    cfg = model.cfg
    rng = np.random.default_rng(0)
    frame = rng.random((1, 3, *cfg.fpp_size), dtype=np.float32)
    window_frames = rng.random((cfg.seq_len, 3, *cfg.fpp_size), dtype=np.float32)
    mu_window = rng.standard_normal((1, cfg.seq_len, cfg.latent_dim), dtype=np.float32)
    latent = rng.standard_normal((1, cfg.latent_dim), dtype=np.float32)
    t = {k: torch.from_numpy(v) for k, v in
         dict(frame=frame, window_frames=window_frames, mu_window=mu_window, latent=latent).items()}

    def torch_full():
        mu = model.encode(t["window_frames"]).unsqueeze(0)
        out = model.run_head(mu)
        model.decode(out.latent[:, -1])

    def ort_full():
        mu = rt.encode(window_frames)[None]
        out = rt.head(mu)
        rt.decode(out.latent[:, -1])

    with torch.inference_mode():
        return [
            ("encoder (1 frame)", timed(lambda: model.encode(t["frame"]), repeats), timed(lambda: rt.encode(frame), repeats)),
            (f"head ({cfg.seq_len}-frame window)", timed(lambda: model.run_head(t["mu_window"]), repeats),
             timed(lambda: rt.head(mu_window), repeats)),
            ("decoder (1 GMP)", timed(lambda: model.decode(t["latent"]), repeats), timed(lambda: rt.decode(latent), repeats)),
            ("full-window recompute", timed(torch_full, repeats), timed(ort_full, repeats)),
        ]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--arch", choices=["transformer", "rnn"], default="transformer")
    parser.add_argument("--repeats", type=int, default=20)
    args = parser.parse_args()

    torch.manual_seed(0)
    cfg = STRMConfig(arch=args.arch, norm_bbox=(48.2, 16.36, 48.21, 16.38))
    model = STRM(cfg).eval()
    with tempfile.TemporaryDirectory() as tmp:
        rt = Runtime(export_bundle(model, f"{tmp}/bundle"))
        rows = part_timings(model, rt, args.repeats)
    enc, head, dec = (rows[i][2] for i in range(3))
    print(f"STRM {cfg.arch}, {model.num_parameters() / 1e6:.1f} M parameters, 128x128, "
          f"torch {torch.__version__} ({torch.get_num_threads()} threads), {platform.processor() or platform.machine()}")
    print("| part | torch eager ms/frame | onnxruntime ms/frame | speed-up |")
    print("|---|---:|---:|---:|")
    for name, a, b in rows:
        print(f"| {name} | {a:.2f} | {b:.2f} | {a / b:.1f}x |")
    print(f"streaming per frame (encode once + head), onnxruntime: {enc + head:.2f} ms = {1e3 / (enc + head):.0f} FPS; "
          f"with a GMP every frame: {enc + head + dec:.2f} ms = {1e3 / (enc + head + dec):.0f} FPS")


if __name__ == "__main__":
    main()
