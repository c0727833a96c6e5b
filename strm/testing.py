"""Small models and synthetic data for tests, benchmarks and examples.

The tiny models need torch (the `train` extra); the frames and archives need only numpy and opencv.
"""

from __future__ import annotations

import io
import tarfile
from pathlib import Path

import cv2
import numpy as np

from strm.model import STRMConfig

TINY = dict(
    latent_dim=24, d_model=32, n_head=4, n_layer=2, d_ff=64, seq_len=6, fpp_size=(32, 32), gmp_size=(32, 32),
    enc_channels=(8, 8, 8, 8), dec_channels=(16, 16, 8, 8, 8), coord_hidden=16,
)


def tiny_config(**overrides) -> STRMConfig:
    """A model of a few hundred thousand parameters that exports in under a second."""
    return STRMConfig(**{**TINY, **overrides})


def make_tiny_bundle(out_dir: str | Path, name: str = "tiny", version: int = 1,
                     norm_bbox=(48.20, 16.36, 48.21, 16.38), region_bbox=None, seed: int = 0, **overrides) -> Path:
    """Export an untrained tiny model as a complete bundle."""
    import torch

    from strm.export import export_bundle
    from strm.model import STRM

    torch.manual_seed(seed)
    model = STRM(tiny_config(norm_bbox=tuple(norm_bbox), **overrides)).eval()
    return export_bundle(model, out_dir, name=name, version=version, region_bbox=region_bbox)


def pack_bundle(bundle: str | Path) -> bytes:
    """A bundle directory as the .tar.gz an upload sends (its files under `bundle/`)."""
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as tf:
        for f in sorted(Path(bundle).iterdir()):
            tf.add(f, arcname=f"bundle/{f.name}")
    return buf.getvalue()


def drive_frames(n: int, size=(48, 64), seed: int = 0) -> list[np.ndarray]:
    """A synthetic drive: a textured scene sliding past the camera, one RGB frame per step."""
    rng = np.random.default_rng(seed)
    h, w = size
    world = cv2.GaussianBlur(rng.integers(0, 255, (h, w * 4 + n * 3, 3), dtype=np.uint8), (7, 7), 0)
    return [np.ascontiguousarray(world[:, 3 * i: 3 * i + w]) for i in range(n)]


def jpeg(rgb: np.ndarray, quality: int = 90) -> bytes:
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise ValueError("opencv could not encode the frame as JPEG")
    return buf.tobytes()
