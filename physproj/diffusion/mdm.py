"""Physics projection inside MDM's sampler (the Human Motion Diffusion Model, Tevet et al. 2023).

MDM samples normalised HumanML3D features shaped ``(B, 263, 1, T)`` with guided-diffusion's
``p_sample_loop`` / ``ddim_sample_loop``, both of which accept ``denoised_fn``: a function applied
to every x0 prediction, once per sampling step, whose output the step then uses (DDIM re-derives
its epsilon from it). :func:`mdm_denoised_fn` builds one that projects at PhysDiff's steps::

    from physproj.diffusion.codecs import project_each
    from physproj.diffusion.mdm import mdm_denoised_fn

    fn = mdm_denoised_fn(project_each(method="pd", seed=0), num_steps=diffusion.num_timesteps,
                         mean=data.dataset.mean, std=data.dataset.std,
                         lengths=model_kwargs["y"]["lengths"])
    sample = diffusion.ddim_sample_loop(model, (B, 263, 1, T), clip_denoised=False,
                                        model_kwargs=model_kwargs, denoised_fn=fn)

``num_steps`` must be the number of steps the loop runs (``diffusion.num_timesteps`` of the
respaced diffusion, e.g. 50 for ``ddim50``; fewer if ``skip_timesteps`` is used): the function
counts its calls to know the step. ``clip_denoised=False`` keeps the projected x0 unclamped.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

from .codecs import HumanML3DCodec, MotionProjector, MotionTensorProjector
from .guided import ProjectingDenoisedFn

__all__ = ["mdm_denoised_fn"]


def mdm_denoised_fn(
    motion_projector: MotionProjector,
    num_steps: int,
    mean: Any,
    std: Any,
    lengths: Any = None,
    steps: Iterable[int] | None = None,
) -> ProjectingDenoisedFn:
    """A ``denoised_fn`` for MDM's samplers that projects the batch's x0 at the scheduled steps.

    Args:
        motion_projector: ``motions -> motions`` (one call per scheduled step with all ``B``
            samples), e.g. :func:`physproj.diffusion.codecs.project_each`.
        num_steps: sampling steps of one run (the loop's ``num_timesteps``).
        mean, std: ``(263,)`` normalisation statistics of the model (arrays, tensors or ``.npy``
            paths).
        lengths: per-sample valid frames (``model_kwargs["y"]["lengths"]``) or MDM's mask
            ``(B, 1, 1, T)``; frames past a sample's length pass through untouched. ``None``: all.
        steps: step indices to project at (0 = the noisiest, negative from the end); ``None``:
            PhysDiff's best schedule, the last 4.

    Returns:
        a :class:`~physproj.diffusion.ProjectingDenoisedFn` on ``(B, 263, 1, T)`` tensors; its
        ``projector`` is the :class:`~physproj.diffusion.codecs.MotionTensorProjector` (its
        ``deviation_mm`` records how far each projection moved the batch).
    """
    codec = HumanML3DCodec(mean, std, layout="mdm")
    return ProjectingDenoisedFn(MotionTensorProjector(codec, motion_projector, lengths), num_steps, steps)
