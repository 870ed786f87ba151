"""The simulated humanoid: built from every shared skeleton, standing on the floor, the qpos map.

The standing test holds a clip's first frame with a stable PD controller (Tan et al. 2011, implicit
in the damping so the light segments stay stable at 500 Hz) acting only through the model's torque
motors, clipped to their limits, with the root free; the feet are first levelled on the floor (the
data's feet are rarely exactly flat) and the root lifted so the lowest sole touches z = 0.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import mujoco
import numpy as np
import pytest

from physproj import anthropometry as anth
from physproj.errors import UsageError
from physproj.humanoid import (
    TIMESTEP,
    TORQUE_LIMITS_70KG,
    build_humanoid,
    clear_cache,
    export_mjcf,
    geom_lowest_z,
)
from physproj.motion import Motion, Skeleton
from physproj.rotations import quat_conj, quat_mul, quat_normalize

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"

CLIPS = {
    "cmu31": ("bvh/cmu/131_03.bvh", "bvh"),
    "cmu43": ("bvh/cmu/08_01_trimmed.bvh", "bvh"),
    "bandai": ("bvh/bandai/dataset-1_bow_normal_001.bvh", "bvh"),
    "deepmimic": ("deepmimic/humanoid3d_jump.txt", "deepmimic"),
    "hml": ("mdm/rhythmic_joints/v2_pca__balanced_2.5_2.5__sample_mBR0_00.npy", "hml-joints"),
}
ROTATION_CLIPS = ["cmu31", "cmu43", "bandai", "deepmimic"]

_loaded: dict[str, Motion] = {}


def load_clip(name: str) -> Motion:
    rel, fmt = CLIPS[name]
    path = DATA / rel
    if not path.exists():
        pytest.skip(f"{path} not found: shared data absent")
    if name not in _loaded:
        try:
            from physproj.io import load
        except (ImportError, ModuleNotFoundError) as e:  # the loaders are written in parallel
            pytest.skip(f"physproj.io.load is missing: {e}")
        try:
            _loaded[name] = load(path, format=fmt)[0]
        except (ImportError, ModuleNotFoundError) as e:
            pytest.skip(f"the {fmt} loader is missing: {e}")
    return _loaded[name]


def humanoid_for(name: str):
    m = load_clip(name)
    return build_humanoid(m.skeleton, reference=m), m


# ------------------------------------------------------------------ hand-made skeleton
def handmade_skeleton() -> Skeleton:
    """A 1.7 m humanoid in a standing rest pose; joint names say nothing about sides (left is +y)."""
    j = []  # (name, parent, offset, end)

    def add(name, parent, off, end=False):
        j.append((name, parent, off, end))
        return len(j) - 1

    pel = add("p", -1, (0.0, 0.0, 0.95))
    s1 = add("s1", pel, (0.0, 0.0, 0.12))
    s2 = add("s2", s1, (0.0, 0.0, 0.14))
    ch = add("c", s2, (0.0, 0.0, 0.14))
    nk = add("n", ch, (0.0, 0.0, 0.12))
    hd = add("h", nk, (0.0, 0.0, 0.10))
    add("h_top", hd, (0.0, 0.0, 0.12), True)
    for sgn, tag in ((1.0, "a"), (-1.0, "b")):
        cl = add(f"{tag}0", ch, (0.0, sgn * 0.03, 0.08))
        sh = add(f"{tag}1", cl, (0.0, sgn * 0.15, 0.0))
        el = add(f"{tag}2", sh, (0.0, 0.0, -0.29))
        wr = add(f"{tag}3", el, (0.0, 0.0, -0.26))
        add(f"{tag}4", wr, (0.0, 0.0, -0.09), True)
    for sgn, tag in ((1.0, "x"), (-1.0, "y")):
        hp = add(f"{tag}0", pel, (0.0, sgn * 0.09, -0.06))
        kn = add(f"{tag}1", hp, (0.0, 0.0, -0.42))
        an = add(f"{tag}2", kn, (0.0, 0.0, -0.40))
        to = add(f"{tag}3", an, (0.14, 0.0, -0.04))
        add(f"{tag}4", to, (0.05, 0.0, 0.0), True)
    names, parents, offsets, ends = zip(*j)
    return Skeleton(names, np.array(parents), np.array(offsets), np.array(ends))


def straight_hml_skeleton(sk: Skeleton) -> Skeleton:
    """The HumanML3D skeleton with mirrored bones of equal length (mean of left and right)."""
    off = sk.offsets.copy()
    names = sk.names
    for j, n in enumerate(names):
        if n.startswith("left_"):
            k = names.index("right_" + n[5:])
            L = 0.5 * (np.linalg.norm(off[j]) + np.linalg.norm(off[k]))
            off[j] *= L / max(np.linalg.norm(off[j]), 1e-9)
            off[k] *= L / max(np.linalg.norm(off[k]), 1e-9)
    return Skeleton(sk.names, sk.parents, off, sk.end_site)


# ------------------------------------------------------------------ PD hold
def _rotvec(q: np.ndarray) -> np.ndarray:
    q = q if q[0] >= 0 else -q
    n = np.linalg.norm(q[1:])
    return np.zeros(3) if n < 1e-12 else 2.0 * math.atan2(n, q[0]) * q[1:] / n


def level_feet(h, q: np.ndarray) -> np.ndarray:
    """``q`` with each foot and toe body turned (the minimal rotation) so that its sole is horizontal."""
    m = h.model
    d = mujoco.MjData(m)
    q = q.copy()
    for g in h.all_foot_geoms:
        b = m.geom_bodyid[g]
        j = int(np.nonzero(h.body_of_joint == b)[0][0])
        if h.joint_kind[j] != "ball":
            continue
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        up = d.geom_xmat[g].reshape(3, 3)[:, 2]  # the box's z axis is the sole's normal
        axis = np.cross(up, [0.0, 0.0, 1.0])
        s = np.linalg.norm(axis)
        if s < 1e-12:
            continue
        ang = math.atan2(s, up[2])
        dq = np.r_[math.cos(ang / 2), math.sin(ang / 2) * axis / s]
        a = h.qpos_adr[j]
        q[a : a + 4] = quat_mul(quat_conj(d.xquat[m.body_parentid[b]]), quat_mul(dq, d.xquat[b]))
    return q


def pd_hold(h, q0: np.ndarray, seconds: float = 2.0, kp_per_nm: float = 100.0):
    """Hold ``q0`` (root lifted to put the lowest sole at z = 0) with stable PD through the motors.

    Returns per-foot lowest geometry z over the last 0.5 s, pelvis heights, and the saturation rate.
    """
    m = h.model
    d = mujoco.MjData(m)
    d.qpos[:] = q0
    mujoco.mj_kinematics(m, d)
    d.qpos[2] -= geom_lowest_z(m, d, h.all_foot_geoms)
    mujoco.mj_forward(m, d)
    target = d.qpos.copy()
    nv, dt = m.nv, m.opt.timestep
    act_dof = np.zeros(m.nu, int)  # the dof each motor drives (gear is a unit axis)
    for a in range(m.nu):
        jid = m.actuator_trnid[a, 0]
        ball = m.jnt_type[jid] == mujoco.mjtJoint.mjJNT_BALL
        act_dof[a] = m.jnt_dofadr[jid] + (int(np.argmax(m.actuator_gear[a, :3])) if ball else 0)
    kp = np.zeros(nv)
    kp[act_dof] = kp_per_nm * h.torque_limit
    M = np.zeros((nv, nv))
    mujoco.mj_fullM(m, d, M)
    kd = np.zeros(nv)
    kd[act_dof] = 2.0 * np.sqrt(kp[act_dof] * np.diag(M)[act_dof])  # critically damped on the joint's own inertia
    balls = [(h.qpos_adr[j], h.dof_adr[j]) for j, k in enumerate(h.joint_kind) if k == "ball"]
    hinges = [(h.qpos_adr[j], h.dof_adr[j]) for j, k in enumerate(h.joint_kind) if k == "hinge"]
    steps = int(round(seconds / dt))
    low = {s: [] for s in h.foot_geoms}
    pelvis_z = []
    saturated = 0
    err = np.zeros(nv)
    qacc = np.zeros(nv)
    for i in range(steps):
        err[:] = 0.0
        for qa, va in balls:  # error of the pose one step ahead (stable PD)
            qn = d.qpos[qa : qa + 4].copy()
            mujoco.mju_quatIntegrate(qn, d.qvel[va : va + 3], dt)
            err[va : va + 3] = _rotvec(quat_mul(quat_conj(qn), target[qa : qa + 4]))
        for qa, va in hinges:
            err[va] = target[qa] - d.qpos[qa] - dt * d.qvel[va]
        mujoco.mj_fullM(m, d, M)
        tau0 = kp * err - kd * d.qvel
        A = M + dt * np.diag(kd)
        mujoco.mju_cholFactor(A, 0.0)
        mujoco.mju_cholSolve(qacc, A, tau0 - d.qfrc_bias + d.qfrc_constraint + d.qfrc_passive)
        ctrl = (tau0 - dt * kd * qacc)[act_dof]
        saturated += int(np.sum(np.abs(ctrl) > h.torque_limit))
        d.ctrl[:] = ctrl  # MuJoCo clips to ctrlrange = +-torque limit
        mujoco.mj_step(m, d)
        assert np.all(np.isfinite(d.qpos)) and np.all(np.isfinite(d.qvel)), f"NaN at step {i}"
        if i * dt >= seconds - 0.5:
            for s, g in h.foot_geoms.items():
                low[s].append(geom_lowest_z(m, d, g))
            pelvis_z.append(d.qpos[2])
    return {s: np.array(v) for s, v in low.items()}, np.array(pelvis_z), target[2], saturated / steps


# ------------------------------------------------------------------ tests: building
def _check_model(h, mass: float) -> None:
    m = h.model
    # the simulated model is compiled from the MJCF text, whose masses have 6 significant digits
    assert abs(m.body_mass.sum() - mass) < 1e-6 * mass
    assert abs(h.total_mass - mass) < 1e-6 * mass
    I = m.body_inertia[1:]
    assert np.all(I > 0), "every body's principal inertia must be positive"
    a, b, c = I.T
    assert np.all(a + b >= c * (1 - 1e-9)) and np.all(a + c >= b * (1 - 1e-9)) and np.all(b + c >= a * (1 - 1e-9))
    assert np.all(m.body_mass[1:] > 0)
    kinds = h.joint_kind
    nball, nhinge = kinds.count("ball"), kinds.count("hinge")
    assert kinds.count("free") == 1 and kinds[h.root_joint] == "free"
    assert m.nq == 7 + 4 * nball + nhinge and m.nv == 6 + 3 * nball + nhinge
    assert m.nu == 3 * nball + nhinge == len(h.torque_limit)
    np.testing.assert_allclose(m.actuator_ctrlrange[:, 1], h.torque_limit)
    assert m.opt.timestep == TIMESTEP and m.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    # contacts: body geoms touch the floor only
    floor = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "floor")
    body_geoms = [g for g in range(m.ngeom) if g != floor]
    assert np.all(m.geom_contype[body_geoms] == 0) and np.all(m.geom_conaffinity[body_geoms] == 1)
    assert m.geom_contype[floor] & 1
    # body frames are the skeleton's rest frames
    sk = h.skeleton
    for j in range(sk.num_joints):
        b = h.body_of_joint[j]
        if b < 0:
            assert kinds[j] == "none"
            continue
        np.testing.assert_allclose(m.body_quat[b], [1, 0, 0, 0])
        if j != h.root_joint:
            # (positions as printed in the MJCF the model is compiled from: 6 significant digits)
            np.testing.assert_allclose(m.body_pos[b], sk.offsets[j], atol=1e-6)
    # the MJCF reloads into the same model (to its 6 printed digits)
    m2 = mujoco.MjModel.from_xml_string(export_mjcf(h))
    assert (m2.nq, m2.nv, m2.nu, m2.nbody, m2.ngeom) == (m.nq, m.nv, m.nu, m.nbody, m.ngeom)
    np.testing.assert_allclose(m2.body_mass, m.body_mass, rtol=1e-5, atol=1e-8)
    assert h.foot_geoms["left"] and h.foot_geoms["right"]


@pytest.mark.parametrize("name", list(CLIPS))
def test_builds_for_shared_skeletons(name):
    m = load_clip(name)
    h = build_humanoid(m.skeleton, reference=m)
    _check_model(h, 22.0 * h.height**2)
    assert 1.3 < h.height < 2.0
    h70 = build_humanoid(m.skeleton, reference=m, mass=70.0)
    _check_model(h70, 70.0)
    # torque limits are the 70 kg table at 70 kg
    hip = [a for a, j in enumerate(h70.actuator_joint) if h70.segment[j] == "thigh"]
    np.testing.assert_allclose(h70.torque_limit[hip], TORQUE_LIMITS_70KG["thigh"])


def test_pelvis_is_the_first_branching_joint():
    m = load_clip("bandai")
    h = build_humanoid(m.skeleton, reference=m)
    sk = m.skeleton
    assert sk.names[h.root_joint] == "Hips"
    assert h.joint_kind[sk.index("joint_Root")] == "none" and h.body_of_joint[sk.index("joint_Root")] == -1
    plan = anth.body_plan(sk)
    assert plan.segment[sk.index("Shoulder_L")] == "clavicle" and plan.segment[sk.index("UpperArm_L")] == "upper_arm"
    assert plan.legs["left"].distal == sk.index("Foot_L") and plan.legs["right"].tip == sk.index("Toes_R")
    assert not plan.anatomical_rest  # Bandai's bones lie along local x in the rest pose
    clear_cache()
    with pytest.warns(UserWarning, match="reference"):  # the soles' orientation would be a guess
        build_humanoid(sk)


def test_cmu_segments_and_helpers():
    m = load_clip("cmu31")
    sk = m.skeleton
    plan = anth.body_plan(sk)
    seg = dict(zip(sk.names, plan.segment))
    assert seg["LHipJoint"] == "hip_helper" and seg["LeftHip"] == "thigh" and seg["LeftKnee"] == "shank"
    assert seg["LeftCollar"] == "clavicle" and seg["LeftShoulder"] == "upper_arm" and seg["LeftWrist"] == "hand"
    assert plan.legs["left"].proximal == sk.index("LeftHip") and plan.arms["right"].middle == sk.index("RightElbow")
    h = build_humanoid(sk, reference=m, mass=70.0)
    mass = h.model.body_mass
    # a zero-length helper gets a tiny mass but a valid inertia
    b = h.body_of_joint[sk.index("LHipJoint")]
    assert 0 < mass[b] < 0.2 and np.all(h.model.body_inertia[b] > 0)
    # de Leva mass fractions (renormalised by the helpers' tiny masses: within 1 %)
    pairs = (("LeftHip", "thigh"), ("RightKnee", "shank"), ("LeftShoulder", "upper_arm"), ("RightElbow", "forearm"))
    for joint, seg_name in pairs:
        frac = mass[h.body_of_joint[sk.index(joint)]] / 70.0
        assert abs(frac / anth.DE_LEVA_MALE[seg_name].mass - 1) < 0.01, (joint, frac)
    foot = sum(mass[h.body_of_joint[sk.index(j)]] for j in ("LeftAnkle", "LeftToe")) / 70.0
    assert abs(foot / anth.DE_LEVA_MALE["foot"].mass - 1) < 0.01
    hand = sum(mass[h.body_of_joint[sk.index(j)]] for j in ("LeftWrist", "lhand", "LFingers", "LThumb")) / 70.0
    assert abs(hand / anth.DE_LEVA_MALE["hand"].mass - 1) < 0.02
    # the thigh's CoM sits 40.95 % down the bone (de Leva)
    thigh = h.body_of_joint[sk.index("LeftHip")]
    np.testing.assert_allclose(h.model.body_ipos[thigh], 0.4095 * sk.offsets[sk.index("LeftKnee")], atol=1e-6)
    # whole-body CoM in the standing rest pose: 53-60 % of stature above the soles
    d = mujoco.MjData(h.model)
    mujoco.mj_forward(h.model, d)
    sole = geom_lowest_z(h.model, d, h.all_foot_geoms)
    com = d.subtree_com[h.body_of_joint[h.root_joint]][2]
    assert 0.53 < (com - sole) / h.height < 0.60


def test_handmade_skeleton():
    sk = handmade_skeleton()
    h = build_humanoid(sk)
    plan = anth.body_plan(sk)
    assert plan.humanoid and plan.anatomical_rest
    assert sk.names[plan.legs["left"].proximal] == "x0" and sk.names[plan.arms["left"].proximal] == "a1"
    assert plan.segment[sk.index("a0")] == "clavicle" and plan.segment[sk.index("x3")] == "toe"
    # height: ankle height default + legs + hip drop + spine + head top end site
    expect = (0.42 + 0.40 + 0.06 + 0.12 + 0.14 + 0.14 + 0.12 + 0.10 + 0.12) / (1 - anth.ANKLE_HEIGHT)
    assert abs(h.height - expect) < 1e-9
    _check_model(h, 22.0 * expect**2)
    d = mujoco.MjData(h.model)
    mujoco.mj_forward(h.model, d)
    # without a reference the soles lie ANKLE_HEIGHT * height below the ankles, flat in the rest pose
    for side, (ankle_depth, _toe) in h.sole_height.items():
        assert abs(ankle_depth - anth.ANKLE_HEIGHT * h.height) < 1e-6
        g = h.foot_geoms[side][0]
        ankle = h.body_of_joint[sk.index("x2" if side == "left" else "y2")]
        assert abs(geom_lowest_z(h.model, d, [g]) - (d.xpos[ankle][2] - ankle_depth)) < 1e-6
        np.testing.assert_allclose(d.geom_xmat[g].reshape(3, 3)[:, 2], [0, 0, 1], atol=1e-12)
    lows, pz, z0, _ = pd_hold(h, h.model.qpos0.copy(), seconds=1.5)
    for side, v in lows.items():
        assert np.all(np.abs(v) < 0.005), (side, v.min(), v.max())
    assert pz.min() > 0.6 * z0


def test_cache_and_options():
    sk = handmade_skeleton()
    clear_cache()
    a = build_humanoid(sk)
    assert build_humanoid(sk) is a
    b = build_humanoid(sk, mass=60.0)
    assert b is not a and abs(b.total_mass - 60.0) < 60.0 * 1e-6
    with pytest.raises(UsageError, match="not a joint"):
        build_humanoid(sk, joint_types={"nope": "hinge"})
    with pytest.raises(UsageError, match="choose one of"):
        build_humanoid(sk, joint_types={"x1": "slider"})
    with pytest.raises(UsageError):
        build_humanoid(sk, mass=-1.0)
    h = build_humanoid(sk, joint_types={"x1": "hinge", "y1": "hinge:0,1,0", "a3": "fixed"})
    assert h.joint_kind[sk.index("x1")] == "hinge" and h.joint_kind[sk.index("a3")] == "fixed"
    # default knee axis: flexion (positive angle) swings the shank backward
    np.testing.assert_allclose(h.hinge_axis[sk.index("x1")], [0, 1, 0], atol=1e-12)
    lo, hi = h.model.jnt_range[h.model.body_jntadr[h.body_of_joint[sk.index("x1")]]]
    assert lo < 0 < math.radians(150) < hi
    assert h.body_of_joint[sk.index("a3")] >= 0 and h.qpos_adr[sk.index("a3")] == -1
    with pytest.raises(UsageError, match="rotations"):
        h.qpos_from_motion(Motion.from_positions(sk, 30.0, sk.rest_positions()[None]))


# ------------------------------------------------------------------ tests: actuators
def test_ball_joint_motor_torque():
    sk = handmade_skeleton()
    h = build_humanoid(sk, joint_types={"x1": "hinge"})
    m = h.model
    d = mujoco.MjData(m)
    rng = np.random.default_rng(0)
    q = m.qpos0.copy()
    q[2] = 3.0  # in the air: no contact
    for j, k in enumerate(h.joint_kind):
        a = h.qpos_adr[j]
        if k in ("ball", "free"):
            o = a + (3 if k == "free" else 0)
            q[o : o + 4] = quat_normalize(np.r_[1.0, 0.3 * rng.standard_normal(3)])
        elif k == "hinge":
            q[a] = 0.7
    names = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_ACTUATOR, i) for i in range(m.nu)]
    for act_name, axis in (("a1:x", 0), ("x0:y", 1), ("s2:z", 2), ("x1", None)):
        i = names.index(act_name)
        j = int(h.actuator_joint[i])
        b = h.body_of_joint[j]
        d.qpos[:] = q
        d.qvel[:] = 0.0
        d.ctrl[:] = 0.0
        d.ctrl[i] = 1.0
        mujoco.mj_forward(m, d)
        dof = h.dof_adr[j]
        expect = np.zeros(m.nv)
        if axis is None:
            expect[dof] = 1.0
            local_axis = h.hinge_axis[j]
        else:
            expect[dof + axis] = 1.0  # gear[0:3] is the torque axis in the joint (child body) frame
            local_axis = np.eye(3)[axis]
        np.testing.assert_allclose(d.qfrc_actuator, expect, atol=1e-12)
        # inverse dynamics of the motion it causes gives the same generalized force back
        d2 = mujoco.MjData(m)
        d2.qpos[:] = q
        d2.qacc[:] = d.qacc
        mujoco.mj_inverse(m, d2)
        np.testing.assert_allclose(d2.qfrc_inverse, d.qfrc_actuator, atol=1e-8)
        # ... and equals a unit world torque about the body's axis on the child, its reaction on the parent
        tau_w = d.xmat[b].reshape(3, 3) @ local_axis
        qf = np.zeros(m.nv)
        mujoco.mj_applyFT(m, d, np.zeros(3), tau_w, d.xpos[b], b, qf)
        mujoco.mj_applyFT(m, d, np.zeros(3), -tau_w, d.xpos[b], m.body_parentid[b], qf)
        np.testing.assert_allclose(qf, d.qfrc_actuator, atol=1e-10)


# ------------------------------------------------------------------ tests: qpos map
@pytest.mark.parametrize("name", ROTATION_CLIPS)
def test_qpos_round_trip(name):
    h, m = humanoid_for(name)
    if m.rotations is None:
        pytest.skip("position-only clip")
    q = h.qpos_from_motion(m)
    assert q.shape == (m.num_frames, h.nq)
    back = h.motion_from_qpos(q, m.fps, m)
    assert back.skeleton is m.skeleton and back.meta == m.meta and back.mjcf == h.mjcf
    np.testing.assert_allclose(back.positions, m.positions, atol=1e-6)
    dots = np.abs(np.sum(quat_normalize(back.rotations) * quat_normalize(m.rotations), axis=-1))
    assert np.all(dots > 1 - 1e-9), f"rotations differ: worst |dot| {dots.min()}"
    if m.translations is not None:
        np.testing.assert_allclose(back.translations, m.translations, atol=1e-6)
    # MuJoCo's forward kinematics puts the bodies on the clip's joints
    idx = np.linspace(0, m.num_frames - 1, 40).astype(int)
    xpos = h.body_positions(q[idx])
    sim = h.body_of_joint >= 0
    np.testing.assert_allclose(xpos[:, sim], m.positions[idx][:, sim], atol=1e-6)
    ends = m.skeleton.end_site
    np.testing.assert_allclose(xpos[:, ends], m.positions[idx][:, ends], atol=1e-6)
    # at another rate: the template's frames are taken by time
    half = h.motion_from_qpos(q[::2], m.fps / 2, m)
    np.testing.assert_allclose(half.positions, m.positions[::2], atol=1e-6)


def test_deepmimic_hinges_and_fixed_wrists():
    h, m = humanoid_for("deepmimic")
    sk = m.skeleton
    assert h.joint_kind[sk.index("right_knee")] == "hinge" and h.joint_kind[sk.index("left_elbow")] == "hinge"
    assert h.joint_kind[sk.index("right_wrist")] == "fixed"
    assert (h.nq, h.nv, h.nu) == (43, 34, 28)
    # the knee axis is the humanoid3d's z (Y-up) = -y (Z-up) or its opposite; flexion positive
    ax = h.hinge_axis[sk.index("left_knee")]
    np.testing.assert_allclose(np.abs(ax), [0, 1, 0], atol=1e-9)
    q = h.qpos_from_motion(m)
    assert np.median(q[:, h.qpos_adr[sk.index("left_knee")]]) > 0
    char = DATA / "deepmimic" / "character_humanoid3d.txt"
    joints = json.loads(char.read_text())["Skeleton"]["Joints"]
    assert [j["Name"] for j in joints] == list(sk.names)


def test_soles_meet_the_floor_where_the_data_plants_its_feet():
    h, m = humanoid_for("cmu31")
    q = h.qpos_from_motion(m)
    d = mujoco.MjData(h.model)
    plan = anth.body_plan(m.skeleton)
    for side, leg in plan.legs.items():
        za = m.positions[:, leg.distal, 2]
        planted = np.nonzero(za <= np.percentile(za, 5))[0]
        lows = []
        for t in planted:
            d.qpos[:] = q[t]
            mujoco.mj_kinematics(h.model, d)
            lows.append(geom_lowest_z(h.model, d, [h.foot_geoms[side][0]]))
        assert abs(np.median(lows)) < 0.01, (side, np.median(lows))


# ------------------------------------------------------------------ tests: standing
@pytest.mark.parametrize("name", list(CLIPS))
def test_stands_in_the_first_frame(name):
    m = load_clip(name)
    if m.rotations is None:
        # position-only (HumanML3D): no rotations before inverse kinematics; stand in the rest pose of
        # the skeleton made from the joints, legs straight and mirrored bones of equal length
        sk = straight_hml_skeleton(m.skeleton)
        h = build_humanoid(sk)
        q0 = h.model.qpos0.copy()
    else:
        h = build_humanoid(m.skeleton, reference=m)
        q0 = level_feet(h, h.qpos_from_motion(m.slice(0, 1))[0])
    lows, pz, z0, _sat = pd_hold(h, q0)
    for side, v in lows.items():
        assert np.all(np.abs(v) < 0.005), f"{side} foot lowest point {v.min():.4f}..{v.max():.4f} m"
    assert pz.min() > 0.6 * z0, f"pelvis fell from {z0:.3f} to {pz.min():.3f} m"


def test_principal_inertia_frame_is_canonical():
    """The inertial frame written to the MJCF does not flip with round-off in the inertia tensor
    (eigenvector signs are arbitrary): the same tensor, perturbed at 1e-15, gives the same
    quaternion, and the frame reproduces the tensor."""
    from physproj.humanoid import _principal
    from physproj.rotations import quat_to_matrix

    rng = np.random.default_rng(0)
    for k in range(20):
        q = rng.normal(size=4)
        R = quat_to_matrix(q / np.linalg.norm(q))
        if k < 4:  # axis-aligned bodies, where LAPACK's signs are the most arbitrary
            R = np.eye(3)[:, rng.permutation(3)] * rng.choice([-1.0, 1.0], size=3)
        d = np.sort(rng.uniform(1e-4, 1e-2, size=3))
        I = R @ np.diag(d) @ R.T
        w0, q0 = _principal(I, 1.0)
        np.testing.assert_allclose(w0, d, rtol=1e-12)
        assert q0[0] >= 0
        R0 = quat_to_matrix(q0)
        np.testing.assert_allclose(R0 @ np.diag(w0) @ R0.T, I, atol=1e-14)
        for _ in range(5):
            w1, q1 = _principal(I + 1e-15 * rng.normal(size=(3, 3)), 1.0)
            np.testing.assert_allclose(q1, q0, atol=1e-9)


@pytest.mark.parametrize("spread", [0.0, 4.0])
def test_soles_are_level_in_a_standing_rest_pose_whose_spine_leans(spread):
    """HumanML3D's rest chest leans 9 degrees forward of its hips. The feet take the legs' rest
    direction (both legs' mean) as down, so in the rest pose each foot box's sole is level: its
    four bottom corners at one height (they pitched 9 degrees toe-down with the trunk's axis, 3 cm
    from heel to toe, before session 21), also with the legs ``spread`` degrees apart each (one
    leg's own direction would roll its sole outward by that much)."""
    from physproj.skeletons import hml22_skeleton
    from physproj.trackers.contacts import _box_corners

    base = hml22_skeleton()
    # the fitted skeleton of a generated clip (fit_branch_offsets): the trunk 9 degrees forward
    c, s = math.cos(math.radians(9.0)), math.sin(math.radians(9.0))
    lean = np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])  # about +x: up tips toward -y (forward)
    upper = [j for j, n in enumerate(base.names) if not any(k in n for k in ("hip", "knee", "ankle", "foot", "pelvis"))]
    off = base.offsets.copy()
    off[upper] = off[upper] @ lean.T
    for side, sign in (("left", 1.0), ("right", -1.0)):  # abduct each leg about the forward axis (-y)
        a = math.radians(spread) * sign
        ca, sa = math.cos(a), math.sin(a)
        abduct = np.array([[ca, 0.0, -sa], [0.0, 1.0, 0.0], [sa, 0.0, ca]])  # about +y: -z tips toward +x for a > 0
        leg = [j for j, n in enumerate(base.names) if n.startswith(side) and any(k in n for k in ("knee", "ankle", "foot"))]
        off[leg] = off[leg] @ abduct.T
    sk = Skeleton(base.names, base.parents, off, base.end_site)
    plan = anth.body_plan(sk)
    assert plan.anatomical_rest and math.degrees(math.acos(plan.up[2])) > 5.0  # the case this covers
    h = build_humanoid(sk)
    m = h.model
    d = mujoco.MjData(m)
    d.qpos[:] = m.qpos0
    mujoco.mj_kinematics(m, d)
    for side in ("left", "right"):
        box = h.foot_geoms[side][0]
        b = m.geom_bodyid[box]
        corners = d.xpos[b] + _box_corners(m, box) @ d.xmat[b].reshape(3, 3).T
        bottom = np.sort(corners[:, 2])[:4]
        assert bottom[3] - bottom[0] < 1e-9, (side, bottom)
        assert abs(d.geom_xmat[box].reshape(3, 3)[2, 2] - 1.0) < 1e-12
