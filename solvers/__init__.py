"""Trajectory optimisation (installed as ``physproj.solvers``): CasADi + Ipopt spacetime solves.

* :mod:`.dynamics`: the MuJoCo model's rigid-body dynamics written symbolically in CasADi
  (forward kinematics, recursive Newton-Euler inverse dynamics in MuJoCo's generalised
  coordinates, mass matrix, quaternion-aware position integration), checked against C MuJoCo.
* :mod:`.spacetime`: one window of frames optimised with Ipopt: floating-base dynamics with an
  unactuated root, contact forces in the friction cone at the scheduled foot contacts, no slip, no
  penetration, joint and torque limits; closest to the reference.
* :mod:`.schedule`: the contact schedule refined by the solve (stance ends released, touch-downs
  added, re-solved warm-started; ``SpacetimeOptions.refine_rounds``).
* :mod:`.windows`: long clips by overlapping windows with continuity constraints and warm starts.
"""

from .dynamics import ExternalForce, Kinematics, RigidBodyModel, rigid_body_model, rne
from .spacetime import (
    FEASIBLE_STOP_TOL,
    ContactPlan,
    ContactPoints,
    DynamicsResidual,
    SpacetimeOptions,
    SpacetimeProblem,
    TrajOptResult,
    chart_coordinates,
    contact_plan,
    contact_points,
    default_contact_bodies,
    dynamics_residual,
    guard_points,
    resample_schedule,
    spacetime,
)
from .schedule import ScheduleRefinement, refine_schedule, solve_refined
from .windows import optimise_clip, window_starts

__all__ = [
    "ContactPlan",
    "ContactPoints",
    "DynamicsResidual",
    "ExternalForce",
    "Kinematics",
    "RigidBodyModel",
    "ScheduleRefinement",
    "SpacetimeOptions",
    "SpacetimeProblem",
    "TrajOptResult",
    "FEASIBLE_STOP_TOL",
    "chart_coordinates",
    "contact_plan",
    "contact_points",
    "default_contact_bodies",
    "dynamics_residual",
    "guard_points",
    "optimise_clip",
    "refine_schedule",
    "resample_schedule",
    "rigid_body_model",
    "rne",
    "solve_refined",
    "spacetime",
    "window_starts",
]
