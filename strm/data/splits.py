"""Train / validation / test splits that never leak frames between roles (numpy only).

Test is whole drives, named explicitly. Validation is 10 % of what is left:
- with >= 10 training drives, whole drives (the cleanest: unseen days);
- with fewer, one contiguous time block of each training drive, at a seeded position,
  sized so that about 10 % of the drive's windows fit inside it (10 % of its frames plus
  one window span), because holding out 1 of 3 drives would waste a third of the
  data and make validation one day's weather.
Every frame gets one role; a window is kept only when all its frames share a role, so a
window straddling a block edge is dropped rather than leaking frames across.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

TRAIN, VAL, TEST = 0, 1, 2


@dataclass(frozen=True)
class Split:
    train: np.ndarray  # (n, seq_len) frame-index windows
    val: np.ndarray
    test: np.ndarray
    roles: np.ndarray  # per-frame role: TRAIN, VAL or TEST
    test_drives: tuple[str, ...]
    val_drives: tuple[str, ...]  # empty in time-block mode
    val_mode: str  # "drives" or "time-block"


def frame_roles(t: np.ndarray, drive: np.ndarray, drive_names: Sequence[str], test_drives: Sequence[str],
                val_fraction: float = 0.1, seed: int = 0, min_drives_for_drive_val: int = 10,
                window_span: int = 1) -> tuple[np.ndarray, tuple[str, ...], str]:
    """Per-frame roles; returns (roles, val_drive_names, val_mode).

    window_span is the number of consecutive frames one window covers; the time block
    grows by it so the block holds whole windows, not just fragments.
    """
    names = list(drive_names)
    unknown = [d for d in test_drives if d not in names]
    if unknown:
        raise ValueError(f"unknown test drive(s) {unknown}; dataset has {names}")
    drive = np.asarray(drive)
    roles = np.full(len(drive), TRAIN, dtype=np.int8)
    test_ids = [names.index(d) for d in test_drives]
    roles[np.isin(drive, test_ids)] = TEST
    train_ids = [i for i in range(len(names)) if i not in test_ids and np.any(drive == i)]
    rng = np.random.default_rng(seed)
    if not train_ids or val_fraction <= 0:
        return roles, (), "none"
    if len(train_ids) >= min_drives_for_drive_val:
        n_val = max(1, int(round(val_fraction * len(train_ids))))
        val_ids = sorted(rng.choice(train_ids, size=n_val, replace=False).tolist())
        roles[np.isin(drive, val_ids)] = VAL
        return roles, tuple(names[i] for i in val_ids), "drives"
    for i in train_ids:
        idx = np.flatnonzero(drive == i)
        block = min(len(idx), max(1, int(round(val_fraction * len(idx)))) + window_span - 1)
        start = int(rng.integers(0, len(idx) - block + 1))
        roles[idx[start:start + block]] = VAL
    return roles, (), "time-block"


def split_windows(windows: np.ndarray, t: np.ndarray, drive: np.ndarray, drive_names: Sequence[str],
                  test_drives: Sequence[str], val_fraction: float = 0.1, seed: int = 0,
                  min_drives_for_drive_val: int = 10) -> Split:
    windows = np.asarray(windows, dtype=np.int64).reshape(len(windows), -1)
    span = int((windows[:, -1] - windows[:, 0]).max()) + 1 if len(windows) else 1
    roles, val_drives, mode = frame_roles(t, drive, drive_names, test_drives, val_fraction, seed,
                                          min_drives_for_drive_val, span)
    r = roles[windows]
    pure = np.all(r == r[:, :1], axis=1)

    def pick(role: int) -> np.ndarray:
        return windows[pure & (r[:, 0] == role)]

    return Split(pick(TRAIN), pick(VAL), pick(TEST), roles, tuple(test_drives), val_drives, mode)


def stratified_anchors(lat: np.ndarray, lon: np.ndarray, drive: np.ndarray, roles: np.ndarray,
                       fraction: float = 0.1, cell_m: float = 50.0, seed: int = 0) -> np.ndarray:
    """The paper's search subsample: `fraction` of the training frames, drawn per stratum (a drive and a
    square cell of `cell_m` metres), so that every drive and every part of the region is in it. Each
    stratum keeps at least one frame. Returns sorted frame indices; a window trains on the subsample
    when its newest frame is one of them, whatever the window's length and spacing."""
    if not 0 < fraction <= 1:
        raise ValueError(f"the subsample fraction must be in (0, 1], got {fraction}")
    if cell_m <= 0:
        raise ValueError(f"the subsample cell must be positive, got {cell_m} m")
    lat, lon = np.asarray(lat, np.float64), np.asarray(lon, np.float64)
    frames = np.flatnonzero(np.asarray(roles) == TRAIN)
    if not len(frames):
        return frames
    lat0, lon0 = lat[frames].min(), lon[frames].min()
    north = (lat[frames] - lat0) * 111_320.0  # metres; a cell is a stratum, so the spherical error is moot
    east = (lon[frames] - lon0) * 111_320.0 * np.cos(np.radians(lat0))
    strata = np.stack([np.asarray(drive)[frames], (north // cell_m).astype(np.int64),
                       (east // cell_m).astype(np.int64)], axis=1)
    _, stratum = np.unique(strata, axis=0, return_inverse=True)
    rng = np.random.default_rng(seed)
    keep = []
    for s in range(int(stratum.max()) + 1):
        members = frames[stratum.ravel() == s]
        n = max(1, int(round(fraction * len(members))))
        keep.append(rng.choice(members, size=n, replace=False))
    return np.sort(np.concatenate(keep))
