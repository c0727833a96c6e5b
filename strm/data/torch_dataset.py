"""The thin torch face of the dataset: windows as tensors for a DataLoader.

The only module of strm.data that imports torch. Index logic lives in
strm.data.sampler / strm.data.splits (numpy) and file access in strm.data.dataset.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np
import torch
from torch.utils.data import Dataset

from strm.data.dataset import DriveDataset
from strm.data.sampler import build_windows, default_tolerances
from strm.data.splits import Split, split_windows


class WindowDataset(Dataset):
    """Item i = window i: a dict of

    fpp    float32 (L, 3, H, W) in [0, 1]      gmp    float32 (L, 3, Hg, Wg) in [0, 1]
    coords float32 (L, 2) (lat, lon) normalised to [0, 1] by the dataset's norm bbox
    lat, lon, t  float64 (L,)                  index  int64 (L,) frame indices
    drive  int64 scalar (drive id; name = dataset.drives[id])
    """

    def __init__(self, dataset: DriveDataset | str | Path, windows: np.ndarray | None = None, *,
                 seq_len: int = 24, frame_interval_s: float = 10.0, tolerance_s: float | None = None,
                 max_gap_s: float | None = None, stride: int = 1):
        self.data = dataset if isinstance(dataset, DriveDataset) else DriveDataset(dataset)
        if windows is None:
            windows = windows_for(self.data, seq_len, frame_interval_s, tolerance_s, max_gap_s, stride)
        self.windows = np.asarray(windows, dtype=np.int64)

    def __len__(self) -> int:
        return len(self.windows)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        idx = self.windows[i]
        to_float = lambda a: torch.from_numpy(a).permute(0, 3, 1, 2).float().div_(255.0)  # noqa: E731
        coords = self.data.normalise(self.data.lat[idx], self.data.lon[idx]).astype(np.float32)
        return {
            "fpp": to_float(self.data.fpp(idx)),
            "gmp": to_float(self.data.gmp(idx)),
            "coords": torch.from_numpy(coords),
            "lat": torch.from_numpy(self.data.lat[idx]),
            "lon": torch.from_numpy(self.data.lon[idx]),
            "t": torch.from_numpy(self.data.t[idx]),
            "index": torch.from_numpy(idx),
            "drive": torch.tensor(int(self.data.drive[idx[0]])),
        }


def windows_for(data: DriveDataset, seq_len: int = 24, frame_interval_s: float = 10.0,
                tolerance_s: float | None = None, max_gap_s: float | None = None, stride: int = 1) -> np.ndarray:
    """build_windows with tolerances defaulting to the dataset's sample interval."""
    tol, gap = default_tolerances(data.info.sample_interval_s)
    return build_windows(data.t, data.drive, seq_len, frame_interval_s,
                         tol if tolerance_s is None else tolerance_s,
                         gap if max_gap_s is None else max_gap_s, stride)


def make_splits(path: str | Path | DriveDataset, test_drives: Sequence[str], *, seq_len: int = 24,
                frame_interval_s: float = 10.0, tolerance_s: float | None = None,
                max_gap_s: float | None = None, stride: int = 1, val_fraction: float = 0.1,
                seed: int = 0) -> tuple[WindowDataset, WindowDataset, WindowDataset, Split]:
    """(train, val, test) WindowDatasets over one dataset file, split by drive."""
    data = path if isinstance(path, DriveDataset) else DriveDataset(path)
    windows = windows_for(data, seq_len, frame_interval_s, tolerance_s, max_gap_s, stride)
    split = split_windows(windows, data.t, data.drive, data.drives, test_drives, val_fraction, seed)
    return (WindowDataset(data, split.train), WindowDataset(data, split.val),
            WindowDataset(data, split.test), split)
