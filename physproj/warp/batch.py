"""Batched PD tracking on MuJoCo Warp: N clips, one world each, stepped together on the device.

The control law is :func:`physproj.trackers.track_pd`'s, evaluated for all worlds at once by
the kernels of :mod:`._kernels` (no Python loop over worlds, none over actuators)::

    tau  = tau_ff[i] + Kp * dq + Kd * (qvel_ref[i] - qvel)     dq = mj_differentiatePos(qpos -> qpos_ref[i])
    ctrl = clip(pinv(moment^T) tau / gain, ctrl limits)        root: no actuator (``pd``) or a
                                                                 generalized force (``pd+residual``)

What is computed on the host (C MuJoCo, float64, once per distinct clip) and uploaded:

* gains: :func:`~physproj.trackers.pd_gains` at the clip's first frame (same rule and options);
* feed-forward: :func:`~physproj.trackers.feedforward` (``mj_inverse`` of the reference with the
  contact forces fitted by NNLS, every ``ff_every`` steps, interpolated), i.e. exactly the CPU
  tracker's ``tau_ff`` (root rows zeroed for ``pd``);
* the monitor's tables: reference body positions at the check steps and the contact schedule
  (:class:`~physproj.trackers.FailureMonitor`).

On the device, per step and for all worlds: the reference row of the world's step is read from the
``(nrow, Tmax, nq)`` / ``(nrow, Tmax, nv)`` tables (clips shorter than ``Tmax`` hold their last
frame; a world stops counting when its clip ends), PD torques are clipped and written to
``Data.ctrl``, then ``mujoco_warp.step1/step2`` advance the batch (``step1 + step2`` = ``step``; the
split lets the monitor read the fresh kinematics of the state it checks). The failure criteria
are FailureMonitor's, on the device: a non-finite state every step; divergence (``|qvel| >
max_qvel``), fall (root height below ``min_height_ratio`` x the reference's), drift, pose error
and forbidden floor contacts every ``check_every`` steps; each world gets a flag and the step. A
world that is done (clip ended, or failed with ``stop_on_failure``) is parked above the floor.

Balance feedback (`balance > 0`, pd only): track_pd's, with the wrench from `_monitor` and the per-dof torques
in `_pd_control` (same formulas; tests/test_warp.py checks them against `trackers.pd.balance_torque`).

Differences from the CPU tracker (deliberate; see docs/warp.md for the measured agreement):
float32 physics (MuJoCo Warp), a non-finite state caught at once rather than at the next check,
the contact rule reads the contacts of the checked state itself (the CPU monitor reads those of
the previous ``mj_step``) and reports the lowest offending body id, MuJoCo's bad-qacc reset does
not exist. ``init_qpos`` / ``init_qvel`` are not supported: every world starts where the CPU tracker
starts without them (the reference's first state, velocity clipped by ``safe_qvel``, root lowered by
``start_clearance``; :func:`_start_state`).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import mujoco
import numpy as np

from physproj.errors import UsageError
from physproj.motion import Motion
from physproj.trackers.base import ModelLayout, TrackResult, check_reference, model_layout
from physproj.trackers.contacts import ContactSchedule, contact_groups, contact_schedule
from physproj.trackers.failure import FailureCriteria, FailureMonitor
from physproj.trackers.pd import balance_gains, balance_tables, feedforward, pd_gains
from physproj.trackers.reference import Reference

from . import _kernels as K
from .qp import DeviceQP, QPOptions, QPTables, qp_tables

__all__ = ["METHODS", "project_batch_warp", "track_batch_warp"]

#: methods of the Warp backend (``qp``: the reduced whole-body QP of :mod:`._qp_kernels`; the MPC
#: tracker is CPU only)
METHODS = ("pd", "pd+residual", "qp")


@dataclass(frozen=True, eq=False)
class _Clip:
    """Host-side setup of one distinct clip (one row of the device tables)."""

    model: mujoco.MjModel
    reference: Reference
    layout: ModelLayout
    schedule: ContactSchedule
    monitor: FailureMonitor
    kp: np.ndarray  # (nv,)
    kd: np.ndarray  # (nv,)
    ff: np.ndarray  # (N, nv)
    act_coef: np.ndarray  # (nu, 3)
    ctrl_lo: np.ndarray  # (nu,)
    ctrl_hi: np.ndarray  # (nu,)
    force_per_ctrl: np.ndarray  # (nu,)
    body_col: np.ndarray  # (nbody,) schedule column or -1
    body_ok: np.ndarray  # (nbody,) 1: may always touch the floor
    agg_col: np.ndarray  # (nbody,) contact-force column, -1 for static bodies
    park_qpos: np.ndarray  # (nq,)
    start_qpos: np.ndarray  # (nq,) the CPU tracker's start state (see _start_state)
    start_qvel: np.ndarray  # (nv,)
    sched_bits: np.ndarray  # (N,) bit k: schedule body k on the floor
    ff_residual_max: float
    setup_s: float
    bal_bits: np.ndarray  # (nv,) balance chains (BalanceTables.bits; zeros without balance)
    bal_hip: np.ndarray  # (nv,) 1 / leg length on the hip dofs
    bal_w: np.ndarray  # (N,) stance weight per step
    qp: QPTables | None = None  # method "qp": the QP's tables (physproj.warp.qp)


def _pd_default(name: str) -> Any:
    """track_pd's default for option ``name`` (the CPU tracker is the reference implementation)."""
    import inspect

    from physproj.trackers.pd import track_pd

    return inspect.signature(track_pd).parameters[name].default


def _start_state(model: mujoco.MjModel, lay: ModelLayout, ref: Reference) -> tuple[np.ndarray, np.ndarray]:
    """``(qpos (nq,), qvel (nv,))``: where the CPU tracker's run starts when no initial state is
    given -- the reference's first state, its velocity clipped by ``safe_qvel``, the root lowered
    by ``start_clearance`` (a start pose hovering just above the floor is put on it)."""
    from physproj.trackers import base as tb

    q = np.array(ref.qpos[0], dtype=float)
    v = tb.safe_qvel(lay, ref.qvel[0])
    d = mujoco.MjData(model)
    d.qpos[:] = q
    # looked up on the module at call time, as trackers.base._Run does
    q[lay.root_qpos[2]] -= tb.start_clearance(model, d)
    return q, v


def _actuator_coefficients(model: mujoco.MjModel, lay: ModelLayout) -> np.ndarray:
    """``(nu, 3)``: each actuator's row of ``pinv(moment^T) / gain`` on its own joint's dofs."""
    P = lay.force_to_dof * lay.ctrl_per_force[:, None]
    coef = np.zeros((model.nu, 3))
    for a in range(model.nu):
        j = int(model.actuator_trnid[a, 0])
        da = int(model.jnt_dofadr[j])
        n = 3 if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_BALL else 1
        coef[a, :n] = P[a, da : da + n]
        rest = P[a].copy()
        rest[da : da + n] = 0.0
        if np.max(np.abs(rest)) > 1e-9 * max(1.0, float(np.max(np.abs(P[a])))):
            name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_ACTUATOR, a) or f"#{a}"
            raise UsageError(
                f"actuator {name}: its force maps onto other joints' dofs (coupled gears); "
                "the Warp backend needs each actuator's force to act on its own joint only"
            )
    return coef


def _prepare(
    model: mujoco.MjModel,
    ref: Reference,
    *,
    residual: bool,
    freq: float,
    zeta: float,
    support_freq: float,
    root_freq: float,
    ff_every: int | None,
    contact_bodies: Sequence[str] | None,
    criteria: FailureCriteria,
    balance: float,
    balance_freq: float,
    balance_weights: Sequence[float],
    balance_cd: float,
    balance_cv: float,
    qp: QPOptions | None = None,
) -> _Clip:
    """Everything :func:`~physproj.trackers.track_pd` sets up before its loop, for one clip
    (every gain given: :func:`track_batch_warp` fills the omitted ones with track_pd's defaults)."""
    t0 = time.perf_counter()
    check_reference(model, ref)
    lay = model_layout(model)
    sched = contact_schedule(model, ref, contact_bodies)
    if len(sched.body_ids) > 30:
        raise UsageError(f"the Warp backend takes at most 30 contact bodies, got {len(sched.body_ids)}")
    mon = FailureMonitor(model, ref, sched, criteria, root_body=lay.root_body)
    kp, kd = pd_gains(
        model, lay, ref.qpos[0], freq=freq, zeta=zeta, support_bodies=sched.body_ids, support_freq=support_freq
    )
    rd = lay.root_dofs
    if residual:
        kpr, kdr = pd_gains(model, lay, ref.qpos[0], freq=root_freq, zeta=zeta)
        kp[rd], kd[rd] = kpr[rd], kdr[rd]
    else:
        kp[rd], kd[rd] = 0.0, 0.0
    N = ref.num_steps
    bal_bits, bal_hip, bal_w = np.zeros(model.nv, np.int64), np.zeros(model.nv), np.zeros(N)
    if float(balance) > 0.0 and not residual:
        # track_pd's balance feedback: balance gains in the (otherwise unused) root rows
        kp[rd], kd[rd] = balance_gains(
            model, lay, ref.qpos[0], balance=balance, balance_freq=balance_freq, balance_weights=balance_weights,
            zeta=zeta,
        )
        bt = balance_tables(model, lay, sched, ref.qpos[0])
        bal_bits, bal_hip, bal_w = bt.bits, bt.hip_inv_len, bt.weight
    if qp is None:
        ffr = feedforward(model, lay, ref, sched, every=ff_every)
        ff = ffr.tau.copy()
        ff_res = float(np.max(np.linalg.norm(ffr.tau[:, rd[:3]], axis=1)))
        if not residual:
            ff[:, rd] = 0.0
    else:  # the QP computes its torques itself
        ff, ff_res = np.zeros((N, model.nv)), 0.0
    cpf = lay.ctrl_per_force
    lo = np.minimum(lay.force_lo * cpf, lay.force_hi * cpf)
    hi = np.maximum(lay.force_lo * cpf, lay.force_hi * cpf)
    grp = contact_groups(model, sched.body_ids)
    agg = np.where(model.body_weldid != 0, grp, -1)
    park = model.qpos0.copy()
    park[lay.root_qpos[2]] = ref.qpos[0, lay.root_qpos[2]] + _PARK_HEIGHT
    steps = np.asarray(sched.steps, bool)
    bits = (steps.astype(np.int64) << np.arange(steps.shape[1])).sum(axis=1) if steps.shape[1] else np.zeros(len(steps), int)
    q0, v0 = _start_state(model, lay, ref)
    return _Clip(
        model=model,
        reference=ref,
        layout=lay,
        schedule=sched,
        monitor=mon,
        kp=kp,
        kd=kd,
        ff=ff,
        act_coef=_actuator_coefficients(model, lay),
        ctrl_lo=lo,
        ctrl_hi=hi,
        force_per_ctrl=1.0 / cpf,
        body_col=np.asarray(mon.sched_col),
        body_ok=np.asarray(mon.always_ok, np.int64),
        agg_col=np.asarray(agg),
        park_qpos=park,
        start_qpos=q0,
        start_qvel=v0,
        sched_bits=bits,
        ff_residual_max=ff_res,
        setup_s=time.perf_counter() - t0,
        bal_bits=bal_bits,
        bal_hip=bal_hip,
        bal_w=bal_w,
        qp=None if qp is None else qp_tables(model, lay, ref, sched, qp),
    )


def _prepare_job(args: tuple[mujoco.MjModel, Reference, dict[str, Any]]) -> _Clip:
    m, r, kw = args
    return _prepare(m, r, **kw)


_PARK_HEIGHT = K.PARK_HEIGHT
#: launch only the QP's setup kernel on the steps between control steps (the host counts steps:
#: every world of a batch steps from 0 together); tests turn it off to check the results are the same
_SKIP_IDLE_QP = True
#: re-planning on the device (``max_replans``), as physproj.projection.track_with_replanning: at
#: least this many steps since the last re-plan, root at least this fraction of the reference's height
_REPLAN_MIN_STEPS = 25
_REPLAN_HEIGHT_RATIO = 0.8
#: capacity overflows that invalidate a world (the solver's iteration limits do not: C MuJoCo
#: also accepts an unconverged solve)
_CAPACITY_OVERFLOWS = ("NEFC", "NJMAX_NNZ", "BROADPHASE", "NARROWPHASE", "CCD", "HFIELD", "NVMAX", "EPA_HORIZON")


def _pad(rows: Sequence[np.ndarray], T: int, hold: bool) -> np.ndarray:
    """``(len(rows), T, ...)``: each row padded to ``T`` by repeating its last entry or zeros."""
    out = np.zeros((len(rows), T) + rows[0].shape[1:], dtype=np.float64 if rows[0].dtype.kind == "f" else np.int64)
    for r, a in enumerate(rows):
        out[r, : len(a)] = a
        if hold and len(a) < T:
            out[r, len(a) :] = a[-1]
    return out


@dataclass(frozen=True, eq=False)
class _GroupOut:
    qpos: np.ndarray  # (nworld, Tmax, nq) float32
    qvel: np.ndarray
    force: np.ndarray
    cforce: np.ndarray  # (nworld, Tmax, ncol, 3)
    nrows: np.ndarray
    fail_code: np.ndarray
    fail_step: np.ndarray
    fail_val: np.ndarray
    worst: np.ndarray
    resmax: np.ndarray
    overflow: np.ndarray
    stop_code: np.ndarray
    stop_step: np.ndarray
    stop_val: np.ndarray
    replans: np.ndarray
    batched_fields: tuple[str, ...]
    timings: dict[str, float]
    steps_launched: int


def _run_group(
    clips: Sequence[_Clip],
    world_rows: np.ndarray,
    device: Any,
    *,
    residual: bool,
    criteria: FailureCriteria,
    stop_on_failure: bool,
    record_contacts: bool,
    nconmax: int | None,
    njmax: int | None,
    graph: bool | None,
    chunk: int,
    bal_cd: float = 0.0,
    bal_cv: float = 0.0,
    qp: QPOptions | None = None,
    max_replans: int = 0,
    deterministic: bool = False,
) -> _GroupOut:
    """Track the clips of one structure group: world ``w`` follows ``clips[world_rows[w]]``."""
    import mujoco_warp as mjw
    import warp as wp

    from .backend import StepLoop, dense_jacobian, make_batch_data, put_batched_model

    tim: dict[str, float] = {}
    t0 = time.perf_counter()
    nworld = len(world_rows)
    c0 = clips[0]
    mjm = c0.model
    nq, nv, nu = mjm.nq, mjm.nv, mjm.nu
    T = max(c.reference.num_steps for c in clips)
    ncol = max(len(c.schedule.body_ids) + 1 for c in clips)
    every = int(criteria.check_every)
    f32 = np.float32
    with wp.ScopedDevice(device):
        models = [clips[r].model for r in world_rows]
        if deterministic:  # the sparse path's deterministic sort outgrows Warp's arrays (dense_jacobian)
            dense = {id(m): dense_jacobian(m) for m in models}
            models = [dense[id(m)] for m in models]
            mjm = models[0]
        dm, batched = put_batched_model(models)
        dm.opt.warn_overflow = 0  # overflow is reported per world by the monitor instead
        # MuJoCo Warp's own switch (track_batch_warp's docstring says what it costs)
        dm.opt.deterministic = bool(deterministic)
        dm.opt.run_rne_postconstraint = bool(record_contacts) or bool(dm.opt.run_rne_postconstraint)
        dd = make_batch_data(mjm, nworld, nconmax=nconmax, njmax=njmax)
        # ---- per-clip tables (rows)
        ref_qpos = wp.array(_pad([c.reference.qpos for c in clips], T, True).astype(f32), dtype=float)
        ref_qvel = wp.array(_pad([c.reference.qvel for c in clips], T, False).astype(f32), dtype=float)
        ref_ff = wp.array(_pad([c.ff for c in clips], T, False).astype(f32), dtype=float)
        K_ = -(-T // every)
        ref_xpos = wp.array(_pad([c.monitor.ref_xpos for c in clips], K_, True).astype(f32), dtype=wp.vec3)
        # FailureMonitor.ref_rel covers bodies 1..nbody-1; row 0 (world) is unused
        rel = [np.concatenate([np.zeros_like(c.monitor.ref_rel[:, :1]), c.monitor.ref_rel], axis=1) for c in clips]
        ref_rel = wp.array(_pad(rel, K_, True).astype(f32), dtype=wp.vec3)
        heading_axis = wp.array(np.array([getattr(c.monitor, "axis", 0) for c in clips], dtype=np.int32), dtype=int)
        sched_bits = wp.array(_pad([c.sched_bits for c in clips], T, True).astype(np.int32), dtype=int)
        kp = wp.array(np.stack([c.kp for c in clips]).astype(f32), dtype=float)
        kd = wp.array(np.stack([c.kd for c in clips]).astype(f32), dtype=float)
        act_coef = wp.array(np.stack([c.act_coef for c in clips]).astype(f32), dtype=wp.vec3)
        ctrl_lo = wp.array(np.stack([c.ctrl_lo for c in clips]).astype(f32), dtype=float)
        ctrl_hi = wp.array(np.stack([c.ctrl_hi for c in clips]).astype(f32), dtype=float)
        fpc = wp.array(np.stack([c.force_per_ctrl for c in clips]).astype(f32), dtype=float)
        body_col = wp.array(np.stack([c.body_col for c in clips]).astype(np.int32), dtype=int)
        body_ok = wp.array(np.stack([c.body_ok for c in clips]).astype(np.int32), dtype=int)
        agg_col = wp.array(np.stack([c.agg_col for c in clips]).astype(np.int32), dtype=int)
        park_qpos = wp.array(np.stack([c.park_qpos for c in clips]).astype(f32), dtype=float)
        balance = int(any(c.bal_bits.any() for c in clips))
        bal_bits = wp.array(np.stack([c.bal_bits for c in clips]).astype(np.int32), dtype=int)
        bal_hip = wp.array(np.stack([c.bal_hip for c in clips]).astype(f32), dtype=float)
        bal_w = wp.array(_pad([c.bal_w for c in clips], T, True).astype(f32), dtype=float)
        bal_wrench = wp.zeros((nworld, 3), dtype=wp.vec3)
        dqp = None if qp is None else DeviceQP([c.qp for c in clips], nworld, T, qp)
        shift = wp.zeros(nworld, dtype=wp.vec4)  # re-anchoring transform (yaw, tx, ty) and re-plan count
        last_shift = wp.zeros(nworld, dtype=int)
        anchor = dqp.anchor if dqp is not None else wp.zeros(nworld, dtype=wp.vec3)
        # ---- per-world state and recordings
        ref_row = wp.array(world_rows.astype(np.int32), dtype=int)
        nstep = wp.array(np.array([clips[r].reference.num_steps for r in world_rows], np.int32), dtype=int)
        step = wp.zeros(nworld, dtype=int)
        done = wp.zeros(nworld, dtype=int)
        fail_code = wp.zeros(nworld, dtype=int)
        fail_step = wp.zeros(nworld, dtype=int)
        fail_val = wp.zeros(nworld, dtype=wp.vec2)
        worst = wp.zeros(nworld, dtype=float)
        bad_body = wp.zeros(nworld, dtype=int)
        resmax = wp.zeros(nworld, dtype=wp.vec2)
        nrows = wp.zeros(nworld, dtype=int)
        stop_code = wp.zeros(nworld, dtype=int)
        stop_step = wp.zeros(nworld, dtype=int)
        stop_val = wp.zeros(nworld, dtype=wp.vec2)
        rec_qpos = wp.zeros((nworld, T, nq), dtype=float)
        rec_qvel = wp.zeros((nworld, T, nv), dtype=float)
        rec_force = wp.zeros((nworld, T, nu), dtype=float)
        rec_cforce = wp.zeros((nworld, T if record_contacts else 1, ncol), dtype=wp.vec3)
        q_init = np.stack([clips[r].start_qpos for r in world_rows]).astype(f32)
        v_init = np.stack([clips[r].start_qvel for r in world_rows]).astype(f32)
        lay = c0.layout
        root_body, root_q, root_d = int(lay.root_body), int(lay.root_qpos[0]), int(lay.root_dofs[0])
        ovf_mask = 0
        for n in _CAPACITY_OVERFLOWS:
            ovf_mask |= int(getattr(mjw.OverflowType, n, 0))
        forbid = bool(criteria.forbid_floor_contact)
        nrec = max(nq, nv)

        host_step = [0]  # body() calls since reset(): the step of every world
        qp_every = int(qp.ctrl_every) if dqp is not None else 1

        def reset() -> None:
            dd.qpos.assign(q_init)
            dd.qvel.assign(v_init)
            for a in (dd.qacc_warmstart, dd.ctrl, dd.qfrc_applied, dd.time, dd.overflow, dd.act):
                a.zero_()
            for a in (step, done, fail_code, fail_step, fail_val, worst, resmax, nrows, stop_code, stop_step, stop_val):
                a.zero_()
            for a in (rec_qpos, rec_qvel, rec_force, rec_cforce, bal_wrench, shift, last_shift, anchor):
                a.zero_()
            if dqp is not None:
                dqp.reset()
            bad_body.fill_(K.NO_BODY)
            host_step[0] = 0

        def body() -> None:
            mjw.step1(dm, dd)
            wp.launch(
                K._record_state, dim=(nworld, nrec), inputs=[dd.qpos, dd.qvel, step, nstep, done],
                outputs=[rec_qpos, rec_qvel, nrows],
            )
            if forbid:
                wp.launch(
                    K._contact_check,
                    dim=dd.naconmax,
                    inputs=[
                        dm.geom_bodyid, dm.body_weldid, dd.naconmax, dd.nacon, dd.contact.dist, dd.contact.geom,
                        dd.contact.worldid, step, nstep, done, ref_row, sched_bits, body_col, body_ok, every,
                    ],
                    outputs=[bad_body],
                )
            wp.launch(
                K._monitor,
                dim=nworld,
                inputs=[
                    root_body, root_q, root_d, dd.qpos, dd.qvel, dd.xpos, dd.xmat, dd.overflow, step, nstep, ref_row,
                    ref_qpos, ref_qvel, ref_ff, ref_xpos, ref_rel, heading_axis, kp, kd, every, float(criteria.min_height_ratio), float(criteria.min_fall_drop),
                    float(criteria.max_root_drift), float(criteria.max_pose_error), float(criteria.max_qvel),
                    ovf_mask, int(stop_on_failure), int(residual), balance, bal_cd, bal_cv, int(max_replans),
                    _REPLAN_MIN_STEPS, _REPLAN_HEIGHT_RATIO,
                ],
                outputs=[
                    dd.qfrc_applied, done, fail_code, fail_step, fail_val, worst, bad_body, resmax, stop_code,
                    stop_step, stop_val, bal_wrench, shift, last_shift, anchor,
                ],
            )
            if dqp is not None:
                # every world steps from 0 together (done ones are parked), so the host knows the
                # control steps; the graph's chunk is a multiple of ctrl_every, so replays keep it
                dqp.launch(
                    dm, dd, mjm, root_body, root_d, step, nstep, done, ref_row, ref_qpos, sched_bits, act_coef, ctrl_lo,
                    ctrl_hi, fpc, rec_force, shift, body_col, control=(host_step[0] % qp_every == 0) if _SKIP_IDLE_QP else None,
                )
            else:
                wp.launch(
                    K._pd_control,
                    dim=(nworld, nu),
                    inputs=[
                        dm.jnt_type, dm.jnt_qposadr, dm.jnt_dofadr, dm.actuator_trnid, dd.qpos, dd.qvel, step, nstep, done,
                        ref_row, ref_qpos, ref_qvel, ref_ff, kp, kd, act_coef, ctrl_lo, ctrl_hi, fpc, balance, root_q,
                        dd.xanchor, dd.cdof, sched_bits, bal_bits, bal_hip, bal_w, bal_wrench,
                    ],
                    outputs=[dd.ctrl, rec_force],
                )
            host_step[0] += 1
            mjw.step2(dm, dd)
            wp.launch(
                K._post,
                dim=nworld,
                inputs=[dd.cfrc_ext, ref_row, nstep, done, agg_col, park_qpos, int(record_contacts)],
                outputs=[dd.qpos, dd.qvel, dd.qacc_warmstart, dd.qfrc_applied, step, rec_cforce],
            )

        loop = StepLoop(body, device, graph=graph, chunk=-(-int(chunk) // qp_every) * qp_every)
        tim["upload_s"] = time.perf_counter() - t0
        t1 = time.perf_counter()
        if loop.use_graph:
            # warm-up step: compiles/loads the modules outside the capture; then back to the start
            reset()
            body()
            wp.synchronize_device()
        reset()
        loop.capture()
        wp.synchronize_device()
        tim["compile_s"] = time.perf_counter() - t1
        t2 = time.perf_counter()
        launched = loop.run(T, stop=lambda: bool(done.numpy().all()))
        tim["loop_s"] = time.perf_counter() - t2
        t3 = time.perf_counter()
        out = _GroupOut(
            qpos=rec_qpos.numpy(),
            qvel=rec_qvel.numpy(),
            force=rec_force.numpy(),
            cforce=rec_cforce.numpy(),
            nrows=nrows.numpy(),
            fail_code=fail_code.numpy(),
            fail_step=fail_step.numpy(),
            fail_val=fail_val.numpy(),
            worst=worst.numpy(),
            resmax=resmax.numpy(),
            overflow=dd.overflow.numpy(),
            stop_code=stop_code.numpy(),
            stop_step=stop_step.numpy(),
            stop_val=stop_val.numpy(),
            replans=shift.numpy()[:, 3].astype(np.int64),
            batched_fields=batched,
            timings=tim,
            steps_launched=launched,
        )
        tim["download_s"] = time.perf_counter() - t3
    return out


def _overflow_names(bits: int) -> str:
    import mujoco_warp as mjw

    names = [f.name for f in mjw.OverflowType if f.value and not (f.value & (f.value - 1)) and bits & f.value]
    return ", ".join(n for n in names if n) or f"bits {bits}"


def _reason(code: int, step: int, val: np.ndarray, clip: _Clip, criteria: FailureCriteria) -> str | None:
    """The CPU monitor's message for a device failure code."""
    where = f"at t = {step * clip.reference.dt:.3f} s (step {step})"
    c = criteria
    if code == K.FAIL_NONE:
        return None
    if code == K.FAIL_NONFINITE:
        return f"diverged: non-finite state {where}"
    if code == K.FAIL_QVEL:
        return f"diverged: |qvel| = {val[0]:.3g} > {c.max_qvel:g} {where}"
    if code == K.FAIL_FALL:
        return f"fall: root height {val[0]:.3f} m < {c.min_height_ratio:g} x reference {val[1]:.3f} m {where}"
    if code == K.FAIL_DRIFT:
        return f"drift: root {val[0]:.3f} m from the reference (> {c.max_root_drift:g} m) {where}"
    if code == K.FAIL_POSE:
        return f"pose: mean body error {val[0]:.3f} m (> {c.max_pose_error:g} m) {where}"
    if code == K.FAIL_CONTACT:
        b = int(round(float(val[0])))
        name = mujoco.mj_id2name(clip.model, mujoco.mjtObj.mjOBJ_BODY, b) or f"body{b}"
        return f"contact: body {name!r} touches the floor, the schedule does not allow it {where}"
    if code == K.FAIL_OVERFLOW:
        what = _overflow_names(int(round(float(val[0]))))
        return f"overflow: MuJoCo Warp ran out of {what} (raise nconmax / njmax) {where}"
    return f"failure code {code} {where}"


def track_batch_warp(
    models: Sequence[mujoco.MjModel],
    references: Sequence[Reference],
    *,
    method: str = "pd",
    seed: int = 0,
    device: Any = None,
    freq: float | None = None,
    zeta: float | None = None,
    support_freq: float | None = None,
    root_freq: float | None = None,
    ff_every: int | None = None,
    contact_bodies: Sequence[str] | Sequence[Sequence[str] | None] | None = None,
    criteria: FailureCriteria | None = None,
    stop_on_failure: bool = True,
    record_contacts: bool = True,
    balance: float | None = None,
    balance_freq: float | None = None,
    balance_weights: Sequence[float] | None = None,
    balance_cd: float | None = None,
    balance_cv: float | None = None,
    nconmax: int | None = None,
    njmax: int | None = None,
    graph: bool | None = None,
    chunk: int = 20,
    workers: int = 1,
    qp_options: QPOptions | None = None,
    max_replans: int = 0,
    deterministic: bool = False,
) -> list[TrackResult]:
    """Track ``references[k]`` with ``models[k]`` for every ``k`` at once on a Warp device.

    The batched counterpart of :func:`physproj.trackers.track_pd` (same options, same gains,
    feed-forward and failure criteria; module docstring for the differences). One world per clip;
    a (model, reference) pair given several times (the same objects) is set up once and shares
    its device tables. Models of the same structure share one ``mujoco_warp.Model`` with
    per-world parameters; other structures run as separate groups
    (:mod:`physproj.warp.backend`).

    Args:
        method: ``"pd"`` (no root actuation), ``"pd+residual"`` (root residual wrench) or ``"qp"``
            (the reduced whole-body QP, no root actuation: :mod:`physproj.warp._qp_kernels`).
        seed: accepted for the common interface (the methods draw no random numbers).
        device: Warp device (``None``: ``cuda:0`` if present, else ``cpu``).
        freq, zeta, support_freq, root_freq, ff_every, contact_bodies, criteria,
        stop_on_failure, record_contacts, balance, balance_freq, balance_weights, balance_cd,
        balance_cv: as :func:`~physproj.trackers.track_pd`; ``None`` takes
            track_pd's own default (read from its signature, so the two cannot drift apart);
            ``contact_bodies`` may also be one sequence (or None) per reference.
        nconmax, njmax: MuJoCo Warp capacities (contacts per world, pooled; constraint rows per
            world); defaults in :mod:`physproj.warp.backend`. A world that overflows them fails
            with an ``overflow`` reason.
        graph: replay the step loop as a CUDA graph (default: on CUDA devices).
        chunk: steps per captured graph (with the QP rounded up to a multiple of its ``ctrl_every``).
        workers: processes for the per-clip host setup (1: in this process).
        qp_options: :class:`~physproj.warp.qp.QPOptions` of method ``"qp"`` (default: its
            defaults, the CPU QP's gains and weights); the PD options then only set the failure
            criteria and contact bodies.
        max_replans: re-plans per world on the device (0: none, as ``track_pd``): a world whose
            root drifts past ``criteria.max_root_drift`` or whose posture error passes
            ``criteria.max_pose_error`` while upright (root at least 0.8 x the reference's height,
            25 steps or more since the last re-plan) gets the rest of its reference turned to its
            heading and moved on the floor to where it stands and goes on, as
            :func:`physproj.projection.track_with_replanning` does, but in one continuous
            simulation. ``info["replans"]``.
        deterministic: MuJoCo Warp's ``opt.deterministic`` (order-invariant float atomics; the
            device model then takes the dense Jacobian, :func:`~physproj.warp.backend.dense_jacobian`,
            whose sparse-path workspace failed past ~128 worlds). It does NOT make a CUDA run
            reproducible with mujoco-warp 4.0.0: its contact sort and canonical constraint-row
            order are unimplemented there (``collision_driver._sort_contacts`` and
            ``constraint._sort_constraints`` are no-ops), so contacts and their constraint rows
            come in the order the GPU's atomics land. Measured on an H200 (docs/warp.md,
            Determinism; ``benchmarks/probe_determinism.py``): 8 identical worlds of a QP walk
            agree bit for bit until the contact set changes (step 65; ``pd``: step 14) and then
            part as without the mode; 256 identical 2 s QP walks end 0.49 apart in qpos (0.57
            without the mode), a rerun 0.43 from the first run, and the step loop takes 5.4x as
            long. Off by default for that reason. Physproj's own kernels are order-invariant
            either way; on Warp's CPU device both modes give identical, reproducible results.

    Returns:
        One :class:`~physproj.trackers.TrackResult` per input, in order, with ``info["backend"]
        == "warp"``; ``wall_s`` is the whole batch call's time (shared by its results).
    """
    del seed
    from .backend import device_name, group_by_structure, resolve_device

    t_start = time.perf_counter()
    if method not in METHODS:
        raise UsageError(f"unknown Warp tracking method {method!r}; choose one of: {', '.join(METHODS)}")
    if len(models) != len(references):
        raise UsageError(f"got {len(models)} models for {len(references)} references; pass one model per reference")
    if not len(models):
        return []
    residual = method == "pd+residual"
    if qp_options is not None and method != "qp":
        raise UsageError(f"qp_options apply to method 'qp' only, not {method!r}")
    qp = (qp_options or QPOptions()) if method == "qp" else None
    if qp is not None and balance:
        raise UsageError("balance is a feedback of the PD methods; method 'qp' balances through its CoM task")
    crit = criteria or FailureCriteria()
    given = {
        "freq": freq, "zeta": zeta, "support_freq": support_freq, "root_freq": root_freq, "ff_every": ff_every,
        "balance": balance, "balance_freq": balance_freq, "balance_weights": balance_weights,
        "balance_cd": balance_cd, "balance_cv": balance_cv,
    }
    gains = {k: (_pd_default(k) if v is None else v) for k, v in given.items()}
    if qp is not None:
        gains["balance"] = 0.0  # the QP's CoM task balances
    dev = resolve_device(device)
    # distinct (model, reference) pairs -> rows
    per_clip = contact_bodies is not None and len(contact_bodies) > 0 and not isinstance(contact_bodies[0], str)
    if per_clip and len(contact_bodies) != len(models):
        raise UsageError(f"got {len(contact_bodies)} contact-body lists for {len(models)} references; pass one per reference or one for all")
    row_of: dict[tuple[int, int], int] = {}
    pairs: list[tuple[mujoco.MjModel, Reference]] = []
    bodies: list[Any] = []  # each pair's contact bodies (the first of its worlds')
    world_row = np.empty(len(models), np.int64)
    for k, (m, r) in enumerate(zip(models, references)):
        key = (id(m), id(r))
        if key not in row_of:
            row_of[key] = len(pairs)
            pairs.append((m, r))
            bodies.append(contact_bodies[k] if per_clip else contact_bodies)
        world_row[k] = row_of[key]
    kw = dict(residual=residual, **gains, criteria=crit, qp=qp)
    if workers > 1 and len(pairs) > 1:
        # host setup (gains, feed-forward NNLS, monitor tables) is C MuJoCo + numpy per clip: in
        # processes; the clips come back pickled (their models are copies of equal content)
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(max_workers=min(int(workers), len(pairs))) as ex:
            clips = list(ex.map(_prepare_job, [(m, r, {**kw, "contact_bodies": cb}) for (m, r), cb in zip(pairs, bodies)]))
    else:
        clips = [_prepare(m, r, **kw, contact_bodies=cb) for (m, r), cb in zip(pairs, bodies)]
    t_setup = time.perf_counter() - t_start
    results: list[TrackResult | None] = [None] * len(models)
    groups = group_by_structure([clips[r].model for r in world_row])
    gouts = []
    for g, worlds in enumerate(groups):
        worlds = np.asarray(worlds)
        rows = np.unique(world_row[worlds])
        local = {int(r): i for i, r in enumerate(rows)}
        gclips = [clips[int(r)] for r in rows]
        out = _run_group(
            gclips, np.array([local[int(world_row[w])] for w in worlds]), dev, residual=residual, criteria=crit,
            stop_on_failure=stop_on_failure, record_contacts=record_contacts, nconmax=nconmax, njmax=njmax,
            graph=graph, chunk=chunk, bal_cd=float(gains["balance_cd"]), bal_cv=float(gains["balance_cv"]), qp=qp,
            max_replans=int(max_replans), deterministic=bool(deterministic),
        )
        gouts.append((g, worlds, gclips, [local[int(world_row[w])] for w in worlds], out))
    wall = time.perf_counter() - t_start
    dname = device_name(dev)
    for g, worlds, gclips, lrows, out in gouts:
        nw = len(worlds)
        steps_run = int(out.nrows.sum())
        for i, w in enumerate(worlds):
            c = gclips[lrows[i]]
            ref = c.reference
            n = int(out.nrows[i])
            code = int(out.fail_code[i])
            fstep = int(out.fail_step[i]) if code else None
            if code == K.FAIL_NONE and n < ref.num_steps:
                code, fstep = -1, n  # never happens unless the loop stopped early
            reason = _reason(code, fstep or 0, out.fail_val[i], c, crit) if code != -1 else f"stopped early at step {n}"
            frames = ref.num_frames if reason is None else ref.frames_before_step(int(fstep or 0))
            B1 = len(c.schedule.body_ids) + 1
            info = {
                "backend": "warp",
                "device": dname,
                "deterministic": bool(deterministic),
                "kp": c.kp,
                "kd": c.kd,
                "setup_s": c.setup_s,
                "batch_setup_s": t_setup,
                "loop_s": out.timings["loop_s"],
                "compile_s": out.timings["compile_s"],
                "upload_s": out.timings["upload_s"],
                "download_s": out.timings["download_s"],
                "steps_per_s": steps_run / out.timings["loop_s"] if out.timings["loop_s"] > 0 else float("inf"),
                "feedforward_residual_max": c.ff_residual_max,
                "nworld": nw,
                "world": int(i),
                "group": int(g),
                "ngroups": len(gouts),
                "batched_fields": out.batched_fields,
                "overflow_bits": int(out.overflow[i]),
                # the failure that stopped the world (None: ran to the end of its clip); with
                # stop_on_failure=False it can differ from fail_reason (divergence, overflow)
                "stop_reason": _reason(int(out.stop_code[i]), int(out.stop_step[i]), out.stop_val[i], c, crit),
                "steps_simulated": n,
                "replans": int(out.replans[i]),
            }
            results[int(w)] = TrackResult(
                method=method,
                dt=ref.dt,
                qpos=out.qpos[i, :n].astype(np.float64),
                qvel=out.qvel[i, :n].astype(np.float64),
                torques=out.force[i, :n].astype(np.float64),
                contact_bodies=tuple(c.schedule.bodies),
                contact_forces=(
                    out.cforce[i, :n, :B1].astype(np.float64) if record_contacts else np.zeros((n, B1, 3))
                ),
                success=reason is None,
                frames_tracked=int(frames),
                fail_step=fstep,
                fail_reason=reason,
                worst_deviation=float(out.worst[i]),
                residual_force_max=float(out.resmax[i, 0]),
                residual_torque_max=float(out.resmax[i, 1]),
                wall_s=wall,
                info=info,
            )
    return [r for r in results if r is not None]


def project_batch_warp(
    motions: Sequence[Motion], *, method: str = "pd", seed: int = 0, device: Any = None, **options: Any
) -> list[TrackResult]:
    """Track N clips at once on a Warp device; one :class:`~physproj.trackers.TrackResult` each.

    Steps 1-3 of :func:`physproj.projection.project` for every clip: the humanoid is built for the
    clip's skeleton with the clip as reference (feet, joint ranges; cached), the clip is mapped
    onto qpos (IK for position-only data) and resampled to the simulation step, then all clips are
    tracked together by :func:`track_batch_warp` (``options`` go there). The same ``Motion``
    object given several times is prepared once. ``result.qpos`` is at the simulation rate
    (``1 / result.dt``).
    """
    from physproj.humanoid import build_humanoid
    from physproj.retarget import with_rotations

    if method not in METHODS:
        raise UsageError(f"unknown Warp tracking method {method!r}; choose one of: {', '.join(METHODS)}")
    prepared: dict[int, tuple[mujoco.MjModel, Reference]] = {}
    models: list[mujoco.MjModel] = []
    refs: list[Reference] = []
    for mo in motions:
        if id(mo) not in prepared:
            hum = build_humanoid(mo.skeleton, reference=mo)
            q = hum.qpos_from_motion(with_rotations(mo))
            ref = Reference.from_qpos(hum.model, q, mo.fps, duration=mo.num_frames / mo.fps)
            prepared[id(mo)] = (hum.model, ref)
        m, r = prepared[id(mo)]
        models.append(m)
        refs.append(r)
    return track_batch_warp(models, refs, method=method, seed=seed, device=device, **options)
