"""``PhysicsGuidedScheduler``: physics projection inside any diffusers DDIM-like scheduler.

Wraps the scheduler instead of forking it. At a scheduled ``timestep`` ``.step`` computes the x0
the model predicts, projects it (``projector(x0, t) -> x0``), re-derives the model output that
predicts the projected x0 at the same ``sample`` (see :mod:`physproj.diffusion.ddim` for the
formulas), and hands that to the wrapped scheduler's own ``step``. The wrapped scheduler's output
type comes back; its ``pred_original_sample`` is the projected x0.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import Any

import torch

from ..errors import UsageError
from .ddim import PREDICTION_TYPES, model_output_from_x0, predict_x0
from .schedule import ProjectionSchedule

__all__ = ["PhysicsGuidedScheduler"]


class PhysicsGuidedScheduler:
    """Wrap ``scheduler`` (a diffusers ``DDIMScheduler`` or any scheduler exposing ``alphas_cumprod``
    and ``config.prediction_type``) so that x0 is projected at the ``schedule``'s timesteps.

    Args:
        scheduler: the wrapped scheduler; configure it with ``clip_sample=False`` and
            ``thresholding=False`` (both would clamp the projected x0).
        projector: ``projector(x0, t) -> x0`` on the sampler's tensors (same shape, device, dtype).
        schedule: a :class:`ProjectionSchedule`, any container of timestep values, or ``None`` for
            every step.
    """

    def __init__(self, scheduler: Any, projector: Callable[[torch.Tensor, int], torch.Tensor], schedule: ProjectionSchedule | Iterable | None = None):
        cfg = getattr(scheduler, "config", None)
        if cfg is None or not hasattr(scheduler, "alphas_cumprod"):
            raise UsageError("PhysicsGuidedScheduler needs a scheduler with alphas_cumprod and config.prediction_type (e.g. diffusers.DDIMScheduler)")
        if _cfg(cfg, "clip_sample", False):
            raise ValueError(
                "the wrapped scheduler clips x0 (clip_sample=True), which would clamp the projected x0; "
                "diffusers' DDIMScheduler defaults to clip_sample=True: create it with clip_sample=False"
            )
        if _cfg(cfg, "thresholding", False):
            raise ValueError("the wrapped scheduler applies dynamic thresholding to x0, which would clamp the projected x0: create it with thresholding=False")
        pt = _cfg(cfg, "prediction_type", "epsilon")
        if pt not in PREDICTION_TYPES:
            raise ValueError(f"unsupported prediction_type {pt!r}; supported: {', '.join(PREDICTION_TYPES)}")
        self.scheduler = scheduler
        self.projector = projector
        self.schedule = ProjectionSchedule.coerce(schedule)
        self.projected_timesteps: list[int] = []

    def __getattr__(self, name: str) -> Any:
        # Everything else (set_timesteps, timesteps, config, add_noise, ...) is the wrapped scheduler's.
        if name == "scheduler":
            raise AttributeError(name)
        return getattr(self.scheduler, name)

    @property
    def prediction_type(self) -> str:
        return _cfg(self.scheduler.config, "prediction_type", "epsilon")

    def is_scheduled(self, timestep: Any) -> bool:
        return self.schedule is None or timestep in self.schedule

    def step(self, model_output: torch.Tensor, timestep: Any, sample: torch.Tensor, *args: Any, **kwargs: Any) -> Any:
        t = int(timestep.item() if hasattr(timestep, "item") else timestep)
        if self.is_scheduled(t):
            a_t = self.scheduler.alphas_cumprod[t].to(device=sample.device, dtype=sample.dtype)
            x0 = predict_x0(model_output, sample, a_t, self.prediction_type)
            x0p = self.projector(x0, t)
            if x0p.shape != x0.shape:
                raise ValueError(f"projector returned shape {tuple(x0p.shape)}, expected {tuple(x0.shape)}")
            x0p = x0p.to(device=sample.device, dtype=sample.dtype)
            model_output = model_output_from_x0(x0p, sample, a_t, self.prediction_type)
            self.projected_timesteps.append(t)
        return self.scheduler.step(model_output, timestep, sample, *args, **kwargs)


def _cfg(cfg: Any, key: str, default: Any) -> Any:
    if isinstance(cfg, dict):
        return cfg.get(key, default)
    return getattr(cfg, key, default)
