"""Physical-plausibility metrics of motions.

Three families:

* :mod:`~physproj.metrics.joint` — the published joint-based numbers: PhysDiff/CLoSD ``penetrate``,
  ``float``, ``skate``, ``phys_err`` (mm) and GMD's ``skate_ratio``, on joint positions.
* :mod:`~physproj.metrics.geometry` — on a MuJoCo humanoid's collision geometry along a ``qpos``
  trajectory: ``geo_penetrate``, ``geo_float``, ``geo_skate`` (mm), ``jerk`` (m/s^3),
  ``joint_limit`` (fraction of frames), and ``deviation_mm`` (MPJPE to a reference).
* :mod:`~physproj.metrics.feasibility` — whether non-negative friction-limited floor forces can
  explain the motion's floating-base wrench: ``unexplained_force``, ``unexplained_force_p95``
  (per body weight), ``unexplained_torque`` (per body weight x 1 m); and the same force question
  asked of the centroidal momentum, free of any velocity scheme (the CoM's acceleration and the
  change of the angular momentum about it, from positions alone):
  ``unexplained_force_com``, ``unexplained_force_com_p95``, ``unexplained_torque_com``.

:func:`compute_metrics` computes every family its inputs allow.
"""

from __future__ import annotations

from typing import Any

import mujoco
import numpy as np

from ..motion import Motion
from .feasibility import VELOCITY_SCHEMES, FeasibilityResult, angular_momentum, centroidal_wrench, com_force_balance, contact_feasibility, finite_differences, required_wrench, root_wrench, simulation_velocity
from .geometry import GeometryFrames, geometry_frames, geometry_metrics, joint_limit_violations, mpjpe
from .joint import (
    CONTACT_TOLERANCE,
    JointFrameMetrics,
    foot_joints,
    joint_frame_metrics,
    joint_metrics,
    pooled_joint_metrics,
)
from .report import METRIC_KEYS, METRIC_UNITS, format_table, to_json

__all__ = [
    "compute_metrics",
    "joint_metrics",
    "pooled_joint_metrics",
    "joint_frame_metrics",
    "JointFrameMetrics",
    "foot_joints",
    "CONTACT_TOLERANCE",
    "geometry_metrics",
    "geometry_frames",
    "GeometryFrames",
    "joint_limit_violations",
    "mpjpe",
    "angular_momentum",
    "centroidal_wrench",
    "com_force_balance",
    "contact_feasibility",
    "FeasibilityResult",
    "finite_differences",
    "simulation_velocity",
    "VELOCITY_SCHEMES",
    "required_wrench",
    "root_wrench",
    "METRIC_KEYS",
    "METRIC_UNITS",
    "format_table",
    "to_json",
]

_FEASIBILITY_KEYS = ("unexplained_force", "unexplained_force_p95", "unexplained_torque", "unexplained_force_com", "unexplained_force_com_p95", "unexplained_torque_com")


def compute_metrics(
    motion: Motion,
    humanoid: Any = None,
    qpos: np.ndarray | None = None,
    ref: Motion | np.ndarray | None = None,
) -> dict[str, float]:
    """Every metric the inputs allow, keyed as in :data:`METRIC_KEYS`.

    * Joint metrics (``penetrate``, ``float``, ``skate``, ``phys_err``, ``skate_ratio``) always, on
      ``motion.positions`` at ``motion.fps``, feet from :func:`foot_joints`.
    * Geometry (``geo_*``, ``jerk``, ``joint_limit``) and feasibility (``unexplained_*``) when a
      humanoid and a trajectory are both available: ``humanoid`` is an ``MjModel`` or any object with
      ``.model`` (and optionally ``.total_mass``, used to normalise the feasibility forces); the
      trajectory is ``qpos`` if given, else ``motion.qpos``, at ``motion.qpos_fps`` if set, else
      ``motion.fps``; ``geo_skate`` and ``jerk`` on the scale of ``motion.fps`` (``frame_fps`` of
      :func:`~physproj.metrics.geometry.geometry_metrics`: a simulation scored against its input
      compares with the input's figures). Feasibility keys are NaN for trajectories shorter than 3 frames. A trajectory
      at the model's own timestep (simulator output) is differenced with the simulator's state
      velocities (:func:`~physproj.metrics.feasibility.simulation_velocity`), any other with
      central differences.
    * ``deviation_mm`` when ``ref`` (a Motion, or ``(T, J, 3)`` positions at ``motion.fps``) is given:
      MPJPE of ``motion.positions`` against it.
    """
    out = joint_metrics(motion.positions, motion.fps, foot_joints(motion.skeleton, motion.positions))

    model = humanoid if isinstance(humanoid, mujoco.MjModel) else getattr(humanoid, "model", None)
    if humanoid is not None and not isinstance(model, mujoco.MjModel):
        raise TypeError(f"humanoid must be an MjModel or have a .model MjModel, got {type(humanoid).__name__}")
    traj = qpos if qpos is not None else motion.qpos
    if model is not None and traj is not None:
        fps = float(motion.qpos_fps) if motion.qpos_fps else motion.fps
        out.update(geometry_metrics(model, traj, fps, frame_fps=motion.fps))
        if np.asarray(traj).shape[0] >= 3:
            mass = getattr(humanoid, "total_mass", None)
            res = contact_feasibility(model, traj, fps, total_mass=None if mass is None else float(mass), velocity=simulation_velocity(model, fps))
            out.update(
                unexplained_force=res.unexplained_force,
                unexplained_force_p95=res.unexplained_force_p95,
                unexplained_torque=res.unexplained_torque,
                unexplained_force_com=res.unexplained_force_com,
                unexplained_force_com_p95=res.unexplained_force_com_p95,
                unexplained_torque_com=res.unexplained_torque_com,
            )
        else:
            out.update(dict.fromkeys(_FEASIBILITY_KEYS, float("nan")))

    if ref is not None:
        if isinstance(ref, Motion):
            out["deviation_mm"] = mpjpe(motion.positions, ref.positions, motion.fps, ref.fps)
        else:
            out["deviation_mm"] = mpjpe(motion.positions, np.asarray(ref, dtype=float))
    return out
