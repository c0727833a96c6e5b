"""The thin torch face of the dataset: windows as tensors for a DataLoader.

The only module of strm.data that imports torch. Index logic lives in
strm.data.sampler / strm.data.splits (numpy) and file access in strm.data.dataset.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from strm.data.dataset import DriveDataset
from strm.data.sampler import build_windows, default_tolerances, slot_window
from strm.data.splits import Split, split_windows


class WindowDataset(Dataset):
    """Item i = window i: a dict of

    fpp    float32 (L, 3, H, W) in [0, 1]      gmp    float32 (L, 3, Hg, Wg) in [0, 1]
    coords float32 (L, 2) (lat, lon) normalised to [0, 1] by the dataset's norm bbox
    lat, lon, t  float64 (L,)                  index  int64 (L,) frame indices
    drive  int64 scalar (drive id; name = dataset.drives[id])
    offsets float32 (L,)  window_mode "slots" only: each token's offset from its grid time, in intervals

    window_mode "sliding" gives the windows as built (the frames nearest t_e - k * interval);
    "slots" re-anchors each on the same last frame e with a fresh delta in [0, interval) per draw
    (`random`; else one fixed delta per window, for validation), as strm.data.sampler.slot_window says.
    """

    def __init__(self, dataset: DriveDataset | str | Path, windows: np.ndarray | None = None, *,
                 seq_len: int = 24, frame_interval_s: float = 10.0, tolerance_s: float | None = None,
                 max_gap_s: float | None = None, stride: int = 1, window_mode: str = "sliding",
                 random: bool = False, seed: int = 0):
        self.data = dataset if isinstance(dataset, DriveDataset) else DriveDataset(dataset)
        if windows is None:
            windows = windows_for(self.data, seq_len, frame_interval_s, tolerance_s, max_gap_s, stride)
        self.windows = np.asarray(windows, dtype=np.int64)
        self.window_mode, self.frame_interval_s = window_mode, frame_interval_s
        # A slot holds the newest frame at most half an interval before its grid time: the runtime's rule
        # (strm.runtime.slots.SlotBuffer), not the sliding windows' tolerance of half a sample interval.
        self.slot_tolerance_s = 0.5 * frame_interval_s
        self.random = random
        self._rng = np.random.default_rng(seed)
        drives = np.asarray(self.data.drive)
        starts = np.flatnonzero(np.r_[True, drives[1:] != drives[:-1]])
        self._drive_start = np.repeat(starts, np.diff(np.r_[starts, len(drives)]))  # frame -> its drive's first frame

    def __len__(self) -> int:
        return len(self.windows)

    def slots(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Window i in slots mode: (indices, offsets); the sliding window's own frames where the drive
        does not reach back far enough for the drawn delta."""
        anchor = int(self.windows[i][-1])
        L = len(self.windows[i])
        # validation: a fixed delta per window, spread evenly over [0, interval) (golden-ratio sequence)
        fraction = self._rng.random() if self.random else (i * 0.6180339887498949) % 1.0
        for delta in (fraction * self.frame_interval_s, 0.0):
            found = slot_window(self.data.t, int(self._drive_start[anchor]), anchor, L, self.frame_interval_s, delta,
                                self.slot_tolerance_s)
            if found is not None:
                return found
        idx = self.windows[i]
        grid = self.data.t[anchor] - self.frame_interval_s * np.arange(L - 1, -1, -1)
        return idx, ((self.data.t[idx] - grid) / self.frame_interval_s).astype(np.float32)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        offsets = None
        if self.window_mode == "slots":
            idx, offsets = self.slots(i)
        else:
            idx = self.windows[i]

        def to_float(a: np.ndarray) -> torch.Tensor:
            return torch.from_numpy(a).permute(0, 3, 1, 2).float().div_(255.0)

        coords = self.data.normalise(self.data.lat[idx], self.data.lon[idx]).astype(np.float32)
        item = {
            "fpp": to_float(self.data.fpp(idx)),
            "gmp": to_float(self.data.gmp(idx)),
            "coords": torch.from_numpy(coords),
            "lat": torch.from_numpy(self.data.lat[idx]),
            "lon": torch.from_numpy(self.data.lon[idx]),
            "t": torch.from_numpy(self.data.t[idx]),
            "index": torch.from_numpy(idx),
            "drive": torch.tensor(int(self.data.drive[idx[0]])),
        }
        if offsets is not None:
            item["offsets"] = torch.from_numpy(offsets)
        return item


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
                seed: int = 0, window_mode: str = "sliding") -> tuple[WindowDataset, WindowDataset, WindowDataset, Split]:
    """(train, val, test) WindowDatasets over one dataset file, split by drive (train draws a fresh
    slots-mode delta for every item; val and test keep one per window)."""
    data = path if isinstance(path, DriveDataset) else DriveDataset(path)
    windows = windows_for(data, seq_len, frame_interval_s, tolerance_s, max_gap_s, stride)
    if len(windows) == 0:
        raise ValueError(f"{data.path}: no drive holds one window of {seq_len} frames {frame_interval_s:g} s apart "
                         f"({(seq_len - 1) * frame_interval_s:g} s unbroken): record longer drives, or choose a preset "
                         f"with a shorter window (--preset smoke)")
    split = split_windows(windows, data.t, data.drive, data.drives, test_drives, val_fraction, seed)

    def part(rows: np.ndarray, random: bool = False) -> WindowDataset:
        return WindowDataset(data, rows, frame_interval_s=frame_interval_s, tolerance_s=tolerance_s,
                             window_mode=window_mode, random=random, seed=seed if random else 0)

    return part(split.train, random=True), part(split.val), part(split.test), split
