"""``physproj.project``: a kinematic clip in, what a simulated humanoid actually did out.

Pipeline:

1. Build (or fetch from the cache) the humanoid for the clip's skeleton, feet sized from the clip.
2. Retarget: rotation data maps directly onto qpos; position-only data goes through IK
   (:mod:`physproj.retarget`).
3. Track the reference with a residual-free controller in MuJoCo. ``method="auto"`` (the default)
   tracks with the whole-body QP controller, handing over to the sampling MPC where the QP falls
   (``qp+mpc``, :func:`track_hybrid`), then tries the MPC alone, then PD with inverse-dynamics
   feed-forward, and keeps the
   first that succeeds (else the one that tracked the most frames). The residual baseline
   ``pd+residual`` is never chosen automatically; it reports the root wrench it applied.
4. Map the simulated trajectory back to the input's skeleton, rate and format, and score the
   input and the output with the same metrics, including the independent contact-feasibility
   check.
"""

from __future__ import annotations

import dataclasses
import hashlib
import re
import time
from collections.abc import Sequence
from typing import Any, NamedTuple

import numpy as np

from .errors import UsageError
from .motion import Motion
from .qpos import resample_qpos
from .result import Attempt, ProjectionResult

__all__ = ["project", "project_batch", "METHODS", "AUTO_CHAIN", "retarget_to_humanoid", "sizing_reference", "track_with_replanning", "prepare_reference"]


class _TrajAsTrack:
    """A trajectory-optimisation result seen through the fields ``project`` reads of a TrackResult."""

    def __init__(self, traj: Any, frames: int):
        self.qpos = traj.qpos
        self.qvel = traj.qvel
        self.rate = float(traj.qpos_fps)
        tau = np.asarray(traj.tau)
        self.torques = np.concatenate([tau, tau[-1:]], axis=0) if len(tau) else np.zeros((len(traj.qpos), 0))
        cf = np.asarray(traj.contact_forces)
        self.contact_forces = np.concatenate([cf, cf[-1:]], axis=0)[:, :, None, :].sum(axis=1) if cf.size else np.zeros((len(traj.qpos), 1, 3))
        self.success = bool(traj.success)
        self.frames_tracked = frames if traj.success else 0
        self.fail_reason = None if traj.success else f"ipopt: {traj.status}"
        self.fail_step = None  # an optimum is all or nothing: no step where it failed
        self.residual_force_max = 0.0
        self.residual_torque_max = 0.0
        self.num_steps = len(traj.qpos)

METHODS = ("auto", "qp", "qp+mpc", "pd", "mpc", "trajopt", "trajopt+track", "pd+residual")
#: Rate at which trajectory optimisation works (Hz).
TRAJOPT_FPS = 30.0
#: What ``auto`` tries, in order (residual-free methods only).
AUTO_CHAIN = ("qp+mpc", "mpc", "pd")
#: the trackers ``trajopt+track`` tries on the optimised trajectory, in order (the first that
#: tracks it to the end wins)
TRAJOPT_TRACK_CHAIN = AUTO_CHAIN
#: ``auto`` (CPU backend) escalates to ``trajopt+track`` when every tracker of :data:`AUTO_CHAIN`
#: failed, on clips of at most ``AUTO_TRAJOPT_MAX_S`` seconds whose humanoid has at most
#: ``AUTO_TRAJOPT_MAX_NV`` degrees of freedom: the solve costs 5-19 s per clip-second for the
#: 34-dof DeepMimic humanoid and 113-150 for the 96-dof CMU one (benchmarks/results/trajopt.md,
#: sessions 6 and 11),
#: which ``auto`` should not spend unasked on long clips or large skeletons (a 22-joint HumanML3D
#: humanoid has 69). ``method="trajopt+track"`` forces it anywhere.
AUTO_TRAJOPT_MAX_S = 4.0
AUTO_TRAJOPT_MAX_NV = 40
BACKENDS = ("mujoco", "warp")
#: Methods the Warp backend runs (``auto`` means ``qp`` there, its residual-free whole-body QP).
WARP_METHODS = ("qp", "pd", "pd+residual")


_WHERE = re.compile(r"at t = [-0-9.]+ s \(step (\d+)\)")


def _globalise(reason: str | None, offset: int, dt: float, note: str = "") -> str | None:
    """A tracker's failure reason with the time and step of a run that started at step
    ``offset`` made clip-global (``note`` is appended inside the parentheses)."""
    if reason is None or (offset == 0 and not note):
        return reason

    def where(m: re.Match) -> str:
        step = int(m.group(1)) + offset
        return f"at t = {step * dt:.3f} s (step {step}{note})"

    return _WHERE.sub(where, reason)


#: ``qp+mpc``: how far before a QP failure the MPC takes over (s), and for how long (s).
HYBRID_BACKUP_S = 0.3
HYBRID_MPC_S = 1.0
#: Hand-overs per clip before the hybrid gives up.
HYBRID_MAX_SWITCHES = 8
#: Where ``qp+mpc`` fails, it runs once more (a new forward simulation from the clip's start, a
#: separate :class:`Attempt`) with up to this many MPC noise seeds per hand-over start
#: (:func:`mpc_seed`; :func:`track_hybrid` ``mpc_seeds``): the sampling MPC is stochastic, and
#: one plan's luck decides a flip's landing. Session 14: the DeepMimic roll's optimum is tracked
#: to the end with seed 1 and with the restarts, not with seed 0. Not in place of the first run: a
#: hand-over that another seed carries through commits the run to it, and the DeepMimic spin,
#: tracked with one seed per hand-over (its first run fails, re-plans and recovers), fails with
#: three.
HYBRID_MPC_SEEDS = 3


def _memo_track(memo: dict | None, model: Any, ref: Any, method: str, seed: int, opts: dict[str, Any]) -> Any:
    """``track(model, ref, method=..., seed=..., **opts)``, looked up in ``memo`` first (None: no
    memo). The key is the reference's content, the method, the seed and the start state; the other
    options must be the same for every call on one memo (they are: one chain's). A tracker run is
    deterministic in these, so ``qp+mpc``'s restart takes its prefix (every run up to the first
    hand-over whose starts all failed with the clip's seed) from the first run instead of
    simulating it again."""
    from .trackers import track

    if memo is None:
        return track(model, ref, method=method, seed=seed, **opts)
    h = hashlib.blake2b(digest_size=16)
    for a in (ref.qpos_frames, ref.qpos, ref.qvel, ref.qacc, opts.get("init_qpos"), opts.get("init_qvel")):
        h.update(b"-" if a is None else np.ascontiguousarray(a, dtype=float).tobytes())
    key = (method, int(seed), float(ref.fps), float(ref.dt), ref.qpos.shape, h.hexdigest())
    out = memo.get(key)
    if out is None:
        out = memo[key] = track(model, ref, method=method, seed=seed, **opts)
    return out


def mpc_seed(seed: int, k: int) -> int:
    """The noise seed of the ``k``-th MPC run (0: ``seed`` itself) of a hand-over start: distinct
    for every ``(seed, k)`` and fixed by them, so the result stays deterministic per seed."""
    return int(seed) if k == 0 else int(np.random.SeedSequence([int(seed), int(k)]).generate_state(1)[0])


def track_hybrid(model: Any, ref: Any, seed: int, options: dict[str, Any], *, backup_s: float = HYBRID_BACKUP_S, mpc_s: float = HYBRID_MPC_S, max_switches: int = HYBRID_MAX_SWITCHES, mpc_seeds: int = 1, memo: dict | None = None) -> Any:
    """``qp+mpc``: the QP tracks; where it fails, the sampling MPC takes over for a while.

    When the QP fails at step ``f``, the simulation goes back to its own state at
    ``f - backup_s`` (the humanoid was still recoverable there) and the MPC, which looks ahead,
    tracks from that state for ``mpc_s`` seconds; then the QP takes over again from the MPC's
    final state. Every segment starts from the previous segment's state at that step, so the
    stitched trajectory is one forward simulation whose controller changes, with no reset and no
    root actuation. A QP that drifts off the reference's track while upright (``drift``) is not
    handed over: the rest of the reference is re-anchored where the humanoid is and the QP goes on.
    A humanoid carried off by too much momentum drifts first and falls later, so where the QP
    drifted within ``mpc_s`` before the failure the MPC is tried from up to three states, earliest
    first: ``backup_s`` before the first such drift (across the re-anchorings, never into an
    earlier MPC segment), ``backup_s`` before the failure, and the same within the QP's own
    segment (the only start before session 13). The first start whose MPC tracks its whole
    ``mpc_s`` is kept; where none does, the one that got furthest, if further than the QP
    (session 13, the DeepMimic cartwheel's optimum: drifts at 2.10 and 2.32 s, a fall at 2.38 s;
    the MPC from 0.3 s before the fall fails sooner, from 0.3 s before the first drift it tracks
    to the end; the DeepMimic spin needs the last start). With ``mpc_seeds`` > 1, where no start
    tracks its span with the clip's seed, every start is tried again with the next noise seed
    (:func:`mpc_seed`), up to ``mpc_seeds`` in all, before the furthest failure is taken. Each
    hand-over re-anchors the reference the same way. ``memo``: a dict shared by runs of one chain
    (:func:`_memo_track`). Returns a TrackResult whose
    ``info["segments"]`` lists ``(method, start step, steps)``; its ``method`` is ``"qp+mpc"``
    once the MPC was used.
    """
    t_start = time.perf_counter()
    N = ref.num_steps
    back = max(1, int(round(backup_s / ref.dt)))
    span = max(1, int(round(mpc_s / ref.dt)))
    pieces: list[tuple[Any, int, int]] = []  # (result, start step, steps used)
    anchors: list[tuple[int, Any]] = [(0, ref)]  # (absolute step, the reference re-anchored there)
    start, init = 0, None
    switches = 0
    floor = 0  # the back-up stops here: the clip's start or the end of the last MPC segment
    drifts: list[int] = []  # absolute steps where the QP drifted and the reference was re-anchored
    while True:
        base, cur = anchors[-1]
        opts = _schedule_from(tracker_options("qp", options), ref, start)
        if init is not None:
            opts.update(init_qpos=init[0], init_qvel=init[1])
        sub = cur if start == base else cur.slice_steps(start - base)
        qp = _memo_track(memo, model, sub, "qp", seed, opts)
        if qp.success or qp.fail_step is None or switches >= max_switches:
            pieces.append((qp, start, qp.num_steps))
            break
        if (qp.fail_reason or "").startswith("drift") and qp.fail_step >= 25:
            # upright but off the reference's track: re-anchor the reference where the humanoid
            # is and go on with the QP (as re-planning does); the MPC is for falls
            f = int(qp.fail_step)
            pieces.append((qp, start, f))
            init = (qp.qpos[f].copy(), qp.qvel[f].copy())
            start += f
            drifts.append(start)
            anchors.append((start, _reanchored(cur, start - base, init[0])))
            switches += 1
            continue
        fail = start + int(qp.fail_step)
        # where the MPC may start, earliest first: ``back`` before the first drift within ``mpc_s``
        # of the failure; ``back`` before the failure, across re-anchorings; the same within the
        # QP's own segment (the only start before session 13)
        first_drift = min([fail] + [k for k in drifts if k >= fail - span])
        starts = sorted({max(floor, first_drift - back), max(floor, fail - back), max(start, fail - back)})
        saved = (list(pieces), list(anchors))
        chosen = partial = None
        # seed-major: every start with the clip's seed first (earliest first), then every start
        # again with the next noise seed, and so on
        tries = [(k, s1) for k in range(max(1, int(mpc_seeds))) for s1 in starts if s1 < N - 1]
        for k, s1 in tries:
            cand_pieces, init = _cut_pieces(saved[0] + [(qp, start, qp.num_steps)], s1)
            cand_anchors = [a for a in saved[1] if a[0] <= s1]
            base, cur = cand_anchors[-1]
            stop = min(N, s1 + span)
            opts = _schedule_from(tracker_options("mpc", options), ref, s1, stop)
            opts.update(init_qpos=init[0], init_qvel=init[1])
            # as re-planning does: the rest of the reference turned and moved on the floor to start
            # where the humanoid is, so the MPC is not asked to win back the QP's drift at once
            cur = _reanchored(cur, s1 - base, init[0])
            mp = _memo_track(memo, model, cur.slice_steps(0, stop - s1), "mpc", mpc_seed(seed, k), opts)
            if k == 0:
                switches += 1
            cand = (s1, stop, mp, cand_pieces, cand_anchors + [(s1, cur)])
            if mp.success:  # tracked its whole span: take the first such (start, seed)
                chosen = cand
                break
            reach = s1 + int(mp.fail_step or 0)
            if reach > fail and (partial is None or reach > partial[0] + int(partial[2].fail_step or 0)):
                partial = cand  # failed, but further than the QP did
        chosen = chosen or partial
        if chosen is None:
            # no hand-over got further than the QP: keep the QP's run to its own failure
            pieces, anchors = saved
            pieces.append((qp, start, qp.num_steps))
            break
        s1, stop, mp, pieces, anchors = chosen
        drifts = [k for k in drifts if k <= s1]  # the re-anchorings after s1 were cut away
        if not mp.success or stop >= N:
            pieces.append((mp, s1, mp.num_steps))
            break
        used = mp.num_steps - 1  # its last row is the state the QP starts from
        pieces.append((mp, s1, used))
        init = (mp.qpos[used].copy(), mp.qvel[used].copy())
        start = floor = s1 + used
    last, s_last, _ = pieces[-1]
    wall = time.perf_counter() - t_start  # with the MPC runs that were not kept
    if len(pieces) == 1:
        # the MPC from the clip's first step on (the QP failed within backup_s) is still qp+mpc
        return dataclasses.replace(last, wall_s=wall, method="qp+mpc" if last.method == "mpc" else last.method)
    pieces = [p for p in pieces if p[2] > 0]
    cat = lambda name: np.concatenate([getattr(r, name)[:n] for r, _, n in pieces], axis=0)  # noqa: E731
    reason = last.fail_reason
    fail_step = None
    if not last.success:
        fail_step = s_last + int(last.fail_step or 0)
        reason = _globalise(reason, s_last, ref.dt)
    frames = int(ref.num_frames) if last.success else ref.frames_before_step(fail_step)
    used_mpc = any(r.method == "mpc" for r, _, _ in pieces)
    return dataclasses.replace(
        last,
        method="qp+mpc" if used_mpc else "qp",
        qpos=cat("qpos"),
        qvel=cat("qvel"),
        torques=cat("torques"),
        contact_forces=cat("contact_forces"),
        success=bool(last.success),
        frames_tracked=frames,
        fail_step=fail_step,
        fail_reason=reason if not last.success else None,
        worst_deviation=max(r.worst_deviation for r, _, _ in pieces),
        residual_force_max=max(r.residual_force_max for r, _, _ in pieces),
        residual_torque_max=max(r.residual_torque_max for r, _, _ in pieces),
        wall_s=wall,
        info={**dict(last.info), "segments": [(r.method, s0, n) for r, s0, n in pieces]},
    )


def _schedule_from(opts: dict[str, Any], ref: Any, start: int, stop: int | None = None) -> dict[str, Any]:
    """``opts`` with a given contact ``schedule`` (of ``ref``) cut to steps ``start:stop``, for a
    tracker run on that slice of ``ref`` (windowed tracking passes each window's schedule)."""
    if opts.get("schedule") is not None and (start or stop is not None):
        from .trackers.contacts import slice_schedule

        opts = dict(opts, schedule=slice_schedule(opts["schedule"], ref, start, stop))
    return opts


def _cut_pieces(pieces: list[tuple[Any, int, int]], step: int) -> tuple[list[tuple[Any, int, int]], tuple[np.ndarray, np.ndarray]]:
    """The stitched segments ``(result, start, steps)`` cut back to absolute ``step``, and the
    simulated ``(qpos, qvel)`` there (segments tile the run: each starts from its predecessor's
    state where that one stops, and holds its rows up to at least that step)."""
    out: list[tuple[Any, int, int]] = []
    state = None
    for r, s0, n in pieces:
        if s0 > step or (s0 == step and state is not None):
            break
        out.append((r, s0, min(n, step - s0)))
        if step - s0 <= n:
            state = (r.qpos[step - s0].copy(), r.qvel[step - s0].copy())
    assert state is not None
    return [p for p in out if p[2] > 0], state


def _tracker_function(method: str) -> Any:
    from .trackers.mpc import track_mpc
    from .trackers.pd import track_pd
    from .trackers.qp import track_qp

    return {"qp": track_qp, "mpc": track_mpc, "pd": track_pd, "pd+residual": track_pd}[method]


def tracker_options(method: str, options: dict[str, Any]) -> dict[str, Any]:
    """The subset of ``options`` that the tracker behind ``method`` (``qp``, ``mpc``, ``pd``,
    ``pd+residual``) takes: ``auto`` and ``qp+mpc`` pass one set of options to several trackers
    (QP ``gains=`` must not reach the MPC)."""
    import inspect

    params = inspect.signature(_tracker_function(method)).parameters
    return {k: v for k, v in options.items() if k in params}


#: methods whose QP tracker a gain preset tunes, per backend (``auto`` starts with the QP)
GAIN_METHODS = {"mujoco": ("auto", "qp", "qp+mpc", "trajopt+track"), "warp": ("auto", "qp")}


#: The grounding's foot lock for generated motion (``project(ground=...)``; what the generated-motion
#: projectors and ``physproj clean`` on generated inputs use): ``root``, the whole body moved by the
#: planted feet's slide. A sampler's glide of the root over planted feet is itself the artifact;
#: the leg lock (``True``, the default for mocap, whose root path is real) keeps the glide and makes
#: the legs absorb it. Session 20, the 64 samples of ``examples/diffusion_physdiff.py --method qp``
#: tracked to the end post hoc: 25 with ``root``, 8 with the leg lock (PhysDiff schedule 178 vs 202
#: of 256 projections failed); the 26 shared MDM outputs of the sweep's set g: 2 and 2.
GENERATED_GROUND = "root"


def generated_gain_options(backend: str = "mujoco") -> dict[str, Any]:
    """The option of :func:`project` that selects :meth:`physproj.trackers.QPGains.generated`
    (the gains for generated motion): ``gains=`` for the CPU trackers, ``qp_options=`` for the
    Warp QP."""
    from .trackers import QPGains

    gains = QPGains.generated()
    if backend == "warp":
        from .warp.qp import QPOptions

        return {"qp_options": QPOptions(gains=gains)}
    return {"gains": gains}


def check_options(methods: tuple[str, ...], options: dict[str, Any]) -> None:
    """UsageError for an option that none of the trackers behind ``methods`` takes."""
    import inspect

    names: set[str] = set()
    for m in methods:
        for t in (("qp", "mpc") if m == "qp+mpc" else (m,)):
            if t in ("qp", "mpc", "pd", "pd+residual"):
                names |= set(inspect.signature(_tracker_function(t)).parameters) - {"model", "reference", "seed"}
    bad = sorted(set(options) - names)
    if bad:
        raise UsageError(f"unknown tracker option(s) {', '.join(bad)} for {'/'.join(methods)}; valid: {', '.join(sorted(names))}")


def _track(method: str, model: Any, ref: Any, seed: int, options: dict[str, Any], mpc_seeds: int = 1, memo: dict | None = None) -> Any:
    from .trackers import track

    if method == "qp+mpc":
        return track_hybrid(model, ref, seed, options, mpc_seeds=mpc_seeds, memo=memo)
    opts = tracker_options(method, options)
    if method == "pd+residual":
        opts.pop("residual", None)
        return track(model, ref, method="pd", residual=True, seed=seed, **opts)
    return track(model, ref, method=method, seed=seed, **opts)


#: Failure kinds after which tracking re-plans from the current state (the humanoid is upright
#: but has fallen behind or aside of the reference); falls and divergence end the attempt.
_REPLAN_ON = ("drift", "pose")


def _yaw(q: np.ndarray, axis: int = 0) -> np.ndarray:
    """Heading angle of root quaternions ``(..., 4)`` wxyz: the body ``axis`` (0, 1, 2 = x, y, z)
    projected on the floor (see :func:`physproj.trackers.failure.heading_axis` for the choice)."""
    w, x, y, z = np.moveaxis(np.asarray(q, dtype=float), -1, 0)
    # world x and y components of the body axis (columns of the rotation matrix)
    if axis == 0:
        cx, cy = 1 - 2 * (y * y + z * z), 2 * (x * y + w * z)
    elif axis == 1:
        cx, cy = 2 * (x * y - w * z), 1 - 2 * (x * x + z * z)
    else:
        cx, cy = 2 * (x * z + w * y), 2 * (y * z - w * x)
    return np.arctan2(cy, cx)


def _heading_axis(q: np.ndarray) -> int:
    """:func:`~physproj.trackers.failure.heading_axis` of root quaternions ``(K, 4)``."""
    from .rotations import quat_to_matrix
    from .trackers.failure import heading_axis

    return heading_axis(quat_to_matrix(np.asarray(q, dtype=float)))


def _reanchored(ref: Any, start: int, q_sim: np.ndarray) -> Any:
    """``ref`` from simulation step ``start``, turned about the vertical and moved on the floor so its
    root starts where the simulated humanoid's root is, facing where it faces."""
    from .rotations import quat_mul

    sub = ref.slice_steps(start)
    ax = _heading_axis(ref.qpos_frames[:, 3:7])
    d = float(_yaw(q_sim[3:7], ax) - _yaw(sub.qpos[0, 3:7], ax))
    c, s_ = np.cos(d), np.sin(d)
    Rz = np.array([[c, -s_], [s_, c]])
    qz = np.array([np.cos(d / 2), 0.0, 0.0, np.sin(d / 2)])
    p0 = sub.qpos[0, 0:2].copy()

    def move(q: np.ndarray) -> np.ndarray:
        q = q.copy()
        q[:, 0:2] = (q[:, 0:2] - p0) @ Rz.T + q_sim[0:2]
        q[:, 3:7] = quat_mul(np.broadcast_to(qz, q[:, 3:7].shape), q[:, 3:7])
        return q

    def turn(v: np.ndarray) -> np.ndarray:  # world-frame linear parts; angular parts are local
        v = v.copy()
        v[:, 0:2] = v[:, 0:2] @ Rz.T
        return v

    return dataclasses.replace(sub, qpos=move(sub.qpos), qpos_frames=move(sub.qpos_frames), qvel=turn(sub.qvel), qacc=turn(sub.qacc))


def track_with_replanning(method: str, model: Any, ref: Any, seed: int, options: dict[str, Any], max_replans: int = 25, mpc_seeds: int = 1, memo: dict | None = None) -> tuple[Any, int]:
    """Track ``ref``; when the humanoid drifts from the reference without falling, re-plan.

    Re-planning restarts the same tracker from the simulated state at the failure, on the rest of
    the reference turned and moved on the floor so its root starts where the humanoid is. The stitched
    trajectory is still one forward simulation (each segment starts from the previous one's
    state). ``mpc_seeds``, ``memo``: of ``qp+mpc``, :func:`track_hybrid`'s. Returns ``(TrackResult, replans)``.
    """
    segs = []
    start = 0
    init_q = init_v = None
    replans = 0
    while True:
        sub = ref if init_q is None else _reanchored(ref, start, init_q)
        opts = dict(options)
        if init_q is not None:
            opts.update(init_qpos=init_q, init_qvel=init_v)
        tr = _track(method, model, sub, seed, opts, mpc_seeds, memo)
        segs.append(tr)
        reason = tr.fail_reason or ""
        fs = tr.fail_step
        if tr.success or not reason.startswith(_REPLAN_ON) or fs is None or fs < 25 or replans >= max_replans:
            break
        init_q, init_v = tr.qpos[fs].copy(), tr.qvel[fs].copy()
        # Only an upright humanoid is worth re-planning for: from a fall the next segment fails at once.
        if init_q[2] < 0.8 * ref.qpos[min(start + fs, ref.num_steps - 1), 2]:
            break
        start += fs
        if start >= ref.num_steps - 1:
            break
        replans += 1
    if len(segs) == 1:
        return segs[0], 0
    cut = [s.fail_step for s in segs[:-1]]
    last = segs[-1]
    steps = sum(cut) + last.num_steps
    used = {s.method for s in segs}
    out = dataclasses.replace(
        # the last segment's reason names its own step; stitch_pieces says where that is in the clip
        stitch_pieces(list(zip(segs[:-1], cut)), last, ref, note=f", after {replans} re-plan{'s' if replans != 1 else ''}"),
        # a re-planned qp+mpc run used the MPC if any segment did (its last may be the QP's or the MPC's)
        method=("qp+mpc" if used & {"qp+mpc", "mpc"} else "qp") if method == "qp+mpc" else last.method,
        frames_tracked=ref.frames_before_step(steps) if not last.success else int(ref.num_frames),
    )
    return out, replans


#: Formats whose convention puts the planted foot joints on the floor (HumanML3D: y = 0 at the
#: lowest foot joint), so a clip that floats or sinks as a whole must not resize the feet.
_FLOOR_AT_FOOT_JOINTS = ("hml-joints", "hml263", "mdm")


def sizing_reference(motion: Motion) -> Motion:
    """The clip the humanoid's feet are sized from.

    The humanoid's soles go where the data's feet meet the floor. For mocap that is where the
    planted feet are (their low percentile). For HumanML3D-convention data the planted foot joints
    are *on* the floor by definition, and for procedural clips their height is known
    (``meta["foot_height"]``); a clip that floats or sinks as a whole is then shifted back before
    sizing, so the artifact stays visible to the projection instead of being absorbed by thicker or
    thinner soles.
    """
    fmt = motion.meta.get("format")
    target = None
    if fmt in _FLOOR_AT_FOOT_JOINTS:
        target = 0.0
    elif isinstance(motion.meta.get("foot_height"), (int, float)):
        target = float(motion.meta["foot_height"])
    if target is None:
        return motion
    from .metrics import foot_joints

    feet = list(foot_joints(motion.skeleton, motion.positions))
    low = float(np.percentile(motion.positions[:, feet, 2], 5))
    dz = low - target
    if abs(dz) < 1e-4:
        return motion
    pos = motion.positions.copy()
    pos[..., 2] -= dz
    root = None if motion.root_pos is None else motion.root_pos - np.array([0.0, 0.0, dz])
    return motion.replace(positions=pos, root_pos=root)


def retarget_to_humanoid(motion: Motion) -> tuple[Any, Motion, np.ndarray]:
    """``(humanoid, motion, qpos (T, nq))``: the humanoid for the clip and the clip on it.

    Rotation data maps directly. Position-only data first gets its skeleton's branching geometry
    fitted to the data (:func:`physproj.retarget.fit_branch_offsets`; the returned motion carries
    that skeleton), then IK (:func:`physproj.retarget.solve_ik`).
    """
    from .humanoid import build_humanoid
    from .retarget import fit_branch_offsets, solve_ik

    if not motion.has_rotations:
        motion = motion.replace(skeleton=fit_branch_offsets(motion.skeleton, motion.positions))
    hum = build_humanoid(motion.skeleton, reference=sizing_reference(motion))
    qpos = hum.qpos_from_motion(motion) if motion.has_rotations else solve_ik(hum, motion).qpos
    return hum, motion, qpos


def smooth_option(value: Any) -> float:
    """A valid ``smooth_hz`` (finite, >= 0; 0 = off) or :class:`UsageError`."""
    try:
        hz = float(value)
    except (TypeError, ValueError):
        raise UsageError(f"smooth_hz must be a number of Hz (0 disables), got {value!r}") from None
    if not np.isfinite(hz) or hz < 0:
        raise UsageError(f"smooth_hz must be finite and >= 0 Hz (0 disables), got {value!r}")
    return hz


def prepare_reference(motion: Motion, *, ground: bool | str = True, smooth_hz: float = 0.0, level_feet: bool | None = None) -> tuple[Any, Motion, np.ndarray, int, Any]:
    """``(humanoid, motion, ref_qpos (T, nq), held, grounded)``: what tracking starts from.

    :func:`retarget_to_humanoid`, then a rest pose spliced before the take (CMU frame 0,
    :func:`~physproj.preprocess.leading_glitch_frames`: ``held`` frames) is held at the take's
    first frame instead of being tracked as a jump, then (``smooth_hz > 0``) a low-pass
    (:func:`~physproj.preprocess.smooth_qpos`), then (``level_feet``; None: when ``ground`` and
    the clip has no joint rotations, i.e. joint positions whose feet are only an ankle -> toe bone)
    planted feet levelled (:func:`~physproj.footlevel.level_planted_feet`), then
    :func:`~physproj.preprocess.ground_reference` (floor and planted-foot slide when ``ground``:
    ``True`` with its default foot lock, leg IK; a name of :data:`~physproj.preprocess.SKATE_LOCKS`
    for that lock, e.g. ``"root"``, the lock of sessions 1-18), then (``level_feet`` and
    ``ground``) standing feet that still hover lowered onto the floor
    (:func:`~physproj.footlevel.drop_standing_feet`). ``ref_qpos`` is the untouched
    retargeted clip.
    """
    from .preprocess import SKATE_LOCKS, ground_reference, leading_glitch_frames, smooth_qpos

    if not (ground is True or ground is False or (isinstance(ground, str) and ground in SKATE_LOCKS)):
        raise UsageError(f"ground must be True, False or a foot lock ({', '.join(SKATE_LOCKS)}), got {ground!r}")
    smooth_hz = smooth_option(smooth_hz)  # before the (slow) retargeting
    hum, motion, ref_qpos = retarget_to_humanoid(motion)
    model = hum.model
    held = leading_glitch_frames(motion.positions, motion.fps)
    track_qpos = ref_qpos
    if held:
        track_qpos = ref_qpos.copy()
        track_qpos[:held] = ref_qpos[held]
    if smooth_hz:
        track_qpos = smooth_qpos(model, track_qpos, motion.fps, smooth_hz)
    if level_feet is None:
        level_feet = bool(ground) and not motion.has_rotations
    if level_feet:
        from .footlevel import level_planted_feet

        track_qpos = level_planted_feet(model, track_qpos, motion.fps, hum.foot_geoms).qpos
    grounded = ground_reference(
        model, track_qpos, motion.fps, [tuple(hum.foot_geoms[s]) for s in ("left", "right") if s in hum.foot_geoms],
        root_qpos=int(model.jnt_qposadr[0]), fix_floor=bool(ground), fix_skate=bool(ground),
        stance_floor=bool(ground) and motion.meta.get("format") in _FLOOR_AT_FOOT_JOINTS,
        **({"skate_lock": ground} if isinstance(ground, str) else {}),
    )
    if level_feet and ground:
        from .footlevel import drop_standing_feet

        grounded = grounded._replace(qpos=drop_standing_feet(model, grounded.qpos, motion.fps, hum.foot_geoms).qpos)
    return hum, motion, ref_qpos, held, grounded


def _foot_schedule(model: Any, qpos: np.ndarray, bodies: tuple[str, ...], height: float = 0.02) -> np.ndarray:
    """``(T, C)`` bool: a contact body (with its descendants' geoms) is within ``height`` of the floor."""
    import mujoco

    from .metrics.geometry import kinematics, lowest_points

    kin = kinematics(model, qpos)
    out = np.zeros((qpos.shape[0], len(bodies)), dtype=bool)
    for c, name in enumerate(bodies):
        sub = {mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)}
        for k in range(model.nbody):  # bodies are numbered parents first
            if int(model.body_parentid[k]) in sub and k > 0:
                sub.add(k)
        geoms = [g for g in range(model.ngeom) if int(model.geom_bodyid[g]) in sub]
        out[:, c] = lowest_points(model, kin, geoms)[1][..., 2].min(axis=1) < height
    return out


def _trajopt(model: Any, ref_qpos: np.ndarray, fps: float, options: Any = None) -> Any:
    """The spacetime optimum (:mod:`physproj.solvers`) near ``ref_qpos`` at :data:`TRAJOPT_FPS`
    (``options``: a :class:`~physproj.solvers.SpacetimeOptions`, None for its defaults)."""
    from .solvers import SpacetimeOptions, default_contact_bodies, optimise_clip

    if options is not None and not isinstance(options, SpacetimeOptions):
        raise UsageError(f"spacetime must be a physproj.solvers.SpacetimeOptions, got {type(options).__name__}")
    q = resample_qpos(model, ref_qpos, fps, TRAJOPT_FPS)
    bodies = default_contact_bodies(model)
    if (options if options is not None else SpacetimeOptions()).body_contacts:
        from .trackers.contacts import reference_contact_bodies

        bodies = bodies + tuple(b for b in reference_contact_bodies(model, ref_qpos, fps) if b not in bodies)
    sched = _foot_schedule(model, q, bodies)
    return optimise_clip(model, q, TRAJOPT_FPS, sched, contact_bodies=bodies, options=options)


def project(motion: Motion, method: str = "auto", *, seed: int = 0, backend: str = "mujoco", metrics: bool = True, ground: bool | str = True, smooth_hz: float = 0.0, max_resets: int = 0, **options: Any) -> ProjectionResult:
    """Project ``motion`` onto what the simulated humanoid can do.

    Args:
        motion: any clip (rotation or position-only data, any skeleton).
        method: ``auto`` (default: :data:`AUTO_CHAIN`, the QP with MPC hand-over, then the MPC,
            then PD, the first that tracks the clip to the end without straying from the input's
            placement (:data:`AUTO_MAX_DRIFT_M`); where none does, on short clips of small
            humanoids (:data:`AUTO_TRAJOPT_MAX_S`), ``trajopt+track``; of several successes the
            one that strayed least), or one of
            :data:`METHODS`: ``qp``, ``qp+mpc``, ``mpc``, ``pd``, ``trajopt``, ``trajopt+track``
            or the residual baseline ``pd+residual``.
        seed: random seed (the result is deterministic for a given input and seed on the
            ``mujoco`` backend and on Warp's CPU device; NOT on the ``warp`` backend's CUDA
            devices, with or without ``deterministic=True``: mujoco-warp 4.0.0 orders contacts and
            constraint rows as the GPU's atomics land, docs/warp.md "Determinism" and
            :func:`physproj.warp.track_batch_warp`).
        backend: ``mujoco`` (CPU, C MuJoCo) or ``warp`` (MuJoCo Warp, GPU or Warp's CPU device;
            methods ``qp`` (what ``auto`` runs there), ``pd``, ``pd+residual``; see docs/warp.md and
            :func:`physproj.warp.project_batch_warp` for whole batches).
        metrics: compute the before/after metrics (the feasibility check costs a little time).
        ground: pre-correct the reference's floor offset and planted-foot sliding before tracking
            (:mod:`physproj.preprocess`); the deviation is still measured against ``motion``.
            ``True``: planted feet held on their footprints by leg IK (:mod:`physproj.footlock`),
            the root left on the input's path; ``"root"``: the lock of sessions 1-18, which moves
            the whole body by the planted feet's integrated slide; ``False``: no grounding.
        smooth_hz: low-pass the tracked reference at this cut-off (Hz; 0, the default, = off;
            :func:`~physproj.preprocess.smooth_qpos`) for jittery input. Off by default: on real
            mocap it measured worse (50-clip set: 16/50 tracked at 8 Hz vs 20/50 unsmoothed; sharp
            heel strikes matter) and on MDM outputs it changed nothing (12 clips, tracked fraction
            0.37 vs 0.38); on the procedural walk with 4 mm jitter it makes the walk trackable.
        max_resets: a reset-on-fall fail-safe (0, the default: off): where the humanoid fails, put it
            back on the reference :data:`RESET_BACKUP_S` before the failure and track the rest
            of the clip from there (the method's chain again, up to this many times). For a
            diffusion sampler's intermediate projections, which need every frame projected
            rather than the input kept past a fall; the output is then physical only piecewise
            (``ProjectionResult.resets``: a teleport at each) and never a success. Methods other
            than ``trajopt``, one-shot clips; on the ``warp`` backend each round of resets is one
            more device run (:func:`physproj.warp.project_motions_warp`).
        **options: passed to the tracker; for ``trajopt`` and ``trajopt+track``, ``spacetime=``
            a :class:`~physproj.solvers.SpacetimeOptions` (Ipopt limits, weights) for the solve.
    """
    if method not in METHODS:
        raise UsageError(f"unknown method {method!r}; choose one of: {', '.join(METHODS)}")
    if backend not in BACKENDS:
        raise UsageError(f"unknown backend {backend!r}; choose one of: {', '.join(BACKENDS)}")
    if backend == "warp" and method not in ("auto", *WARP_METHODS):
        raise UsageError(f"the warp backend runs methods: auto, {', '.join(WARP_METHODS)}; got {method!r}")
    max_resets = _resets_option(max_resets, method)
    from .windowed import windowed_or_none  # long clips (or window_s=): bounded memory, physproj/windowed.py

    if max_resets:
        if options.get("window_s") not in (None, 0):
            raise UsageError("max_resets works on one-shot projections: pass window_s=0 or leave it out")
        options["window_s"] = 0  # one shot: the resets stitch the whole clip's pieces
    windowed = windowed_or_none(motion, method, seed=seed, backend=backend, metrics=metrics, ground=ground, smooth_hz=smooth_hz, options=options)
    if windowed is not None:
        return windowed

    t0 = time.perf_counter()
    chain = AUTO_CHAIN if method == "auto" else (method,)
    spacetime = options.pop("spacetime", None)
    if spacetime is not None and method not in ("trajopt", "trajopt+track"):
        raise UsageError(f"spacetime= is an option of the methods trajopt and trajopt+track, not {method!r}")
    if backend == "mujoco" and method not in ("trajopt",):
        check_options(TRAJOPT_TRACK_CHAIN if method == "trajopt+track" else chain, options)
    clip = _prepare_clip(motion, method, ground, smooth_hz, options)
    motion, model, ref, grounded = clip.motion, clip.model, clip.ref, clip.grounded
    attempts: list[Attempt] = []
    traj = None
    if method in ("trajopt", "trajopt+track"):
        traj = _optimise(model, grounded, motion, spacetime, attempts)
        if method == "trajopt+track":
            ref = _optimum_reference(model, traj, motion)
            # the optimum is dynamically consistent, but its take-offs and landings still need the
            # look-ahead the QP lacks: session 11, the DeepMimic jump and backflip optima tracked to
            # the end by the MPC, not by the QP (benchmarks/results/trajopt.md)
            chain = TRAJOPT_TRACK_CHAIN

    if backend == "warp":
        from .warp import track_batch_warp

        m = "qp" if method == "auto" else method

        def run_warp(idx: Sequence[int], refs: Sequence[Any]) -> list:
            # re-planning as on the CPU path (track_with_replanning's limit), on the device
            return track_batch_warp([model] * len(refs), list(refs), method=m, seed=seed, **{"max_replans": 25, **options})

        tr = run_warp([0], [ref])[0]
        attempts.append(Attempt(f"warp:{m}", bool(tr.success), int(tr.frames_tracked), tr.fail_reason, float(tr.wall_s), int(tr.info.get("replans", 0))))
        best, best_method, rerun = tr, m, run_warp
    elif method != "trajopt":
        label = "trajopt+track:" if method == "trajopt+track" else ""
        # auto: a run that tracked to the end but ended up somewhere else is kept only if
        # nothing better comes (AUTO_MAX_DRIFT_M); the placement is against the input's reference
        placed = _Placement.of(clip.ref) if method == "auto" else None
        best, best_method = _track_chain(chain, model, ref, seed, options, motion, attempts, label, placed)
        if method == "trajopt+track":
            best_method = method
        elif method == "auto" and not (best.success and placed(best)) and _auto_trajopt(model, motion):
            opts_ = _auto_trajopt_options()
            converged = False
            for i, st in enumerate(opts_):
                if i == len(opts_) - 1 and converged:
                    break  # the pre-session-18 solver only where no optimum was found
                traj = _optimise(model, grounded, motion, st, attempts)
                if not traj.success:
                    continue
                converged = True
                opt_ref = _optimum_reference(model, traj, motion)
                tr, _ = _track_chain(TRAJOPT_TRACK_CHAIN, model, opt_ref, seed, options, motion, attempts, "trajopt+track:", placed)
                if placed.rank(tr, _input_frames(tr, motion, opt_ref)) > placed.rank(best, _input_frames(best, motion, ref)):
                    best, best_method, ref = tr, "trajopt+track", opt_ref
                if best.success and placed(best):
                    break
    else:
        best = _TrajAsTrack(traj, motion.num_frames)
        best_method = "trajopt"
    resets: tuple[int, ...] = ()
    first = 0
    if max_resets and not best.success:  # the fail-safe: the tracked reference's rest, piece by piece
        first = _input_frames(best, motion, ref)
        if backend != "warp":
            rerun = _chain_runner(chain, model, seed, options, motion, attempts)
        (best,), (resets,) = reset_rounds([clip._replace(ref=ref)], [best], rerun, max_resets, options.get("criteria"))
        if resets and backend == "warp":  # the device runs add no attempts of their own
            attempts.append(Attempt(f"warp:{best_method}", bool(best.success), int(best.frames_tracked), best.fail_reason, float(best.wall_s), note=f"{len(resets)} resets, the pieces stitched"))
    return _projection_result(clip, best, best_method, tuple(attempts), _input_frames(best, motion, ref), t0, metrics, resets, first)


#: ``project(max_resets=)``: how far before a failure (s) the humanoid is put back on the
#: reference (the failure fires when the pose is already 0.3 m off; the last 0.2 s before it
#: are the fall, not the motion).
RESET_BACKUP_S = 0.2


def _resets_option(value: Any, method: str) -> int:
    """``max_resets`` checked: a non-negative int, and only where resets apply."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
        raise UsageError(f"max_resets must be a non-negative integer, got {value!r}")
    if value and method == "trajopt":
        raise UsageError("max_resets works with the tracking methods, not trajopt (an optimum does not fall)")
    return int(value)


def _chain_runner(chain: Sequence[str], model: Any, seed: int, options: dict, motion: Motion, attempts: list) -> Any:
    """``run(indices, references)`` for :func:`reset_rounds` on one clip: the chain again on each
    reference (the rest of the clip from a reset), its attempts labelled ``reset K:``."""
    rounds = iter(range(1, 1 << 30))

    def run(idx: Sequence[int], refs: Sequence[Any]) -> list:
        k = next(rounds)
        return [_track_chain(chain, model, r, seed, options, motion, attempts, label=f"reset {k}:")[0] for r in refs]

    return run


def reset_rounds(clips: Sequence[Any], trs: Sequence[Any], run: Any, max_resets: int, criteria: Any) -> tuple[list, list[tuple[int, ...]]]:
    """The reset-on-fall fail-safe behind ``max_resets``, for one clip or a batch (``clips``: with
    ``.ref``, the tracked :class:`Reference`, and ``.motion``; ``trs``: their first runs). Per
    round, every clip whose last piece failed is cut where :func:`reset_cut` says and all of them go
    on from their references' states there in one ``run(indices, references)`` (the rest of each
    reference), up to ``max_resets`` rounds. Returns each clip's run, its pieces stitched
    (:func:`stitch_pieces`), and the input frames of its resets."""
    n = len(trs)
    cur = list(trs)
    pieces: list[list[tuple[Any, int]]] = [[] for _ in range(n)]
    start = [0] * n
    steps: list[list[int]] = [[] for _ in range(n)]
    for _ in range(max_resets):
        jobs = []
        for i in range(n):
            keep = reset_cut(cur[i], clips[i].ref, start[i], criteria)
            if keep is None:
                continue
            pieces[i].append((cur[i], keep))
            start[i] += keep
            steps[i].append(start[i])
            jobs.append(i)
        if not jobs:
            break
        for i, tr in zip(jobs, run(jobs, [clips[i].ref.slice_steps(start[i]) for i in jobs])):
            cur[i] = tr
    out = [stitch_pieces(pieces[i], cur[i], clips[i].ref) if pieces[i] else cur[i] for i in range(n)]
    return out, [reset_frames(steps[i], clips[i].ref.dt, clips[i].motion) for i in range(n)]


def reset_said(resets: Sequence[int]) -> str:
    """How a result through resets says so: ``reset to the reference K times (input frames ...)``."""
    return f"reset to the reference {len(resets)} time{'s' if len(resets) != 1 else ''} (input frames {', '.join(str(f) for f in resets)})"


def reset_cut(tr: Any, ref: Any, start: int, criteria: Any = None) -> int | None:
    """Rows of the failed piece ``tr`` (which started at step ``start`` of ``ref``) to keep before a
    reset: up to :data:`RESET_BACKUP_S` before its failure, but at least one failure check
    (``criteria.check_every``) so that every reset moves on; None where nothing is to be reset
    (a success, no failure step, or the cut within a step of the reference's end)."""
    if tr.success or tr.fail_step is None:
        return None
    back = max(1, int(round(RESET_BACKUP_S / ref.dt)))
    min_rows = int(criteria.check_every) if criteria is not None else 10  # FailureCriteria's default poll
    fs = int(tr.fail_step)
    keep = fs - back if fs - back >= min_rows else fs
    keep = max(1, min(keep, tr.num_steps))
    return None if start + keep >= ref.num_steps - 1 else keep


def stitch_pieces(pieces: Sequence[tuple[Any, int]], last: Any, ref: Any, note: str = "") -> Any:
    """One :class:`TrackResult` of the pieces ``(piece, rows kept)`` (resets, re-plans) and the
    ``last`` piece (all its rows): per-step arrays concatenated, failure step and reason in the
    clip's steps (``note`` added to the reason's place), ``success`` the last piece's."""
    cat = lambda name: np.concatenate([getattr(p, name)[:k] for p, k in pieces] + [getattr(last, name)], axis=0)  # noqa: E731
    done = sum(k for _, k in pieces)
    runs = [p for p, _ in pieces] + [last]
    return dataclasses.replace(
        last,
        qpos=cat("qpos"),
        qvel=cat("qvel"),
        torques=cat("torques"),
        contact_forces=cat("contact_forces"),
        frames_tracked=int(ref.num_frames) if last.success else ref.frames_before_step(done + (last.fail_step or 0)),
        fail_step=None if last.success else done + (last.fail_step or 0),
        fail_reason=_globalise(last.fail_reason, done, ref.dt, note=note),
        worst_deviation=max(r.worst_deviation for r in runs),
        residual_force_max=max(r.residual_force_max for r in runs),
        residual_torque_max=max(r.residual_torque_max for r in runs),
        wall_s=sum(r.wall_s for r in runs),
    )


def reset_frames(steps: Sequence[int], dt: float, motion: Motion) -> tuple[int, ...]:
    """The input frames (of ``motion``) nearest to the reset steps."""
    return tuple(int(min(motion.num_frames - 1, round(s * dt * motion.fps))) for s in steps)


def project_batch(
    motions: Sequence[Motion], method: str = "auto", *, seed: int = 0, backend: str = "mujoco", metrics: bool = True,
    ground: bool | str = True, smooth_hz: float = 0.0, workers: int = 1, **options: Any,
) -> list[ProjectionResult]:
    """:func:`project` for every clip of ``motions``, in order, with the same arguments.

    On the ``warp`` backend all clips are tracked in **one** :func:`physproj.warp.track_batch_warp`
    run, one world per clip (what a GPU is for: benchmarks/results/warp_h100.md), each prepared,
    re-planned and post-processed as ``project`` does it alone (its own humanoid, grounding and
    contact bodies). The device computes in float32 and the number of worlds changes the round-off
    (MuJoCo Warp pools the worlds' contacts), which a walk amplifies: a clip's output is not bit-equal
    to ``project``'s alone (tests/test_project_batch.py: body positions within 20 mm mean; a batch run
    again is, on Warp's CPU device). ``workers > 1``: the host work per clip (retargeting, IK,
    grounding before the run, the tracker's gains and feed-forward, mapping back and the metrics
    after it) in that many processes; the results are the same. ``wall_s`` of a result: its own
    host work plus an equal share of the device run. On the ``mujoco`` backend the clips are
    projected one by one, in this process.
    """
    motions = list(motions)
    if backend != "warp" or len(motions) <= 1:
        return [
            project(m, method, seed=seed, backend=backend, metrics=metrics, ground=ground, smooth_hz=smooth_hz, **dict(options))
            for m in motions
        ]
    if method not in ("auto", *WARP_METHODS):
        raise UsageError(f"the warp backend runs methods: auto, {', '.join(WARP_METHODS)}; got {method!r}")
    from .warp import track_batch_warp
    from .windowed import windowed_or_none

    opts = dict(options)
    max_resets = _resets_option(opts.pop("max_resets", 0), method)
    # pops window_s / keep_steps; refuses window_s on this backend as project does (whatever the clip)
    windowed_or_none(motions[0], method, seed=seed, backend=backend, metrics=metrics, ground=ground, smooth_hz=smooth_hz, options=opts)
    bodies = opts.pop("contact_bodies", None)
    pool = _pool(workers, len(motions))
    try:
        jobs = [(m, method, ground, smooth_hz, bodies) for m in motions]
        prepared = list(pool.map(_prepare_batch_clip, jobs)) if pool else [_prepare_batch_clip(j) for j in jobs]
        clips = [c for c, _ in prepared]
        run = "qp" if method == "auto" else method
        t1 = time.perf_counter()

        def run_warp(idx: Sequence[int], refs: Sequence[Any]) -> list:
            return track_batch_warp(
                [clips[i].model for i in idx], list(refs), method=run, seed=seed,
                **{"max_replans": 25, **opts, "workers": int(workers), "contact_bodies": [clips[i].options["contact_bodies"] for i in idx]},
            )

        trs = run_warp(range(len(clips)), [c.ref for c in clips])
        firsts = [_input_frames(tr, c.motion, c.ref) for tr, c in zip(trs, clips)]
        resets: list[tuple[int, ...]] = [()] * len(clips)
        if max_resets:
            trs, resets = reset_rounds(clips, trs, run_warp, max_resets, opts.get("criteria"))
        share = (time.perf_counter() - t1) / len(clips)
        jobs2 = [(c, tr, run, share, t_own, metrics, rs, f0) for (c, t_own), tr, rs, f0 in zip(prepared, trs, resets, firsts)]
        return list(pool.map(_finish_batch_clip, jobs2)) if pool else [_finish_batch_clip(j) for j in jobs2]
    finally:
        if pool:
            pool.shutdown()


def _pool(workers: int, n: int) -> Any:
    """A process pool for ``workers > 1`` (spawned: MuJoCo and BLAS threads do not survive fork), else None."""
    if int(workers) <= 1 or n <= 1:
        return None
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    return ProcessPoolExecutor(max_workers=min(int(workers), n), mp_context=mp.get_context("spawn"))


def _prepare_batch_clip(job: tuple) -> tuple["_Clip", float]:
    m, method, ground, smooth_hz, bodies = job
    t0 = time.perf_counter()
    clip = _prepare_clip(m, method, ground, smooth_hz, {"contact_bodies": bodies})
    return clip, time.perf_counter() - t0


def _finish_batch_clip(job: tuple) -> ProjectionResult:
    clip, tr, run, share, t_own, metrics, resets, first = job
    t0 = time.perf_counter() - t_own - share  # the clip's own work and its share of the run
    att = (Attempt(f"warp:{run}", bool(tr.success), int(tr.frames_tracked), tr.fail_reason, float(share), int(tr.info.get("replans", 0))),)
    tracked = clip.motion.num_frames if tr.success else _input_frames(tr, clip.motion, clip.ref)
    return _projection_result(clip, tr, run, att, tracked, t0, metrics, resets, first)


class _Clip(NamedTuple):
    """A clip made ready for tracking (steps 1-3 of :func:`project`)."""

    hum: Any
    motion: Motion  # on the humanoid's skeleton
    ref_qpos: np.ndarray
    held: int
    grounded: Any
    model: Any
    ref: Any
    options: dict


def _optimise(model: Any, grounded: Any, motion: Motion, spacetime: Any, attempts: list) -> Any:
    """The spacetime optimum of the grounded clip (:func:`_trajopt`), its :class:`Attempt` appended
    to ``attempts``."""
    t1 = time.perf_counter()
    traj = _trajopt(model, grounded.qpos, motion.fps, spacetime)
    attempts.append(Attempt("trajopt", bool(traj.success), motion.num_frames if traj.success else 0, None if traj.success else f"ipopt: {traj.status}", time.perf_counter() - t1))
    return traj


def _optimum_reference(model: Any, traj: Any, motion: Motion) -> Any:
    """The optimum ``traj`` as a tracking reference over the input's duration."""
    from .trackers import Reference

    return Reference.from_qpos(model, traj.qpos, traj.qpos_fps, duration=motion.num_frames / motion.fps)


def _track_chain(chain: Sequence[str], model: Any, ref: Any, seed: int, options: dict, motion: Motion, attempts: list, label: str = "", placed: Any = None) -> tuple[Any, str]:
    """Track ``ref`` with each method of ``chain`` (with re-planning) until one tracks it to the end;
    appends an :class:`Attempt` per method (named ``label + method``) to ``attempts`` and returns
    ``(best TrackResult, its method)``: the first success, else the one that got furthest.

    With ``placed`` (a :class:`_Placement`), a success it rejects does
    not end the chain: the first accepted success wins, else the success that drifted least,
    else the run that got furthest."""
    best, best_method = None, chain[0]
    runs = [(m, 1) for m in chain]
    memo: dict = {}  # qp+mpc's runs, shared with its restart (_memo_track)
    while runs:
        m, seeds = runs.pop(0)
        tr, replans = track_with_replanning(m, model, ref, seed, dict(options), mpc_seeds=seeds, memo=memo if m == "qp+mpc" else None)
        note = f"restart: MPC hand-overs with up to {seeds} noise seeds per start" if seeds > 1 else None
        attempts.append(Attempt(label + m, bool(tr.success), _input_frames(tr, motion, ref), tr.fail_reason, float(tr.wall_s), replans, note))
        if placed is None:
            better = best is None or (tr.success and not best.success) or (not best.success and tr.frames_tracked > best.frames_tracked)
        else:
            better = best is None or placed.rank(tr, tr.frames_tracked) > placed.rank(best, best.frames_tracked)
        if better:
            best, best_method = tr, (tr.method if m == "qp+mpc" else m)
        accepted = tr.success and (placed is None or placed(tr))
        if tr.success and not accepted:
            went_on = f"tracked to the end, but its root strayed {placed.drift(tr):.2f} m from the input's (auto's bound {placed.bound:.2f} m): went on"
            attempts[-1] = dataclasses.replace(attempts[-1], note=went_on if note is None else f"{note}; {went_on}")
        if accepted:
            break
        if m == "qp+mpc" and seeds == 1 and HYBRID_MPC_SEEDS > 1:
            runs.insert(0, (m, HYBRID_MPC_SEEDS))  # the restarts: next, before the chain goes on
        elif m == "qp+mpc":
            memo.clear()  # the restart ran: nothing else reuses these runs
    assert best is not None
    return best, best_method


#: ``auto`` does not settle for a run that tracked the clip to the end but whose root strayed from
#: the input's, at some step, by more than this (m) and more than ``AUTO_MAX_DRIFT_FRACTION`` of
#: the horizontal distance the input's root travels: re-planning re-anchors the reference where
#: the humanoid is, so drifting step by step it can finish a clip somewhere else. It tries the rest
#: of its chain and its escalation and keeps the success that strayed least. Session 13: the
#: DeepMimic cartwheel, ``qp+mpc`` to the end 2.5 m off (MPJPE 1.33 m; re-anchored three times
#: mid-cartwheel), ``trajopt+track`` 0.22 m.
AUTO_MAX_DRIFT_M = 1.0
AUTO_MAX_DRIFT_FRACTION = 0.5


def placement_drift(tr: Any, ref: Any) -> float:
    """Largest horizontal distance (m) between the tracked root and ``ref``'s, step by step."""
    n = min(int(tr.qpos.shape[0]), int(ref.num_steps))
    if n == 0:
        return 0.0
    return float(np.max(np.linalg.norm(tr.qpos[:n, :2] - ref.qpos[:n, :2], axis=1)))


@dataclasses.dataclass(frozen=True)
class _Placement:
    """``auto``'s placement check against the input's ``reference`` (:data:`AUTO_MAX_DRIFT_M`):
    a run passes (``placement(tr)``) where its root never strayed more than ``bound`` (m)."""

    reference: Any
    bound: float

    @classmethod
    def of(cls, ref: Any) -> "_Placement":
        path = float(np.sum(np.linalg.norm(np.diff(ref.qpos_frames[:, :2], axis=0), axis=1))) if ref.num_frames > 1 else 0.0
        return cls(ref, max(AUTO_MAX_DRIFT_M, AUTO_MAX_DRIFT_FRACTION * path))

    def drift(self, tr: Any) -> float:
        return placement_drift(tr, self.reference)

    def __call__(self, tr: Any) -> bool:
        return self.drift(tr) <= self.bound

    def rank(self, tr: Any, frames: int) -> tuple[int, float]:
        """Order of ``auto``'s candidates: accepted successes, then other successes by least
        drift, then failures by ``frames`` tracked."""
        if tr.success:
            d = self.drift(tr)
            return (2, 0.0) if d <= self.bound else (1, -d)
        return (0, float(frames))


def _auto_trajopt_options() -> tuple[Any, ...]:
    """The optimisations ``auto``'s escalation tries in turn: the default (smooth contact forces,
    ``w_dforce`` 10), then without the smoothing, then, only where neither found an optimum, the
    pre-session-18 solver (generalised root rows, feet-only contacts, no guards), whose optimum
    converges on clips where the centroidal one stops at Ipopt's iteration limit (session 18: the crawl, both get-ups, dance_a, the roll)
    and is still a usable reference: ``auto``'s output is the forward simulation that tracks it.
    Session 11, the DeepMimic acrobatics and get-ups (8 clips): the face-down get-up's optimum is
    tracked only without the smoothing, the backflip's with either; 7/8 with both tried, 6/8 with
    the default alone."""
    from .solvers import SpacetimeOptions

    legacy = SpacetimeOptions(com_balance=False, angular_balance=False, guard_geoms=False, body_contacts=False)
    return (SpacetimeOptions(), SpacetimeOptions(w_dforce=0.0), legacy)


def _auto_trajopt(model: Any, motion: Motion) -> bool:
    """Whether ``auto`` may escalate this clip to ``trajopt+track`` (:data:`AUTO_TRAJOPT_MAX_S`)."""
    return motion.num_frames / motion.fps <= AUTO_TRAJOPT_MAX_S and int(model.nv) <= AUTO_TRAJOPT_MAX_NV


def _prepare_clip(motion: Motion, method: str, ground: bool | str, smooth_hz: float, options: dict) -> _Clip:
    """Steps 1-3 of :func:`project`; ``options`` (the tracker's, updated in place) gets the
    clip's contact bodies unless given: one set for the whole clip (re-plans and hand-overs
    re-derive their schedules from the rest of the reference, on the same columns)."""
    from .trackers import Reference

    hum, motion, ref_qpos, held, grounded = prepare_reference(motion, ground=ground, smooth_hz=smooth_hz)
    model = hum.model
    ref = Reference.from_qpos(model, grounded.qpos, motion.fps, duration=motion.num_frames / motion.fps)
    if method != "trajopt" and options.get("contact_bodies") is None:
        from .trackers.contacts import reference_contact_bodies

        options["contact_bodies"] = reference_contact_bodies(model, grounded.qpos, motion.fps)
    return _Clip(hum, motion, ref_qpos, held, grounded, model, ref, options)


def _input_frames(tr: Any, motion: Motion, ref: Any) -> int:
    """Input frames before the failure (all when tracked): counted from the failure step, not on
    the tracked reference's frames, which ``trajopt+track`` has at the optimum's 30 Hz."""
    if tr.success:
        return int(motion.num_frames)
    if tr.fail_step is None:
        return int(tr.frames_tracked)
    return int(min(motion.num_frames, max(0, np.ceil(tr.fail_step * ref.dt * motion.fps - 1e-9))))


def _projection_result(clip: _Clip, best: Any, best_method: str, attempts: tuple, tracked: int, t0: float, metrics: bool, resets: tuple[int, ...] = (), first_failure: int = 0) -> ProjectionResult:
    """Step 4 of :func:`project`: the tracked trajectory on the input's skeleton and rate, metrics
    before / after, the result (``wall_s``: since ``t0``). With ``resets`` (frames), ``best`` is
    :func:`reset_rounds`' stitched run and ``first_failure`` the frames its first piece
    tracked: the output covers what the pieces reached, but it is no success."""
    hum, motion, model, ref_qpos, held = clip.hum, clip.motion, clip.model, clip.ref_qpos, clip.held
    sim_fps = best.rate if isinstance(best, _TrajAsTrack) else 1.0 / float(model.opt.timestep)
    n_out = motion.num_frames if best.success else max(1, min(motion.num_frames, tracked))
    reason = best.fail_reason
    if resets:
        why = f"{reset_said(resets)}: a forward simulation only between resets"
        reason = why if best.success else f"{why}; then {best.fail_reason}"
    qpos_frames = resample_qpos(model, best.qpos, sim_fps, motion.fps, n_out=n_out)
    out = hum.motion_from_qpos(qpos_frames, motion.fps, motion.slice(0, n_out) if n_out < motion.num_frames else motion)
    out = out.replace(qpos=best.qpos, qpos_fps=sim_fps, mjcf=hum.mjcf)
    wall = time.perf_counter() - t0
    from .metrics import compute_metrics, mpjpe

    dev = float(mpjpe(out.positions, motion.positions[:n_out]) if n_out else float("nan"))
    before: dict[str, float] = {}
    after: dict[str, float] = {}
    if metrics:
        before = compute_metrics(motion, humanoid=hum, qpos=ref_qpos.copy())
        if "deviation_mm" not in before:
            before["deviation_mm"] = 0.0
        after = compute_metrics(out, humanoid=hum, qpos=best.qpos, ref=motion.slice(0, n_out))
    cf = best.contact_forces[..., 2].sum(axis=-1) if best.contact_forces.size else np.zeros(best.num_steps)
    return ProjectionResult(
        motion=out,
        qpos=best.qpos,
        qpos_fps=sim_fps,
        torques=best.torques,
        contact_force=cf,
        qvel=best.qvel,
        success=bool(best.success) and not resets,
        frames=motion.num_frames,
        frames_tracked=int(first_failure if resets else motion.num_frames if best.success else tracked),
        method=best_method,
        fail_reason=reason,
        residual_force_max=float(best.residual_force_max),
        residual_torque_max=float(best.residual_torque_max),
        deviation_mm=dev,
        wall_s=wall,
        before=before,
        after=after,
        attempts=tuple(attempts),
        held_frames=int(held),
        resets=tuple(resets),
    )
