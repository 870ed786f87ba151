"""When to project: a small value object over the sampler's own timestep values.

PhysDiff (Yuan et al., ICCV 2023) found its best schedule to be 4 consecutive projections at the
end of 50 DDIM steps: ``ProjectionSchedule.end(4, scheduler.timesteps)``.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from ..errors import UsageError

__all__ = ["ProjectionSchedule"]


def _as_int_list(timesteps: Iterable) -> list[int]:
    if hasattr(timesteps, "detach"):  # torch tensor
        timesteps = timesteps.detach().cpu().numpy()
    return [int(t) for t in np.asarray(list(timesteps) if not isinstance(timesteps, np.ndarray) else timesteps).reshape(-1)]


@dataclass(frozen=True)
class ProjectionSchedule:
    """The set of timestep values at which the sampler's x0 prediction is projected.

    Attributes:
        timesteps: the scheduled timestep values (entries of the sampler's timestep sequence).
    """

    timesteps: frozenset[int]

    def __contains__(self, t: object) -> bool:
        try:
            return int(t) in self.timesteps  # type: ignore[call-overload]
        except (TypeError, ValueError):
            return False

    def __len__(self) -> int:
        return len(self.timesteps)

    def __iter__(self):
        return iter(sorted(self.timesteps, reverse=True))

    # -------------------------------------------------------------- constructors
    @classmethod
    def explicit(cls, timesteps: Iterable) -> ProjectionSchedule:
        return cls(frozenset(_as_int_list(timesteps)))

    @classmethod
    def from_step_indices(cls, indices: Iterable[int], timesteps: Sequence) -> ProjectionSchedule:
        """Steps by position in the sampling order (0 = first, noisiest step; -1 = last)."""
        ts = _as_int_list(timesteps)
        out = set()
        for i in indices:
            i = int(i)
            if not -len(ts) <= i < len(ts):
                raise UsageError(f"step index {i} is outside the {len(ts)} sampling steps")
            out.add(ts[i])
        return cls(frozenset(out))

    @classmethod
    def end(cls, k: int, timesteps: Sequence) -> ProjectionSchedule:
        """The last ``k`` steps (PhysDiff's best: ``end(4, ...)`` of 50 DDIM steps)."""
        n = len(_as_int_list(timesteps))
        cls._check_k(k, n)
        return cls.from_step_indices(range(n - k, n), timesteps)

    @classmethod
    def start(cls, k: int, timesteps: Sequence) -> ProjectionSchedule:
        """The first ``k`` steps."""
        n = len(_as_int_list(timesteps))
        cls._check_k(k, n)
        return cls.from_step_indices(range(k), timesteps)

    @classmethod
    def uniform(cls, k: int, timesteps: Sequence) -> ProjectionSchedule:
        """``k`` steps spread evenly over the run, the last step always included."""
        n = len(_as_int_list(timesteps))
        cls._check_k(k, n)
        idx = np.unique(np.round(np.linspace(n - 1, 0, k, endpoint=False)[::-1]).astype(int)) if k else []
        return cls.from_step_indices(idx, timesteps)

    @classmethod
    def spacing(cls, every: int, timesteps: Sequence, *, offset: int = 0) -> ProjectionSchedule:
        """Every ``every``-th step counted back from the last (``offset`` shifts it)."""
        if every < 1:
            raise UsageError(f"spacing must be >= 1, got {every}")
        n = len(_as_int_list(timesteps))
        return cls.from_step_indices(range(n - 1 - offset, -1, -every), timesteps)

    @classmethod
    def every(cls, timesteps: Sequence) -> ProjectionSchedule:
        return cls.explicit(timesteps)

    @classmethod
    def coerce(cls, schedule: ProjectionSchedule | Iterable | None, timesteps: Sequence | None = None) -> ProjectionSchedule | None:
        """A schedule from a schedule, any container of timesteps, or None (meaning: every step)."""
        if schedule is None or isinstance(schedule, ProjectionSchedule):
            return schedule
        return cls.explicit(schedule)

    @staticmethod
    def _check_k(k: int, n: int) -> None:
        if not 0 <= k <= n:
            raise UsageError(f"cannot schedule {k} projections in {n} sampling steps")
