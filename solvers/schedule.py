"""Contact-schedule refinement by the solve: where the optimum disagrees with the schedule.

The spacetime problem takes its contact schedule from the reference (feet near the floor) and
keeps it fixed: a scheduled stance frame must rest on the floor without sliding, a swing frame
may carry no force. A reference schedule is wrong in both directions at the edges of contact
phases: a foot the reference still holds near the floor while the optimum no longer needs it
(it could lift, and is pinned), and a foot the reference lifts a few centimetres while the
optimum puts it on the floor (it touches, and may not push). :func:`refine_schedule` reads both
off one solution, with the window's frames at the solver rate:

* **release**: the frames at either end of a stance run of column ``c`` (a maximal run of
  scheduled frames) whose contact forces in the optimum total less than ``release_force`` body
  weights and where the reference holds the column more than ``touch_tol`` above the floor: they become swing frames, working inward from each end while the force stays low
  (a run whose every frame is below the threshold is released whole; an end at the window's
  first or last frame is left alone, the run may continue beyond the window). The optimum stays feasible
  for the refined schedule (its forces there were ~0 and its points were at ``z >= 0``), so the
  re-solve can only keep or lower the objective; the foot is then free to follow the reference.
* **touch-down**: the swing frames where the optimum holds the column's lowest point within
  ``touch_tol`` of the floor (the ``z >= 0`` guard binding: the optimum would go lower): they
  become stance frames when they extend a stance run or form a stretch of at least
  ``min_touch_frames`` frames, so the foot may carry force there.

:func:`solve_refined` solves, refines and re-solves (warm-started from the previous optimum, the
same built :class:`~.spacetime.SpacetimeProblem`: the schedule is a bound, not structure) for up
to ``rounds`` rounds, keeping a refined solve only where Ipopt converged and the objective did not
rise (or where the first solve had failed); an entry changed once is not changed back. ``SpacetimeOptions.refine_rounds`` turns it on for
:func:`~.spacetime.spacetime` and :func:`~.windows.optimise_clip`.
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import numpy as np

from physproj.errors import UsageError

__all__ = ["ScheduleRefinement", "refine_schedule", "solve_refined"]


class ScheduleRefinement(NamedTuple):
    """What :func:`refine_schedule` changed.

    Attributes:
        schedule: ``(N, C)`` bool, the refined schedule.
        released: ``(N, C)`` bool, stance frames turned swing.
        touched: ``(N, C)`` bool, swing frames turned stance.
    """

    schedule: np.ndarray
    released: np.ndarray
    touched: np.ndarray

    @property
    def changed(self) -> int:
        """Number of (frame, column) entries changed."""
        return int(self.released.sum() + self.touched.sum())


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """``[(start, stop), ...]`` of the maximal runs of True in ``mask (N,)``."""
    m = np.concatenate([[False], np.asarray(mask, bool), [False]])
    edges = np.flatnonzero(m[1:] != m[:-1])
    return [(int(a), int(b)) for a, b in zip(edges[::2], edges[1::2])]


def refine_schedule(
    result: Any,
    schedule: np.ndarray,
    weight: float,
    ref_low: np.ndarray,
    *,
    release_force: float = 0.02,
    touch_tol: float = 0.003,
    min_touch_frames: int = 2,
    frozen: np.ndarray | None = None,
) -> ScheduleRefinement:
    """Refine ``schedule (N, C)`` from the optimum ``result`` (a one-window
    :class:`~.spacetime.TrajOptResult` of ``N`` frames solved with it); see the module docstring.

    Args:
        weight: body weight ``m |g|`` (N), the unit of ``release_force``.
        ref_low: ``(N, C)`` the reference's lowest contact point of each column (m); only a
            stance frame the reference holds more than ``touch_tol`` up is released (a foot the
            reference has on the floor would touch down again).
        release_force: body weights below which a stance frame at a run's end is released.
        touch_tol: metres; a swing frame whose lowest contact point is within this of the floor
            touches down.
        min_touch_frames: a touching stretch not adjacent to a stance run needs this many frames.
        frozen: ``(N, C)`` bool, entries an earlier round changed: left as they are (no flip-flop).
    """
    sched = np.asarray(schedule, bool)
    N, C = sched.shape
    pos = np.asarray(result.contact_positions)
    frc = np.asarray(result.contact_forces)
    if pos.shape[0] != N or frc.shape[0] != N - 1:
        raise UsageError(f"refine_schedule: the result has {pos.shape[0]} frames; the schedule {N}")
    if not (weight > 0 and release_force >= 0 and touch_tol >= 0 and min_touch_frames >= 1):
        raise UsageError("refine_schedule: weight must be > 0, release_force and touch_tol >= 0, min_touch_frames >= 1")
    ref_low = np.asarray(ref_low, float)
    if ref_low.shape != (N, C):
        raise UsageError(f"refine_schedule: ref_low has shape {ref_low.shape}; expected ({N}, {C})")
    frozen = np.zeros((N, C), bool) if frozen is None else np.asarray(frozen, bool)
    from .spacetime import column_lows

    group = np.asarray(result.points.point_group)
    fz = np.zeros((N, C))
    for c in range(C):
        fz[: N - 1, c] = frc[:, group == c, 2].sum(axis=1) / weight
    low = column_lows(result.points, pos, C)
    fz[N - 1] = fz[N - 2] if N > 1 else 0.0  # the last frame has no stage force: its neighbour's
    released = np.zeros_like(sched)
    touched = np.zeros_like(sched)
    for c in range(C):
        weak = (fz[:, c] < release_force) & (ref_low[:, c] > touch_tol) & ~frozen[:, c]
        for a, b in _runs(sched[:, c]):
            if a > 0:  # a run starting at the window's first frame may continue before it
                k = a
                while k < b and weak[k]:
                    released[k, c] = True
                    k += 1
            if b < N:
                k = b - 1
                while k >= a and weak[k]:
                    released[k, c] = True
                    k -= 1
        touch = ~sched[:, c] & (low[:, c] <= touch_tol) & ~frozen[:, c]
        for a, b in _runs(touch):
            beside = (a > 0 and sched[a - 1, c]) or (b < N and sched[b, c])
            if beside or b - a >= min_touch_frames:
                touched[a:b, c] = True
    return ScheduleRefinement(schedule=(sched & ~released) | touched, released=released, touched=touched)


def solve_refined(problem: Any, ref_q: np.ndarray, schedule: np.ndarray, rounds: int, **solve_kw: Any) -> Any:
    """``problem.solve(ref_q, schedule, **solve_kw)``, then up to ``rounds`` rounds of
    :func:`refine_schedule` and a warm-started re-solve (module docstring). The returned result's
    ``contacts`` is the schedule it was solved with, ``iterations`` and ``solve_s`` count every
    solve, and ``info["refine"]`` lists the rounds: frames released / touched, objective before
    and after, Ipopt status, kept or not."""
    if int(rounds) != rounds or rounds < 0:
        raise UsageError(f"refine_rounds must be an integer >= 0, got {rounds!r}")
    best = problem.solve(ref_q, schedule, **solve_kw)
    iters, solve_s, log = best.iterations, best.solve_s, []
    sched = np.asarray(schedule, bool)
    opt = problem.options
    ref_low = None
    frozen = np.zeros_like(sched)
    for _ in range(int(rounds)):
        if ref_low is None:
            from .spacetime import column_lows, point_positions

            ref_low = column_lows(problem.points, point_positions(problem.model, problem.points, np.asarray(ref_q, float)), sched.shape[1])
        ref = refine_schedule(best, sched, problem.weight, ref_low, release_force=opt.refine_release, touch_tol=opt.refine_touch, frozen=frozen)
        if not ref.changed:
            break
        frozen = frozen | ref.released | ref.touched
        kw = dict(solve_kw)
        kw.update(warm_qpos=best.qpos, warm_qvel=best.qvel, warm_tau=best.tau, warm_forces=best.contact_forces)
        r = problem.solve(ref_q, ref.schedule, **kw)
        iters += r.iterations
        solve_s += r.solve_s
        keep = bool(r.success) and (not best.success or r.objective <= best.objective)
        log.append({
            "released": int(ref.released.sum()), "touched": int(ref.touched.sum()),
            "objective_before": float(best.objective), "objective_after": float(r.objective),
            "status": r.status, "kept": keep,
        })
        if not keep:
            break
        best, sched = r, ref.schedule
    info = dict(best.info)
    info["refine"] = log
    return dataclasses.replace(best, iterations=int(iters), solve_s=float(solve_s), info=info)
