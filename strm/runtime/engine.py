"""onnxruntime sessions over a bundle's graphs (three, or five with a slots-mode head's prefix and step)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import NamedTuple

import cv2
import numpy as np
import onnxruntime as ort

from strm.bundle.errors import BundleError, InvalidFrame
from strm.bundle.manifest import BundleManifest, bundle_graphs, cache_input_names, read_manifest, sha256_file
from strm.runtime.geo import CoordinateFrame
from strm.runtime.ground_map import GroundMap
from strm.runtime.latent_map import LatentMap
from strm.runtime.terrain import GroundHeights
from strm.runtime.thumbnail import GROUND_SKIP_TOP, thumbnail_dim, thumbnails
from strm.runtime.tracker import Tracker
from strm.runtime.watchdog import run_with_deadline

# A slots-mode head's cache is (N entries, B, ...): a transformer's (2 n_layer, B, h, S, d/h), an RNN's (n, B, d)
CACHE_BATCH_AXIS = 1
CACHE_SLOT_AXIS = 3  # a transformer's
STEP_OUTPUTS = ["coords", "coord_logvar", "latent"]


def extended_cache(arch: str, cache: np.ndarray, token_cache: np.ndarray) -> np.ndarray:
    """The cache after one more token, from step.onnx's token_cache: a transformer's keys and values
    gain the token's on the slot axis; an RNN's state is the state after it."""
    if arch == "transformer":
        return np.concatenate([cache, token_cache], axis=CACHE_SLOT_AXIS)
    return token_cache


class HeadResult(NamedTuple):
    coords: np.ndarray  # (B, L, 2) normalised (lat, lon)
    coord_logvar: np.ndarray  # (B, L, 2)
    latent: np.ndarray  # (B, L, D)


def session_options(intra_op_threads: int = 0) -> ort.SessionOptions:
    opts = ort.SessionOptions()
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.intra_op_num_threads = intra_op_threads
    opts.inter_op_num_threads = 1
    opts.log_severity_level = 3
    return opts


def descriptor_dim(manifest: BundleManifest, kind: str) -> int:
    """The width of the latent map's descriptors of `kind` for this bundle."""
    if kind == "place":
        if manifest.place is None:
            raise BundleError(f"{manifest.ref} has no place descriptor")
        return manifest.place.dim
    return manifest.latent_dim if kind == "mu" else thumbnail_dim(manifest.fpp.height, manifest.fpp.width)


class Runtime:
    """A loaded bundle (its graphs, and its latent map when it has one). Its graph calls may run from several
    threads at once (onnxruntime sessions are thread-safe)."""

    def __init__(self, bundle_dir: str | os.PathLike, verify: bool = True, intra_op_threads: int = 0,
                 run_timeout_s: float | None = None):
        self.bundle_dir = Path(bundle_dir)
        # Any one graph call past this is stopped (InferenceTimeout), so that a costly graph frees its
        # worker instead of holding every later batch behind it; None: no deadline.
        self.run_timeout_s = run_timeout_s
        try:
            self.manifest: BundleManifest = read_manifest(self.bundle_dir)
        except FileNotFoundError as exc:
            raise BundleError(f"{self.bundle_dir}: no manifest.json") from exc
        except ValueError as exc:  # pydantic.ValidationError is a ValueError
            raise BundleError(f"{self.bundle_dir}/manifest.json is invalid: {exc}") from exc
        if verify:
            self.verify()
        opts = session_options(intra_op_threads)
        providers = ["CPUExecutionProvider"]
        try:
            graphs = bundle_graphs(self.manifest)
            self._sessions = {
                key: ort.InferenceSession(str(self.bundle_dir / fname), sess_options=opts, providers=providers)
                for key, fname in graphs.items()
            }
        except Exception as exc:  # onnxruntime raises its own untyped errors
            raise BundleError(f"{self.bundle_dir}: onnxruntime cannot load a graph: {exc}") from exc
        m = self.manifest
        if m.head_mode == "slots":
            assert m.cache_entries is not None, "BundleManifest requires cache_entries of a slots-mode head"
            self._cache_inputs = cache_input_names(m.cache_entries)
        else:
            self._cache_inputs = []
        self.frame = CoordinateFrame.from_bbox(m.norm_bbox)
        self.fpp_hw = (m.fpp.height, m.fpp.width)
        self.gmp_hw = (m.gmp.height, m.gmp.width)
        self.latent_map: LatentMap | None = None
        if m.latent_map is not None:
            spec = m.latent_map
            self.latent_map = LatentMap.load(self.bundle_dir / spec.file, self.descriptor_dim(spec.descriptor),
                                             spec.frames, spec.settings)
        self.ground_map: GroundMap | None = None
        if m.ground_map is not None:
            self.ground_map = GroundMap.load(self.bundle_dir / m.ground_map.file, m.ground_map)
        self.terrain: GroundHeights | None = None
        if m.terrain is not None:
            self.terrain = GroundHeights.load(self.bundle_dir / m.terrain.file, m.terrain)
        self.tracker: Tracker | None = None
        if m.tracker is not None:
            assert m.camera is not None and self.ground_map is not None, "BundleManifest: a tracker has both"
            try:
                camera = m.camera.scaled_to(m.fpp.width, m.fpp.height)
                self.tracker = Tracker(m.tracker, camera, self.ground_map, self.latent_map, self.terrain)
            except ValueError as exc:
                raise BundleError(f"{self.bundle_dir}: the tracker cannot use the bundle's camera: {exc}") from exc

    def verify(self) -> None:
        """Refuse a bundle whose files do not match the sha256 in its manifest."""
        for fname, expected in self.manifest.files.items():
            path = self.bundle_dir / fname
            if not path.is_file():
                raise BundleError(f"{path}: listed in the manifest but missing")
            actual = sha256_file(path)
            if actual != expected:
                raise BundleError(f"{path}: sha256 {actual[:12]}... does not match the manifest's {expected[:12]}...")

    @property
    def ref(self) -> str:
        return self.manifest.ref

    @property
    def seq_len(self) -> int:
        return self.manifest.seq_len

    @property
    def frame_interval_s(self) -> float:
        return self.manifest.frame_interval_s

    @property
    def latent_dim(self) -> int:
        return self.manifest.latent_dim

    # -- input

    def preprocess(self, frames_rgb: np.ndarray | list[np.ndarray]) -> np.ndarray:
        """uint8 RGB frames (N, H, W, 3) of any size -> encoder input (N, 3, h, w) float32."""
        h, w = self.fpp_hw
        out = np.empty((len(frames_rgb), 3, h, w), dtype=np.float32)
        for i, frame in enumerate(frames_rgb):
            if frame.ndim != 3 or frame.shape[2] != 3 or frame.dtype != np.uint8:
                raise InvalidFrame(f"frame {i}: expected uint8 (H, W, 3) RGB, got {frame.dtype} {frame.shape}")
            if frame.shape[:2] != (h, w):
                # INTER_AREA is the right filter for the usual case, shrinking a camera frame
                frame = cv2.resize(frame, (w, h), interpolation=cv2.INTER_AREA)
            out[i] = frame.transpose(2, 0, 1)
        out *= np.float32(self.manifest.fpp.scale)
        return out

    def _run(self, key: str, outputs, feeds: dict) -> list:
        return run_with_deadline(self._sessions[key], outputs, feeds, self.run_timeout_s, f"{self.ref}'s {key} graph")

    # -- the graphs

    def encode(self, fpp: np.ndarray) -> np.ndarray:
        """(N, 3, h, w) float32 -> mu (N, D)."""
        return self._run("encoder", None, {"fpp": np.ascontiguousarray(fpp, dtype=np.float32)})[0]

    def encode_frames(self, frames_rgb) -> np.ndarray:
        return self.encode(self.preprocess(frames_rgb))

    # -- what the latent map looks frames up by

    def descriptor_dim(self, kind: str) -> int:
        return descriptor_dim(self.manifest, kind)

    def descriptors(self, kind: str, mu: np.ndarray | None, pixels: np.ndarray | None) -> np.ndarray | None:
        """(N, D) descriptors of N frames from their mu (N, latent_dim) or encoder input (N, 3, h, w);
        None when a thumbnail or place descriptor is wanted and the pixels are not at hand (or mu is, and
        mu is not)."""
        if kind == "mu":
            return mu
        if pixels is None:
            return None
        if kind == "place":
            return self.place(pixels)
        return thumbnails(pixels, GROUND_SKIP_TOP)

    def place(self, fpp: np.ndarray) -> np.ndarray:
        """(N, 3, h, w) encoder input -> (N, dim) place descriptors (place.onnx)."""
        if "place" not in self._sessions:
            raise BundleError(f"{self.ref} has no place descriptor")
        return self._run("place", None, {"fpp": np.ascontiguousarray(fpp, dtype=np.float32)})[0]

    @property
    def slots(self) -> bool:
        """A slots-mode head: windows are slots + the newest frame, streamed through prefix and step."""
        return self.manifest.head_mode == "slots"

    def head(self, mu_window: np.ndarray, offsets: np.ndarray | None = None) -> HeadResult:
        """(B, L, D) with 1 <= L <= seq_len [, offsets (B, L) for a slots-mode head] -> HeadResult."""
        mu_window = np.ascontiguousarray(mu_window, dtype=np.float32)
        if mu_window.ndim != 3 or not 1 <= mu_window.shape[1] <= self.seq_len:
            raise ValueError(f"window must be (B, L<= {self.seq_len}, D), got {mu_window.shape}")
        feeds = {"mu": mu_window}
        if self.slots:
            if offsets is None or np.shape(offsets) != mu_window.shape[:2]:
                raise ValueError(f"a slots-mode head needs offsets {mu_window.shape[:2]}, got "
                                 f"{None if offsets is None else np.shape(offsets)}")
            feeds["offsets"] = np.ascontiguousarray(offsets, dtype=np.float32)
        coords, logvar, latent = self._run("head", None, feeds)
        return HeadResult(coords, logvar, latent)

    def prefix(self, slot_mu: np.ndarray, slot_offsets: np.ndarray) -> np.ndarray:
        """(B, S, D), (B, S) with 1 <= S < seq_len -> the cache `step` continues from."""
        return self._run("prefix", None, {"mu": np.ascontiguousarray(slot_mu, dtype=np.float32),
                                                   "offsets": np.ascontiguousarray(slot_offsets, dtype=np.float32)})[0]

    def step(self, mu: np.ndarray, offset: np.ndarray, cache: np.ndarray) -> HeadResult:
        """The newest frame (B, D) with its offset (B,) after the cached slots -> HeadResult (B, 1, ...):
        the last row of head(slots + newest)."""
        coords, logvar, latent = self._run("step", STEP_OUTPUTS, self._step_feeds(mu, offset, cache))
        return HeadResult(coords[:, None], logvar[:, None], latent[:, None])

    @property
    def extends_cache(self) -> bool:
        """step.onnx also says what its token adds to the cache (bundles exported before it did not)."""
        return self.manifest.step_token_cache

    def extend(self, mu: np.ndarray, offset: np.ndarray, cache: np.ndarray) -> np.ndarray:
        """Slot tokens (B, D) with their offsets (B,) after the cached ones -> the cache with them:
        prefix(slots + token), one step call instead of a prefix over every slot."""
        if not self.extends_cache:
            raise BundleError(f"{self.ref}'s step.onnx does not output token_cache (exported before it did)")
        token_cache, = self._run("step", ["token_cache"], self._step_feeds(mu, offset, cache))
        return extended_cache(self.manifest.arch, np.ascontiguousarray(cache, dtype=np.float32), token_cache)

    def _step_feeds(self, mu: np.ndarray, offset: np.ndarray, cache: np.ndarray) -> dict:
        cache = np.ascontiguousarray(cache, dtype=np.float32)
        if len(cache) != len(self._cache_inputs):
            raise ValueError(f"the cache has {len(cache)} entries, {self.ref}'s step takes {len(self._cache_inputs)}")
        # cache[i] of a contiguous array is a contiguous view: onnxruntime reads each entry in place
        return {"mu": np.ascontiguousarray(mu, dtype=np.float32), "offset": np.ascontiguousarray(offset, dtype=np.float32),
                **{name: cache[i] for i, name in enumerate(self._cache_inputs)}}

    cache_batch_axis = CACHE_BATCH_AXIS

    def decode(self, latent: np.ndarray) -> np.ndarray:
        """(N, D) -> GMP (N, 3, Hg, Wg) float32 in [0, 1]."""
        if not self.manifest.with_recon:
            raise BundleError(f"{self.ref} was trained without reconstruction and has no decoder")
        return self._run("decoder", None, {"latent": np.ascontiguousarray(latent, dtype=np.float32)})[0]

    @staticmethod
    def gmp_to_uint8(gmp: np.ndarray) -> np.ndarray:
        """(N, 3, H, W) in [0, 1] -> (N, H, W, 3) uint8 RGB."""
        return np.clip(gmp.transpose(0, 2, 3, 1) * 255.0 + 0.5, 0, 255).astype(np.uint8)

    # -- coordinates

    def to_latlon(self, norm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.frame.denormalise(norm)

    def from_latlon(self, lat, lon) -> np.ndarray:
        return self.frame.normalise(lat, lon)

    def accuracy_m(self, coord_logvar: np.ndarray) -> np.ndarray:
        """Radius (m) expected to hold 68 % of fixes: the head's variance, calibrated."""
        return self.manifest.accuracy_scale * self.frame.accuracy_radius_m(coord_logvar)
