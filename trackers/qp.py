"""Contact-aware whole-body QP tracking controller (the default tracker).

Every ``ctrl_every`` simulation steps (default 3, i.e. 167 Hz at dt = 2 ms; the torques are held
in between) one QP is solved over

    x = [qacc (nv), tau (nu), beta (4 P)]

where ``beta >= 0`` are friction-pyramid coefficients at ``P`` support points: the corners of the
contact bodies' box geoms (lowest points of rounded geoms) within ``contact_tol`` of the floor,
for the bodies that the schedule puts in contact *and* that MuJoCo has touching the floor (a foot
hovering a few millimetres up cannot push), reduced to their convex hull in the floor plane. The
force at point ``p`` is ``f_p = G beta_p`` with the 4 generators of :func:`~.pd.pyramid`, friction
``mu_scale`` x MuJoCo's.

Constraints (hard):

* floating-base equations of motion, all ``nv`` rows: ``M qacc + c = B tau + Jc^T f``
  (``c = qfrc_bias - qfrc_passive``, ``B = moment.T``; the 6 root rows have no actuation);
* actuator limits ``force_lo <= tau <= force_hi``; ``beta >= 0``.

Objective (weighted least squares, :class:`QPWeights`), all targets PD at the acceleration
level, ``a* = a_ref + w^2 e + 2 zeta w e_dot`` with ``w = 2 pi f`` from :class:`QPGains`:

* pose: joint dofs' ``qacc`` toward the reference's (``e`` from ``mj_differentiatePos``);
* root position / orientation dofs likewise (weak: the CoM task places the body);
* centre of mass toward the reference CoM, written through the contact forces (exact given the
  equations of motion): ``sum_p f_p / m + g = a*_com``;
* angular momentum about the CoM damped toward zero: ``sum_p (p - com) x f_p = -k L`` (weak);
* no slip of each support point, ``J_p qacc + Jdot_p qvel = -k_v v_p`` (a foot on its heel or
  toes can still roll over them; a flat foot is held in all 6 directions). Soft but heavily
  weighted: as a hard constraint it can make the QP infeasible when the reference asks for more
  than friction or the torque limits allow;
* contact bodies not in stance (swing, or scheduled but not yet down): 6-D pose toward the
  reference pose, the reference foot moved vertically so that a scheduled foot's lowest point is
  2 mm into the floor (it lands and becomes stance) and a swing foot's is not below it, and
  by the capture-point error (sideways and, with a smaller gain, forward; in stance and in
  flight): foot placement, :class:`QPGains`;
* support anchoring (:class:`QPGains` ``anchor``, default 1): the CoM and root targets are moved
  horizontally by the low-passed (``anchor_tau``) offset of the stance feet from their reference
  positions, so the targets stay consistent with where the humanoid actually stands; the
  swing-foot targets by ``anchor_swing`` (0.8) of it, so each step homes toward the reference.
  Without it a few centimetres of foot-placement error made the world-frame CoM target
  unreachable within a stance and Bandai walks fell backward after 2-3 s. The offset is given
  back to the reference's path over ``anchor_home`` (2 s) so the humanoid does not keep a lag
  for the rest of the clip;
* optional stance-foot orientation task (``QPWeights.stance_rot``, off by default);
* small regularisation of ``tau / limit``, ``beta`` and ``qacc`` (also makes the Hessian
  positive definite, which DAQP requires).

Formulation: by default ``tau`` is substituted from the joint rows of the equations of motion
(``tau = B_J^-1 (M_J qacc + c_J - (Jc^T f)_J)``, exact when every joint dof has one actuator), so
the QP is over ``(beta, qacc)`` with the 6 root rows as equality constraints and the torque limits
as two-sided linear constraints: the same optimum with ``nu`` fewer variables, about 2x faster
(``eliminate_tau=False`` keeps all three blocks and the full ``nv`` equality rows; a test checks
that both agree). Eliminating ``qacc`` instead (``qacc = M^-1(...)``, bounds only) was tried and
rejected: light segments make that Hessian ill-conditioned (1e14) and DAQP's iterations cycle.
With DAQP the torque rows are first dropped (``relax_torque``, :meth:`QPController._solve_relaxed`):
``qacc`` is then affine in ``beta`` (one KKT solve with the root rows) and the QP is over ``beta >= 0``
alone; its optimum is kept where its torques are within the limits (then it is the full QP's
optimum: a test checks both), else the full QP runs. On Bandai walks the limits bind in under 1%
of the solves (runs 20%, CMU 3-13%). Session 12 (Bandai walk, 6 s, nv 66, one core, same-run
A/B): the relaxation, LAPACK's ``dgesv`` for the KKT solve, the reduced Hessian from the KKT
multipliers, ``B_J^-1`` as a row selection and the support-point Jacobians stacked took the
tracking loop from 1.31 to 1.13 s (build 0.57 -> 0.46 ms, solve 0.38 -> 0.29 ms per QP, and 0.58 ms
before the relaxation in an earlier run; a bare ``mj_step`` of the same 3001 steps 0.27 s).

Solver: DAQP (called directly for the two-sided rows of the default formulation, through
qpsolvers otherwise; ``solver=`` takes any installed qpsolvers name, e.g. ``"proxqp"``,
``"osqp"``). Why DAQP: the problem is small and dense (100-200 variables), and a dual
active-set method solves it exactly (equations of motion to ~1e-11; proxqp ~1e-6, OSQP's ADMM
~1e-2 at default tolerances) and fastest: on the physproj humanoid (nv = 60, nu = 54) the full
formulation took about 1.2 ms per solve in DAQP against 5 ms in proxqp and 4 ms in OSQP, and the
default one 0.7 ms.

The torques are applied through the actuators (``ctrl = tau / gain``) and MuJoCo resolves the
actual contacts; nothing is applied to the root.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import mujoco
import numpy as np
import daqp
import qpsolvers
from scipy.linalg.lapack import dgesv as _dgesv

from physproj.errors import SimulationError, UsageError

from .base import SAFE_QVEL, ModelLayout, TrackResult, _Run
from .contacts import ContactSchedule, contact_groups, floor_geoms, support_geometry, support_points, touching_floor
from .failure import FailureCriteria, forward_axis
from .pd import _skew, floor_friction, pyramid
from .reference import Reference, kinematics

__all__ = ["QPWeights", "QPGains", "QPSolution", "QPController", "track_qp"]


def flags_within(steps: np.ndarray, L: int) -> np.ndarray:
    """``(N, B)`` bool: ``out[i] = any(steps[i + 1 : i + 1 + L])`` (a flag turns on within ``L``
    steps after ``i``), through a cumulative count: O(N B)."""
    st = np.asarray(steps, bool)
    if L <= 0 or not st.size:
        return np.zeros_like(st)
    cs = np.concatenate([np.zeros((1, st.shape[1]), int), np.cumsum(st, axis=0)], axis=0)
    idx = np.arange(st.shape[0])
    return (cs[np.minimum(idx + 1 + L, st.shape[0])] - cs[np.minimum(idx + 1, st.shape[0])]) > 0


@dataclass(frozen=True)
class QPWeights:
    """Objective weights (dimensionless multipliers on squared acceleration errors, m/s^2 or rad/s^2).

    ``stance`` (no slip of the support points) was 300 until session 3: so stiff that it held
    the stance foot against the push-off (on a Bandai run the QP delivered 0.67 of body weight
    where the reference's CoM needed 0.89 and 1.37 with ``stance=30``). Measured on the two
    sweep sets of ``benchmarks/bench_tracking_sweep.py`` (clips tracked to the end, mean tracked
    fraction, mean deviation of the tracked): 300: 20/50 0.70 97 mm and 13/34 0.71 88 mm;
    50: 23/50 0.72 90 mm and 16/34 0.77 65 mm; 30: 21/50 0.71 82 mm and 15/34 0.76 66 mm;
    10: 20/50. A lower pelvis-orientation weight restores the push-off too but loses balance
    (``root_rot`` 3: 15/50, 1: 18/50).

    ``com`` 100 -> 300 (session 4, with :class:`QPGains` ``step_adjust_forward`` 0.6 and
    ``flight_adjust``): on a Bandai run the pose task (all joints at weight 1) outvoted the CoM
    task: the QP pushed the body forward (-1 to -3 m/s^2) while the CoM task asked +8 to +15 to
    brake, and each stance added 0.3-0.5 m/s of speed until the root drifted off. Sets a / b of
    ``benchmarks/bench_tracking_sweep.py`` (tracked to the end, mean fraction): com 100 with the
    foot-placement changes 27/50 0.78; com 200: 28/50; 300: 28/50 0.78 and 22/34 0.87; 500:
    26/50; 1000: 20/50 (the pose then falls apart); com 300 without them 19/50.
    """

    pose: float = 1.0
    root_pos: float = 1.0
    root_rot: float = 10.0
    com: float = 300.0
    angmom: float = 0.05
    stance: float = 50.0
    swing: float = 30.0
    stance_rot: float = 0.0
    torque: float = 1e-4
    force: float = 1e-7
    qacc: float = 1e-6


@dataclass(frozen=True)
class QPGains:
    """Task PD frequencies (Hz) and damping ratio; ``stance_damping``, ``angmom`` in 1/s.

    ``step_adjust``: gain on the sideways (perpendicular to the root's heading) capture-point error
    ``(c - c_ref) + (v - v_ref) / w0`` (``w0 = sqrt(g / h_com)``) added to the swing-foot targets
    while another foot stands: foot placement, the only way to undo a lateral drift while walking
    (the ankles act only within the width of the foot). Capped at ``step_adjust_max`` metres; 0
    disables it. Without it the physproj humanoid's 10 s procedural walk fell after 5.5 s.
    Session 3 (``benchmarks/bench_tracking_sweep.py``, sets a / b, tracked to the end, mean
    fraction, mean deviation of the tracked): 0.5 / 0.25 m: 23/50 0.72 90 mm, 16/34 0.77 65 mm;
    1.0 / 0.25: 23/50 0.73 105 mm, 17/34 0.77 77 mm; 1.0 / 0.4 (default): 24/50 0.74 110 mm,
    19/34 0.78 88 mm; 1.5 / 0.25: 20/50, 15/34; 0.3 / 0.25: 20/50, 16/34. Catching more falls
    costs ~20 mm of deviation.
    ``step_adjust_forward``: the same along the heading. ``flight_adjust``: also adjust while no
    foot stands (the flight phase of a run, where a runner's next footfall is decided; the
    support height is then the floor). Session 4, both on, forward 0.6 (sets a / b, tracked to
    the end, mean fraction): 28/50 0.78 and 22/34 0.87 against 22/50 0.71 and 18/34 0.78 with
    forward 0 and stance-only adjustment (com 300 in both; forward 0.4: 28/50, 0.8: 28/50; flight
    alone with forward 0: 1/10 runs, forward 0.6 in stance only: 25/50). A runner that lands its
    foot behind the CoM cannot brake without pitching forward; stepping further ahead when too
    fast is the only way back (Raibert's foot placement).
    ``step_adjust_forward_run``: the forward gain where the reference runs (:func:`running_steps`:
    a flight phase, no contact body scheduled, within ``run_window`` seconds of the step, and the
    reference root's horizontal speed, averaged over that window, at least ``run_speed`` m/s);
    walks, jumps in place, hops and rolls keep ``step_adjust_forward``. Session 10: a run's stances
    added forward speed that the 0.6 gain's footfalls could not take back (the 10 runs of each
    sweep set: 2 + 5 tracked to the end; CoM and root gains, damping, stance and pose weights
    changed nothing there); 1.4 everywhere tracked 7 + 7 runs but made 6 walks and turns fall.
    Sweep sets a / b, tracked to the end (mean fraction), walks at 0.6: run gain 0.6 (before)
    27/50 (0.792) + 24/34 (0.869); 1.0: 30 + 24; 1.2: 32 + 25; 1.4: 34 + 27; 1.5: 36 + 27; 1.6:
    35 + 27; 1.8: 30 + 27 (all without the speed test); with ``run_speed`` 1.2 (runs move at
    1.8-3.7 m/s; without it the projection benchmark lost CMU 01_01, jumps at 0.7 m/s, and
    DeepMimic's roll, 0.65 m/s): **35/50 (0.857) + 27/34 (0.941)**. Mean deviation of the tracked
    clips 106 / 94 mm against 89 / 89 (runs are among them now).
    ``anchor``: fraction of the stance feet's horizontal offset from the reference added to the
    CoM, root and swing targets; ``anchor_tau``: its low-pass time constant (s);
    ``anchor_swing``: the fraction of that offset the swing-foot targets take (the CoM and root
    take all of it). Below 1 each step lands part of the way back toward the reference's
    footprint, so foot-placement errors decay instead of accumulating into drift (with 1 the
    targets follow the feet wherever they land). Measured on a 50-clip 4 s set (Bandai walks,
    runs, turns, dashes; CMU; MDM; DeepMimic), QP alone, clips tracked to the end / mean tracked
    fraction / mean deviation of the tracked ones: 1.0: 16-17 / 0.66 / 107 mm; 0.9: 21 / 0.70 /
    101 mm; 0.8: 20 / 0.70 / 95-97 mm (twice); 0.65: 17 / 0.69 / 84 mm; 0.5: 18 / 0.71 / 96 mm;
    0: 16 / 0.69 / 74 mm.
    ``anchor_home`` (s; 0: off): where the reference travels (its root's horizontal speed over
    ``run_window`` either side at least ``home_speed``, m/s; not in get-ups, kicks or turns on the
    spot, where the offset is the body's place over its supports), the anchor is given back to
    the reference's path with this time constant, ``offset = anchor (a - h)`` with ``h`` the anchor ``a`` low-passed over
    ``anchor_home``: a step that lands off is followed at once (balance), and the body walks back
    onto the reference's path over the next seconds instead of keeping the offset for the rest
    of the clip (a Bandai walk that fell 0.6 m behind at 1 s: over its first 4 s 371 mm deviation
    without, 25 mm with 2 s; single clips go both ways, the whole 5.5 s of that walk 51 mm
    without and 122 mm with, the homing overshooting by up to 0.13 m: judge it on the sets). Session 19, sweep sets a / b / c (tracked to the end, mean fraction, deviation of
    the tracked): 0: 34 / 27 / 8, 0.851 / 0.939 / 0.901, 98 / 78 / 138 mm; **2 s**: 32 / 27 / 9,
    0.851 / 0.950 / 0.916, 69 / 63 / 127 mm; 4 s: 32 on set a, 70 mm; 0.5 and 1 s oscillate (91,
    47 mm on that walk). ``anchor`` 0.7 instead (the same fraction of the offset given back at
    every time scale): 32 on a, 66 mm; 0.5: 31, 76 mm.
    ``pose_ff``: scale of the reference joint accelerations in the pose task (1: full
    feed-forward). Session 4 (sets a / b, tracked to the end; 64 samples of the example diffusion
    model, ``examples/diffusion_physdiff.py``): 1.0: 27/50, 23/34, 8/64; 0.5: 29/50, 21/34, 10/64;
    0: 26/50, 19/34, 13/64. Mocap's accelerations are measurements and help; a generated clip's
    are noise (up to 40 rad/s^2 on a standing sample) and the pose task then outvotes the CoM
    task: pass ``QPGains(pose_ff=0)`` for generated motion.
    ``early_contact`` (s): a contact body that MuJoCo has touching the floor up to this long
    before its scheduled landing is supported (stance) at once: a foot that lands early (the body
    runs lower than the reference) otherwise stays a swing foot whose floor forces the QP does not
    model. 0: the schedule alone decides. Measured (clips tracked to the end, 0.1 s vs 0): the
    19-clip projection benchmark 10 vs 8, a 26-clip locomotion set 12 vs 11, 28 more Bandai
    walks 14 vs 16, 14 procedural walks 3 vs 6: a wash within the noise of single clips; kept on
    because the QP then models the floor forces that act.
    """

    pose: float = 4.0
    root: float = 2.0
    com: float = 1.5
    swing: float = 4.0
    zeta: float = 1.0
    stance_damping: float = 20.0
    angmom: float = 5.0
    step_adjust: float = 1.0
    step_adjust_max: float = 0.4
    step_adjust_forward: float = 0.6
    step_adjust_forward_run: float = 1.5
    run_window: float = 0.4
    run_speed: float = 1.2
    anchor: float = 1.0
    anchor_tau: float = 0.1
    anchor_swing: float = 0.8
    anchor_home: float = 2.0
    home_speed: float = 0.5
    early_contact: float = 0.1
    flight_adjust: bool = True
    pose_ff: float = 1.0

    def kp_kd(self, f: float) -> tuple[float, float]:
        w = 2 * np.pi * f
        return w * w, 2 * self.zeta * w

    @classmethod
    def generated(cls, **changes: Any) -> "QPGains":
        """Gains for generated (diffusion) motion: ``pose_ff=0`` (its reference accelerations are
        noise) and swing feet at 8 Hz instead of 4 (a generated stance foot often hovers a
        centimetre or two up and slides; landing it fast keeps the body from falling over the
        other foot); no path homing (``anchor_home=0``: a generated clip's path need not be one its
        steps can walk; set g, 26 generated clips: 2 tracked without, 1 with 2 s). Session 6, the
        64 samples of ``examples/diffusion_physdiff.py``, tracked to
        the end post hoc: 9 with ``pose_ff=0`` alone, 17 / 27 / 24 with swing 6 / 8 / 10 Hz; the
        PhysDiff schedule's Phys-Err -9.3 % instead of -6.9 %. On mocap the default stays: swing
        8 Hz tracked 28/50 + 25/34 sweep clips against 27/50 + 24/34 but moved the tracked clips'
        mean deviation from 89 / 89 to 142 / 128 mm; on the shared MDM outputs (48 clips of up
        to 6 s) 1 against 0 tracked. ``changes`` override fields."""
        return replace(cls(pose_ff=0.0, swing=8.0, anchor_home=0.0), **changes)


@dataclass(frozen=True, eq=False)
class QPSolution:
    """One solved QP.

    Attributes:
        qacc: ``(nv,)``; tau: ``(nu,)`` actuator forces; beta: ``(4 P,)`` pyramid coefficients.
        forces: ``(P, 3)`` world contact forces at ``points (P, 3)`` on bodies ``point_bodies (P,)``.
        stance: ``(B,)`` bool, contact bodies treated as stance in this solve.
        eom_residual: max abs of ``M qacc + c - B tau - Jc^T f`` with the matrices of the QP.
        solve_s: solver time; build_s: time to build the matrices.
        status: "optimal" or "failed" (then ``tau`` falls back to the previous solve's).
    """

    qacc: np.ndarray
    tau: np.ndarray
    beta: np.ndarray
    forces: np.ndarray
    points: np.ndarray
    point_bodies: np.ndarray
    stance: np.ndarray
    eom_residual: float
    solve_s: float
    build_s: float
    status: str


def running_steps(steps: np.ndarray, dt: float, window: float, speed: np.ndarray | None = None, min_speed: float = 0.0) -> np.ndarray:
    """``(N,)`` bool: where the reference runs. A flight phase (no contact body scheduled) of the
    schedule ``steps (N, B)`` lies within ``window`` seconds of simulation step ``i`` and, when
    ``speed (N,)`` (the reference root's horizontal speed, m/s) is given, its mean over the same
    window is at least ``min_speed``: jumps in place, hops and rolls have flight phases too, and
    the run forward gain of :class:`QPGains` (``step_adjust_forward_run``) is for runs."""
    flight = ~np.asarray(steps, bool).any(axis=1)
    L = int(round(window / dt)) if window > 0 else 0
    out = flight
    if L and flight.any():
        from scipy.ndimage import maximum_filter1d

        out = maximum_filter1d(flight.astype(np.uint8), size=2 * L + 1, mode="nearest").astype(bool)
    if speed is not None and min_speed > 0:
        out = out & travelling_steps(speed, dt, window, min_speed)
    return out


def travelling_steps(speed: np.ndarray, dt: float, window: float, min_speed: float) -> np.ndarray:
    """``(N,)`` bool: the reference root's horizontal ``speed (N,)`` (m/s), averaged over
    ``window`` seconds either side of each step, is at least ``min_speed``: where the reference
    goes somewhere (walks, runs), as opposed to getting up, kicking or turning on the spot."""
    sp = np.asarray(speed, float)
    L = int(round(window / dt)) if window > 0 else 0
    if L:
        from scipy.ndimage import uniform_filter1d

        sp = uniform_filter1d(sp, size=2 * L + 1, mode="nearest")
    return sp >= min_speed


def _rot_err(q_ref: np.ndarray, q: np.ndarray, R: np.ndarray) -> np.ndarray:
    """World-frame rotation vector taking orientation ``q`` to ``q_ref``."""
    res = np.zeros(3)
    mujoco.mju_subQuat(res, q_ref, q)  # q * quat(res) = q_ref, res in q's frame
    return R @ res


@dataclass
class _RefCache:
    com: np.ndarray
    comvel: np.ndarray
    comacc: np.ndarray
    bpos: np.ndarray  # (K, B, 3)
    bquat: np.ndarray  # (K, B, 4)
    bvel: np.ndarray  # (K, B, 6) [ang; lin] world
    bacc: np.ndarray  # (K, B, 6)
    steps: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))


class QPController:
    """The whole-body QP (module docstring): :meth:`solve` one state at a time.

    Precomputes the reference CoM and contact-body trajectories at the control steps. Stateless
    across calls except ``tau_prev``, the torques reused when a solve fails.
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        layout: ModelLayout,
        reference: Reference,
        schedule: ContactSchedule,
        *,
        weights: QPWeights | None = None,
        gains: QPGains | None = None,
        solver: str = "daqp",
        contact_tol: float = 0.005,
        mu_scale: float = 0.8,
        ctrl_every: int = 3,
        eliminate_tau: bool = True,
        relax_torque: bool = True,
    ) -> None:
        if solver not in qpsolvers.available_solvers:
            choices = ", ".join(qpsolvers.available_solvers)
            raise UsageError(f"QP solver {solver!r} is not available; choose one of: {choices}")
        self.m = model
        self.lay = layout
        self.ref = reference
        self.sched = schedule
        self.w = weights or QPWeights()
        self.g = gains or QPGains()
        root_speed = np.linalg.norm(np.asarray(reference.qvel)[:, list(layout.root_dofs[:2])], axis=1)
        self.running = running_steps(schedule.steps, reference.dt, self.g.run_window, root_speed, self.g.run_speed)
        # where the path homing acts (QPGains.anchor_home, home_speed): the reference travels
        self.homing = travelling_steps(root_speed, reference.dt, self.g.run_window, self.g.home_speed)
        self.solver = solver
        self.tol = float(contact_tol)
        self.ctrl_every = int(ctrl_every)
        self.geo = support_geometry(model, schedule.body_ids)
        self.group = contact_groups(model, schedule.body_ids)
        # per geom: welded to the world (the floor's side of a contact), and its body's group
        self._geom_floor = floor_geoms(model)
        self._geom_group = self.group[model.geom_bodyid]
        self.G = pyramid(mu_scale * floor_friction(model, schedule.body_ids))
        self.rxg = np.stack([-_skew(g) for g in self.G.T])  # r x g_k = rxg[k] @ r
        nv, nu = model.nv, model.nu
        self.nv, self.nu = nv, nu
        self.B = layout.moment.T  # (nv, nu)
        # the CoM task is about the humanoid (the root's subtree), not any other body in the model
        self.mass = float(model.body_subtreemass[layout.root_body])
        self.lo = layout.force_lo
        self.hi = layout.force_hi
        lim = np.maximum(np.abs(self.lo), np.abs(self.hi))
        self.tau_scale = np.where(np.isfinite(lim) & (lim > 0), lim, 100.0)
        # the torque regularisation's diagonal weights
        self._wt = self.w.torque / self.tau_scale**2
        self._sqrt_wt = np.sqrt(self._wt)
        self._M = np.zeros((nv, nv))
        self._jacr = np.zeros((3, nv))
        self._jdr = np.zeros((3, nv))
        self._J6 = np.zeros((6, nv))
        self._Jd6 = np.zeros((6, nv))
        self._dq = np.zeros(nv)
        self.tau_prev = np.zeros(nu)
        self._anchor: np.ndarray | None = None
        # the anchor's low-pass factor per control step (QPGains.anchor_tau)
        self._anchor_alpha = min(1.0, self.ctrl_every * reference.dt / max(self.g.anchor_tau, 1e-9))
        # the part of the anchor given back to the reference's path (QPGains.anchor_home)
        self._home = np.zeros(2)
        self._home_alpha = min(1.0, self.ctrl_every * reference.dt / self.g.anchor_home) if self.g.anchor_home > 0 else 0.0
        self._com_cache: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._bounds_cache: dict[int, tuple[np.ndarray, ...]] = {}
        self.nb = len(schedule.body_ids)
        # flags "landing within early_contact seconds" (see QPGains.early_contact)
        self._soon = flags_within(schedule.steps, int(round(self.g.early_contact / reference.dt)))
        # which root-body axis is "forward" (skeletons differ: Bandai's pelvis x is vertical)
        kin = kinematics(model, reference.qpos_frames)
        Rr = kin.xmat[:, layout.root_body]
        vr = np.gradient(kin.xpos[:, layout.root_body], 1.0 / reference.fps, axis=0) if reference.num_frames > 1 else np.zeros((1, 3))
        self.fwd_axis, self.fwd_sign = forward_axis(Rr, vr)
        # tau elimination needs every joint dof driven by exactly one actuator (square, invertible
        # actuation of the joint rows); otherwise the full formulation is used
        self.eliminate_tau = bool(eliminate_tau)
        # try the QP without its torque rows first (:meth:`_solve_relaxed`; DAQP only)
        self.relax_torque = bool(relax_torque)
        self.relaxed_solves = 0
        Bj = self.B[layout.joint_dofs]
        if self.eliminate_tau:
            if Bj.shape[0] == Bj.shape[1] and np.linalg.matrix_rank(Bj) == nu:
                self._Binv = np.linalg.inv(Bj)
                # the usual case (one actuator per joint dof, gear g): Binv is a scaled
                # permutation and Binv @ X[Jd] is a row selection of X, scaled by 1 / g
                nz = np.abs(self._Binv) > 1e-12 * np.abs(self._Binv).max()
                if np.all(nz.sum(axis=1) == 1):
                    col = nz.argmax(axis=1)
                    self._binv_rows = np.asarray(layout.joint_dofs)[col]
                    sc = self._Binv[np.arange(nu), col]
                    self._binv_scale = None if np.all(sc == 1.0) else sc
                else:
                    self._binv_rows = None
            else:
                self.eliminate_tau = False
        # per-dof joint-space task gains and weights (pose for joints, root position/orientation)
        kp, kd = self.g.kp_kd(self.g.pose)
        krp, krd = self.g.kp_kd(self.g.root)
        rd = layout.root_dofs
        self._kp_joint = np.full(nv, kp)
        self._kd_joint = np.full(nv, kd)
        self._kp_joint[rd], self._kd_joint[rd] = krp, krd
        self._w_joint = np.full(nv, self.w.pose)
        self._w_joint[rd[:3]] = self.w.root_pos
        self._w_joint[rd[3:]] = self.w.root_rot
        # reference lowest-point heights per step, for grounding the foot targets
        self.ref_low = schedule.heights[reference.frame_of_step(np.arange(reference.num_steps))]
        self.cache = self._reference_cache()

    # ------------------------------------------------------------------ reference quantities
    def _reference_cache(self) -> _RefCache:
        m, ref = self.m, self.ref
        steps = np.arange(0, ref.num_steps, self.ctrl_every)
        K, Bn = len(steps), self.nb
        d = mujoco.MjData(m)
        com = np.zeros((K, 3))
        comvel = np.zeros((K, 3))
        bpos = np.zeros((K, Bn, 3))
        bquat = np.zeros((K, Bn, 4))
        bvel = np.zeros((K, Bn, 6))
        rb = self.lay.root_body
        v6 = np.zeros(6)
        for n, i in enumerate(steps):
            d.qpos[:] = ref.qpos[i]
            d.qvel[:] = ref.qvel[i]
            mujoco.mj_kinematics(m, d)
            mujoco.mj_comPos(m, d)
            mujoco.mj_comVel(m, d)
            mujoco.mj_subtreeVel(m, d)
            com[n] = d.subtree_com[rb]
            comvel[n] = d.subtree_linvel[rb]
            for k, b in enumerate(self.sched.body_ids):
                bpos[n, k] = d.xpos[b]
                bquat[n, k] = d.xquat[b]
                mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_BODY, int(b), v6, 0)
                bvel[n, k] = v6
        h = self.ctrl_every * ref.dt
        comacc = np.gradient(comvel, h, axis=0) if K > 1 else np.zeros_like(comvel)
        bacc = np.gradient(bvel, h, axis=0) if K > 1 else np.zeros_like(bvel)
        return _RefCache(com, comvel, comacc, bpos, bquat, bvel, bacc, steps)

    def _com_rows(self, P: int) -> tuple[np.ndarray, np.ndarray]:
        """``(A (3, 4P), A^T A)``: the net contact force over the mass, ``A beta = sum_p f_p / m``
        (cached per ``P``: it depends on nothing else)."""
        out = self._com_cache.get(P)
        if out is None:
            A = np.tile(self.G, P) / self.mass
            out = self._com_cache[P] = (A, A.T @ A)
        return out

    def _touching(self, d: mujoco.MjData) -> np.ndarray:
        """``(B,)`` bool: contact bodies (with descendants) touching the floor (a MuJoCo contact
        closer than 1 mm: the reference's feet start exactly at z = 0, distance -0.0)."""
        out = np.zeros(self.nb, bool)
        col = self._geom_group[touching_floor(d, self._geom_floor)]
        out[col[col < self.nb]] = True
        return out

    def _anchor_offset(self, d: mujoco.MjData, stance: np.ndarray, kc: int, i: int) -> np.ndarray:
        """``(2,)`` horizontal offset added to the CoM, root and swing-foot targets: ``anchor`` x the
        low-passed offset of the stance feet from their reference positions."""
        g = self.g
        if g.anchor <= 0:
            return np.zeros(2)
        if stance.any():
            ids = self.sched.body_ids[stance]
            # the mean as np.mean computes it (sum, then one division), without its overhead
            meas = np.add.reduce(d.xpos[ids] - self.cache.bpos[kc][stance], axis=0)[:2] / len(ids)
            if self._anchor is None:
                self._anchor = meas.copy()
            else:
                self._anchor += self._anchor_alpha * (meas - self._anchor)
        if self._anchor is None:
            return np.zeros(2)
        if self._home_alpha:
            if self.homing[i]:
                self._home += self._home_alpha * (self._anchor - self._home)
            return g.anchor * (self._anchor - self._home)
        return g.anchor * self._anchor

    # ------------------------------------------------------------------ one QP
    def solve(self, data: mujoco.MjData, step: int) -> QPSolution:
        """Solve the QP for the state in ``data`` at simulation ``step``.

        Position- and velocity-dependent quantities must be current (``mj_step1`` or
        ``mj_forward`` on this state).
        """
        t0 = time.perf_counter()
        m, d, lay, w, g = self.m, data, self.lay, self.w, self.g
        nv, nu = self.nv, self.nu
        ref = self.ref
        i = min(int(step), ref.num_steps - 1)
        kc = min(i // self.ctrl_every, len(self.cache.steps) - 1)
        cache = self.cache

        mujoco.mj_subtreeVel(m, d)
        M = self._M
        mujoco.mj_fullM(m, d, M)
        c = d.qfrc_bias - d.qfrc_passive

        # support points of the scheduled bodies that MuJoCo has touching the floor (a foot
        # hovering a few millimetres up cannot push: it stays in landing mode until it touches)
        sched = self.sched.steps[i] | self._soon[i]
        touching = self._touching(d)
        pts, pbod, pgrp = support_points(m, d, self.geo, sched & touching, self.tol, hull=True)
        P = len(pts)
        nb4 = 4 * P
        stance = np.zeros(self.nb, bool)
        stance[pgrp] = True
        # the anchor measures where scheduled stance feet stand against the reference's; a foot
        # that landed early is still moving in the reference and would drag the targets along
        off = self._anchor_offset(d, stance & self.sched.steps[i], kc, i)

        # Objective over z = [beta (4P), qacc (nv)], written in place into one matrix: Hq/fq (the
        # qacc block) and Hb/fb (the beta block) are views; the torque term (diagonal, weights
        # self._wt) is added by the solve, where tau is known in terms of z.
        nz = nb4 + nv
        Hz = np.zeros((nz, nz))
        fz = np.zeros(nz)
        Hb, Hq = Hz[:nb4, :nb4], Hz[nb4:, nb4:]
        fb, fq = fz[:nb4], fz[nb4:]
        hz_diag = Hz.reshape(-1)[:: nz + 1]  # a view of the diagonal

        # ---- joint-space targets: pose (joints) and root
        dq = self._dq
        mujoco.mj_differentiatePos(m, dq, 1.0, d.qpos, ref.qpos[i])
        dq[lay.root_dofs[:2]] += off
        # reference glitches (a toe flipping in the data at 190 rad/s) are not chased: velocities
        # beyond SAFE_QVEL are clipped and their accelerations dropped
        vr = ref.qvel[i]
        wild = np.abs(vr) > SAFE_QVEL[1]
        if wild.any():
            dv = np.clip(vr, -SAFE_QVEL[1], SAFE_QVEL[1]) - d.qvel
            ar = np.where(wild, 0.0, ref.qacc[i])
        else:
            dv = vr - d.qvel
            ar = ref.qacc[i]
        kpv, kdv, wj = self._kp_joint, self._kd_joint, self._w_joint
        a_star = g.pose_ff * ar + kpv * dq + kdv * dv
        hz_diag[nb4:] += wj + w.qacc
        fq -= wj * a_star

        # ---- regularisation of tau (relative to the limits) and beta
        if P:
            hz_diag[:nb4] += w.force
            com = d.subtree_com[lay.root_body]
            comvel = d.subtree_linvel[lay.root_body]
            kcp, kcd = g.kp_kd(g.com)
            com_ref = cache.com[kc].copy()
            com_ref[:2] += off
            a_com = cache.comacc[kc] + kcp * (com_ref - com) + kcd * (cache.comvel[kc] - comvel)
            # CoM through the contact forces: sum f / m + gravity = a_com
            Acom, AcomTAcom = self._com_rows(P)
            bcom = a_com - lay.gravity
            Hb += w.com * AcomTAcom
            fb -= w.com * Acom.T @ bcom
            # angular momentum about the CoM: sum (p - com) x f = -k L
            Aam = np.einsum("kij,pj->ipk", self.rxg, pts - com).reshape(3, nb4)
            bam = -g.angmom * d.subtree_angmom[lay.root_body]
            Hb += w.angmom * Aam.T @ Aam
            fb -= w.angmom * Aam.T @ bam

        # ---- foot placement: swing targets shifted by the capture-point error
        step_shift = np.zeros(2)
        if g.step_adjust and (stance.any() or g.flight_adjust) and not stance.all():
            com = d.subtree_com[lay.root_body]
            h = max(float(com[2] - (np.add.reduce(pts[:, 2]) / P if P else 0.0)), 0.1)  # np.mean's arithmetic
            w0 = np.sqrt(-lay.gravity[2] / h) if lay.gravity[2] < 0 else 1.0
            dv_com = d.subtree_linvel[lay.root_body, :2] - cache.comvel[kc, :2]
            e_cp = (com[:2] - cache.com[kc, :2] - off) + dv_com / w0
            # sideways at full gain (perpendicular to the root's heading), forward at
            # step_adjust_forward: with the stance-only adjustment of session 3 a forward gain made
            # slow walks fall; with the flight phases adjusted too it keeps runs from speeding up
            fwd = self.fwd_sign * d.xmat[lay.root_body].reshape(3, 3)[:2, self.fwd_axis]
            fwd = fwd / max(float(np.linalg.norm(fwd)), 1e-9)
            side = np.array([-fwd[1], fwd[0]])
            k_fwd = g.step_adjust_forward_run if self.running[i] else g.step_adjust_forward
            step_shift = g.step_adjust * side * float(side @ e_cp) + k_fwd * fwd * float(fwd @ e_cp)
            nrm = float(np.linalg.norm(step_shift))
            if nrm > g.step_adjust_max:
                step_shift *= g.step_adjust_max / nrm

        # ---- body tasks: contact bodies not in stance track their (grounded) reference pose
        jacr, jdr = self._jacr, self._jdr
        body_J: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        qvel = d.qvel
        ksp, ksd = g.kp_kd(g.swing)
        for k, b in enumerate(self.sched.body_ids):
            if stance[k]:
                if w.stance_rot > 0:
                    # a stance foot keeps the reference's orientation (flat, or rolling on its heel
                    # or toes as the reference does): a foot tipped onto one edge cannot move its
                    # centre of pressure, and the humanoid topples over it
                    b = int(b)
                    mujoco.mj_jac(m, d, None, jacr, d.xpos[b], b)
                    mujoco.mj_jacDot(m, d, None, jdr, d.xpos[b], b)
                    e_rot = _rot_err(cache.bquat[kc, k], d.xquat[b], d.xmat[b].reshape(3, 3))
                    target = cache.bacc[kc, k, :3] + ksp * e_rot + ksd * (cache.bvel[kc, k, :3] - jacr @ qvel)
                    Hq += w.stance_rot * jacr.T @ jacr
                    fq -= w.stance_rot * jacr.T @ (target - jdr @ qvel)
                continue
            b = int(b)
            x = d.xpos[b]
            J, Jd = self._J6, self._Jd6  # (6, nv) [ang; lin], rows written by MuJoCo in place
            mujoco.mj_jac(m, d, J[3:], J[:3], x, b)
            mujoco.mj_jacDot(m, d, Jd[3:], Jd[:3], x, b)
            bias = np.concatenate((Jd[:3] @ qvel, Jd[3:] @ qvel))  # two 3-row products, as before (a 6-row one rounds differently)
            vel = J @ qvel
            pos_ref = cache.bpos[kc, k].copy()
            pos_ref[:2] += step_shift + g.anchor_swing * off
            low = self.ref_low[i, k]
            # ground the target: scheduled feet go down to (2 mm into) the floor, so that they
            # touch and become stance; swing feet not below it
            pos_ref[2] -= (low + 0.002) if sched[k] else min(low, 0.0)
            R = d.xmat[b].reshape(3, 3)
            e_rot = _rot_err(cache.bquat[kc, k], d.xquat[b], R)
            e_pos = pos_ref - x
            target = cache.bacc[kc, k] + ksp * np.concatenate((e_rot, e_pos)) + ksd * (cache.bvel[kc, k] - vel)
            Hq += w.swing * J.T @ J
            fq -= w.swing * J.T @ (target - bias)

        # ---- support points: contact Jacobian Jc^T G (nv, 4P), and no slip of each point in
        # contact, Jp qacc + Jdot_p qvel = -k v_p (only the touching points: a foot can still roll
        # over its heel or toes)
        JcTG = np.zeros((nv, nb4))
        if P:
            Jp = np.empty((P, 3, nv))
            Jdp = np.empty((P, 3, nv))
            for p in range(P):
                b = int(pbod[p])
                mujoco.mj_jac(m, d, Jp[p], None, pts[p], b)
                mujoco.mj_jacDot(m, d, Jdp[p], None, pts[p], b)
            J2 = Jp.reshape(3 * P, nv)
            target = -g.stance_damping * (J2 @ qvel) - Jdp.reshape(3 * P, nv) @ qvel
            Hq += w.stance * J2.T @ J2
            fq -= w.stance * J2.T @ target
            JcTG = (self.G.T @ Jp).transpose(2, 0, 1).reshape(nv, nb4)  # [n, 4p + k] = sum_i Jp[p, i, n] G[i, k]

        t1 = time.perf_counter()
        if self.eliminate_tau:
            ok, qacc, tau_x, beta_x = self._solve_eliminated(Hz, fz, M, c, JcTG, nb4)
        else:
            ok, qacc, tau_x, beta_x = self._solve_full(Hz, fz, M, c, JcTG, nb4)
        t2 = time.perf_counter()
        if ok:
            status = "optimal"
            # the solver meets the limits to its tolerance (~1e-9 relative); clip the round-off
            tau = np.clip(tau_x, self.lo, self.hi)
            beta = np.maximum(beta_x, 0.0)
        else:
            status = "failed"
            tau = self.tau_prev.copy()
            beta = np.zeros(nb4)
            qacc = np.full(nv, np.nan)
        self.tau_prev = tau.copy()
        forces = (self.G @ beta.reshape(P, 4).T).T if P else np.zeros((0, 3))
        eom = M @ qacc + c - self.B @ tau - JcTG @ beta
        return QPSolution(
            qacc=qacc,
            tau=tau,
            beta=beta.copy(),
            forces=forces,
            points=pts,
            point_bodies=pbod,
            stance=stance,
            eom_residual=float(np.max(np.abs(eom))) if ok else float("nan"),
            solve_s=t2 - t1,
            build_s=t1 - t0,
            status=status,
        )


    def _solve_full(self, Hz, fz, M, c, JcTG, nb4):
        """x = [qacc, tau, beta]; all nv rows of the equations of motion as equality constraints
        (``Hz``, ``fz``: the objective over ``[beta, qacc]`` without the torque term)."""
        nv, nu = self.nv, self.nu
        n = nv + nu + nb4
        H = np.zeros((n, n))
        H[:nv, :nv] = Hz[nb4:, nb4:]
        H[nv + nu :, nv + nu :] = Hz[:nb4, :nb4]
        dt = np.arange(nv, nv + nu)
        H[dt, dt] = self._wt
        f = np.r_[fz[nb4:], np.zeros(nu), fz[:nb4]]
        Aeq = np.hstack([M, -self.B, -JcTG])
        lb = np.r_[np.full(nv, -np.inf), self.lo, np.zeros(nb4)]
        ub = np.r_[np.full(nv, np.inf), self.hi, np.full(nb4, np.inf)]
        sol = qpsolvers.solve_problem(qpsolvers.Problem(H, f, None, None, Aeq, -c, lb, ub), solver=self.solver)
        ok = bool(sol.found) and sol.x is not None and bool(np.all(np.isfinite(sol.x)))
        if not ok:
            return False, None, None, None
        x = sol.x
        return True, x[:nv], x[nv : nv + self.nu], x[nv + self.nu :]

    def _solve_relaxed(self, H, f, Aeq, beq, nb4):
        """The QP of :meth:`_solve_eliminated` without its torque rows, solved over ``beta`` alone:
        ``z = [beta, qacc]``, and for a given ``beta`` the optimal ``qacc`` of the equality-constrained
        least squares (the 6 root rows) is affine, ``qacc = Q beta + q0``, from one KKT solve

            [[H_qq, E_q^T], [E_q, 0]] [qacc; lam] = [-H_qb beta - f_q; beq - E_b beta];

        substituted, the objective is a strictly convex quadratic in ``beta >= 0`` alone (4P
        variables with simple bounds: a few microseconds in DAQP instead of a dense problem of
        ``4P + nv`` variables and ``nu + 6`` rows). Where the resulting torques are within their
        limits this is the optimum of the full problem (its optimum relaxed, and feasible for it);
        the caller checks that and otherwise solves the full QP. ``H_qq`` keeps the pose task's
        diagonal, so the KKT matrix is well conditioned (unlike ``M^-1``, module docstring).
        Returns ``z``, or None where the solve fails."""
        nv = self.nv
        ne = Aeq.shape[0]
        Hbb, Hbq, Hqq = H[:nb4, :nb4], H[:nb4, nb4:], H[nb4:, nb4:]
        kkt = np.zeros((nv + ne, nv + ne))
        kkt[:nv, :nv] = Hqq
        kkt[:nv, nv:] = Aeq[:, nb4:].T
        kkt[nv:, :nv] = Aeq[:, nb4:]
        rhs = np.empty((nv + ne, nb4 + 1))
        rhs[:nv, :nb4] = -Hbq.T
        rhs[:nv, nb4] = -f[nb4:]
        rhs[nv:, :nb4] = -Aeq[:, :nb4]
        rhs[nv:, nb4] = beq
        _, _, X, info = _dgesv(kkt, rhs, overwrite_a=1, overwrite_b=1)
        if info != 0:
            return None
        Q, q0 = X[:nv, :nb4], X[:nv, nb4]
        z = np.empty(nb4 + nv)
        if nb4:
            # with the KKT rows (H_qq Q + E_q^T L = -H_qb^T, E_q Q = -E_b; likewise q0 and l0) the
            # reduced Hessian Q^T H_qq Q + H_bq Q + Q^T H_qb + H_bb is H_bb + H_bq Q + E_b^T L and
            # the reduced gradient f_b + H_bq q0 + Q^T (H_qq q0 + f_q) is f_b + H_bq q0 + E_b^T l0
            Eb = Aeq[:, :nb4]
            L, l0 = X[nv:, :nb4], X[nv:, nb4]
            Hr = Hbb + Hbq @ Q + Eb.T @ L
            Hr = 0.5 * (Hr + Hr.T)
            fr = f[:nb4] + Hbq @ q0 + Eb.T @ l0
            beta, _, flag, _ = daqp.solve(Hr, fr, *self._bounds_only(nb4))
            if flag <= 0 or not np.isfinite(beta).all():
                return None
            z[:nb4] = beta
            z[nb4:] = Q @ beta + q0
        else:
            z[:] = q0
        return z if np.isfinite(z).all() else None

    def _bounds_only(self, nb4: int) -> tuple[np.ndarray, ...]:
        """DAQP's ``(A, bupper, blower, sense)`` for ``beta >= 0`` alone (cached per size; DAQP
        does not write them)."""
        out = self._bounds_cache.get(nb4)
        if out is None:
            out = self._bounds_cache[nb4] = (np.zeros((0, nb4)), np.full(nb4, np.inf), np.zeros(nb4), np.zeros(nb4, dtype=np.intc))
        return out

    def _solve_eliminated(self, Hz, fz, M, c, JcTG, nb4):
        """z = [beta, qacc]; the joint rows of the equations of motion give tau exactly,

            tau = Binv (M_J qacc + c_J - (Jc^T G)_J beta) = T z + t0,

        the 6 root rows stay equality constraints and the torque limits become two-sided linear
        constraints ``lo - t0 <= T z <= hi - t0``. Same optimum as :meth:`_solve_full`, with
        ``nu`` fewer variables and ``nv - 6`` fewer equality constraints (about 2x faster in DAQP,
        whose dense setup dominates)."""
        nv, nu = self.nv, self.nu
        Jd, Rd = self.lay.joint_dofs, self.lay.root_dofs
        n = nb4 + nv
        T = np.empty((nu, n))
        rows = self._binv_rows
        if rows is not None:  # Binv a scaled permutation (__init__)
            np.take(M, rows, axis=0, out=T[:, nb4:])
            np.negative(JcTG[rows], out=T[:, :nb4])
            t0 = c[rows]
            if self._binv_scale is not None:
                T *= self._binv_scale[:, None]
                t0 = t0 * self._binv_scale
        else:
            Binv = self._Binv
            T[:, nb4:] = Binv @ M[Jd]
            T[:, :nb4] = -Binv @ JcTG[Jd]
            t0 = Binv @ c[Jd]
        H, f = Hz, fz  # completed in place
        wt = self._wt
        S = self._sqrt_wt[:, None] * T
        H += S.T @ S  # T^T diag(wt) T as one symmetric rank-k product (BLAS syrk)
        f += T.T @ (wt * t0 + 0.0)  # (+ 0.0: the zero linear torque term, as -0.0 -> 0.0 before)
        Aeq = np.empty((len(Rd), n))
        Aeq[:, :nb4] = -JcTG[Rd]
        Aeq[:, nb4:] = M[Rd]
        beq = -c[Rd]
        if self.solver == "daqp":
            if self.relax_torque:
                z = self._solve_relaxed(H, f, Aeq, beq, nb4)
                if z is not None:
                    tau = T @ z + t0
                    slack = 1e-9 * self.tau_scale
                    if np.all(tau >= self.lo - slack) and np.all(tau <= self.hi + slack):
                        self.relaxed_solves += 1
                        return True, z[nb4:], tau, z[:nb4]
            # DAQP directly: two-sided rows and simple bounds (beta >= 0, first in z) natively
            A = np.vstack([T, Aeq])
            bu = np.r_[np.full(nb4, np.inf), self.hi - t0, beq]
            bl = np.r_[np.zeros(nb4), self.lo - t0, beq]
            sense = np.zeros(nb4 + nu + len(Rd), dtype=np.intc)
            sense[nb4 + nu :] = 5  # equality
            z, _, flag, _ = daqp.solve(H, f, A, bu, bl, sense)
            ok = flag > 0 and bool(np.all(np.isfinite(z)))
        else:
            G = np.vstack([T, -T])
            h = np.r_[self.hi - t0, t0 - self.lo]
            fin = np.isfinite(h)
            lb = np.r_[np.zeros(nb4), np.full(nv, -np.inf)]
            ub = np.full(n, np.inf)
            prob = qpsolvers.Problem(H, f, G[fin], h[fin], Aeq, beq, lb, ub)
            sol = qpsolvers.solve_problem(prob, solver=self.solver)
            z = sol.x
            ok = bool(sol.found) and z is not None and bool(np.all(np.isfinite(z)))
        if not ok:
            return False, None, None, None
        return True, z[nb4:], T @ z + t0, z[:nb4]


def track_qp(
    model: mujoco.MjModel,
    reference: Reference,
    *,
    ctrl_every: int = 3,
    weights: QPWeights | None = None,
    gains: QPGains | None = None,
    solver: str = "daqp",
    contact_tol: float = 0.005,
    mu_scale: float = 0.8,
    contact_bodies: Sequence[str] | None = None,
    schedule: ContactSchedule | None = None,
    criteria: FailureCriteria | None = None,
    init_qpos: np.ndarray | None = None,
    init_qvel: np.ndarray | None = None,
    stop_on_failure: bool = True,
    record_contacts: bool = True,
    keep_solutions: bool = False,
    eliminate_tau: bool = True,
    relax_torque: bool = True,
    seed: int = 0,
) -> TrackResult:
    """Track with the whole-body QP (module docstring); residual-free.

    Args:
        ctrl_every: simulation steps per QP solve (torques held in between). 3 since session 4
            (sweep sets a / b, tracked to the end and the sets' summed wall time): 2 (250 Hz):
            27/50 + 23/34, 47.7 + 34.8 s; 3: 27/50 + 24/34, 35.6 + 22.5 s (a second run: 40.7 +
            24.4 s); 4: 26/50 + 22/34, 29.3 + 19.4 s.
        weights, gains: objective weights and task PD frequencies.
        solver: qpsolvers solver name.
        contact_tol: support points below this height (m) carry force.
        mu_scale: fraction of MuJoCo's friction coefficient used for the pyramid (margin).
        keep_solutions: store every :class:`QPSolution` in ``info["solutions"]``.
        eliminate_tau: solve the equivalent smaller QP with ``tau`` substituted from the joint rows
            of the equations of motion (:meth:`QPController._solve_eliminated`; needs one actuator
            per joint dof, else the full formulation is used).
        relax_torque: with DAQP and ``eliminate_tau``, first solve the QP without its torque rows
            over the contact forces alone (:meth:`QPController._solve_relaxed`) and keep it where
            its torques are within the limits (the same optimum); otherwise the full QP.
        Others as in :func:`~.pd.track_pd`; ``seed`` is accepted for the common interface (the
        method is deterministic).

    ``info``: ``solve_ms_mean``, ``solve_ms_max``, ``build_ms_mean``, ``qp_failures``,
    ``relaxed_solves`` (solves that the torque-free relaxation settled), ``eom_residual_max``,
    ``steps_per_s``, ``ctrl_every``.
    """
    del seed
    t_start = time.perf_counter()
    if ctrl_every < 1:
        raise UsageError(f"ctrl_every must be >= 1, got {ctrl_every}")
    run = _Run(
        model, reference, contact_bodies=contact_bodies, schedule=schedule, criteria=criteria,
        init_qpos=init_qpos, init_qvel=init_qvel, record_contacts=record_contacts,
    )
    ctl = QPController(
        model, run.layout, reference, run.schedule, weights=weights, gains=gains, solver=solver,
        contact_tol=contact_tol, mu_scale=mu_scale, ctrl_every=ctrl_every, eliminate_tau=eliminate_tau,
        relax_torque=relax_torque,
    )
    t_setup = time.perf_counter() - t_start
    m, d = model, run.data
    lay = run.layout
    N = run.N
    run.monitor.start(d)
    solve_t, build_t, eom_res = [], [], []
    failures = 0
    sols = [] if keep_solutions else None
    ctrl = d.ctrl
    cpf = lay.ctrl_per_force
    tau = np.zeros(model.nu)
    t_loop = time.perf_counter()
    for i in range(N):
        if run.begin_step(i, stop_on_failure):
            break
        if i % ctrl_every == 0:
            mujoco.mj_step1(m, d)
            sol = ctl.solve(d, i)
            solve_t.append(sol.solve_s)
            build_t.append(sol.build_s)
            if sol.status != "optimal":
                failures += 1
            else:
                eom_res.append(sol.eom_residual)
            if sols is not None:
                sols.append(sol)
            tau = sol.tau
            np.multiply(tau, cpf, out=ctrl)
            run.torques[i] = tau
            mujoco.mj_step2(m, d)
        else:
            run.torques[i] = tau
            mujoco.mj_step(m, d)
        run.store_contacts(i)
    t_loop = time.perf_counter() - t_loop
    if np.any(d.qfrc_applied != 0) or np.any(d.xfrc_applied != 0):
        raise SimulationError("internal: the QP tracker must not apply root forces")
    st = np.asarray(solve_t) if solve_t else np.zeros(1)
    bt = np.asarray(build_t) if build_t else np.zeros(1)
    info: dict[str, Any] = {
        "ctrl_every": ctrl_every,
        "solver": solver,
        "setup_s": t_setup,
        "loop_s": t_loop,
        "steps_per_s": run.n / t_loop if t_loop > 0 else float("inf"),
        "solves": len(solve_t),
        "solve_ms_mean": 1e3 * float(st.mean()),
        "solve_ms_max": 1e3 * float(st.max()),
        "build_ms_mean": 1e3 * float(bt.mean()),
        "qp_failures": failures,
        "relaxed_solves": ctl.relaxed_solves,
        "eom_residual_max": float(max(eom_res)) if eom_res else float("nan"),
    }
    if sols is not None:
        info["solutions"] = sols
    return run.result("qp", run.n, run.fail_step, run.reason, wall_s=time.perf_counter() - t_start, info=info)
