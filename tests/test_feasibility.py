"""Contact feasibility on real MuJoCo simulations of a small free-floating biped."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from physproj.errors import InputError, UsageError
from physproj.metrics import contact_feasibility, finite_differences, required_wrench, root_wrench

G = mujoco.mjtGeom
DT = 0.002


def biped(floor: bool = True, z0: float = 0.98) -> mujoco.MjModel:
    """Torso capsule on two legs (ball hips, hinge knees/ankles, box feet); feet 3 cm up at z0 = 0.98."""
    s = mujoco.MjSpec()
    s.compiler.degree = False
    s.option.timestep = DT
    if floor:
        s.worldbody.add_geom(name="floor", type=G.mjGEOM_PLANE, size=[5, 5, 0.1])
    torso = s.worldbody.add_body(name="torso", pos=[0, 0, z0])
    torso.add_freejoint(name="root")
    torso.add_geom(type=G.mjGEOM_CAPSULE, fromto=[0, 0, 0.05, 0, 0, 0.5], size=[0.1, 0, 0])
    for side, sgn in (("l", 1), ("r", -1)):
        thigh = torso.add_body(name=f"thigh_{side}", pos=[0, 0.1 * sgn, 0])
        # joint damping is integrated implicitly by MuJoCo's Euler step, so stiff feet stay stable
        thigh.add_joint(name=f"hip_{side}", type=mujoco.mjtJoint.mjJNT_BALL, damping=5.0, range=[0, 1.5])
        thigh.add_geom(type=G.mjGEOM_CAPSULE, fromto=[0, 0, 0, 0, 0, -0.42], size=[0.05, 0, 0])
        shin = thigh.add_body(name=f"shin_{side}", pos=[0, 0, -0.45])
        shin.add_joint(name=f"knee_{side}", axis=[0, 1, 0], damping=5.0, range=[-0.3, 2.5])
        shin.add_geom(type=G.mjGEOM_CAPSULE, fromto=[0, 0, 0, 0, 0, -0.40], size=[0.045, 0, 0])
        foot = shin.add_body(name=f"foot_{side}", pos=[0, 0, -0.45])
        foot.add_joint(name=f"ankle_{side}", axis=[0, 1, 0], damping=2.0, range=[-0.8, 0.8])
        foot.add_geom(type=G.mjGEOM_BOX, pos=[0.04, 0, -0.025], size=[0.1, 0.05, 0.025])
    return s.compile()


def simulate(model, seconds: float, q0=None, v0=None, kp: float = 400.0):
    """PD (stiffness kp towards the model's rest pose, damping in the joints) on every non-root dof.

    Returns the recorded ``qpos (N+1, nq)`` and ``qvel (N+1, nv)``, initial state included.
    """
    d = mujoco.MjData(model)
    if q0 is not None:
        d.qpos[:] = q0
    if v0 is not None:
        d.qvel[:] = v0
    ref = model.qpos0.copy()
    err = np.zeros(model.nv)
    Q, V = [d.qpos.copy()], [d.qvel.copy()]
    for _ in range(int(round(seconds / model.opt.timestep))):
        mujoco.mj_differentiatePos(model, err, 1.0, d.qpos, ref)
        tau = kp * err
        tau[:6] = 0.0  # nothing pushes the root: only gravity and the floor
        d.qfrc_applied[:] = tau
        mujoco.mj_step(model, d)
        Q.append(d.qpos.copy())
        V.append(d.qvel.copy())
    return np.array(Q), np.array(V)


@pytest.fixture(scope="module")
def settle():
    """1 s of the biped dropping 3 cm with bent knees and PD-straightening on the floor."""
    model = biped()
    q0 = model.qpos0.copy()
    for s in "lr":
        q0[model.joint(f"knee_{s}").qposadr[0]] = 0.2
        q0[model.joint(f"ankle_{s}").qposadr[0]] = -0.1
    Q, V = simulate(model, 1.0, q0=q0)
    return model, Q, V


def test_standing_settling_is_explained_by_the_floor(settle):
    model, Q, _ = settle
    res = contact_feasibility(model, Q, 1.0 / DT)
    assert res.unexplained_force < 0.02
    assert res.unexplained_force_p95 < 0.02
    assert res.unexplained_force_com < 0.02 and res.unexplained_force_com_p95 < 0.02
    assert res.unexplained_torque < 0.02
    # not trivially: the floor carried the weight plus an impact of several body weights
    fz = res.required[:, 2] / (res.total_mass * res.gravity)
    assert fz.max() > 3.0 and abs(np.median(fz) - 1.0) < 0.05
    assert res.num_candidates.min() == 0 and res.num_candidates.max() >= 8  # airborne, then 2 feet x 4 corners
    np.testing.assert_allclose(res.explained[fz > 0.5, 2], res.required[fz > 0.5, 2], rtol=0.02)
    assert res.total_mass == pytest.approx(model.body_subtreemass[1])


def test_lifted_is_unexplained(settle):
    model, Q, _ = settle
    lifted = Q.copy()
    lifted[:, 2] += 0.5
    res = contact_feasibility(model, lifted, 1.0 / DT)
    assert res.num_candidates.max() == 0
    assert 0.9 < res.unexplained_force < 1.1
    assert 0.9 < res.unexplained_force_com < 1.1  # the CoM balance: m g with nothing to push
    np.testing.assert_array_equal(res.explained, 0.0)


def test_free_fall_needs_no_wrench():
    model = biped(floor=False, z0=10.0)
    v0 = np.zeros(model.nv)
    v0[:6] = [1.0, 0.5, 3.0, 2.0, -1.0, 3.0]  # thrown and spinning
    v0[6:] = np.random.default_rng(0).normal(size=model.nv - 6)  # limbs flailing under PD
    Q, _ = simulate(model, 0.5, v0=v0)
    res = contact_feasibility(model, Q, 1.0 / DT)
    # qfrc_inverse of the root is ~0: gravity alone explains a ballistic body (the residual is the
    # finite-difference error); compare with the ~1 of a body that needs support.
    assert res.unexplained_force < 0.01 and res.unexplained_torque < 0.01
    assert np.abs(res.required[:, :3]).max() / (res.total_mass * res.gravity) < 0.05
    # the same flight sampled at 100 fps is still ballistic
    assert contact_feasibility(model, Q[::5], 1.0 / (5 * DT)).unexplained_force < 0.01


def test_finite_differences_match_recorded_velocities(settle):
    model, Q, V = settle
    qvel, qacc = finite_differences(model, Q, 1.0 / DT)
    # MuJoCo's semi-implicit Euler: q[k+1] = q[k] (+) dt * v[k+1], so the half-step velocity is the
    # recorded v[k+1] exactly and the central velocity is the mean of two recorded ones.
    np.testing.assert_allclose(qvel[1:-1], 0.5 * (V[1:-1] + V[2:]), atol=1e-9)
    np.testing.assert_allclose(qvel[0], V[1], atol=1e-9)
    np.testing.assert_allclose(qacc[1:-1], (V[2:] - V[1:-1]) / DT, atol=1e-5 * np.abs(qacc).max())
    # the central velocity leads the recorded one by exactly dt/2 * qacc
    np.testing.assert_allclose(qvel[1:-1] - V[1:-1], 0.5 * DT * qacc[1:-1], atol=1e-8)


def test_root_wrench_matches_apply_ft():
    """A known force at a known point, pushed through MuJoCo's generalised forces and back."""
    model = biped(floor=False, z0=2.0)
    data = mujoco.MjData(model)
    rng = np.random.default_rng(1)
    data.qpos[:] = model.qpos0
    quat = rng.normal(size=4)
    data.qpos[3:7] = quat / np.linalg.norm(quat)
    data.qpos[7:] += 0.1 * rng.normal(size=model.nq - 7)
    mujoco.mj_normalizeQuat(model, data.qpos)
    mujoco.mj_forward(model, data)
    F = np.array([30.0, -12.0, 250.0])
    tau = np.array([3.0, 4.0, -5.0])
    body = model.body("foot_l").id
    point = data.xpos[body] + [0.05, 0.01, -0.03]
    qfrc = np.zeros(model.nv)
    mujoco.mj_applyFT(model, data, F, tau, point, body, qfrc)
    W, com = root_wrench(model, data, qfrc=qfrc)
    np.testing.assert_allclose(W[:3], F, atol=1e-9)
    np.testing.assert_allclose(W[3:], tau + np.cross(point - com, F), atol=1e-9)
    np.testing.assert_allclose(com, data.subtree_com[1])


def slab() -> mujoco.MjModel:
    s = mujoco.MjSpec()
    s.worldbody.add_geom(type=G.mjGEOM_PLANE, size=[5, 5, 0.1])
    b = s.worldbody.add_body(name="slab", pos=[0, 0, 0.01])
    b.add_freejoint()
    b.add_geom(type=G.mjGEOM_BOX, size=[0.1, 0.1, 0.01])
    return s.compile()


@pytest.mark.parametrize(("accel", "mu", "expected"), [(0.5, 1.0, 0.0), (2.0, 1.0, 1 / np.sqrt(2)), (2.0, 3.0, 0.0)])
def test_friction_pyramid_limit(accel, mu, expected):
    """A thin slab on the floor dragged at accel * g: friction can supply at most mu * N.

    Required force (a, 0, g) * m; the closest force of the pyramid |f_t| <= mu f_n is at distance
    (a - mu g) / sqrt(1 + mu^2) when a > mu g, else 0 (the slab's corners can balance the torque).
    """
    model = slab()
    g = 9.81
    fps = 100.0
    t = np.arange(30) / fps
    q = np.zeros((len(t), 7))
    q[:, 0] = 0.5 * accel * g * t**2
    q[:, 2] = 0.01
    q[:, 3] = 1.0
    res = contact_feasibility(model, q, fps, mu=mu)
    assert res.unexplained_force == pytest.approx(expected, abs=1e-6)
    assert res.unexplained_torque == pytest.approx(0.0, abs=1e-6)
    W, _ = required_wrench(model, q, fps)
    m = model.body_subtreemass[1]
    np.testing.assert_allclose(W, np.tile([m * accel * g, 0, m * g, 0, 0, 0], (len(t), 1)), atol=1e-6)


def test_torque_beyond_support_is_unexplained():
    """A slab frozen mid-fall, resting on one edge with its CoM 9 cm beside it, cannot be balanced."""
    model = slab()
    ang = 0.3
    # rotate about x and lift so one long edge touches the floor (z = 0) and the other side is 6 cm up
    quat = [np.cos(ang / 2), np.sin(ang / 2), 0, 0]
    R = np.array([[1, 0, 0], [0, np.cos(ang), -np.sin(ang)], [0, np.sin(ang), np.cos(ang)]])
    edge = R @ [0, -0.1, -0.01]
    q = np.tile(np.concatenate([[0, 0.0, -edge[2]], quat]), (5, 1))
    res = contact_feasibility(model, q, 30.0)
    lever = -edge[1]  # horizontal distance from CoM to the edge
    assert lever > 0.05
    # all support lies on (two) lines about `lever` beside the CoM: carrying the weight there leaves
    # a torque of about m g * lever unexplained (nnls trades a little force shortfall against it)
    assert res.num_candidates.tolist() == [4] * 5
    assert 0.8 * lever < res.unexplained_torque < lever
    assert res.unexplained_force < 0.02
    # on a level floor the same slab is fully supported
    flat = q.copy()
    flat[:, 2], flat[:, 3:] = 0.01, [1, 0, 0, 0]
    assert contact_feasibility(model, flat, 30.0).unexplained_force < 1e-9


def test_input_checks():
    model = slab()
    with pytest.raises(InputError):
        contact_feasibility(model, np.zeros((2, 7)) + [0, 0, 0, 1, 0, 0, 0], 30.0)  # < 3 frames
    with pytest.raises(InputError):
        contact_feasibility(model, np.zeros((5, 6)), 30.0)
    with pytest.raises(InputError):
        contact_feasibility(model, np.full((5, 7), np.nan), 30.0)
    xml = "<mujoco><worldbody><body><joint/><geom size='.1'/></body></worldbody></mujoco>"
    fixed = mujoco.MjModel.from_xml_string(xml)
    with pytest.raises(InputError):
        contact_feasibility(fixed, np.zeros((5, 1)), 30.0)


def test_backward_velocities_are_the_simulation_state(settle):
    """``velocity="backward"`` gives back MuJoCo's state velocities exactly; accelerations are the
    same second differences as the central scheme's."""
    model, Q, V = settle
    qv_b, qa_b = finite_differences(model, Q, 1.0 / DT, velocity="backward")
    qv_c, qa_c = finite_differences(model, Q, 1.0 / DT)
    np.testing.assert_allclose(qv_b[1:], V[1:], atol=1e-9)
    np.testing.assert_allclose(qa_b, qa_c, atol=0)
    with pytest.raises(UsageError, match="central, backward"):
        finite_differences(model, Q, 1.0 / DT, velocity="forward")


def whipping_flight(steps: int = 300):
    """The biped thrown into the air while bang-bang ankle torques whip its light feet: 40 N m
    flipping sign every 3 steps (a controller holding its torques between solves). Returns
    ``(model, qpos)`` recorded at the simulation's own step."""
    model = biped(floor=False, z0=10.0)
    d = mujoco.MjData(model)
    d.qvel[:6] = [0.5, 0.0, 2.0, 1.0, 3.0, 0.0]
    ankles = [int(model.joint(f"ankle_{s}").dofadr[0]) for s in "lr"]
    Q = [d.qpos.copy()]
    for k in range(steps):
        d.qfrc_applied[:] = 0.0
        d.qfrc_applied[ankles] = 40.0 * (1 if (k // 3) % 2 == 0 else -1)
        mujoco.mj_step(model, d)
        Q.append(d.qpos.copy())
    return model, np.array(Q)


def test_simulator_output_is_checked_with_its_own_velocities():
    """A ballistic body needs no wrench, whatever its limbs do. At the simulator's own step the
    central velocity (the mean of two steps' velocities) puts the velocity-product terms at a
    velocity the body never had; the backward one is the state's, and the check finds nothing."""
    from physproj.metrics import compute_metrics, simulation_velocity
    from physproj.motion import Motion, Skeleton

    model, Q = whipping_flight()
    central = contact_feasibility(model, Q, 1.0 / DT)
    backward = contact_feasibility(model, Q, 1.0 / DT, velocity="backward")
    # interior frames (the ends take one-sided differences: the first frame has no step before it)
    inner = slice(1, -1)
    assert backward.force_per_frame[inner].max() < 1e-6 and backward.torque_per_frame[inner].max() < 1e-6
    assert central.force_per_frame[inner].mean() > 0.01
    assert simulation_velocity(model, 1.0 / DT) == "backward"
    assert simulation_velocity(model, 30.0) == "central"
    # compute_metrics picks the scheme from the rate: the simulator's own step here
    sk = Skeleton(("root",), np.array([-1]), np.zeros((1, 3)))
    mo = Motion(skeleton=sk, positions=Q[:, None, :3].copy(), fps=1.0 / DT)
    out = compute_metrics(mo, humanoid=model, qpos=Q)
    assert out["unexplained_force"] == pytest.approx(backward.unexplained_force, abs=1e-12)


def test_com_balance_is_exact_for_a_spinning_flight_where_the_velocity_scheme_is_not():
    """A rigid body thrown and spinning at 12 rad/s, its CoM on an exact parabola, sampled at 30 fps:
    the CoM balance (:func:`~physproj.metrics.com_force_balance`) needs no force to 1e-9 body
    weights; the generalised-coordinate check's central differences report a force that is not
    there (the error a 30 Hz trajectory optimisation can satisfy instead of physics)."""
    from physproj.metrics import com_force_balance

    model = biped(floor=False, z0=10.0)
    d = mujoco.MjData(model)
    mujoco.mj_kinematics(model, d)
    mujoco.mj_comPos(model, d)
    offset = d.subtree_com[1] - d.xpos[1]  # CoM in the root frame (root at identity)
    fps, T = 30.0, 16
    t = np.arange(T) / fps
    axis = np.array([0.3, 1.0, 0.2]) / np.linalg.norm([0.3, 1.0, 0.2])
    com = np.stack([[1.0 * ti, 0.5 * ti, 10.0 + 3.0 * ti - 0.5 * 9.81 * ti**2] for ti in t])
    Q = np.tile(model.qpos0, (T, 1))
    for k, ti in enumerate(t):
        quat = np.zeros(4)
        mujoco.mju_axisAngle2Quat(quat, axis, 12.0 * ti)
        R = np.zeros(9)
        mujoco.mju_quat2Mat(R, quat)
        Q[k, 3:7] = quat
        Q[k, :3] = com[k] - R.reshape(3, 3) @ offset
    res = contact_feasibility(model, Q, fps)
    np.testing.assert_allclose(res.com, com, atol=1e-9)
    assert res.force_com_per_frame.max() < 1e-9
    print(f"spinning flight at 30 fps: generalised-coordinate check {res.unexplained_force:.4f}, CoM balance {res.unexplained_force_com:.1e}")
    assert res.unexplained_force > 1e-3  # the scheme's error, absent from the CoM balance
    # by hand: a hovering CoM needs one body weight, the cone takes an upward push, not a pull
    still = np.tile([0.0, 0.0, 1.0], (5, 1))
    np.testing.assert_allclose(com_force_balance(still, fps, res.total_mass, model.opt.gravity, np.zeros(5, bool), 1.0), 1.0)
    np.testing.assert_allclose(com_force_balance(still, fps, res.total_mass, model.opt.gravity, np.ones(5, bool), 1.0), 0.0, atol=1e-12)
    falling_fast = com.copy()  # accelerating down at 2 g: the floor would have to pull
    falling_fast[:, 2] = 5.0 - 9.81 * t**2
    np.testing.assert_allclose(com_force_balance(falling_fast, fps, res.total_mass, model.opt.gravity, np.ones(T, bool), 1.0), 1.0, atol=1e-9)


def _spin(model: mujoco.MjModel, axis: np.ndarray, rate: float, fps: float, T: int, com0=(0.0, 0.0, 10.0)) -> np.ndarray:
    """``(T, nq)``: the model rigid at ``qpos0``, its CoM on a ballistic parabola from ``com0``,
    turning at ``rate`` rad/s about the world ``axis`` through the CoM."""
    d = mujoco.MjData(model)
    mujoco.mj_kinematics(model, d)
    mujoco.mj_comPos(model, d)
    offset = d.subtree_com[1] - d.xpos[1]
    t = np.arange(T) / fps
    com = np.stack([[com0[0] + 1.0 * ti, com0[1] + 0.5 * ti, com0[2] + 3.0 * ti - 0.5 * 9.81 * ti**2] for ti in t])
    Q = np.tile(model.qpos0, (T, 1))
    for k, ti in enumerate(t):
        quat, R = np.zeros(4), np.zeros(9)
        mujoco.mju_axisAngle2Quat(quat, axis / np.linalg.norm(axis), rate * ti)
        mujoco.mju_quat2Mat(R, quat)
        Q[k, 3:7] = quat
        Q[k, :3] = com[k] - R.reshape(3, 3) @ offset
    return Q


def _composite_inertia(model: mujoco.MjModel) -> np.ndarray:
    """``(3, 3)`` inertia about the CoM of the model rigid at ``qpos0`` (root at identity)."""
    d = mujoco.MjData(model)
    mujoco.mj_kinematics(model, d)
    mujoco.mj_comPos(model, d)
    c = d.subtree_com[1]
    out = np.zeros((3, 3))
    for b in range(1, model.nbody):
        R = d.ximat[b].reshape(3, 3)
        r = d.xipos[b] - c
        out += R @ np.diag(model.body_inertia[b]) @ R.T + model.body_mass[b] * (r @ r * np.eye(3) - np.outer(r, r))
    return out


def test_centroidal_torque_is_zero_for_a_free_spin_about_a_principal_axis_and_euler_otherwise():
    """Angular momentum from positions alone (:func:`~physproj.metrics.angular_momentum`): the
    multibody biped thrown and turning at 12 rad/s (0.4 rad a frame at 30 fps) about a principal
    axis of its inertia keeps it constant to round-off, so no torque is unexplained; turning at a
    constant rate about another axis needs the torque of Euler's equations, ``w x (I w)``, which
    the check finds to 1 % at 3 rad/s; and ``|L|`` matches ``|I w|``."""
    from physproj.metrics import angular_momentum, centroidal_wrench

    model = biped(floor=False, z0=10.0)
    I = _composite_inertia(model)
    evals, evecs = np.linalg.eigh(I)
    fps, T = 30.0, 16
    principal = _spin(model, evecs[:, 0], 12.0, fps, T)
    L, _ = angular_momentum(model, principal, fps)
    np.testing.assert_allclose(L, np.tile(L[0], (T - 1, 1)), atol=1e-9 * np.abs(L).max())
    res = contact_feasibility(model, principal, fps)
    assert res.torque_com_per_frame.max() < 1e-9 and res.force_com_per_frame.max() < 1e-9
    # |L| = I_min w (sin(0.4) / 0.4 of it: the chord velocities of a 0.4 rad step)
    assert np.linalg.norm(L[0]) == pytest.approx(evals[0] * 12.0 * np.sin(0.4) / 0.4, rel=1e-9)
    # about a non-principal axis at 3 rad/s: tau = w x (I w), the same in every frame
    axis = np.array([0.3, 1.0, 0.2]) / np.linalg.norm([0.3, 1.0, 0.2])
    tilted = _spin(model, axis, 3.0, fps, T)
    W, _ = centroidal_wrench(model, tilted, fps)
    w = 3.0 * axis
    euler = np.linalg.norm(np.cross(w, I @ w))
    assert euler > 0.05  # N m: a real torque, not round-off
    np.testing.assert_allclose(np.linalg.norm(W[:, 3:], axis=1), euler, rtol=0.01)
    np.testing.assert_allclose(W[:, :3], 0.0, atol=1e-9)  # the CoM is ballistic: no force
    res = contact_feasibility(model, tilted, fps)
    mg = res.total_mass * res.gravity
    np.testing.assert_allclose(res.torque_com_per_frame, euler / mg, rtol=0.01)  # nothing to push on: all unexplained
