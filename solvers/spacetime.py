"""Spacetime trajectory optimisation of a floating-base MuJoCo humanoid with CasADi + Ipopt.

:func:`spacetime` finds the physically consistent motion closest to a kinematic reference over
one window of ``N`` frames at the solver rate ``options.fps`` (default 30 Hz: the reference is
resampled with :func:`physproj.qpos.resample_qpos`, slerp for quaternions; the contact schedule
takes the nearest reference frame). 30 Hz keeps a 1 s window at ~30 frames, which Ipopt solves in
seconds; 60 Hz halves the integration error of the semi-implicit scheme at twice the size.

Decision variables (per frame ``k``)
-----------------------------------
* ``d_k (nv)``: the configuration as an increment on the reference ``qb_k``: root position
  ``qb_pos + d[0:3]``, every quaternion (root, ball joints) ``qb_quat * gibbs(d_i)`` with
  ``gibbs(d) = normalize(1, d/2)``, hinges/slides ``qb + d``. Why this chart rather than
  quaternion variables with unit-norm constraints: it has exactly ``nv`` coordinates (no
  redundant directions, no norm constraints, no sign ambiguity), the quaternions are unit at every
  iterate (FK stays rigid while Ipopt is still infeasible), ``d`` is the rotation-vector
  deviation from the reference to second order (so the pose cost is simply ``|d|^2``), and the
  chart is smooth for all rotations within 180 degrees of the reference frame.
* ``v_k (nv)``: MuJoCo qvel (free joint: world linear, body angular).
* ``tau_k (nu)``: actuator forces, ``k < N - 1``, within the actuator force limits.
* ``lam_k (P, 4)``: the world-frame forces at the contact points, ``k < N - 1``, as weights on
  the 4 edges of the friction pyramid (:func:`pyramid_edges`): ``f = m g E lam``, ``lam >= 0``.
  The points are the 4 bottom corners of every box geom of each contact column (a contact body
  and its non-listed descendants, e.g. foot + toe), see :class:`ContactPoints`; a column without
  boxes (hands, knees, back: ``SpacetimeOptions.body_contacts``) touches at its spheres' and
  capsules' lowest points, ``world(centre) - r e_z``, and rolls without sliding: in stance the
  material point under it at frame ``k`` keeps its ``x, y`` to ``k + 1`` (a box corner is its own
  material point, so for boxes this is the no-slip above).

Constraints
-----------
* floating base (default since session 18, ``com_balance`` + ``angular_balance``): the 6 root rows
  are the centroidal momentum balance, ``m (w_{k+1} - w_k) / dt = sum f_k + m g`` and
  ``(l_{k+1} - l_k) / dt = sum (p_k - c_k) x f_k``, with the CoM half-step velocity
  ``w_{k+1} = (c_{k+1} - c_k) / dt`` and the step's angular momentum about the CoM ``l_{k+1}``
  (:func:`physproj.metrics.feasibility.angular_momentum`) as 6 more state variables: the
  scheme-free centroidal check of the metrics holds to the solver's tolerance, exact for a
  flight's parabola and a free spin at any rate (the whole-body kinematics with centroidal
  dynamics of Dai, Valenzuela and Tedrake, Humanoids 2014). The generalised rows below then hold
  for the joints only; their root rows differ from the centroidal ones by the central scheme's
  error (session 18: 0.0001-0.05 body weights on average on the DeepMimic list, the run and the
  backflip highest). With both options off, the generalised root rows as below (the
  pre-session-18 solver: 1e-10 by the generalised check, but the CoM 0.1-0.38 body weights off
  its force balance on 12 of 23 DeepMimic clips);
* dynamics, all ``nv`` rows (``k < N - 1``): ``rne(q_k, (v_k + v_{k+1}) / 2, a_k) - J_c^T f_k =
  moment^T tau_k`` with ``a_k = (v_{k+1} - v_k) / dt``; the 6 root rows have zero actuation, so
  the root wrench is carried by the contact forces alone. ``v_k`` is the velocity over
  ``[k-1, k]`` (the integration below), so this is the central second difference of the
  positions at frame ``k``: velocity ``(v_{k-1/2} + v_{k+1/2}) / 2``, acceleration
  ``(v_{k+1/2} - v_{k-1/2}) / dt``, exactly what :func:`physproj.metrics.finite_differences`
  recovers from the output ``qpos`` alone. (With the one-sided ``v_k`` the velocity-product
  terms were off by ``O(a dt)``: the independent check saw up to 1.2 body weights unexplained in
  the DeepMimic jump's flight, 5 % on average, at 30 Hz.) The contact-feasibility check of the
  output at its own rate therefore agrees with the solver to the solver's tolerance at every
  frame but the two ends, where the check's one-sided differences differ;
* semi-implicit Euler: ``q_{k+1} = q_k (+) v_{k+1} dt`` (quaternions:
  ``vec(conj(Q_{k+1}) Q_k exp(omega dt)) = 0``, which holds for both signs of ``Q_{k+1}``);
* contacts (:class:`ContactPlan`, from the schedule and the reference): in stance a column rests
  on the corners of one support box that the reference holds on the floor (a flat sole, or a
  heel/toe edge): they are at ``z = 0``, do not slide between consecutive stance frames, and are
  the only points that may carry force; every other point keeps ``z >= 0``;
* friction: the inscribed 4-sided pyramid ``|f_x| + |f_y| <= mu f_z`` (edges ``(+-mu, 0, 1)``,
  ``(0, +-mu, 1)`` on the circular cone of coefficient ``mu``: the pyramid the
  contact-feasibility check uses, so every solver force is one the check can reproduce; the
  axis-aligned square ``|f_x|, |f_y| <= mu / sqrt(2) f_z``, also inscribed in the cone, reaches
  outside the check's pyramid along the diagonals), exactly as the bounds ``lam >= 0`` (the
  conic hull of the edges is the pyramid): no constraint rows. (As 4 inequality rows per point
  on ``f``, with ``f`` free, the cone cost Ipopt 4 rows and 4 slacks per point and frame, and the
  rows of points off the floor stayed in the KKT system with infinite bounds: 2445 inequality
  rows for the DeepMimic jump, now 717.) Points off the floor carry ``lam = 0`` (fixed, so
  Ipopt removes them);
* joint limits (hinge/slide ranges as bounds, ball ranges as ``w^2 >= cos^2(range/2)``),
  actuator force limits as bounds; optionally the first state fixed (window continuity).

Objective (frame averages): ``w_pose |d_joints|^2 + w_root_pos |d_pos|^2 + w_root_rot |d_rot|^2
+ w_feet |p_c - p_c,ref|^2 + w_tau |tau/tau_s|^2 + w_dtau |(tau_{k+1} - tau_k)/tau_s|^2
+ w_force |f/(m g)|^2 + w_vel |v - v_ref|^2`` (``tau_s``: actuator force limit, or
``torque_scale`` where unlimited; ``p_c,ref``: reference contact points, heights clipped at 0,
on the floor where active; ``v_ref``: the reference's finite-difference velocities).

Exact first and second derivatives come from CasADi's AD: one stage is differentiated
symbolically (SX) and the stage Jacobians and Lagrangian Hessians are mapped over the window and
scattered into Ipopt's sparse matrices (see :meth:`SpacetimeProblem._build_nlp`). Ipopt runs with
MUMPS, ``print_level 0``, a monotone barrier from ``mu_init = 1e-2``. A built
:class:`SpacetimeProblem` depends only on the model, the contact points, ``N`` and the options
(the reference, schedule, contact plan and initial state are parameters and bounds), so
:mod:`.windows` reuses it across windows.

Clip ends: the independent check differentiates one-sidedly at a clip's first and last frames
(velocity ``v_{1/2}`` with frame 1's acceleration at ``q_0``; ``v_{N-3/2}`` with frame
``N-2``'s acceleration at ``q_{N-1}``). Two extra blocks of 6 root rows demand that those
wrenches, too, be carried by pyramid forces at the end frame's floor points (their own force
variables, ``info["end_forces"]``); a window whose first state is fixed (a continuation) or that
is not the clip's last (``solve(clip_end=False)``) switches its block off by bounds. Without
them a 0.8 s run showed 2 % of body weight unexplained on average, all of it at the two ends.

Cost at 30 Hz on one CPU core (2026-12 session 2, CPU time): the DeepMimic humanoid (34 DoF)
solves its 1.78 s jump in 28-50 Ipopt iterations, 6-10 s of CPU per clip-second (13 s in 1 s
windows, whence :mod:`.windows`' 2 s default); 20 Hz takes 5 s and 15 Hz 3 s per clip-second
(fewer frames and iterations). Measured split for the jump (edge-basis forces, 44 iterations,
14.4 s in Ipopt, idle machine): Lagrangian Hessians 4.8 s, constraint Jacobians 1.1 s, Ipopt's
search direction 6.8 s (MUMPS; the Hessian is indefinite, so most iterations factorise 2-3
times while Ipopt finds its inertia correction, the ``lg(rg)`` column of its log). With
``compile_flags="-O1"`` (:mod:`.compiled`, cached library) the Hessians take 1.7 s and the
Jacobians 0.35 s: 10.4 s in Ipopt, ~75 % of it MUMPS. Tried and rejected: a cost-only
(Gauss-Newton-like) Hessian (no convergence in 300 iterations), adaptive / other ``mu_init``
barrier rules, small ``bound_push`` (all 50-62 iterations, no faster); MUMPS orderings
(``mumps_pivot_order`` 0, 2-6: within 5 % of the default), ``mumps_pivtol`` 1e-8 (65
iterations), no MUMPS scaling (within noise), ``perturb_dec_fact`` 0.9 (115 iterations) or 0.6
with ``perturb_inc_fact`` 4 (41, within noise); ``tol = 1e-4`` (40 iterations instead of 44,
but the standing test's end-frame forces then miss the body weight by 9 %). MA27/MA57 are not
in this CasADi build's Ipopt. Compiled derivatives are cached per generated source, and the
retargeted humanoid's masses and foot boxes differ from clip to clip (DeepMimic jump, backflip,
run and walk: four different models), so the cache saves the compile only when the same clip
(or humanoid) is optimised again.
"""

from __future__ import annotations

import copy
import os
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import casadi as ca
import mujoco
import numpy as np

from physproj.errors import InputError, UsageError
from physproj.qpos import resample_qpos

from .dynamics import (
    _BALL,
    _FREE,
    ExternalForce,
    RigidBodyModel,
    quat_conj,
    quat_exp,
    quat_gibbs,
    quat_mul,
    rigid_body_model,
)
from .schedule import solve_refined

__all__ = [
    "SpacetimeOptions",
    "TrajOptResult",
    "FEASIBLE_STOP_TOL",
    "SpacetimeProblem",
    "ContactPoints",
    "spacetime",
    "contact_points",
    "ContactPlan",
    "contact_plan",
    "point_positions",
    "guard_points",
    "default_contact_bodies",
    "resample_schedule",
    "chart_coordinates",
    "pyramid_edges",
    "edge_weights",
    "DynamicsResidual",
    "dynamics_residual",
]


@dataclass(frozen=True)
class SpacetimeOptions:
    """Options of :func:`spacetime` (weights are dimensionless; see the module docstring).

    Attributes:
        fps: solver frame rate (Hz); the reference is resampled to it.
        friction: Coulomb coefficient ``mu`` of the cone the forces must lie in.
        w_pose, w_root_pos, w_root_rot, w_feet, w_tau, w_dtau, w_force, w_vel: objective weights.
        w_dforce: weight of the change of the friction-pyramid coefficients (body weights) from
            frame to frame, ``w_dforce |lambda_{k+1} - lambda_k|^2`` (0: off). 10 since session
            11: smooth contact forces a tracker can reproduce; ``trajopt+track`` (auto's trackers
            on the optimum) tracked 9 of the 10 clips of ``benchmarks/bench_trajopt.py`` with 10
            against 7 with 0 (the roll and the spin kick; the cartwheel neither).
        torque_scale: N m used to normalise torques of unlimited actuators.
        joint_limits: enforce joint ranges of limited joints.
        torque_limits: enforce actuator force ranges.
        max_iter, tol, constr_viol_tol: Ipopt settings (``constr_viol_tol`` is on the scaled
            constraints: dynamics rows in body weights, integration rows in rad/s or m/s).
        max_angular_step: bound on ``|omega_i| dt`` (rad) per component, keeps the exponential
            map in its accurate range and Ipopt away from wild steps.
        contact_tol: metres; a stance body rests on the corners of its support box that the
            reference holds within this of the lowest (see :class:`ContactPlan`).
        ipopt_options: extra Ipopt options (override the defaults above).
        compile_flags: ``None``: stage derivatives run in CasADi's SX virtual machine; e.g.
            ``"-O1"``: gcc-compiled with these flags, cached on disk per humanoid
            (:mod:`.compiled`: Hessian 2.8x, Jacobian 3.2x faster in the solve, but the first
            build of a humanoid compiles for ~2 minutes at 34 DoF, ``-O0`` ~30 s for 2x less).
            Default: ``$PHYSPROJ_TRAJOPT_COMPILE`` (unset: ``None``), so the CLI and
            :func:`physproj.project` can opt in without an API change.
        refine_rounds: rounds of contact-schedule refinement by the solve (:mod:`.schedule`:
            stance ends the optimum does not push on are released, swing frames it holds on
            the floor touch down, and the window is re-solved warm-started; 0: the reference's
            schedule as given). ``refine_release``: body weights below which a stance end is
            released; ``refine_touch``: metres within which a swing frame's lowest point touches.
        guard_geoms: keep every other collision geom above the floor too (:func:`guard_points`:
            sphere bottoms, capsule end-sphere bottoms, box corners; rows ``z >= 0``, no force).
            Without it only the contact columns' box corners are guarded, and an optimum may put
            a hand, knee or torso under the floor (session 17: the DeepMimic face-down get-up's
            optimum 488 mm deep).
        com_balance: replace the 3 root force rows of the dynamics by the centre of mass's own
            balance ``m (w_{k+1} - w_k) / dt = sum f_k + m g`` with ``w_{k+1} = (c_{k+1} - c_k) / dt``
            (3 more state variables per frame): the force balance of
            :func:`physproj.metrics.feasibility.com_force_balance`, which the generalised rows'
            central differences satisfy only as the rate grows.
        angular_balance: with ``com_balance``, replace the 3 root torque rows too, by the change of
            the angular momentum about the CoM, ``(l_{k+1} - l_k) / dt = sum (p - c_k) x f_k`` with
            ``l_{k+1}`` the angular momentum over the step from ``k`` to ``k + 1``
            (:func:`physproj.metrics.feasibility.angular_momentum`, 3 more state variables): the
            floating base then obeys the scheme-free centroidal check of the metrics exactly.
        body_contacts: :func:`physproj.projection.project`'s trajopt methods add the bodies the
            reference puts on the floor (hands, knees, back: the trackers'
            ``reference_contact_bodies``) as contact columns, each touching at its spheres' and
            capsules' lowest points, which roll without sliding (the material point under the
            contact keeps still over a step).

        ``guard_geoms``, ``com_balance``, ``angular_balance`` and ``body_contacts`` are on by
        default since session 18 (benchmarks/results/trajopt.md: with them the converged optima
        obey the centroidal check to ~1e-10 with nothing under the floor, and ``trajopt+track``
        tracked the 10 clips of the benchmark list as before; but 6 of the 23 DeepMimic clips,
        the contact-rich ones, stop at Ipopt's iteration limit, where all converged before: the
        angular rows stall the dual infeasibility); all four off is the pre-session-18 solver.
    """

    fps: float = 30.0
    friction: float = 1.0
    w_pose: float = 1.0
    w_root_pos: float = 10.0
    w_root_rot: float = 1.0
    w_feet: float = 10.0
    w_tau: float = 1e-3
    w_dtau: float = 1e-2
    w_force: float = 1e-4
    w_dforce: float = 10.0
    torque_scale: float = 100.0
    joint_limits: bool = True
    torque_limits: bool = True
    max_iter: int = 300
    tol: float = 1e-6
    constr_viol_tol: float = 1e-7
    max_angular_step: float = 1.5
    contact_tol: float = 0.02
    w_vel: float = 1e-3
    ipopt_options: Mapping[str, Any] = field(default_factory=dict)
    compile_flags: str | None = field(default_factory=lambda: os.environ.get("PHYSPROJ_TRAJOPT_COMPILE") or None)
    refine_rounds: int = 0
    refine_release: float = 0.02
    refine_touch: float = 0.003
    guard_geoms: bool = True
    com_balance: bool = True
    angular_balance: bool = True
    body_contacts: bool = True

    def __post_init__(self) -> None:
        if self.angular_balance and not self.com_balance:
            raise UsageError(
                "angular_balance=True needs com_balance=True (the angular momentum is about the CoM); "
                "for the generalised root rows set com_balance=False, angular_balance=False"
            )


@dataclass(frozen=True, eq=False)
class ContactPoints:
    """Where the contact bodies can touch the floor: the 4 bottom corners of each of their boxes;
    for a column without boxes (a hand, knee, the back) the lowest points of its spheres (1 each)
    and capsules (2: the end spheres), which stay below the geom's centre however it turns.

    Column ``c`` of a schedule is body ``bodies[c]`` together with its descendants that are not
    contact bodies themselves (a toe body counts for its foot, as in :mod:`physproj.trackers`).

    Attributes:
        bodies: ``(C,)`` contact body names (the schedule's columns).
        body_ids: ``(C,)`` their ids.
        point_body: ``(P,)`` body id of each point.
        point_group: ``(P,)`` schedule column of each point.
        point_box: ``(P,)`` box (index into ``box_geom``) of each point.
        local: ``(P, 3)`` body-frame positions.
        point_radius: ``(P,)`` 0 for a box corner; for a rounded contact (a sphere's centre, a
            capsule's end centre) its radius: the point that touches the floor is
            ``world(local) - radius e_z``, the geom's lowest point, wherever it rotates.
        box_geom: ``(B,)`` geom id of each support ("box"); a box's 4 points are consecutive, in
            order around the face (0 and 2 are a diagonal); a sphere has 1 point, a capsule 2.
        box_group: ``(B,)`` schedule column of each box; the first box of a column is its
            largest (the sole that carries the body when it is flat).
    """

    bodies: tuple[str, ...]
    body_ids: np.ndarray
    point_body: np.ndarray
    point_group: np.ndarray
    point_box: np.ndarray
    local: np.ndarray
    point_radius: np.ndarray
    box_geom: np.ndarray
    box_group: np.ndarray


@dataclass(frozen=True, eq=False)
class ContactPlan:
    """Per-frame contact constraints derived from the schedule and the reference.

    In a stance frame each column rests on ONE box (its *support*: the largest one unless another
    box of the column reaches lower than it by more than ``tol``), on the support's corners that
    the reference holds within ``tol`` of its lowest (a flat sole: 4, heel strike or toe-off:
    2, a single corner: 1). Those points are at ``z = 0`` and may carry force; with 4 of them
    only 3 get a ``z = 0`` row (the 4th is implied by the rigid box, and a redundant row would
    make the constraint Jacobian rank-deficient). No slip between frames ``k`` and ``k + 1``:
    point ``A`` (one active in both) keeps ``x, y`` and the direction ``A -> B`` (another one)
    keeps its yaw, 3 rows that fix a box whose active points are on the floor.

    Every other point keeps ``z >= 0`` (feet never below the floor) except where it lies within
    ``gap`` of an active point or of a point of a larger box of its column (a toe box's rear
    corners sit on the toe joint, next to the foot box's front corners): there the two rows would
    be (nearly) the same constraint, whose multipliers Ipopt cannot resolve, and the other point
    already guards the floor.

    Attributes:
        active: ``(N, P)`` points on the floor that may carry force.
        zeq: ``(N, P)`` points with a ``z = 0`` row (``active`` less implied corners).
        guard: ``(N, P)`` points with a ``z >= 0`` row.
        slip_a, slip_b: ``(N - 1, C)`` point indices of ``A`` and ``B`` (-1: none).
    """

    active: np.ndarray
    zeq: np.ndarray
    guard: np.ndarray
    slip_a: np.ndarray
    slip_b: np.ndarray


#: ``TrajOptResult.success`` for a solve that hit Ipopt's iteration limit: the largest violation
#: of any constraint (scaled rows: body weights, rad/s or m/s, m) at which its point still counts
FEASIBLE_STOP_TOL = 1e-6


@dataclass(frozen=True, eq=False)
class TrajOptResult:
    """Outcome of :func:`spacetime` (or of :func:`~physproj.solvers.windows.optimise_clip`).

    Attributes:
        qpos: ``(N, nq)`` optimised positions at ``qpos_fps``.
        qvel: ``(N, nv)`` velocities (``qpos[k] = qpos[k-1] (+) qvel[k] / qpos_fps``).
        qpos_fps: the solver rate (Hz).
        tau: ``(N - 1, nu)`` actuator forces, ``tau[k]`` acting over ``[k, k+1]``.
        contact_forces: ``(N - 1, P, 3)`` world forces (N) at the contact points.
        contact_positions: ``(N, P, 3)`` world positions of the contact points.
        contacts: ``(N, C)`` the schedule at the solver rate.
        contact_active: ``(N, P)`` contact points on the floor (``z = 0``, may carry force; see
            :class:`ContactPlan`).
        points: the :class:`ContactPoints`.
        iterations: Ipopt iterations (summed over windows).
        status: Ipopt return status (the worst window's, for stitched results).
        success: Ipopt converged, or stopped at its iteration limit at a feasible point (every
            constraint within :data:`FEASIBLE_STOP_TOL`: the dynamics, contacts and limits hold,
            only optimality is not certified; session 18: the centroidal optimum of the DeepMimic
            dance_a sits primal feasible to 1e-10 from iteration 80 on while Ipopt's dual
            infeasibility stalls at 6e-3 under a 1e4 Hessian regularisation); every window, for
            stitched results.
        solve_s: seconds in Ipopt (summed), build_s: seconds building the NLP(s).
        objective: final objective (summed over windows).
        info: extra diagnostics (per-window statuses for stitched results).
    """

    qpos: np.ndarray
    qvel: np.ndarray
    qpos_fps: float
    tau: np.ndarray
    contact_forces: np.ndarray
    contact_positions: np.ndarray
    contacts: np.ndarray
    contact_active: np.ndarray
    points: ContactPoints
    iterations: int
    status: str
    success: bool
    solve_s: float
    build_s: float
    objective: float
    info: dict = field(default_factory=dict)


# ---------------------------------------------------------------------------------------------
# model layout
# ---------------------------------------------------------------------------------------------


def _root_joint(model: mujoco.MjModel) -> int:
    free = [j for j in range(model.njnt) if model.jnt_type[j] == _FREE]
    if len(free) != 1 or model.jnt_bodyid[free[0]] == 0:
        raise UsageError(f"spacetime needs exactly one free joint (the root); the model has {len(free)}")
    if model.jnt_dofadr[free[0]] != 0:
        raise UsageError("spacetime needs the root free joint first (dofs 0..5)")
    return free[0]


def _actuation(model: mujoco.MjModel, torque_scale: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``moment (nu, nv)``, force bounds ``lo, hi (nu,)`` and normalising scales ``(nu,)``."""
    nu, nv = model.nu, model.nv
    moment = np.zeros((nu, nv))
    lo, hi = np.full(nu, -np.inf), np.full(nu, np.inf)
    for a in range(nu):
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_ACTUATOR, a) or f"#{a}"
        if (
            model.actuator_trntype[a] != mujoco.mjtTrn.mjTRN_JOINT
            or model.actuator_gaintype[a] != mujoco.mjtGain.mjGAIN_FIXED
            or model.actuator_biastype[a] != mujoco.mjtBias.mjBIAS_NONE
            or model.actuator_dyntype[a] != mujoco.mjtDyn.mjDYN_NONE
        ):
            raise UsageError(f"actuator {name}: spacetime needs motor actuators on joints; choose: motor")
        j = int(model.actuator_trnid[a, 0])
        adr = int(model.jnt_dofadr[j])
        gear = model.actuator_gear[a]
        if model.jnt_type[j] == _FREE:
            raise UsageError(f"actuator {name} drives the root free joint; the root must stay unactuated")
        if model.jnt_type[j] == _BALL:
            moment[a, adr : adr + 3] = gear[:3]
        else:
            moment[a, adr] = gear[0]
        gain = float(model.actuator_gainprm[a, 0])
        if model.actuator_ctrllimited[a]:
            l, h = sorted(model.actuator_ctrlrange[a] * gain)
            lo[a], hi[a] = max(lo[a], l), min(hi[a], h)
        if model.actuator_forcelimited[a]:
            l, h = model.actuator_forcerange[a]
            lo[a], hi[a] = max(lo[a], l), min(hi[a], h)
    lim = np.maximum(np.abs(lo), np.abs(hi))
    scale = np.where(np.isfinite(lim) & (lim > 0), lim, torque_scale)
    return moment, lo, hi, scale


_SIGNS = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)


def _geoms_of(model: mujoco.MjModel, body: int, *kinds: int) -> list[int]:
    """Geom ids of ``body`` whose type is one of ``kinds`` (``mjtGeom`` values)."""
    want = {int(k) for k in kinds}
    return [g for g in range(model.ngeom) if model.geom_bodyid[g] == body and int(model.geom_type[g]) in want]


def _geom_points(model: mujoco.MjModel, g: int) -> tuple[np.ndarray, float]:
    """``(points (K, 3), radius)`` in the body frame whose ``world - radius e_z`` are geom ``g``'s
    candidate lowest points: a box's 8 corners (radius 0), a sphere's centre, a capsule's two end
    centres (its radius); ``K = 0`` for other types."""
    G = mujoco.mjtGeom
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, model.geom_quat[g])
    R = R.reshape(3, 3)
    c, size, t = model.geom_pos[g], model.geom_size[g], int(model.geom_type[g])
    if t == int(G.mjGEOM_BOX):
        return c + (_SIGNS * size) @ R.T, 0.0
    if t == int(G.mjGEOM_SPHERE):
        return c[None, :].copy(), float(size[0])
    if t == int(G.mjGEOM_CAPSULE):
        return np.stack([c + R[:, 2] * size[1], c - R[:, 2] * size[1]]), float(size[0])
    return np.zeros((0, 3)), 0.0


def _geom_volume(model: mujoco.MjModel, g: int) -> float:
    r, h = float(model.geom_size[g][0]), float(model.geom_size[g][1])
    sphere = 4.0 / 3.0 * np.pi * r**3
    return sphere + (2.0 * np.pi * r * r * h if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_CAPSULE else 0.0)


def _groups(model: mujoco.MjModel, ids: Sequence[int]) -> np.ndarray:
    """``(nbody,)`` column of each body (itself or its nearest listed ancestor), ``-1`` for none."""
    pos = {int(b): k for k, b in enumerate(ids)}
    out = np.full(model.nbody, -1, dtype=np.int64)
    for b in range(1, model.nbody):
        p = b
        while p > 0 and p not in pos:
            p = int(model.body_parentid[p])
        if p > 0:
            out[b] = pos[p]
    return out


def default_contact_bodies(model: mujoco.MjModel) -> tuple[str, ...]:
    """The outermost bodies that carry box geoms (the feet of physproj humanoids; a toe box below
    a foot box is grouped with its foot), in body order."""
    box = mujoco.mjtGeom.mjGEOM_BOX
    boxed = sorted({int(model.geom_bodyid[g]) for g in range(model.ngeom) if model.geom_type[g] == box} - {0})
    out = []
    for b in boxed:
        p = int(model.body_parentid[b])
        while p > 0 and p not in boxed:
            p = int(model.body_parentid[p])
        if p <= 0:
            out.append(b)
    if not out:
        raise UsageError("no contact bodies: the model has no box geoms; pass contact_bodies=")
    return tuple(mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, b) or f"body{b}" for b in out)


def _corner_heights(
    model: mujoco.MjModel, data: mujoco.MjData, qpos: np.ndarray, body: int, corners: np.ndarray
) -> np.ndarray:
    """``(T, K)`` world heights of body-frame points ``corners (K, 3)`` of ``body`` over ``qpos (T, nq)``."""
    out = np.zeros((len(qpos), len(corners)))
    for k in range(len(qpos)):
        data.qpos[:] = qpos[k]
        mujoco.mj_kinematics(model, data)
        out[k] = data.xpos[body][2] + corners @ data.xmat[body].reshape(3, 3)[2]
    return out


def contact_points(
    model: mujoco.MjModel, bodies: Sequence[str], ref_qpos: np.ndarray | None = None, contacts: np.ndarray | None = None
) -> ContactPoints:
    """The bottom corners of the box geoms of each contact column, or its spheres' and capsules'
    lowest points where it has no box (see :class:`ContactPoints`).

    "Bottom" is the face lowest on average over the reference frames where the column is in
    stance (all frames if never; the geom's -z face without a reference).
    """
    ids = []
    for n in bodies:
        b = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, n)
        if b <= 0:
            valid = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, i) for i in range(1, model.nbody)]
            raise UsageError(f"unknown contact body {n!r}; choose from: {', '.join(map(str, valid))}")
        ids.append(b)
    group = _groups(model, ids)
    data = mujoco.MjData(model)
    G = mujoco.mjtGeom
    pb, pg, pbox, loc, rad, bgeom, bgroup = [], [], [], [], [], [], []
    for c, b in enumerate(ids):
        boxes = [g for bb in range(1, model.nbody) if group[bb] == c for g in _geoms_of(model, bb, G.mjGEOM_BOX)]
        if not boxes:  # a hand, knee or back: its spheres and capsules touch at their lowest points
            rounded = [g for bb in range(1, model.nbody) if group[bb] == c for g in _geoms_of(model, bb, G.mjGEOM_SPHERE, G.mjGEOM_CAPSULE)]
            if not rounded:
                raise UsageError(f"contact body {bodies[c]!r} has no box, sphere or capsule geom; spacetime contacts need one")
            rounded.sort(key=lambda g: -_geom_volume(model, g))
            for g in rounded:
                ends, r = _geom_points(model, g)
                for x in ends:
                    pb.append(int(model.geom_bodyid[g]))
                    pg.append(c)
                    pbox.append(len(bgeom))
                    loc.append(x)
                    rad.append(r)
                bgeom.append(g)
                bgroup.append(c)
            continue
        boxes.sort(key=lambda g: -float(np.prod(model.geom_size[g])))  # largest first: the main sole
        frames = None
        if ref_qpos is not None:
            frames = np.arange(len(ref_qpos))
            if contacts is not None and np.any(contacts[:, c]):
                frames = np.nonzero(contacts[:, c])[0]
        for g in boxes:
            body = int(model.geom_bodyid[g])
            corners = _geom_points(model, g)[0]  # body frame (8, 3)
            if frames is None:
                z = corners[:, 2]
            else:
                z = _corner_heights(model, data, ref_qpos[frames], body, corners).mean(axis=0)
            low = corners[np.argsort(z, kind="stable")[:4]]
            opp = int(np.argmax(np.linalg.norm(low - low[0], axis=1)))  # the diagonal partner of corner 0
            rest = [i for i in range(1, 4) if i != opp]
            low = low[[0, rest[0], opp, rest[1]]]
            for corner in low:
                pb.append(body)
                pg.append(c)
                pbox.append(len(bgeom))
                loc.append(corner)
                rad.append(0.0)
            bgeom.append(g)
            bgroup.append(c)
    return ContactPoints(
        bodies=tuple(bodies),
        body_ids=np.asarray(ids, np.int64),
        point_body=np.asarray(pb, np.int64),
        point_group=np.asarray(pg, np.int64),
        point_box=np.asarray(pbox, np.int64),
        local=np.asarray(loc, float).reshape(-1, 3),
        point_radius=np.asarray(rad, float),
        box_geom=np.asarray(bgeom, np.int64),
        box_group=np.asarray(bgroup, np.int64),
    )


def guard_points(model: mujoco.MjModel, points: ContactPoints) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(body (G,), local (G, 3), radius (G,))``: the points whose lowest surface points
    ``world(local) - radius e_z`` must stay above the floor (``SpacetimeOptions.guard_geoms``):
    every collision geom (:func:`physproj.metrics.geometry.collision_geoms`): a sphere's centre (its
    radius), a capsule's two end centres (its radius), a box's 8 corners (0; for the boxes that
    carry ``points``, the 4 that are not contact points). Other geom types (ellipsoid, cylinder,
    mesh) are not guarded."""
    from physproj.metrics.geometry import collision_geoms

    contact = {int(g): i for i, g in enumerate(points.box_geom)}
    body, local, radius = [], [], []
    for g in collision_geoms(model):
        g = int(g)
        pts, r = _geom_points(model, g)
        if g in contact:
            if r > 0:
                continue  # a rounded contact: its points are contact points, guarded by the plan
            # a contact box: its 4 contact points are guarded already, not its other corners
            own = points.local[points.point_box == contact[g]]
            pts = [x for x in pts if np.min(np.linalg.norm(own - x, axis=1)) > 1e-9]
        for x in pts:
            body.append(int(model.geom_bodyid[g]))
            local.append(np.asarray(x, float))
            radius.append(r)
    return np.asarray(body, np.int64), np.asarray(local, float).reshape(-1, 3), np.asarray(radius, float)


def column_lows(points: ContactPoints, positions: np.ndarray, columns: int) -> np.ndarray:
    """``(N, C)`` the lowest contact-point height of each schedule column in ``positions (N, P, 3)``
    (``+inf`` for a column without points)."""
    low = np.full((positions.shape[0], columns), np.inf)
    for c in range(columns):
        idx = np.flatnonzero(points.point_group == c)
        if len(idx):
            low[:, c] = positions[:, idx, 2].min(axis=1)
    return low


def point_positions(model: mujoco.MjModel, points: ContactPoints, qpos: np.ndarray) -> np.ndarray:
    """``(N, P, 3)`` world positions of the contact points for configurations ``qpos (N, nq)``."""
    data = mujoco.MjData(model)
    X = np.zeros((len(qpos), len(points.local), 3))
    for k in range(len(qpos)):
        data.qpos[:] = qpos[k]
        mujoco.mj_kinematics(model, data)
        for p in range(len(points.local)):
            b = points.point_body[p]
            X[k, p] = data.xpos[b] + data.xmat[b].reshape(3, 3) @ points.local[p]
    X[..., 2] -= points.point_radius[None, :]
    return X


def contact_plan(
    model: mujoco.MjModel,
    points: ContactPoints,
    ref_qpos: np.ndarray,
    schedule: np.ndarray,
    tol: float = 0.02,
    gap: float = 0.02,
    prefer: float = 0.005,
    positions: np.ndarray | None = None,
) -> ContactPlan:
    """The per-frame constraints of :class:`ContactPlan` for ``ref_qpos (N, nq)`` and ``schedule (N, C)``.

    A stance column rests on its first box (the sole) unless another of its boxes reaches lower
    by more than ``prefer`` (m): then on that one. (With a 2 cm margin a CMU foot whose toe box
    was 1.7 cm below the sole in the reference had to stand on a flat sole the toe joint's range
    could not fold the toe above: Ipopt reported the window infeasible.) Corners within ``tol``
    of the support box's lowest corner carry force. ``positions``: :func:`point_positions` of
    ``ref_qpos`` when the caller has them.
    """
    N, P, C = len(ref_qpos), len(points.local), len(points.bodies)
    X = point_positions(model, points, ref_qpos) if positions is None else positions  # reference world positions
    h = X[..., 2]
    active = np.zeros((N, P), bool)
    zeq = np.zeros((N, P), bool)
    support = np.full((N, C), -1, dtype=np.int64)
    for k in range(N):
        for c in range(C):
            if not schedule[k, c]:
                continue
            boxes = np.nonzero(points.box_group == c)[0]
            lows = np.array([h[k, points.point_box == i].min() for i in boxes])
            sup = boxes[0] if lows[0] <= lows.min() + prefer else boxes[int(np.argmin(lows))]
            idx = np.flatnonzero(points.point_box == sup)
            on = h[k, idx] <= h[k, idx].min() + tol
            active[k, idx] = on
            zeq[k, idx] = on
            if len(idx) == 4 and on.all():
                zeq[k, idx[3]] = False  # implied by corners 0, 1, 2 of a rigid box
            support[k, c] = sup
    # z >= 0 guards: not on an active point, not next to an active point or to a larger box's point
    guard = ~active
    dist = np.linalg.norm(X[:, :, None, :] - X[:, None, :, :], axis=-1)  # (N, P, P)
    same = points.point_group[:, None] == points.point_group[None, :]
    earlier = points.point_box[None, :] < points.point_box[:, None]  # [p, q]: q on a larger box than p
    near = (dist < gap) & same[None]
    guard &= ~np.any(near & active[:, None, :], axis=2)
    guard &= ~np.any(near & earlier[None], axis=2)
    slip_a = np.full((N - 1, C), -1, dtype=np.int64)
    slip_b = np.full((N - 1, C), -1, dtype=np.int64)
    for k in range(N - 1):
        for c in range(C):
            if support[k, c] < 0 or support[k, c] != support[k + 1, c]:
                continue
            common = np.nonzero(active[k] & active[k + 1] & (points.point_box == support[k, c]))[0]
            if len(common) == 0:
                continue
            a = common[0]
            slip_a[k, c] = a
            if len(common) > 1:
                slip_b[k, c] = common[int(np.argmax(np.linalg.norm(points.local[common] - points.local[a], axis=1)))]
    return ContactPlan(active=active, zeq=zeq, guard=guard, slip_a=slip_a, slip_b=slip_b)


def resample_schedule(contacts: np.ndarray, fps_in: float, fps_out: float, n_out: int) -> np.ndarray:
    """``contacts (T, C)`` bool at ``fps_in`` -> ``(n_out, C)`` at ``fps_out`` (nearest frame)."""
    idx = np.clip(np.rint(np.arange(n_out) / fps_out * fps_in).astype(int), 0, len(contacts) - 1)
    return np.asarray(contacts, bool)[idx]


def _quat_slots(model: mujoco.MjModel) -> list[tuple[int, int]]:
    """``(qpos address, dof address)`` of every quaternion (root rotation, ball joints)."""
    out = []
    for j in range(model.njnt):
        if model.jnt_type[j] == _FREE:
            out.append((int(model.jnt_qposadr[j]) + 3, int(model.jnt_dofadr[j]) + 3))
        elif model.jnt_type[j] == _BALL:
            out.append((int(model.jnt_qposadr[j]), int(model.jnt_dofadr[j])))
    return out


def _scalar_slots(model: mujoco.MjModel) -> list[tuple[int, int]]:
    """``(qpos address, dof address)`` of every scalar coordinate (root position, hinges, slides)."""
    out = []
    for j in range(model.njnt):
        qa, da = int(model.jnt_qposadr[j]), int(model.jnt_dofadr[j])
        if model.jnt_type[j] == _FREE:
            out += [(qa + i, da + i) for i in range(3)]
        elif model.jnt_type[j] != _BALL:
            out.append((qa, da))
    return out


def chart_coordinates(model: mujoco.MjModel, q_base: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Increments ``d (..., nv)`` with ``q = q_base [+] d`` (the chart of the module docstring)."""
    q_base = np.atleast_2d(np.asarray(q_base, float))
    q = np.atleast_2d(np.asarray(q, float))
    d = np.zeros((q.shape[0], model.nv))
    for qa, da in _scalar_slots(model):
        d[:, da] = q[:, qa] - q_base[:, qa]
    for qa, da in _quat_slots(model):
        for k in range(q.shape[0]):
            r = np.zeros(4)
            mujoco.mju_mulQuat(r, _conj(q_base[k, qa : qa + 4]), q[k, qa : qa + 4] / np.linalg.norm(q[k, qa : qa + 4]))
            if r[0] < 0:
                r = -r
            d[k, da : da + 3] = 2.0 * r[1:] / max(r[0], 1e-9)
    return d


def pyramid_edges(mu: float) -> np.ndarray:
    """``E (3, 4)``: the edges ``(+-mu, 0, 1)``, ``(0, +-mu, 1)`` of the friction pyramid.

    A point force is ``f = E lam`` with ``lam >= 0``: exactly the pyramid ``|f_x| + |f_y| <= mu f_z``
    (the conic hull of the edges), the one :mod:`physproj.metrics.feasibility` explains forces
    with. As bounds on ``lam`` it costs Ipopt no constraint rows (4 inequality rows and their
    slacks per point with ``f`` as the variable).
    """
    return np.array([[mu, -mu, 0.0, 0.0], [0.0, 0.0, mu, -mu], [1.0, 1.0, 1.0, 1.0]])


def edge_weights(f: np.ndarray, mu: float) -> np.ndarray:
    """``lam (..., 4) >= 0`` with ``pyramid_edges(mu) @ lam = f (..., 3)`` for ``f`` in the pyramid
    (the vertical remainder shared equally; outside it, ``f`` is projected in by clipping)."""
    a, b = f[..., 0] / mu, f[..., 1] / mu
    r = np.maximum(f[..., 2] - np.abs(a) - np.abs(b), 0.0) / 4.0
    return np.stack([np.maximum(a, 0) + r, np.maximum(-a, 0) + r, np.maximum(b, 0) + r, np.maximum(-b, 0) + r], axis=-1)


def _conj(q: np.ndarray) -> np.ndarray:
    return np.array([q[0], -q[1], -q[2], -q[3]])


# ---------------------------------------------------------------------------------------------
# the NLP
# ---------------------------------------------------------------------------------------------


class SpacetimeProblem:
    """The NLP for ``N`` frames of one model, built once and solved for many windows."""

    def __init__(self, model: mujoco.MjModel, points: ContactPoints, N: int, options: SpacetimeOptions):
        t0 = time.perf_counter()
        if N < 3:
            raise InputError(None, f"spacetime window has {N} frames at {options.fps} Hz; need at least 3")
        _root_joint(model)
        self.model, self.points, self.N, self.options = model, points, N, options
        self.rbm: RigidBodyModel = rigid_body_model(model)
        nq, nv, nu, P = model.nq, model.nv, model.nu, len(points.local)
        self.nq, self.nv, self.nu, self.P = nq, nv, nu, P
        self.dt = dt = 1.0 / options.fps
        self.weight = float(self.rbm.total_mass * np.linalg.norm(model.opt.gravity))
        self.moment, self.tau_lo, self.tau_hi, self.tau_scale = _actuation(model, options.torque_scale)
        self.quat_slots = _quat_slots(model)
        self.scalar_slots = _scalar_slots(model)
        self.ball_limits = [
            (int(model.jnt_qposadr[j]), float(model.jnt_range[j, 1]))
            for j in range(model.njnt)
            if model.jnt_type[j] == _BALL and model.jnt_limited[j] and options.joint_limits
        ]

        # ---- per-frame SX functions; x = (d, v) (2 nv), u = (tau / tau_scale, lam) (nu + 4P) with
        # lam the point forces' weights on the pyramid edges (f = weight E lam, see pyramid_edges)
        # the CoM half-step velocity w (com_balance) and angular momentum l / (m g) (angular_balance)
        self.ncx = ncx = (3 if options.com_balance else 0) + (3 if options.angular_balance else 0)
        nx, nuu = 2 * nv + ncx, nu + 4 * P
        self.nx, self.nuu = nx, nuu
        self.guard_body, self.guard_local, self.guard_radius = (
            guard_points(model, points) if options.guard_geoms else (np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros(0))
        )
        self.n_guard = n_guard = len(self.guard_body)
        mass_b = np.asarray(model.body_mass, float)
        com_bodies = [b for b in range(1, model.nbody) if mass_b[b] > 0]

        def com_of(kin_):  # (3,) world centre of mass
            return sum(mass_b[b] * self.rbm.point(kin_, b, model.body_ipos[b]) for b in com_bodies) / float(mass_b[com_bodies].sum())

        iquat = [np.zeros(9) for _ in com_bodies]
        for qi, b in zip(iquat, com_bodies):
            mujoco.mju_quat2Mat(qi, model.body_iquat[b])
        inertia = [ca.DM(q_.reshape(3, 3) @ np.diag(model.body_inertia[b]) @ q_.reshape(3, 3).T) for q_, b in zip(iquat, com_bodies)]

        def body_frames(kin_):  # (12 B,): each mass body's CoM (3) and body-frame rotation (9, column-major)
            return ca.vertcat(*[ca.vertcat(self.rbm.point(kin_, b, model.body_ipos[b]), ca.vec(kin_.xmat[b])) for b in com_bodies])

        def com_of_frames(bf):  # (3,) the CoM from body_frames' output
            return sum(float(mass_b[b]) * bf[12 * i : 12 * i + 3] for i, b in enumerate(com_bodies)) / float(mass_b[com_bodies].sum())

        def angular_momentum(bf_k, bf_n):  # (3,) about the CoM over the step (metrics.feasibility.angular_momentum), / (m g)
            ms = mass_b[com_bodies]
            Xk = [bf_k[12 * i : 12 * i + 3] for i in range(len(com_bodies))]
            Xn = [bf_n[12 * i : 12 * i + 3] for i in range(len(com_bodies))]
            ck, cn = com_of_frames(bf_k), com_of_frames(bf_n)
            L = ca.DM.zeros(3, 1)
            for i, m_ in enumerate(ms):
                Rk = ca.reshape(bf_k[12 * i + 3 : 12 * i + 12], 3, 3)
                Rn = ca.reshape(bf_n[12 * i + 3 : 12 * i + 12], 3, 3)
                # vee(E S - S E^T) with E = Rn Rk^T, S = tr(D) / 2 - Rk D Rk^T (D: body-frame inertia)
                E = ca.mtimes(Rn, Rk.T)
                B = ca.mtimes([Rn, inertia[i], Rk.T])
                M = 0.5 * float(model.body_inertia[com_bodies[i]].sum()) * (E - E.T) - (B - B.T)
                L = L + float(m_) * ca.cross(Xk[i] - ck, Xn[i] - cn) + ca.vertcat(M[2, 1], M[0, 2], M[1, 0])
            return L / (dt * self.weight)

        def lowest(kin_, bodies_, locals_, radii):  # world points ``world(local) - r e_z``
            return [self.rbm.point(kin_, int(b), loc) - ca.DM([0.0, 0.0, r]) for b, loc, r in zip(bodies_, locals_, radii)]

        def contact_world(kin_):  # (P,) the contact points, (3, 1) each
            return lowest(kin_, points.point_body, points.local, points.point_radius)

        def guard_z(kin_):  # (G,) heights of the guarded lowest points
            return ca.vertcat(*[p[2] for p in lowest(kin_, self.guard_body, self.guard_local, self.guard_radius)]) if n_guard else ca.SX(0, 1)
        self.edges = pyramid_edges(options.friction)
        E = ca.DM(self.edges)

        def forces(lam):  # (4P,) edge weights -> (3P,) world forces / weight
            return ca.vec(ca.mtimes(E, ca.reshape(lam, 4, P))) if P else ca.SX(0, 1)
        d, qb = ca.SX.sym("d", nv), ca.SX.sym("qb", nq)
        q = self._compose(qb, d)
        self.F_q = ca.Function("q", [d, qb], [q])
        kin = self.rbm.kinematics(q, normalize=False)
        pts = contact_world(kin)
        pts_v = ca.vertcat(*pts) if P else ca.SX(0, 1)
        lim = ca.vertcat(*[q[qa] ** 2 for qa, _ in self.ball_limits]) if self.ball_limits else ca.SX(0, 1)
        self.F_pts = ca.Function("pts", [d, qb], [pts_v, lim])
        self.F_guard = ca.Function("guard", [d, qb], [guard_z(kin)])
        # body frames of the rounded contact points' bodies (their rolling rows need the frame at k + 1)
        self.roll_bodies = sorted({int(b) for b, r in zip(points.point_body, points.point_radius) if r > 0})
        frames = [ca.vertcat(kin.xpos[b], ca.vec(kin.xmat[b])) for b in self.roll_bodies]
        self.F_frames = ca.Function("frames", [d, qb], [ca.vertcat(*frames) if frames else ca.SX(0, 1)])
        self.F_com = ca.Function("com", [d, qb], [com_of(kin)])
        self.F_bodies = ca.Function("bodies", [d, qb], [body_frames(kin)])
        self.F_angmom = ca.Function("angmom", [bf_a := ca.SX.sym("bfa", 12 * len(com_bodies)), bf_b := ca.SX.sym("bfb", 12 * len(com_bodies))],
                                    [angular_momentum(bf_a, bf_b)])

        wpose = np.full(nv, options.w_pose)
        wpose[0:3] = options.w_root_pos
        wpose[3:6] = options.w_root_rot

        def state_cost(x, pts_x, tgt, vref):
            dd, vv = x[:nv], x[nv : 2 * nv]
            pose = ca.dot(ca.DM(wpose), dd * dd)
            return pose + options.w_feet * ca.sumsqr(pts_x - tgt) + options.w_vel * ca.sumsqr(vv - vref)

        # stage k: z = (x_k, u_k, x_{k+1}), parameters (qb_k, qb_{k+1}, tgt_k, vref_k)
        x, u, xn = ca.SX.sym("x", nx), ca.SX.sym("u", nuu), ca.SX.sym("xn", nx)
        qbn, tgt, vref = ca.SX.sym("qbn", nq), ca.SX.sym("tgt", 3 * P), ca.SX.sym("vref", nv)
        d, v = x[:nv], x[nv : 2 * nv]
        dn, vn = xn[:nv], xn[nv : 2 * nv]
        q = self._compose(qb, d)
        kin = self.rbm.kinematics(q, normalize=False)
        pts = contact_world(kin)
        th, lh = u[:nu], u[nu:]
        fh = forces(lh)
        ext = [ExternalForce(int(points.point_body[p]), pts[p], self.weight * fh[3 * p : 3 * p + 3]) for p in range(P)]
        # central velocity (v_k + v_{k+1}) / 2 with the acceleration (v_{k+1} - v_k) / dt: the
        # second-order central difference of the positions, exactly what an independent check
        # recovers from qpos alone (physproj.metrics.feasibility); the one-sided v_k would leave
        # O(a dt) velocity-product errors (up to a body weight at 30 Hz in a flip's flight)
        res = self.rbm.rne(q, 0.5 * (v + vn), (vn - v) / dt, ext, kin=kin)
        res = (res - ca.mtimes(ca.DM(self.moment.T), ca.DM(self.tau_scale) * th)) / self.weight
        qn = self._compose(qbn, dn)
        integ = self._integration_residual(q, qn, vn, dt)
        com_rows = ca.SX(0, 1)
        m_tot = float(mass_b[com_bodies].sum())

        def centroidal_rows(w_a, w_b, l_a, l_b, c_at, pts_at, f_at):
            # m (w_b - w_a) / dt - m g = sum f; (l_b - l_a) / dt = sum (p - c) x f (body weights, x 1 m)
            F = ca.reshape(f_at, 3, P) if P else ca.DM.zeros(3, 1)
            lin = (m_tot * (w_b - w_a) / dt - m_tot * ca.DM(model.opt.gravity)) / self.weight - ca.sum2(F)
            if l_a is None:
                return lin
            tq = sum(ca.cross(pts_at[p] - c_at, F[:, p]) for p in range(P)) if P else ca.DM.zeros(3, 1)
            return ca.vertcat(lin, (l_b - l_a) / dt - tq)

        if ncx:
            # the centroidal balance replaces the root force (and torque) rows: m (w_{k+1} - w_k) / dt
            # = sum f + m g with w_{k+1} = (c_{k+1} - c_k) / dt (the CoM half-step velocity, m/s);
            # (l_{k+1} - l_k) / dt = sum (p - c_k) x f with l_{k+1} the step's angular momentum
            w_k, w_n = x[2 * nv : 2 * nv + 3], xn[2 * nv : 2 * nv + 3]
            ang = options.angular_balance
            l_k, l_n = (x[2 * nv + 3 :], xn[2 * nv + 3 :]) if ang else (None, None)
            c_k = com_of(kin)
            bf_n = self.F_bodies(dn, qbn)
            c_n = com_of_frames(bf_n)
            cen = centroidal_rows(w_k, w_n, l_k, l_n, c_k, pts, fh)
            res = ca.vertcat(cen, res[(6 if ang else 3) :])
            com_rows = w_n - (c_n - c_k) / dt
            if ang:
                com_rows = ca.vertcat(com_rows, l_n - angular_momentum(body_frames(kin), bf_n))
        pts_n, _ = self.F_pts(dn, qbn)
        # no slip of column c (ContactPlan): A keeps x, y and A -> B keeps its yaw. Which points are
        # A and B changes from frame to frame, so they are parameters: one-hot weights ``a`` and
        # ``b`` (+1 at B, -1 at A) over the column's points, and ``1 / |B - A|^2``.
        Pk = ca.horzcat(*pts) if P else ca.SX(3, 0)
        Pn = ca.reshape(pts_n, 3, P)
        # the displacement a contact point's material point makes over the step: a box corner is a
        # material point (Pn - Pk); a rounded point is wherever the sphere touches, so the material
        # point under it at k, m = R_k^T (p_k - x_k) in the body frame, must keep still:
        # x_{k+1} + R_{k+1} m - p_k = 0 in x, y lets the sphere roll and forbids it to slide
        cols = [Pn[:, p] - Pk[:, p] for p in range(P)]
        if self.roll_bodies:
            fr = self.F_frames(dn, qbn)
            at = {b: i for i, b in enumerate(self.roll_bodies)}
            for p in np.flatnonzero(points.point_radius > 0):
                b = int(points.point_body[p])
                i = 12 * at[b]
                x_n, R_n = fr[i : i + 3], ca.reshape(fr[i + 3 : i + 12], 3, 3)
                m_b = ca.mtimes(kin.xmat[b].T, Pk[:, p] - kin.xpos[b])
                cols[p] = x_n + ca.mtimes(R_n, m_b) - Pk[:, p]
        Dk = ca.horzcat(*cols) if P else ca.SX(3, 0)
        self.slip_layout = []
        slip, slip_par, o = [], [], 0
        for c in range(len(points.bodies)):
            idx = np.nonzero(points.point_group == c)[0]
            n_c = len(idx)
            a_c, b_c, inv_c = ca.SX.sym(f"a{c}", n_c), ca.SX.sym(f"b{c}", n_c), ca.SX.sym(f"i{c}")
            slip_par += [a_c, b_c, inv_c]
            self.slip_layout.append((idx, o))
            o += 2 * n_c + 1
            dA = ca.mtimes(Dk[0:2, idx], a_c)
            e, e_n = ca.mtimes(Pk[0:2, idx], b_c), ca.mtimes(Pn[0:2, idx], b_c)
            slip += [dA[0], dA[1], (e[0] * e_n[1] - e[1] * e_n[0]) * inv_c]
        self.n_slip_par = o
        sl = ca.vertcat(*slip_par) if slip_par else ca.SX(0, 1)
        pts_k = ca.vertcat(*pts) if P else ca.SX(0, 1)
        lim_k = ca.vertcat(*[q[qa] ** 2 for qa, _ in self.ball_limits]) if self.ball_limits else ca.SX(0, 1)
        g_s = ca.vertcat(res, integ, com_rows, pts_k[2::3] if P else ca.SX(0, 1), guard_z(kin), *slip, lim_k)
        J_ctrl = options.w_tau * ca.sumsqr(th) + options.w_force * ca.sumsqr(fh)
        # kept apart so the compiled stage Hessian does not depend on N (weights are inputs)
        self._stage_costs = (state_cost(x, pts_k, tgt, vref), J_ctrl)
        J_s = self._stage_costs[0] / N + J_ctrl / (N - 1)
        z = ca.vertcat(x, u, xn)
        ps = ca.vertcat(qb, qbn, tgt, vref, sl)
        self.F_stage = ca.Function("stage", [z, ps], [g_s, J_s])
        # terminal: x_{N-1}, parameters (qb, tgt, vref)
        pt = ca.vertcat(qb, tgt, vref)
        pts_t, lim_t = self.F_pts(x[:nv], qb)
        g_t = ca.vertcat(pts_t[2::3] if P else ca.SX(0, 1), self.F_guard(x[:nv], qb), lim_t)
        J_t = state_cost(x, pts_t, tgt, vref) / N
        self.F_term = ca.Function("term", [x, pt], [g_t, J_t])
        self.ng_stage, self.ng_term = int(g_s.shape[0]), int(g_t.shape[0])

        # clip ends: the contact-feasibility check differentiates one-sidedly there (frame 0:
        # velocity v_{1/2}, acceleration of frame 1; frame N-1: velocity v_{N-3/2}, acceleration
        # of frame N-2). Its root rows get their own forces fe (3P, at the end frame's points),
        # so the output explains itself at the ends too. Start: (x_0, x_1, x_2, fe); end:
        # (x_{N-2}, x_{N-1}, fe); parameters: the frames' qb.
        xa, xb, xc, le = ca.SX.sym("xa", nx), ca.SX.sym("xb", nx), ca.SX.sym("xc", nx), ca.SX.sym("le", 4 * P)
        fe = forces(le)
        qba, qbb, qbc = ca.SX.sym("qba", nq), ca.SX.sym("qbb", nq), ca.SX.sym("qbc", nq)

        # the rows the centroidal balance replaces take the centroidal form (the check copies the
        # neighbouring frame's momentum change to the ends), the others the generalised one
        nr = ncx
        ws, ls = slice(2 * nv, 2 * nv + 3), slice(2 * nv + 3, 2 * nv + 6)

        def end_rows(q_at, vel, acc, x1, x2):
            kin_e = self.rbm.kinematics(q_at, normalize=False)
            pts_e = contact_world(kin_e)
            rows = []
            if nr:
                l1, l2 = (x1[ls], x2[ls]) if options.angular_balance else (None, None)
                rows.append(centroidal_rows(x1[ws], x2[ws], l1, l2, com_of(kin_e), pts_e, fe))
            if nr < 6:
                ext_e = [ExternalForce(int(points.point_body[p]), pts_e[p], self.weight * fe[3 * p : 3 * p + 3]) for p in range(P)]
                rows.append(self.rbm.rne(q_at, vel, acc, ext_e, kin=kin_e)[nr:6] / self.weight)
            return ca.vertcat(*rows)

        qa_ = self._compose(qba, xa[:nv])
        vs = slice(nv, 2 * nv)
        g_es = end_rows(qa_, xb[vs], (xc[vs] - xb[vs]) / dt, xb, xc)
        qb_ = self._compose(qbb, xb[:nv])
        g_ee = end_rows(qb_, xb[vs], (xb[vs] - xa[vs]) / dt, xa, xb)
        J_e = options.w_force * ca.sumsqr(fe) / (N - 1)
        self._end = (xa, xb, xc, le, qba, qbb, qbc, g_es, g_ee, J_e)
        self.ng_end = int(g_es.shape[0])
        self.nw = N * nx + (N - 1) * nuu + 2 * 4 * P
        self.ng = (N - 1) * self.ng_stage + self.ng_term + 2 * self.ng_end
        self._build_nlp(z, ps, g_s, J_s, x, pt, g_t, J_t)

        self.build_s = time.perf_counter() - t0

    # ----------------------------------------------------------------------------- NLP assembly
    def _build_nlp(self, z, ps, g_s, J_s, x, pt, g_t, J_t) -> None:
        """Ipopt on hand-assembled sparse derivatives.

        CasADi differentiates ONE stage symbolically (SX Jacobian, gradient and Lagrangian
        Hessian of ``(x_k, u_k, x_{k+1})``) and maps the results over the ``N - 1`` stages; a
        constant sparse matrix scatters (and, for the Hessian, sums) the stage blocks into the
        NLP's matrices. This builds in about a second whatever ``N``, where expanding the whole
        NLP and differentiating it takes tens of seconds, and evaluates as fast.
        """
        N, nx, nuu, nu, nv = self.N, self.nx, self.nuu, self.nu, self.nv
        opt = self.options
        nz = int(z.shape[0])
        ng_s, ng_t = self.ng_stage, self.ng_term
        # global variable index of each stage entry, and its rank for the upper-triangle choice
        def gidx(k):
            return np.concatenate(
                [k * nx + np.arange(nx), N * nx + k * nuu + np.arange(nuu), (k + 1) * nx + np.arange(nx)]
            )

        rank = np.concatenate([np.arange(nx), 2 * nx + np.arange(nuu), nx + np.arange(nx)])  # x_k < x_{k+1} < u_k

        Jg = ca.jacobian(g_s, z)
        gr = ca.gradient(J_s, z)
        sig, lam = ca.SX.sym("sigma"), ca.SX.sym("lam", ng_s)
        s2 = ca.SX.sym("s2", 2)  # the objective multiplier times (1 / N, 1 / (N - 1))
        H = ca.hessian(s2[0] * self._stage_costs[0] + s2[1] * self._stage_costs[1] + ca.dot(lam, g_s), z)[0]
        Hr, Hc = H.sparsity().get_triplet()
        keep = [i for i, (r, c) in enumerate(zip(Hr, Hc)) if rank[r] <= rank[c]]
        Hnz = H.nz[keep] if keep else ca.SX(0, 1)
        Hr, Hc = np.asarray(Hr)[keep], np.asarray(Hc)[keep]
        Jr, Jc = (np.asarray(a) for a in Jg.sparsity().get_triplet())
        stage_j = ca.Function("stage_j", [z, ps], [ca.vec(Jg.nz[:]) if Jg.nnz() else ca.SX(0, 1)])
        stage_gr = ca.Function("stage_gr", [z, ps], [gr])
        stage_h = ca.Function("stage_h", [z, ps, s2, lam], [Hnz])
        if opt.compile_flags:  # the two big ones: ~0.5 M and 0.15 M instructions for 34 DoF
            from .compiled import compiled

            stage_j, stage_h = compiled(stage_j, opt.compile_flags), compiled(stage_h, opt.compile_flags)


        Jgt = ca.jacobian(g_t, x)
        grt = ca.gradient(J_t, x)
        lamt = ca.SX.sym("lamt", ng_t)
        Ht = ca.hessian(sig * J_t + ca.dot(lamt, g_t), x)[0]
        tr, tc = Ht.sparsity().get_triplet()
        keep_t = [i for i, (r, c) in enumerate(zip(tr, tc)) if r <= c]
        Htnz = Ht.nz[keep_t] if keep_t else ca.SX(0, 1)
        Htr, Htc = np.asarray(tr)[keep_t], np.asarray(tc)[keep_t]
        Jtr, Jtc = (np.asarray(a) for a in Jgt.sparsity().get_triplet())
        term_j = ca.Function("term_j", [x, pt], [Jgt.nz[:] if Jgt.nnz() else ca.SX(0, 1)])
        term_gr = ca.Function("term_gr", [x, pt], [grt])
        term_h = ca.Function("term_h", [x, pt, sig, lamt], [Htnz])
        xT = (N - 1) * nx + np.arange(nx)

        # torque (and force-coefficient) smoothness: J_d = c |D th|^2 + c_f |D lambda|^2, constant
        # Hessian 2 c D^T D on the tau entries, 2 c_f D^T D on the pyramid coefficients
        c_d = opt.w_dtau / (N - 2) if (N > 2 and opt.w_dtau > 0) else 0.0
        c_f = opt.w_dforce / (N - 2) if (N > 2 and opt.w_dforce > 0) else 0.0
        u_idx = np.array([N * nx + k * nuu + np.arange(nuu) for k in range(N - 1)])  # (N - 1, nuu)
        Dr, Dc, Dv = [], [], []
        for c_w, cols in ((c_d, range(nu)), (c_f, range(nu, nuu))):
            if not c_w:
                continue
            for k in range(N - 2):
                for i in cols:
                    a_, b_ = u_idx[k, i], u_idx[k + 1, i]
                    Dr += [a_, b_, a_]
                    Dc += [a_, b_, b_]
                    Dv += [2 * c_w, 2 * c_w, -2 * c_w]
        Dr, Dc, Dv = np.asarray(Dr, int), np.asarray(Dc, int), np.asarray(Dv, float)

        # ---- symbols
        w = ca.MX.sym("w", self.nw)
        ns = self.n_slip_par
        p = ca.MX.sym("p", self.nq * N + 3 * self.P * N + nv * N + ns * (N - 1))
        X = ca.reshape(w[: N * nx], nx, N)
        nU = N * nx + (N - 1) * nuu
        U = ca.reshape(w[N * nx : nU], nuu, N - 1)
        FE_s, FE_e = w[nU : nU + 4 * self.P], w[nU + 4 * self.P :]
        QB = ca.reshape(p[: self.nq * N], self.nq, N)
        o = self.nq * N
        TG = ca.reshape(p[o : o + 3 * self.P * N], 3 * self.P, N)
        o += 3 * self.P * N
        VR = ca.reshape(p[o : o + nv * N], nv, N)
        o += nv * N
        SL = ca.reshape(p[o:], ns, N - 1)
        Z = ca.vertcat(X[:, : N - 1], U, X[:, 1:])
        PS = ca.vertcat(QB[:, : N - 1], QB[:, 1:], TG[:, : N - 1], VR[:, : N - 1], SL)
        PT = ca.vertcat(QB[:, N - 1], TG[:, N - 1], VR[:, N - 1])
        Th = U[:nu, :]
        J_d = c_d * ca.sumsqr(Th[:, 1:] - Th[:, :-1]) if c_d and nu else 0
        if c_f and nuu > nu:
            Lm = U[nu:, :]
            J_d = J_d + c_f * ca.sumsqr(Lm[:, 1:] - Lm[:, :-1])

        g_all, Js_all = self.F_stage.map(N - 1, "serial")(Z, PS)
        gT, JT = self.F_term(X[:, N - 1], PT)

        # clip-end blocks (see __init__): each a function of (its states, its forces) and qb's
        xa, xb, xc, fe, qba, qbb, qbc, g_es, g_ee, J_e = self._end
        ng_e, nP3 = self.ng_end, 4 * self.P
        ends = []  # (symbolic z, g, function inputs, global indices of z, z and parameters in the NLP)
        ze_s = ca.vertcat(xa, xb, xc, fe)
        ends.append((ze_s, g_es, [ze_s, ca.vertcat(qba, qbb, qbc)],
                     np.concatenate([np.arange(3 * nx), nU + np.arange(nP3)]),
                     ca.vertcat(X[:, 0], X[:, 1], X[:, 2], FE_s), ca.vertcat(QB[:, 0], QB[:, 1], QB[:, 2])))
        ze_e = ca.vertcat(xa, xb, fe)
        ends.append((ze_e, g_ee, [ze_e, ca.vertcat(qba, qbb)],
                     np.concatenate([(N - 2) * nx + np.arange(2 * nx), nU + nP3 + np.arange(nP3)]),
                     ca.vertcat(X[:, N - 2], X[:, N - 1], FE_e), ca.vertcat(QB[:, N - 2], QB[:, N - 1])))
        lam_e = ca.SX.sym("lam_e", ng_e)
        end_f, end_j, end_gr, end_h, end_J, end_H = [], [], [], [], [], []
        for i, (ze, ge, ins, gi, zval, pval) in enumerate(ends):
            Je = ca.jacobian(ge, ze)
            he = ca.hessian(sig * J_e + ca.dot(lam_e, ge), ze)[0]
            er, ec = he.sparsity().get_triplet()
            kp = [t for t, (r_, c_) in enumerate(zip(er, ec)) if r_ <= c_]  # gi is increasing: upper triangle
            fg = ca.Function(f"end{i}", ins, [ge, J_e])
            fj = ca.Function(f"end{i}_j", ins, [Je.nz[:] if Je.nnz() else ca.SX(0, 1)])
            fgr = ca.Function(f"end{i}_gr", ins, [ca.gradient(J_e, ze)])
            fh = ca.Function(f"end{i}_h", ins + [sig, lam_e], [he.nz[kp] if kp else ca.SX(0, 1)])
            er_, ec_ = (np.asarray(a) for a in Je.sparsity().get_triplet())
            end_f.append(fg(zval, pval))
            end_j.append(fj(zval, pval))
            end_gr.append(fgr(zval, pval))
            lo_g = (N - 1) * ng_s + ng_t + i * ng_e
            end_h.append((fh, zval, pval, lo_g))
            end_J.append((lo_g + er_, gi[ec_]))
            end_H.append((gi[np.asarray(er)[kp]], gi[np.asarray(ec)[kp]]))

        f = ca.sum2(Js_all) + JT + J_d + end_f[0][1] + end_f[1][1]
        g = ca.vertcat(ca.vec(g_all), gT, end_f[0][0], end_f[1][0])
        jnz = stage_j.map(N - 1, "serial")(Z, PS)
        grs = stage_gr.map(N - 1, "serial")(Z, PS)
        jtnz, grT = term_j(X[:, N - 1], PT), term_gr(X[:, N - 1], PT)

        # gradient: scatter-add stage gradients
        rows = np.concatenate([gidx(k) for k in range(N - 1)] + [xT, ends[0][3], ends[1][3]])
        A_g = _scatter(rows, self.nw)
        grad = ca.mtimes(A_g, ca.vertcat(ca.vec(grs), grT, end_gr[0], end_gr[1]))
        if (c_d and nu) or (c_f and nuu > nu):
            grad = grad + ca.gradient(J_d, w)

        # Jacobian of g: every nonzero has one source
        jr = np.concatenate([k * ng_s + Jr for k in range(N - 1)] + [(N - 1) * ng_s + Jtr, end_J[0][0], end_J[1][0]])
        jc = np.concatenate([gidx(k)[Jc] for k in range(N - 1)] + [xT[Jtc], end_J[0][1], end_J[1][1]])
        sp_J, A_J = _assemble(jr, jc, self.ng, self.nw)
        Jnz = ca.mtimes(A_J, ca.vertcat(ca.vec(jnz), jtnz, end_j[0], end_j[1]))
        jac_g = ca.Function("jac_g", [w, p], [g, ca.MX(sp_J, Jnz)])
        grad_f = ca.Function("grad_f", [w, p], [f, grad])

        # Hessian of the Lagrangian (upper triangle): stage blocks overlap on x_{k+1}, so sum
        lf = ca.MX.sym("lam_f")
        lg = ca.MX.sym("lam_g", self.ng)
        LAM = ca.reshape(lg[: (N - 1) * ng_s], ng_s, N - 1)
        hnz = stage_h.map(N - 1, "serial")(Z, PS, ca.repmat(lf * ca.DM([1.0 / N, 1.0 / (N - 1)]), 1, N - 1), LAM)
        htnz = term_h(X[:, N - 1], PT, lf, lg[(N - 1) * ng_s : (N - 1) * ng_s + ng_t])
        ehnz = [fh(zval, pval, lf, lg[lo_g : lo_g + ng_e]) for fh, zval, pval, lo_g in end_h]
        hr = np.concatenate([gidx(k)[Hr] for k in range(N - 1)] + [xT[Htr], end_H[0][0], end_H[1][0], Dr])
        hc = np.concatenate([gidx(k)[Hc] for k in range(N - 1)] + [xT[Htc], end_H[0][1], end_H[1][1], Dc])
        sp_H, A_H = _assemble(hr, hc, self.nw, self.nw)
        contrib = ca.vertcat(ca.vec(hnz), htnz, ehnz[0], ehnz[1], *([lf * ca.DM(Dv)] if len(Dv) else []))
        hess_lag = ca.Function("hess_lag", [w, p, lf, lg], [ca.MX(sp_H, ca.mtimes(A_H, contrib))])

        nlp = {"x": w, "p": p, "f": f, "g": g}
        opts = {
            "print_time": False,
            "jac_g": jac_g,
            "grad_f": grad_f,
            "hess_lag": hess_lag,
            "ipopt": {
                "print_level": 0,
                "sb": "yes",
                "linear_solver": "mumps",
                "max_iter": int(opt.max_iter),
                "tol": float(opt.tol),
                "constr_viol_tol": float(opt.constr_viol_tol),
                # the initial guess is the reference, close to a solution: start with a small
                # barrier and decrease it monotonically (fewer iterations than the adaptive rule)
                "mu_strategy": "monotone",
                "mu_init": 1e-2,
                **dict(opt.ipopt_options),
            },
        }
        self.solver = ca.nlpsol("spacetime", "ipopt", nlp, opts)

    # ----------------------------------------------------------------------------- chart
    def _compose(self, qb, d):
        parts: list = [None] * self.nq
        for qa, da in self.scalar_slots:
            parts[qa] = qb[qa] + d[da]
        for qa, da in self.quat_slots:
            qn = quat_mul(qb[qa : qa + 4], quat_gibbs(d[da : da + 3]))
            for i in range(4):
                parts[qa + i] = qn[i]
        return ca.vertcat(*parts)

    def _integration_residual(self, q0, q1, v1, dt):
        """``(q1 (-) (q0 (+) v1 dt)) / dt`` in qvel units (nv)."""
        r: list = [None] * self.nv
        for qa, da in self.scalar_slots:
            r[da] = (q1[qa] - q0[qa]) / dt - v1[da]
        for qa, da in self.quat_slots:
            e = quat_mul(quat_conj(q1[qa : qa + 4]), quat_mul(q0[qa : qa + 4], quat_exp(v1[da : da + 3] * dt)))
            for i in range(3):
                r[da + i] = 2.0 * e[1 + i] / dt
        return ca.vertcat(*r)

    # ----------------------------------------------------------------------------- solve
    def solve(
        self,
        ref_q: np.ndarray,
        schedule: np.ndarray,
        *,
        init_state: tuple[np.ndarray, np.ndarray] | None = None,
        warm_qpos: np.ndarray | None = None,
        warm_qvel: np.ndarray | None = None,
        warm_tau: np.ndarray | None = None,
        warm_forces: np.ndarray | None = None,
        clip_end: bool = True,
    ) -> TrajOptResult:
        """Solve for the reference ``ref_q (N, nq)`` at the solver rate and ``schedule (N, C)``.

        ``init_state = (qpos0, qvel0)`` fixes the first state. ``warm_*`` give initial guesses
        for the first rows (any number up to ``N``); the rest start at the reference. The
        window's first frame (without ``init_state``) and, with ``clip_end``, its last frame are
        the clip's ends: their one-sided-difference root wrench must be carried by contact
        forces too (see ``__init__``).
        """
        N, nq, nv, nu, P, dt = self.N, self.nq, self.nv, self.nu, self.P, self.dt
        model, opt = self.model, self.options
        ref_q = np.array(ref_q, float)
        for qa, _ in self.quat_slots:
            qq = ref_q[:, qa : qa + 4]
            qq /= np.linalg.norm(qq, axis=1, keepdims=True)
            ref_q[:, qa : qa + 4] = np.where(qq[:, :1] < 0, -qq, qq)
        qb = ref_q.copy()
        if init_state is not None:
            qb[0] = init_state[0]
        sched = np.asarray(schedule, bool)
        if sched.shape != (N, len(self.points.bodies)):
            raise InputError(None, f"schedule has shape {sched.shape}; expected ({N}, {len(self.points.bodies)})")
        pts = self.points
        ref_pts = point_positions(model, pts, ref_q)
        plan = contact_plan(model, pts, ref_q, sched, self.options.contact_tol, positions=ref_pts)
        carrying = plan.active  # (N, P) points on the floor that may carry force
        # slip parameters per stage (see the stage function)
        slip_par = np.zeros((N - 1, self.n_slip_par))
        slip_on = np.zeros((N - 1, len(pts.bodies), 3), bool)
        for k in range(N - 1):
            for c, (idx, o) in enumerate(self.slip_layout):
                ia, ib = plan.slip_a[k, c], plan.slip_b[k, c]
                n_c = len(idx)
                if ia >= 0:
                    slip_par[k, o + int(np.nonzero(idx == ia)[0][0])] = 1.0
                    slip_on[k, c, :2] = True
                if ib >= 0:
                    slip_par[k, o + n_c + int(np.nonzero(idx == ib)[0][0])] = 1.0
                    slip_par[k, o + n_c + int(np.nonzero(idx == ia)[0][0])] = -1.0
                    slip_par[k, o + 2 * n_c] = 1.0 / float(np.sum((pts.local[ib] - pts.local[ia]) ** 2))
                    slip_on[k, c, 2] = True

        # reference contact points (targets), heights clipped at the floor
        tgt = ref_pts.copy()
        tgt[..., 2] = np.where(carrying, 0.0, np.maximum(tgt[..., 2], 0.0))

        # ---- initial guess: reference (or warm rows), forces sharing the weight, tau by inverse dynamics
        q_guess = ref_q.copy()
        if init_state is not None:
            q_guess[0] = init_state[0]
        if warm_qpos is not None:
            q_guess[: len(warm_qpos)] = warm_qpos[:N]
        d_guess = chart_coordinates(model, qb, q_guess)
        v_guess = np.zeros((N, nv))
        for k in range(1, N):
            mujoco.mj_differentiatePos(model, v_guess[k], dt, q_guess[k - 1], q_guess[k])
        v_guess[0] = v_guess[1]
        if init_state is not None:
            v_guess[0] = init_state[1]
        if warm_qvel is not None:
            v_guess[: len(warm_qvel)] = warm_qvel[:N]
        f_guess = np.zeros((N - 1, P, 3))
        n_on = carrying[: N - 1].sum(axis=1)
        f_guess[..., 2] = np.where(carrying[: N - 1], 1.0 / np.maximum(n_on, 1)[:, None], 0.0)
        if warm_forces is not None:
            f_guess[: len(warm_forces)] = warm_forces[: N - 1] / self.weight
        f_guess[~carrying[: N - 1]] = 0.0
        l_guess = edge_weights(f_guess, opt.friction)  # (N - 1, P, 4)
        tau_guess = np.zeros((N - 1, nu))
        A = self.moment.T * self.tau_scale[None, :]
        parts = [d_guess, v_guess]
        if self.ncx:  # CoM half-step velocities (and angular momenta) of the guess
            c_guess = np.stack([np.asarray(self.F_com(d_guess[k], qb[k])).ravel() for k in range(N)])
            w_guess = np.zeros((N, self.ncx))
            w_guess[1:, :3] = np.diff(c_guess, axis=0) / dt
            if opt.angular_balance:
                bf = [self.F_bodies(d_guess[k], qb[k]) for k in range(N)]
                w_guess[1:, 3:] = np.stack([np.asarray(self.F_angmom(bf[k], bf[k + 1])).ravel() for k in range(N - 1)])
            w_guess[0] = w_guess[1]
            if init_state is not None and len(init_state) > 2 and init_state[2] is not None:
                w_guess[0] = init_state[2]
            parts.append(w_guess)
        X0 = np.concatenate(parts, axis=1)
        v_ref = np.zeros((N, nv))
        for k in range(1, N):
            mujoco.mj_differentiatePos(model, v_ref[k], dt, ref_q[k - 1], ref_q[k])
        v_ref[0] = v_ref[1]
        for k in range(N - 1):
            u0 = np.concatenate([np.zeros(nu), l_guess[k].ravel()])
            z0 = np.concatenate([X0[k], u0, X0[k + 1]])
            p0 = np.concatenate([qb[k], qb[k + 1], tgt[k].ravel(), v_ref[k], slip_par[k]])
            res = np.asarray(self.F_stage(z0, p0)[0]).ravel()[:nv]
            tau_guess[k] = np.linalg.lstsq(A[6:], res[6:] * self.weight, rcond=None)[0]
        if warm_tau is not None:
            tau_guess[: len(warm_tau)] = warm_tau[: N - 1] / self.tau_scale
        tau_guess = np.clip(tau_guess, self.tau_lo / self.tau_scale, self.tau_hi / self.tau_scale)

        # ---- variable bounds
        step = opt.max_angular_step / dt
        xlo, xhi = np.full((N, self.nx), -np.inf), np.full((N, self.nx), np.inf)
        for _, da in self.quat_slots:
            xlo[:, nv + da : nv + da + 3], xhi[:, nv + da : nv + da + 3] = -step, step
            xlo[:, da : da + 3], xhi[:, da : da + 3] = -4.0, 4.0  # Gibbs |d| < 4: within ~127 degrees of qb
        if opt.joint_limits:
            for j in range(model.njnt):
                if model.jnt_limited[j] and model.jnt_type[j] not in (_FREE, _BALL):
                    qa, da = int(model.jnt_qposadr[j]), int(model.jnt_dofadr[j])
                    xlo[:, da] = model.jnt_range[j, 0] - qb[:, qa]
                    xhi[:, da] = model.jnt_range[j, 1] - qb[:, qa]
        if init_state is not None:
            xlo[0, :nv] = xhi[0, :nv] = 0.0
            xlo[0, nv : 2 * nv] = xhi[0, nv : 2 * nv] = init_state[1]
            if self.ncx and len(init_state) > 2 and init_state[2] is not None:
                xlo[0, 2 * nv :] = xhi[0, 2 * nv :] = init_state[2]  # the CoM velocity into frame 0
        # edge weights: >= 0 on points that carry force (the friction pyramid as bounds), else fixed 0
        ulo, uhi = np.zeros((N - 1, nu + 4 * P)), np.zeros((N - 1, nu + 4 * P))
        ulo[:, :nu] = self.tau_lo / self.tau_scale if opt.torque_limits else -np.inf
        uhi[:, :nu] = self.tau_hi / self.tau_scale if opt.torque_limits else np.inf
        cr = carrying[: N - 1]
        uhi[:, nu:] = np.where(np.repeat(cr, 4, axis=1), np.inf, 0.0)
        x0 = np.clip(X0, xlo, xhi)
        u0 = np.clip(np.concatenate([tau_guess, l_guess.reshape(N - 1, -1)], axis=1), ulo, uhi)
        # clip-end forces: on the end frame's floor points, like the stage forces; off: fixed 0
        ends_on = (init_state is None, bool(clip_end))
        elo, ehi, e0, eglo, eghi = [], [], [], [], []
        for on, k, kf in ((ends_on[0], 0, 0), (ends_on[1], N - 1, N - 2)):
            act = carrying[k] if on else np.zeros(P, bool)
            lo_, hi_ = np.zeros((P, 4)), np.where(np.repeat(act[:, None], 4, axis=1), np.inf, 0.0)
            guess = np.where(act[:, None], l_guess[kf], 0.0)
            elo.append(lo_.ravel()), ehi.append(hi_.ravel()), e0.append(guess.ravel())
            r6 = np.zeros(6) if on else np.full(6, -np.inf)
            eglo.append(r6)
            eghi.append(-r6 if on else np.full(6, np.inf))
        lbw = np.concatenate([xlo.ravel(), ulo.ravel(), *elo])
        ubw = np.concatenate([xhi.ravel(), uhi.ravel(), *ehi])
        w0 = np.concatenate([x0.ravel(), u0.ravel(), *e0])

        # ---- constraint bounds: stage [dyn nv, int nv, z P, slip 3C, ball nb], terminal [z P, ball nb]
        nb = len(self.ball_limits)
        cos2 = np.array([np.cos(min(r, np.pi) / 2.0) ** 2 for _, r in self.ball_limits])
        zlo = np.where(plan.zeq | plan.guard, 0.0, -np.inf)  # implied corners and near-duplicates: no row
        zhi = np.where(plan.zeq, 0.0, np.inf)
        slo = np.where(slip_on.reshape(N - 1, -1), 0.0, -np.inf)
        shi = np.where(slip_on.reshape(N - 1, -1), 0.0, np.inf)
        llo = np.tile(cos2, (N - 1, 1))
        if init_state is not None:  # frame 0 is fixed: its own rows would have no free variable
            zlo[0], zhi[0], llo[0] = -np.inf, np.inf, -np.inf
        zeros = np.zeros((N - 1, 2 * nv + self.ncx))
        G_ = self.n_guard
        glo, ghi = np.zeros((N - 1, G_)), np.full((N - 1, G_), np.inf)
        if init_state is not None:
            glo[0] = -np.inf
        lbs = np.concatenate([zeros, zlo[:-1], glo, slo, llo], axis=1)
        ubs = np.concatenate([zeros, zhi[:-1], ghi, shi, np.ones((N - 1, nb))], axis=1)
        lbg = np.concatenate([lbs.ravel(), zlo[-1], np.zeros(G_), cos2, *eglo])
        ubg = np.concatenate([ubs.ravel(), zhi[-1], np.full(G_, np.inf), np.ones(nb), *eghi])
        assert lbs.shape[1] == self.ng_stage and len(lbg) == self.ng, (lbs.shape, self.ng_stage, len(lbg), self.ng)
        par = np.concatenate([qb.ravel(), tgt.reshape(N, 3 * P).ravel(), v_ref.ravel(), slip_par.ravel()])

        t0 = time.perf_counter()
        sol = self.solver(x0=w0, lbx=lbw, ubx=ubw, lbg=lbg, ubg=ubg, p=par)
        solve_s = time.perf_counter() - t0
        st = self.solver.stats()
        wopt = np.asarray(sol["x"]).ravel()
        gopt = np.asarray(sol["g"]).ravel()

        X = wopt[: N * self.nx].reshape(N, self.nx)
        nU = N * self.nx + (N - 1) * self.nuu
        U = wopt[N * self.nx : nU].reshape(N - 1, self.nuu)
        end_forces = wopt[nU:].reshape(2, P, 4) @ self.edges.T * self.weight
        d_opt, v_opt = X[:, :nv], X[:, nv : 2 * nv]
        t_opt = U[:, :nu] * self.tau_scale
        f_opt = U[:, nu:].reshape(N - 1, P, 4) @ self.edges.T * self.weight
        q_opt = np.stack([np.asarray(self.F_q(d_opt[k], qb[k])).ravel() for k in range(N)])
        pos = np.stack([np.asarray(self.F_pts(d_opt[k], qb[k])[0]).reshape(P, 3) for k in range(N)])
        viol = float(np.max(np.abs(np.clip(gopt, lbg, ubg) - gopt), initial=0.0))
        status = str(st.get("return_status", "unknown"))
        return TrajOptResult(
            qpos=q_opt,
            qvel=v_opt,
            qpos_fps=float(opt.fps),
            tau=t_opt,
            contact_forces=f_opt,
            contact_positions=pos,
            contacts=sched,
            contact_active=plan.active.copy(),
            points=pts,
            iterations=int(st.get("iter_count", -1)),
            status=status,
            success=bool(st.get("success", False)) or (status == "Maximum_Iterations_Exceeded" and viol <= FEASIBLE_STOP_TOL),
            solve_s=float(solve_s),
            build_s=float(self.build_s),
            objective=float(sol["f"]),
            info={
                "constr_viol": viol,
                # forces carrying the one-sided root wrench at the clip's first / last frame
                "end_forces": end_forces,
                "ends": ends_on,
                # the CoM half-step velocity into each frame (SpacetimeOptions.com_balance), m/s
                "com_velocity": X[:, 2 * nv :].copy() if self.ncx else None,
            },
        )


def _scatter(rows: np.ndarray, n: int) -> ca.DM:
    """``(n, len(rows))`` 0/1 matrix adding entry ``t`` of a vector into row ``rows[t]``."""
    from scipy.sparse import csc_matrix

    m = csc_matrix((np.ones(len(rows)), (rows, np.arange(len(rows)))), shape=(n, len(rows)))
    return ca.DM(ca.Sparsity(n, len(rows), m.indptr.tolist(), m.indices.tolist()), m.data.tolist())


def _assemble(rows: np.ndarray, cols: np.ndarray, nrow: int, ncol: int) -> tuple[ca.Sparsity, ca.DM]:
    """Sparsity of the matrix with entries at ``(rows, cols)`` (duplicates summed) and the 0/1
    matrix mapping the entry values (in the given order) to its column-major nonzeros."""
    from scipy.sparse import csc_matrix

    key = np.asarray(cols, np.int64) * nrow + np.asarray(rows, np.int64)
    uniq, where = np.unique(key, return_inverse=True)  # sorted by (col, row): column-major order
    ur, uc = uniq % nrow, uniq // nrow
    m = csc_matrix((np.ones(len(uniq)), (ur, uc)), shape=(nrow, ncol))
    m.sort_indices()
    sp = ca.Sparsity(nrow, ncol, m.indptr.tolist(), m.indices.tolist())
    return sp, _scatter(where, len(uniq))


def _check_inputs(
    model: mujoco.MjModel, ref_qpos: np.ndarray, ref_fps: float, contacts: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    q = np.asarray(ref_qpos, dtype=float)
    if q.ndim != 2 or q.shape[1] != model.nq or q.shape[0] < 2:
        raise InputError(None, f"ref_qpos has shape {q.shape}; expected (T >= 2, nq = {model.nq})")
    if not np.all(np.isfinite(q)):
        raise InputError(None, "ref_qpos has non-finite values")
    c = np.asarray(contacts)
    if c.ndim != 2 or c.shape[0] != q.shape[0]:
        raise InputError(None, f"contacts has shape {c.shape}; expected (T = {q.shape[0]}, C)")
    if not np.isfinite(ref_fps) or ref_fps <= 0:
        raise UsageError(f"ref_fps must be positive; got {ref_fps}")
    return q, c.astype(bool)


def spacetime(
    model: mujoco.MjModel,
    ref_qpos: np.ndarray,
    ref_fps: float,
    contacts: np.ndarray,
    *,
    options: SpacetimeOptions | None = None,
    contact_bodies: Sequence[str] | None = None,
    init_state: tuple[np.ndarray, np.ndarray] | None = None,
) -> TrajOptResult:
    """Optimise one window: the physically consistent motion closest to ``ref_qpos``.

    Args:
        model: floating-base MjModel (free root first, motor actuators on the other joints,
            box feet, floor at ``z = 0``).
        ref_qpos: ``(T, nq)`` reference at ``ref_fps``.
        contacts: ``(T, C)`` bool, column ``c`` = body ``contact_bodies[c]`` on the floor
            (default bodies: those with box geoms, see :func:`default_contact_bodies`).
        options: :class:`SpacetimeOptions` (solver rate, weights, Ipopt settings).
        init_state: ``(qpos (nq,), qvel (nv,))`` to fix the first state.

    Returns:
        :class:`TrajOptResult` at ``options.fps``.
    """
    options = options or SpacetimeOptions()
    q, c = _check_inputs(model, ref_qpos, ref_fps, contacts)
    bodies = tuple(contact_bodies) if contact_bodies is not None else default_contact_bodies(model)
    if c.shape[1] != len(bodies):
        raise InputError(None, f"contacts has {c.shape[1]} columns; contact bodies are {', '.join(bodies)}")
    qr = resample_qpos(model, q, ref_fps, options.fps)
    sched = resample_schedule(c, ref_fps, options.fps, len(qr))
    pts = contact_points(model, bodies, qr, sched)
    prob = SpacetimeProblem(model, pts, len(qr), options)
    return solve_refined(prob, qr, sched, options.refine_rounds, init_state=init_state)


class DynamicsResidual(NamedTuple):
    """Independent check of a :class:`TrajOptResult` with C MuJoCo (contacts and constraints off).

    Attributes:
        root: ``(N - 1, 6)`` root rows of ``qfrc_inverse - J_c^T f`` (N for the linear rows, N m
            for the angular rows, body frame as MuJoCo's free joint): the wrench neither the
            contact forces nor any actuator explains (zero for a physical motion).
        joints: ``(N - 1, nv - 6)`` joint rows of ``qfrc_inverse - J_c^T f - moment^T tau``.
        root_wrench: ``(N - 1, 6)`` the root rows of ``qfrc_inverse`` alone (what contacts must carry).
        weight: body weight ``m |g|`` (N).
    """

    root: np.ndarray
    joints: np.ndarray
    root_wrench: np.ndarray
    weight: float


def dynamics_residual(model: mujoco.MjModel, result: TrajOptResult) -> DynamicsResidual:
    """Recompute the dynamics of ``result`` with ``mj_inverse`` on its qpos.

    Half-step velocities ``v[k] = mj_differentiatePos(qpos[k-1], qpos[k]) / dt`` (``v[0]`` from
    ``result.qvel[0]``); row ``k`` is evaluated at ``qpos[k]`` with the central velocity
    ``(v[k] + v[k+1]) / 2`` and acceleration ``(v[k+1] - v[k]) / dt`` (the solver's scheme, and
    that of :func:`physproj.metrics.finite_differences` away from the ends); contact Jacobians
    from ``mj_jac`` at the contact points.
    """
    m = copy.copy(model)  # the caller's model (maybe shared by a cache) keeps its flags
    m.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONSTRAINT | mujoco.mjtDisableBit.mjDSBL_CONTACT
    d = mujoco.MjData(m)
    N = result.qpos.shape[0]
    dt = 1.0 / result.qpos_fps
    v = np.zeros((N, m.nv))
    v[0] = result.qvel[0]
    for k in range(1, N):
        mujoco.mj_differentiatePos(m, v[k], dt, result.qpos[k - 1], result.qpos[k])
    moment, _, _, _ = _actuation(m, 1.0)
    pts = result.points
    root, joints, wrench = np.zeros((N - 1, 6)), np.zeros((N - 1, m.nv - 6)), np.zeros((N - 1, 6))
    jacp = np.zeros((3, m.nv))
    for k in range(N - 1):
        # the solver's scheme: central velocity and acceleration of the positions at frame k
        d.qpos[:], d.qvel[:], d.qacc[:] = result.qpos[k], 0.5 * (v[k] + v[k + 1]), (v[k + 1] - v[k]) / dt
        mujoco.mj_inverse(m, d)
        gen = d.qfrc_inverse.copy()
        wrench[k] = gen[:6]
        for p in range(len(pts.local)):
            b = int(pts.point_body[p])
            x = d.xpos[b] + d.xmat[b].reshape(3, 3) @ pts.local[p] - np.array([0.0, 0.0, pts.point_radius[p]])
            mujoco.mj_jac(m, d, jacp, None, x, b)
            gen -= jacp.T @ result.contact_forces[k, p]
        root[k] = gen[:6]
        joints[k] = (gen - moment.T @ result.tau[k])[6:]
    weight = float(np.sum(m.body_mass) * np.linalg.norm(m.opt.gravity))
    return DynamicsResidual(root=root, joints=joints, root_wrench=wrench, weight=weight)
