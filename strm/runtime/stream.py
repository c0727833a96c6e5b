"""One fix per frame: the step shared by `strm evaluate` and the service's sessions."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from strm.runtime.buffer import Window, WindowBuffer
from strm.runtime.engine import Runtime


class Fix(NamedTuple):
    t: float
    lat: float
    lon: float
    h_acc_m: float  # radius expected to hold 68 % of fixes
    norm: tuple[float, float]  # normalised (lat, lon) in the model's box
    warming: bool
    fill: int  # frames in the window that produced this fix
    latent: np.ndarray  # (D,) decoder input for this fix's GMP


def new_buffer(runtime: Runtime, **overrides) -> WindowBuffer:
    return WindowBuffer(runtime.seq_len, runtime.frame_interval_s, runtime.latent_dim, **overrides)


def fix_from_head(runtime: Runtime, t: float, window: Window, coords, logvar, latent) -> Fix:
    """coords, logvar (2,), latent (D,) of the window's last step -> Fix."""
    lat, lon = runtime.to_latlon(coords)
    return Fix(
        t=float(t),
        lat=float(lat),
        lon=float(lon),
        h_acc_m=float(runtime.accuracy_m(logvar)),
        norm=(float(coords[0]), float(coords[1])),
        warming=window.warming,
        fill=window.fill,
        latent=latent,
    )


def fixes_for_windows(runtime: Runtime, times, windows: list[Window]) -> list[Fix]:
    """The head over many windows at once (e.g. of many sessions): one call per window length.

    Equivalent to running each window alone; the service's micro-batcher uses it.
    """
    fixes: list[Fix | None] = [None] * len(windows)
    by_len: dict[int, list[int]] = {}
    for i, window in enumerate(windows):
        by_len.setdefault(window.fill, []).append(i)
    for idx in by_len.values():
        out = runtime.head(np.stack([windows[i].mu for i in idx]))
        for b, i in enumerate(idx):
            fixes[i] = fix_from_head(runtime, times[i], windows[i], out.coords[b, -1], out.coord_logvar[b, -1],
                                     out.latent[b, -1])
    return fixes  # type: ignore[return-value]


def gmp_images(runtime: Runtime, fixes: list[Fix]) -> np.ndarray:
    """(N, Hg, Wg, 3) uint8 RGB reconstructions for the fixes, in one decoder call."""
    return runtime.gmp_to_uint8(runtime.decode(np.stack([f.latent for f in fixes])))


class StreamLocalizer:
    """Runtime + WindowBuffer for one stream. `push_mu` is the step after (batched) encoding."""

    def __init__(self, runtime: Runtime, buffer: WindowBuffer | None = None):
        self.runtime = runtime
        self.buffer = buffer or new_buffer(runtime)

    def push_frame(self, t: float, frame_rgb: np.ndarray) -> Fix:
        mu = self.runtime.encode_frames([frame_rgb])[0]
        return self.push_mu(t, mu)

    def push_mu(self, t: float, mu: np.ndarray) -> Fix:
        self.buffer.add(t, mu)
        return fixes_for_windows(self.runtime, [t], [self.buffer.window_at(t)])[0]

    def gmp(self, fix: Fix) -> np.ndarray:
        """(Hg, Wg, 3) uint8 RGB reconstruction of the satellite view at this fix."""
        return gmp_images(self.runtime, [fix])[0]
