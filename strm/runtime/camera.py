"""The tracker's camera: where each pixel's ray goes, and where it meets the ground.

World frame: metres, x east, y north, z up. A camera pose is its position (x, y, z) and its
attitude: heading clockwise from north, pitch down from the horizontal, roll about the optical
axis (positive when the image's right side goes down). Image axes: u right, v down, continuous
coordinates with pixel centres at +0.5 (OpenCV's integer centres are these minus 0.5). The lens
is OpenCV's model (cv2.undistortPoints / cv2.projectPoints with the camera's k1, k2, p1, p2, k3).

The simulator has its own camera code (strm.sim.raycast) and never imports this module, so a
world it renders cannot agree with the tracker by construction.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import cv2
import numpy as np

from strm.bundle.manifest import CameraModel

__all__ = ["CameraGeometry", "rotations"]


def rotations(heading_deg, pitch_deg, roll_deg) -> np.ndarray:
    """(..., 3, 3) world-from-camera rotations; columns are the camera's right, down, forward axes."""
    h, p, r = (np.radians(np.asarray(a, np.float64)) for a in (heading_deg, pitch_deg, roll_deg))
    h, p, r = np.broadcast_arrays(h, p, r)
    sh, ch, sp, cp, sr, cr = np.sin(h), np.cos(h), np.sin(p), np.cos(p), np.sin(r), np.cos(r)
    forward = np.stack([sh * cp, ch * cp, -sp], axis=-1)
    right0 = np.stack([ch, -sh, np.zeros_like(h)], axis=-1)
    down0 = np.cross(forward, right0)
    # Roll turns the right axis towards down about the optical axis.
    right = cr[..., None] * right0 + sr[..., None] * down0
    down = -sr[..., None] * right0 + cr[..., None] * down0
    return np.stack([right, down, forward], axis=-1)


@dataclass(frozen=True)
class CameraGeometry:
    model: CameraModel

    @property
    def K(self) -> np.ndarray:
        """OpenCV's camera matrix (integer pixel centres)."""
        m = self.model
        f = m.focal_px
        return np.array([[f, 0.0, m.width / 2.0 - 0.5], [0.0, f, m.height * m.cy_frac - 0.5], [0.0, 0.0, 1.0]])

    @cached_property
    def dist(self) -> np.ndarray:
        return np.asarray(self.model.distortion, np.float64)

    def rays(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """(N, 3) unit rays in the camera frame (right, down, forward) through pixels (u, v), undistorted."""
        pts = np.column_stack([np.ravel(u) - 0.5, np.ravel(v) - 0.5]).astype(np.float64)[:, None, :]
        ideal = cv2.undistortPoints(pts, self.K, self.dist, None, None, None,
                                        (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-10))[:, 0, :]
        d = np.column_stack([ideal, np.ones(len(ideal))])
        return d / np.linalg.norm(d, axis=1, keepdims=True)

    def to_pixels(self, cam: np.ndarray) -> np.ndarray:
        """Camera-frame points (N, 3), in front of the camera, -> (N, 2) continuous pixel coordinates."""
        uv, _ = cv2.projectPoints(np.asarray(cam, np.float64).reshape(-1, 1, 3), np.zeros(3), np.zeros(3), self.K, self.dist)
        return uv[:, 0, :] + 0.5

    def project(self, points: np.ndarray, x: float, y: float, z: float, heading_deg: float, pitch_deg: float,
                roll_deg: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """World points (N, 3) -> continuous pixel coordinates (N, 2) and depth along the optical
        axis (N,); a point with depth <= 0 is behind the camera (its pixel is NaN)."""
        R = rotations(heading_deg, pitch_deg, roll_deg)
        cam = (np.asarray(points, np.float64) - np.array([x, y, z])) @ R  # (N, 3)
        depth = cam[:, 2]
        uv = np.full((len(cam), 2), np.nan)
        front = depth > 1e-6
        if front.any():
            uv[front] = self.to_pixels(cam[front])
        return uv, depth

    def horizon_v(self, pitch_deg: float) -> float:
        """Image row of the horizon at the principal column for an undistorted view (rays above it
        never meet flat ground)."""
        m = self.model
        return m.height * m.cy_frac - m.focal_px * math.tan(math.radians(pitch_deg))
