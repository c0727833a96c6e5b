"""Grey thumbnails: the descriptor a user would try first for "which recorded frame looks like this".

A frame (the encoder's input, (3, h, w) in [0, 1]) becomes a 32-pixel-wide grey thumbnail,
mean-subtracted and unit-length, so a dot product of two is their normalised correlation.
`skip_top` drops the top share of the frame first: in a forward or oblique view that is sky
and haze, which changes with the weather and says nothing about the place.
"""

from __future__ import annotations

import cv2
import numpy as np

WIDTH = 32
GROUND_SKIP_TOP = 0.25  # the latent map's thumbnails and the "thumbnail (ground)" baseline

_LUMA = np.array([0.299, 0.587, 0.114], np.float32)


def luma(pixels: np.ndarray) -> np.ndarray:
    """Encoder input (..., 3, h, w) in [0, 1] -> grey (..., h, w) in [0, 1] (ITU-R BT.601 weights)."""
    return np.einsum("...chw,c->...hw", np.asarray(pixels, np.float32), _LUMA)


def _layout(h: int, w: int, skip_top: float) -> tuple[int, int]:
    """(rows dropped from the top, thumbnail rows) for an h x w frame."""
    top = int(round(h * skip_top))
    return top, max(1, int(round(WIDTH * (h - top) / w)))


def thumbnail_dim(h: int, w: int, skip_top: float = GROUND_SKIP_TOP) -> int:
    return _layout(h, w, skip_top)[1] * WIDTH


def thumbnails(pixels: np.ndarray, skip_top: float = 0.0) -> np.ndarray:
    """(N, 3, h, w) float32 -> (N, thumbnail_dim(h, w, skip_top)) float32 unit rows."""
    pixels = np.asarray(pixels, np.float32)
    n, _, h, w = pixels.shape
    grey = luma(pixels)
    top, rows = _layout(h, w, skip_top)
    out = np.empty((n, rows * WIDTH), np.float32)
    for i in range(n):
        out[i] = cv2.resize(grey[i, top:], (WIDTH, rows), interpolation=cv2.INTER_AREA).ravel()
    out -= out.mean(axis=1, keepdims=True)
    out /= np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-6)
    return out
