"""Long clips by overlapping spacetime windows.

The clip (resampled to ``options.fps``) is cut into windows of ``W = round(window_s * fps) + 1``
frames whose starts are ``S = W - O`` frames apart (``O = round(overlap_s * fps)`` overlapping
frames, at least 1). Window ``w + 1`` starts at frame ``s_{w+1}`` with its first state (qpos and
qvel) fixed to window ``w``'s solution there (continuity constraint), and is warm-started with
window ``w``'s solution over the overlap (states, torques, forces); the other frames start at the
reference. The stitched result keeps window ``w``'s frames ``[s_w, s_{w+1})`` and the last
window's frames to the end, so it satisfies every constraint of :func:`~.spacetime.spacetime`
across the junctions too: the junction state is shared, the integration step into it belongs to
window ``w``, the dynamics step out of it to window ``w + 1``.

Why overlap: the end of a window knows nothing of what follows (its last frames may coast into a
state the next contact phase cannot use); re-solving the overlap with the next window's look-ahead
and keeping only the earlier part of each window hides that horizon effect.

A final window shorter than 3 frames is merged into the previous one. Problems are built once per
window length (all windows but possibly the last share one).
"""

from __future__ import annotations

import time
from collections.abc import Sequence

import mujoco
import numpy as np

from physproj.errors import UsageError
from physproj.qpos import resample_qpos

from .spacetime import (
    SpacetimeOptions,
    SpacetimeProblem,
    TrajOptResult,
    _check_inputs,
    contact_points,
    default_contact_bodies,
    resample_schedule,
)
from .schedule import solve_refined

__all__ = ["window_starts", "optimise_clip"]


def window_starts(n_frames: int, window: int, overlap: int) -> list[tuple[int, int]]:
    """``[(start, length), ...]`` of the windows covering ``n_frames`` frames (see module doc)."""
    if window < 3:
        raise UsageError(f"window must hold at least 3 frames; got {window}")
    if not 1 <= overlap < window - 1:
        raise UsageError(f"overlap must be in [1, {window - 2}] frames; got {overlap}")
    step = window - overlap
    out = []
    s = 0
    while s + window < n_frames:
        out.append((s, window))
        s += step
    rest = n_frames - s
    if rest >= 3 or not out:
        out.append((s, rest))
    else:  # too short to stand alone: the previous window runs to the end
        s0, _ = out.pop()
        out.append((s0, n_frames - s0))
    return out


def optimise_clip(
    model: mujoco.MjModel,
    ref_qpos: np.ndarray,
    ref_fps: float,
    contacts: np.ndarray,
    *,
    options: SpacetimeOptions | None = None,
    window_s: float = 2.0,
    overlap_s: float = 0.3,
    contact_bodies: Sequence[str] | None = None,
    init_state: tuple[np.ndarray, np.ndarray] | None = None,
) -> TrajOptResult:
    """Spacetime-optimise a clip of any length by overlapping windows; returns the stitched result.

    Arguments as :func:`~.spacetime.spacetime`; ``window_s`` and ``overlap_s`` (seconds) set
    the windows (2 s by default: Ipopt's iteration count barely depends on the window length,
    so longer windows re-solve less overlap; the DeepMimic jump, 1.73 s, took 13.1 s of CPU per
    clip-second in 1 s windows and 10.2 s in one). ``info["windows"]`` lists each window's start frame, length, status, Ipopt
    iterations and solve time; ``info["com_velocity"]`` the stitched centroidal states (None with the generalised root rows).
    """
    t_all = time.perf_counter()
    options = options or SpacetimeOptions()
    q, c = _check_inputs(model, ref_qpos, ref_fps, contacts)
    bodies = tuple(contact_bodies) if contact_bodies is not None else default_contact_bodies(model)
    if c.shape[1] != len(bodies):
        raise UsageError(f"contacts has {c.shape[1]} columns; contact bodies are {', '.join(bodies)}")
    if window_s <= 0 or overlap_s < 0:
        raise UsageError(f"window_s must be > 0 and overlap_s >= 0; got {window_s}, {overlap_s}")
    fps = options.fps
    qr = resample_qpos(model, q, ref_fps, fps)
    sched = resample_schedule(c, ref_fps, fps, len(qr))
    n = len(qr)
    if n < 3:
        raise UsageError(f"the clip has {n} frames at {fps} Hz; spacetime needs at least 3")
    W = int(round(window_s * fps)) + 1
    O = max(1, int(round(overlap_s * fps)))
    if W >= n:
        spans = [(0, n)]
    else:
        spans = window_starts(n, W, min(O, W - 2))
    pts = contact_points(model, bodies, qr, sched)

    problems: dict[int, SpacetimeProblem] = {}
    results: list[TrajOptResult] = []
    info_w = []
    state = init_state
    warm = None
    for i, (s, L) in enumerate(spans):
        if L not in problems:
            problems[L] = SpacetimeProblem(model, pts, L, options)
        prob = problems[L]
        kw = {}
        if warm is not None:
            kw = dict(warm_qpos=warm[0], warm_qvel=warm[1], warm_tau=warm[2], warm_forces=warm[3])
        r = solve_refined(prob, qr[s : s + L], sched[s : s + L], options.refine_rounds, init_state=state, clip_end=i + 1 == len(spans), **kw)
        results.append(r)
        info_w.append({"start": s, "frames": L, "status": r.status, "iterations": r.iterations, "solve_s": r.solve_s, "refine": r.info["refine"], "constr_viol": r.info["constr_viol"]})
        if i + 1 < len(spans):
            s_next = spans[i + 1][0]
            j = s_next - s  # row of the junction in this window
            w = r.info.get("com_velocity")
            state = (r.qpos[j].copy(), r.qvel[j].copy()) + ((w[j].copy(),) if w is not None else ())
            warm = (r.qpos[j:], r.qvel[j:], r.tau[j:], r.contact_forces[j:])

    keep = [spans[i + 1][0] - spans[i][0] for i in range(len(spans) - 1)]
    qpos = np.concatenate([r.qpos[:k] for r, k in zip(results, keep)] + [results[-1].qpos])
    qvel = np.concatenate([r.qvel[:k] for r, k in zip(results, keep)] + [results[-1].qvel])
    pos = np.concatenate([r.contact_positions[:k] for r, k in zip(results, keep)] + [results[-1].contact_positions])
    tau = np.concatenate([r.tau[:k] for r, k in zip(results, keep)] + [results[-1].tau])
    frc = np.concatenate([r.contact_forces[:k] for r, k in zip(results, keep)] + [results[-1].contact_forces])
    bad = [r.status for r in results if not r.success]
    cv = [r.info.get("com_velocity") for r in results]
    cvel = None if any(c is None for c in cv) else np.concatenate([c[:k] for c, k in zip(cv, keep)] + [cv[-1]])
    return TrajOptResult(
        qpos=qpos,
        qvel=qvel,
        qpos_fps=float(fps),
        tau=tau,
        contact_forces=frc,
        contact_positions=pos,
        contacts=np.concatenate([r.contacts[:k] for r, k in zip(results, keep)] + [results[-1].contacts]),
        contact_active=np.concatenate(
            [r.contact_active[:k] for r, k in zip(results, keep)] + [results[-1].contact_active]
        ),
        points=pts,
        iterations=int(sum(r.iterations for r in results)),
        status=bad[0] if bad else next((r.status for r in results if r.status != "Solve_Succeeded"), results[-1].status),
        success=not bad,
        solve_s=float(sum(r.solve_s for r in results)),
        build_s=float(sum(p.build_s for p in problems.values())),
        objective=float(sum(r.objective for r in results)),
        info={"windows": info_w, "wall_s": time.perf_counter() - t_all, "com_velocity": cvel, "constr_viol": max(w["constr_viol"] for w in info_w)},
    )
