"""Planted feet of position-only clips levelled before tracking (physproj.footlevel)."""

import mujoco
import numpy as np
import pytest

from physproj.errors import UsageError
from physproj.footlevel import level_planted_feet
from physproj.motion import Motion
from physproj.procedural import generate
from physproj.projection import prepare_reference, retarget_to_humanoid


@pytest.fixture(scope="module")
def standing_joints():
    """The procedural quiet stand as joint positions only (as HumanML3D joints or an MDM output):
    the retargeted humanoid, its qpos and the two feet's geoms."""
    clip = generate("stand", duration=1.0, fps=20.0).clean
    joints = Motion.from_positions(clip.skeleton, clip.fps, clip.positions, meta={"format": "npz"})
    hum, motion, q = retarget_to_humanoid(joints)
    return hum, motion, q


def _tilt_ankle(model, q, adr, deg, axis):
    """``q`` with the ankle ball joint at ``adr`` turned ``deg`` about body-local ``axis``."""
    a = np.radians(deg)
    dq = np.array([np.cos(a / 2), *(np.sin(a / 2) * np.asarray(axis, float))])
    out = np.zeros(4)
    mujoco.mju_mulQuat(out, q[adr : adr + 4], dq)
    q = q.copy()
    q[adr : adr + 4] = out
    return q


def _sole(model, q, geom):
    """Sole normal's angle to the vertical (degrees) and the foot body's origin of ``q``."""
    d = mujoco.MjData(model)
    d.qpos[:] = q
    mujoco.mj_kinematics(model, d)
    z = d.geom_xmat[geom].reshape(3, 3)[:, 2]
    return float(np.degrees(np.arccos(np.clip(z[2], -1.0, 1.0)))), d.xpos[model.geom_bodyid[geom]].copy()


def test_a_planted_foot_tilted_toe_down_is_levelled_about_its_ankle_and_nothing_else_moves(standing_joints):
    hum, motion, q = standing_joints
    m = hum.model
    assert not motion.has_rotations
    box = hum.foot_geoms["left"][0]
    body = int(m.geom_bodyid[box])
    adr = int(m.jnt_qposadr[m.body_jntadr[body]])
    T = q.shape[0]
    tilted = np.array([_tilt_ankle(m, q[t], adr, 8.0, (0.6, 0.8, 0.0)) for t in range(T)])
    before = [_sole(m, tilted[t], box) for t in range(T)]
    assert min(b[0] for b in before) > 6.0  # the case this covers: 8 degrees off level
    out = level_planted_feet(m, tilted, motion.fps, hum.foot_geoms, max_tilt=20.0, ramp=5.0)
    np.testing.assert_allclose(out.tilt[:, 0], [b[0] for b in before], atol=1e-9)
    assert np.all(out.weight[:, 0] > 0.999)  # planted throughout, below 20 - 5 degrees: the full weight
    for t in range(T):
        ang, pos = _sole(m, out.qpos[t], box)
        assert ang < 1e-4, (t, ang)  # degrees (arccos near 1 turns round-off into ~1e-6)
        np.testing.assert_allclose(pos, before[t][1], atol=1e-12)  # turned about the ankle
    # only the left ankle's quaternion changed (the right foot was level already: weight 1, angle ~0)
    others = np.ones(m.nq, bool)
    others[adr : adr + 4] = False
    radr = int(m.jnt_qposadr[m.body_jntadr[m.geom_bodyid[hum.foot_geoms["right"][0]]]])
    others[radr : radr + 4] = False
    np.testing.assert_array_equal(out.qpos[:, others], tilted[:, others])
    assert _sole(m, out.qpos[0], hum.foot_geoms["right"][0])[0] < 1e-4


def test_steep_or_lifted_feet_are_left_alone_and_the_weight_ramps(standing_joints):
    hum, motion, q = standing_joints
    m = hum.model
    box = hum.foot_geoms["left"][0]
    adr = int(m.jnt_qposadr[m.body_jntadr[m.geom_bodyid[box]]])
    # 30 degrees (a heel-off): beyond max_tilt, untouched bit for bit
    steep = np.array([_tilt_ankle(m, qt, adr, 30.0, (1.0, 0.0, 0.0)) for qt in q])
    out = level_planted_feet(m, steep, motion.fps, hum.foot_geoms, blend_s=0.0)
    np.testing.assert_array_equal(out.qpos[:, adr : adr + 4], steep[:, adr : adr + 4])
    np.testing.assert_array_equal(out.weight[:, 0], 0.0)
    # 10 degrees: half-way down the 5-15 degree ramp, so half of the tilt goes (exactly, per frame)
    mid = np.array([_tilt_ankle(m, qt, adr, 10.0, (1.0, 0.0, 0.0)) for qt in q])
    out = level_planted_feet(m, mid, motion.fps, hum.foot_geoms, blend_s=0.0)
    w = (15.0 - out.tilt[:, 0]) / 10.0
    np.testing.assert_allclose(out.weight[:, 0], w, atol=1e-12)
    for t in (0, q.shape[0] - 1):
        assert abs(_sole(m, out.qpos[t], box)[0] - (1 - w[t]) * out.tilt[t, 0]) < 1e-6
    # the same foot swung forward and up (the hip turned 40 degrees): not planted, untouched
    hip = int(m.body_parentid[m.body_parentid[m.geom_bodyid[box]]])
    hadr = int(m.jnt_qposadr[m.body_jntadr[hip]])
    swing = np.array([_tilt_ankle(m, qt, hadr, 40.0, (1.0, 0.0, 0.0)) for qt in mid])
    assert _sole(m, swing[0], box)[1][2] > _sole(m, mid[0], box)[1][2] + 0.1
    out = level_planted_feet(m, swing, motion.fps, hum.foot_geoms, blend_s=0.0)
    np.testing.assert_array_equal(out.qpos[:, adr : adr + 4], swing[:, adr : adr + 4])


def test_prepare_reference_levels_position_only_clips_only():
    clip = generate("stand", duration=1.0, fps=20.0).clean
    joints = Motion.from_positions(clip.skeleton, clip.fps, clip.positions, meta={"format": "npz"})
    for motion, expect in ((joints, True), (clip, False)):
        hum, mo, ref, _, g = prepare_reference(motion, ground="root")
        plain = prepare_reference(motion, ground="root", level_feet=False)[4]
        levelled = prepare_reference(motion, ground="root", level_feet=True)[4]
        np.testing.assert_array_equal(g.qpos, (levelled if expect else plain).qpos)
        if expect:  # the joints' feet tilt 1-2 degrees (the BVH-like clip's are level)
            assert not np.array_equal(levelled.qpos, plain.qpos)
    assert clip.has_rotations and not joints.has_rotations


def test_bad_options_are_refused(standing_joints):
    hum, motion, q = standing_joints
    with pytest.raises(UsageError, match="ramp must be > 0"):
        level_planted_feet(hum.model, q, motion.fps, hum.foot_geoms, ramp=0.0)
    with pytest.raises(UsageError, match=r"qpos must be \(T, "):
        level_planted_feet(hum.model, q[:, :5], motion.fps, hum.foot_geoms)
