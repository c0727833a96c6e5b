"""Reader for the HDF5 dataset written by `strm dataset build` (torch-free).

The per-frame metadata (lat, lon, t, drive, ...) is small and loaded eagerly; images are
read on demand. The h5py handle is opened lazily and reopened after a fork, so one
`DriveDataset` can be handed to DataLoader worker processes.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from strm.bundle.errors import DataFormatError
from strm.data.geo import BBox

FORMAT_NAME = "strm-dataset"


def _pair(value) -> tuple[int, int]:
    """An (h, w) size attribute as the writer stored it."""
    h, w = (int(v) for v in value)
    return h, w


@dataclass(frozen=True)
class DatasetInfo:
    region_bbox: BBox
    norm_bbox: BBox
    gmp_ground_m: float
    gmp_m_per_px: float
    gmp_size: tuple[int, int]  # (height, width)
    gmp_orientation: str  # "north-up" | "heading-up"
    fpp_size: tuple[int, int]  # (height, width)
    sample_interval_s: float
    drives: tuple[str, ...]  # drive id i is drives[i]
    camera_json: str | None = None  # the drives' camera (strm.bundle.manifest.CameraModel), when they had camera.json
    region_dir: str | None = None  # the region folder the dataset was built from (absolute), when recorded

    @property
    def camera(self):
        from strm.bundle.manifest import CameraModel

        return CameraModel.model_validate_json(self.camera_json) if self.camera_json else None


class DriveDataset:
    """Frames of one built dataset, ordered by drive then time."""

    def __init__(self, path: str | os.PathLike):
        import h5py

        self.path = Path(path)
        if not self.path.is_file():
            raise DataFormatError(self.path, "dataset file does not exist")
        try:
            with h5py.File(self.path, "r") as f:
                if f.attrs.get("format") != FORMAT_NAME:
                    raise DataFormatError(self.path, "not a strm dataset (attrs['format'] missing)")
                a = f.attrs
                self.info = DatasetInfo(
                    region_bbox=BBox(*map(float, a["region_bbox"])),
                    norm_bbox=BBox(*map(float, a["norm_bbox"])),
                    gmp_ground_m=float(a["gmp_ground_m"]),
                    gmp_m_per_px=float(a["gmp_m_per_px"]),
                    gmp_size=_pair(a["gmp_size"]),
                    gmp_orientation=str(a["gmp_orientation"]),
                    fpp_size=_pair(a["fpp_size"]),
                    sample_interval_s=float(a["sample_interval_s"]),
                    drives=tuple(json.loads(a["drives"])),
                    camera_json=str(a["camera"]) if "camera" in a else None,
                    region_dir=str(a["region_dir"]) if "region_dir" in a else None,
                )
                self.lat = f["lat"][:]
                self.lon = f["lon"][:]
                self.t = f["t"][:]
                self.h_acc = f["h_acc"][:]
                self.heading = f["heading"][:]
                self.drive = f["drive"][:].astype(np.int64)
                self.phone_lat = f["phone_lat"][:]
                self.phone_lon = f["phone_lon"][:]
        except OSError as exc:
            raise DataFormatError(self.path, f"cannot be read as HDF5: {exc}") from exc
        self._file = None
        self._pid: int | None = None

    def __len__(self) -> int:
        return len(self.t)

    @property
    def drives(self) -> tuple[str, ...]:
        return self.info.drives

    def drive_name(self, index: int) -> str:
        return self.info.drives[int(self.drive[index])]

    def indices_of_drive(self, name: str) -> np.ndarray:
        return np.flatnonzero(self.drive == self.info.drives.index(name))

    def _h5(self):
        import h5py

        if self._file is None or self._pid != os.getpid():
            self._file = h5py.File(self.path, "r")
            self._pid = os.getpid()
        return self._file

    def fpp(self, indices) -> np.ndarray:
        """uint8 (n, H, W, 3) RGB frames for the given frame indices (any order)."""
        return self._read("fpp", indices)

    def gmp(self, indices) -> np.ndarray:
        """uint8 (n, Hg, Wg, 3) RGB satellite crops for the given frame indices."""
        return self._read("gmp", indices)

    def _read(self, name: str, indices) -> np.ndarray:
        indices = np.atleast_1d(np.asarray(indices, dtype=np.int64))
        data = self._h5()[name]
        # h5py fancy indexing wants sorted unique indices; read those and scatter back.
        unique, inverse = np.unique(indices, return_inverse=True)
        return data[unique][inverse]

    def normalise(self, lat, lon) -> np.ndarray:
        """(lat, lon) -> [0, 1]^2 by the norm bbox; the inverse is `denormalise`."""
        b = self.info.norm_bbox
        return np.stack([(np.asarray(lat) - b.min_lat) / (b.max_lat - b.min_lat),
                         (np.asarray(lon) - b.min_lon) / (b.max_lon - b.min_lon)], axis=-1)

    def denormalise(self, coords) -> tuple[np.ndarray, np.ndarray]:
        b = self.info.norm_bbox
        c = np.asarray(coords, dtype=np.float64)
        return (b.min_lat + c[..., 0] * (b.max_lat - b.min_lat),
                b.min_lon + c[..., 1] * (b.max_lon - b.min_lon))

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None

    def __enter__(self) -> DriveDataset:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __getstate__(self) -> dict:
        # h5py handles cannot be pickled (DataLoader spawn); reopen on the other side.
        state = self.__dict__.copy()
        state["_file"] = None
        state["_pid"] = None
        return state


def open_dataset(path: str | Path) -> DriveDataset:
    return DriveDataset(path)
