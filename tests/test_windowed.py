"""Windowed projection (physproj.windowed): same output as one-shot for a short clip, one
continuous simulation across windows, chunked metrics equal to the one-shot ones, result memory
that does not grow with the simulation length."""

from __future__ import annotations

import numpy as np
import pytest

from physproj.errors import UsageError
from physproj.metrics import contact_feasibility, geometry_metrics
from physproj.metrics.streaming import StreamingTrajectoryMetrics
from physproj.procedural import generate
from physproj.projection import project, retarget_to_humanoid
from physproj.trackers import Reference
from physproj.windowed import _globalise, _window_steps, reference_frames, window_reference, windowed_or_none


@pytest.fixture(scope="module")
def walk4():
    return generate("walk", duration=4.0, fps=30).motion


@pytest.fixture(scope="module")
def oneshot4(walk4):
    return project(walk4)


@pytest.fixture(scope="module")
def retargeted(walk4):
    hum, motion, q = retarget_to_humanoid(walk4)
    return hum, motion, q


def test_window_reference_rows_equal_the_whole_clip_reference(retargeted):
    hum, motion, q = retargeted
    model = hum.model
    ref = Reference.from_qpos(model, q, motion.fps, duration=motion.num_frames / motion.fps)
    frames = reference_frames(model, q)
    assert np.array_equal(frames, ref.qpos_frames)
    N = ref.num_steps
    for i0, i1 in [(0, 1), (0, 700), (700, 1400), (1337, 1999), (1900, N)]:
        w = window_reference(model, frames, motion.fps, i0, i1)
        for f in ("qpos", "qvel", "qacc"):
            assert np.array_equal(getattr(w, f), getattr(ref, f)[i0:i1]), (i0, i1, f)


def test_short_clip_is_identical_to_one_shot(walk4, oneshot4):
    a = oneshot4
    b = project(walk4, window_s=20, keep_steps=True)  # one window
    assert a.success and b.success and a.method == b.method
    for f in ("qpos", "qvel", "torques", "contact_force"):
        assert np.array_equal(getattr(a, f), getattr(b, f)), f
    for f in ("positions", "rotations", "qpos"):
        assert np.array_equal(getattr(a.motion, f), getattr(b.motion, f)), f
    assert a.motion.qpos_fps == b.motion.qpos_fps
    assert a.before == b.before and a.after == b.after
    assert list(a.after) == list(b.after)
    assert (a.frames_tracked, a.deviation_mm) == (b.frames_tracked, b.deviation_mm)
    assert [(x.method, x.success, x.frames_tracked, x.fail_reason) for x in a.attempts] == [
        (x.method, x.success, x.frames_tracked, x.fail_reason) for x in b.attempts
    ]
    # the default (decimated) result: the same output motion and metrics, arrays at the input rate
    c = project(walk4, window_s=20)
    assert np.array_equal(c.motion.positions, a.motion.positions)
    assert c.before == a.before and c.after == a.after
    assert c.qpos.shape == (walk4.num_frames, a.qpos.shape[1]) and c.qpos_fps == walk4.fps
    assert c.torques.shape[0] == c.qvel.shape[0] == c.contact_force.shape[0] == walk4.num_frames
    # decimated torques are per-frame means: their time integral equals the per-step one
    assert np.isclose(c.contact_force.sum() / c.qpos_fps, a.contact_force.sum() / a.qpos_fps, rtol=0.05)


def test_windows_join_into_one_continuous_simulation():
    m = generate("stand", duration=6.0, fps=30).motion
    res = project(m, window_s=2, keep_steps=True, metrics=False)
    assert res.success
    W = _window_steps(2, 30.0, 1.0 / res.qpos_fps)
    bounds = list(range(W, res.qpos.shape[0] - 1, W))
    assert len(bounds) >= 2  # 3+ windows
    dq = np.linalg.norm(np.diff(res.qpos, axis=0), axis=1)
    dv = np.linalg.norm(np.diff(res.qvel, axis=0), axis=1)
    inner = np.ones(len(dq), bool)
    for b in bounds:
        inner[b - 1 : b + 1] = False
    for b in bounds:
        # the step into and out of the boundary state is no larger than a normal step
        assert dq[b - 1] <= dq[inner].max() and dq[b] <= dq[inner].max()
        assert dv[b - 1] <= dv[inner].max() and dv[b] <= dv[inner].max()


def test_chunked_metrics_equal_one_shot(retargeted):
    hum, motion, q = retargeted
    model = hum.model
    q = q.copy()
    q[40:60, 2] += 0.03  # float a little, to make geo_float non-zero
    q[70:80, 2] -= 0.02
    one = geometry_metrics(model, q, motion.fps)
    feas = contact_feasibility(model, q, motion.fps, total_mass=hum.total_mass)
    acc = StreamingTrajectoryMetrics(model, motion.fps, hum.total_mass)
    cuts = [0, 1, 3, 4, 11, 50, 51, 97, len(q)]
    for a, b in zip(cuts[:-1], cuts[1:]):
        acc.add(q[a:b])
    got = acc.result()
    for k, v in one.items():
        assert got[k] == pytest.approx(v, rel=1e-12, abs=1e-15), k
    assert one["geo_float"] > 0 and one["geo_penetrate"] > 0
    # the feasibility values are the one-shot per-frame values: exactly equal
    assert np.array_equal(acc.force_per_frame(), feas.force_per_frame)
    assert got["unexplained_force"] == feas.unexplained_force
    assert got["unexplained_force_p95"] == feas.unexplained_force_p95
    assert got["unexplained_torque"] == feas.unexplained_torque
    assert got["unexplained_force_com"] == feas.unexplained_force_com
    assert got["unexplained_force_com_p95"] == feas.unexplained_force_com_p95
    # one chunk: bit-identical to the one-shot formulas
    acc1 = StreamingTrajectoryMetrics(model, motion.fps, hum.total_mass)
    acc1.add(q)
    r1 = acc1.result()
    assert all(r1[k] == v for k, v in one.items())
    # fewer than 3 frames: feasibility undefined, as compute_metrics says
    acc2 = StreamingTrajectoryMetrics(model, motion.fps)
    acc2.add(q[:2])
    assert np.isnan(acc2.result()["unexplained_force"])
    # on the scale of a slower motion (frame_fps: jerk over a stride of 4 frames), chunks shorter
    # than the 12 frames a jerk term spans
    one4 = geometry_metrics(model, q, motion.fps, frame_fps=motion.fps / 4)
    acc4 = StreamingTrajectoryMetrics(model, motion.fps, hum.total_mass, frame_fps=motion.fps / 4, feasibility=False)
    for a, b in zip(cuts[:-1], cuts[1:]):
        acc4.add(q[a:b])
    got4 = acc4.result()
    for k, v in one4.items():
        assert got4[k] == pytest.approx(v, rel=1e-12, abs=1e-15), k
    assert one4["jerk"] != pytest.approx(one["jerk"], rel=0.05)
    assert one4["geo_skate"] == pytest.approx(4 * one["geo_skate"], rel=1e-12)


def test_result_arrays_do_not_grow_with_simulation_length():
    sizes = {}
    for d in (20.0, 40.0):
        m = generate("stand", duration=d, fps=30).motion
        r = project(m, method="pd", window_s=5, metrics=False)
        assert r.success and r.qpos_fps == 30.0
        per_step = (r.qpos, r.qvel, r.torques, r.contact_force, r.motion.qpos)
        nbytes = sum(a.nbytes for a in per_step)
        # exactly the decimated form: one row per input frame, nothing at the 500 Hz simulation rate
        nq, nv, nu = r.qpos.shape[1], r.qvel.shape[1], r.torques.shape[1]
        assert nbytes == m.num_frames * (2 * nq + nv + nu + 1) * 8
        sizes[d] = nbytes
    # 2x the frames: 2x the bytes (the one-shot result would hold 500 / 30 times more rows)
    assert sizes[40.0] == 2 * sizes[20.0]
    assert sizes[40.0] < 40.0 * 500 * 79 * 8  # less than the one-shot qpos alone


def test_selection_and_options(walk4):
    kw = dict(seed=0, backend="mujoco", metrics=False, ground=True)
    assert windowed_or_none(walk4, "auto", options={}, **kw) is None  # 4 s < 60 s threshold
    assert windowed_or_none(walk4, "auto", options={"window_s": 0}, **kw) is None
    assert windowed_or_none(walk4, "trajopt", options={}, **kw) is None
    opts = {"window_s": 30, "keep_steps": True, "ctrl_every": 2}
    with pytest.raises(UsageError, match="window_s works with"):
        windowed_or_none(walk4, "trajopt", options=dict(opts), **kw)
    for bad in (-1, 0.5, float("nan"), "x"):
        with pytest.raises(UsageError, match="window_s"):
            windowed_or_none(walk4, "auto", options={"window_s": bad}, **kw)
    # window boundaries fall on frames and on check/control steps
    for fps in (20.0, 24.0, 30.0, 60.0, 120.0):
        W = _window_steps(20, fps, 0.002)
        assert W % 20 == 0 and abs(W * 0.002 * fps - round(W * 0.002 * fps)) < 1e-9
        assert abs(W * 0.002 - 20) < 1.0


def test_failure_reasons_are_clip_global():
    r = "pose: mean body error 0.311 m (> 0.3 m) at t = 1.000 s (step 500)"
    assert _globalise(r, 10000, 0.002) == "pose: mean body error 0.311 m (> 0.3 m) at t = 21.000 s (step 10500)"
    assert _globalise(r, 0, 0.002) == r and _globalise(None, 5, 0.002) is None


def test_hybrid_cuts_a_given_schedule_to_each_slice():
    """Windowed tracking hands each window's contact schedule to ``qp+mpc``, whose hand-overs and
    re-anchorings run on slices of the window: each run must get the schedule of its slice (clips
    over 60 s crashed there: a QP built from 9301 reference steps and 10001 schedule steps)."""
    from physproj.projection import prepare_reference, track_hybrid
    from physproj.trackers import FailureCriteria
    from physproj.trackers.contacts import contact_schedule, slice_schedule

    from physproj.procedural import Artifacts

    clip = generate("walk", duration=2.0, fps=30, artifacts=Artifacts(skate=0.3, float=0.04, jitter=0.003), seed=1).motion
    hum, motion, _, _, grounded = prepare_reference(clip)
    ref = Reference.from_qpos(hum.model, grounded.qpos, motion.fps)
    sched = contact_schedule(hum.model, ref)
    part = slice_schedule(sched, ref, 300, 700)
    sub = ref.slice_steps(300, 700)
    assert part.steps.shape[0] == sub.num_steps and np.array_equal(part.steps, sched.steps[300:700])
    assert part.frames.shape[0] == sub.num_frames and np.array_equal(part.heights, sched.heights[ref.frame_of_step(300) : ref.frame_of_step(700) + 1])
    with pytest.raises(UsageError, match="steps"):
        slice_schedule(part, ref, 0, 10)
    # a fall test so strict that the QP fails within the first second: the MPC takes over on a slice
    crit = FailureCriteria(min_height_ratio=0.98, min_fall_drop=0.0)
    tr = track_hybrid(hum.model, ref, 0, {"schedule": sched, "criteria": crit}, mpc_s=0.1, max_switches=2)
    segs = tr.info.get("segments", [])
    assert len(segs) >= 2 and segs[1][1] > 0  # a run started past step 0, on a slice
    assert tr.qpos.shape[0] == sum(n for _, _, n in segs)
