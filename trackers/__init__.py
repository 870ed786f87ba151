"""Tracking controllers (installed as ``physproj.trackers``): make a MuJoCo humanoid follow a reference.

* :mod:`.reference`: :class:`Reference`, the clip resampled to the simulation step.
* :mod:`.contacts`: the contact schedule (which bodies the reference puts on the floor).
* :mod:`.pd`: PD + contact-aware inverse-dynamics feed-forward, optional root residuals.
* :mod:`.qp`: contact-aware whole-body QP controller (the default).
* :mod:`.mpc`: sampling-based MPC (predictive sampling over PD-target offsets) for jumps, runs, kicks.
* :mod:`.failure`: fall / divergence detection.

``track(model, reference, method="pd" | "qp" | "mpc", ...)`` dispatches by name (``mpc`` is
another module, imported on demand).
"""

from .base import METHODS, ModelLayout, TrackResult, Tracker, model_layout, track
from .contacts import ContactSchedule, contact_schedule, default_contact_bodies
from .failure import FailureCriteria, FailureMonitor
from .mpc import MPCWeights, track_mpc
from .pd import feedforward, pd_gains, track_pd
from .qp import QPController, QPGains, QPSolution, QPWeights, track_qp
from .reference import Reference, kinematics

__all__ = [
    "METHODS",
    "ContactSchedule",
    "FailureCriteria",
    "FailureMonitor",
    "MPCWeights",
    "ModelLayout",
    "QPController",
    "QPGains",
    "QPSolution",
    "QPWeights",
    "Reference",
    "TrackResult",
    "Tracker",
    "contact_schedule",
    "default_contact_bodies",
    "feedforward",
    "kinematics",
    "model_layout",
    "pd_gains",
    "track",
    "track_pd",
    "track_qp",
    "track_mpc",
]
