"""Kinematic pre-correction of references (physproj.preprocess): floor, stance floor, spliced rest poses."""

import numpy as np
import pytest

from physproj.metrics.geometry import kinematics, lowest_points
from physproj.preprocess import GLITCH_SPEED, ground_reference, leading_glitch_frames
from physproj.procedural import generate
from physproj.projection import retarget_to_humanoid


@pytest.fixture(scope="module")
def walk():
    clip = generate("walk", duration=3.0, fps=30)
    hum, motion, q = retarget_to_humanoid(clip.motion)
    feet = [tuple(hum.foot_geoms[s]) for s in ("left", "right")]
    return hum.model, motion, q, feet


def _foot_heights(model, q, feet):
    kin = kinematics(model, q)
    return np.stack([lowest_points(model, kin, list(g))[1][..., 2].min(axis=1) for g in feet], axis=1)  # (T, 2)


def test_a_floating_clip_is_put_back_on_the_floor(walk):
    model, motion, q, feet = walk
    up = q.copy()
    up[:, 2] += 0.04
    g = ground_reference(model, up, motion.fps, feet)
    h0 = _foot_heights(model, q, feet).min(axis=1)
    h1 = _foot_heights(model, g.qpos, feet).min(axis=1)
    # the lowest foot per frame returns to where it was (the procedural clip is grounded)
    assert np.abs(h1 - h0).max() < 5e-3
    assert np.all(g.floor > 0.03)


def test_stance_floor_lands_feet_that_float_in_some_stances(walk):
    """Generated clips float in some stances and not others (MDM): raise the body 3 cm while the
    right foot is the lowest, and only the stance floor puts that foot back down."""
    model, motion, q, feet = walk
    h = _foot_heights(model, q, feet)
    right_low = h[:, 1] < h[:, 0] - 0.01
    assert right_low.sum() > 10 and (~right_low).sum() > 10
    bad = q.copy()
    bad[right_low, 2] += 0.03
    plain = ground_reference(model, bad, motion.fps, feet, fix_skate=False)
    fixed = ground_reference(model, bad, motion.fps, feet, fix_skate=False, stance_floor=True)
    hp = _foot_heights(model, plain.qpos, feet).min(axis=1)
    hf = _foot_heights(model, fixed.qpos, feet).min(axis=1)
    mid = right_low.copy()
    mid[:5] = mid[-5:] = False  # away from the clip ends (smoothing)
    assert np.median(hp[mid]) > 0.02  # the rolling floor leaves those stances floating
    assert np.median(hf[mid]) < 0.01
    assert hf.min() > -1e-9  # and nothing is pushed below the floor


def test_a_spliced_rest_pose_is_counted_and_normal_motion_is_not(walk):
    _, motion, _, _ = walk
    p = motion.positions.copy()
    assert leading_glitch_frames(p, motion.fps) == 0
    t_pose = p[:1].copy()
    t_pose[..., 0] += 1.2  # a pose 1.2 m away: 36 m/s at 30 fps
    spliced = np.concatenate([t_pose, t_pose, p], axis=0)
    assert 1.2 * motion.fps > GLITCH_SPEED
    assert leading_glitch_frames(spliced, motion.fps) == 2
