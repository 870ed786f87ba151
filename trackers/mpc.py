"""Sampling-based model-predictive tracking (predictive sampling over PD-target offsets).

For motions the whole-body QP cannot balance (jumps, fast turns, kicks, flips) this tracker looks
ahead: every ``replan_every`` simulation steps it rolls out ``samples`` candidate plans for
``horizon`` seconds from the current simulated state with :func:`mujoco.rollout` (C, one thread
pool), scores them against the reference, and executes the best one until the next re-plan.

Controller inside every rollout and in the simulation (the same law, so the executed steps of a
plan are exactly what its rollout predicted)::

    force_a = clip(kp_a (c_a - l_a(q)) - kv_a v_a(qvel), lo_a, hi_a)
    c_a     = l_a(q_ref) + (kv_a v_a(qvel_ref) + ff_a) / kp_a + |gear_a| u_a(t)

``l_a`` is the actuator's MuJoCo length (hinge: ``gear * angle``; ball joint: ``gear . log(quat)``,
the rotation vector of the joint quaternion), ``v_a = moment_a . qvel``, ``ff_a`` the contact-aware
inverse-dynamics feed-forward of :func:`~.pd.feedforward` (as actuator forces, root rows dropped),
and ``kp_a``, ``kv_a`` the PD gains of :func:`~.pd.pd_gains` on the actuator axes. With ``u = 0``
this is PD tracking with feed-forward, so the nominal rollout already tracks. (On ball joints the
error is a difference of rotation vectors, not :func:`~.pd.track_pd`'s relative rotation: a
joint-transmission servo can only see its own length; the two agree to first order.) The plan
``u(t)`` offsets the PD targets, in radians of joint angle, piecewise linear between ``knots``
knots over the horizon: the stiffness turns it into torque, so light segments get gentle pushes
and the support chain strong ones, in proportion to the inertia they move.

In the rollouts the law runs inside MuJoCo: a copy of the model whose motors become servos
(``gain = kp_a``, ``bias = [0, -kp_a, -kv_a]``, ``forcerange = [lo, hi]``) under the Euler
integrator (explicit in the servo damping, as the numpy law is; ``implicitfast`` with motors and
Euler treat joint damping alike). The simulation itself runs on the caller's model and motors:
the law is evaluated in numpy and applied as ``ctrl = force / gain``; the root is never actuated.
Rollouts start from the simulation's full physics state and constraint warm start, so the chosen
rollout reproduces the simulation to round-off (``info["prediction_error"]``).

Planner: **predictive sampling** (Howell et al. 2022, MJPC): sample ``samples - 1`` Gaussian
perturbations ``N(0, noise^2)`` of the nominal knots, keep the nominal itself as a candidate, take
the cheapest; the winner, shifted in time, is the next nominal. Why not CEM: at the rollout budget
a CPU affords (tens of rollouts per re-plan, 50 re-plans per simulated second) one round per
re-plan is all there is; CEM's elite mean over so few samples is a noisy estimate that can
discard a good nominal, while predictive sampling never returns a plan worse (under the exact
model) than the previous one shifted, and the receding horizon carries its search forward from
re-plan to re-plan. ``iterations > 1`` re-samples around the winner from the same state;
``rescue`` adds one wider round when the winner still fails.

Cost of a rollout (:class:`MPCWeights`; time means over the horizon, plus ``terminal`` x the last
state):

* every step (numpy over all samples at once): joint angle errors squared (ball: geodesic angle),
  root position and orientation, root linear and angular velocity, joint velocities, and torque
  effort ``(force / limit)^2``;
* at the clip's ``FailureCriteria.check_every`` steps (forward kinematics per sample): centre of
  mass position and velocity (differences between check points), contact-schedule body (feet)
  positions, a soft barrier ``(drift / max)^4 + (posture / max)^4 + (|qvel|max / max)^4`` that
  sees failures coming, and the failure criteria themselves, judged by the tracker's own
  :class:`~.failure.FailureMonitor` (fall, drift, pose, forbidden floor contact, divergence; a
  rollout MuJoCo stopped or reset counts as diverged): a failing rollout pays
  ``fall x (1 + remaining fraction of the horizon)``, so failing later is better.

Deterministic: noise from ``np.random.default_rng(seed)``; each rollout sets its state and warm
start, so the thread that runs it does not matter. Rollouts of random plans may diverge; MuJoCo's
warning handler is replaced for the run (they are counted, ``info["rollout_warnings"]``, instead of
printed and appended to ``MUJOCO_LOG.TXT``).
"""

from __future__ import annotations

import copy
import os
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

import mujoco
import mujoco.rollout
import numpy as np

from physproj.errors import SimulationError, UsageError

from .base import ModelLayout, TrackResult, _Run
from .contacts import ContactSchedule
from .failure import FailureCriteria, FailureMonitor
from .pd import feedforward, pd_gains
from .reference import Reference, kinematics

__all__ = ["MPCWeights", "Servo", "servo", "track_mpc"]

_FULL = mujoco.mjtState.mjSTATE_FULLPHYSICS


@dataclass(frozen=True)
class MPCWeights:
    """Rollout cost weights (module docstring; errors in m, rad, m/s, rad/s, squared).

    Attributes:
        pose: mean squared joint angle error (ball joints: geodesic angle).
        root_pos, root_rot: root position (m) and orientation (rad) errors.
        root_vel, root_angvel: root linear and angular velocity errors.
        joint_vel: mean squared joint velocity error.
        com, com_vel: centre-of-mass position and velocity errors (check steps).
        feet: mean squared position error of the contact-schedule bodies (check steps).
        effort: mean of ``(force / limit)^2``.
        margin: soft barrier ``(drift / max_root_drift)^4 + (posture / max_pose_error)^4``;
            speed_margin: its ``(max |qvel| / max_qvel)^4`` term.
        offset: mean squared plan offset (rad): pulls plans towards plain PD + feed-forward.
        terminal: extra weight of the last state of the horizon (1 = as much as the whole mean).
        fall: penalty of a rollout that fails, times ``1 + remaining fraction of the horizon``.
    """

    pose: float = 1.0
    root_pos: float = 20.0
    root_rot: float = 2.0
    root_vel: float = 0.1
    root_angvel: float = 0.02
    joint_vel: float = 0.001
    com: float = 20.0
    com_vel: float = 1.0
    feet: float = 10.0
    effort: float = 0.01
    margin: float = 1.0
    speed_margin: float = 1.0
    offset: float = 0.0
    terminal: float = 0.0
    fall: float = 100.0


# ------------------------------------------------------------------------------------- servo law
def _rotvec(quat: np.ndarray) -> np.ndarray:
    """``(..., 3)`` rotation vector of unit quaternions ``(..., 4)`` wxyz, angle in ``(-pi, pi]``
    (as ``mju_quat2Vel``: the short way round)."""
    w = quat[..., 0:1]
    v = quat[..., 1:4]
    s = np.sqrt(np.sum(v * v, axis=-1, keepdims=True))
    ang = 2.0 * np.arctan2(s, w)
    ang = np.where(ang > np.pi, ang - 2.0 * np.pi, ang)
    # angle / sin(angle/2) -> 2 as s -> 0
    scale = np.where(s > 1e-12, ang / np.where(s > 1e-12, s, 1.0), 2.0)
    return v * scale


@dataclass(frozen=True, eq=False)
class Servo:
    """The PD law on the actuator axes (module docstring) and its MuJoCo servo model.

    Attributes:
        kp, kv: ``(nu,)`` actuator-space stiffness (N m / rad) and damping (N m s / rad).
        lo, hi: ``(nu,)`` force bounds; scale: ``(nu,)`` torque limits normalising the effort cost
            (N m; 100 where unlimited).
        hinge_act, hinge_qadr, hinge_gear: actuators on hinge/slide joints, their qpos address, gear.
        ball_act, ball_qadr, ball_gear: actuators on ball joints, quaternion address, ``(nb, 3)`` gear.
        moment: ``(nu, nv)``.
        model: the rollout model (servo actuators, Euler integrator); its ``ctrl`` is
            :attr:`CTRL_SCALE` x the law's target.
    """

    CTRL_SCALE = 0.5

    kp: np.ndarray
    kv: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    scale: np.ndarray
    hinge_act: np.ndarray
    hinge_qadr: np.ndarray
    hinge_gear: np.ndarray
    ball_act: np.ndarray
    ball_qadr: np.ndarray
    ball_gear: np.ndarray
    moment: np.ndarray
    model: mujoco.MjModel

    def length(self, qpos: np.ndarray) -> np.ndarray:
        """``(..., nu)`` actuator lengths of ``qpos (..., nq)`` (MuJoCo's ``actuator_length``)."""
        out = np.empty(qpos.shape[:-1] + (len(self.kp),))
        out[..., self.hinge_act] = qpos[..., self.hinge_qadr] * self.hinge_gear
        if len(self.ball_act):
            idx = self.ball_qadr[:, None] + np.arange(4)
            rv = _rotvec(qpos[..., idx])  # (..., nb, 3)
            out[..., self.ball_act] = np.sum(rv * self.ball_gear, axis=-1)
        return out

    def velocity(self, qvel: np.ndarray) -> np.ndarray:
        """``(..., nu)`` actuator velocities ``moment @ qvel``."""
        return qvel @ self.moment.T

    def force(self, ctrl: np.ndarray, qpos: np.ndarray, qvel: np.ndarray) -> np.ndarray:
        """``(..., nu)`` actuator forces of the law for servo targets ``ctrl (..., nu)``."""
        f = self.kp * (ctrl - self.length(qpos)) - self.kv * self.velocity(qvel)
        return np.clip(f, self.lo, self.hi)


def servo(model: mujoco.MjModel, layout: ModelLayout, kp_dof: np.ndarray, kd_dof: np.ndarray) -> Servo:
    """The servo law for per-dof gains ``kp_dof, kd_dof (nv,)`` (from :func:`~.pd.pd_gains`).

    Each actuator gets ``kp_a = sum_j m_aj^2 kp_j / |m_a|^4`` (exact for one dof per actuator with
    gear ``g``: ``kp_j / g^2``, so the generalized stiffness is ``kp_j``), likewise ``kv_a``.
    """
    nu = model.nu
    M = layout.moment
    n2 = np.sum(M * M, axis=1)
    if np.any(n2 <= 0):
        raise UsageError("an actuator has a zero moment arm; the MPC tracker needs every actuator to move a joint")
    kp = (M * M) @ kp_dof / n2**2
    kv = (M * M) @ kd_dof / n2**2
    if np.any(kp <= 0):
        raise UsageError("the MPC tracker needs positive PD stiffness on every actuated joint")
    lo, hi = layout.force_lo.copy(), layout.force_hi.copy()
    lim = np.maximum(np.abs(lo), np.abs(hi))
    scale = np.where(np.isfinite(lim) & (lim > 0), lim, 100.0)
    ha, hq, hg, ba, bq, bg = [], [], [], [], [], []
    for a in range(nu):
        j = int(model.actuator_trnid[a, 0])
        jt = model.jnt_type[j]
        adr = int(model.jnt_qposadr[j])
        if jt == mujoco.mjtJoint.mjJNT_BALL:
            ba.append(a)
            bq.append(adr)
            bg.append(np.array(model.actuator_gear[a, :3], float))
        else:
            ha.append(a)
            hq.append(adr)
            hg.append(float(model.actuator_gear[a, 0]))
    sm = copy.deepcopy(model)
    sm.opt.integrator = mujoco.mjtIntegrator.mjINT_EULER
    sm.actuator_gaintype[:] = mujoco.mjtGain.mjGAIN_FIXED
    sm.actuator_biastype[:] = mujoco.mjtBias.mjBIAS_AFFINE
    sm.actuator_gainprm[:] = 0.0
    sm.actuator_biasprm[:] = 0.0
    # MuJoCo wraps ctrl - length into (-pi, pi] for a ball-joint servo whose gain equals -bias[1];
    # the feed-forward and plan folded into the target can exceed pi there (light segments, low
    # stiffness), so the gain is doubled and the servo gets half the target: the same linear law,
    # exactly (scaling by 2 is exact in floating point), never wrapped
    sm.actuator_gainprm[:, 0] = 2.0 * kp
    sm.actuator_biasprm[:, 1] = -kp
    sm.actuator_biasprm[:, 2] = -kv
    sm.actuator_ctrllimited[:] = 0
    finite = np.isfinite(lo) & np.isfinite(hi)
    sm.actuator_forcelimited[:] = finite.astype(sm.actuator_forcelimited.dtype)
    sm.actuator_forcerange[:] = np.where(finite[:, None], np.c_[lo, hi], 0.0)
    return Servo(
        kp, kv, lo, hi, scale,
        np.asarray(ha, np.int64), np.asarray(hq, np.int64), np.asarray(hg, float),
        np.asarray(ba, np.int64), np.asarray(bq, np.int64), np.asarray(bg, float).reshape(-1, 3),
        M.copy(), sm,
    )


# ------------------------------------------------------------------------------------- the plan
def _interp_matrix(times: np.ndarray, knot_times: np.ndarray) -> np.ndarray:
    """``(len(times), K)`` piecewise-linear interpolation weights (held flat outside the knots)."""
    K = len(knot_times)
    W = np.zeros((len(times), K))
    t = np.clip(times, knot_times[0], knot_times[-1])
    k = np.clip(np.searchsorted(knot_times, t, side="right") - 1, 0, K - 2)
    a = (t - knot_times[k]) / (knot_times[k + 1] - knot_times[k])
    W[np.arange(len(t)), k] = 1.0 - a
    W[np.arange(len(t)), k + 1] = a
    return W


# ------------------------------------------------------------------------------------- cost
class _Cost:
    """Scores a batch of rollouts (module docstring). Holds the reference tables.

    A rollout fails where the tracker's own :class:`~.failure.FailureMonitor` (same criteria,
    same reference snapshots) fails it at one of the clip's check steps, or where it diverged.
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        reference: Reference,
        schedule: ContactSchedule,
        criteria: FailureCriteria,
        layout: ModelLayout,
        sv: Servo,
        weights: MPCWeights,
    ) -> None:
        self.m = model
        self.ref = reference
        self.c = criteria
        self.w = weights
        self.sv = sv
        self.N = reference.num_steps
        self.every = criteria.check_every
        self.monitor = FailureMonitor(model, reference, schedule, criteria, root_body=layout.root_body)
        self.check_steps = np.arange(0, reference.num_steps, self.every)
        kin = kinematics(model, reference.qpos[self.check_steps])
        self.root_body = layout.root_body
        self.ref_xpos = kin.xpos  # (Kc, nbody, 3)
        self.ref_root = kin.xpos[:, self.root_body]
        self.ref_rel = kin.xpos[:, 1:] - self.ref_root[:, None]  # world-frame root-relative
        self.ref_com = kin.com
        self.feet = np.asarray(schedule.body_ids, np.int64)
        self.data = mujoco.MjData(model)
        self.tops = np.array([b for b in range(1, model.nbody) if model.body_parentid[b] == 0], np.int64)
        mt = model.body_subtreemass[self.tops]
        self.top_w = mt / max(mt.sum(), 1e-12)
        rq = layout.root_qpos
        self.root_p = rq[:3]
        self.root_q = rq[3:7]
        rdofs = layout.root_dofs
        self.root_v = rdofs[:3]
        self.root_w = rdofs[3:]
        self.jdofs = layout.joint_dofs
        balls, scal = [], []
        for j in range(model.njnt):
            t = model.jnt_type[j]
            adr = int(model.jnt_qposadr[j])
            if t == mujoco.mjtJoint.mjJNT_BALL:
                balls.append(adr)
            elif t in (mujoco.mjtJoint.mjJNT_HINGE, mujoco.mjtJoint.mjJNT_SLIDE):
                scal.append(adr)
        self.balls = np.asarray(balls, np.int64)
        self.scal = np.asarray(scal, np.int64)
        self.njoint = max(len(balls) + len(scal), 1)

    def __call__(
        self, t0: int, qpos: np.ndarray, qvel: np.ndarray, ctrl: np.ndarray, valid: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Costs ``(S,)`` and failure flags ``(S,)`` of rollouts started at step ``t0``.

        ``qpos (S, H, nq)``, ``qvel (S, H, nv)``: states after steps ``t0 .. t0 + H - 1``;
        ``ctrl (S, H, nu)`` the servo targets applied in those steps; ``valid (S, H)``: False
        from where the rollout diverged (MuJoCo warned and stopped or reset it).
        """
        w, c_ = self.w, self.c
        S, H, _ = qpos.shape
        abs_step = t0 + 1 + np.arange(H)  # time index of each state
        steps = np.minimum(abs_step, self.N - 1)  # its reference step
        rq, rv = self.ref.qpos[steps], self.ref.qvel[steps]
        # ---- every step; time weights: the mean over the horizon plus ``terminal`` x the last
        # state (what the plan leaves behind, where the next plan starts)
        wt = np.full(H, 1.0 / H)
        wt[-1] += w.terminal
        c = np.zeros(S)
        if len(self.balls):
            idx = self.balls[:, None] + np.arange(4)
            dot = np.abs(np.sum(qpos[:, :, idx] * rq[None][:, :, idx], axis=-1))
            ang = 2.0 * np.arccos(np.minimum(dot, 1.0))
            c += (w.pose / self.njoint) * (np.sum(ang * ang, axis=2) @ wt)
        if len(self.scal):
            dd = qpos[:, :, self.scal] - rq[None][:, :, self.scal]
            c += (w.pose / self.njoint) * (np.sum(dd * dd, axis=2) @ wt)
        dp = qpos[:, :, self.root_p] - rq[None][:, :, self.root_p]
        c += w.root_pos * (np.sum(dp * dp, axis=2) @ wt)
        dot = np.abs(np.sum(qpos[:, :, self.root_q] * rq[None][:, :, self.root_q], axis=-1))
        ang = 2.0 * np.arccos(np.minimum(dot, 1.0))
        c += w.root_rot * ((ang * ang) @ wt)
        dv = qvel[:, :, self.root_v] - rv[None][:, :, self.root_v]
        c += w.root_vel * (np.sum(dv * dv, axis=2) @ wt)
        dw = qvel[:, :, self.root_w] - rv[None][:, :, self.root_w]
        c += w.root_angvel * (np.sum(dw * dw, axis=2) @ wt)
        if w.joint_vel:
            dj = qvel[:, :, self.jdofs] - rv[None][:, :, self.jdofs]
            c += (w.joint_vel / max(len(self.jdofs), 1)) * (np.sum(dj * dj, axis=2) @ wt)
        if w.effort:
            f = self.sv.force(ctrl, qpos, qvel) / self.sv.scale
            c += w.effort * np.mean(f * f, axis=(1, 2))
        # ---- at the clip's check steps (and the last state): forward kinematics, failure rules
        pts = np.nonzero(abs_step % self.every == 0)[0]
        chk = np.ones(len(pts), bool)
        if len(pts) == 0 or pts[-1] != H - 1:
            pts = np.r_[pts, H - 1]
            chk = np.r_[chk, False]
        P = len(pts)
        k = np.minimum(abs_step[pts] // self.every, len(self.check_steps) - 1)
        nb = self.m.nbody
        xpos = np.full((S, P, nb, 3), np.nan)
        com = np.full((S, P, 3), np.nan)
        finite = valid & np.all(np.isfinite(qpos), axis=2) & np.all(np.isfinite(qvel), axis=2)  # (S, H)
        first = np.full(S, P - 1)
        failed = np.zeros(S, bool)
        d, m, mon = self.data, self.m, self.monitor
        for s in range(S):
            for n, p in enumerate(pts):
                if not finite[s, p]:
                    failed[s], first[s] = True, n
                    break
                d.qpos[:] = qpos[s, p]
                d.qvel[:] = qvel[s, p]
                mujoco.mj_kinematics(m, d)
                mujoco.mj_comPos(m, d)
                xpos[s, n] = d.xpos
                com[s, n] = self.top_w @ d.subtree_com[self.tops]
                if chk[n]:
                    if c_.forbid_floor_contact:
                        mujoco.mj_collision(m, d)
                    if mon.check(d, int(abs_step[p])) is not None:
                        failed[s], first[s] = True, n
                        break
        # after a failure the state is not worth scoring: repeat the error at the failure point
        # (the NaNs after it are filled from there; a divergence before any point scores worst)
        keep = np.arange(P)[None] <= first[:, None]
        fi = first[:, None]

        def _hold(e: np.ndarray, worst: float) -> np.ndarray:
            e = np.where(keep, e, np.take_along_axis(e, fi, 1))
            return np.nan_to_num(e, nan=worst)

        wp = np.full(P, 1.0 / P)
        wp[-1] += w.terminal
        ecom = _hold(np.sum((com - self.ref_com[k][None]) ** 2, axis=-1), 1.0)  # (S, P)
        c += w.com * (ecom @ wp)
        if len(self.feet):
            ef = xpos[:, :, self.feet] - self.ref_xpos[k][:, self.feet][None]
            c += w.feet * (_hold(np.sum(ef * ef, axis=-1).mean(axis=-1), 1.0) @ wp)
        if w.com_vel and chk.sum() >= 2:
            # centre-of-mass velocity by differences between check points (sim and reference
            # alike): what sets a flight phase, decided at take-off, before the landing is in view
            ci = np.nonzero(chk)[0]
            span = np.diff(abs_step[pts[ci]]) * self.ref.dt
            vs = np.diff(com[:, ci], axis=1) / span[None, :, None]
            vr = np.diff(self.ref_com[k[ci]], axis=0) / span[:, None]
            ev = np.sum((vs - vr[None]) ** 2, axis=-1)  # (S, len(ci) - 1)
            ev = np.nan_to_num(np.where(ci[1:][None] <= first[:, None], ev, 0.0), nan=0.0)
            c += w.com_vel * ev.sum(axis=1) / max(ev.shape[1], 1)
        if w.margin:
            # soft barrier: grows as the root drift, the posture error and the fastest joint
            # approach their failure thresholds, so that a plan heading for a failure beyond the
            # horizon already costs more (posture here in the world frame: a smooth proxy)
            root = xpos[:, :, self.root_body]
            drift = np.linalg.norm(root - self.ref_root[k][None], axis=-1) / c_.max_root_drift
            rel = xpos[:, :, 1:] - root[:, :, None]
            pose = np.mean(np.linalg.norm(rel - self.ref_rel[k][None], axis=-1), axis=-1) / c_.max_pose_error
            vmax = np.max(np.abs(qvel[:, pts]), axis=2) / c_.max_qvel  # impacts whip light segments
            marg = drift**4 + pose**4 + (w.speed_margin / w.margin) * vmax**4
            c += w.margin * (_hold(marg, 3.0) @ wp)
        c += np.where(failed, w.fall * (1.0 + (H - 1 - pts[first]) / H), 0.0)
        return np.nan_to_num(c, nan=np.inf, posinf=np.inf), failed


# ------------------------------------------------------------------------------------- planner
class _Planner:
    """Predictive sampling over the plan knots (module docstring); one call per re-plan."""

    def __init__(
        self,
        model: mujoco.MjModel,
        sv: Servo,
        cost: _Cost,
        base: np.ndarray,
        unit: np.ndarray,
        *,
        H: int,
        knots: int,
        replan_every: int,
        samples: int,
        noise: np.ndarray,
        iterations: int,
        rescue: float,
        nthread: int,
        seed: int,
    ) -> None:
        self.m = model
        self.sv = sv
        self.cost = cost
        self.base = base
        self.unit = unit
        self.H, self.K, self.S = H, int(knots), int(samples)
        self.noise = np.asarray(noise, float)  # (nu,)
        self.iterations = int(iterations)
        self.rescue = float(rescue)
        self.rescues = 0
        self.nthread = int(nthread)
        knot_t = np.linspace(0.0, H, self.K)
        self.Wh = _interp_matrix(np.arange(H, dtype=float), knot_t)  # (H, K)
        # next nominal = this plan shifted by replan_every steps (held flat past its end)
        self.Wshift = _interp_matrix(knot_t + replan_every, knot_t)  # (K, K)
        self.rng = np.random.default_rng(seed)
        nu = model.nu
        self.nq, self.nv = model.nq, model.nv
        self.u_nom = np.zeros((self.K, nu))
        self.datas = [mujoco.MjData(sv.model) for _ in range(max(self.nthread, 1))]
        nstate = mujoco.mj_stateSize(model, _FULL)
        self.state0 = np.empty(nstate)
        self.out = np.empty((self.S, H, nstate))
        self.ctrl = np.empty((self.S, H, nu))
        self.mjctrl = np.empty((self.S, H, nu))
        self.dt = float(model.opt.timestep)
        self.pred = np.zeros((H, model.nq))  # predicted qpos of the chosen plan
        self.replans = self.improved = self.all_failed = 0
        self.t_roll = self.t_cost = 0.0
        self.costs: list[float] = []

    def __call__(self, pool: mujoco.rollout.Rollout, d: mujoco.MjData, i: int) -> np.ndarray:
        """Re-plan at step ``i`` from the state in ``d``; returns the plan ``(H, nu)`` in ctrl units."""
        S, H, nq, nv = self.S, self.H, self.nq, self.nv
        if self.replans:
            self.u_nom = self.Wshift @ self.u_nom
        mujoco.mj_getState(self.m, d, self.state0, _FULL)
        state0 = np.tile(self.state0, (S, 1))
        warm = np.tile(d.qacc_warmstart, (S, 1))
        base = self.base[np.minimum(i + np.arange(H), len(self.base) - 1)]
        clock = self.state0[0] + self.dt * np.arange(1, H + 1)
        best_u, best_c, best_failed = self.u_nom, np.inf, False
        rounds = self.iterations + (1 if self.rescue > 0 else 0)
        for it in range(rounds):
            if it == self.iterations:
                if not best_failed:
                    break
                # rescue round: the best plan still fails, search wider around it
                self.rescues += 1
                scale = self.noise * self.rescue
            else:
                scale = self.noise
            U = np.repeat(best_u[None], S, axis=0)
            z = self.rng.standard_normal(U[1:].shape)
            U[1:] += scale * z
            np.matmul(self.Wh, U, out=self.ctrl)  # (S, H, nu) offsets, plan units
            self.ctrl *= self.unit
            self.ctrl += base  # the law's targets
            np.multiply(self.ctrl, Servo.CTRL_SCALE, out=self.mjctrl)
            t0 = time.perf_counter()
            pool.rollout(
                self.sv.model, self.datas if self.nthread > 0 else self.datas[0], state0, self.mjctrl,
                initial_warmstart=warm, state=self.out,
            )
            t1 = time.perf_counter()
            # a rollout MuJoCo stopped (after a warning it repeats the last state) or reset
            # (time back to 0) has the wrong clock from there on
            valid = np.minimum.accumulate(np.abs(self.out[:, :, 0] - clock) < 0.5 * self.dt, axis=1)
            c, failed = self.cost(i, self.out[:, :, 1 : 1 + nq], self.out[:, :, 1 + nq : 1 + nq + nv], self.ctrl, valid)
            if self.cost.w.offset:
                # stay near plain PD + feed-forward unless leaving it pays
                c += self.cost.w.offset * np.mean(U * U, axis=(1, 2))
            self.t_cost += time.perf_counter() - t1
            self.t_roll += t1 - t0
            k = int(np.argmin(c))
            if c[k] < best_c or it == 0:
                if it == 0 and k != 0:
                    self.improved += 1
                best_u, best_c, best_failed = U[k].copy(), float(c[k]), bool(failed[k])
                self.pred[:] = self.out[k, :, 1 : 1 + nq]
            if it == 0 and failed.all():
                self.all_failed += 1
        self.u_nom = best_u
        self.costs.append(best_c)
        self.replans += 1
        return (self.Wh @ best_u) * self.unit


# ------------------------------------------------------------------------------------- tracker
def track_mpc(
    model: mujoco.MjModel,
    reference: Reference,
    *,
    horizon: float = 0.3,
    samples: int = 16,
    replan_every: int = 10,
    knots: int = 4,
    noise: float | Sequence[float] | np.ndarray = 0.2,
    iterations: int = 1,
    rescue: float = 0.0,
    nthread: int | None = None,
    weights: MPCWeights | None = None,
    freq: float = 12.0,
    zeta: float = 1.0,
    support_freq: float = 1.5,
    ff_every: int = 10,
    contact_bodies: Sequence[str] | None = None,
    schedule: ContactSchedule | None = None,
    criteria: FailureCriteria | None = None,
    init_qpos: np.ndarray | None = None,
    init_qvel: np.ndarray | None = None,
    stop_on_failure: bool = True,
    record_contacts: bool = True,
    seed: int = 0,
) -> TrackResult:
    """Track ``reference`` with predictive-sampling MPC (module docstring); residual-free.

    Args:
        horizon: look-ahead in seconds (rounded to whole steps).
        samples: rollouts per re-plan, the nominal included (>= 1; 1 = PD with feed-forward, no
            planning).
        replan_every: simulation steps executed between re-plans.
        knots: spline knots of the plan over the horizon (>= 2, piecewise linear).
        noise: standard deviation of the knot perturbations, radians of PD target; a scalar or
            one per actuator ``(nu,)`` (e.g. 0 on the fingers, or perturb only the legs).
        iterations: sampling rounds per re-plan (each around the previous round's winner).
        rescue: when the best plan still fails inside the horizon, one more round with the noise
            multiplied by this (0: never).
        nthread: rollout threads (default: CPU count, at most ``samples``; 0 runs on this thread).
        weights: rollout cost weights.
        freq, zeta, support_freq, ff_every: PD gains and feed-forward as in :func:`~.pd.track_pd`.
        seed: seeds the sampling noise; same seed, same result.
        Others as in :func:`~.pd.track_pd`.

    ``info``: ``replans``, ``improved`` (fraction of re-plans where a sample beat the nominal),
    ``predicted_fail`` (re-plans where every candidate failed), ``prediction_error`` (largest
    qpos difference between a chosen plan's rollout and the simulation over the steps it ran:
    round-off), ``rollout_warnings`` (diverged rollouts), ``rollout_s``, ``cost_s``, ``loop_s``,
    ``setup_s``, ``steps_per_s``, ``rollout_steps``, ``cost_mean``, ``horizon_steps``, ``kp``,
    ``kv`` (actuator gains), ``weights``.
    """
    t_start = time.perf_counter()
    ints = (("samples", samples, 1), ("replan_every", replan_every, 1), ("knots", knots, 2))
    for name, v, lo in ints + (("iterations", iterations, 1),):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
            raise UsageError(f"{name} must be an integer >= {lo}, got {v!r}")
    if not (isinstance(horizon, (int, float, np.floating)) and np.isfinite(horizon) and horizon > 0):
        raise UsageError(f"horizon must be a positive number of seconds, got {horizon!r}")
    if not (isinstance(rescue, (int, float, np.floating)) and np.isfinite(rescue) and rescue >= 0):
        raise UsageError(f"rescue must be a number >= 0, got {rescue!r}")
    try:
        noise_a = np.broadcast_to(np.asarray(noise, dtype=float), (model.nu,)).copy()
    except (TypeError, ValueError):
        raise UsageError(f"noise must be a number or {model.nu} numbers (one per actuator), got {noise!r}") from None
    if not (np.all(np.isfinite(noise_a)) and np.all(noise_a >= 0)):
        raise UsageError(f"noise must be finite and >= 0, got {noise!r}")
    if nthread is not None and (isinstance(nthread, bool) or not isinstance(nthread, (int, np.integer)) or nthread < 0):
        raise UsageError(f"nthread must be an integer >= 0 or None, got {nthread!r}")
    run = _Run(
        model, reference, contact_bodies=contact_bodies, schedule=schedule, criteria=criteria,
        init_qpos=init_qpos, init_qvel=init_qvel, record_contacts=record_contacts,
    )
    lay = run.layout
    sched = run.schedule
    W = weights or MPCWeights()
    kp, kd = pd_gains(
        model, lay, reference.qpos[0], freq=freq, zeta=zeta, support_bodies=sched.body_ids, support_freq=support_freq
    )
    sv = servo(model, lay, kp, kd)
    ff = feedforward(model, lay, reference, sched, every=ff_every)
    tau_ff = ff.tau.copy()
    tau_ff[:, lay.root_dofs] = 0.0  # the root is never actuated
    # nominal servo targets of every reference step: PD about the reference + feed-forward
    ff_act = tau_ff @ lay.force_to_dof.T  # (N, nu) actuator forces
    base = sv.length(reference.qpos) + (sv.kv * sv.velocity(reference.qvel) + ff_act) / sv.kp
    # plan unit: one radian of joint angle (length = gear x angle); the PD stiffness turns it into
    # torque, so light segments (toes, hands) get gentle perturbations and the support chain
    # strong ones, in proportion to the inertia they move
    unit = np.sqrt(np.sum(lay.moment**2, axis=1))
    H = max(1, int(round(horizon / reference.dt)))
    S = int(samples)
    if nthread is None:
        nthread = min(os.cpu_count() or 1, S)
    planner = _Planner(
        model, sv, _Cost(model, reference, sched, run.monitor.c, lay, sv, W), base, unit,
        H=H, knots=knots, replan_every=replan_every, samples=S, noise=noise_a, iterations=iterations, rescue=rescue,
        nthread=int(nthread), seed=seed,
    )
    t_setup = time.perf_counter() - t_start

    m, d = model, run.data
    N = run.N
    run.monitor.start(d)
    cpf = lay.ctrl_per_force
    plan = np.zeros((H, model.nu))
    plan_t0 = 0
    pred_err = 0.0
    # Rollouts of random plans do diverge now and then: MuJoCo would print a warning for each and
    # append it to MUJOCO_LOG.TXT in the working directory. Count them instead while this runs
    # (the simulation's own divergence is still caught: the monitor reads the warning counters of
    # its MjData, which do not depend on this handler). The handler is process-wide: MuJoCo
    # warnings of other threads during the run are counted too, not printed.
    warned = [0]

    def _count(msg: str) -> None:
        warned[0] += 1

    prev_handler = mujoco.get_mju_user_warning()
    mujoco.set_mju_user_warning(_count)
    t_loop = time.perf_counter()
    try:
        with mujoco.rollout.Rollout(nthread=int(nthread)) as pool:
            for i in range(N):
                if run.begin_step(i, stop_on_failure):
                    break
                if S > 1 and i % replan_every == 0:
                    plan = planner(pool, d, i)
                    plan_t0 = i
                j = min(i - plan_t0, H - 1)
                tau = sv.force(base[i] + plan[j], d.qpos, d.qvel)
                np.multiply(tau, cpf, out=d.ctrl)
                run.torques[i] = tau
                mujoco.mj_step(m, d)
                run.store_contacts(i)
                if S > 1 and i - plan_t0 < H:
                    # the plan predicted this state (same law, same start state: round-off only)
                    pred_err = max(pred_err, float(np.max(np.abs(d.qpos - planner.pred[j]))))
    finally:
        mujoco.set_mju_user_warning(prev_handler)
    t_loop = time.perf_counter() - t_loop
    if np.any(d.qfrc_applied != 0) or np.any(d.xfrc_applied != 0):
        raise SimulationError("internal: the MPC tracker must not apply root forces")
    P = planner
    info: dict[str, Any] = {
        "replans": P.replans,
        "improved": P.improved / P.replans if P.replans else 0.0,
        "predicted_fail": P.all_failed,
        "rescues": P.rescues,
        "prediction_error": pred_err,
        "rollout_warnings": warned[0],
        "rollout_s": P.t_roll,
        "cost_s": P.t_cost,
        "setup_s": t_setup,
        "loop_s": t_loop,
        "steps_per_s": run.n / t_loop if t_loop > 0 else float("inf"),
        "rollout_steps": (P.replans * P.iterations + P.rescues) * S * H,
        "cost_mean": float(np.mean(P.costs)) if P.costs else float("nan"),
        "horizon_steps": H,
        "samples": S,
        "nthread": int(nthread),
        "weights": asdict(W),
        "kp": sv.kp,
        "kv": sv.kv,
    }
    return run.result("mpc", run.n, run.fail_step, run.reason, wall_s=time.perf_counter() - t_start, info=info)
