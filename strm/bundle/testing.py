"""Synthetic frames and bundle archives for tests, benchmarks and examples: numpy and opencv only.

The tiny models that export test bundles need torch; they are `strm.export.testing`.
"""

from __future__ import annotations

import io
import tarfile
from pathlib import Path

import cv2
import numpy as np

__all__ = ["drive_frames", "jpeg", "pack_bundle"]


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
