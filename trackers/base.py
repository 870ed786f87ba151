"""What every tracker shares: the model layout it relies on, its result, and the entry point.

Tracker interface::

    track(model, reference, *, <method options>, seed=0) -> TrackResult

``model`` is a floating-base ``mujoco.MjModel``: one free joint (the root), every other degree
of freedom driven by ``motor`` actuators on joint transmissions (hinge, slide, or ball with the
gear giving the torque axis), floor plane at ``z = 0``. :func:`model_layout` reads this layout
and refuses models that do not fit (an actuator on the root, non-motor actuators).

Units: actuator "torques" in a :class:`TrackResult` are actuator forces (N m for joints); the
generalized force they produce is ``moment.T @ torques`` (``moment`` from :class:`ModelLayout`;
with unit gear axes the torque on the joint axis equals the actuator force).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol

import mujoco
import numpy as np

from physproj.errors import UsageError

from .reference import Reference

__all__ = ["ModelLayout", "TrackResult", "Tracker", "model_layout", "track", "METHODS"]


@dataclass(frozen=True, eq=False)
class ModelLayout:
    """How a floating-base model's coordinates and actuators are laid out.

    Attributes:
        root_joint: id of the free joint.
        root_body: id of the body the free joint moves (pelvis).
        root_qpos: ``(7,)`` qpos indices of the root (position xyz, quaternion wxyz).
        root_dofs: ``(6,)`` dof indices of the root (linear world-frame, angular local-frame).
        joint_dofs: ``(nv - 6,)`` the other dof indices.
        moment: ``(nu, nv)`` actuator moment arms: ``qfrc_actuator = moment.T @ force``.
        force_to_dof: ``(nu, nv)`` pseudo-inverse of ``moment.T``: the actuator forces producing a
            desired joint-space force (least squares where the actuation is not square).
        force_lo, force_hi: ``(nu,)`` actuator force bounds (ctrlrange x gain intersected with
            forcerange; infinite where unlimited). Symmetric for the humanoid: ``+-torque_limit``.
        ctrl_per_force: ``(nu,)`` ``ctrl = force * ctrl_per_force`` (1 / gain of the motor).
        total_mass: sum of body masses (kg).
        gravity: ``(3,)`` model gravity.
    """

    root_joint: int
    root_body: int
    root_qpos: np.ndarray
    root_dofs: np.ndarray
    joint_dofs: np.ndarray
    moment: np.ndarray
    force_to_dof: np.ndarray
    force_lo: np.ndarray
    force_hi: np.ndarray
    ctrl_per_force: np.ndarray
    total_mass: float
    gravity: np.ndarray


def model_layout(model: mujoco.MjModel) -> ModelLayout:
    """Read the floating-base layout of ``model`` (see module docstring); UsageError if it does not fit."""
    free = [j for j in range(model.njnt) if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE]
    if len(free) != 1:
        raise UsageError(f"trackers need exactly one free joint (the root); the model has {len(free)}")
    rj = free[0]
    qadr = int(model.jnt_qposadr[rj])
    dadr = int(model.jnt_dofadr[rj])
    root_dofs = np.arange(dadr, dadr + 6)
    joint_dofs = np.setdiff1d(np.arange(model.nv), root_dofs)

    nu, nv = model.nu, model.nv
    moment = np.zeros((nu, nv))
    force_lo = np.full(nu, -np.inf)
    force_hi = np.full(nu, np.inf)
    ctrl_per_force = np.ones(nu)
    for a in range(nu):
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_ACTUATOR, a) or f"#{a}"
        if (
            model.actuator_dyntype[a] != mujoco.mjtDyn.mjDYN_NONE
            or model.actuator_gaintype[a] != mujoco.mjtGain.mjGAIN_FIXED
            or model.actuator_biastype[a] != mujoco.mjtBias.mjBIAS_NONE
        ):
            raise UsageError(f"actuator {name}: trackers need motor actuators (force = gain * ctrl); choose: motor")
        if model.actuator_trntype[a] != mujoco.mjtTrn.mjTRN_JOINT:
            raise UsageError(f"actuator {name}: trackers need joint transmissions; choose: joint")
        j = int(model.actuator_trnid[a, 0])
        jt = model.jnt_type[j]
        adr = int(model.jnt_dofadr[j])
        gear = model.actuator_gear[a]
        if jt == mujoco.mjtJoint.mjJNT_FREE:
            raise UsageError(f"actuator {name} drives the root free joint; the root must stay unactuated")
        if jt == mujoco.mjtJoint.mjJNT_BALL:
            moment[a, adr : adr + 3] = gear[:3]
        else:
            moment[a, adr] = gear[0]
        gain = float(model.actuator_gainprm[a, 0])
        if gain == 0:
            raise UsageError(f"actuator {name} has zero gain")
        ctrl_per_force[a] = 1.0 / gain
        if model.actuator_ctrllimited[a]:
            lo, hi = sorted(model.actuator_ctrlrange[a] * gain)
            force_lo[a], force_hi[a] = max(force_lo[a], lo), min(force_hi[a], hi)
        if model.actuator_forcelimited[a]:
            lo, hi = model.actuator_forcerange[a]
            force_lo[a], force_hi[a] = max(force_lo[a], lo), min(force_hi[a], hi)
    if np.any(moment[:, root_dofs] != 0):
        raise UsageError("an actuator acts on the root dofs; the root must stay unactuated")
    force_to_dof = _force_to_dof(moment)
    return ModelLayout(
        root_joint=rj,
        root_body=int(model.jnt_bodyid[rj]),
        root_qpos=np.arange(qadr, qadr + 7),
        root_dofs=root_dofs,
        joint_dofs=joint_dofs,
        moment=moment,
        force_to_dof=force_to_dof,
        force_lo=force_lo,
        force_hi=force_hi,
        ctrl_per_force=ctrl_per_force,
        total_mass=float(np.sum(model.body_mass)),
        gravity=np.array(model.opt.gravity, float),
    )


#: Largest start velocities taken from a reference: root linear (m/s), other dofs (rad/s).
SAFE_QVEL = (10.0, 25.0)


def safe_qvel(layout: ModelLayout, qvel: np.ndarray) -> np.ndarray:
    """``qvel (nv,)`` with the root's linear part clipped to ``SAFE_QVEL[0]`` (norm) and every other
    dof to ``+-SAFE_QVEL[1]``."""
    v = np.clip(np.asarray(qvel, float), -SAFE_QVEL[1], SAFE_QVEL[1])
    lin = np.asarray(qvel, float)[layout.root_dofs[:3]]
    n = float(np.linalg.norm(lin))
    v[layout.root_dofs[:3]] = lin * min(1.0, SAFE_QVEL[0] / n) if n > 0 else lin
    return v


def _force_to_dof(moment: np.ndarray) -> np.ndarray:
    """``(nu, nv)`` pseudo-inverse of ``moment.T``; exact reciprocals when every actuator drives
    one dof and no dof has two actuators (the usual layout: no SVD needed)."""
    nu, nv = moment.shape
    nz = moment != 0
    if nu and np.all(nz.sum(axis=1) == 1) and np.all(nz.sum(axis=0) <= 1):
        out = np.zeros((nu, nv))
        a, j = np.nonzero(nz)
        out[a, j] = 1.0 / moment[a, j]
        return out
    return np.linalg.pinv(moment.T) if nu else np.zeros((0, nv))


@dataclass(frozen=True, eq=False)
class TrackResult:
    """Outcome of tracking one reference.

    All per-step arrays are recorded at **every simulation step** that ran (``N`` = steps run,
    ``N <= reference.num_steps``); row ``i`` is the state at ``t = i * dt`` *before* step ``i``'s
    control was applied, the torques applied during step ``i``, and the contact forces MuJoCo
    computed in step ``i``.

    Attributes:
        method: tracker name (``"pd"``, ``"pd+residual"``, ``"qp"``).
        dt: simulation timestep.
        qpos: ``(N, nq)`` simulated positions.
        qvel: ``(N, nv)`` simulated velocities.
        torques: ``(N, nu)`` actuator forces applied (within the actuator limits).
        contact_bodies: names of the contact-schedule bodies (the columns of ``contact_forces``).
        contact_forces: ``(N, B + 1, 3)`` world-frame total contact force on each schedule body
            (with its descendants) and, in the last column, on all other bodies.
        success: no failure criterion fired.
        frames_tracked: reference frames tracked before the failure (all of them on success).
        fail_step: simulation step where the failure was detected, or None.
        fail_reason: one line, or None on success.
        worst_deviation: largest distance (m) between a simulated body origin and the same body
            in the reference, over the checked steps (see ``FailureCriteria.check_every``).
        residual_force_max: largest root residual force norm (N) applied; 0 without residuals.
        residual_torque_max: largest root residual torque norm (N m); 0 without residuals.
        wall_s: wall-clock seconds of the whole call (setup + simulation).
        info: method-specific diagnostics (timings, gains, solver statistics).
    """

    method: str
    dt: float
    qpos: np.ndarray
    qvel: np.ndarray
    torques: np.ndarray
    contact_bodies: tuple[str, ...]
    contact_forces: np.ndarray
    success: bool
    frames_tracked: int
    fail_step: int | None
    fail_reason: str | None
    worst_deviation: float
    residual_force_max: float
    residual_torque_max: float
    wall_s: float
    info: Mapping[str, Any] = field(default_factory=dict)

    @property
    def num_steps(self) -> int:
        return self.qpos.shape[0]

    @property
    def final_state(self) -> tuple[np.ndarray, np.ndarray]:
        """``(qpos (nq,), qvel (nv,))`` of the last recorded row (step ``num_steps - 1``; on failure
        the state where it was detected): restart with ``reference.slice_steps(num_steps - 1)`` and
        ``init_qpos, init_qvel = final_state`` (recovery hook for re-planning or switching method)."""
        return self.qpos[-1].copy(), self.qvel[-1].copy()


class Tracker(Protocol):
    def __call__(
        self, model: mujoco.MjModel, reference: Reference, *, seed: int = 0, **options: Any
    ) -> TrackResult: ...


METHODS = ("pd", "qp", "mpc")


def track(
    model: mujoco.MjModel, reference: Reference, *, method: str = "qp", seed: int = 0, **options: Any
) -> TrackResult:
    """Track ``reference`` with the named method (``"pd"``, ``"qp"`` or ``"mpc"``); options go to
    that tracker (:func:`~.pd.track_pd`, :func:`~.qp.track_qp`, :func:`~.mpc.track_mpc`)."""
    if method == "pd":
        from .pd import track_pd

        return track_pd(model, reference, seed=seed, **options)
    if method == "qp":
        from .qp import track_qp

        return track_qp(model, reference, seed=seed, **options)
    if method == "mpc":
        from .mpc import track_mpc

        return track_mpc(model, reference, seed=seed, **options)
    raise UsageError(f"unknown tracking method {method!r}; choose one of: {', '.join(METHODS)}")


def check_reference(model: mujoco.MjModel, reference: Reference) -> None:
    """UsageError unless ``reference`` was resampled at ``model``'s timestep for its ``nq``."""
    if abs(reference.dt - model.opt.timestep) > 1e-12:
        raise UsageError(
            f"reference resampled at dt = {reference.dt:g} s but the model steps at {model.opt.timestep:g} s; "
            "rebuild the Reference with this model"
        )
    if reference.qpos.shape[1] != model.nq:
        raise UsageError(f"reference has nq = {reference.qpos.shape[1]}, the model {model.nq}")


#: A start pose whose lowest point is within this height of the floor (m) is put on it.
START_TOUCH = 0.05


def start_clearance(model: mujoco.MjModel, data: mujoco.MjData, touch: float = START_TOUCH) -> float:
    """Height (m) to lower the root by so that the start pose in ``data.qpos`` touches the floor.

    The lowest point of the moving collision geoms is brought to ``z = 0`` when it is within
    ``touch`` above the floor or below it (penetration would pop the body up on the first step);
    a pose higher up (a clip that starts in flight) keeps its height (0 is returned). Why: a
    reference whose planted foot hovers a centimetre or two above the floor (floor estimate,
    foot geometry) started the simulation in free fall: a Bandai run lost its push-off that way
    and fell within 0.6 s.
    """
    from physproj.metrics.geometry import geom_lowest_local

    mujoco.mj_kinematics(model, data)
    zmin = np.inf
    for g in range(model.ngeom):
        if model.body_weldid[model.geom_bodyid[g]] == 0 or not (model.geom_contype[g] or model.geom_conaffinity[g]):
            continue
        R = data.geom_xmat[g].reshape(1, 3, 3)
        p = data.geom_xpos[g] + R[0] @ geom_lowest_local(model, g, R)[0]
        zmin = min(zmin, float(p[2]))
    if not np.isfinite(zmin) or zmin > touch:
        return 0.0
    return zmin


# ---------------------------------------------------------------------- shared run machinery
class _Run:
    """Setup and per-step recording shared by the trackers (internal).

    Creates the MjData, the contact schedule, the failure monitor and preallocated recording
    buffers; :meth:`result` assembles the :class:`TrackResult`.
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        reference: Reference,
        *,
        contact_bodies: Any = None,
        schedule: Any = None,
        criteria: Any = None,
        init_qpos: np.ndarray | None = None,
        init_qvel: np.ndarray | None = None,
        record_contacts: bool = True,
    ) -> None:
        from .contacts import contact_groups, contact_schedule
        from .failure import FailureMonitor

        check_reference(model, reference)
        self.model = model
        self.reference = reference
        self.layout = model_layout(model)
        self.schedule = schedule if schedule is not None else contact_schedule(model, reference, contact_bodies)
        self.monitor = FailureMonitor(model, reference, self.schedule, criteria, root_body=self.layout.root_body)
        self.check_every = self.monitor.c.check_every
        d = mujoco.MjData(model)
        d.qpos[:] = reference.qpos[0] if init_qpos is None else init_qpos
        if init_qpos is None:
            d.qpos[self.layout.root_qpos[2]] -= start_clearance(model, d)
        # the reference's first velocity is a one-sided difference: a glitch in the first frames
        # (a limb flipping) makes it wild, so a start from the reference is clipped to SAFE_QVEL
        d.qvel[:] = safe_qvel(self.layout, reference.qvel[0]) if init_qvel is None else init_qvel
        self.data = d
        N = reference.num_steps
        self.N = N
        # rows recorded, and the first failure (set by begin_step)
        self.n = N
        self.fail_step: int | None = None
        self.reason: str | None = None
        self.qpos = np.zeros((N, model.nq))
        self.qvel = np.zeros((N, model.nv))
        self.torques = np.zeros((N, model.nu))
        B = len(self.schedule.body_ids)
        self.record_contacts = record_contacts
        self.contact_forces = np.zeros((N, B + 1, 3))
        # aggregation of body contact forces into schedule columns (+ "other"); static bodies
        # (the floor) carry the reactions and are left out
        grp = contact_groups(model, self.schedule.body_ids)
        agg = np.zeros((B + 1, model.nbody))
        for b in range(model.nbody):
            if model.body_weldid[b] != 0:
                agg[grp[b], b] = 1.0
        self.agg = agg

    def begin_step(self, i: int, stop_on_failure: bool) -> bool:
        """Record the state before step ``i`` and, at the monitor's check steps, poll it.

        The first failure sets ``fail_step`` and ``reason``; with ``stop_on_failure`` the run ends
        there (``n = i + 1`` rows kept) and True is returned, else it goes on to the end.
        """
        d = self.data
        self.qpos[i] = d.qpos
        self.qvel[i] = d.qvel
        if i % self.check_every == 0:
            r = self.monitor.check(d, i)
            if r is not None and self.reason is None:
                self.fail_step, self.reason = i, r
                if stop_on_failure:
                    self.n = i + 1
                    return True
        return False

    def store_contacts(self, i: int) -> None:
        """Record step ``i``'s contact forces (call right after ``mj_step``/``mj_step2``): the linear
        part of ``cfrc_ext`` (contact forces on each body, world frame) summed per schedule column."""
        if self.record_contacts:
            mujoco.mj_rnePostConstraint(self.model, self.data)
            np.dot(self.agg, self.data.cfrc_ext[:, 3:], out=self.contact_forces[i])

    def result(
        self,
        method: str,
        n: int,
        fail_step: int | None,
        reason: str | None,
        *,
        residual_force_max: float = 0.0,
        residual_torque_max: float = 0.0,
        wall_s: float,
        info: Mapping[str, Any] | None = None,
    ) -> TrackResult:
        ref = self.reference
        # frames strictly before the step where the failure was detected
        frames = ref.num_frames if reason is None else ref.frames_before_step(int(fail_step or 0))
        return TrackResult(
            method=method,
            dt=ref.dt,
            qpos=self.qpos[:n].copy(),
            qvel=self.qvel[:n].copy(),
            torques=self.torques[:n].copy(),
            contact_bodies=tuple(self.schedule.bodies),
            contact_forces=self.contact_forces[:n].copy(),
            success=reason is None,
            frames_tracked=int(frames),
            fail_step=fail_step,
            fail_reason=reason,
            worst_deviation=float(self.monitor.worst_deviation),
            residual_force_max=float(residual_force_max),
            residual_torque_max=float(residual_torque_max),
            wall_s=float(wall_s),
            info=dict(info or {}),
        )
