"""Long clips in bounded memory: ``project`` window by window.

A 10-minute clip is 300 000 simulation steps at 500 Hz. The one-shot :func:`physproj.project`
holds the whole reference at the simulation rate (``qpos``, ``qvel``, ``qacc``), every per-step
array of the tracker (positions, velocities, torques, contact forces) and the metrics'
per-frame kinematics of the whole trajectory; its memory grows with the clip by about 2-4 kB per
simulation step. :func:`project_windowed` keeps at most one window of simulation-rate data:

1. Retargeting and grounding run once at the input rate (``O(frames)``, as the input itself).
2. The reference is built one window at a time (``window_s`` seconds of simulation steps): the
   rows of window ``[s, e]`` are computed exactly as :meth:`trackers.Reference.from_qpos` computes
   rows ``s..e`` of the whole clip (same interpolation, same frame differences), so no window
   edge effect enters the reference. The contact schedule of a window is computed on its frames
   plus :data:`SCHEDULE_MARGIN_S` on each side and cut to the window.
3. Each window is tracked from the previous window's final simulation state (``init_qpos``,
   ``init_qvel``): the output is ONE continuous forward simulation (the state at a boundary is
   the previous window's last state, bit for bit; only the controller restarts). Within a window
   drift/pose failures re-plan from the current state as :func:`~physproj.projection.track_with_replanning`
   does (the reference turned and moved on the floor; the transform is kept for later windows).
   With ``method="auto"`` a window whose tracker fails is retried from the same state with the
   next method of :data:`~physproj.projection.AUTO_CHAIN` (a 10-minute clip is not restarted from
   scratch with another method); the result's ``method`` is ``"qp"`` or e.g. ``"qp+mpc"``.
4. Each finished window is reduced at once: the output frames that fall in it are sampled (the
   same interpolation as :func:`physproj.qpos.resample_qpos`, at the same times), the per-step
   torques and contact forces are averaged per output frame, and its trajectory goes into
   :class:`~physproj.metrics.streaming.StreamingTrajectoryMetrics` (the one-shot metrics'
   formulas, chunked; exact pooled means and the exact 95th percentile).

What differs from the one-shot result (``keep_steps=False``, the default), per-step arrays
*decimated to the input rate* (row ``k`` belongs to output frame ``k``):

* ``qpos``, ``motion.qpos``: the simulated ``qpos`` at the frame times (what the output motion is
  made of); ``qpos_fps`` and ``motion.qpos_fps`` are the input rate, not the simulation rate.
* ``qvel``: the simulated velocity at the simulation step nearest each frame time.
* ``torques``, ``contact_force``: the mean over the simulation steps nearest to each frame
  (impulse-preserving: ``sum * dt`` over a frame is kept).

``keep_steps=True`` keeps the simulation-rate arrays instead (memory grows with the clip again).
The metrics are always those of the simulation-rate trajectory, as in the one-shot path.

For a clip that fits in one window the output (motion, metrics, and with ``keep_steps`` every
array) is identical to :func:`physproj.project`'s.

Memory: ``O(window)`` simulation-rate data + ``O(frames)`` input-rate data (input and output
motions, the reference frames, the decimated arrays) + 16 bytes per simulation step (the
feasibility check's per-step values, for the exact percentile).

Selection (:func:`windowed_or_none`, called at the top of ``project``): clips longer than
:data:`THRESHOLD_S` run windowed with :data:`WINDOW_S` windows; the option ``window_s=`` forces
windows of that length (``0`` disables windowing); ``keep_steps=`` as above. The environment
variable ``PHYSPROJ_WINDOW_S`` sets the default ``window_s`` (for ``physproj clean``, which has no
flag for it). Methods ``auto``, ``qp``, ``pd``, ``mpc``, ``pd+residual`` on the ``mujoco`` backend
run windowed; trajectory optimisation and the Warp backend stay one-shot.
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from typing import Any

import mujoco
import numpy as np

from .errors import UsageError
from .motion import Motion
from .projection import _globalise
from .result import Attempt, ProjectionResult

__all__ = [
    "WINDOW_S",
    "THRESHOLD_S",
    "SCHEDULE_MARGIN_S",
    "WINDOWED_METHODS",
    "windowed_or_none",
    "project_windowed",
    "window_reference",
    "reference_frames",
]

#: Default window length, seconds of simulation.
WINDOW_S = 20.0
#: Clips longer than this (seconds) run windowed by default.
THRESHOLD_S = 60.0
#: Frames of context on each side of a window for its contact schedule (hysteresis, smoothing).
SCHEDULE_MARGIN_S = 0.5
#: Methods that run windowed.
WINDOWED_METHODS = ("auto", "qp", "pd", "mpc", "pd+residual")
#: Simulation steps per metrics chunk (bounds the metrics' temporaries independently of the window).
METRIC_CHUNK = 5000
_ENV = "PHYSPROJ_WINDOW_S"


# ----------------------------------------------------------------------------- selection
def _window_option(value: Any) -> float:
    try:
        w = float(value)
    except (TypeError, ValueError):
        raise UsageError(f"window_s must be a number of seconds (0 disables windows), got {value!r}") from None
    if not (math.isfinite(w) and w >= 0):
        raise UsageError(f"window_s must be a finite number of seconds >= 0 (0 disables windows), got {value!r}")
    if 0 < w < 1.0:
        raise UsageError(f"window_s must be at least 1 s (or 0 to disable windows), got {w:g}")
    return w


def windowed_or_none(
    motion: Motion, method: str, *, seed: int, backend: str, metrics: bool, ground: bool | str, options: dict[str, Any], smooth_hz: float = 0.0
) -> ProjectionResult | None:
    """The windowed projection when it applies, else None (``project`` goes on one-shot).

    Pops ``window_s`` and ``keep_steps`` from ``options`` (the rest goes to the tracker).
    """
    given = options.pop("window_s", None)
    keep_steps = bool(options.pop("keep_steps", False))
    env = os.environ.get(_ENV)
    if given is None and env not in (None, ""):
        given = env
    w = None if given is None else _window_option(given)
    if w == 0:
        return None
    if backend != "mujoco" or method not in WINDOWED_METHODS:
        if w is not None and given is not None and given is not env:
            raise UsageError(f"window_s works with the mujoco backend and methods {', '.join(WINDOWED_METHODS)}; got {backend}/{method}")
        return None
    if w is None:
        if motion.num_frames / motion.fps <= THRESHOLD_S:
            return None
        w = WINDOW_S
    return project_windowed(motion, method, seed=seed, metrics=metrics, ground=ground, smooth_hz=smooth_hz, window_s=w, keep_steps=keep_steps, **options)


# ----------------------------------------------------------------------------- the reference
def reference_frames(model: mujoco.MjModel, qpos: np.ndarray) -> np.ndarray:
    """``qpos (T, nq)`` with quaternions normalised and sign-continuous, exactly as
    :meth:`trackers.Reference.from_qpos` prepares its ``qpos_frames``."""
    from .trackers.reference import quaternion_blocks

    q = np.array(qpos, dtype=float, copy=True)
    T = q.shape[0]
    for adr in quaternion_blocks(model):
        blk = q[:, adr : adr + 4]
        n = np.linalg.norm(blk, axis=1, keepdims=True)
        if np.any(n < 1e-9):
            raise UsageError(f"reference qpos has a zero quaternion at qpos[{adr}:{adr + 4}]")
        blk = blk / n
        # s_t = sign applied to frame t; same decisions as the sequential loop of from_qpos
        d = np.einsum("ij,ij->i", blk[1:], blk[:-1])
        sign = 1.0
        signs = np.ones(T)
        for t in range(1, T):
            sign = -1.0 if sign * d[t - 1] < 0 else 1.0
            signs[t] = sign
        q[:, adr : adr + 4] = blk * signs[:, None]
    return q


def _frame_derivatives(model: mujoco.MjModel, q: np.ndarray, fps: float, ga: int, gb: int) -> tuple[np.ndarray, np.ndarray]:
    """Frame velocities and accelerations of global frames ``ga..gb-1`` (from_qpos's formulas)."""
    T = q.shape[0]
    nv = model.nv
    lo, hi = max(0, ga - 2), min(T, gb + 2)  # frames whose intervals are needed
    fwd = np.zeros((max(hi - lo - 1, 0), nv))  # fwd[j]: interval [lo + j, lo + j + 1]
    for j in range(hi - lo - 1):
        mujoco.mj_differentiatePos(model, fwd[j], 1.0 / fps, q[lo + j], q[lo + j + 1])
    vel = np.zeros((gb - ga, nv))
    acc = np.zeros((gb - ga, nv))
    if T < 2:
        return vel, acc

    def F(g: int) -> np.ndarray:
        return fwd[g - lo]

    def central_acc(g: int) -> np.ndarray:
        return (F(g) - F(g - 1)) * fps

    for r, g in enumerate(range(ga, gb)):
        if g == 0:
            vel[r] = F(0)
        elif g == T - 1:
            vel[r] = F(T - 2)
        else:
            vel[r] = 0.5 * (F(g - 1) + F(g))
        if T >= 3:
            acc[r] = central_acc(1 if g == 0 else (T - 2 if g == T - 1 else g))
    return vel, acc


def _rows(model: mujoco.MjModel, q: np.ndarray, fps: float, dt: float, i0: int, i1: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rows ``i0..i1-1`` of ``Reference.from_qpos(model, q, fps)``'s ``qpos``, ``qvel``, ``qacc``."""
    from .trackers.reference import quaternion_blocks, slerp

    T = q.shape[0]
    times = np.arange(i0, i1) * dt
    if T == 1:
        n = i1 - i0
        return np.repeat(q, n, axis=0), np.zeros((n, model.nv)), np.zeros((n, model.nv))
    u = np.minimum(times * fps, T - 1)
    k = np.minimum(np.floor(u).astype(np.int64), max(T - 2, 0))
    a = u - k
    a1 = a[:, None]
    qs = (1.0 - a1) * q[k] + a1 * q[k + 1]
    for adr in quaternion_blocks(model):
        qs[:, adr : adr + 4] = slerp(q[k, adr : adr + 4], q[k + 1, adr : adr + 4], a)
    ga, gb = int(k.min()), int(k.max()) + 2
    vel_f, acc_f = _frame_derivatives(model, q, fps, ga, gb)
    kk = k - ga
    vs = (1.0 - a1) * vel_f[kk] + a1 * vel_f[kk + 1]
    accs = (1.0 - a1) * acc_f[kk] + a1 * acc_f[kk + 1]
    hold = times * fps > T - 1 + 1e-9
    vs[hold] = 0.0
    accs[hold] = 0.0
    return qs, vs, accs


def _frame_of_step(step: Any, dt: float, fps: float, T: int) -> Any:
    f = np.minimum(np.rint(np.asarray(step) * dt * fps).astype(np.int64), T - 1)
    return int(f) if np.ndim(f) == 0 else f


def _frames_before_step(step: int, dt: float, fps: float, T: int) -> int:
    return int(min(T, max(0, np.ceil(step * dt * fps - 1e-9))))


class _Anchor:
    """The floor transform a re-plan puts on the reference (see projection._reanchored): turn by
    ``d`` about the vertical, move ``p0`` (the reference root at the re-plan) to ``p_sim``."""

    def __init__(self, ref_row: np.ndarray, q_sim: np.ndarray, axis: int = 0) -> None:
        from .projection import _yaw

        self.d = float(_yaw(q_sim[3:7], axis) - _yaw(ref_row[3:7], axis))
        c, s_ = np.cos(self.d), np.sin(self.d)
        self.Rz = np.array([[c, -s_], [s_, c]])
        self.qz = np.array([np.cos(self.d / 2), 0.0, 0.0, np.sin(self.d / 2)])
        self.p0 = ref_row[0:2].copy()
        self.p_sim = q_sim[0:2].copy()

    def move(self, q: np.ndarray) -> np.ndarray:
        from .rotations import quat_mul

        q = q.copy()
        q[:, 0:2] = (q[:, 0:2] - self.p0) @ self.Rz.T + self.p_sim
        q[:, 3:7] = quat_mul(np.broadcast_to(self.qz, q[:, 3:7].shape), q[:, 3:7])
        return q

    def turn(self, v: np.ndarray) -> np.ndarray:  # world-frame linear parts; angular parts are local
        v = v.copy()
        v[:, 0:2] = v[:, 0:2] @ self.Rz.T
        return v


def window_reference(model: mujoco.MjModel, frames: np.ndarray, fps: float, i0: int, i1: int, anchor: _Anchor | None = None) -> Any:
    """The :class:`trackers.Reference` of global simulation steps ``i0..i1-1``.

    ``frames`` is :func:`reference_frames` of the clip. Rows equal those of
    ``Reference.from_qpos(model, frames, fps, duration=...)``; ``qpos_frames`` are the frames the
    steps overlap (as :meth:`~trackers.Reference.slice_steps` chooses them), so step 0 maps to
    frame 0 (exact when ``i0 * dt * fps`` is a whole number, which window boundaries are made to be).
    """
    from .trackers import Reference

    dt = float(model.opt.timestep)
    T = frames.shape[0]
    qs, vs, accs = _rows(model, frames, fps, dt, i0, i1)
    f0, f1 = _frame_of_step(i0, dt, fps, T), _frame_of_step(i1, dt, fps, T)
    qf = frames[f0 : f1 + 1]
    if anchor is not None:
        qs, qf, vs, accs = anchor.move(qs), anchor.move(qf), anchor.turn(vs), anchor.turn(accs)
    return Reference(np.array(qf), float(fps), dt, qs, vs, accs)


def _window_schedule(model: mujoco.MjModel, frames: np.ndarray, fps: float, sub: Any, i0: int, i1: int, anchor: _Anchor | None, bodies: Any) -> Any:
    """The contact schedule of window reference ``sub`` (steps ``i0..i1-1``), computed on its frames
    with :data:`SCHEDULE_MARGIN_S` of context each side and cut to the window's frames."""
    from .trackers import Reference
    from .trackers.contacts import contact_schedule

    dt = float(model.opt.timestep)
    T = frames.shape[0]
    f0, f1 = _frame_of_step(i0, dt, fps, T), _frame_of_step(i1, dt, fps, T)
    M = int(math.ceil(SCHEDULE_MARGIN_S * fps))
    lo, hi = max(0, f0 - M), min(T, f1 + 1 + M)
    qf = frames[lo:hi] if anchor is None else anchor.move(frames[lo:hi])
    proxy = Reference(qf, float(fps), dt, qf[:1].copy(), np.zeros((1, model.nv)), np.zeros((1, model.nv)))
    full = contact_schedule(model, proxy, bodies)
    a, b = f0 - lo, f0 - lo + sub.num_frames
    flags = full.frames[a:b]
    return dataclasses.replace(
        full, frames=flags, heights=full.heights[a:b], speeds=full.speeds[a:b],
        steps=flags[sub.frame_of_step(np.arange(sub.num_steps))],
    )


def _window_steps(window_s: float, fps: float, dt: float) -> int:
    """Window length in steps: a multiple of the steps between commensurate frame and step times
    (so every window starts on a frame), of the failure-check interval (10) and of the QP's and
    MPC's control periods (2, 10)."""
    period = 10 * 2
    for p in range(1, 20001):  # smallest p with p * dt * fps whole
        x = p * dt * fps
        if abs(x - round(x)) < 1e-9:
            period = math.lcm(period, p)
            break
    n = max(1, int(round(window_s / dt / period)))
    return n * period


# ----------------------------------------------------------------------------- tracking


@dataclasses.dataclass
class _WindowRun:
    """One method's run over one window: the tracker pieces and how many rows of each are kept."""

    method: str
    pieces: list[tuple[Any, int]]  # (TrackResult, rows kept)
    success: bool
    fail_reason: str | None
    fail_step: int | None  # global
    final: tuple[np.ndarray, np.ndarray]
    anchor: _Anchor | None
    replans: int
    wall_s: float
    rows: int  # global rows covered (kept rows + the final one)


def _track_window(
    m: str, model: Any, frames: np.ndarray, fps: float, s: int, e: int, N: int, init: tuple[np.ndarray, np.ndarray] | None,
    anchor: _Anchor | None, seed: int, options: dict[str, Any], replans_left: int, bodies: Any, axis: int = 0,
) -> _WindowRun:
    """Track steps ``s..e`` with method ``m`` from state ``init`` (None: the reference's start),
    re-planning on drift/pose as :func:`~physproj.projection.track_with_replanning`."""
    from .projection import _REPLAN_ON, _track

    dt = float(model.opt.timestep)
    pieces: list[tuple[Any, int]] = []
    cur = s
    replans = 0
    wall = 0.0
    while True:
        sub = window_reference(model, frames, fps, cur, e + 1, anchor)
        opts = dict(options)
        opts["schedule"] = _window_schedule(model, frames, fps, sub, cur, e + 1, anchor, bodies)
        if init is not None:
            opts.update(init_qpos=init[0], init_qvel=init[1])
        tr = _track(m, model, sub, seed, opts)
        wall += float(tr.wall_s)
        reason = tr.fail_reason or ""
        fs = tr.fail_step
        last_window = e >= N - 1
        if tr.success:
            keep = tr.num_steps if last_window else tr.num_steps - 1
            pieces.append((tr, keep))
            return _WindowRun(m, pieces, True, None, None, tr.final_state, anchor, replans, wall, cur + tr.num_steps)
        can_replan = reason.startswith(_REPLAN_ON) and fs is not None and fs >= 25 and replans < replans_left
        if can_replan:
            q_sim, v_sim = tr.qpos[fs].copy(), tr.qvel[fs].copy()
            # only an upright humanoid is worth re-planning for (sub's heights are the reference's)
            can_replan = not q_sim[2] < 0.8 * sub.qpos[fs, 2]
        if not can_replan or cur + fs >= N - 1:
            pieces.append((tr, tr.num_steps))
            gfs = cur + int(fs or 0)
            return _WindowRun(m, pieces, False, _globalise(tr.fail_reason, cur, dt), gfs, tr.final_state, anchor, replans, wall, cur + tr.num_steps)
        orig_row = _rows(model, frames, fps, dt, cur + fs, cur + fs + 1)[0][0]
        anchor = _Anchor(orig_row, q_sim, axis)
        replans += 1
        init = (q_sim, v_sim)
        if cur + fs >= e:  # failed on the window's last row: the next window re-plans from there
            pieces.append((tr, fs))
            return _WindowRun(m, pieces, True, None, None, (q_sim, v_sim), anchor, replans, wall, cur + fs + 1)
        pieces.append((tr, fs))
        cur += fs


# ----------------------------------------------------------------------------- reduction
class _Sink:
    """Reduces committed simulation rows to the output: frames, decimated arrays, metrics."""

    def __init__(self, model: Any, T: int, fps: float, sim_fps: float, keep_steps: bool, metrics: bool, total_mass: float | None) -> None:
        from .metrics.streaming import StreamingTrajectoryMetrics

        self.model = model
        self.T, self.fps, self.sim_fps = T, fps, sim_fps
        self.dt = 1.0 / sim_fps
        # the fractional step index of each frame, computed as resample_qpos computes it
        self.t_frames = np.arange(T) / fps * sim_fps
        self.qpos_frames = np.zeros((T, model.nq))
        self.emitted = 0
        self.qvel_frames = np.zeros((T, model.nv))
        self.tau_sum = np.zeros((T, model.nu))
        self.cf_sum = np.zeros(T)
        self.count = np.zeros(T, dtype=np.int64)
        self.steps = 0  # rows committed
        self.prev_last: tuple[np.ndarray, np.ndarray] | None = None  # the row before the pending ones
        self.keep_steps = keep_steps
        self.full: dict[str, list[np.ndarray]] = {"qpos": [], "qvel": [], "torques": [], "cf": []}
        self.metrics = StreamingTrajectoryMetrics(model, sim_fps, total_mass, frame_fps=fps) if metrics else None
        self.nearest = np.rint(self.t_frames).astype(np.int64)  # the step nearest each frame

    def add(self, qpos: np.ndarray, qvel: np.ndarray, torques: np.ndarray, cforces: np.ndarray) -> None:
        """Commit the next rows (steps ``self.steps ..``)."""
        n = qpos.shape[0]
        if n == 0:
            return
        s0 = self.steps
        cf = cforces[..., 2].sum(axis=-1) if cforces.size else np.zeros(n)
        # per-frame means over the steps nearest to each frame
        fr = np.minimum(np.rint((s0 + np.arange(n)) * self.dt * self.fps).astype(np.int64), self.T - 1)
        np.add.at(self.tau_sum, fr, torques)
        np.add.at(self.cf_sum, fr, cf)
        np.add.at(self.count, fr, 1)
        # velocities at the step nearest each frame time
        sel = (self.nearest >= s0) & (self.nearest < s0 + n)
        self.qvel_frames[sel] = qvel[self.nearest[sel] - s0]
        # frames whose interpolation rows i0, i0 + 1 are both committed (row s0 - 1 kept from before)
        self._emit(qpos, s0, final=False)
        if self.keep_steps:
            self.full["qpos"].append(qpos.copy())
            self.full["qvel"].append(qvel.copy())
            self.full["torques"].append(torques.copy())
            self.full["cf"].append(cf.copy())
        if self.metrics is not None:
            for a in range(0, n, METRIC_CHUNK):
                self.metrics.add(qpos[a : a + METRIC_CHUNK])
        self.prev_last = (qpos[-1].copy(), qvel[-1].copy())
        self.steps += n

    def _emit(self, qpos: np.ndarray, s0: int, final: bool, n_out: int | None = None) -> None:
        from .qpos import qpos_quat_slices, quat_slerp

        # rows available: s0 - 1 (prev_last) .. s0 + n - 1
        rows = qpos if self.prev_last is None else np.concatenate([self.prev_last[0][None], qpos])
        base = s0 if self.prev_last is None else s0 - 1
        last = s0 + qpos.shape[0] - 1
        stop = self.T if n_out is None else n_out
        k0 = self.emitted
        if k0 >= stop:
            return
        t = self.t_frames[k0:stop]
        if final:
            t = np.clip(t, 0, last)
            take = len(t)
        else:
            take = int(np.searchsorted(t, last, side="left"))  # t < last: i0 + 1 <= last
            t = t[:take]
        if take == 0:
            return
        i0 = np.floor(t).astype(int)
        i1 = np.minimum(i0 + 1, last)
        u = t - i0
        a, b = rows[i0 - base], rows[i1 - base]
        out = a * (1 - u[:, None]) + b * u[:, None]
        for sl in qpos_quat_slices(self.model):
            out[:, sl] = quat_slerp(a[:, sl], b[:, sl], u)
        self.qpos_frames[k0 : k0 + take] = out
        self.emitted = k0 + take

    def finish(self, n_out: int) -> None:
        """Emit the remaining frames up to ``n_out`` (times past the end hold the last row)."""
        if self.emitted < n_out:
            assert self.prev_last is not None
            s_last = self.steps - 1
            self.prev_last, last_row = None, self.prev_last
            self._emit(last_row[0][None], s_last, final=True, n_out=n_out)


def _stats_frames(run: _WindowRun, s: int, N: int, T: int, dt: float, fps: float) -> int:
    """Frames a window run tracked (the one-shot count for a one-window clip)."""
    if run.success:
        end = T if run.rows >= N else _frames_before_step(run.rows - 1, dt, fps, T)
    else:
        stitched = len(run.pieces) > 1 or s > 0
        end = _frames_before_step(run.rows if stitched else int(run.fail_step or 0), dt, fps, T)
    return end - (_frames_before_step(s, dt, fps, T) if s > 0 else 0)


# ----------------------------------------------------------------------------- the projection
def project_windowed(
    motion: Motion,
    method: str = "auto",
    *,
    seed: int = 0,
    metrics: bool = True,
    ground: bool | str = True,
    smooth_hz: float = 0.0,
    window_s: float = WINDOW_S,
    keep_steps: bool = False,
    **options: Any,
) -> ProjectionResult:
    """:func:`physproj.project` in windows of ``window_s`` seconds (module docstring).

    Args:
        motion, method, seed, metrics, ground, smooth_hz, **options: as in :func:`physproj.project`
            (methods :data:`WINDOWED_METHODS`; the mujoco backend).
        window_s: window length in seconds (>= 1; rounded to the alignment period).
        keep_steps: keep the simulation-rate per-step arrays instead of the input-rate ones.
    """
    from .metrics import foot_joints, joint_metrics, mpjpe
    from .metrics.streaming import StreamingTrajectoryMetrics
    from .projection import AUTO_CHAIN, METHODS, _heading_axis, prepare_reference

    if method not in METHODS or method not in WINDOWED_METHODS:
        raise UsageError(f"windowed projection runs methods: {', '.join(WINDOWED_METHODS)}; got {method!r}")
    window_s = _window_option(window_s)
    if window_s == 0:
        raise UsageError("window_s must be >= 1 s for a windowed projection")
    if "schedule" in options:
        raise UsageError("a contact schedule cannot be given to a windowed projection (each window computes its own)")
    bodies = options.pop("contact_bodies", None)
    max_replans = 25

    t0 = time.perf_counter()
    hum, motion, ref_qpos, held, grounded = prepare_reference(motion, ground=ground, smooth_hz=smooth_hz)
    model = hum.model
    if bodies is None:  # one column set for every window (see physproj.project)
        from .trackers.contacts import reference_contact_bodies

        bodies = reference_contact_bodies(model, grounded.qpos, float(motion.fps))
    fps = float(motion.fps)
    T = motion.num_frames
    dt = float(model.opt.timestep)
    sim_fps = 1.0 / dt
    frames = reference_frames(model, grounded.qpos)
    del grounded
    axis = _heading_axis(frames[:, 3:7])  # the heading re-plans turn by (as project's re-planning)
    N = int(np.floor((T / fps) / dt + 1e-9)) + 1  # Reference.from_qpos(duration=T / fps).num_steps
    W = _window_steps(window_s, fps, dt)
    chain = AUTO_CHAIN if method == "auto" else (method,)
    track_opts = dict(options)
    if bodies is not None:
        track_opts["contact_bodies"] = bodies

    sink = _Sink(model, T, fps, sim_fps, keep_steps, metrics, float(hum.total_mass))
    stats: dict[str, dict[str, Any]] = {}
    used: list[str] = []
    replans_used = dict.fromkeys(chain, 0)
    res_f = res_t = 0.0
    s = 0
    init = None
    anchor = None
    if "init_qpos" in track_opts or "init_qvel" in track_opts:
        q0 = track_opts.pop("init_qpos", None)
        v0 = track_opts.pop("init_qvel", None)
        if q0 is not None:
            from .trackers.base import model_layout, safe_qvel

            init = (np.asarray(q0, float), np.asarray(v0, float) if v0 is not None else safe_qvel(model_layout(model), _rows(model, frames, fps, dt, 0, 1)[1][0]))
    success = True
    fail_reason = None
    fail_frames = T
    stitched_total = False
    last_vel = None
    while True:
        e = min(s + W, N - 1)
        best: _WindowRun | None = None
        best_frames = -1
        for m in chain:
            run = _track_window(m, model, frames, fps, s, e, N, init, anchor, seed, track_opts, max_replans - replans_used[m], bodies, axis)
            fr = _stats_frames(run, s, N, T, dt, fps)
            st = stats.setdefault(m, {"success": True, "frames": 0, "reason": None, "wall": 0.0, "replans": 0})
            st["wall"] += run.wall_s
            st["replans"] += run.replans
            st["frames"] += fr
            if not run.success:
                st["success"] = False
                st["reason"] = run.fail_reason
            replans_used[m] += run.replans
            if best is None or (run.success and not best.success) or (not best.success and fr > best_frames):
                best, best_frames = run, fr
            if run.success:
                break
        assert best is not None
        name = best.method
        if name == "qp+mpc" and not any(tr.method == "qp+mpc" for tr, _ in best.pieces):
            name = "qp"  # as project(): the hybrid is named for the trackers it actually used
        if name not in used:
            used.append(name)
        for tr, keep in best.pieces:
            sink.add(tr.qpos[:keep], tr.qvel[:keep], tr.torques[:keep], tr.contact_forces[:keep])
            res_f = max(res_f, float(tr.residual_force_max))
            res_t = max(res_t, float(tr.residual_torque_max))
        last_vel = best.final[1]
        if len(best.pieces) > 1 or s > 0:
            stitched_total = True
        if not best.success:
            success = False
            fail_reason = best.fail_reason
            end_rows = sink.steps
            fail_frames = _frames_before_step(end_rows if stitched_total else int(best.fail_step or 0), dt, fps, T)
            break
        if e >= N - 1:
            break
        s = e
        init = best.final
        anchor = best.anchor
        del best, run

    frames_tracked = T if success else fail_frames
    n_out = T if success else max(1, min(T, int(frames_tracked)))
    sink.finish(n_out)
    qpos_frames = sink.qpos_frames[:n_out]
    steps = sink.steps
    # frames past the last committed step (a failure): hold the last velocity
    late = sink.nearest[:n_out] >= steps
    sink.qvel_frames[:n_out][late] = last_vel if last_vel is not None else 0.0
    template = motion.slice(0, n_out) if n_out < T else motion
    out = hum.motion_from_qpos(qpos_frames, fps, template)
    if keep_steps:
        q_all = np.concatenate(sink.full["qpos"])
        out = out.replace(qpos=q_all, qpos_fps=sim_fps, mjcf=hum.mjcf)
        qpos_r, qvel_r, tau_r, cf_r, rate = q_all, np.concatenate(sink.full["qvel"]), np.concatenate(sink.full["torques"]), np.concatenate(sink.full["cf"]), sim_fps
    else:
        cnt = np.maximum(sink.count[:n_out], 1)
        qpos_r = np.array(qpos_frames)
        out = out.replace(qpos=qpos_r, qpos_fps=fps, mjcf=hum.mjcf)
        qvel_r = sink.qvel_frames[:n_out].copy()
        tau_r = sink.tau_sum[:n_out] / cnt[:, None]
        cf_r = sink.cf_sum[:n_out] / cnt
        rate = fps
    wall = time.perf_counter() - t0

    dev = float(mpjpe(out.positions, motion.positions[:n_out]) if n_out else float("nan"))
    before: dict[str, float] = {}
    after: dict[str, float] = {}
    if metrics:
        # what compute_metrics(motion, humanoid=hum, qpos=ref_qpos) and compute_metrics(out, humanoid=hum,
        # qpos=<simulated>, ref=...) return in the one-shot path, key for key, trajectories in chunks
        before = joint_metrics(motion.positions, motion.fps, foot_joints(motion.skeleton, motion.positions))
        b_fps = float(motion.qpos_fps) if motion.qpos_fps else motion.fps
        acc = StreamingTrajectoryMetrics(model, b_fps, float(hum.total_mass), frame_fps=motion.fps)
        for a in range(0, ref_qpos.shape[0], METRIC_CHUNK):
            acc.add(ref_qpos[a : a + METRIC_CHUNK])
        before.update(acc.result())
        if "deviation_mm" not in before:
            before["deviation_mm"] = 0.0
        after = joint_metrics(out.positions, out.fps, foot_joints(out.skeleton, out.positions))
        assert sink.metrics is not None
        after.update(sink.metrics.result())
        ref = motion.slice(0, n_out)
        after["deviation_mm"] = mpjpe(out.positions, ref.positions, out.fps, ref.fps)

    attempts = tuple(
        Attempt(m, bool(st["success"]), int(st["frames"]), st["reason"], float(st["wall"]), int(st["replans"])) for m, st in stats.items()
    )
    return ProjectionResult(
        motion=out,
        qpos=qpos_r,
        qpos_fps=rate,
        torques=tau_r,
        contact_force=cf_r,
        qvel=qvel_r,
        success=bool(success),
        frames=T,
        frames_tracked=int(frames_tracked),
        method="+".join(used),
        fail_reason=fail_reason,
        residual_force_max=float(res_f),
        residual_torque_max=float(res_t),
        deviation_mm=dev,
        wall_s=wall,
        before=before,
        after=after,
        attempts=attempts,
        held_frames=int(held),
    )
