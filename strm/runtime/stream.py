"""One fix per frame: the step shared by `strm evaluate` and the service's sessions."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from strm.runtime.buffer import Window, WindowBuffer
from strm.runtime.engine import Runtime
from strm.runtime.latent_map import LatentMap


class Fix(NamedTuple):
    t: float
    lat: float
    lon: float
    h_acc_m: float  # radius expected to hold 68 % of fixes
    norm: tuple[float, float]  # normalised (lat, lon) in the model's box
    warming: bool
    fill: int  # frames in the window that produced this fix
    latent: np.ndarray  # (D,) decoder input for this fix's GMP
    # The head's own (lat, lon, h_acc_m) when the latent map refined this fix, else None.
    head: tuple[float, float, float] | None = None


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


def refine_fix(runtime: Runtime, fix: Fix, mu: np.ndarray, latent_map: LatentMap) -> Fix:
    """The head's fix, refined by the mapped frames around it that look most like `mu`."""
    refined = latent_map.refine(mu, fix.lat, fix.lon, fix.h_acc_m)
    if refined is None:
        return fix
    norm = runtime.from_latlon(refined.lat, refined.lon)
    return fix._replace(lat=refined.lat, lon=refined.lon, h_acc_m=refined.h_acc_m,
                        norm=(float(norm[0]), float(norm[1])), head=(fix.lat, fix.lon, fix.h_acc_m))


def fixes_for_windows(runtime: Runtime, times, windows: list[Window],
                      latent_map: LatentMap | None | str = "bundle") -> list[Fix]:
    """The head over many windows at once (e.g. of many sessions): one call per window length,
    then each fix refined by the latent map ("bundle": the bundle's own, if any; None: none).

    Equivalent to running each window alone; the service's micro-batcher uses it.
    """
    if isinstance(latent_map, str):
        latent_map = runtime.latent_map
    fixes: list[Fix | None] = [None] * len(windows)
    by_len: dict[int, list[int]] = {}
    for i, window in enumerate(windows):
        by_len.setdefault(window.fill, []).append(i)
    for idx in by_len.values():
        out = runtime.head(np.stack([windows[i].mu for i in idx]))
        for b, i in enumerate(idx):
            fix = fix_from_head(runtime, times[i], windows[i], out.coords[b, -1], out.coord_logvar[b, -1],
                                out.latent[b, -1])
            # The window's last row is the frame the fix is for.
            fixes[i] = fix if latent_map is None else refine_fix(runtime, fix, windows[i].mu[-1], latent_map)
    return fixes  # type: ignore[return-value]


def gmp_images(runtime: Runtime, fixes: list[Fix]) -> np.ndarray:
    """(N, Hg, Wg, 3) uint8 RGB reconstructions for the fixes, in one decoder call."""
    return runtime.gmp_to_uint8(runtime.decode(np.stack([f.latent for f in fixes])))


class StreamLocalizer:
    """Runtime + WindowBuffer for one stream. `push_mu` is the step after (batched) encoding."""

    def __init__(self, runtime: Runtime, buffer: WindowBuffer | None = None,
                 latent_map: LatentMap | None | str = "bundle"):
        self.runtime = runtime
        self.buffer = buffer or new_buffer(runtime)
        self.latent_map = runtime.latent_map if isinstance(latent_map, str) else latent_map

    def push_frame(self, t: float, frame_rgb: np.ndarray) -> Fix:
        mu = self.runtime.encode_frames([frame_rgb])[0]
        return self.push_mu(t, mu)

    def push_mu(self, t: float, mu: np.ndarray) -> Fix:
        self.buffer.add(t, mu)
        return fixes_for_windows(self.runtime, [t], [self.buffer.window_at(t)], self.latent_map)[0]

    def gmp(self, fix: Fix) -> np.ndarray:
        """(Hg, Wg, 3) uint8 RGB reconstruction of the satellite view at this fix."""
        return gmp_images(self.runtime, [fix])[0]
