"""Sampling-based MPC tracker (physproj.trackers.mpc), against real MuJoCo.

What is checked:

* the servo law the planner rolls out equals MuJoCo's own actuator length, velocity and force of
  the servo model (so the rollouts run exactly the law the simulation applies);
* on a procedural run where PD tracking falls, MPC tracks every frame;
* the recorded torques alone, replayed open loop through the caller's motors, reproduce the
  simulated trajectory (no root actuation, nothing else acting), and stay within the limits;
* the plan's rollout predicts the simulation to round-off;
* same seed, same trajectory (and thread count does not matter); another seed differs.
"""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np
import pytest

from physproj import procedural
from physproj.errors import UsageError
from physproj.humanoid import build_humanoid
from physproj.trackers import Reference, model_layout, pd_gains, track_pd
from physproj.trackers.mpc import Servo, _rotvec, servo, track_mpc

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def _setup(kind: str, duration: float):
    mot = procedural.generate(kind, duration=duration).motion
    hum = build_humanoid(mot.skeleton, reference=mot)
    ref = Reference.from_qpos(hum.model, hum.qpos_from_motion(mot), mot.fps, duration=mot.num_frames / mot.fps)
    return hum.model, ref


@pytest.fixture(scope="module")
def run_clip():
    return _setup("run", 1.2)


@pytest.fixture(scope="module")
def run_result(run_clip):
    model, ref = run_clip
    return track_mpc(model, ref, samples=16, horizon=0.3, seed=0)


def test_rotvec_matches_mujoco():
    rng = np.random.default_rng(0)
    q = rng.standard_normal((200, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[:5, 0] = -np.abs(q[:5, 0])  # rotations beyond pi: the short way round
    q[5] = [1.0, 0.0, 0.0, 0.0]
    ours = _rotvec(q)
    ref = np.zeros((len(q), 3))
    for i in range(len(q)):
        mujoco.mju_quat2Vel(ref[i], q[i], 1.0)
    np.testing.assert_allclose(ours, ref, atol=1e-12)


def test_servo_law_matches_mujoco_actuators(run_clip):
    model, ref = run_clip
    lay = model_layout(model)
    kp, kd = pd_gains(model, lay, ref.qpos[0])
    sv = servo(model, lay, kp, kd)
    d = mujoco.MjData(sv.model)
    rng = np.random.default_rng(1)
    lim = np.maximum(np.abs(sv.lo), np.abs(sv.hi))
    for step, spread in ((0, 0.3), (150, 0.3), (300, 5.0), (450, 5.0)):
        d.qpos[:] = ref.qpos[step]
        d.qvel[:] = ref.qvel[step] + 0.5 * rng.standard_normal(model.nv)
        # targets around the current lengths; some far enough to saturate, and (spread 5 rad)
        # errors beyond pi, where MuJoCo would wrap a plain ball-joint servo's error
        target = sv.length(d.qpos) + rng.uniform(-spread, spread, model.nu)
        d.ctrl[:] = target * Servo.CTRL_SCALE
        mujoco.mj_forward(sv.model, d)
        np.testing.assert_allclose(sv.length(d.qpos), d.actuator_length, atol=1e-12)
        np.testing.assert_allclose(sv.velocity(d.qvel), d.actuator_velocity, atol=1e-12)
        f = sv.force(target, d.qpos, d.qvel)
        np.testing.assert_allclose(f, d.actuator_force, atol=1e-9 * lim.max())
        if spread > np.pi:
            assert np.any(np.abs(target - sv.length(d.qpos))[sv.ball_act] > np.pi)
        else:
            assert np.any(np.isclose(np.abs(f), lim)) and np.any(np.abs(f) < 0.5 * lim)
    # generalized stiffness on each joint dof equals the PD gain (unit gears: one dof per actuator)
    K = lay.moment.T @ np.diag(sv.kp) @ lay.moment
    np.testing.assert_allclose(np.diag(K)[lay.joint_dofs], kp[lay.joint_dofs], rtol=1e-12)


def test_mpc_tracks_run_where_pd_falls(run_clip, run_result):
    model, ref = run_clip
    pd = track_pd(model, ref)
    assert not pd.success and pd.frames_tracked < ref.num_frames
    r = run_result
    assert r.method == "mpc"
    assert r.success, r.fail_reason
    assert r.frames_tracked == ref.num_frames and r.num_steps == ref.num_steps
    assert r.residual_force_max == 0.0 and r.residual_torque_max == 0.0
    assert r.info["replans"] == int(np.ceil(ref.num_steps / 10))
    # the chosen plan's rollout is what happened (same law, same state and warm start)
    assert r.info["prediction_error"] < 1e-6


def test_torques_alone_reproduce_the_motion(run_clip, run_result):
    """Replay the recorded actuator forces open loop on the caller's motor model: the same
    trajectory comes out, so nothing but the joint motors acted (the root is never actuated)."""
    model, ref = run_clip
    r = run_result
    lay = model_layout(model)
    assert np.all(r.torques >= lay.force_lo - 1e-9) and np.all(r.torques <= lay.force_hi + 1e-9)
    assert np.any(np.isclose(np.abs(r.torques), lay.force_hi)), "limits should bind somewhere on a run"
    d = mujoco.MjData(model)
    d.qpos[:] = r.qpos[0]  # the run starts from the reference put on the floor
    d.qvel[:] = r.qvel[0]
    err = 0.0
    root_force = 0.0
    for i in range(r.num_steps - 1):
        d.ctrl[:] = r.torques[i] * lay.ctrl_per_force
        mujoco.mj_step(model, d)
        root_force = max(root_force, float(np.max(np.abs(d.qfrc_actuator[lay.root_dofs]))))
        err = max(err, float(np.max(np.abs(d.qpos - r.qpos[i + 1]))))
    assert err < 1e-8
    assert root_force == 0.0
    assert np.all(d.qfrc_applied == 0) and np.all(d.xfrc_applied == 0)


def test_deterministic_for_seed(run_clip):
    model, ref = run_clip
    ref = ref.slice_steps(0, 100)
    kw = dict(samples=6, horizon=0.3, replan_every=10, record_contacts=False)
    a = track_mpc(model, ref, seed=3, nthread=2, **kw)
    b = track_mpc(model, ref, seed=3, nthread=2, **kw)
    c = track_mpc(model, ref, seed=3, nthread=0, **kw)  # on the calling thread
    e = track_mpc(model, ref, seed=4, nthread=2, **kw)
    assert a.info["improved"] > 0  # samples did win, so the seed matters
    np.testing.assert_array_equal(a.qpos, b.qpos)
    np.testing.assert_array_equal(a.torques, b.torques)
    np.testing.assert_array_equal(a.qpos, c.qpos)
    assert not np.array_equal(a.qpos, e.qpos)


def test_one_sample_is_pd_with_feedforward():
    """``samples=1``: no planning, the nominal law; it stays near the reference of a quiet stand."""
    model, ref = _setup("stand", 0.4)
    r = track_mpc(model, ref, samples=1)
    assert r.success and r.info["replans"] == 0
    assert r.worst_deviation < 0.05


def test_zero_noise_plans_nothing(run_clip):
    """Every candidate equals the nominal: the simulation is the ``samples=1`` law, bit for bit."""
    model, ref = run_clip
    ref = ref.slice_steps(0, 60)
    a = track_mpc(model, ref, samples=4, horizon=0.05, noise=0.0, record_contacts=False)
    b = track_mpc(model, ref, samples=1, record_contacts=False)
    assert a.info["replans"] == 6 and a.info["improved"] == 0
    np.testing.assert_array_equal(a.qpos, b.qpos)
    # per-actuator noise: zero everywhere is the same
    c = track_mpc(model, ref, samples=4, horizon=0.05, noise=np.zeros(model.nu), record_contacts=False)
    np.testing.assert_array_equal(a.qpos, c.qpos)


@pytest.mark.parametrize(
    "kw",
    [
        dict(samples=0), dict(horizon=-0.1), dict(knots=1), dict(noise=float("nan")), dict(noise=[0.1, 0.2]),
        dict(noise=-0.1), dict(replan_every=0), dict(nthread=-1), dict(rescue=-1.0),
    ],
)
def test_bad_options(kw):
    model, ref = _setup("stand", 0.1)
    with pytest.raises(UsageError):
        track_mpc(model, ref, **kw)


def test_deepmimic_jump_where_pd_falls():
    path = DATA / "deepmimic" / "humanoid3d_jump.txt"
    if not path.exists():
        pytest.skip(f"{path} not found: shared data absent")
    from physproj import io

    mot = io.load(path)[0]
    hum = build_humanoid(mot.skeleton, reference=mot)
    ref = Reference.from_qpos(hum.model, hum.qpos_from_motion(mot), mot.fps, duration=mot.num_frames / mot.fps)
    pd = track_pd(hum.model, ref, record_contacts=False)
    assert not pd.success
    r = track_mpc(hum.model, ref, samples=16, seed=0, record_contacts=False)
    assert r.success, r.fail_reason
