"""Ground-plane odometry for a street-level camera: how far it moved between two frames, from the road.

A camera a metre or two up sees the road ahead as a thin band, and a street's markings (lane lines,
kerbs) look the same wherever along the street it is: the map alone cannot say how far along it the
camera has gone, nor how fast it goes. Two consecutive frames can. Brought to a top-down view of the
road ahead (the ground near the camera is a plane: each view is the frame remapped through the camera
model, lens included), the second frame's road is the first's moved back by the camera's motion. The
motion is the shift, at one of a few yaw changes, that correlates the two views best
(cv2.matchTemplate over forward and sideways shifts).

  GroundOdometry(camera).view(grey) -> top-down view (rows: far to near, columns: left to right)
  GroundOdometry.profile(before, after, max_step_m) -> agreement per (turn, forward, sideways) motion
  GroundOdometry.likelihood(profile, forward_m, right_m) -> per motion hypothesis, for the tracker
"""

from __future__ import annotations

import math
from typing import NamedTuple

import cv2
import numpy as np

from strm.bundle.manifest import CameraModel
from strm.runtime.camera import CameraGeometry
from strm.runtime.ground_map import local_contrast

__all__ = ["GroundOdometry", "Motion"]


class Motion(NamedTuple):
    forward_m: float  # along the first frame's heading
    right_m: float
    yaw_deg: float
    score: float  # the views' normalised correlation at that motion


class GroundOdometry:
    YAWS_DEG = np.arange(-36.0, 36.1, 4.0)  # a car's turn between frames a second apart

    def __init__(self, camera: CameraModel, pitch_deg: float | None = None, res_m: float = 0.25,
                 near_m: float = 3.0, far_m: float = 14.0, half_width_m: float = 3.0, lateral_m: float = 1.0):
        self.res_m, self.near_m, self.far_m = res_m, near_m, far_m
        self.half_width_m, self.lateral_m = half_width_m, lateral_m
        pitch = float(np.mean(camera.pitch_bounds)) if pitch_deg is None else pitch_deg
        right = np.arange(-half_width_m, half_width_m + 1e-9, res_m)
        ahead = np.arange(far_m, near_m - 1e-9, -res_m)  # row 0 is the furthest
        gx, gy = np.meshgrid(right, ahead)
        # The camera at the origin looking north (+y), `height_m` above flat ground.
        points = np.column_stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)])
        uv, depth = CameraGeometry(camera).project(points, 0.0, 0.0, camera.height_m, 0.0, pitch, camera.roll_deg)
        u, v = uv[:, 0] - 0.5, uv[:, 1] - 0.5  # continuous pixel coordinates -> OpenCV's pixel centres
        inside = (depth > 0) & (u >= 0) & (u <= camera.width - 1) & (v >= 0) & (v <= camera.height - 1)
        self.map_u = np.where(inside, u, -10.0).reshape(gx.shape).astype(np.float32)
        self.map_v = np.where(inside, v, -10.0).reshape(gx.shape).astype(np.float32)
        self.valid = inside.reshape(gx.shape)
        # The camera's own position in the view's pixels: yaw turns the view about it.
        self.centre = ((len(right) - 1) / 2.0, far_m / res_m)

    @property
    def shape(self) -> tuple[int, int]:
        return self.map_u.shape

    def view(self, grey: np.ndarray) -> np.ndarray:
        """(h, w) grey frame -> (rows, cols) float32 top-down view, local-contrast normalised, 0 outside the frame."""
        top = cv2.remap(np.ascontiguousarray(grey, np.float32), self.map_u, self.map_v, cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
        return np.where(self.valid, local_contrast(top, 1.0 / self.res_m), 0.0).astype(np.float32)

    def profile(self, before: np.ndarray, after: np.ndarray, max_step_m: float) -> np.ndarray | None:
        """How well the views agree for each motion from the frame of `before` to that of `after`:
        (yaw changes, forward shifts, sideways shifts) normalised correlation; [k, i, j] is a turn of
        YAWS_DEG[k] (clockwise), i * res_m forward and (j - lateral) * res_m to the right. None where
        the views leave too little road in common."""
        step_px = int(math.ceil(min(max_step_m, self.far_m - self.near_m - 2.0) / self.res_m))
        lateral_px = int(round(self.lateral_m / self.res_m))
        rows, cols = before.shape
        # The second view's road nearest the camera, less the margins the shifts need, is found in the first
        # view: a camera moved forward by d sees at range r what the first saw at r + d, d / res rows further up.
        template_rows = rows - step_px - 1
        if template_rows < 8 or cols - 2 * lateral_px < 8:
            return None
        out = np.full((len(self.YAWS_DEG), step_px + 2, 2 * lateral_px + 1), -1.0, np.float32)
        for k, yaw in enumerate(self.YAWS_DEG):
            # The second camera turned clockwise by yaw sees the road turned the other way: turn it back.
            turned = after if yaw == 0 else cv2.warpAffine(
                after, cv2.getRotationMatrix2D(self.centre, -float(yaw), 1.0), (cols, rows), flags=cv2.INTER_LINEAR)
            template = np.ascontiguousarray(turned[rows - template_rows:, lateral_px:cols - lateral_px])
            if np.count_nonzero(template) < 0.3 * template.size:
                continue
            score = cv2.matchTemplate(before, template, cv2.TM_CCOEFF_NORMED)  # [r, c]: the template's top row at r
            out[k] = score[::-1]  # row i: the template i rows higher, i.e. i * res_m forward
        return out if (out > -1.0).any() else None

    def motion(self, before: np.ndarray, after: np.ndarray, max_step_m: float) -> Motion | None:
        """The best-agreeing motion of `profile`."""
        scores = self.profile(before, after, max_step_m)
        if scores is None:
            return None
        k, i, j = np.unravel_index(int(np.argmax(scores)), scores.shape)
        lateral_px = (scores.shape[2] - 1) // 2
        return Motion(forward_m=i * self.res_m, right_m=(j - lateral_px) * self.res_m,
                      yaw_deg=float(self.YAWS_DEG[k]), score=float(scores[k, i, j]))

    def likelihood(self, scores: np.ndarray, forward_m: np.ndarray, right_m: np.ndarray,
                   yaw_deg: np.ndarray | None = None) -> np.ndarray:
        """Per motion hypothesis (n,), its agreement in `scores` (the nearest shift and turn; the best
        turn where `yaw_deg` is None or NaN) less the median agreement: a street whose markings run
        along it agrees at every shift, which is no evidence. Motions the profile does not reach (a
        turn or a step beyond it) get none either."""
        forward_m = np.asarray(forward_m, np.float64)
        lateral_px = (scores.shape[2] - 1) // 2
        i = np.rint(forward_m / self.res_m).astype(np.int64)
        j = np.rint(np.asarray(right_m, np.float64) / self.res_m).astype(np.int64) + lateral_px
        yaw = np.full(len(i), np.nan) if yaw_deg is None else np.asarray(yaw_deg, np.float64)
        step = float(self.YAWS_DEG[1] - self.YAWS_DEG[0])
        k = np.rint((np.nan_to_num(yaw) - self.YAWS_DEG[0]) / step).astype(np.int64)
        known = np.isfinite(yaw)
        inside = (i >= 0) & (i < scores.shape[1]) & (j >= 0) & (j < scores.shape[2]) & \
            (~known | ((k >= 0) & (k < scores.shape[0])))
        best_turn = scores.max(axis=0)
        floor = float(np.median(best_turn))
        out = np.zeros(len(i))
        pick = inside & known
        out[pick] = scores[k[pick], i[pick], j[pick]] - floor
        pick = inside & ~known
        out[pick] = best_turn[i[pick], j[pick]] - floor
        return out
