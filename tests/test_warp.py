"""The Warp backend (physproj.warp) on Warp's CPU device, against C MuJoCo and the CPU PD tracker.

Clips: procedural walks of 0.5 s (1.75 m body) and 0.3 s (1.6 m body): two body proportions in
one batch (per-world model parameters) and two lengths (padding and masking). Tolerances (also in
docs/warp.md), all measured with float32 MuJoCo Warp against float64 C MuJoCo:

* physics, 20 steps from the same state with the same ctrl: qpos within 1e-5 (m / rad; measured
  ~1e-6), qvel within 2e-3 (measured ~2e-4);
* control kernel vs the CPU formula (mj_differentiatePos, same gains and feed-forward) on random
  states with large rotations: within 1e-4 relative (float32);
* whole tracker vs trackers.track_pd on the same clip: same success and frames tracked; body
  positions of the two outputs within 2 mm mean and 10 mm max (measured 0.7 / 2.4 mm: the
  reference's toe soles touch the floor exactly, float32 drops those zero-depth contacts at step
  0, and the CPU tracker itself moves as much when its start is raised by 1 um); joint angles
  within 0.005 rad RMS; mean vertical contact force and mean |torque| within 2 %; worst
  deviation within 5 mm;
* failure detection: same reason and step as the CPU monitor (tight pose threshold).

On a GPU (``PHYSPROJ_WARP_TEST_DEVICE=cuda:0``, run on an H200 in session 6) the same tolerances
hold except two, which the tests loosen there: worlds holding the same clip agree to 1e-4 instead
of bit for bit (measured 1.7e-6: MuJoCo Warp's atomics accumulate in varying order unless
``deterministic=True``), and pd+balance agrees with the CPU tracker to 5 mm mean / 0.1 m max
body position (measured 2.5 / 75 mm).

The kernels compile once into Warp's kernel cache (~2 min cold on 2 cores); warm, the file runs
in ~30 s.
"""

from __future__ import annotations

import os

import mujoco
import numpy as np
import pytest

wp = pytest.importorskip("warp")
mjw = pytest.importorskip("mujoco_warp")

from physproj.humanoid import build_humanoid  # noqa: E402
from physproj.procedural import generate  # noqa: E402
from physproj.trackers import FailureCriteria, Reference, track_pd  # noqa: E402
from physproj.warp import project_batch_warp, track_batch_warp  # noqa: E402
from physproj.warp import _kernels as K  # noqa: E402
from physproj.warp.backend import dense_jacobian, make_batch_data, put_batched_model, structure_key  # noqa: E402
from physproj.warp.batch import _pd_default, _prepare  # noqa: E402

wp.config.log_level = wp.LOG_WARNING  # no per-module load lines
#: Warp device of these tests: Warp's CPU device (CI has no GPU); PHYSPROJ_WARP_TEST_DEVICE=cuda:0 runs
#: them on a GPU (tolerances: module docstring).
DEV = os.environ.get("PHYSPROJ_WARP_TEST_DEVICE", "cpu")
#: pd+balance against C MuJoCo on a GPU (body positions, mean / max m): the balance feedback
#: amplifies float32 differences in a different accumulation order; measured 2.5 / 75 mm on an H200
_CUDA_BALANCE_TOL = (5e-3, 0.1)


@pytest.fixture(scope="module")
def clips():
    """Two clips of different length and body height, their humanoids, references and CPU runs."""
    out = []
    for h, dur in ((1.75, 0.5), (1.6, 0.3)):
        mo = generate("walk", duration=dur, height=h).motion
        hum = build_humanoid(mo.skeleton, reference=mo)
        ref = Reference.from_qpos(hum.model, hum.qpos_from_motion(mo), mo.fps, duration=mo.num_frames / mo.fps)
        out.append((mo, hum, ref, track_pd(hum.model, ref)))
    return out


def test_batched_model_matches_per_model(clips):
    """Per-world parameters: same structure, differing fields batched, each world's row equal to
    that model's own put_model."""
    models = [c[1].model for c in clips]
    assert structure_key(models[0]) == structure_key(models[1])
    with wp.ScopedDevice(DEV):
        M, fields = put_batched_model(models)
        assert {"body_pos", "body_mass", "geom_size"} <= set(fields)
        for k, mm in enumerate(models):
            Mk = mjw.put_model(mm)
            for f in fields:
                if not f.startswith("opt."):
                    np.testing.assert_array_equal(getattr(M, f).numpy()[k], getattr(Mk, f).numpy()[0], err_msg=f)


@pytest.mark.parametrize("dense", [False, True], ids=["model-jacobian", "dense-jacobian"])
def test_step_matches_c_mujoco(clips, dense):
    """Two humanoids in one batched Model, 20 steps from the CPU tracker's state at step 100 with
    its ctrl: each world follows C MuJoCo's mj_step of its own model. ``dense``: the device model
    takes :func:`dense_jacobian` (what ``deterministic=True`` uses), the C reference the models'
    own (AUTO: MuJoCo Warp goes sparse past nv 32), and the input models are left as they were."""
    models = [c[1].model for c in clips]
    dev_models = [dense_jacobian(m) for m in models] if dense else models
    if dense:
        assert all(m.opt.jacobian == mujoco.mjtJacobian.mjJAC_AUTO for m in models)
        assert all(d.opt.jacobian == mujoco.mjtJacobian.mjJAC_DENSE and d is not m for d, m in zip(dev_models, models))
    trs = [c[3] for c in clips]
    S, n = 100, 20
    ds = []
    for mm, tr in zip(models, trs):
        d = mujoco.MjData(mm)
        d.qpos[:], d.qvel[:] = tr.qpos[S], tr.qvel[S]
        ds.append(d)
    with wp.ScopedDevice(DEV):
        M, _ = put_batched_model(dev_models)
        D = make_batch_data(dev_models[0], 2)
        D.qpos.assign(np.stack([t.qpos[S] for t in trs]).astype(np.float32))
        D.qvel.assign(np.stack([t.qvel[S] for t in trs]).astype(np.float32))
        ncon = 0
        for i in range(n):
            u = [t.torques[S + i] / mm.actuator_gainprm[:, 0] for mm, t in zip(models, trs)]
            D.ctrl.assign(np.stack(u).astype(np.float32))
            mjw.step(M, D)
            for mm, d, uk in zip(models, ds, u):
                d.ctrl[:] = uk
                mujoco.mj_step(mm, d)
            Q, V = D.qpos.numpy(), D.qvel.numpy()
            for k in range(2):
                assert np.max(np.abs(Q[k] - ds[k].qpos)) < 1e-5, (i, k)
                assert np.max(np.abs(V[k] - ds[k].qvel)) < 2e-3, (i, k)
            ncon += ds[0].ncon + ds[1].ncon
    assert ncon > 0  # the feet were on the floor: contacts took part


@pytest.mark.parametrize("balance", [0.0, 1.0])
def test_control_kernel_matches_formula(clips, balance):
    """_pd_control on random states (ball joints turned up to ~170 deg) equals the CPU tracker's
    formula tau = ff + Kp dq + Kd dv (dq by mj_differentiatePos), mapped and clipped per actuator;
    with ``balance`` plus trackers.pd.balance_torque (stance-leg wrench and swing-foot terms) for a
    random root wrench, on the state's C MuJoCo kinematics (xanchor, cdof)."""
    from physproj.trackers.pd import balance_torque

    mo, hum, ref, _ = clips[0]
    mm = hum.model
    opts = {k: _pd_default(k) for k in ("freq", "zeta", "support_freq", "root_freq", "ff_every", "balance_freq", "balance_weights", "balance_cd", "balance_cv")}
    c = _prepare(mm, ref, residual=False, **opts, contact_bodies=None, criteria=FailureCriteria(), balance=balance)
    rng = np.random.default_rng(3)
    W = 4
    # a single-stance step (one foot's balance chain active, the other's swing hip)
    t = int(np.nonzero(c.sched_bits == 1)[0][0])
    qpos = np.repeat(ref.qpos[t][None], W, 0)
    for w in range(W):
        mujoco.mj_integratePos(mm, qpos[w], rng.normal(0, 1.0, mm.nv), 1.0)
    qpos = qpos.astype(np.float32).astype(np.float64)
    qvel = rng.normal(0, 2.0, (W, mm.nv)).astype(np.float32).astype(np.float64)
    kp = rng.uniform(1.0, 50.0, mm.nv)
    kd = rng.uniform(0.1, 5.0, mm.nv)
    lo, hi = -np.full(mm.nu, 60.0), np.full(mm.nu, 60.0)
    f32 = np.float32
    wrench = rng.normal(0, 30.0, (W, 3, 3))
    wrench[:, 2] *= 0.001  # e: centimetres
    wrench[:, 2, 2] = 0.0
    xanchor = np.zeros((W, mm.njnt, 3))
    cdof = np.zeros((W, mm.nv, 6))
    dk = mujoco.MjData(mm)
    for w in range(W):
        dk.qpos[:] = qpos[w]
        mujoco.mj_kinematics(mm, dk)
        mujoco.mj_comPos(mm, dk)
        xanchor[w], cdof[w] = dk.xanchor, dk.cdof

    def A(x, dt=float):
        return wp.array(np.asarray(x, dtype=f32)[None], dtype=dt)

    with wp.ScopedDevice(DEV):
        M = mjw.put_model(mm)
        ctrl = wp.zeros((W, mm.nu), dtype=float)
        rec = wp.zeros((W, ref.num_steps, mm.nu), dtype=float)
        ref_qpos = A(ref.qpos)
        wp.launch(
            K._pd_control,
            dim=(W, mm.nu),
            inputs=[
                M.jnt_type, M.jnt_qposadr, M.jnt_dofadr, M.actuator_trnid,
                wp.array(qpos.astype(f32), dtype=float), wp.array(qvel.astype(f32), dtype=float),
                wp.full(W, t, dtype=int), wp.full(W, ref.num_steps, dtype=int), wp.zeros(W, dtype=int),
                wp.zeros(W, dtype=int), ref_qpos, A(ref.qvel), A(c.ff), A(kp), A(kd), A(c.act_coef, wp.vec3),
                A(lo * c.layout.ctrl_per_force), A(hi * c.layout.ctrl_per_force), A(c.force_per_ctrl),
                int(balance > 0), int(c.layout.root_qpos[0]), wp.array(xanchor.astype(f32), dtype=wp.vec3),
                wp.array(cdof.astype(f32), dtype=wp.spatial_vector), A(c.sched_bits, int), A(c.bal_bits, int),
                A(c.bal_hip), A(c.bal_w), wp.array(wrench.astype(f32), dtype=wp.vec3),
            ],
            outputs=[ctrl, rec],
        )
        got = rec.numpy()[:, t]
    P = c.layout.force_to_dof
    for w in range(W):
        dq = np.zeros(mm.nv)
        mujoco.mj_differentiatePos(mm, dq, 1.0, qpos[w], ref.qpos[t].astype(f32).astype(np.float64))
        tau = c.ff[t] + kp * dq + kd * (ref.qvel[t] - qvel[w])
        if balance:
            dk.qpos[:] = qpos[w]
            mujoco.mj_kinematics(mm, dk)
            mujoco.mj_comPos(mm, dk)
            bt = balance_torque(mm, c.layout, dk, _tables(c), kp, t, *wrench[w])
            assert np.count_nonzero(bt) > 9  # stance chain and swing hip
            tau = tau + bt
        want = np.clip(P @ tau, lo, hi)
        assert np.max(np.abs(got[w] - want)) < 1e-4 * max(1.0, np.max(np.abs(P @ tau)))
        assert 0 < np.sum(np.abs(want) < 60.0) < mm.nu  # some clipped, some not


def _tables(c):
    from physproj.trackers.pd import BalanceTables

    return BalanceTables(bits=c.bal_bits, hip_inv_len=c.bal_hip, weight=c.bal_w, sched_bits=c.sched_bits)


def test_balance_tracking_matches_cpu(clips):
    """pd with balance feedback (monitor kernel: wrench; control kernel: stance legs and swing hip)
    against track_pd(balance=1) on the long clip: same outputs within the tracker tolerances, and
    the feedback changed the motion (else the comparison would prove nothing)."""
    _, hum, ref, plain = clips[0]
    cpu = track_pd(hum.model, ref, balance=1.0)
    r = track_batch_warp([hum.model], [ref], method="pd", balance=1.0, device=DEV)[0]
    assert r.success == cpu.success and r.num_steps == cpu.num_steps
    e = _body_dev(hum, r.qpos, cpu.qpos)
    mean_tol, max_tol = (2e-3, 10e-3) if DEV == "cpu" else _CUDA_BALANCE_TOL
    assert e.mean() < mean_tol and e.max() < max_tol, (e.mean(), e.max())
    tau_tol = 0.02 if DEV == "cpu" else 0.05  # CUDA: the bodies' spread above (H100, session 8: 2.05 %)
    assert abs(np.abs(r.torques).mean() - np.abs(cpu.torques).mean()) < tau_tol * np.abs(cpu.torques).mean()
    assert _body_dev(hum, cpu.qpos, plain.qpos).max() > 0.02
    assert r.residual_force_max == 0.0


def _body_dev(hum, qa, qb):
    return np.linalg.norm(hum.body_positions(qa) - hum.body_positions(qb), axis=-1)


def test_tracking_matches_cpu_pd(clips):
    """project_batch_warp on [A, B, A] (B shorter and smaller; A twice: one setup, two worlds)
    against track_pd on each clip (tolerances: module docstring)."""
    motions = [clips[0][0], clips[1][0], clips[0][0]]
    res = project_batch_warp(motions, method="pd", device=DEV)
    assert len(res) == 3
    for r, k in zip(res, (0, 1, 0)):
        _, hum, ref, cpu = clips[k]
        assert r.info["backend"] == "warp" and r.info["nworld"] == 3 and r.info["ngroups"] == 1
        assert r.success == cpu.success and r.success
        assert r.frames_tracked == cpu.frames_tracked == ref.num_frames
        assert r.num_steps == cpu.num_steps == ref.num_steps  # the short clip stopped at its end
        e = _body_dev(hum, r.qpos, cpu.qpos)
        assert e.mean() < 2e-3 and e.max() < 10e-3, (e.mean(), e.max())
        dq = np.zeros((r.num_steps, hum.model.nv))
        for i in range(r.num_steps):
            mujoco.mj_differentiatePos(hum.model, dq[i], 1.0, cpu.qpos[i], r.qpos[i])
        assert np.sqrt(np.mean(dq[:, 6:] ** 2)) < 5e-3
        fz_w, fz_c = r.contact_forces[..., 2].sum(-1).mean(), cpu.contact_forces[..., 2].sum(-1).mean()
        assert abs(fz_w - fz_c) < 0.02 * fz_c
        assert abs(np.abs(r.torques).mean() - np.abs(cpu.torques).mean()) < 0.02 * np.abs(cpu.torques).mean()
        assert np.all(np.abs(r.torques) <= hum.torque_limit * (1 + 1e-6))
        assert abs(r.worst_deviation - cpu.worst_deviation) < 5e-3
        assert r.residual_force_max == 0.0  # pd: the root is never actuated
    if DEV == "cpu":
        np.testing.assert_array_equal(res[0].qpos, res[2].qpos)  # identical worlds stay identical
    else:  # the GPU's atomics accumulate in varying order (track_batch_warp's `deterministic`)
        assert np.abs(res[0].qpos - res[2].qpos).max() < 1e-4


def test_failure_detected_like_cpu(clips):
    """A tight pose threshold makes both clips fail: same reason and step as the CPU monitor; the
    failed worlds stop recording at the failure (rows 0..fail_step)."""
    crit = FailureCriteria(max_pose_error=0.012)
    models = [c[1].model for c in clips]
    refs = [c[2] for c in clips]
    res = track_batch_warp(models, refs, criteria=crit, device=DEV)
    for r, mm, ref in zip(res, models, refs):
        cpu = track_pd(mm, ref, criteria=crit)
        assert not cpu.success and not r.success
        assert r.fail_reason.split(":")[0] == cpu.fail_reason.split(":")[0] == "pose"
        assert r.fail_step == cpu.fail_step and r.fail_step % crit.check_every == 0
        assert r.frames_tracked == cpu.frames_tracked
        assert r.num_steps == r.fail_step + 1
        assert np.all(r.torques[-1] == 0)  # no control at the failing step (as the CPU tracker)


def test_residual_matches_cpu(clips):
    """pd+residual (root wrench from the monitor kernel into qfrc_applied) against
    track_pd(residual=True) on the short clip: same outputs within the tracker tolerances, residual
    force and torque maxima within 2 %."""
    _, hum, ref, _ = clips[1]
    cpu = track_pd(hum.model, ref, residual=True)
    r = track_batch_warp([hum.model], [ref], method="pd+residual", device=DEV)[0]
    assert r.method == "pd+residual" and r.success == cpu.success and r.num_steps == cpu.num_steps
    e = _body_dev(hum, r.qpos, cpu.qpos)
    assert e.mean() < 2e-3 and e.max() < 10e-3, (e.mean(), e.max())
    assert cpu.residual_force_max > 1.0
    assert abs(r.residual_force_max - cpu.residual_force_max) < 0.02 * cpu.residual_force_max
    assert abs(r.residual_torque_max - cpu.residual_torque_max) < 0.02 * cpu.residual_torque_max


def test_ddim_hook_projects_batch_like_cpu_project(mdm_joint_batch):
    """The DDIM hook on this backend: MotionTensorProjector(JointPositionCodec(), WarpMotionProjector)
    projects a batch of two HumanML3D joint clips (shared MDM outputs, first 0.8 s) in one Warp run;
    the decoded result equals physproj.project(method="pd") of each clip on the CPU backend within
    the tracker tolerances (mean 2 mm, max 10 mm) and comes back as a tensor shaped like the input."""
    import physproj
    from physproj.diffusion import JointPositionCodec, MotionTensorProjector
    from physproj.warp.motions import WarpMotionProjector

    x = mdm_joint_batch
    codec = JointPositionCodec()
    mp = WarpMotionProjector(method="pd", device=DEV)
    y = MotionTensorProjector(codec, mp)(x, 10)
    assert y.shape == x.shape and y.dtype == x.dtype
    assert mp.calls == 1 and mp.clips == 2 and mp.failures == 0
    for m, o in zip(codec.decode(x), codec.decode(y)):
        cpu = physproj.project(m, method="pd", metrics=False, ground=mp.ground)  # the projector's grounding (root lock)
        assert cpu.success and cpu.motion.num_frames == o.num_frames
        e = np.linalg.norm(cpu.motion.positions - o.positions, axis=-1)
        assert e.mean() < 2e-3 and e.max() < 10e-3, (e.mean(), e.max())
        assert np.linalg.norm(o.positions - m.positions, axis=-1).mean() > 5e-3  # the projection moved it
