"""A pinhole camera over flat ground: where each pixel's ray meets the ground, and back.

World frame: metres, x east, y north, z up; the ground is z = 0. The camera sits at
(x, y, height_m), looks along `heading_deg` (clockwise from north), pitched down by
`pitch_deg` from the horizontal, no roll. Image axes: u right, v down, pixel centres at
+0.5. The simulator renders through it and the tracker measures through it, so both agree
on the geometry by construction.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from strm.manifest import CameraModel


def rotation(heading_deg: float, pitch_deg: float) -> np.ndarray:
    """(3, 3) world-from-camera rotation; columns are the camera's right, down, forward axes."""
    h, p = math.radians(heading_deg), math.radians(pitch_deg)
    forward = np.array([math.sin(h) * math.cos(p), math.cos(h) * math.cos(p), -math.sin(p)])
    right = np.array([math.cos(h), -math.sin(h), 0.0])
    down = np.cross(forward, right)
    return np.column_stack([right, down, forward])


@dataclass(frozen=True)
class CameraGeometry:
    model: CameraModel

    @property
    def K(self) -> np.ndarray:
        m = self.model
        f = m.focal_px
        return np.array([[f, 0.0, m.width / 2.0], [0.0, f, m.height * m.cy_frac], [0.0, 0.0, 1.0]])

    def plane_to_image(self, x: float, y: float, heading_deg: float, pitch_deg: float | None = None,
                       height_m: float | None = None, plane_z: float = 0.0) -> np.ndarray:
        """(3, 3) homography: world (X, Y, 1) on the plane z = plane_z -> image (u, v, 1), in
        continuous pixel coordinates (the top-left pixel's centre is (0.5, 0.5))."""
        m = self.model
        pitch = m.pitch_deg if pitch_deg is None else pitch_deg
        z = (m.height_m if height_m is None else height_m) - plane_z
        R = rotation(heading_deg, pitch)
        return self.K @ R.T @ np.array([[1.0, 0.0, -x], [0.0, 1.0, -y], [0.0, 0.0, -z]])

    def project(self, points: np.ndarray, x: float, y: float, heading_deg: float, pitch_deg: float | None = None,
                height_m: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """World points (N, 3) -> continuous pixel coordinates (N, 2) and depth along the
        optical axis (N,); a point with depth <= 0 is behind the camera."""
        m = self.model
        pitch = m.pitch_deg if pitch_deg is None else pitch_deg
        z = m.height_m if height_m is None else height_m
        cam = (np.asarray(points, np.float64) - np.array([x, y, z])) @ rotation(heading_deg, pitch)  # (N, 3)
        depth = cam[:, 2]
        uvw = cam @ self.K.T
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = uvw[:, :2] / uvw[:, 2:3]
        return uv, depth

    def horizon_v(self, pitch_deg: float | None = None) -> float:
        """Image row of the horizon (rays above it never meet the ground)."""
        m = self.model
        pitch = m.pitch_deg if pitch_deg is None else pitch_deg
        return m.height * m.cy_frac - m.focal_px * math.tan(math.radians(pitch))

    def ground_offsets(self, u: np.ndarray, v: np.ndarray, pitch_deg: float | None = None,
                       height_m: float | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Where the rays of pixels (u, v) meet the ground, relative to the camera and in its
        heading frame: (right_m, forward_m, valid). Rays at or above the horizon are invalid."""
        m = self.model
        pitch = math.radians(m.pitch_deg if pitch_deg is None else pitch_deg)
        h = m.height_m if height_m is None else height_m
        f = m.focal_px
        a = (np.asarray(u, np.float64) - m.width / 2.0) / f  # right component of the ray (camera frame)
        b = (np.asarray(v, np.float64) - m.height * m.cy_frac) / f  # down component
        # Ray in the heading frame (right, forward, up) for a camera pitched down by `pitch`.
        forward = math.cos(pitch) - b * math.sin(pitch)
        up = -math.sin(pitch) - b * math.cos(pitch)
        valid = up < -1e-6
        t = np.where(valid, h / np.where(valid, -up, 1.0), np.nan)
        return a * t, forward * t, valid
