"""PD tracking with contact-aware inverse-dynamics feed-forward (optionally with root residuals).

Control law per simulation step ``i`` (joint space, ``nv`` rows; the actuators get
``force = force_to_dof @ tau`` clipped to their limits, ``ctrl = force / gain``)::

    tau = tau_ff[i] + Kp * dq_err + Kd * (qvel_ref[i] - qvel)
    dq_err = mj_differentiatePos(qpos, qpos_ref[i])       # quaternion-correct

Feed-forward: ``mj_inverse`` on the reference state ``(qpos_ref, qvel_ref, qacc_ref)`` with
constraints disabled gives the generalized force ``qfrc_inv`` the motion needs. Its root rows
cannot be actuated; the floor must provide them. So contact forces ``f >= 0`` (friction-pyramid
coefficients at the support points of the bodies the schedule puts on the floor) are fitted by
non-negative least squares to the root rows, ``min |(Jc^T f)_root - qfrc_inv_root|^2 + eps|f|^2``,
and ``tau_ff = qfrc_inv - Jc^T f``: its joint rows are what the joints must add to the contact
forces (legs push against the floor), its root rows the residual wrench contacts cannot give
(zero for a feasible reference). Computed every ``ff_every`` steps (default: once per reference
frame, between 5 and 25 steps; the reference's accelerations are linear between frames anyway)
and interpolated; consecutive identical reference states (held poses) reuse the last result.

Gains (per dof, from the joint-space inertia ``M`` at the first reference frame, armature
included): ``Kp = (2 pi freq)^2 * I`` (``freq`` = 12 Hz) where ``I = M_jj`` (the inertia the
joint swings with everything else locked), except on the support chains (joints between a
contact body and the root), where ``I = max(M_jj, (support_freq / freq)^2 I_prox)`` with
``I_prox`` the inertia of the rest of the body about the joint axis, at ``support_freq`` = 1.5 Hz:
a planted ankle carries the whole body and needs a stiffness above its gravity stiffness
``m g h`` to stand. ``Kd = 2 zeta sqrt(Kp * M_eff)``. Both are capped for explicit stability at
``dt`` with the smallest inertia the dof can see, ``M_eff = 1 / (M^-1)_jj`` (all other dofs free):
``Kp <= 0.25 M_eff / dt^2``, ``Kd <= 0.5 M_eff / dt`` (the controller is explicit; MuJoCo
integrates only passive damping implicitly). Using ``M_jj`` for the caps made the root PD of the
residual variant blow up within 10 steps.

``residual=True`` (baseline "residual force control"): the root rows of ``tau`` (feed-forward
residual plus a root PD with gains from the same rule and the root's own inertia) are applied as
a generalized force on the free joint (``qfrc_applied``); their maximum force and torque norms
are reported. Without residuals the root is never actuated.

The per-step loop is allocation-free: preallocated buffers, ``out=`` numpy ops and MuJoCo C
functions (``mj_differentiatePos``, ``mj_step``).
"""

from __future__ import annotations

import copy
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import mujoco
import numpy as np
from scipy.optimize import nnls

from .base import ModelLayout, TrackResult, _Run
from .contacts import ContactSchedule, support_geometry, support_points
from .failure import FailureCriteria
from .reference import Reference

__all__ = ["track_pd", "pd_gains", "feedforward", "FeedForward", "pyramid"]


def pyramid(mu: float) -> np.ndarray:
    """``(3, 4)`` friction-pyramid generators (columns) for a floor with normal +z: ``f = G @ beta``,
    ``beta >= 0`` keeps ``f`` inside the cone ``|f_xy| <= mu f_z`` (inner, 4-sided)."""
    return np.array([[mu, -mu, 0.0, 0.0], [0.0, 0.0, mu, -mu], [1.0, 1.0, 1.0, 1.0]])


def floor_friction(model: mujoco.MjModel, body_ids: Sequence[int]) -> float:
    """Sliding friction MuJoCo uses between the contact bodies and the floor (max of the pair, min over bodies)."""
    floor = [g for g in range(model.ngeom) if model.body_weldid[model.geom_bodyid[g]] == 0]
    fmax = max((model.geom_friction[g, 0] for g in floor), default=1.0)
    bodies = set(int(b) for b in body_ids)
    mine = [model.geom_friction[g, 0] for g in range(model.ngeom) if int(model.geom_bodyid[g]) in bodies]
    return float(min((max(f, fmax) for f in mine), default=fmax))


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product of ``(n, 3)`` arrays (np.cross is slow for small arrays)."""
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    out[..., 0] = a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1]
    out[..., 1] = a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2]
    out[..., 2] = a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
    return out


def _support_chain(model: mujoco.MjModel, body_ids: Sequence[int], root_body: int) -> np.ndarray:
    """``(nv,)`` bool: dofs of joints on the path from a contact body up to the root body."""
    on = np.zeros(model.nv, bool)
    for b in body_ids:
        p = int(b)
        while p > 0 and p != root_body:
            for j in range(model.body_jntadr[p], model.body_jntadr[p] + model.body_jntnum[p]):
                jt = int(model.jnt_type[j])
                n = 3 if jt == mujoco.mjtJoint.mjJNT_BALL else 6 if jt == mujoco.mjtJoint.mjJNT_FREE else 1
                on[model.jnt_dofadr[j] : model.jnt_dofadr[j] + n] = True
            p = int(model.body_parentid[p])
    return on


def pd_gains(
    model: mujoco.MjModel,
    layout: ModelLayout,
    qpos: np.ndarray,
    *,
    freq: float = 12.0,
    zeta: float = 1.0,
    support_bodies: Sequence[int] = (),
    support_freq: float = 1.5,
) -> tuple[np.ndarray, np.ndarray]:
    """Per-dof ``(Kp (nv,), Kd (nv,))`` at configuration ``qpos`` (rule in the module docstring)."""
    d = mujoco.MjData(model)
    d.qpos[:] = qpos
    mujoco.mj_forward(model, d)
    M = np.zeros((model.nv, model.nv))
    mujoco.mj_fullM(model, d, M)
    Mjj = np.diag(M).copy()
    I = Mjj.copy()
    chain = _support_chain(model, support_bodies, layout.root_body)
    w_sup = (2 * np.pi * support_freq) ** 2
    w = (2 * np.pi * freq) ** 2
    kp = w * I
    if chain.any():
        # inertia of everything NOT below the dof, about the dof's axis through its anchor
        body_of_dof = model.dof_bodyid
        sub = np.zeros((model.nbody, model.nbody), bool)  # sub[a, b]: b in subtree of a
        for b in range(model.nbody):
            p = b
            while True:
                sub[p, b] = True
                if p == 0:
                    break
                p = int(model.body_parentid[p])
        for j in np.nonzero(chain)[0]:
            axis = d.cdof[j, :3]
            if np.linalg.norm(axis) < 1e-9:
                continue
            axis = axis / np.linalg.norm(axis)
            anchor = d.xanchor[model.dof_jntid[j]]
            tot = 0.0
            for b in range(1, model.nbody):
                if sub[body_of_dof[j], b]:
                    continue
                R = d.ximat[b].reshape(3, 3)
                Ib = R @ np.diag(model.body_inertia[b]) @ R.T
                r = d.xipos[b] - anchor
                rp = r - (r @ axis) * axis
                tot += axis @ Ib @ axis + model.body_mass[b] * (rp @ rp)
            kp[j] = max(kp[j], w_sup * tot)
    dt = model.opt.timestep
    # explicit-stability caps with the *smallest* inertia the dof can see (all other dofs free)
    Meff = 1.0 / np.diag(np.linalg.inv(M))
    kp = np.minimum(kp, 0.25 * Meff / dt**2)
    kd = np.minimum(2.0 * zeta * np.sqrt(kp * Meff), 0.5 * Meff / dt)
    return kp, kd


@dataclass(frozen=True, eq=False)
class FeedForward:
    """Contact-aware inverse dynamics of a reference.

    Attributes:
        tau: ``(N, nv)`` generalized force the controller should add (joint rows: joint torques;
            root rows: residual wrench the contacts could not supply).
        contact: ``(N, nv)`` generalized force of the fitted contact forces ``Jc^T f``.
        steps: ``(K,)`` steps where it was computed (the rest is interpolated).
    """

    tau: np.ndarray
    contact: np.ndarray
    steps: np.ndarray


def feedforward(
    model: mujoco.MjModel,
    layout: ModelLayout,
    reference: Reference,
    schedule: ContactSchedule,
    *,
    every: int | None = None,
    tol: float = 0.01,
    eps: float = 1e-6,
) -> FeedForward:
    """Feed-forward of the PD tracker (see module docstring); ``tol``: support points within this
    height above the lowest candidate of their body carry force."""
    mi = copy.deepcopy(model)
    mi.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONSTRAINT)
    di = mujoco.MjData(mi)
    N = reference.num_steps
    if every is None:
        every = int(np.clip(round(1.0 / (reference.fps * reference.dt)), 5, 25))
    steps = np.unique(np.r_[np.arange(0, N, max(1, int(every))), N - 1])
    geo = support_geometry(model, schedule.body_ids)
    G = pyramid(0.8 * floor_friction(model, schedule.body_ids))
    nv = model.nv
    rd = layout.root_dofs
    rj = layout.root_joint
    # r x g_k = -[g_k]x r: one 3x3 matrix per pyramid generator
    rxg = np.stack([-_skew(g) for g in G.T])
    tauK = np.zeros((len(steps), nv))
    conK = np.zeros((len(steps), nv))
    gen = np.zeros(nv)
    prev = None
    for n, k in enumerate(steps):
        if prev is not None and (
            np.array_equal(reference.qpos[k], reference.qpos[prev])
            and np.array_equal(reference.qvel[k], reference.qvel[prev])
            and np.array_equal(reference.qacc[k], reference.qacc[prev])
            and np.array_equal(schedule.steps[k], schedule.steps[prev])
        ):
            tauK[n] = tauK[n - 1]
            conK[n] = conK[n - 1]
            continue
        prev = k
        di.qpos[:] = reference.qpos[k]
        di.qvel[:] = reference.qvel[k]
        di.qacc[:] = reference.qacc[k]
        mujoco.mj_inverse(mi, di)
        q = di.qfrc_inverse
        pts, bods, _ = support_points(mi, di, geo, schedule.steps[k], tol, relative=True, hull=True)
        gen[:] = 0.0
        if len(pts):
            P = len(pts)
            # Root rows of Jc^T G for unit pyramid coefficients, in closed form: a force f at p
            # gives f on the (world-frame) translation dofs and R_root^T ((p - anchor) x f) on the
            # (local-frame) rotation dofs.
            r = pts - di.xanchor[rj]
            ang = np.einsum("kij,pj->pki", rxg, r) @ di.xmat[layout.root_body].reshape(3, 3)  # (P, 4, 3)
            A = np.empty((6, 4 * P))
            A[:3] = np.tile(G, P)
            A[3:] = ang.reshape(4 * P, 3).T
            # NNLS with a small ridge (relative to A^T A, whose entries are O(1) for the force rows)
            # so that the split among the points is unique
            Aaug = np.vstack([A, np.sqrt(eps) * np.eye(4 * P)])
            beta, _ = nnls(Aaug, np.r_[q[rd], np.zeros(4 * P)])
            f = (G @ beta.reshape(P, 4).T).T  # (P, 3) world forces
            for b in np.unique(bods):
                sel = bods == b
                F = f[sel].sum(axis=0)
                tq = _cross(pts[sel] - di.xpos[b], f[sel]).sum(axis=0)
                mujoco.mj_applyFT(mi, di, F, tq, di.xpos[b].copy(), int(b), gen)
        tauK[n] = q - gen
        conK[n] = gen
    idx = np.arange(N)
    tau = np.empty((N, nv))
    con = np.empty((N, nv))
    for c in range(nv):
        tau[:, c] = np.interp(idx, steps, tauK[:, c])
        con[:, c] = np.interp(idx, steps, conK[:, c])
    return FeedForward(tau, con, steps)


def track_pd(
    model: mujoco.MjModel,
    reference: Reference,
    *,
    residual: bool = False,
    freq: float = 12.0,
    zeta: float = 1.0,
    support_freq: float = 1.5,
    root_freq: float = 2.0,
    ff_every: int | None = None,
    contact_bodies: Sequence[str] | None = None,
    schedule: ContactSchedule | None = None,
    criteria: FailureCriteria | None = None,
    init_qpos: np.ndarray | None = None,
    init_qvel: np.ndarray | None = None,
    stop_on_failure: bool = True,
    record_contacts: bool = True,
    seed: int = 0,
) -> TrackResult:
    """PD tracking (module docstring). ``seed`` is accepted for the common interface; the
    method is deterministic.

    Args:
        residual: apply (and report) a root wrench: feed-forward residual + root PD at ``root_freq``.
        freq, zeta, support_freq: gain rule (module docstring).
        ff_every: feed-forward computed every this many steps (default: once per reference
            frame), interpolated between.
        contact_bodies / schedule: the contact schedule (default: feet, thresholds of
            :mod:`physproj.trackers.contacts`).
        criteria: failure thresholds; ``stop_on_failure=False`` runs to the end and reports the first.
        init_qpos, init_qvel: start state (default: the reference's first state).
        record_contacts: record contact forces per step (``mj_rnePostConstraint``; 10-30% of the loop).
    """
    del seed
    t_start = time.perf_counter()
    run = _Run(
        model, reference, contact_bodies=contact_bodies, schedule=schedule, criteria=criteria,
        init_qpos=init_qpos, init_qvel=init_qvel, record_contacts=record_contacts,
    )
    lay = run.layout
    sched = run.schedule
    kp, kd = pd_gains(
        model, lay, reference.qpos[0], freq=freq, zeta=zeta, support_bodies=sched.body_ids,
        support_freq=support_freq,
    )
    rd = lay.root_dofs
    r0, r1 = int(rd[0]), int(rd[-1]) + 1
    if residual:
        # root PD: same rule on the root dofs at root_freq (2 Hz: stiffer root gains fight the
        # legs through the floor contact and oscillate)
        kpr, kdr = pd_gains(model, lay, reference.qpos[0], freq=root_freq, zeta=zeta)
        kp[rd] = kpr[rd]
        kd[rd] = kdr[rd]
    else:
        kp[rd] = 0.0
        kd[rd] = 0.0
    ff = feedforward(model, lay, reference, sched, every=ff_every)
    tau_ff = ff.tau
    if not residual:
        tau_ff = tau_ff.copy()
        tau_ff[:, rd] = 0.0
    t_setup = time.perf_counter() - t_start

    # ---------------- the lean loop
    m, d = model, run.data
    N = run.N
    qref, vref = reference.qpos, reference.qvel
    P = lay.force_to_dof * lay.ctrl_per_force[:, None]  # joint-space force -> ctrl
    clo = np.minimum(lay.force_lo * lay.ctrl_per_force, lay.force_hi * lay.ctrl_per_force)
    chi = np.maximum(lay.force_lo * lay.ctrl_per_force, lay.force_hi * lay.ctrl_per_force)
    qpos, qvel, ctrl, qfrc_applied = d.qpos, d.qvel, d.ctrl, d.qfrc_applied
    dq = np.zeros(m.nv)
    dv = np.zeros(m.nv)
    cbuf = np.zeros(m.nu)
    rec_q, rec_v, rec_c = run.qpos, run.qvel, run.torques
    rootf = np.zeros((N, 6)) if residual else None
    monitor = run.monitor
    monitor.start(d)
    every = run.check_every
    diff = mujoco.mj_differentiatePos
    step = mujoco.mj_step
    store = run.store_contacts
    rec_contacts = run.record_contacts
    fail_step, reason = None, None
    n = N
    t_loop = time.perf_counter()
    for i in range(N):
        rec_q[i] = qpos
        rec_v[i] = qvel
        if i % every == 0:
            r = monitor.check(d, i)
            if r is not None and reason is None:
                fail_step, reason = i, r
                if stop_on_failure:
                    n = i + 1
                    break
        diff(m, dq, 1.0, qpos, qref[i])
        np.subtract(vref[i], qvel, out=dv)
        dv *= kd
        dq *= kp
        dq += dv
        dq += tau_ff[i]
        np.dot(P, dq, out=cbuf)
        np.maximum(cbuf, clo, out=cbuf)  # two ufuncs: cheaper than np.clip's Python wrapper
        np.minimum(cbuf, chi, out=ctrl)
        rec_c[i] = ctrl
        if residual:
            qfrc_applied[r0:r1] = dq[r0:r1]
            rootf[i] = dq[r0:r1]
        step(m, d)
        if rec_contacts:
            store(i)
    t_loop = time.perf_counter() - t_loop
    # ctrl -> actuator force
    run.torques[:n] /= lay.ctrl_per_force
    rfm = rtm = 0.0
    if residual and n:
        rf = rootf[:n]
        rfm = float(np.max(np.linalg.norm(rf[:, :3], axis=1)))
        rtm = float(np.max(np.linalg.norm(rf[:, 3:], axis=1)))
    wall = time.perf_counter() - t_start
    info: dict[str, Any] = {
        "kp": kp,
        "kd": kd,
        "setup_s": t_setup,
        "loop_s": t_loop,
        "steps_per_s": n / t_loop if t_loop > 0 else float("inf"),
        "feedforward_residual_max": float(np.max(np.linalg.norm(ff.tau[:, rd[:3]], axis=1))),
    }
    return run.result(
        "pd+residual" if residual else "pd",
        n,
        fail_step,
        reason,
        residual_force_max=rfm,
        residual_torque_max=rtm,
        wall_s=wall,
        info=info,
    )
