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

Balance feedback (``balance > 0``; residual-free, off by default): two terms added to ``tau``.

1. Stance-leg wrench (virtual model / Jacobian transpose). The root PD of the residual variant
   (gains from the same rule at ``balance_freq``, times ``balance``, times the per-axis weights
   ``balance_weights = (horizontal force, vertical force, torque)``; no feed-forward rows) gives
   a wrench ``F`` (world, at the root's origin ``x_r``), ``T`` (world) that is never applied on
   the root: every rotational dof ``j`` on the chain from a stance contact body up to the root
   adds ``-w_k * cdof_rot_j . ((x_r - a_j) x F + T)`` (``a_j``: the dof's joint anchor; MuJoCo's
   joint torque acts on the child, so the root side gets the opposite), i.e. the stance legs push
   the root with ``(F, T)`` (checked by virtual work in tests/test_pd_balance.py). For the hip
   this is SIMBICON's stance-hip torso correction (the hip carries minus the root torque).
   ``w_k = 1 / (schedule bodies on the floor at step k)``; with none down the term is dropped.
2. Swing-foot placement (SIMBICON's ``c_d d + c_v v``): while some schedule body is in stance,
   the hip dofs (the root's child joints) of the chains whose contact body is in the air get
   ``Kp_j * cdof_rot_j . ((e x z) / L)`` with ``e = balance_cd (x_r - x_ref) + balance_cv (v_r -
   v_ref)`` horizontal (root position / velocity error, world) and ``L`` the hip-to-contact-body
   distance at the first reference frame: the hip target turns so that the foot moves by ``e``.

Contact state comes from the schedule (reference); kinematics (``xanchor``, ``cdof``) of the
current state from ``mj_step1`` (ctrl is set between ``mj_step1`` and ``mj_step2``, together
``mj_step``). The Warp backend evaluates the same formulas after ``mujoco_warp.step1``. Actuator
clipping applies to the sum. Measured (docs/warp.md): it delays the falls of residual-free PD on
walks (10 s procedural walk: 1.36 s -> 2.7 s) but does not make it track them.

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

__all__ = ["track_pd", "pd_gains", "feedforward", "FeedForward", "pyramid", "BalanceTables", "balance_tables", "balance_gains", "balance_torque"]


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


@dataclass(frozen=True, eq=False)
class BalanceTables:
    """Static tables of the balance feedback (module docstring).

    Attributes:
        bits: ``(nv,)`` int: bit ``c`` set where the dof is on the chain from schedule body ``c``
            up to the root (the root's own dofs excluded).
        hip_inv_len: ``(nv,)`` ``1 / L`` on the hip dofs (the root's child joints on a chain; ``L``
            the hip-anchor-to-contact-body distance at ``qpos``), 0 elsewhere.
        weight: ``(N,)`` ``1 / (schedule bodies on the floor at the step)``, 0 where none is.
        sched_bits: ``(N,)`` int: bit ``c`` set where schedule body ``c`` is on the floor.
    """

    bits: np.ndarray
    hip_inv_len: np.ndarray
    weight: np.ndarray
    sched_bits: np.ndarray


def balance_tables(
    model: mujoco.MjModel, layout: ModelLayout, schedule: ContactSchedule, qpos: np.ndarray
) -> BalanceTables:
    """:class:`BalanceTables` of a model and contact schedule (leg lengths at ``qpos``)."""
    d = mujoco.MjData(model)
    d.qpos[:] = qpos
    mujoco.mj_kinematics(model, d)
    bits = np.zeros(model.nv, np.int64)
    inv_len = np.zeros(model.nv)
    rd = set(int(j) for j in layout.root_dofs)
    for c, b in enumerate(schedule.body_ids):
        on = _support_chain(model, [int(b)], layout.root_body)
        on[layout.root_dofs] = False
        bits[on] |= 1 << c
        for j in np.nonzero(on)[0]:
            if int(model.body_parentid[model.dof_bodyid[j]]) == layout.root_body and int(j) not in rd:
                L = float(np.linalg.norm(d.xanchor[model.dof_jntid[j]] - d.xpos[int(b)]))
                inv_len[j] = 1.0 / max(L, 1e-3)
    steps = np.asarray(schedule.steps, bool).reshape(len(schedule.steps), -1)
    n = steps.sum(axis=1)
    weight = np.where(n > 0, 1.0 / np.maximum(n, 1), 0.0)
    sb = (steps.astype(np.int64) << np.arange(steps.shape[1])).sum(axis=1) if steps.shape[1] else np.zeros(len(steps), np.int64)
    return BalanceTables(bits=bits, hip_inv_len=inv_len, weight=weight, sched_bits=sb)


class _BalanceMap:
    """The balance torques of :class:`BalanceTables` for one model (the CPU loop's kernel)."""

    def __init__(self, model: mujoco.MjModel, layout: ModelLayout, tables: BalanceTables, kp: np.ndarray) -> None:
        self.dofs = np.nonzero(tables.bits)[0]
        self.jnt = model.dof_jntid[self.dofs]
        self.bits = tables.bits[self.dofs]
        self.hip = np.nonzero(tables.hip_inv_len)[0]
        self.hbits = tables.bits[self.hip]
        self.hkp = kp[self.hip] * tables.hip_inv_len[self.hip]
        self.sched, self.weight = tables.sched_bits, tables.weight
        self.rq = layout.root_qpos
        self.rot = np.zeros(2)

    def add(self, tau: np.ndarray, i: int, data: mujoco.MjData, F: np.ndarray, T: np.ndarray, e: np.ndarray) -> None:
        """``tau (nv,) +=`` the balance torques at step ``i`` for root wrench ``F``, ``T`` (world)
        and foot-placement vector ``e`` (world, horizontal); kinematics of ``data`` current."""
        sb = int(self.sched[i])
        if not sb:
            return
        act = (self.bits & sb) != 0
        dd = self.dofs[act]
        mom = _cross(data.qpos[self.rq[:3]] - data.xanchor[self.jnt[act]], F) + T
        tau[dd] -= self.weight[i] * np.einsum("ij,ij->i", data.cdof[dd, :3], mom)
        hs = (self.hbits & ~sb) != 0
        if hs.any():
            # swing-foot placement: hip target turned by (e x z) / L
            self.rot[0], self.rot[1] = e[1], -e[0]
            hd = self.hip[hs]
            tau[hd] += self.hkp[hs] * (data.cdof[hd, :2] @ self.rot)


def balance_torque(
    model: mujoco.MjModel,
    layout: ModelLayout,
    data: mujoco.MjData,
    tables: BalanceTables,
    kp: np.ndarray,
    step: int,
    F: np.ndarray,
    T: np.ndarray,
    e: np.ndarray,
) -> np.ndarray:
    """``(nv,)`` balance torques of the module docstring at ``step`` for the root wrench ``F``,
    ``T`` (world) and the swing-foot vector ``e`` (world); ``data``'s kinematics must be current."""
    tau = np.zeros(model.nv)
    _BalanceMap(model, layout, tables, kp).add(tau, step, data, np.asarray(F, float), np.asarray(T, float), np.asarray(e, float))
    return tau


def balance_gains(
    model: mujoco.MjModel,
    layout: ModelLayout,
    qpos: np.ndarray,
    *,
    balance: float,
    balance_freq: float,
    balance_weights: Sequence[float],
    zeta: float,
) -> tuple[np.ndarray, np.ndarray]:
    """``(Kp (6,), Kd (6,))`` of the balance wrench on the root dofs (module docstring)."""
    kpb, kdb = pd_gains(model, layout, qpos, freq=balance_freq, zeta=zeta)
    wh, wz, wa = (float(x) for x in balance_weights)
    w = float(balance) * np.array([wh, wh, wz, wa, wa, wa])
    rd = layout.root_dofs
    return w * kpb[rd], w * kdb[rd]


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
    balance: float = 0.0,
    balance_freq: float = 2.0,
    balance_weights: Sequence[float] = (0.2, 0.0, 0.5),
    balance_cd: float = 0.0,
    balance_cv: float = 0.2,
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
        balance: gain factor of the balance feedback through the stance legs (module
            docstring); 0 switches it off. Ignored with ``residual`` (the root is driven directly).
        balance_freq: gain rule frequency of the balance wrench (root PD), Hz.
        balance_weights: ``(horizontal force, vertical force, torque)`` weights of that wrench.
        balance_cd, balance_cv: swing-foot placement per metre of root position error and per
            m/s of root velocity error (metres of foot displacement).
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
    bal = float(balance) > 0.0 and not residual
    if bal:
        # root PD of the balance wrench (realized by the stance legs, never applied on the root)
        kp[rd], kd[rd] = balance_gains(
            model, lay, reference.qpos[0], balance=balance, balance_freq=balance_freq,
            balance_weights=balance_weights, zeta=zeta,
        )
        bmap = _BalanceMap(model, lay, balance_tables(model, lay, sched, reference.qpos[0]), kp)
        cdp, cvp = float(balance_cd), float(balance_cv)
        rq = lay.root_qpos
        Rr = np.zeros(9)
        Fw = np.zeros(3)
        Tw = np.zeros(3)
        ev = np.zeros(3)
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
    rec_c = run.torques
    rootf = np.zeros((N, 6)) if residual else None
    run.monitor.start(d)
    diff = mujoco.mj_differentiatePos
    step = mujoco.mj_step
    store = run.store_contacts
    begin = run.begin_step
    rec_contacts = run.record_contacts
    t_loop = time.perf_counter()
    for i in range(N):
        if begin(i, stop_on_failure):
            break
        if bal:
            mujoco.mj_step1(m, d)  # kinematics of state i for the balance map (mj_step2 below)
        diff(m, dq, 1.0, qpos, qref[i])
        np.subtract(vref[i], qvel, out=dv)
        dv *= kd
        dq *= kp
        dq += dv
        dq += tau_ff[i]
        if bal:
            # root wrench (F world, T root-local) -> stance-chain joint torques
            Fw[:] = dq[r0 : r0 + 3]
            mujoco.mju_quat2Mat(Rr, qpos[rq[3] : rq[3] + 4])
            np.dot(Rr.reshape(3, 3), dq[r0 + 3 : r1], out=Tw)
            dq[r0:r1] = 0.0
            for k in range(2):
                ev[k] = cdp * (qpos[rq[k]] - qref[i, rq[k]]) + cvp * (qvel[r0 + k] - vref[i, r0 + k])
            bmap.add(dq, i, d, Fw, Tw, ev)
        np.dot(P, dq, out=cbuf)
        np.maximum(cbuf, clo, out=cbuf)  # two ufuncs: cheaper than np.clip's Python wrapper
        np.minimum(cbuf, chi, out=ctrl)
        rec_c[i] = ctrl
        if residual:
            qfrc_applied[r0:r1] = dq[r0:r1]
            rootf[i] = dq[r0:r1]
        if bal:
            mujoco.mj_step2(m, d)
        else:
            step(m, d)
        if rec_contacts:
            store(i)
    t_loop = time.perf_counter() - t_loop
    n = run.n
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
        run.fail_step,
        run.reason,
        residual_force_max=rfm,
        residual_torque_max=rtm,
        wall_s=wall,
        info=info,
    )
