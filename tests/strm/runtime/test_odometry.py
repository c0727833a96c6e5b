"""Ground-plane odometry (strm.runtime.odometry) on frames the simulator renders with its own ray
caster (strm.sim.render, which shares no camera code with the runtime): the road ahead in two
consecutive frames tells how far the camera went."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from strm.bundle.manifest import CameraModel
from strm.runtime.odometry import GroundOdometry
from strm.runtime.thumbnail import luma
from strm.sim.presets import PRESETS
from strm.sim.render import HORIZON_FRAC, Appearance, Camera
from strm.sim.world import generate_world


@pytest.fixture(scope="module")
def street():
    world = generate_world(replace(PRESETS["tiny"], street_detail=True), 3)
    cam = Camera(world, 64, 64)
    model = CameraModel(width=64, height=64, hfov_deg=90.0, cy_frac=HORIZON_FRAC, height_m=world.preset.camera_h_m,
                        pitch_deg=0.0)
    look = Appearance.random(np.random.default_rng(5))

    def grey(x: float, y: float, heading: float) -> np.ndarray:
        rgb = cam.render(x, y, heading, look, None, 0.0, np.random.default_rng(0))
        return luma(rgb.astype(np.float32).transpose(2, 0, 1) / 255.0) * 255.0

    return world, GroundOdometry(model), grey


@pytest.mark.parametrize("step_m", [1.5, 3.0])
def test_consecutive_frames_say_how_far_the_camera_went(street, step_m):
    world, odometry, grey = street
    lane = world.nodes[0] + 1.2  # the right-hand lane of a north-south street
    errors, beats_standing = [], []
    for y in np.arange(world.nodes[0] + 4.0, world.nodes[-1] - 8.0, 2.5):
        before, after = odometry.view(grey(lane, y, 0.0)), odometry.view(grey(lane, y + step_m, 0.0))
        motion = odometry.motion(before, after, max_step_m=8.0)
        assert motion is not None
        errors.append(abs(motion.forward_m - step_m))
        profile = odometry.profile(before, after, 8.0)
        likelihood = odometry.likelihood(profile, np.array([step_m, 0.0]), np.array([0.0, 0.0]))
        beats_standing.append(likelihood[0] > likelihood[1])
    assert len(errors) >= 6
    assert np.median(errors) <= 0.5 and np.mean(np.array(errors) <= 1.0) >= 0.7, np.round(errors, 2)
    assert np.mean(beats_standing) >= 0.8


def test_a_sideways_step_and_a_turn_are_not_taken_for_going_ahead(street):
    world, odometry, grey = street
    lane = world.nodes[0] + 1.2
    y = world.nodes[0] + 8.0
    before = odometry.view(grey(lane, y, 0.0))
    sideways = odometry.motion(before, odometry.view(grey(lane + 0.75, y + 2.0, 0.0)), 8.0)
    assert abs(sideways.forward_m - 2.0) <= 0.75 and sideways.right_m > 0.25
    # A profile outside what it can see gives no evidence either way.
    profile = odometry.profile(before, odometry.view(grey(lane, y + 2.0, 0.0)), 8.0)
    assert odometry.likelihood(profile, np.array([50.0]), np.array([0.0]))[0] == 0.0


def test_a_turn_between_frames_is_seen_as_a_turn(street):
    world, odometry, grey = street
    lane = world.nodes[0] + 1.2
    y = world.nodes[0] + 8.0
    before = odometry.view(grey(lane, y, 0.0))
    for turn in (-16.0, 12.0):
        motion = odometry.motion(before, odometry.view(grey(lane, y + 2.0, turn)), 8.0)
        assert abs(motion.yaw_deg - turn) <= 4.0, (turn, motion)
