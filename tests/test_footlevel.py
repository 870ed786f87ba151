"""Planted feet of position-only clips levelled before tracking (physproj.footlevel)."""

import mujoco
import numpy as np
import pytest

from physproj.errors import UsageError
from physproj.footlevel import _joint_qpos, drop_standing_feet, level_planted_feet
from physproj.footlock import leg_dofs, lock_feet
from physproj.metrics.geometry import kinematics, lowest_points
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


def _foot_low(m, q, geoms):
    """``(T,)`` lowest point of a foot's geoms."""
    return lowest_points(m, kinematics(m, q), np.asarray(geoms))[1][..., 2].min(axis=1)


def _on_floor(hum, q):
    """``q`` translated vertically so that the lower foot's lowest point is at z = 0 in every frame."""
    m = hum.model
    low = np.minimum(*(_foot_low(m, q, hum.foot_geoms[s]) for s in ("left", "right")))
    q = q.copy()
    q[:, int(m.jnt_qposadr[0]) + 2] -= low
    return q


def _leg_dofs_mask(m, body):
    """qpos mask of the joints from ``body`` up to (not including) the root."""
    mask = np.zeros(m.nq, bool)
    mask[_joint_qpos(m, leg_dofs(m, body))] = True
    return mask


def _move_left_foot(hum, q, dz, dx=None):
    """``(lock, left geoms, left foot body)``: the left foot of ``q`` moved up by ``dz`` (and
    forward by ``dx (T,)``) by its leg (lock_feet's 3-D offsets)."""
    m = hum.model
    left = hum.foot_geoms["left"]
    body = int(m.geom_bodyid[left[0]])
    off = np.zeros((q.shape[0], 1, 3))
    off[..., 2] = dz
    if dx is not None:
        off[:, 0, 0] = dx
    return lock_feet(m, q, [body], off), left, body


def test_a_hovering_standing_foot_is_lowered_onto_the_floor_by_its_leg_alone(standing_joints):
    hum, motion, q = standing_joints
    m = hum.model
    q = _on_floor(hum, q)
    # lift the left foot 3 cm by the leg (lock_feet's 3-D offsets): the foot moves exactly that much
    lifted, left, body = _move_left_foot(hum, q, 0.03)
    assert lifted.residual.max() < 1e-4
    low0 = _foot_low(m, q, left)
    np.testing.assert_allclose(_foot_low(m, lifted.qpos, left), low0 + 0.03, atol=2e-4)
    out = drop_standing_feet(m, lifted.qpos, motion.fps, hum.foot_geoms, blend_s=0.0)
    np.testing.assert_allclose(out.drop[:, 0], low0 + 0.03, atol=2e-4)  # lowered by its height
    assert np.abs(_foot_low(m, out.qpos, left)).max() < 5e-4  # on the floor in every frame
    assert out.residual.max() < 1e-4
    np.testing.assert_allclose(out.drop[:, 1], _foot_low(m, q, hum.foot_geoms["right"]).clip(0), atol=1e-12)
    # the root and everything but the legs keep their values bit for bit; the right foot stood
    # already (its drop is round-off), so its leg barely moves
    right = _leg_dofs_mask(m, int(m.geom_bodyid[hum.foot_geoms["right"][0]]))
    keep = ~(_leg_dofs_mask(m, body) | right)
    np.testing.assert_array_equal(out.qpos[:, keep], lifted.qpos[:, keep])
    assert keep[:7].all()
    np.testing.assert_allclose(out.qpos[:, right], lifted.qpos[:, right], atol=1e-3)


def test_high_fast_or_sunken_feet_are_left_alone(standing_joints):
    hum, motion, q = standing_joints
    m = hum.model
    q = _on_floor(hum, q)
    high, left, _ = _move_left_foot(hum, q, 0.08)  # above height (5 cm): a swing foot
    out = drop_standing_feet(m, high.qpos, motion.fps, hum.foot_geoms, blend_s=0.0)
    np.testing.assert_array_equal(out.drop[:, 0], 0.0)
    # 2 cm up and sliding forward at 0.1 m/s: standing below speed 0.2 m/s, not below 0.05 m/s
    slide = _move_left_foot(hum, q, 0.02, 0.1 * np.arange(q.shape[0]) / motion.fps)[0]
    assert slide.residual.max() < 1e-3
    out = drop_standing_feet(m, slide.qpos, motion.fps, hum.foot_geoms, blend_s=0.0, speed=0.05)
    np.testing.assert_array_equal(out.drop[:, 0], 0.0)
    out = drop_standing_feet(m, slide.qpos, motion.fps, hum.foot_geoms, blend_s=0.0, speed=0.2)
    assert np.all(out.drop[:, 0] > 0.015) and np.abs(_foot_low(m, out.qpos, left)).max() < 5e-4
    # 1 cm under the floor: not raised
    sunk = q.copy()
    sunk[:, int(m.jnt_qposadr[0]) + 2] -= 0.01
    out = drop_standing_feet(m, sunk, motion.fps, hum.foot_geoms)
    np.testing.assert_array_equal(out.drop, 0.0)
    np.testing.assert_array_equal(out.qpos, sunk)
    with pytest.raises(UsageError, match="height must be >= 0"):
        drop_standing_feet(m, q, motion.fps, hum.foot_geoms, height=-1.0)


def test_prepare_reference_drops_the_feet_of_position_only_clips_after_grounding(monkeypatch):
    """Wiring: the grounded reference of joint positions is drop_standing_feet's output (a spy
    around the real function); clips with joint rotations are not dropped."""
    import physproj.footlevel as fl

    calls = []
    real = fl.drop_standing_feet

    def spy(model, qpos, fps, foot_geoms, **kw):
        out = real(model, qpos, fps, foot_geoms, **kw)
        calls.append((np.array(qpos), out))
        return out

    monkeypatch.setattr(fl, "drop_standing_feet", spy)
    clip = generate("stand", duration=1.0, fps=20.0).clean
    joints = Motion.from_positions(clip.skeleton, clip.fps, clip.positions, meta={"format": "npz"})
    g = prepare_reference(joints, ground="root")[4]
    assert len(calls) == 1
    np.testing.assert_array_equal(g.qpos, calls[0][1].qpos)
    prepare_reference(clip, ground="root")
    prepare_reference(joints, ground=False)
    assert len(calls) == 1
