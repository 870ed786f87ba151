"""Physics projection inside diffusion samplers (PhysDiff-style).

* :class:`ProjectionSchedule` -- when to project, in the sampler's own timestep values.
* :func:`ddim_sample` -- a reference DDIM sampler with the hook.
* :class:`PhysicsGuidedScheduler` -- wraps a diffusers scheduler.
* :class:`ProjectingDenoisedFn` -- a guided-diffusion / MDM ``denoised_fn``.
"""

from .codecs import HumanML3DCodec, JointPositionCodec, MotionTensorProjector, project_each, resolve_lengths
from .ddim import ddim_sample, ddim_step, eps_from_x0, model_output_from_x0, predict_x0
from .guided import ProjectingDenoisedFn
from .mdm import mdm_denoised_fn
from .schedule import ProjectionSchedule
from .scheduler import PhysicsGuidedScheduler

__all__ = [
    "ProjectionSchedule",
    "ddim_sample",
    "ddim_step",
    "predict_x0",
    "eps_from_x0",
    "model_output_from_x0",
    "PhysicsGuidedScheduler",
    "ProjectingDenoisedFn",
    "HumanML3DCodec",
    "JointPositionCodec",
    "MotionTensorProjector",
    "project_each",
    "resolve_lengths",
    "mdm_denoised_fn",
]
