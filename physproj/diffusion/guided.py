"""guided-diffusion / MDM samplers: a ``denoised_fn`` that projects at scheduled steps.

OpenAI's guided-diffusion (and MDM, which builds on it) passes ``denoised_fn(x_start)`` to
``p_sample_loop`` / ``ddim_sample_loop``; it is applied to every x0 prediction, once per sampling
step. :class:`ProjectingDenoisedFn` counts its calls to know the step (step ``i`` of ``num_steps``
in sampling order, ``i = 0`` the noisiest), projects only at scheduled step indices, and starts
counting again after ``num_steps`` calls (a new sampling run) or on :meth:`reset`.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable

import torch

from ..errors import UsageError

__all__ = ["ProjectingDenoisedFn"]


class ProjectingDenoisedFn:
    """``denoised_fn``-compatible projection.

    Args:
        projector: ``projector(x0, step_index) -> x0`` on the sampler's tensors.
        num_steps: sampling steps per run (e.g. 50 for DDIM-50, 1000 for the full chain).
        steps: scheduled step indices (negative counts from the end); ``None``: PhysDiff's best,
            the last 4.
    """

    def __init__(self, projector: Callable[[torch.Tensor, int], torch.Tensor], num_steps: int, steps: Iterable[int] | None = None):
        if num_steps < 1:
            raise UsageError(f"num_steps must be >= 1, got {num_steps}")
        self.projector = projector
        self.num_steps = int(num_steps)
        raw = list(range(-4, 0)) if steps is None else [int(s) for s in steps]
        norm = set()
        for s in raw:
            if not -num_steps <= s < num_steps:
                raise UsageError(f"step index {s} is outside the {num_steps} sampling steps")
            norm.add(s % num_steps)
        self.steps = frozenset(norm)
        self.calls = 0
        self.projected_steps: list[int] = []

    def reset(self) -> None:
        self.calls = 0
        self.projected_steps = []

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        if self.calls >= self.num_steps:  # a new sampling run
            self.reset()
        i = self.calls
        self.calls += 1
        if i in self.steps:
            self.projected_steps.append(i)
            return self.projector(x, i)
        return x
