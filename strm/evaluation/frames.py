"""Which of a dataset's frames a latent map or a retrieval baseline is built from (those outside the
drives it is scored on), and their descriptors through a bundle's runtime (torch-free)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from strm.data.dataset import DriveDataset
from strm.runtime import Runtime

__all__ = ["encode_frames", "frame_descriptors", "frames_outside"]


def frames_outside(data: DriveDataset, exclude_drives: Sequence[str], max_frames: int | None = None) -> np.ndarray:
    """Indices of the dataset's frames outside `exclude_drives`, evenly thinned to `max_frames`."""
    excluded = [data.drives.index(d) for d in exclude_drives if d in data.drives]
    idx = np.flatnonzero(~np.isin(data.drive, excluded))
    if max_frames is not None and len(idx) > max_frames:
        idx = idx[np.linspace(0, len(idx) - 1, max_frames).astype(np.int64)]
    return idx


def encode_frames(runtime: Runtime, data: DriveDataset, indices: np.ndarray, batch: int = 256) -> np.ndarray:
    """(n, D) encoder mu of the dataset's frames at `indices`."""
    out = np.empty((len(indices), runtime.latent_dim), np.float32)
    for i in range(0, len(indices), batch):
        out[i:i + batch] = runtime.encode_frames(data.fpp(indices[i:i + batch]))
    return out


def frame_descriptors(runtime: Runtime, data: DriveDataset, indices: np.ndarray, kind: str,
                      mu: np.ndarray | None = None, batch: int = 256) -> np.ndarray:
    """(n, D) descriptors of the dataset's frames at `indices`, of the latent map's `kind`."""
    if kind == "mu":
        return mu if mu is not None else encode_frames(runtime, data, indices, batch)
    parts = []
    for i in range(0, len(indices), batch):
        part = runtime.descriptors(kind, None, runtime.preprocess(data.fpp(indices[i:i + batch])))
        assert part is not None, "the pixels are given"
        parts.append(part)
    return np.concatenate(parts) if parts else np.zeros((0, runtime.descriptor_dim(kind)), np.float32)
