"""physproj.solvers: symbolic dynamics against C MuJoCo, spacetime solves checked by mj_inverse.

The small test model (built here with MjSpec) has what the humanoid has (free pelvis, ball joints,
hinges, capsules, box feet, floor) plus what the symbolic dynamics must also get right: a body
with two hinges, off-centre joint anchors, a hinge ``ref`` (qpos0 != 0), armature, damping, a
hinge spring and a tilted body frame.
"""

from __future__ import annotations

import copy
from pathlib import Path

import casadi as ca
import mujoco
import numpy as np
import pytest

from physproj.errors import InputError, UsageError
from physproj.solvers import (
    SpacetimeOptions,
    default_contact_bodies,
    dynamics_residual,
    optimise_clip,
    rigid_body_model,
    rne,
    spacetime,
    window_starts,
)

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
G = 9.81


# ------------------------------------------------------------------------------------ model
def small_model(tail: float | None = None) -> mujoco.MjModel:
    """Free pelvis; ball waist; arms (ball shoulder, hinge elbow); legs: ball hip, hinge knee,
    two hinges in the foot body (ankle pitch, ankle roll with ref), box feet. ``tail``: a 5 cm
    sphere that far below the pelvis (a body part that can reach the floor)."""
    Gm, J = mujoco.mjtGeom, mujoco.mjtJoint
    s = mujoco.MjSpec()
    s.compiler.degree = False
    s.option.timestep = 0.002
    s.worldbody.add_geom(type=Gm.mjGEOM_PLANE, size=[5, 5, 0.1])
    pelvis = s.worldbody.add_body(name="pelvis", pos=[0, 0, 0.95])
    pelvis.add_freejoint(name="root")
    pelvis.add_geom(type=Gm.mjGEOM_CAPSULE, fromto=[0, -0.09, 0, 0, 0.09, 0], size=[0.07, 0, 0])
    if tail is not None:
        pelvis.add_geom(type=Gm.mjGEOM_SPHERE, pos=[0, 0, -tail], size=[0.05, 0, 0], density=10.0)
    torso = pelvis.add_body(name="torso", pos=[0, 0, 0.1], quat=[0.995, 0.0, 0.0998, 0.0])
    torso.add_joint(name="waist", type=J.mjJNT_BALL, pos=[0, 0, -0.02], range=[0, 1.0], armature=0.01, damping=0.5)
    torso.add_geom(type=Gm.mjGEOM_CAPSULE, fromto=[0, 0, 0, 0.02, 0, 0.35], size=[0.08, 0, 0])
    torso.add_geom(type=Gm.mjGEOM_SPHERE, pos=[0, 0, 0.5], size=[0.1, 0, 0])
    for side, y in (("l", 0.2), ("r", -0.2)):
        arm = torso.add_body(name=f"{side}_arm", pos=[0, y, 0.35])
        arm.add_joint(name=f"{side}_shoulder", type=J.mjJNT_BALL)
        arm.add_geom(type=Gm.mjGEOM_CAPSULE, fromto=[0, 0, 0, 0, 0, -0.28], size=[0.04, 0, 0])
        fore = arm.add_body(name=f"{side}_forearm", pos=[0, 0, -0.3])
        fore.add_joint(name=f"{side}_elbow", type=J.mjJNT_HINGE, axis=[0, 1, 0], range=[-2.5, 0])
        fore.add_geom(type=Gm.mjGEOM_CAPSULE, fromto=[0, 0, 0, 0.05, 0, -0.25], size=[0.035, 0, 0])
    for side, y in (("l", 0.1), ("r", -0.1)):
        thigh = pelvis.add_body(name=f"{side}_thigh", pos=[0, y, -0.05])
        thigh.add_joint(name=f"{side}_hip", type=J.mjJNT_BALL, range=[0, 2.0])
        thigh.add_geom(type=Gm.mjGEOM_CAPSULE, fromto=[0, 0, 0, 0, 0.01, -0.4], size=[0.06, 0, 0])
        shin = thigh.add_body(name=f"{side}_shin", pos=[0, 0, -0.42])
        shin.add_joint(
            name=f"{side}_knee",
            type=J.mjJNT_HINGE,
            axis=[0, 1, 0],
            range=[0, 2.6],
            pos=[0, 0, 0.01],
            damping=1.0,
            armature=0.02,
            stiffness=2.0,
        )
        shin.add_geom(type=Gm.mjGEOM_CAPSULE, fromto=[0, 0, 0, 0, 0, -0.38], size=[0.05, 0, 0])
        foot = shin.add_body(name=f"{side}_foot", pos=[0, 0, -0.43])
        foot.add_joint(name=f"{side}_ankle_y", type=J.mjJNT_HINGE, axis=[0, 1, 0], range=[-0.8, 0.8])
        foot.add_joint(
            name=f"{side}_ankle_x", type=J.mjJNT_HINGE, axis=[1, 0, 0], range=[-0.5, 0.5], pos=[0, 0, 0.01], ref=0.1
        )
        foot.add_geom(type=Gm.mjGEOM_BOX, pos=[0.05, 0, -0.025], size=[0.1, 0.05, 0.025])
    m0 = s.compile()
    for j in range(m0.njnt):
        t = m0.jnt_type[j]
        if t == J.mjJNT_FREE:
            continue
        name = mujoco.mj_id2name(m0, mujoco.mjtObj.mjOBJ_JOINT, j)
        gears = np.eye(6)[:3] if t == J.mjJNT_BALL else np.eye(6)[:1]
        for i, g in enumerate(gears):
            s.add_actuator(
                name=f"{name}_{i}",
                target=name,
                trntype=mujoco.mjtTrn.mjTRN_JOINT,
                gear=g,
                ctrlrange=[-300, 300],
                ctrllimited=True,
            )
    return s.compile()


@pytest.fixture(scope="module")
def model() -> mujoco.MjModel:
    return small_model()


def random_state(m: mujoco.MjModel, rng: np.random.Generator):
    q = m.qpos0.copy()
    mujoco.mj_integratePos(m, q, rng.normal(size=m.nv), 1.0)
    q[:3] = rng.normal(size=3)
    return q, 2.0 * rng.normal(size=m.nv), 5.0 * rng.normal(size=m.nv)


def no_constraints(m: mujoco.MjModel) -> mujoco.MjModel:
    m = copy.copy(m)
    m.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONSTRAINT | mujoco.mjtDisableBit.mjDSBL_CONTACT
    return m


# ------------------------------------------------------------------------------------ dynamics
def test_rne_and_mass_matrix_match_mujoco(model):
    m = no_constraints(model)
    assert np.any(m.dof_armature) and np.any(m.dof_damping) and np.any(m.jnt_stiffness) and np.any(m.qpos0 != 0)
    rbm = rigid_body_model(m)
    f = rbm.rne_function()
    d = mujoco.MjData(m)
    rng = np.random.default_rng(0)
    for _ in range(6):
        q, v, a = random_state(m, rng)
        d.qpos[:], d.qvel[:], d.qacc[:] = q, v, a
        mujoco.mj_inverse(m, d)
        tau = np.asarray(f(q, v, a)).ravel()
        assert np.max(np.abs(tau - d.qfrc_inverse)) < 1e-6 * max(1.0, np.max(np.abs(d.qfrc_inverse)))
        assert np.allclose(rne(rbm, q, v, a), tau, atol=1e-9)
        # mj_rne (no passive forces) against the symbolic RNE without them
        out = np.zeros(m.nv)
        mujoco.mj_rne(m, d, 1, out)
        assert np.max(np.abs(np.asarray(rbm.rne(q, v, a, passive=False)).ravel() - out)) < 1e-6
        mujoco.mj_forward(m, d)
        Mf = np.zeros((m.nv, m.nv))
        mujoco.mj_fullM(m, d, Mf)
        assert np.max(np.abs(np.asarray(rbm.mass_matrix(ca.DM(q))) - Mf)) < 1e-9


def test_kinematics_points_and_jacobian_transpose_match_mujoco(model):
    m = no_constraints(model)
    rbm = rigid_body_model(m)
    fk = rbm.kinematics_function()
    d = mujoco.MjData(m)
    rng = np.random.default_rng(1)
    jacp = np.zeros((3, m.nv))
    for _ in range(4):
        q, v, a = random_state(m, rng)
        d.qpos[:], d.qvel[:] = q, v
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        xp, xq = (np.asarray(o).T for o in fk(q))
        assert np.max(np.abs(xp - d.xpos)) < 1e-9
        sign = np.sign(np.sum(xq * d.xquat, axis=1))[:, None]
        assert np.max(np.abs(xq * sign - d.xquat)) < 1e-9
        kin = rbm.kinematics(ca.DM(q))
        b = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "l_foot")
        local = np.array([0.15, -0.05, -0.05])
        x = np.asarray(rbm.point(kin, b, local)).ravel()
        assert np.allclose(x, d.xpos[b] + d.xmat[b].reshape(3, 3) @ local, atol=1e-12)
        mujoco.mj_jac(m, d, jacp, None, x, b)
        assert np.allclose(np.asarray(rbm.point_velocity(kin, v, b, ca.DM(x))).ravel(), jacp @ v, atol=1e-9)
        # an external force at the point subtracts J^T F from the inverse dynamics
        from physproj.solvers.dynamics import ExternalForce

        F = np.array([30.0, -20.0, 400.0])
        with_f = np.asarray(rbm.rne(q, v, a, [ExternalForce(b, ca.DM(x), ca.DM(F))])).ravel()
        assert np.allclose(with_f, rne(rbm, q, v, a) - jacp.T @ F, atol=1e-8)


def test_integrate_matches_mj_integratePos_and_free_joint_convention(model):
    m = model
    rbm = rigid_body_model(m)
    rng = np.random.default_rng(2)
    for scale in (1e-3, 0.3, 3.0):  # per-step rotation angles up to ~5 rad
        q, _, _ = random_state(m, rng)
        v = scale * rng.normal(size=m.nv)
        for dt in (1.0 / 30, 1.0):
            ref = q.copy()
            mujoco.mj_integratePos(m, ref, v, dt)
            ours = np.asarray(rbm.integrate(q, v, dt)).ravel()
            assert np.max(np.abs(ours - ref)) < 1e-10
    # MuJoCo's free joint: linear velocity in the world frame, angular velocity in the body frame
    q = m.qpos0.copy()
    q[3:7] = [np.cos(0.4), 0.0, 0.0, np.sin(0.4)]  # yawed 0.8 rad
    v = np.zeros(m.nv)
    v[0], v[3] = 1.0, 0.5  # world x; roll about the BODY x axis
    q1 = q.copy()
    mujoco.mj_integratePos(m, q1, v, 0.1)
    assert np.allclose(q1[:3] - q[:3], [0.1, 0.0, 0.0])
    body_x = np.array([np.cos(0.8), np.sin(0.8), 0.0])
    dq = np.zeros(4)
    mujoco.mju_mulQuat(dq, np.array([q[3], -q[4], -q[5], -q[6]]), q1[3:7])  # q^-1 q1: local increment
    assert np.allclose(dq[1:] / np.linalg.norm(dq[1:]), [1.0, 0.0, 0.0], atol=1e-9)
    world = np.zeros(4)
    mujoco.mju_mulQuat(world, q1[3:7], np.array([q[3], -q[4], -q[5], -q[6]]))  # q1 q^-1: world increment
    assert np.allclose(world[1:] / np.linalg.norm(world[1:]), body_x, atol=1e-9)
    assert np.max(np.abs(np.asarray(rbm.integrate(q, v, 0.1)).ravel() - q1)) < 1e-12


@pytest.fixture(scope="module")
def jump_humanoid():
    """``(clip, humanoid)``: the shared DeepMimic jump and the humanoid built for it."""
    humanoid = pytest.importorskip("physproj.humanoid")
    path = DATA / "deepmimic" / "humanoid3d_jump.txt"
    if not path.exists():
        pytest.skip(f"{path} not found: shared data absent")
    from physproj.io import load

    clip = load(path, format="deepmimic")[0]
    return clip, humanoid.build_humanoid(clip.skeleton, reference=clip)


def test_rne_matches_mujoco_on_built_humanoid(jump_humanoid):
    clip, h = jump_humanoid
    m = no_constraints(h.model)
    rbm = rigid_body_model(m)
    f = rbm.rne_function()
    d = mujoco.MjData(m)
    rng = np.random.default_rng(3)
    qs = h.qpos_from_motion(clip)
    for k in (0, 40, 80):
        v, a = rng.normal(size=m.nv), 5 * rng.normal(size=m.nv)
        d.qpos[:], d.qvel[:], d.qacc[:] = qs[k], v, a
        mujoco.mj_inverse(m, d)
        assert np.max(np.abs(np.asarray(f(qs[k], v, a)).ravel() - d.qfrc_inverse)) < 1e-6


# ------------------------------------------------------------------------------------ references
def _leg_angles(D: float, L1: float = 0.42, L2: float = 0.43) -> tuple[float, float]:
    """Thigh (forward) and shin (backward) angles from vertical with hip-ankle distance ``D``."""
    lo, hi = 0.0, np.pi / 2
    for _ in range(60):
        p1 = 0.5 * (lo + hi)
        p2 = np.arcsin(np.clip(L1 * np.sin(p1) / L2, -1, 1))
        lo, hi = (p1, hi) if L1 * np.cos(p1) + L2 * np.cos(p2) > D else (lo, p1)
    return p1, p2


def _pose(m: mujoco.MjModel, pelvis_z: float, D: float, y: float = 0.0) -> np.ndarray:
    q = m.qpos0.copy()
    q[1], q[2] = y, pelvis_z
    p1, p2 = _leg_angles(D)

    def adr(n):
        return m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n)]

    for side in "lr":
        q[adr(f"{side}_hip") : adr(f"{side}_hip") + 4] = [np.cos(-p1 / 2), 0, np.sin(-p1 / 2), 0]
        q[adr(f"{side}_knee")] = p1 + p2
        q[adr(f"{side}_ankle_y")] = -p2
    return q


def standing_reference(m: mujoco.MjModel, seconds: float = 0.5, fps: float = 60.0):
    """Feet flat, knees slightly bent, the pelvis swaying 2 cm sideways."""
    t = np.arange(int(round(seconds * fps)) + 1) / fps
    q = np.stack([_pose(m, 0.1 + 0.83, 0.83, y=0.02 * np.sin(2 * np.pi * ti)) for ti in t])
    return q, np.ones((len(t), 2), bool), fps


def hop_reference(m: mujoco.MjModel, fps: float = 30.0):
    """Crouch, push off, 0.2 s flight (legs straight, ballistic pelvis), land and absorb: 0.75 s."""
    t = np.arange(0, 0.75 + 1e-9, 1 / fps)

    def s(a, b, x):
        return 0.5 - 0.5 * np.cos(np.pi * np.clip((x - a) / (b - a), 0, 1))

    D = 0.85 - (0.1 * s(0.0, 0.2, t) - 0.1 * s(0.2, 0.3, t)) - (0.07 * s(0.5, 0.6, t) - 0.07 * s(0.6, 0.75, t))
    flight = (t > 0.3) & (t < 0.5)
    v0 = G * 0.2 / 2
    z = 0.1 + D + np.where(flight, v0 * (t - 0.3) - 0.5 * G * (t - 0.3) ** 2, 0.0)
    q = np.stack([_pose(m, z[i], D[i]) for i in range(len(t))])
    return q, np.repeat(~flight[:, None], 2, axis=1), fps


#: the pre-session-18 solver: generalised root rows (the centroidal balances off)
GENERALISED = SpacetimeOptions(com_balance=False, angular_balance=False)


# ------------------------------------------------------------------------------------ checks
def check_physical(m: mujoco.MjModel, r, *, mu: float = 1.0) -> dict:
    """Every property a spacetime result promises, checked with C MuJoCo; returns the numbers."""
    res = dynamics_residual(m, r)
    W = res.weight
    cen = r.info.get("com_velocity")
    ncen = 0 if cen is None else cen.shape[1]  # root rows the solver replaced: 0, 3 (force) or 6
    gen_root = res.root.copy()
    if ncen:
        # the centroidal rows against the metrics' scheme-free wrench (MuJoCo kinematics): at the
        # interior frames k the floor's forces and torque about the CoM are m (c'' - g) and l'
        from physproj.metrics import centroidal_wrench

        Wc, com = centroidal_wrench(m, r.qpos, r.qpos_fps)
        f = r.contact_forces  # (N - 1, P, 3)
        p_ = r.contact_positions[:-1]
        sup = np.concatenate([f.sum(axis=1), np.cross(p_ - com[:-1, None], f).sum(axis=1)], axis=1)
        cen_err = np.abs(Wc[1:-1] - sup[1:])[:, :ncen].max() / W
        assert cen_err < 1e-6, cen_err
        gen_root[:, :ncen] = 0.0  # the generalised root rows the solver does not impose
    out = {
        "root_force_resid": float(np.abs(gen_root[:, :3]).max() / W),
        "root_torque_resid": float(np.abs(gen_root[:, 3:]).max() / W),  # N m per N of weight
        "joint_resid": float(np.abs(res.joints).max()),
    }
    assert out["root_force_resid"] < 0.01 and out["root_torque_resid"] < 0.01, out
    assert out["joint_resid"] < 1e-2, out
    f = r.contact_forces
    fz, ft = f[..., 2], np.linalg.norm(f[..., :2], axis=-1)
    assert np.all(fz >= -1e-6 * W)
    assert np.all(ft <= mu * fz + 1e-6 * W), "force outside the friction cone"
    assert np.all(np.abs(f[..., 0]) + np.abs(f[..., 1]) <= mu * fz + 1e-6 * W), "force outside the pyramid"
    act = r.contact_active
    assert not np.any(act[~r.contacts[:, r.points.point_group]]), "active point of a swing body"
    assert np.all(f[~act[:-1]] == 0.0), "force at a point off the floor"
    z = r.contact_positions[..., 2]
    assert z.min() > -1e-6, "contact point below the floor"
    assert np.abs(z[act]).max(initial=0.0) < 1e-6, "stance point off the floor"
    both = act[1:] & act[:-1]
    slip = np.linalg.norm(r.contact_positions[1:, :, :2] - r.contact_positions[:-1, :, :2], axis=-1)
    assert slip[both].max(initial=0.0) < 1e-6, "stance point slides"
    # torques within the actuator limits
    lim = m.actuator_ctrlrange[:, 1]
    assert np.all(np.abs(r.tau) <= lim + 1e-6)
    # the stance wrench is explained by SOME cone-feasible forces (least squares on the pyramid)
    if ncen == 6:  # the metrics' own fit of the centroidal wrench, at every frame
        from physproj.metrics import contact_feasibility

        fc = contact_feasibility(m, r.qpos, r.qpos_fps, mu=mu)
        out["fit_resid"] = float(max(fc.force_com_per_frame.max(), fc.torque_com_per_frame.max()))
    elif ncen == 0:
        out["fit_resid"] = _pyramid_fit(m, r, res, mu)
    else:
        out["fit_resid"] = 0.0  # mixed rows: the centroidal force rows are checked above
    assert out["fit_resid"] < 0.01, out
    return out


def _pyramid_fit(m: mujoco.MjModel, r, res, mu: float) -> float:
    """max over frames of |root wrench - J^T f| / weight for the best f >= 0 on the pyramid
    edges at the stance points (scipy NNLS) -- independent of the solver's forces."""
    from scipy.optimize import nnls

    d = mujoco.MjData(m)
    jacp = np.zeros((3, m.nv))
    edges = np.array([[-mu, 0, 1], [mu, 0, 1], [0, -mu, 1], [0, mu, 1]])  # the solver's pyramid
    worst = 0.0
    for k in range(len(r.tau)):
        cols = []
        d.qpos[:] = r.qpos[k]
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        for p in np.nonzero(r.contact_active[k])[0]:
            b = int(r.points.point_body[p])
            x = d.xpos[b] + d.xmat[b].reshape(3, 3) @ r.points.local[p]
            mujoco.mj_jac(m, d, jacp, None, x, b)
            cols += [jacp[:, :6].T @ e for e in edges]
        w = res.root_wrench[k]
        if cols:
            A = np.array(cols).T
            _, rn = nnls(A, w)
        else:
            rn = np.linalg.norm(w)
        worst = max(worst, rn / res.weight)
    return worst


# ------------------------------------------------------------------------------------ spacetime
@pytest.fixture(scope="module")
def standing(model):
    q, c, fps = standing_reference(model)
    return q, c, fps, spacetime(model, q, fps, c)


def test_standing_reference_solves_to_optimality(model, standing):
    q, c, fps, r = standing
    assert r.status == "Solve_Succeeded" and r.success
    assert r.qpos.shape == (16, model.nq) and r.qpos_fps == 30.0  # 0.5 s at 30 Hz
    assert r.tau.shape == (15, model.nu) and r.contact_forces.shape == (15, 8, 3)
    nums = check_physical(model, r)
    print(f"standing 0.5 s: {r.iterations} iterations, {r.solve_s:.2f} s, {nums}")
    # the feet carry the weight (the pelvis sways slowly: small vertical accelerations)
    W = float(np.sum(model.body_mass) * G)
    assert np.allclose(r.contact_forces[1:, :, 2].sum(axis=1), W, rtol=0.05)
    # and the motion stays close to the reference (it is already nearly feasible)
    ref = q[::2]
    assert np.abs(r.qpos[:, :3] - ref[:, :3]).max() < 0.02


def test_hop_solves_with_ballistic_flight(model):
    q, c, fps = hop_reference(model)
    r = spacetime(model, q, fps, c)
    assert r.success, r.status
    nums = check_physical(model, r)
    res = dynamics_residual(model, r)
    flight = ~r.contacts[:-1].any(axis=1)
    assert flight.sum() >= 4
    assert np.all(r.contact_forces[flight] == 0.0)
    # with no contact force the root wrench MuJoCo needs is zero: the flight is ballistic
    assert np.abs(res.root_wrench[flight]).max() / res.weight < 0.01
    # the body really leaves the floor: all contact points above it mid-flight
    mid = np.nonzero(flight)[0][len(np.nonzero(flight)[0]) // 2]
    assert r.contact_positions[mid, :, 2].min() > 0.02
    assert r.qpos[:, 2].max() > 0.98
    # the independent contact-feasibility check of the output at its own rate (it differentiates
    # qpos itself and finds its own contact forces) agrees with the solver at every frame: the
    # centroidal wrench is the solver's root rows, the check's pyramid is the solver's, and the
    # end frames (the check copies their neighbours') have their own forces (info["end_forces"]);
    # the generalised check differs by its central scheme's error only
    from physproj.metrics import contact_feasibility

    fe = contact_feasibility(model, r.qpos, r.qpos_fps, mu=1.0)
    assert fe.force_com_per_frame.max() < 1e-5 and fe.torque_com_per_frame.max() < 1e-5, fe.force_com_per_frame
    assert fe.unexplained_force < 0.01 and fe.unexplained_torque < 0.01
    # the generalised solver (both balances off) satisfies the generalised check at every frame
    assert r.info["ends"] == (True, True) and np.all(r.info["end_forces"][..., 2] >= -1e-6)
    nums["check_force"], nums["check_torque"] = fe.unexplained_force, fe.unexplained_torque
    per_s = r.solve_s / 0.75
    print(f"hop 0.75 s: {r.iterations} iterations, {r.solve_s:.2f} s ({per_s:.2f} s per clip-second), {nums}")


def test_force_smoothness_weight_smooths_the_contact_forces(model):
    """``SpacetimeOptions.w_dforce`` penalises the frame-to-frame change of the force coefficients:
    on the hop the summed squared change of the contact forces falls (by more than half at
    w_dforce = 10), and the output still passes the independent feasibility check."""
    from physproj.metrics import contact_feasibility

    q, c, fps = hop_reference(model)
    rough = spacetime(model, q, fps, c, options=SpacetimeOptions(w_dforce=0.0))
    smooth = spacetime(model, q, fps, c)  # the default, 10
    assert SpacetimeOptions().w_dforce == 10.0
    assert rough.success and smooth.success, (rough.status, smooth.status)

    def change(r):
        f = r.contact_forces.sum(axis=1)  # (N - 1, 3) net force per frame
        return float(np.sum(np.diff(f, axis=0) ** 2))

    print(f"net contact force change: {change(rough):.4g} -> {change(smooth):.4g}")
    assert change(smooth) < 0.5 * change(rough), (change(smooth), change(rough))
    fe = contact_feasibility(model, smooth.qpos, smooth.qpos_fps, mu=1.0)
    assert fe.force_com_per_frame.max() < 1e-5 and fe.torque_com_per_frame.max() < 1e-5


def test_windows_stitch_continuously(model):
    q, c, fps = hop_reference(model)
    r = optimise_clip(model, q, fps, c, window_s=0.4, overlap_s=0.1)
    wins = r.info["windows"]
    assert [(w["start"], w["frames"]) for w in wins] == [(0, 13), (10, 13)] and r.success
    assert r.qpos.shape == (23, model.nq) and r.tau.shape == (22, model.nu)
    # consistent integration everywhere, junctions included
    v = np.zeros(model.nv)
    for k in range(1, len(r.qpos)):
        mujoco.mj_differentiatePos(model, v, 1 / r.qpos_fps, r.qpos[k - 1], r.qpos[k])
        assert np.max(np.abs(v - r.qvel[k])) < 1e-6
    nums = check_physical(model, r)
    # the independent check sees no seam at the junction (and the clip ends are explained)
    from physproj.metrics import contact_feasibility

    fe = contact_feasibility(model, r.qpos, r.qpos_fps, mu=1.0)
    assert fe.force_com_per_frame.max() < 1e-5 and fe.torque_com_per_frame.max() < 1e-5, fe.force_com_per_frame
    assert fe.unexplained_force < 0.01  # the generalised check: its central scheme's error only
    print(f"windows: {r.iterations} iterations in {len(wins)} windows, {r.solve_s:.2f} s, {nums}")


def test_window_starts():
    assert window_starts(28, 16, 6) == [(0, 16), (10, 16), (20, 8)]
    assert window_starts(22, 16, 6) == [(0, 16), (10, 12)]
    assert window_starts(27, 16, 6) == [(0, 16), (10, 16), (20, 7)]
    assert window_starts(17, 16, 1) == [(0, 17)]  # a 2-frame tail joins the previous window
    assert window_starts(16, 16, 6) == [(0, 16)]
    with pytest.raises(UsageError):
        window_starts(28, 16, 15)


def test_spacetime_on_built_humanoid(jump_humanoid):
    clip, h = jump_humanoid
    m = h.model
    qs = h.qpos_from_motion(clip)[:25]  # 0.4 s of standing before the jump's crouch
    bodies = default_contact_bodies(m)
    c = np.ones((len(qs), len(bodies)), bool)
    r = spacetime(m, qs, clip.fps, c)
    assert r.success, r.status
    nums = check_physical(m, r)
    print(f"humanoid {m.nv} dofs, 0.4 s: {r.iterations} iterations, {r.solve_s:.2f} s, {nums}")


def test_bad_inputs(model):
    q, c, fps = standing_reference(model, seconds=0.1)
    with pytest.raises(InputError):
        spacetime(model, q[:, :-1], fps, c)
    with pytest.raises(InputError):
        spacetime(model, q, fps, c[:, :1])
    bad = q.copy()
    bad[2, 4] = np.nan
    with pytest.raises(InputError):
        spacetime(model, bad, fps, c)
    with pytest.raises(UsageError):
        spacetime(model, q, fps, c, contact_bodies=["l_foot", "nope"])
    # a column without boxes touches at its capsules' and spheres' lowest points (session 17)
    from physproj.solvers import contact_points

    shin = contact_points(model, ["l_foot", "l_shin"])
    assert np.count_nonzero(shin.point_group == 1) == 2 and np.all(shin.point_radius[shin.point_group == 1] == pytest.approx(0.05))
    with pytest.raises(InputError):
        spacetime(model, q[:2], fps, c[:2], options=SpacetimeOptions(fps=30.0))  # 2 frames at 30 Hz


# ------------------------------------------------------------------------------------ schedule refinement
def _fake_result(pos: np.ndarray, frc: np.ndarray, group: np.ndarray):
    from types import SimpleNamespace

    return SimpleNamespace(contact_positions=pos, contact_forces=frc, points=SimpleNamespace(point_group=group))


def test_refine_schedule_rules():
    """Release: weak stance ends the reference holds up, inward from each end, not at the window's
    edges; touch-down: swing frames on the floor beside a run or in stretches of >= 2; frozen
    entries stay."""
    from physproj.solvers import refine_schedule

    N, W = 10, 100.0
    group = np.array([0, 0, 1])  # column 0 has two points, column 1 one
    pos = np.full((N, 3, 3), 0.2)
    frc = np.zeros((N - 1, 3, 3))
    sched = np.zeros((N, 2), bool)
    ref_low = np.full((N, 2), 0.05)
    # column 0: stance 2..7; 2 and 3 weak (0 and 1 % of the weight, split over both points),
    # 4..6 loaded, 7 weak but the reference has it on the floor
    sched[2:8, 0] = True
    frc[3, :2, 2] = 0.5
    frc[4:7, :2, 2] = 30.0
    ref_low[7, 0] = 0.0
    # column 1: stance 0..2 (weak, but its start is the window's first frame and its end is
    # loaded); on the floor at 3-4 (beside the run), 6 (alone), 8-9 (two frames)
    sched[0:3, 1] = True
    frc[0:2, 2, 2] = 0.0
    frc[2, 2, 2] = 50.0
    pos[3:5, 2, 2] = 0.001
    pos[6, 2, 2] = 0.001
    pos[8:10, 2, 2] = 0.002
    r = refine_schedule(_fake_result(pos, frc, group), sched, W, ref_low)
    assert np.flatnonzero(r.released[:, 0]).tolist() == [2, 3]
    assert not r.released[:, 1].any()
    assert not r.touched[:, 0].any()
    assert np.flatnonzero(r.touched[:, 1]).tolist() == [3, 4, 8, 9]
    assert np.array_equal(r.schedule, (sched & ~r.released) | r.touched) and r.changed == 6
    # frame 3 carries 1 % (below the default 2 %); at 0.5 % only frame 2 (0 %) is released: working
    # inward from the run's end stops at the first frame above the threshold
    assert np.flatnonzero(refine_schedule(_fake_result(pos, frc, group), sched, W, ref_low, release_force=0.005).released[:, 0]).tolist() == [2]
    # frozen entries stay: frame 3 of column 1 frozen leaves frame 4 alone (not beside a run, one frame)
    frozen = np.zeros_like(sched)
    frozen[3, 1] = True
    assert np.flatnonzero(refine_schedule(_fake_result(pos, frc, group), sched, W, ref_low, frozen=frozen).touched[:, 1]).tolist() == [8, 9]
    with pytest.raises(UsageError):
        refine_schedule(_fake_result(pos, frc, group), sched[:-1], W, ref_low)
    with pytest.raises(UsageError):
        refine_schedule(_fake_result(pos, frc, group), sched, W, ref_low[:, :1])


def test_refinement_round_on_a_wrong_swing(model):
    """Standing reference with the right foot wrongly scheduled as swing for 5 solver frames: the
    optimum holds it on the floor, the round touches those frames down and re-solves; the result
    kept is the better of the two (objective), physical either way, and reports the round."""
    q, c, fps = standing_reference(model)
    c = c.copy()
    c[10:20, 1] = False  # 60 Hz frames -> solver frames 5..9
    plain = spacetime(model, q, fps, c)
    r = spacetime(model, q, fps, c, options=SpacetimeOptions(refine_rounds=1))
    assert plain.success and r.success
    log = r.info["refine"]
    assert len(log) == 1 and log[0]["touched"] == 5 and log[0]["released"] == 0
    assert log[0]["objective_before"] == pytest.approx(plain.objective, rel=1e-9)
    assert r.objective <= plain.objective * (1 + 1e-9)
    assert r.iterations > plain.iterations  # two solves counted
    if log[0]["kept"]:
        assert r.contacts[:, 1].all()
    else:
        assert np.array_equal(r.contacts, plain.contacts) and r.objective == pytest.approx(plain.objective, rel=1e-9)
    check_physical(model, r)
    with pytest.raises(UsageError):
        spacetime(model, q, fps, c, options=SpacetimeOptions(refine_rounds=-1))


# ------------------------------------------------------------------------------------ guards, CoM balance
def test_guard_points_geometry():
    """Sphere: its centre and radius; capsule: both end centres and radius; box: its 8 corners, a
    contact box only the 4 that are not contact points (exact, in the body frame)."""
    from physproj.solvers import contact_points, guard_points

    m = small_model(tail=0.5)
    pts = contact_points(m, default_contact_bodies(m))
    body, local, radius = guard_points(m, pts)
    pelvis = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "pelvis")
    on_pelvis = body == pelvis
    # pelvis capsule (fromto y -0.09..0.09, r 0.07) and the tail sphere (z -0.5, r 0.05)
    got = sorted(map(tuple, np.round(np.c_[local[on_pelvis], radius[on_pelvis]], 9)))
    assert got == sorted([(0.0, -0.09, 0.0, 0.07), (0.0, 0.09, 0.0, 0.07), (0.0, 0.0, -0.5, 0.05)])
    foot = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "l_foot")
    corners = local[body == foot]
    assert len(corners) == 4 and np.all(radius[body == foot] == 0.0)
    np.testing.assert_allclose(corners[:, 2], 0.0, atol=1e-12)  # the top face (box at z -0.025, half 0.025)
    assert len(body) == 10 * 2 + 2 + 2 * 4  # 10 capsules (2 ends each), head and tail spheres, the feet's tops


def test_guard_geoms_keep_a_body_part_above_the_floor():
    """A sphere under the pelvis reaches 1 cm into the floor in the standing reference: the default
    optimum keeps it there (only the feet are guarded), ``guard_geoms`` lifts it onto the floor
    (the knees straighten) and the result is still physical."""
    from physproj.metrics.geometry import collision_geoms, kinematics, lowest_points

    m = small_model(tail=0.89)
    q, c, fps = standing_reference(m)

    def deepest(qpos):
        return float(lowest_points(m, kinematics(m, qpos), list(collision_geoms(m)))[1][..., 2].min())

    assert deepest(q) == pytest.approx(-0.01, abs=1e-9)
    plain = spacetime(m, q, fps, c, options=SpacetimeOptions(guard_geoms=False))
    guarded = spacetime(m, q, fps, c, options=SpacetimeOptions(guard_geoms=True))
    assert plain.success and guarded.success
    assert deepest(plain.qpos) < -0.009
    assert deepest(guarded.qpos) > -1e-7
    assert guarded.qpos[:, 2].mean() > plain.qpos[:, 2].mean() + 0.005  # the pelvis rose
    check_physical(m, guarded)


def test_com_balance_makes_the_hop_obey_the_centre_of_mass_force_balance():
    """Default rows: the generalised check is satisfied to round-off but the CoM's own balance is
    not (the central scheme's error in the flight); ``com_balance``: the CoM balance to round-off
    (a ballistic CoM in the flight: c'' = g exactly), the generalised check then shows the scheme's
    error instead, under 1 % on average; contacts, cone and floor as before; also across windows."""
    from physproj.metrics import com_force_balance, contact_feasibility

    q, c, fps = hop_reference(model := small_model())
    plain = spacetime(model, q, fps, c, options=GENERALISED)
    com = spacetime(model, q, fps, c, options=SpacetimeOptions(com_balance=True, angular_balance=False))
    assert plain.success and com.success
    fp = contact_feasibility(model, plain.qpos, plain.qpos_fps, mu=1.0)
    fc = contact_feasibility(model, com.qpos, com.qpos_fps, mu=1.0)
    print(f"hop: default F {fp.unexplained_force:.2e} Fcom {fp.unexplained_force_com:.2e}; com_balance F {fc.unexplained_force:.2e} Fcom {fc.unexplained_force_com:.2e}")
    assert fp.unexplained_force < 1e-8 and fp.force_com_per_frame.max() > 0.05
    assert fc.force_com_per_frame.max() < 1e-8 and fc.unexplained_force < 0.01
    w = com.info["com_velocity"]
    assert w.shape == (len(com.qpos), 3) and plain.info["com_velocity"] is None
    # w is the CoM's half-step velocity, and in the flight c'' = g
    np.testing.assert_allclose(w[1:], np.diff(fc.com, axis=0) * com.qpos_fps, atol=1e-7)
    flight = ~com.contacts[:-1].any(axis=1)
    acc = np.diff(w, axis=0) * com.qpos_fps  # (N - 1, 3): frame k's c'' = (w_{k+1} - w_k) / dt
    np.testing.assert_allclose(acc[flight], np.tile(model.opt.gravity, (int(flight.sum()), 1)), atol=1e-6)
    f = com.contact_forces
    assert np.all(f[..., 2] >= -1e-6) and np.all(np.abs(f[..., 0]) + np.abs(f[..., 1]) <= f[..., 2] + 1e-6)
    assert com.contact_positions[..., 2].min() > -1e-6
    # windows: the CoM velocity carries across the junction
    r = optimise_clip(model, q, fps, c, window_s=0.4, overlap_s=0.1, options=SpacetimeOptions(com_balance=True, angular_balance=False))
    fr = contact_feasibility(model, r.qpos, r.qpos_fps, mu=1.0)
    touching = fr.num_candidates > 0  # the force balance alone (the centroidal fit also weighs the torque rows)
    assert r.success and com_force_balance(fr.com, r.qpos_fps, fr.total_mass, model.opt.gravity, touching, 1.0).max() < 1e-6


def test_angular_balance_makes_the_hop_obey_the_centroidal_check():
    """``com_balance`` + ``angular_balance``: all six root rows are the centroidal momentum balance,
    so the scheme-free check (:func:`~physproj.metrics.centroidal_wrench`: the CoM's acceleration
    and the change of the angular momentum about it) finds nothing unexplained, force or torque,
    to round-off, also across windows; with ``com_balance`` alone the torque is not (the
    generalised torque rows' scheme error). Asking for it without ``com_balance`` is refused."""
    from physproj.metrics import contact_feasibility

    q, c, fps = hop_reference(model := small_model())
    both = SpacetimeOptions()  # the default since session 18
    assert both.com_balance and both.angular_balance
    force_only = spacetime(model, q, fps, c, options=SpacetimeOptions(com_balance=True, angular_balance=False))
    r = spacetime(model, q, fps, c, options=both)
    assert r.success and force_only.success
    f1 = contact_feasibility(model, force_only.qpos, force_only.qpos_fps, mu=1.0)
    f2 = contact_feasibility(model, r.qpos, r.qpos_fps, mu=1.0)
    print(f"hop: com_balance Tcom {f1.unexplained_torque_com:.2e}; + angular_balance Fcom {f2.unexplained_force_com:.2e} Tcom {f2.unexplained_torque_com:.2e} F {f2.unexplained_force:.2e}")
    assert f1.torque_com_per_frame.max() > 1e-3
    assert f2.force_com_per_frame.max() < 1e-8 and f2.torque_com_per_frame.max() < 1e-8
    assert f2.unexplained_force < 0.01 and f2.unexplained_torque < 0.01
    assert r.info["com_velocity"].shape == (len(r.qpos), 6)
    f = r.contact_forces
    assert np.all(f[..., 2] >= -1e-6) and np.all(np.abs(f[..., 0]) + np.abs(f[..., 1]) <= f[..., 2] + 1e-6)
    w = optimise_clip(model, q, fps, c, window_s=0.4, overlap_s=0.1, options=both)
    fw = contact_feasibility(model, w.qpos, w.qpos_fps, mu=1.0)
    assert w.success and fw.force_com_per_frame.max() < 1e-6 and fw.torque_com_per_frame.max() < 1e-6
    with pytest.raises(UsageError, match="com_balance"):
        SpacetimeOptions(com_balance=False)


def test_iteration_limit_at_a_feasible_point_counts_as_success():
    """``TrajOptResult.success``: Ipopt stopped by its iteration limit counts only where every
    constraint holds to ``FEASIBLE_STOP_TOL`` (the hop asked for an optimality tolerance of 1e-14
    and stopped at 60 iterations: feasible to ~1e-11, a success; stopped at 3: a body weight off,
    not one); the measured violation is ``info["constr_viol"]``."""
    from physproj.solvers import FEASIBLE_STOP_TOL

    q, c, fps = hop_reference(model := small_model())
    near = spacetime(model, q, fps, c, options=SpacetimeOptions(max_iter=60, tol=1e-14))
    early = spacetime(model, q, fps, c, options=SpacetimeOptions(max_iter=3))
    assert near.status == early.status == "Maximum_Iterations_Exceeded"
    assert near.info["constr_viol"] <= FEASIBLE_STOP_TOL and near.success
    assert early.info["constr_viol"] > 0.1 and not early.success
    check_physical(model, near)


def test_rounded_contact_column_touches_at_the_lowest_point():
    """A column without boxes (the pelvis, whose tail sphere reaches the floor) touches at its
    spheres' and capsules' lowest points: ``point_positions`` is the geom's lowest point as C MuJoCo
    places it, the optimum rests the sphere on the floor (not 1 cm into it), it carries force there,
    and the dynamics with forces at those points check out against ``mj_inverse``."""
    from physproj.solvers import contact_points
    from physproj.solvers.spacetime import point_positions

    m = small_model(tail=0.89)
    q, c, fps = standing_reference(m)
    bodies = ("l_foot", "r_foot", "pelvis")
    pts = contact_points(m, bodies, q, np.ones((len(q), 3), bool))
    tail = int(np.flatnonzero((m.geom_type == mujoco.mjtGeom.mjGEOM_SPHERE) & (m.geom_bodyid == m.body("pelvis").id))[0])
    on_tail = np.flatnonzero(pts.box_geom == tail)
    assert len(on_tail) == 1
    p_tail = np.flatnonzero(pts.point_box == on_tail[0])
    assert len(p_tail) == 1 and pts.point_radius[p_tail[0]] == pytest.approx(0.05)
    assert np.all(pts.point_radius[pts.point_group < 2] == 0.0)  # the feet: box corners
    d = mujoco.MjData(m)
    d.qpos[:] = q[3]
    mujoco.mj_kinematics(m, d)
    X = point_positions(m, pts, q[3:4])[0]
    np.testing.assert_allclose(X[p_tail[0]], d.geom_xpos[tail] - [0.0, 0.0, 0.05], atol=1e-12)
    # capsules: two points each (the column holds the torso, arms and legs but the feet)
    caps = [i for i, g in enumerate(pts.box_geom) if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_CAPSULE]
    assert caps and all(np.sum(pts.point_box == i) == 2 for i in caps)
    r = spacetime(m, q, fps, np.ones((len(q), 3), bool), contact_bodies=bodies, options=SpacetimeOptions(guard_geoms=True, com_balance=False, angular_balance=False))
    assert r.success, r.status
    z = r.contact_positions[:, p_tail[0], 2]
    assert np.abs(z).max() < 1e-6  # on the floor, not 1 cm in
    fz_tail = r.contact_forces[:, p_tail[0], 2]
    assert fz_tail.max() > 1.0  # N: it carries some of the weight
    res = dynamics_residual(m, r)
    assert np.abs(res.root).max() / res.weight < 1e-6 and np.abs(res.joints).max() < 1e-4


def test_rounded_contact_rolls_without_sliding():
    """A sphere contact in stance may roll but not slide: over every stance step the material point
    that touched the floor at frame k keeps its x, y at k + 1 (C MuJoCo's body frames of the
    optimum), while the contact point itself is free to move under a rolling sphere."""
    from physproj.solvers import contact_points

    m = small_model(tail=0.89)
    q, c, fps = standing_reference(m)
    bodies = ("l_foot", "r_foot", "pelvis")
    sched = np.ones((len(q), 3), bool)
    r = spacetime(m, q, fps, sched, contact_bodies=bodies, options=SpacetimeOptions(guard_geoms=True))
    assert r.success
    pts = r.points
    d = mujoco.MjData(m)
    worst = 0.0
    for k in range(len(r.qpos) - 1):
        for p in np.flatnonzero(r.contact_active[k] & r.contact_active[k + 1] & (pts.point_radius > 0)):
            b = int(pts.point_body[p])
            d.qpos[:] = r.qpos[k]
            mujoco.mj_kinematics(m, d)
            mat = d.xmat[b].reshape(3, 3).T @ (r.contact_positions[k, p] - d.xpos[b])  # the material point, body frame
            d.qpos[:] = r.qpos[k + 1]
            mujoco.mj_kinematics(m, d)
            moved = d.xpos[b] + d.xmat[b].reshape(3, 3) @ mat - r.contact_positions[k, p]
            worst = max(worst, float(np.abs(moved[:2]).max()))
    assert 0.0 <= worst < 1e-6, worst
    assert contact_points(m, bodies).point_radius.max() > 0  # the pelvis column's spheres and capsules
