"""A reference DDIM sampler with a projection hook.

Notation of Song, Meng & Ermon, "Denoising Diffusion Implicit Models" (ICLR 2021), eq. (12), with
``a_t`` the cumulative product of alphas (``alphas_cumprod``; the paper's alpha_t):

    x0_hat    = (x_t - sqrt(1 - a_t) * eps) / sqrt(a_t)                  (epsilon prediction)
    sigma_t   = eta * sqrt((1 - a_prev) / (1 - a_t)) * sqrt(1 - a_t / a_prev)
    x_prev    = sqrt(a_prev) * x0_hat + sqrt(1 - a_prev - sigma_t^2) * eps + sigma_t * z

PhysDiff (Yuan et al. 2023) replaces ``x0_hat`` by its physics projection ``P(x0_hat)`` at the
scheduled steps and re-derives ``eps`` from it, ``eps = (x_t - sqrt(a_t) P(x0_hat)) / sqrt(1 - a_t)``,
so the update stays on the DDIM trajectory of the projected sample.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch

from ..errors import UsageError
from .schedule import ProjectionSchedule

__all__ = ["PREDICTION_TYPES", "predict_x0", "eps_from_x0", "model_output_from_x0", "ddim_step", "ddim_sample"]

PREDICTION_TYPES = ("epsilon", "sample", "v_prediction")


def _check(prediction_type: str) -> None:
    if prediction_type not in PREDICTION_TYPES:
        raise UsageError(f"unknown prediction_type {prediction_type!r}; choose one of: {', '.join(PREDICTION_TYPES)}")


def predict_x0(model_output: torch.Tensor, x_t: torch.Tensor, a_t: torch.Tensor, prediction_type: str) -> torch.Tensor:
    """x0 from the model output: epsilon, the sample itself, or v = sqrt(a) eps - sqrt(1-a) x0."""
    _check(prediction_type)
    if prediction_type == "epsilon":
        return (x_t - (1 - a_t) ** 0.5 * model_output) / a_t**0.5
    if prediction_type == "sample":
        return model_output
    return a_t**0.5 * x_t - (1 - a_t) ** 0.5 * model_output


def eps_from_x0(x0: torch.Tensor, x_t: torch.Tensor, a_t: torch.Tensor) -> torch.Tensor:
    return (x_t - a_t**0.5 * x0) / (1 - a_t) ** 0.5


def model_output_from_x0(x0: torch.Tensor, x_t: torch.Tensor, a_t: torch.Tensor, prediction_type: str) -> torch.Tensor:
    """The model output that would have predicted ``x0`` at ``x_t`` (inverse of :func:`predict_x0`)."""
    _check(prediction_type)
    if prediction_type == "sample":
        return x0
    eps = eps_from_x0(x0, x_t, a_t)
    if prediction_type == "epsilon":
        return eps
    return a_t**0.5 * eps - (1 - a_t) ** 0.5 * x0


def ddim_step(
    x_t: torch.Tensor,
    x0: torch.Tensor,
    a_t: torch.Tensor,
    a_prev: torch.Tensor,
    eta: float = 0.0,
    noise: torch.Tensor | None = None,
) -> torch.Tensor:
    """One DDIM update from ``x_t`` given the (possibly projected) ``x0`` (eq. 12)."""
    eps = eps_from_x0(x0, x_t, a_t)
    sigma = eta * ((1 - a_prev) / (1 - a_t)) ** 0.5 * (1 - a_t / a_prev) ** 0.5
    out = a_prev**0.5 * x0 + (1 - a_prev - sigma**2).clamp(min=0) ** 0.5 * eps
    if eta > 0:
        if noise is None:
            raise UsageError("ddim_step with eta > 0 needs noise")
        out = out + sigma * noise
    return out


def ddim_sample(
    model: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    x_T: torch.Tensor,
    alphas_cumprod: torch.Tensor,
    timesteps: Sequence[int],
    *,
    eta: float = 0.0,
    prediction_type: str = "epsilon",
    projector: Callable[[torch.Tensor, int], torch.Tensor] | None = None,
    schedule: ProjectionSchedule | Sequence[int] | None = None,
    generator: torch.Generator | None = None,
    final_alpha_cumprod: float | None = None,
) -> torch.Tensor:
    """Sample with DDIM from ``x_T`` over ``timesteps`` (descending), projecting x0 at ``schedule``.

    ``model(x_t, t) -> model_output`` in ``prediction_type``; ``projector(x0, t) -> x0``; ``schedule``
    ``None`` projects at every step (when a projector is given). The step after the last uses
    ``final_alpha_cumprod`` (default ``alphas_cumprod[0]``, as diffusers' ``set_alpha_to_one=False``).
    """
    _check(prediction_type)
    sched = ProjectionSchedule.coerce(schedule)
    ts = [int(t) for t in timesteps]
    x = x_T
    ac = alphas_cumprod.to(device=x.device, dtype=x.dtype)
    final = ac[0] if final_alpha_cumprod is None else torch.as_tensor(final_alpha_cumprod, dtype=x.dtype, device=x.device)
    for i, t in enumerate(ts):
        a_t = ac[t]
        a_prev = ac[ts[i + 1]] if i + 1 < len(ts) else final
        out = model(x, torch.as_tensor(t, device=x.device))
        x0 = predict_x0(out, x, a_t, prediction_type)
        if projector is not None and (sched is None or t in sched):
            x0 = projector(x0, t)
        noise = None
        if eta > 0:
            noise = torch.randn(x.shape, generator=generator, device=x.device, dtype=x.dtype)
        x = ddim_step(x, x0, a_t, a_prev, eta, noise)
    return x
