"""physproj.project: the output is a forward simulation driven by joint torques only."""

import re

import mujoco
import numpy as np
import pytest

from physproj.errors import UsageError
from physproj.procedural import Artifacts, generate
from physproj.projection import project


@pytest.fixture(scope="module")
def walk():
    return generate("walk", duration=2.0, fps=30, artifacts=Artifacts(skate=0.3, float=0.04, jitter=0.003), seed=1)


@pytest.fixture(scope="module")
def result(walk):
    return project(walk.motion, seed=0)


@pytest.fixture(scope="module")
def run_reference():
    """The procedural 2.5 s run on its humanoid: ``(model, reference)`` as ``project`` tracks it."""
    from physproj.projection import prepare_reference
    from physproj.trackers import Reference

    clip = generate("run", duration=2.5)
    hum, motion, _, _, grounded = prepare_reference(clip.motion)
    return hum.model, Reference.from_qpos(hum.model, grounded.qpos, motion.fps, duration=motion.num_frames / motion.fps)


def test_default_method_succeeds_without_residual(result):
    assert result.success and result.frames_tracked == result.frames
    assert result.method in ("qp", "qp+mpc", "pd", "mpc")
    assert result.residual_force_max == 0.0 and result.residual_torque_max == 0.0


def _replay(model: mujoco.MjModel, res, row: int, n: int) -> np.ndarray:
    """``qpos`` after replaying ``n`` recorded torques of ``res`` from its state at ``row``."""
    data = mujoco.MjData(model)
    data.qpos[:], data.qvel[:] = res.qpos[row], res.qvel[row]
    gain = model.actuator_gainprm[:, 0]
    for i in range(row, row + n):
        data.ctrl[:] = res.torques[i] / gain
        mujoco.mj_step(model, data)
    return data.qpos.copy()


def _replayed_root(res, n: int) -> np.ndarray:
    """``(3,)`` root position after replaying the first ``n`` recorded torques of a projection
    from its first state, in C MuJoCo on the output's own MJCF."""
    return _replay(mujoco.MjModel.from_xml_string(res.motion.mjcf), res, 0, n)[:3]


def test_output_is_a_forward_simulation_of_its_torques(result):
    """Replaying the recorded torques from the first state in C MuJoCo reproduces the trajectory."""
    n = 200
    # the MJCF text rounds masses to 6 digits, so allow a small drift over 200 steps
    assert np.abs(_replayed_root(result, n) - result.qpos[n, :3]).max() < 2e-3


def test_torques_within_limits_and_root_unactuated(result):
    model = mujoco.MjModel.from_xml_string(result.motion.mjcf)
    lim = np.abs(model.actuator_ctrlrange[:, 1] * model.actuator_gainprm[:, 0])
    # the MJCF text keeps 6 significant digits of the limits
    assert np.all(np.abs(result.torques) <= lim * (1 + 1e-5))
    assert np.abs(result.torques).max() > 1.0
    free = np.nonzero(model.jnt_type == mujoco.mjtJoint.mjJNT_FREE)[0]
    assert not np.any(np.isin(model.actuator_trnid[:, 0], free))


def test_projection_removes_the_artifacts(result):
    b, a = result.before, result.after
    assert a["unexplained_force"] < 0.01 and a["unexplained_force_p95"] < 0.05
    assert b["unexplained_force"] > 0.3  # the floating, skating input needs a hand of god
    assert a["geo_float"] < 0.2 * b["geo_float"]
    assert a["geo_penetrate"] < 1.0


def test_deterministic_for_seed(walk, result):
    again = project(walk.motion, seed=0)
    assert np.array_equal(again.qpos, result.qpos)
    assert np.array_equal(again.motion.positions, result.motion.positions)


def test_residual_baseline_reports_its_root_wrench(walk):
    clip = generate("stand", duration=1.0, fps=30, artifacts=Artifacts(float=0.3))
    res = project(clip.motion, method="pd+residual", ground=False, metrics=False)
    assert res.method == "pd+residual"
    assert res.residual_force_max > 100.0  # holding a 60 kg body 0.3 m above the floor


def test_unknown_method_lists_choices(walk):
    with pytest.raises(UsageError, match="choose one of: auto"):
        project(walk.motion, method="magic")


def test_qp_mpc_hybrid_is_one_forward_simulation_and_never_worse_than_the_qp(run_reference):
    """``qp+mpc``: where the QP falls (a procedural run, at ~1.7 s), the MPC takes over from the QP's
    own state 0.3 s earlier. The stitched result tracks at least as far as the QP alone, and
    replaying its torques from its first state in C MuJoCo reproduces it (no reset, no root force
    at the hand-overs)."""
    from physproj.projection import track_hybrid
    from physproj.trackers import model_layout, track
    from physproj.trackers.qp import QPGains

    model, ref = run_reference
    # session-2 gains, under which the premise holds (the QP falls and the MPC's hand-over
    # carries it further); the stitching is what is tested, not the gains (the defaults track it)
    opts = {"gains": QPGains(step_adjust=0.5, step_adjust_max=0.25, step_adjust_forward=0.0, step_adjust_forward_run=0.0, flight_adjust=False, anchor_home=0.0)}
    qp = track(model, ref, method="qp", **opts)
    assert not qp.success  # the premise: the QP alone falls on this run
    hy = track_hybrid(model, ref, 0, opts)
    assert hy.frames_tracked >= qp.frames_tracked
    segs = hy.info.get("segments", [])
    assert [s[0] for s in segs][:2] == ["qp", "mpc"] and hy.method == "qp+mpc"
    # the segments tile the trajectory: each starts where the previous one stopped
    starts = [s[1] for s in segs]
    assert starts[0] == 0 and all(a[1] + a[2] == b[1] for a, b in zip(segs, segs[1:]))
    assert sum(s[2] for s in segs) == hy.num_steps
    assert hy.residual_force_max == 0.0 and hy.residual_torque_max == 0.0
    lay = model_layout(model)
    d = mujoco.MjData(model)
    d.qpos[:], d.qvel[:] = hy.qpos[0], hy.qvel[0]
    err, gap = 0.0, 0.0
    for i in range(hy.num_steps - 1):
        if i in starts[1:]:
            # a hand-over starts the next tracker from this state (no reset: the replay is there
            # already); its fresh MjData has no constraint-solver warm start, which changes the
            # next step in the last bit and, 300 chaotic steps on, by 1e-4: start the replay so too
            gap = max(gap, float(np.abs(d.qpos - hy.qpos[i]).max()), float(np.abs(d.qvel - hy.qvel[i]).max()))
            d.qacc_warmstart[:] = 0.0
        d.ctrl[:] = hy.torques[i] * lay.ctrl_per_force
        mujoco.mj_step(model, d)
        err = max(err, float(np.max(np.abs(d.qpos - hy.qpos[i + 1]))))
    assert gap < 1e-9 and err < 1e-6


def test_foot_placement_in_flight_keeps_a_run_on_its_feet(run_reference):
    """A runner's next footfall is placed in flight: with the capture-point step adjustment active
    then, and forward too (QPGains.flight_adjust; step_adjust_forward_run 1.5 where the reference
    runs, as here), the QP tracks the procedural run to the end; with the adjustment only while a
    foot stands and sideways only (the session-3 gains) it speeds up stance by stance and falls."""
    from physproj.trackers import track
    from physproj.trackers.qp import QPGains

    model, ref = run_reference
    now = track(model, ref, method="qp")
    assert now.success, now.fail_reason
    before = track(model, ref, method="qp", gains=QPGains(step_adjust_forward=0.0, step_adjust_forward_run=0.0, flight_adjust=False))
    assert not before.success and before.frames_tracked < now.frames_tracked
    assert now.residual_force_max == 0.0


def test_tracker_options_reach_only_the_trackers_that_take_them(walk):
    """``auto`` passes one set of options to several trackers: QP gains must not reach the MPC
    (a TypeError there once), and an option no tracker takes is a UsageError naming the valid ones."""
    from physproj.projection import check_options, tracker_options
    from physproj.trackers import QPGains

    opts = {"gains": QPGains(), "horizon": 0.2}
    assert set(tracker_options("qp", opts)) == {"gains"}
    assert set(tracker_options("mpc", opts)) == {"horizon"}
    check_options(("qp+mpc", "mpc", "pd"), opts)
    with pytest.raises(UsageError, match="bogus.*valid: .*gains"):
        project(walk.motion, bogus=1)


def test_trajopt_track_counts_input_frames():
    """``trajopt+track`` tracks the optimised trajectory at its own rate (30 Hz); what it reports
    (frames tracked, the attempt's frames, the output's length) is in the input's frames (here
    20 fps), also when it fails (a 2 cm pose threshold, crossed 0.34 s into a walk)."""
    from physproj.trackers import FailureCriteria

    clip = generate("stand", duration=0.6, fps=20)
    ok = project(clip.motion, method="trajopt+track", metrics=False)
    assert ok.success and ok.frames_tracked == ok.frames == clip.motion.num_frames
    # the optimum tracked by the first tracker of the chain that follows it to the end
    assert [(a.method, a.frames_tracked) for a in ok.attempts] == [("trajopt", 12), ("trajopt+track:qp+mpc", 12)]
    walk = generate("walk", duration=0.6, fps=20)
    bad = project(walk.motion, method="trajopt+track", metrics=False, criteria=FailureCriteria(max_pose_error=0.02))
    assert not bad.success
    step = int(re.search(r"step (\d+)", bad.fail_reason).group(1))
    expect = int(np.ceil(step * 0.002 * 20 - 1e-9))
    # every tracker of the chain was tried (qp+mpc twice: its restart with more MPC seeds); the
    # result is the one that went furthest
    assert [a.method for a in bad.attempts] == ["trajopt"] + [f"trajopt+track:{m}" for m in ("qp+mpc", "qp+mpc", "mpc", "pd")]
    assert bad.attempts[2].note.startswith("restart: MPC hand-overs with up to 3 noise seeds")
    assert 0 < bad.frames_tracked == max(a.frames_tracked for a in bad.attempts[1:]) == expect < bad.frames
    assert bad.frames_tracked < int(np.ceil(step * 0.002 * 30 - 1e-9))  # not the 30 Hz count
    assert bad.motion.num_frames == expect


def test_auto_escalates_to_trajopt_track_on_short_clips(monkeypatch):
    """Where every tracker of ``auto`` fails, a short clip on a small humanoid gets the whole-clip
    optimisation (two: with and without the force smoothing) and the trackers again on each optimum;
    a longer clip (or a larger humanoid) does not. Every tracker fails here at its first check (a 0.1 mm posture threshold); the procedural
    humanoid (60 dofs) is admitted by raising the dof limit."""
    from physproj import projection as P
    from physproj.trackers import FailureCriteria

    clip = generate("stand", duration=0.6, fps=20)
    crit = FailureCriteria(max_pose_error=1e-4)
    assert not P._auto_trajopt(P.retarget_to_humanoid(clip.motion)[0].model, clip.motion)  # 60 > 40 dofs
    monkeypatch.setattr(P, "AUTO_TRAJOPT_MAX_NV", 100)
    res = project(clip.motion, metrics=False, criteria=crit)
    chain = ["qp+mpc", "qp+mpc", "mpc", "pd"]  # qp+mpc and its restart with more MPC seeds
    # two optimisations (with and without the force smoothing), each tracked by the whole chain
    tt = ["trajopt"] + [f"trajopt+track:{m}" for m in chain]
    assert [a.method for a in res.attempts] == chain + tt + tt
    assert res.attempts[4].success and res.attempts[9].success and not res.success
    # the result is the attempt that got furthest, in input frames
    assert res.frames_tracked == max(a.frames_tracked for a in res.attempts if a.method != "trajopt")
    monkeypatch.setattr(P, "AUTO_TRAJOPT_MAX_S", 0.5)  # the clip is 0.6 s long
    short = project(clip.motion, metrics=False, criteria=crit)
    assert [a.method for a in short.attempts] == chain


def test_trajopt_failure_is_reported_not_raised():
    """A solve that stops short of an optimum (Ipopt capped at 2 iterations through
    ``spacetime=``) is a failed projection with Ipopt's status as the reason, nothing tracked and
    no output beyond the first frame; ``spacetime=`` belongs to the trajopt methods only."""
    from physproj.solvers import SpacetimeOptions

    clip = generate("stand", duration=0.6, fps=20)
    res = project(clip.motion, method="trajopt", metrics=False, spacetime=SpacetimeOptions(max_iter=2))
    assert not res.success and res.frames_tracked == 0 and res.motion.num_frames == 1
    assert res.fail_reason.startswith("ipopt: ") and "Maximum_Iterations" in res.fail_reason
    assert [(a.method, a.success) for a in res.attempts] == [("trajopt", False)]
    with pytest.raises(UsageError, match="spacetime= is an option of the methods trajopt"):
        project(clip.motion, method="qp", spacetime=SpacetimeOptions())
    with pytest.raises(UsageError, match="spacetime must be a physproj.solvers.SpacetimeOptions"):
        project(clip.motion, method="trajopt", spacetime={"max_iter": 2})


def test_cut_pieces_keeps_the_stitched_run_up_to_a_step():
    """``_cut_pieces``: segments ``(result, start, steps)`` that tile a run, cut back to an absolute
    step: whole segments before it, the one holding it trimmed, nothing after, and the state at
    that step from the segment that reaches it (a segment's row ``steps`` is its successor's
    first state)."""
    from types import SimpleNamespace

    from physproj.projection import _cut_pieces

    def seg(s0, rows):
        q = np.arange(s0, s0 + rows, dtype=float)[:, None] * np.ones((1, 3))
        return SimpleNamespace(qpos=q, qvel=-q)

    a, b, c = seg(0, 101), seg(100, 51), seg(150, 80)  # steps 0-100, 100-150, 150-229
    pieces = [(a, 0, 100), (b, 100, 50), (c, 150, 79)]
    for step, want in ((0, []), (60, [(a, 0, 60)]), (100, [(a, 0, 100)]), (120, [(a, 0, 100), (b, 100, 20)]),
                       (150, [(a, 0, 100), (b, 100, 50)]), (200, [(a, 0, 100), (b, 100, 50), (c, 150, 50)])):
        out, (q, v) = _cut_pieces(pieces, step)
        assert [(id(r), s0, n) for r, s0, n in out] == [(id(r), s0, n) for r, s0, n in want]
        assert np.all(q == step) and np.all(v == -step)  # the state of absolute step `step`


def test_hybrid_backs_up_across_drift_reanchoring_on_the_cartwheel(shared_data):
    """The DeepMimic cartwheel's optimum (``trajopt+track``, the unsmoothed optimum that ``auto``
    tries second): after the hand phase the QP drifts off with too much momentum, is re-anchored,
    and falls soon after; the MPC now starts 0.3 s before the first of those drifts and the clip
    is tracked to the end (session 13; before, the back-up stopped at the last re-anchoring and
    ``qp+mpc`` fell at 2.24 s of 2.73, the MPC alone at 1.84 s). The result is one forward
    simulation of its torques, residual-free. Pinned to what it was written for: the
    pre-session-18 solver's optimum, the root foot lock and the QP without path homing (session
    19's gated homing moves the drift this tests)."""
    from physproj.io import load
    from physproj.solvers import SpacetimeOptions
    from physproj.trackers.qp import QPGains

    f = shared_data / "deepmimic" / "humanoid3d_cartwheel.txt"
    if not f.is_file():
        pytest.skip(f"{f} not in the shared data")
    # the pre-session-18 solver's optimum (the tracker hand-over is what this tests, on that optimum)
    legacy = SpacetimeOptions(w_dforce=0.0, com_balance=False, angular_balance=False, guard_geoms=False, body_contacts=False)
    res = project(load(f)[0], method="trajopt+track", spacetime=legacy, metrics=False, ground="root", gains=QPGains(anchor_home=0.0))
    assert res.success, res.fail_reason
    assert res.residual_force_max == 0.0 and res.residual_torque_max == 0.0
    assert np.abs(_replayed_root(res, 300) - res.qpos[300, :3]).max() < 2e-3


def test_mpc_seeds_of_a_hand_over_are_fixed_and_distinct():
    """The k-th MPC run of a hand-over start draws its noise from ``mpc_seed(seed, k)``: ``seed``
    itself first, then seeds fixed by ``(seed, k)`` and distinct across both."""
    from physproj.projection import HYBRID_MPC_SEEDS, mpc_seed

    assert HYBRID_MPC_SEEDS >= 2
    assert [mpc_seed(s, 0) for s in (0, 1, 7)] == [0, 1, 7]
    seeds = {(s, k): mpc_seed(s, k) for s in range(4) for k in range(1, 4)}
    assert len(set(seeds.values())) == len(seeds)
    assert all(mpc_seed(s, k) == v for (s, k), v in seeds.items())
    assert not set(seeds.values()) & set(range(4))


def test_hybrid_tries_other_mpc_seeds_on_the_roll_optimum(shared_data):
    """The DeepMimic roll's optimum (``trajopt+track``): ``qp+mpc`` with the clip's seed at every
    hand-over falls near the end (at 1.72 s of 2.02; the MPC alone at 1.98, session 13); its
    restart, with up to HYBRID_MPC_SEEDS noise seeds per hand-over start, tracks the clip to the
    end (session 14). The result is one forward simulation of its torques."""
    from physproj.io import load

    from physproj.solvers import SpacetimeOptions

    f = shared_data / "deepmimic" / "humanoid3d_roll.txt"
    if not f.is_file():
        pytest.skip(f"{f} not in the shared data")
    # the pre-session-18 solver's optimum (55 Ipopt iterations; the default's stops at 300, ~5 minutes here)
    legacy = SpacetimeOptions(com_balance=False, angular_balance=False, guard_geoms=False, body_contacts=False)
    res = project(load(f)[0], method="trajopt+track", spacetime=legacy, metrics=False)
    assert res.success, res.fail_reason
    methods = [a.method for a in res.attempts]
    # Whether the first run falls turns on round-off (session 14's VM: it falls at 1.72 s and the
    # restart tracks the clip; session 17's VM, another CPU, the same code: the first run tracks it):
    # either way the optimum is tracked by qp+mpc, and a restart only follows a first run that fell.
    assert methods in (["trajopt", "trajopt+track:qp+mpc"], ["trajopt", "trajopt+track:qp+mpc", "trajopt+track:qp+mpc"]), methods
    assert res.attempts[-1].success
    if len(methods) == 3:
        first, restart = res.attempts[1], res.attempts[2]
        assert not first.success and first.note is None
        assert restart.note.startswith("restart: MPC hand-overs with up to")
    assert res.residual_force_max == 0.0 and res.residual_torque_max == 0.0
    assert np.abs(_replayed_root(res, 300) - res.qpos[300, :3]).max() < 2e-3


def test_qp_mpc_restart_reuses_the_first_runs_prefix(monkeypatch):
    """``qp+mpc``'s restart runs the same tracker calls as its first run up to the first hand-over
    whose starts all failed with the clip's seed: the chain's memo serves them, so the restart
    simulates fewer runs, and the result is the same as without the memo, byte for byte."""
    from physproj import projection as P
    from physproj import trackers
    from physproj.trackers import FailureCriteria

    clip = generate("walk", duration=0.6, fps=20)
    opts: dict = {"criteria": FailureCriteria(max_pose_error=0.02)}
    c = P._prepare_clip(clip.motion, "qp+mpc", True, 0.0, opts)
    calls = []
    real = trackers.track

    def counted(*a, **k):
        calls.append(k["method"])
        return real(*a, **k)

    monkeypatch.setattr(trackers, "track", counted)
    runs = {}
    for name in ("memo", "none"):
        if name == "none":
            memo_track = P._memo_track
            monkeypatch.setattr(P, "_memo_track", lambda memo, *a: memo_track(None, *a))
        calls.clear()
        att: list = []
        best, _ = P._track_chain(("qp+mpc",), c.model, c.ref, 0, opts, c.motion, att)
        runs[name] = (best, list(calls), att)
    (b1, c1, a1), (b2, c2, a2) = runs["memo"], runs["none"]
    assert [a.method for a in a1] == ["qp+mpc", "qp+mpc"] and not a1[0].success
    assert len(c1) < len(c2)
    assert np.array_equal(b1.qpos, b2.qpos) and np.array_equal(b1.torques, b2.torques)
    assert [(a.success, a.frames_tracked, a.fail_reason) for a in a1] == [(a.success, a.frames_tracked, a.fail_reason) for a in a2]


def test_auto_placement_bound_and_ranking():
    """``auto``'s placement check: the largest step-by-step horizontal root distance to the input's
    reference against max(AUTO_MAX_DRIFT_M, AUTO_MAX_DRIFT_FRACTION x the input root's path);
    candidates rank accepted successes first, then other successes by least drift, then failures
    by frames tracked."""
    from types import SimpleNamespace

    from physproj.projection import AUTO_MAX_DRIFT_FRACTION, AUTO_MAX_DRIFT_M, _Placement, placement_drift

    # the reference walks 3 m along x in 3 s (frames at 10 Hz, steps at 100 Hz)
    frames = np.zeros((31, 7))
    frames[:, 0] = np.linspace(0.0, 3.0, 31)
    steps = np.zeros((301, 7))
    steps[:, 0] = np.linspace(0.0, 3.0, 301)
    ref = SimpleNamespace(qpos_frames=frames, num_frames=31, qpos=steps, num_steps=301)
    bound = max(AUTO_MAX_DRIFT_M, AUTO_MAX_DRIFT_FRACTION * 3.0)

    def run(offset_y, success=True, n=301):
        q = steps[:n].copy()
        q[:, 1] = np.linspace(0.0, offset_y, n)  # straying sideways, most at the end
        return SimpleNamespace(qpos=q, success=success, frames_tracked=n // 10)

    near, far, farther = run(0.9 * bound), run(1.1 * bound), run(2.0 * bound)
    assert placement_drift(far, ref) == pytest.approx(1.1 * bound)
    placed = _Placement.of(ref)
    assert placed.bound == pytest.approx(bound)
    assert placed(near) and not placed(far)
    fail_long, fail_short = run(0.0, success=False, n=250), run(0.0, success=False, n=100)
    order = sorted([farther, fail_short, near, far, fail_long], key=lambda tr: placed.rank(tr, tr.frames_tracked), reverse=True)
    assert order == [near, far, farther, fail_long, fail_short]


def test_auto_chain_goes_on_past_a_success_it_does_not_accept():
    """With a placement check that accepts nothing, the chain runs every method, notes on each
    success why it went on, and returns the success that strayed least."""
    from physproj.projection import _Placement, _prepare_clip, _track_chain, placement_drift

    clip = generate("walk", duration=1.0, fps=30, seed=3)
    opts: dict = {}
    c = _prepare_clip(clip.motion, "auto", True, 0.0, opts)

    never = _Placement(c.ref, -1.0)  # no run strays less than -1 m
    attempts: list = []
    best, method = _track_chain(("qp", "pd"), c.model, c.ref, 0, opts, c.motion, attempts, "", never)
    assert [a.method for a in attempts] == ["qp", "pd"]
    ok = [a for a in attempts if a.success]
    assert ok and all(a.note and a.note.startswith("tracked to the end, but its root strayed") for a in ok)
    assert all(a.note is None for a in attempts if not a.success)
    assert best.success and method in [a.method for a in ok]
    # the kept success strayed least (the runs are deterministic: re-run each to compare)
    from physproj.projection import track_with_replanning

    drift = {a.method: placement_drift(track_with_replanning(a.method, c.model, c.ref, 0, dict(opts))[0], c.ref) for a in ok}
    assert placement_drift(best, c.ref) == min(drift.values())


def test_hybrid_keeps_the_earliest_mpc_start_that_tracks_its_span_on_the_spin(shared_data):
    """The DeepMimic spin (``qp+mpc`` with re-planning): after two drift re-anchorings the QP falls;
    the MPC from before the first drift gets a little further than the QP and then falls, the
    MPC from 0.3 s before the fall tracks its whole span and the clip to the end. The hand-over
    keeps the earliest start whose MPC tracks its span, not merely the first that beats the QP
    (which lost this clip in an intermediate version of session 13). The reference is grounded
    with the root foot lock, and tracked without the path homing (QPGains.anchor_home), as it was
    written for (the premise; with session 19's leg lock or homing no hand-over tracks the spin
    to the end)."""
    from physproj.trackers.qp import QPGains

    from physproj.io import load
    from physproj.projection import _prepare_clip, track_with_replanning

    f = shared_data / "deepmimic" / "humanoid3d_spin.txt"
    if not f.is_file():
        pytest.skip(f"{f} not in the shared data")
    m = load(f)[0]
    opts: dict = {"gains": QPGains(anchor_home=0.0)}
    clip = _prepare_clip(m, "auto", "root", 0.0, opts)
    tr, _ = track_with_replanning("qp+mpc", clip.model, clip.ref, 0, dict(opts))
    assert tr.success, tr.fail_reason
    segs = tr.info["segments"]
    assert [s[0] for s in segs].count("mpc") >= 2
    assert tr.method == "qp+mpc"  # re-planned and stitched: still named for the method that ran
    assert tr.residual_force_max == 0.0


@pytest.fixture(scope="module")
def reset_pair(walk):
    """The procedural walk under a fall test so strict (root 2 % below the reference's) that the
    QP fails at 0.58 s: ``(plain, with up to 3 resets)``."""
    from physproj.trackers import FailureCriteria

    crit = FailureCriteria(min_height_ratio=0.98, min_fall_drop=0.0)
    plain = project(walk.motion, method="qp", metrics=False, criteria=crit)
    reset = project(walk.motion, method="qp", metrics=False, criteria=crit, max_resets=3)
    return plain, reset


def test_resets_are_off_by_default_and_change_nothing_on_success(walk, result):
    assert result.resets == ()
    again = project(walk.motion, seed=0, max_resets=2)
    assert again.resets == () and np.array_equal(again.qpos, result.qpos)


def test_reset_puts_the_humanoid_back_on_the_reference_and_simulates_each_piece(reset_pair):
    from physproj.projection import RESET_BACKUP_S

    plain, reset = reset_pair
    assert not plain.success and plain.motion.num_frames < plain.frames
    assert not reset.success  # piecewise physical is no success
    assert 1 <= len(reset.resets) <= 3 and list(reset.resets) == sorted(reset.resets)
    assert reset.frames_tracked == plain.frames_tracked  # frames before the first reset
    assert reset.motion.num_frames > plain.motion.num_frames
    assert reset.fail_reason.startswith(f"reset to the reference {len(reset.resets)} time")
    model = mujoco.MjModel.from_xml_string(reset.motion.mjcf)
    dt = model.opt.timestep
    # the first piece is the plain run up to RESET_BACKUP_S before its failure, row for row
    differ = np.nonzero(np.any(reset.qpos[: len(plain.qpos)] != plain.qpos[: len(reset.qpos)], axis=1))[0]
    r1 = int(differ[0])
    fail_row = len(plain.qpos) - 1
    assert abs(r1 - (fail_row - RESET_BACKUP_S / dt)) <= 2
    assert abs(r1 * dt * reset.motion.fps - reset.resets[0]) <= 0.5
    # there the state jumps (the reset): the plain run's next state is not the reset run's
    assert np.abs(reset.qpos[r1] - plain.qpos[r1]).max() > 1e-3
    # each piece is a forward simulation of its torques (the MJCF keeps 6 digits: small drift),
    # the second up to the next reset
    n = 100
    n2 = n if len(reset.resets) < 2 else min(n, int((reset.resets[1] - 0.5) / reset.motion.fps / dt) - r1)
    assert n2 > 40
    assert np.abs(_replay(model, reset, 0, n)[:3] - reset.qpos[n, :3]).max() < 2e-3
    assert np.abs(_replay(model, reset, r1, n2)[:3] - reset.qpos[r1 + n2, :3]).max() < 2e-3


@pytest.mark.parametrize("bad", [-1, 1.5, True, "2"])
def test_max_resets_must_be_a_count(walk, bad):
    with pytest.raises(UsageError, match="max_resets must be a non-negative integer"):
        project(walk.motion, max_resets=bad)


@pytest.mark.parametrize("kw", [{"method": "trajopt"}, {"window_s": 1.0}])
def test_max_resets_refused_where_it_does_not_apply(walk, kw):
    with pytest.raises(UsageError, match="max_resets"):
        project(walk.motion, max_resets=1, **kw)
