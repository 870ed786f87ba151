"""Footskate clean-up by leg inverse kinematics (physproj.footlock, ground_reference's skate_lock)."""

import mujoco
import numpy as np
import pytest

from physproj.errors import UsageError
from physproj.footlock import leg_dofs, lock_feet, stance_offsets
from physproj.metrics.geometry import kinematics, lowest_points
from physproj.preprocess import _top_body, ground_reference
from physproj.procedural import generate
from physproj.projection import retarget_to_humanoid


def test_stance_offsets_hold_the_pivot_and_average_zero_over_the_stance():
    rng = np.random.default_rng(0)
    T = 40
    slide = rng.normal(0.0, 0.004, (T - 1, 2))
    planted = np.zeros(T - 1, dtype=bool)
    planted[5:15] = True  # stance frames 5..15
    planted[30:36] = True  # stance frames 30..36
    o = stance_offsets(slide, planted, blend=3)
    for a, b in ((5, 15), (30, 36)):
        # o(t + 1) - o(t) = -slide(t) through the stance: the pivot's slide cancelled exactly
        np.testing.assert_allclose(np.diff(o[a : b + 1], axis=0), -slide[a:b], atol=1e-15)
        np.testing.assert_allclose(o[a : b + 1].mean(axis=0), 0.0, atol=1e-15)
    # eased to zero within `blend` frames of a stance, zero farther away
    np.testing.assert_array_equal(o[:2], 0.0)
    np.testing.assert_array_equal(o[19:27], 0.0)
    assert np.abs(o[16]).max() > 0 and np.abs(o[16]).max() <= np.abs(o[15]).max() + 1e-15
    # a gap of at most 2 blend frames eases straight from one stance's offset to the next
    planted2 = np.zeros(T - 1, dtype=bool)
    planted2[5:15] = planted2[19:30] = True  # gap of 4 frames (16..18), blend 3
    o2 = stance_offsets(slide, planted2, blend=3)
    s = np.arange(1, 4) / 4.0
    ease = s * s * (3 - 2 * s)
    np.testing.assert_allclose(o2[16:19], o2[15] + (o2[19] - o2[15]) * ease[:, None], atol=1e-15)


def test_leg_dofs_are_the_chain_from_the_foot_to_the_pelvis(retargeted_walk):
    model, _, _, feet = retargeted_walk
    for grp in feet:
        foot = _top_body(model, grp)
        dofs = leg_dofs(model, foot)
        bodies = {int(model.dof_bodyid[d]) for d in dofs}
        b, chain = foot, set()
        while int(model.body_parentid[b]) != 1:  # body 1: the free-jointed pelvis
            chain.add(b)
            b = int(model.body_parentid[b])
        chain.add(b)
        assert bodies == chain
        assert 6 <= dofs.size <= 9 and 0 not in dofs


def test_lock_feet_moves_a_foot_by_its_offset_and_keeps_its_orientation_and_the_rest(retargeted_walk):
    model, _, q, feet = retargeted_walk
    foot_bodies = [_top_body(model, g) for g in feet]
    T = 6
    q = q[1 : T + 1]  # (frame 0 stands on a straight leg: 3 cm more stride is out of its reach)
    off = np.zeros((T, 2, 2))
    off[:, 0] = [0.03, -0.02]  # left foot 3 cm forward, 2 cm aside
    off[2:, 1] = [-0.015, 0.01]
    r = lock_feet(model, q, foot_bodies, off)
    assert r.residual.max() < 1e-4
    np.testing.assert_array_equal(r.residual[:2, 1], 0.0)  # no offset: not solved
    d0, d1 = mujoco.MjData(model), mujoco.MjData(model)
    for t in range(T):
        d0.qpos[:] = q[t]
        d1.qpos[:] = r.qpos[t]
        mujoco.mj_kinematics(model, d0)
        mujoco.mj_kinematics(model, d1)
        for f, b in enumerate(foot_bodies):
            np.testing.assert_allclose(d1.xpos[b], d0.xpos[b] + np.r_[off[t, f], 0.0], atol=1e-4)
            np.testing.assert_allclose(d1.xmat[b], d0.xmat[b], atol=2e-3)
    legs = np.concatenate([leg_dofs(model, b) for b in foot_bodies])
    # qpos columns outside the legs (root included) are the input's, bit for bit
    other = np.ones(model.nq, dtype=bool)
    for j in range(model.njnt):
        if int(model.jnt_dofadr[j]) in legs:
            n = 4 if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_BALL else 1
            other[model.jnt_qposadr[j] : model.jnt_qposadr[j] + n] = False
    np.testing.assert_array_equal(r.qpos[:, other], q[:, other])
    # out of the leg's reach (half a metre): the foot gets closer, and what is left is reported
    far = np.zeros((1, 2, 2))
    far[0, 0] = [0.5, 0.0]
    rf = lock_feet(model, q[:1], foot_bodies, far)
    d1.qpos[:] = rf.qpos[0]
    mujoco.mj_kinematics(model, d1)
    d0.qpos[:] = q[0]
    mujoco.mj_kinematics(model, d0)
    b = foot_bodies[0]
    left = np.linalg.norm(d0.xpos[b] + [0.5, 0.0, 0.0] - d1.xpos[b])
    assert 0.05 < left < 0.45
    assert rf.residual[0, 0] == pytest.approx(left, abs=1e-12)


def _pivot_slide(model, q, feet, fps):
    """Per foot, per frame pair: horizontal slide (m) of the material point lowest at t, where it touches."""
    kin = kinematics(model, q)
    out = []
    for grp in feet:
        g = np.array(grp)
        local, world = lowest_points(model, kin, g)
        nxt = kin.geom_xpos[1:, g, :2] + np.einsum("tgij,tgj->tgi", kin.geom_xmat[1:, g], local[:-1])[..., :2]
        d = np.linalg.norm(nxt - world[:-1, :, :2], axis=-1)
        touching = world[:-1, :, 2] < 0.015
        out.append(np.where(touching, d, np.inf).min(axis=1))
    return np.stack(out, axis=1)  # (T-1, F), inf where not touching


def test_the_leg_lock_stops_a_skating_stance_and_leaves_the_root_and_arms_alone(retargeted_walk):
    """Add a 4 cm, 1 Hz sway of the whole body to the (skate-free) procedural walk: the planted feet
    slide with it. The leg lock puts them back on their footprints (pivot slide per frame back under
    1 mm where the input slid) without moving the root; the root lock removes the slide by moving it."""
    model, motion, q, feet = retargeted_walk
    t = np.arange(q.shape[0]) / motion.fps
    bad = q.copy()
    bad[:, 0] += 0.04 * np.sin(2 * np.pi * t)
    legs = ground_reference(model, bad, motion.fps, feet, fix_floor=False)
    root = ground_reference(model, bad, motion.fps, feet, fix_floor=False, skate_lock="root")
    s_bad = _pivot_slide(model, bad, feet, motion.fps)
    s_legs = _pivot_slide(model, legs.qpos, feet, motion.fps)
    planted = np.isfinite(s_bad) & np.isfinite(s_legs)
    planted[:4] = planted[-4:] = False
    assert planted.sum() > 40
    assert np.median(s_bad[planted]) > 3e-3  # the sway slides the stance feet by ~4 mm a frame
    assert np.median(s_legs[planted]) < 2e-4 and np.percentile(s_legs[planted], 90) < 1e-3
    np.testing.assert_array_equal(legs.qpos[:, :7], bad[:, :7])  # root untouched
    np.testing.assert_array_equal(legs.slide, 0.0)
    # a straight stance leg cannot reach every footprint: what it leaves is reported, and small
    assert np.percentile(legs.lock_residual, 95) < 1e-3 and legs.lock_residual.max() < 0.015
    assert np.abs(legs.foot_offset).max() > 0.01
    # the root lock moved the root instead, by up to the sway
    assert np.abs(root.qpos[:, 0] - bad[:, 0]).max() > 0.02
    np.testing.assert_array_equal(root.foot_offset, 0.0)


def test_the_leg_lock_leaves_a_clip_that_barely_skates_nearly_as_it_is(retargeted_walk):
    """The procedural walk's feet slide a little (its pivots: up to 2.4 cm offsets, 1 mm on
    average): the leg lock moves its bodies 0.4 mm on average; the root lock, integrating the same
    slides over the clip, 17 mm (the path drift that moved real mocap 12-53 mm)."""
    model, motion, q, feet = retargeted_walk
    hum = retarget_to_humanoid(generate("walk", duration=3.0, fps=30).motion)[0]
    legs = ground_reference(model, q, motion.fps, feet, fix_floor=False)
    root = ground_reference(model, q, motion.fps, feet, fix_floor=False, skate_lock="root")
    p0 = hum.body_positions(q)
    moved_legs = np.linalg.norm(hum.body_positions(legs.qpos) - p0, axis=-1).mean()
    moved_root = np.linalg.norm(hum.body_positions(root.qpos) - p0, axis=-1).mean()
    assert moved_legs < 2e-3 and moved_root > 1e-2
    np.testing.assert_array_equal(legs.qpos[:, :7], q[:, :7])


def test_skate_lock_is_validated(retargeted_walk):
    model, motion, q, feet = retargeted_walk
    with pytest.raises(UsageError, match="legs, root"):
        ground_reference(model, q, motion.fps, feet, skate_lock="ik")
