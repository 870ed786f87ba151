"""Contact feasibility: can floor contacts alone explain how the body moves?

An independent check that trusts no controller and no simulator log: from ``qpos`` alone it asks
whether some set of unilateral, friction-limited floor forces could have produced the motion. What
they cannot explain had to come from somewhere else (a residual "hand of god" force on the root, a
tracker cheating, a kinematic clip that is not physical).

Per frame ``t`` of ``qpos (T, nq)`` at its rate ``fps`` (``dt = 1 / fps``):

1. Velocities and accelerations by finite differences in the tangent space, with
   ``mj_differentiatePos`` (so quaternions are handled on SO(3)):
   ``v[t+1/2] = diffpos(q[t], q[t+1]) / dt``, ``qacc[t] = (v[t+1/2] - v[t-1/2]) / dt`` and
   ``qvel[t] = (v[t-1/2] + v[t+1/2]) / 2`` (``velocity="central"``, the default: the better
   estimate for sampled motion) or ``qvel[t] = v[t-1/2]`` (``velocity="backward"``: the state
   velocity of a semi-implicit Euler simulation sampled at its own step, see below); at the ends
   the nearest one-sided value (``qvel[0] = v[1/2]``, ``qacc[0] = qacc[1]``, likewise at
   ``T - 1``).
2. Inverse dynamics with contacts disabled (``mj_inverse`` on a copy of the model with
   ``mjDSBL_CONTACT``): ``qfrc_inverse`` is the generalised force the motion requires. Its six rows
   of the root free joint are the wrench the environment must supply: rows 0-2 the force ``f`` in
   world coordinates; rows 3-5 the torque about the body origin ``o`` *in the root body's frame*
   (MuJoCo's free-joint angular velocity is body-frame), so ``tau_o = R_root @ qfrc[3:6]``. The
   torque is moved to the centre of mass ``c`` (``subtree_com`` of the root):
   ``tau_c = tau_o + (o - c) x f``.
3. Candidate contact points: points of the collision geometry within ``contact_margin`` (2 cm) of
   the floor (or below it): geom lowest points, box corners, capsule end-sphere bottoms, cylinder
   rims, mesh vertices. Each acts at its ground projection ``(x, y, 0)`` (the floor pushes at the
   floor).
4. Non-negative friction-pyramid forces: at each point the 4 edges ``b = (n +/- mu t_i) /
   sqrt(1 + mu^2)`` with ``n = e_z``, ``t_1 = e_x``, ``t_2 = e_y``, contributing
   ``[b; (p - c) x b]`` to the wrench. ``scipy.optimize.nnls`` fits
   ``min_{lambda >= 0} |W/(m g) - A lambda|`` (force rows in units of body weight, torque rows in
   body weight x 1 m, so they weigh equally); the residual is the unexplained wrench.

Reported: ``unexplained_force`` = mean_t |residual force| / (m g), ``unexplained_force_p95`` its 95th
percentile over frames, ``unexplained_torque`` = mean_t |residual torque| / (m g * 1 m), with ``m``
the mass of the root's subtree (or the mass given) and ``g = |model.opt.gravity|``.

A body standing still needs ``m g`` upwards: explained when its feet touch the floor (0), entirely
unexplained 0.5 m above it (1). A body in free fall needs no wrench at all (0).

Simulator output at its own step. MuJoCo's integrators step ``v[t+1] = v[t] + dt a[t]``,
``q[t+1] = q[t] (+) dt v[t+1]``: the velocity the state had at step ``t`` is the backward difference
``v[t-1/2]``, and ``a[t]`` is exactly the second difference. The central mean ``(v[t] + v[t+1]) / 2``
is a velocity the body never had, and where a light body's velocity jumps within one step the
velocity-product terms of the inverse dynamics move the root wrench by a lot: on the tracked
DeepMimic roll (2 ms steps) the 0.75 kg feet change velocity by up to 18 rad/s in one step, and the
check with central velocities reported 0.23 body weights unexplained on average (p95 0.82) for a
trajectory that re-simulates step by step to round-off from its own states; with backward
velocities 0.009 (p95 0.0007), the rest at impacts (benchmarks/results/projection.md, session 11).
:func:`physproj.metrics.compute_metrics` therefore uses ``velocity="backward"`` when the trajectory
is sampled at the model's own timestep, central differences otherwise (trajectory optimisation
output is constrained on central differences, ``solvers/spacetime.py``, and mocap is sampled
motion).

Caveats. At low rates (30 fps) a landing's impulse is spread by the central difference over the
frame before touchdown, when the foot may still be more than ``contact_margin`` up: such frames
show as spikes (``unexplained_force_p95`` catches them; evaluate simulator output at its own rate
where possible). Equality constraints acting on the root (welds to the world) are part of the
inverse dynamics and so count as "required" here; a floating humanoid has none.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import mujoco
import numpy as np
from scipy.optimize import nnls

from ..errors import InputError, UsageError
from .geometry import check_qpos, collision_geoms, geom_support_frames, kinematics

__all__ = ["VELOCITY_SCHEMES", "FeasibilityResult", "simulation_velocity", "finite_differences", "root_wrench", "required_wrench", "angular_momentum", "centroidal_wrench", "com_force_balance", "contact_feasibility"]


@dataclass(frozen=True, eq=False)
class FeasibilityResult:
    """Outcome of :func:`contact_feasibility`.

    Attributes:
        unexplained_force: mean over frames of |residual force| / (m g).
        unexplained_force_p95: 95th percentile over frames of the same.
        unexplained_torque: mean over frames of |residual torque about the CoM| / (m g * 1 m).
        unexplained_force_com, unexplained_force_com_p95, unexplained_torque_com: the same fit on
            the scheme-free centroidal wrench (:func:`centroidal_wrench`: ``m (c'' - g)`` and the
            change of the angular momentum about the CoM, from positions alone): mean and 95th
            percentile of ``force_com_per_frame``, mean of ``torque_com_per_frame``.
        force_per_frame: ``(T,)`` |residual force| / (m g).
        force_com_per_frame, torque_com_per_frame: ``(T,)`` the centroidal fit's residual force
            / (m g) and torque / (m g * 1 m).
        torque_per_frame: ``(T,)`` |residual torque| / (m g * 1 m).
        required: ``(T, 6)`` required wrench ``[force (N, world); torque about the CoM (N m, world)]``.
        required_com: ``(T, 6)`` the centroidal wrench (same layout).
        explained: ``(T, 6)`` the best contact wrench (same layout).
        num_candidates: ``(T,)`` contact points within the margin.
        com: ``(T, 3)`` centre of mass, m.
        total_mass: ``m``, kg.
        gravity: ``g``, m/s^2.
    """

    unexplained_force: float
    unexplained_force_p95: float
    unexplained_torque: float
    unexplained_force_com: float
    unexplained_force_com_p95: float
    unexplained_torque_com: float
    force_per_frame: np.ndarray
    torque_per_frame: np.ndarray
    force_com_per_frame: np.ndarray
    torque_com_per_frame: np.ndarray
    required: np.ndarray
    required_com: np.ndarray
    explained: np.ndarray
    num_candidates: np.ndarray
    com: np.ndarray
    total_mass: float
    gravity: float


#: velocity estimates of :func:`finite_differences` (module docstring)
VELOCITY_SCHEMES = ("central", "backward")


def _check_velocity(velocity: str) -> None:
    if velocity not in VELOCITY_SCHEMES:
        raise UsageError(f"unknown velocity scheme {velocity!r}; choose one of: {', '.join(VELOCITY_SCHEMES)}")


def simulation_velocity(model: mujoco.MjModel, fps: float) -> str:
    """The velocity scheme for a trajectory of ``model`` at ``fps``: ``"backward"`` when ``fps`` is
    the model's own simulation rate (``1 / opt.timestep``, to 1e-6 relative), else ``"central"``."""
    rate = 1.0 / float(model.opt.timestep)
    return "backward" if abs(float(fps) - rate) <= 1e-6 * rate else "central"


def finite_differences(model: mujoco.MjModel, qpos: np.ndarray, fps: float, velocity: str = "central") -> tuple[np.ndarray, np.ndarray]:
    """Finite-difference ``qvel (T, nv)`` and ``qacc (T, nv)`` of ``qpos (T, nq)`` (T >= 3).

    ``velocity``: ``"central"`` (mean of the two half-step velocities) or ``"backward"`` (the
    half-step velocity before the sample: a semi-implicit Euler simulation's state velocity).
    Formulas in the module docstring; quaternions are differenced by ``mj_differentiatePos``.
    """
    _check_velocity(velocity)
    q = check_qpos(model, qpos, fps)
    T = q.shape[0]
    if T < 3:
        raise InputError(None, f"finite differences need at least 3 frames, got {T}")
    dt = 1.0 / fps
    half = np.empty((T - 1, model.nv))
    for t in range(T - 1):
        mujoco.mj_differentiatePos(model, half[t], dt, q[t], q[t + 1])
    qvel = np.empty((T, model.nv))
    if velocity == "backward":
        qvel[1:] = half
        qvel[0] = half[0]
    else:
        qvel[1:-1] = 0.5 * (half[:-1] + half[1:])
        qvel[0], qvel[-1] = half[0], half[-1]
    qacc = np.empty((T, model.nv))
    qacc[1:-1] = (half[1:] - half[:-1]) / dt
    qacc[0], qacc[-1] = qacc[1], qacc[-2]
    return qvel, qacc


def _root_joint(model: mujoco.MjModel) -> int:
    free = np.nonzero(model.jnt_type == mujoco.mjtJoint.mjJNT_FREE)[0]
    if free.size == 0:
        raise InputError(None, "contact feasibility needs a floating-base model (no free joint found)")
    return int(free[0])


def root_wrench(
    model: mujoco.MjModel, data: mujoco.MjData, jnt: int | None = None, qfrc: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """A generalised force's free-joint rows as a world wrench about the root subtree's CoM.

    Args:
        data: with positions computed (after ``mj_inverse``, ``mj_forward`` or ``mj_kinematics`` +
            ``mj_comPos``).
        jnt: the free joint (default: the first).
        qfrc: ``(nv,)`` generalised force (default ``data.qfrc_inverse``).

    Returns:
        ``(6,)`` ``[force (world); torque about the CoM (world)]`` and the ``(3,)`` CoM.
    """
    jnt = _root_joint(model) if jnt is None else int(jnt)
    qfrc = data.qfrc_inverse if qfrc is None else np.asarray(qfrc, dtype=float)
    body = int(model.jnt_bodyid[jnt])
    dof = int(model.jnt_dofadr[jnt])
    qf = qfrc[dof : dof + 6]
    f = qf[:3].copy()
    R = data.xmat[body].reshape(3, 3)
    tau_o = R @ qf[3:6]  # body-frame generalised torque -> world torque about the body origin
    com = data.subtree_com[body].copy()
    r = data.xpos[body] - com
    # r x f written out: np.cross costs ~50 us a call, and this runs on every frame
    tau_c = tau_o + np.array([r[1] * f[2] - r[2] * f[1], r[2] * f[0] - r[0] * f[2], r[0] * f[1] - r[1] * f[0]])
    return np.concatenate([f, tau_c]), com


def required_wrench(model: mujoco.MjModel, qpos: np.ndarray, fps: float, velocity: str = "central") -> tuple[np.ndarray, np.ndarray]:
    """``(T, 6)`` wrench the environment must supply to the root (force; torque about the CoM) and ``(T, 3)`` CoM.

    Inverse dynamics of the finite-difference trajectory (``velocity``: see
    :func:`finite_differences`) with contacts disabled.
    """
    q = check_qpos(model, qpos, fps)
    qvel, qacc = finite_differences(model, q, fps, velocity)
    jnt = _root_joint(model)
    m = copy.deepcopy(model)
    m.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
    d = mujoco.MjData(m)
    T = q.shape[0]
    W = np.empty((T, 6))
    com = np.empty((T, 3))
    for t in range(T):
        d.qpos[:], d.qvel[:], d.qacc[:] = q[t], qvel[t], qacc[t]
        mujoco.mj_inverse(m, d)
        W[t], com[t] = root_wrench(m, d, jnt)
    return W, com


def com_force_balance(com: np.ndarray, fps: float, mass: float, gravity: np.ndarray, touching: np.ndarray, mu: float) -> np.ndarray:
    """``(T,)`` the force balance of the centre of mass, in body weights, free of any velocity scheme.

    The total external force on a body is ``m c''`` whatever its joints do, so the floor must
    supply ``F = m (c'' - g)``; ``c''`` here is the central second difference of the CoM positions
    ``com (T, 3)`` (one-sided copies at the ends), exact for a parabola (a flight) and otherwise the
    triangle-weighted mean of ``c''`` over two frames. Contact forces at any points form the
    friction pyramid's cone (a sum of cone forces is one), so frame ``t``'s residual is the distance
    of ``F`` from that cone where ``touching[t]`` (some point within the margin), else ``|F|``.

    Why it exists beside the generalised-coordinate check: the root rows of ``mj_inverse`` on
    finite-difference velocities are exact only as the frame rate grows, and a trajectory optimised
    against that very scheme can satisfy it while its CoM does not move as any force allows
    (session 17: the DeepMimic jump's optimum at 30 Hz, 1e-10 by the scheme and 0.19 body weights on
    average by this balance; the face-down get-up's 0.57).
    """
    c = np.asarray(com, float)
    T = c.shape[0]
    acc = np.zeros_like(c)
    if T >= 3:
        acc[1:-1] = (c[2:] - 2.0 * c[1:-1] + c[:-2]) * float(fps) ** 2
        acc[0], acc[-1] = acc[1], acc[-2]
    scale = float(mass) * float(np.linalg.norm(gravity))
    need = float(mass) * (acc - np.asarray(gravity, float)[None, :]) / scale  # (T, 3) body weights
    basis = _pyramid(float(mu)).T  # (3, 4)
    out = np.linalg.norm(need, axis=1)
    for t in np.flatnonzero(np.asarray(touching, bool)):
        _, out[t] = nnls(basis, need[t])
    return out


def angular_momentum(model: mujoco.MjModel, qpos: np.ndarray, fps: float) -> tuple[np.ndarray, np.ndarray]:
    """``(T - 1, 3)`` angular momentum about the centre of mass over each step ``t -> t + 1`` (world,
    kg m^2/s) and the ``(T, 3)`` CoM, from the positions alone (no velocity scheme).

    The step's momentum is ``fps * sum_i m_i r_i(t) x r_i(t + 1)`` over the mass elements, ``r``
    relative to the CoM at that frame (the chord ``(r(t) + r(t + 1)) / 2 x (r(t + 1) - r(t)) fps``).
    For the bodies of the root's subtree (mass ``m_b``, CoM ``x_b``, inertial frame ``R_b``,
    principal inertia ``D_b``) this is ``m_b a_b x b_b`` with ``a_b = x_b(t) - c(t)``,
    ``b_b = x_b(t + 1) - c(t + 1)``, plus each body's own ``vee(E S - S E^T)`` with
    ``E = R_b(t + 1) R_b(t)^T`` and ``S = tr(D_b) / 2 - R_b(t) D_b R_b(t)^T`` its second moment.
    A rigid motion turning by ``E`` per step turns the momentum by ``E``: it is constant exactly
    when the turn is about a principal axis (a free spin), whatever the frame rate; its
    magnitude is then ``I sin(theta) fps`` for the step's angle ``theta``.
    """
    q = check_qpos(model, qpos, fps)
    jnt = _root_joint(model)
    root = int(model.jnt_bodyid[jnt])
    bodies = np.array([b for b in range(model.nbody) if int(model.body_rootid[b]) == root and model.body_mass[b] > 0])
    mass = np.asarray(model.body_mass[bodies], float)
    D = np.asarray(model.body_inertia[bodies], float)
    d = mujoco.MjData(model)
    T = q.shape[0]
    X = np.empty((T, len(bodies), 3))
    R = np.empty((T, len(bodies), 3, 3))
    for t in range(T):
        d.qpos[:] = q[t]
        mujoco.mj_kinematics(model, d)
        X[t] = d.xipos[bodies]
        R[t] = d.ximat[bodies].reshape(-1, 3, 3)
    c = np.einsum("b,tbi->ti", mass, X) / mass.sum()
    r = X - c[:, None]
    orbital = np.einsum("b,tbi->ti", mass, np.cross(r[:-1], r[1:]))
    E = np.einsum("tbij,tbkj->tbik", R[1:], R[:-1])  # R(t + 1) R(t)^T
    S = 0.5 * D.sum(axis=1)[None, :, None, None] * np.eye(3) - np.einsum("tbij,bj,tbkj->tbik", R[:-1], D, R[:-1])
    M = E @ S - S @ np.swapaxes(E, -1, -2)
    spin = np.stack([M[..., 2, 1], M[..., 0, 2], M[..., 1, 0]], axis=-1).sum(axis=1)
    return (orbital + spin) * float(fps), c


def centroidal_wrench(model: mujoco.MjModel, qpos: np.ndarray, fps: float) -> tuple[np.ndarray, np.ndarray]:
    """``(T, 6)`` the wrench the environment must supply, from the centroidal momentum alone, and the
    ``(T, 3)`` CoM: ``[m (c'' - g); L']`` with ``c''`` the central second difference of the CoM and
    ``L'`` the difference of :func:`angular_momentum` over the two half steps around ``t``
    (torque about the CoM, world); the ends copy their neighbours' (``T >= 3``).

    The total external force is ``m c''`` and the external torque about the CoM is ``dL/dt``
    whatever the joints do: the floating-base wrench of :func:`required_wrench` without its
    velocity scheme, exact for a flight's parabola and for uniform turns at any frame rate.
    """
    q = check_qpos(model, qpos, fps)
    L, c = angular_momentum(model, q, fps)
    jnt = _root_joint(model)
    m = float(model.body_subtreemass[int(model.jnt_bodyid[jnt])])
    T = q.shape[0]
    W = np.zeros((T, 6))
    f = float(fps)
    W[1:-1, :3] = m * (c[2:] - 2.0 * c[1:-1] + c[:-2]) * f * f
    W[1:-1, 3:] = (L[1:] - L[:-1]) * f
    W[0], W[-1] = W[1], W[-2]
    W[:, :3] -= m * np.asarray(model.opt.gravity, float)[None, :]
    return W, c


def _candidates(model: mujoco.MjModel, qpos: np.ndarray, geoms: np.ndarray) -> np.ndarray:
    """``(T, K, 3)`` world contact candidates of ``geoms`` per frame (:func:`geom_support_frames`,
    in geom order; unused slots at ``z = +inf``)."""
    kin = kinematics(model, qpos)
    out = [
        kin.geom_xpos[:, g, None, :] + np.einsum("tij,tkj->tki", kin.geom_xmat[:, g], geom_support_frames(model, int(g), kin.geom_xmat[:, g]))
        for g in geoms
    ]
    return np.concatenate(out, axis=1) if out else np.zeros((qpos.shape[0], 0, 3))


def _pyramid(mu: float) -> np.ndarray:
    b = np.array([[mu, 0.0, 1.0], [-mu, 0.0, 1.0], [0.0, mu, 1.0], [0.0, -mu, 1.0]])
    return b / np.sqrt(1.0 + mu * mu)


def _explain(W: np.ndarray, com: np.ndarray, cand: np.ndarray, near: np.ndarray, mu: float, scale: float) -> np.ndarray:
    """``(T, 6)`` the closest wrench to ``W (T, 6)`` (force; torque about ``com (T, 3)``) that
    friction-pyramid forces at the ground projections of the candidates ``cand[t, near[t]]`` make
    (``nnls`` in body weights, module docstring)."""
    basis = _pyramid(mu)  # (4, 3)
    T = W.shape[0]
    explained = np.zeros((T, 6))
    for t in range(T):
        p = cand[t, near[t]]
        if not len(p):
            continue
        lever = p - com[t]  # (P, 3); the floor pushes at the floor: z = 0
        lever[:, 2] = -com[t, 2]
        A = np.empty((len(p), 4, 6))
        A[:, :, :3] = basis
        # torques lever x basis_k, written out (np.cross per frame was a third of this function)
        lx, ly, lz = lever[:, 0, None], lever[:, 1, None], lever[:, 2, None]
        bx, by, bz = basis[:, 0], basis[:, 1], basis[:, 2]
        A[:, :, 3] = ly * bz - lz * by
        A[:, :, 4] = lz * bx - lx * bz
        A[:, :, 5] = lx * by - ly * bx
        A = A.reshape(-1, 6).T  # (6, 4P)
        lam, _ = nnls(A, W[t] / scale, maxiter=50 * A.shape[1])
        explained[t] = (A @ lam) * scale
    return explained


def contact_feasibility(
    model: mujoco.MjModel,
    qpos: np.ndarray,
    fps: float,
    mu: float = 1.0,
    contact_margin: float = 0.02,
    *,
    total_mass: float | None = None,
    velocity: str = "central",
) -> FeasibilityResult:
    """How much of the wrench a motion needs can floor contacts not supply (module docstring).

    Args:
        model: floating-base humanoid (first free joint is the root), floor plane at ``z = 0``.
        qpos: ``(T, nq)`` trajectory, ``T >= 3``.
        fps: rate of ``qpos``.
        mu: friction coefficient of the 4-sided pyramid.
        contact_margin: points at most this high (m) are contact candidates.
        total_mass: normalising mass (kg); default the mass of the root's subtree.
        velocity: ``"central"`` or ``"backward"`` (:func:`finite_differences`; backward for a
            simulation sampled at its own step).
    """
    if not (np.isfinite(mu) and mu >= 0):
        raise InputError(None, f"friction coefficient must be >= 0, got {mu}")
    if not (np.isfinite(contact_margin) and contact_margin >= 0):
        raise InputError(None, f"contact margin must be >= 0, got {contact_margin}")
    q = check_qpos(model, qpos, fps)
    W, com = required_wrench(model, q, fps, velocity)
    jnt = _root_joint(model)
    mass = float(model.body_subtreemass[int(model.jnt_bodyid[jnt])]) if total_mass is None else float(total_mass)
    g = float(np.linalg.norm(model.opt.gravity)) or 9.81
    if not mass > 0:
        raise InputError(None, f"total mass must be positive, got {mass}")
    scale = mass * g

    geoms = collision_geoms(model)
    cand = _candidates(model, q, geoms)  # (T, K, 3)
    near = cand[..., 2] <= contact_margin
    ncand = near.sum(axis=1).astype(np.int64)
    explained = _explain(W, com, cand, near, float(mu), scale)
    res = W - explained
    Wc, _ = centroidal_wrench(model, q, fps)
    res_c = Wc - _explain(Wc, com, cand, near, float(mu), scale)
    fpf = np.linalg.norm(res[:, :3], axis=1) / scale
    tpf = np.linalg.norm(res[:, 3:], axis=1) / scale  # per (m g * 1 m)
    fcom = np.linalg.norm(res_c[:, :3], axis=1) / scale
    tcom = np.linalg.norm(res_c[:, 3:], axis=1) / scale
    return FeasibilityResult(
        unexplained_force=float(fpf.mean()),
        unexplained_force_p95=float(np.percentile(fpf, 95)),
        unexplained_torque=float(tpf.mean()),
        unexplained_force_com=float(fcom.mean()),
        unexplained_force_com_p95=float(np.percentile(fcom, 95)),
        unexplained_torque_com=float(tcom.mean()),
        force_per_frame=fpf,
        torque_per_frame=tpf,
        force_com_per_frame=fcom,
        torque_com_per_frame=tcom,
        required=W,
        required_com=Wc,
        explained=explained,
        num_candidates=ncand,
        com=com,
        total_mass=mass,
        gravity=g,
    )
