"""The Warp backend's whole-body QP (method "qp", physproj.warp._qp_kernels) on Warp's CPU device.

* The kernel's solve against the same QP built from C MuJoCo (float64 ``mj_fullM``, ``mj_jac``,
  ``mj_jacDot``, ``subtree_linvel``) and solved by DAQP, on a stand and a single-stance walk state (pose, root,
  CoM, no-slip and swing-foot tasks; the stateful anchor and capture-point shift off), with the
  actuator limits as they are and scaled to 0.15 so that several bind: joint accelerations within
  5e-4 relative, net contact force within 0.2 % of body weight (the corners of one foot are
  nearly interchangeable, so single corner forces only within 5 % of body weight, and only where no
  limit binds), actuator forces within 1e-2
  relative, cost no higher than DAQP's; the root rows of the equations of motion hold in
  float64 (no root actuation) to 1e-3 of body weight.
* Tracking: a standing clip tracked to the end with zero residual and torques within limits; a
  procedural walk tracked further than by the Warp PD tracker.
"""

from __future__ import annotations

import dataclasses
import os

import mujoco
import numpy as np
import pytest

wp = pytest.importorskip("warp")
mjw = pytest.importorskip("mujoco_warp")

from physproj.humanoid import build_humanoid  # noqa: E402
from physproj.procedural import generate  # noqa: E402
from physproj.trackers import FailureCriteria, Reference  # noqa: E402
from physproj.trackers.contacts import _hull_xy  # noqa: E402
from physproj.trackers.qp import QPGains  # noqa: E402
from physproj.warp import _qp_kernels as QK  # noqa: E402
from physproj.warp import track_batch_warp  # noqa: E402
from physproj.warp.backend import make_batch_data, put_batched_model  # noqa: E402
from physproj.warp.batch import _pd_default, _prepare  # noqa: E402
from physproj.warp.qp import DeviceQP, QPOptions  # noqa: E402

wp.config.log_level = wp.LOG_WARNING
DEV = os.environ.get("PHYSPROJ_WARP_TEST_DEVICE", "cpu")
_PD_OPTS = ("freq", "zeta", "support_freq", "root_freq", "ff_every", "balance_freq", "balance_weights", "balance_cd", "balance_cv")


def _clip(kind: str, duration: float):
    mo = generate(kind, duration=duration).motion
    hum = build_humanoid(mo.skeleton, reference=mo)
    ref = Reference.from_qpos(hum.model, hum.qpos_from_motion(mo), mo.fps, duration=mo.num_frames / mo.fps)
    return hum, ref


def _reference_solution(m, c, q, v, t, opts, lo, hi):
    """The module docstring's QP at state ``(q, v)``, step ``t``, from C MuJoCo, solved by DAQP,
    with the actuator forces within ``[lo, hi]`` as inequality constraints.
    Returns ``(qacc (nv,), forces (P, 3), points active (P,) bool, tau (nv,), objective, beta,
    swing bodies)`` where ``objective(qacc, beta)`` is the QP's cost of any candidate."""
    import qpsolvers

    qt = c.qp
    g, w = opts.gains, opts.weights
    d = mujoco.MjData(m)
    d.qpos[:], d.qvel[:] = q, v
    mujoco.mj_forward(m, d)
    mujoco.mj_subtreeVel(m, d)
    nv = m.nv
    dq = np.zeros(nv)
    mujoco.mj_differentiatePos(m, dq, 1.0, q, c.reference.qpos[t])
    a_star = g.pose_ff * qt.ref_qacc[t] + qt.kp_dof * dq + qt.kd_dof * (qt.ref_qvel[t] - v)
    Hq = np.diag(qt.w_dof + w.qacc)
    h = qt.w_dof * a_star
    bits = int(qt.sup_bits[t])
    kc = t // opts.ctrl_every
    J, act = [], np.zeros(len(qt.pts_body), bool)
    pos = np.array([d.xpos[b] + d.xmat[b].reshape(3, 3) @ loc for b, loc in zip(qt.pts_body, qt.pts_local)])
    for k, col in enumerate(qt.pts_col):
        act[k] = bool((bits >> int(col)) & 1) and pos[k, 2] <= opts.contact_tol
    n_touching = int(act.sum())
    if opts.hull:  # the CPU QP's reduction to each body's floor-plane hull vertices
        for col in np.unique(qt.pts_col[act]):
            sel = np.nonzero(act & (qt.pts_col == col))[0]
            act[sel] = False
            act[sel[_hull_xy(pos[sel])]] = True
    stance = 0
    for k, (b, col) in enumerate(zip(qt.pts_body, qt.pts_col)):
        if not act[k]:
            continue
        p = pos[k]
        stance |= 1 << int(col)
        jp, jdp = np.zeros((3, nv)), np.zeros((3, nv))
        mujoco.mj_jac(m, d, jp, None, p, int(b))
        mujoco.mj_jacDot(m, d, jdp, None, p, int(b))
        J.append(jp)
        Hq += w.stance * jp.T @ jp
        h -= w.stance * jp.T @ (g.stance_damping * (jp @ v) + jdp @ v)
    # swing bodies (anchor and step adjustment off in this test): 6-D pose toward the grounded reference
    ksp, ksd = g.kp_kd(g.swing)
    nswing = 0
    for k, b in enumerate(qt.cb_body):
        if (stance >> k) & 1:
            continue
        nswing += 1
        b = int(b)
        jr, jpp, jdr, jdp = (np.zeros((3, nv)) for _ in range(4))
        mujoco.mj_jac(m, d, jpp, jr, d.xpos[b], b)
        mujoco.mj_jacDot(m, d, jdp, jdr, d.xpos[b], b)
        Jb = np.vstack([jr, jpp])
        low = qt.ref_low[t, k]
        pr = qt.ref_body[kc, k, 0].copy()
        pr[2] -= (low + 0.002) if (bits >> k) & 1 else min(low, 0.0)
        er = np.zeros(3)
        mujoco.mju_subQuat(er, qt.ref_quat[kc, k], d.xquat[b])
        er = d.xmat[b].reshape(3, 3) @ er
        vel = Jb @ v
        tgt = np.r_[qt.ref_body[kc, k, 3], qt.ref_body[kc, k, 4]] + ksp * np.r_[er, pr - d.xpos[b]] + ksd * (np.r_[qt.ref_body[kc, k, 1], qt.ref_body[kc, k, 2]] - vel)
        Hq += w.swing * Jb.T @ Jb
        h += w.swing * Jb.T @ (tgt - np.r_[jdr @ v, jdp @ v])
    P = len(J)
    mu = qt.mu
    G = np.array([[mu, -mu, 0, 0], [0, 0, mu, -mu], [1, 1, 1, 1]], float)
    Mf = np.zeros((nv, nv))
    mujoco.mj_fullM(m, d, Mf)
    cbias = d.qfrc_bias - d.qfrc_passive
    rb = c.layout.root_body
    kp, kd = g.kp_kd(g.com)
    a_com = qt.ref_com[kc, 2] + kp * (qt.ref_com[kc, 0] - d.subtree_com[rb]) + kd * (qt.ref_com[kc, 1] - d.subtree_linvel[rb])
    A = np.tile(G, P) / qt.mass
    Hb = w.com * A.T @ A + w.force * np.eye(4 * P)
    hb = w.com * A.T @ (a_com - np.array([0.0, 0.0, -9.81]))
    rd = np.asarray(c.layout.root_dofs)
    JG = [jp.T @ G for jp in J]  # (nv, 4) each
    D = np.concatenate(JG, axis=1)[rd] if P else np.zeros((6, 0))
    Pm = np.block([[Hq, np.zeros((nv, 4 * P))], [np.zeros((4 * P, nv)), Hb]])
    qv = -np.concatenate([h, hb])
    Aeq = np.concatenate([Mf[rd], -D], axis=1)
    beq = -cbias[rd]
    lb = np.concatenate([np.full(nv, -np.inf), np.zeros(4 * P)])
    JGall = np.concatenate(JG, axis=1) if P else np.zeros((nv, 0))
    T = c.layout.force_to_dof @ np.concatenate([Mf, -JGall], axis=1)  # actuator forces = T x + t0
    t0 = c.layout.force_to_dof @ cbias
    x = qpsolvers.solve_qp(
        Pm, qv, G=np.concatenate([T, -T]), h=np.concatenate([hi - t0, t0 - lo]), A=Aeq, b=beq, lb=lb, solver="daqp"
    )
    assert x is not None
    qacc, beta = x[:nv], x[nv:]
    f = beta.reshape(P, 4) @ G.T
    tau = Mf @ qacc + cbias - sum(jp.T @ fk for jp, fk in zip(J, f))

    def objective(qa, be):
        xx = np.concatenate([qa, be])
        return 0.5 * xx @ Pm @ xx + qv @ xx

    return qacc, f, act, tau, objective, beta, nswing, n_touching


def _solve_once(kind, frac, limit, repeat=1, **options):
    """One QP launch (``DeviceQP.launch``; ``repeat`` launches at the same state) on 3 worlds at
    the reference state of step ``frac`` of a 1 s clip with random joint velocities, actuator
    limits scaled by ``limit``; the stateful parts (anchor low-pass, capture-point shift) off.
    Returns ``(hum, ref, c, opts, t, q, v, (qacc, beta, act, recorded forces, limit rows,
    solves))`` of the last launch."""
    hum, ref = _clip(kind, 1.0)
    m = hum.model
    opts = QPOptions(gains=dataclasses.replace(QPGains(), anchor=0.0, step_adjust=0.0, step_adjust_forward=0.0), **options)
    pd = {k: _pd_default(k) for k in _PD_OPTS}
    c = _prepare(m, ref, residual=False, **pd, contact_bodies=None, criteria=FailureCriteria(), balance=0.0, qp=opts)
    t = (int(frac * ref.num_steps) // opts.ctrl_every) * opts.ctrl_every
    W = 3
    rng = np.random.default_rng(5)
    q = np.repeat(ref.qpos[t][None], W, 0).astype(np.float32).astype(np.float64)
    v = (ref.qvel[t][None] + rng.normal(0.0, 0.3, (W, m.nv))).astype(np.float32).astype(np.float64)
    f32 = np.float32
    lay = c.layout
    with wp.ScopedDevice(DEV):
        M, _ = put_batched_model([m])
        D = make_batch_data(m, W)
        D.qpos.assign(q.astype(f32))
        D.qvel.assign(v.astype(f32))
        mjw.step1(M, D)
        dqp = DeviceQP([c.qp], W, ref.num_steps, opts)
        rec = wp.zeros((W, ref.num_steps, m.nu), dtype=float)
        A1 = lambda x, dt=float: wp.array(np.asarray(x, dtype=f32)[None], dtype=dt)  # noqa: E731
        for _ in range(repeat):
            dqp.launch(
                M, D, m, lay.root_body, lay.root_dofs[0], wp.full(W, t, dtype=int), wp.full(W, ref.num_steps, dtype=int),
                wp.zeros(W, dtype=int), wp.zeros(W, dtype=int), A1(ref.qpos), A1(c.sched_bits, int), A1(c.act_coef, wp.vec3),
                A1(limit * c.ctrl_lo), A1(limit * c.ctrl_hi), A1(c.force_per_ctrl), rec,
            )
        out = dqp.qacc.numpy(), dqp.beta.numpy(), dqp.act.numpy(), rec.numpy()[:, t], dqp.nsat.numpy(), dqp.lim.numpy()[:, 1]
    return hum, ref, c, opts, t, q, v, out


@pytest.mark.parametrize("factor", ["tree", "tile"])
@pytest.mark.parametrize("kind,frac,limit", [("stand", 0.5, 1.0), ("walk", 0.3, 1.0), ("walk", 0.3, 0.15)])
def test_qp_kernel_solves_the_qp(kind, frac, limit, factor):
    """The QP kernels' solve (:func:`_solve_once`) against DAQP on the same QP from C MuJoCo
    (tolerances: module docstring); with ``limit`` < 1 the actuator limits are scaled down so that
    several bind (torque-limit rows: up to 54 re-solves, so that the limits' active set
    converges; the default 4 leaves the last violations clipped); the task Hessian factored on the
    kinematic tree (the CPU default) and densely by Warp's tile Cholesky (the CUDA default)."""
    hum, ref, c, opts, t, q, v, (qacc_w, beta_w, act_w, force_w, nsat, _) = _solve_once(kind, frac, limit, factor=factor, max_resolves=54, iters=64)
    m, lay, W = hum.model, c.layout, len(q)
    mg = c.qp.mass * 9.81
    Pmap = lay.force_to_dof
    lo, hi = limit * np.minimum(lay.force_lo, lay.force_hi), limit * np.maximum(lay.force_lo, lay.force_hi)
    if limit < 1.0:
        assert np.all(nsat >= 2), nsat  # the limit rows took part
    else:
        assert np.all(nsat <= 1), nsat
    mu = c.qp.mu
    G = np.array([[mu, -mu, 0, 0], [0, 0, mu, -mu], [1, 1, 1, 1]], float)
    for k in range(W):
        qacc, f, act, tau, objective, beta, nswing, n_touching = _reference_solution(m, c, q[k], v[k], t, opts, lo, hi)
        assert (nswing > 0) == (kind == "walk"), nswing  # the walk's step is in single stance: a swing task
        assert act.sum() < n_touching, (act.sum(), n_touching)  # the hull left interior points out
        assert act.sum() >= 4, "no support points: the test would not exercise the forces"
        np.testing.assert_array_equal(act_w[k].astype(bool)[: len(act)], act)
        bw = beta_w[k].reshape(-1, 4)[: len(act)][act]
        fw = bw @ G.T
        assert np.max(np.abs(qacc_w[k] - qacc)) < 5e-4 * max(1.0, np.max(np.abs(qacc))), np.max(np.abs(qacc_w[k] - qacc))
        # the forces at the corners of one foot are nearly interchangeable (regularised by 1e-7
        # only): compare their sum and the cost, individual forces loosely, and not at all where
        # torque limits bind (on an H200 the kernel loaded a corner DAQP left empty, 0.14 body
        # weights, with the net force within 0.2 %: the cost below decides)
        assert np.max(np.abs(fw.sum(0) - f.sum(0))) < 0.002 * mg, (fw.sum(0), f.sum(0))
        if limit == 1.0:
            assert np.max(np.abs(fw - f)) < 0.05 * mg, np.max(np.abs(fw - f))
        jw, jr = objective(qacc_w[k], bw.ravel()), objective(qacc, beta)
        assert jw <= jr + 1e-5 * abs(jr), (jw, jr)
        want = np.clip(Pmap @ tau, lo, hi)
        assert np.max(np.abs(force_w[k] - want)) < 1e-2 * max(1.0, np.max(np.abs(want))), np.max(np.abs(force_w[k] - want))
        # no root actuation: the kernel's own qacc and forces satisfy the root rows (float64 check)
        d = mujoco.MjData(m)
        d.qpos[:], d.qvel[:] = q[k], v[k]
        mujoco.mj_forward(m, d)
        Mf = np.zeros((m.nv, m.nv))
        mujoco.mj_fullM(m, d, Mf)
        res = Mf @ qacc_w[k] + d.qfrc_bias - d.qfrc_passive
        for kk, b, loc in zip(np.nonzero(act)[0], c.qp.pts_body[act], c.qp.pts_local[act]):
            p = d.xpos[b] + d.xmat[b].reshape(3, 3) @ loc
            jp = np.zeros((3, m.nv))
            mujoco.mj_jac(m, d, jp, None, p, int(b))
            res -= jp.T @ (beta_w[k].reshape(-1, 4)[kk] @ G.T)
        assert np.max(np.abs(res[lay.root_dofs])) < 1e-3 * mg, res[lay.root_dofs]


def test_limit_rounds_give_the_serial_result():
    """Re-solves after torque-limit rows as parallel kernel rounds (``limit_rounds``, the CUDA
    default) or all in one thread per world (0, the CPU default): bit-for-bit the same solve, on a
    state where several limits bind."""
    serial = _solve_once("walk", 0.3, 0.15, limit_rounds=0)[-1]
    rounds = _solve_once("walk", 0.3, 0.15, limit_rounds=4)[-1]
    assert np.all(serial[-1] >= 2), serial[-1]  # several limit rows, so several rounds ran
    for a, b in zip(serial, rounds):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("factor", ["tree", "tile"])
def test_limit_rows_warm_start_from_the_last_control_step(factor):
    """``warm_limits``: the limit rows a solve ended with start the next one (their ``Y`` solved
    with the root rows', on either factor), so a second solve at the same state needs one solve
    instead of the first's several, and lands on the same solution; without it the second solve
    repeats the first's."""
    first = _solve_once("walk", 0.3, 0.15, max_resolves=54, factor=factor, iters=64)[-1]
    warm = _solve_once("walk", 0.3, 0.15, repeat=2, max_resolves=54, factor=factor, iters=64)[-1]
    cold = _solve_once("walk", 0.3, 0.15, repeat=2, max_resolves=54, warm_limits=False, factor=factor, iters=64)[-1]
    assert np.all(first[5] >= 3), first[5]  # several limit rows: several solves
    assert np.all(warm[5] == 1), warm[5]
    np.testing.assert_array_equal(cold[5], first[5])
    np.testing.assert_array_equal(warm[4], first[4])  # the same limit rows at the end
    scale = max(1.0, float(np.abs(first[0]).max()))
    assert np.abs(warm[0] - first[0]).max() < 1e-4 * scale, np.abs(warm[0] - first[0]).max()


def test_skipping_idle_qp_launches_changes_nothing(monkeypatch):
    """Between control steps the batch tracker launches only the QP's setup kernel (it records
    the held actuator forces): the same trajectories, torques and outcomes, bit for bit (on Warp's
    CPU device; on CUDA, whose runs are not reproducible, within the spread of repeated runs), as
    launching every phase kernel each step and letting each return. Three worlds of two lengths
    (a 0.6 s walk twice, a 0.3 s stand that ends and is parked first) with a tight drift limit
    (2 cm) and one re-plan allowed: the walks re-plan once, then fail on drift before their end."""
    import physproj.warp.batch as B

    hw, rw = _clip("walk", 0.6)
    hs, rs = _clip("stand", 0.3)
    crit = FailureCriteria(max_root_drift=0.02)
    run = lambda: track_batch_warp([hw.model, hw.model, hs.model], [rw, rw, rs], method="qp", device=DEV, criteria=crit, max_replans=1)  # noqa: E731
    skip = run()
    monkeypatch.setattr(B, "_SKIP_IDLE_QP", False)
    every = run()
    assert skip[2].success and skip[2].num_steps == rs.num_steps < rw.num_steps
    assert any(r.info["replans"] >= 1 for r in skip[:2])  # re-planned
    if DEV == "cpu":
        assert not skip[0].success  # then failed (on CUDA where round-off puts it: below)
    for k, (a, b, h) in enumerate(zip(skip, every, (hw, hw, hs))):
        if DEV == "cpu" or k == 2:
            assert (a.success, a.frames_tracked, a.num_steps, a.info["replans"]) == (b.success, b.frames_tracked, b.num_steps, b.info["replans"])
        # on CUDA the walks end on the 2 cm drift limit wherever round-off puts them: session 12's
        # H100 probe (two runs each way, same inputs) ended the same walk at step 240, 290 or 300
        # in runs of the *same* code, skipping or not; so only the trajectories are compared there
        if DEV == "cpu":
            np.testing.assert_array_equal(a.qpos, b.qpos)
            np.testing.assert_array_equal(a.torques, b.torques)
        else:  # MuJoCo Warp's atomics on CUDA: two runs of the same code differ by round-off that
            # flips active-set choices and grows along the clip, more so past a re-plan (session 12,
            # H100, skip vs every, 4 runs: the walks 0.1-2.6 mm apart (mean over bodies) at step 50,
            # 1.8-8.9 mm over the whole run, 14.9 mm once, max 10-46 mm; the stand, which neither
            # re-plans nor drifts, 0.01 mm), so the walks are compared early and loosely, the stand tightly
            n = min(len(a.qpos), len(b.qpos))
            e = np.linalg.norm(h.body_positions(a.qpos[:n]) - h.body_positions(b.qpos[:n]), axis=-1)
            print(f"skip vs every, body positions: mean {e.mean() * 1e3:.2f} mm, max {e.max() * 1e3:.2f} mm, at step 50 {e[50].mean() * 1e3:.2f} mm")
            if k == 2:
                assert e.mean() < 0.001 and e.max() < 0.005, (e.mean(), e.max())
            else:
                assert e[:51].mean(axis=1).max() < 0.005, e[:51].mean(axis=1).max()
                assert e.mean() < 0.025 and e.max() < 0.100, (e.mean(), e.max())
    assert np.abs(skip[2].torques[1:] - skip[2].torques[:-1]).max() > 0  # torques do change (not all held)


def test_qp_tracks_stand_and_walks_longer_than_pd():
    """Whole tracker: a 1 s stand to the end, with no root actuation and torques within limits;
    a 3 s procedural walk tracked further than by the Warp PD tracker (1.36 s when measured)."""
    hum, ref = _clip("stand", 1.0)
    r = track_batch_warp([hum.model], [ref], method="qp", device=DEV)[0]
    assert r.success and r.frames_tracked == ref.num_frames
    assert r.residual_force_max == 0.0 and r.residual_torque_max == 0.0
    assert np.all(np.abs(r.torques) <= hum.torque_limit * (1 + 1e-6))
    e = np.linalg.norm(hum.body_positions(r.qpos) - hum.body_positions(ref.qpos[: r.num_steps]), axis=-1)
    assert e.mean() < 0.01, e.mean()
    hw, rw = _clip("walk", 3.0)
    qp, pd = track_batch_warp([hw.model], [rw], method="qp", device=DEV)[0], track_batch_warp([hw.model], [rw], method="pd", device=DEV)[0]
    assert qp.frames_tracked > pd.frames_tracked + 15, (qp.frames_tracked, pd.frames_tracked)


def test_qp_tracking_agrees_with_cpu_qp():
    """The same 1 s procedural walk through the CPU QP (trackers.track, method qp) and the Warp QP:
    both tracked to the end; body positions of the two outputs within 10 mm mean and 40 mm max
    (measured 5.0 / 23 mm in session 8, 6.3 / 33 mm in session 19: float32, no angular-momentum
    task), mean vertical contact force within
    2 % (0.06 %), mean |torque| within 15 % (8 %), worst deviation from the reference within 10 mm
    (72 vs 71 mm). On CUDA the max within 80 mm: MuJoCo Warp's atomics make two runs of the same
    walk differ (up to 1.8e-2 in qpos over 2 s, benchmarks/bench_determinism.py), and an H200
    measured 8.9 / 74 mm (session 8; the first 0.5 s: 3.8 / 18 mm).
    The path homing (QPGains.anchor_home) is off here: its feedback amplifies the float32
    round-off (8.9 / 46 mm, worst deviation 49 vs 71 mm); test_path_homing_is_the_same_formula_on_both_backends."""
    from physproj.trackers import track

    hum, ref = _clip("walk", 1.0)
    g = QPGains(anchor_home=0.0)
    cpu = track(hum.model, ref, method="qp", gains=g)
    r = track_batch_warp([hum.model], [ref], method="qp", device=DEV, qp_options=dataclasses.replace(QPOptions(), gains=g))[0]
    assert cpu.success and r.success and r.num_steps == cpu.num_steps
    e = np.linalg.norm(hum.body_positions(r.qpos) - hum.body_positions(cpu.qpos), axis=-1)
    assert e.mean() < 0.010 and e.max() < (0.080 if wp.get_device(DEV).is_cuda else 0.040), (e.mean(), e.max())
    fz_w, fz_c = r.contact_forces[..., 2].sum(-1).mean(), cpu.contact_forces[..., 2].sum(-1).mean()
    assert abs(fz_w - fz_c) < 0.02 * fz_c
    assert abs(np.abs(r.torques).mean() - np.abs(cpu.torques).mean()) < 0.15 * np.abs(cpu.torques).mean()
    assert abs(r.worst_deviation - cpu.worst_deviation) < 0.010
    assert r.residual_force_max == 0.0


def test_path_homing_is_the_same_formula_on_both_backends():
    """QPGains.anchor_home: the offset ``anchor (a - h)``, ``h`` the anchor low-passed over
    ``anchor_home``. Homing within one control step (h = a) is no anchoring at all: bit for bit
    ``anchor=0`` on the CPU QP and on the Warp QP; with the default 2 s both backends track the
    walk to the end within 10 mm mean of each other (measured 8.9 mm), and the homing changes each
    (CPU 2.4 mm mean, Warp 7.3 mm: the feedback on float32 round-off)."""
    from physproj.trackers import track

    hum, ref = _clip("walk", 1.0)

    def both(g):
        cpu = track(hum.model, ref, method="qp", gains=g)
        # deterministic: on CUDA MuJoCo Warp's atomics otherwise reorder sums from run to run (docs/warp.md)
        warp = track_batch_warp([hum.model], [ref], method="qp", device=DEV, deterministic=True, qp_options=dataclasses.replace(QPOptions(), gains=g))[0]
        return cpu, warp

    step = 3 * ref.dt  # one control step: the low-pass factor 1
    inst, none = both(QPGains(anchor_home=step)), both(QPGains(anchor=0.0, anchor_home=0.0))
    np.testing.assert_array_equal(inst[0].qpos, none[0].qpos)
    np.testing.assert_array_equal(inst[1].qpos, none[1].qpos)
    cpu, warp = both(QPGains())
    assert QPGains().anchor_home == 2.0 and cpu.success and warp.success
    e = np.linalg.norm(hum.body_positions(warp.qpos) - hum.body_positions(cpu.qpos), axis=-1)
    assert e.mean() < 0.010, (e.mean(), e.max())
    off = both(QPGains(anchor_home=0.0))
    assert np.abs(off[0].qpos - cpu.qpos).max() > 1e-4  # the homing acts


@wp.kernel
def _tree_factor_solve_kernel(H: wp.array3d(dtype=float), X: wp.array3d(dtype=float), X2: wp.array3d(dtype=float), parent: wp.array(dtype=int)):
    w = wp.tid()
    nv = H.shape[1]
    QK._tree_factor(H, w, nv, parent)
    for r in range(X.shape[1]):
        QK._tree_solve_rows(H, w, nv, parent, X, r, r + 1)
    QK._tree_solve_rows(H, w, nv, parent, X2, 0, X2.shape[1])


def test_tree_factorisation_solves_like_numpy():
    """The QP's ``L^T D L`` factor on the kinematic tree's sparsity (``_tree_factor`` /
    ``_tree_solve_rows``; all rows in one pass bit for bit like row by row) against ``numpy.linalg.solve`` on matrices built as the QP builds its
    Hessian (diagonal + weighted outer products of body Jacobians from C MuJoCo), for the
    procedural humanoid's 60 dofs: relative error within float32 round-off."""
    hum, ref = _clip("walk", 0.2)
    m = hum.model
    d = mujoco.MjData(m)
    rng = np.random.default_rng(3)
    nw = 3
    Hs, Xs = [], []
    for w in range(nw):
        d.qpos[:] = ref.qpos_frames[0]
        d.qpos[7:] += rng.normal(0, 0.2, m.nq - 7)
        mujoco.mj_forward(m, d)
        Hm = np.diag(rng.uniform(0.5, 5.0, m.nv))
        for b in rng.choice(np.arange(1, m.nbody), 6, replace=False):
            jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
            mujoco.mj_jacBody(m, d, jp, jr, int(b))
            J = np.vstack([jp, jr])
            Hm += rng.uniform(1.0, 10.0) * J.T @ J
        Hs.append(Hm)
        Xs.append(rng.normal(size=(4, m.nv)))
    H = wp.array(np.stack(Hs).astype(np.float32), dtype=float, device=DEV)  # world first, as the QP's scratch
    X = wp.array(np.stack(Xs).astype(np.float32), dtype=float, device=DEV)
    parent = wp.array(m.dof_parentid.astype(np.int32), dtype=int, device=DEV)
    X2 = wp.array(np.stack(Xs).astype(np.float32), dtype=float, device=DEV)
    wp.launch(_tree_factor_solve_kernel, dim=nw, inputs=[H, X, X2, parent], device=DEV)
    got = X.numpy()
    np.testing.assert_array_equal(X2.numpy(), got)  # all rows in one pass: the same operations per row
    for w in range(nw):
        want = np.linalg.solve(Hs[w], Xs[w].T).T
        err = np.abs(got[w] - want).max() / np.abs(want).max()
        assert err < 2e-3, (w, err)
    # the pattern claim itself: fill outside ancestor chains would make the factor wrong
    anc = np.zeros((m.nv, m.nv), bool)
    for k in range(m.nv):
        i = k
        while i >= 0:
            anc[k, i] = True
            i = m.dof_parentid[i]
    assert not np.any(np.abs(np.tril(Hs[0])[~anc]) > 1e-9)


@wp.kernel
def _nnqp_kernel(
    R: wp.array3d(dtype=float), rl: wp.array2d(dtype=float), act: wp.array2d(dtype=int), beta: wp.array2d(dtype=float),
    free: wp.array2d(dtype=int), idx: wp.array2d(dtype=int), Lf: wp.array3d(dtype=float), z: wp.array3d(dtype=float),
    its: wp.array(dtype=int), max_iter: int,
):
    w = wp.tid()
    its[w] = QK._nnqp(w, R.shape[1], R, rl, act, max_iter, beta, free, idx, Lf, z)


def _force_problems(seed: int, nw: int, P: int = 16, NB: int = 64):
    """Random problems like the QP's reduced force problem (rank-deficient plus a small ridge, ~60 %
    of ``P`` points active), world first: ``(rng, R (nw, NB, NB), r (nw, NB), act (nw, P))``."""
    rng = np.random.default_rng(seed)
    r = rng.normal(size=(NB, nw)) * 3.0
    act = (rng.random((P, nw)) < 0.6).astype(np.int32)
    R = np.zeros((nw, NB, NB))
    for w in range(nw):
        A = rng.normal(size=(12, NB))
        R[w] = A.T @ A + 1e-2 * np.eye(NB)
    return rng, R, np.ascontiguousarray(r.T), np.ascontiguousarray(act.T)


def _run_nnqp(R, r, act, beta, max_iter: int) -> np.ndarray:
    """``_nnqp`` on every world of the problems ``(R, r, act)`` (numpy, world first) from ``beta``
    (a device array, updated in place); returns the iterations per world."""
    nw, NB = r.shape
    f32 = np.float32
    its = wp.zeros(nw, dtype=int, device=DEV)
    wp.launch(
        _nnqp_kernel, dim=nw, device=DEV,
        inputs=[wp.array(R.astype(f32), dtype=float, device=DEV), wp.array(r.astype(f32), dtype=float, device=DEV),
                wp.array(act, dtype=int, device=DEV), beta, wp.zeros((nw, NB), dtype=int, device=DEV),
                wp.zeros((nw, NB), dtype=int, device=DEV), wp.zeros((nw, NB, NB), dtype=float, device=DEV),
                wp.zeros((nw, 1, NB), dtype=float, device=DEV), its, int(max_iter)],
    )
    return its.numpy()


@pytest.mark.parametrize("warm", [False, True])
def test_active_set_force_solve_reaches_the_optimum(warm):
    """The QP's bound-constrained solve over the force coefficients (``_nnqp``, Lawson-Hanson with
    the factor grown by a row per freed variable) on 64 random problems like the QP's (rank-deficient
    plus a small ridge, 16 points of which ~60 % active, cold and warm started) against
    ``scipy.optimize.nnls`` in float64: objective within 1e-5 relative of the optimum, every
    coefficient >= 0, inactive points' coefficients 0."""
    from scipy.optimize import nnls

    rng, Rs, rls, acts = _force_problems(11, 64)
    nw, NB = rls.shape
    beta0 = np.abs(rng.normal(size=(NB, nw))) * (rng.random((NB, nw)) < 0.3) if warm else np.zeros((NB, nw))
    beta = wp.array(beta0.T.astype(np.float32), dtype=float, device=DEV)  # world-first scratch
    its = _run_nnqp(Rs, rls, acts, beta, 64)
    b = beta.numpy().astype(np.float64)
    assert np.all(its < 64)
    for w in range(nw):
        a = np.repeat(acts[w].astype(bool), 4)
        opt = _nnls_optimum(Rs[w], rls[w], a, nnls)
        got = 0.5 * b[w] @ Rs[w] @ b[w] - rls[w] @ b[w]
        assert got <= opt + 1e-5 * abs(opt), (w, got, opt)
        assert np.all(b[w] >= 0.0) and np.all(b[w, ~a] == 0.0)


def _nnls_optimum(R, r, a, nnls):
    """The optimum of ``min 1/2 b^T R b - r^T b, b >= 0`` over the variables ``a`` (float64)."""
    L = np.linalg.cholesky(R[np.ix_(a, a)])
    x, _ = nnls(L.T, np.linalg.solve(L, r[a]), maxiter=2000)
    return 0.5 * x @ R[np.ix_(a, a)] @ x - r[a] @ x


def test_capped_force_solves_stay_feasible_and_continue_to_the_optimum():
    """``QPOptions.iters`` caps the active-set iterations of a solve (16 by default): a solve
    stopped there keeps feasible coefficients (>= 0, inactive points 0) whose cost only falls from
    solve to solve, and solves warm-started from it (the next control step's, or the next limit
    re-solve's) reach the optimum (scipy's nnls in float64, 1e-5 relative) -- here cold-started
    problems with 16 points, ~60 % active, in passes of 12 iterations."""
    from scipy.optimize import nnls

    _, Rs, rls, acts = _force_problems(12, 32)
    nw, NB = rls.shape
    beta = wp.zeros((nw, NB), dtype=float, device=DEV)
    cost = lambda b: np.einsum("wi,wij,wj->w", b, Rs, b) / 2 - np.einsum("wi,wi->w", rls, b)  # noqa: E731
    last = np.zeros(nw)
    capped = 0
    for _ in range(8):
        its = _run_nnqp(Rs, rls, acts, beta, 12)
        b = beta.numpy().astype(np.float64)
        assert np.all(b >= 0.0) and np.all(b[np.repeat(acts == 0, 4, axis=1)] == 0.0)
        c = cost(b)
        assert np.all(c <= last + 1e-5 * np.abs(last) + 1e-9), (c - last).max()
        last = c
        capped += int(np.sum(its == 12))
    assert capped >= nw // 2  # the cap did stop solves (cold starts need ~1 iteration per freed variable)
    opt = np.array([_nnls_optimum(Rs[w], rls[w], np.repeat(acts[w].astype(bool), 4), nnls) for w in range(nw)])
    assert np.all(last <= opt + 1e-5 * np.abs(opt)), (last - opt).max()


@wp.kernel
def _hull_kernel(act: wp.array2d(dtype=int), col: wp.array2d(dtype=int), Jp: wp.array3d(dtype=float), ncol: int):
    w = wp.tid()
    for c in range(ncol):
        QK._hull_filter(w, w, c, act.shape[1], act, col, Jp)


def test_hull_filter_selects_the_cpu_hull_vertices():
    """The kernel's support-point reduction (``_hull_filter``, gift wrapping) against the CPU QP's
    ``_hull_xy`` (monotone chain) on point sets like a foot's: random points, the corners of two
    boxes sharing an edge (collinear and coincident points), three points, all collinear; two
    contact bodies per world, some points inactive. The same hull points, as many."""
    rng = np.random.default_rng(2)
    sets = []
    for _ in range(40):
        sets.append(rng.uniform(-0.1, 0.1, (8, 2)))
    heel = np.array([[0.0, -0.05], [0.0, 0.05], [0.15, -0.05], [0.15, 0.05]])
    toe = np.array([[0.15, -0.05], [0.15, 0.05], [0.22, -0.04], [0.22, 0.04]])
    sets.append(np.vstack([heel, toe]))  # shared edge: coincident corners
    sets.append(np.vstack([heel, heel[:, ::-1] * 0.5 + 0.3]))
    sets.append(rng.uniform(-0.1, 0.1, (3, 2)))  # fewer than 4: all stay
    sets.append(np.c_[np.linspace(0, 0.2, 6), np.zeros(6)])  # collinear: all stay
    nw, P = len(sets), 16
    act = np.zeros((nw, P), np.int32)
    col = np.zeros((nw, P), np.int32)
    pos = np.zeros((nw, 3 * P, 1), np.float32)
    want = np.zeros((nw, P), bool)
    for w, pts in enumerate(sets):
        n = len(pts)
        both = np.vstack([pts, pts[::-1] + 0.5])  # body 1: a shifted copy, in the other order
        c = np.r_[np.zeros(n, np.int32), np.ones(n, np.int32)]
        on = rng.random(2 * n) < 0.85 if w < 40 else np.ones(2 * n, bool)
        act[w, : 2 * n] = on
        col[w, : 2 * n] = c
        pos[w, 0 : 6 * n : 3, 0] = both[:, 0]
        pos[w, 1 : 6 * n : 3, 0] = both[:, 1]
        for k in (0, 1):
            sel = np.nonzero(on & (c == k))[0]
            want[w, sel[_hull_xy(both[sel].astype(np.float32).astype(np.float64))] if len(sel) else sel] = True
    a = wp.array(act, dtype=int, device=DEV)
    wp.launch(_hull_kernel, dim=nw, inputs=[a, wp.array(col, dtype=int, device=DEV), wp.array(pos, dtype=float, device=DEV), 2], device=DEV)
    got = a.numpy().astype(bool)
    xy = np.stack([pos[:, 0::3, 0], pos[:, 1::3, 0]], -1)
    for w in range(nw):
        for k in (0, 1):  # the same hull points (of two coincident corners either may stand for both)
            g = {tuple(p) for p in xy[w][got[w] & (col[w] == k)]}
            r = {tuple(p) for p in xy[w][want[w] & (col[w] == k)]}
            assert g == r and (got[w] & (col[w] == k)).sum() == (want[w] & (col[w] == k)).sum(), (w, k)
    assert got.sum() < act.sum()  # points were left out


def test_project_each_on_the_warp_backend_uses_the_generated_gains():
    """``project_each(backend="warp")`` selects the generated-motion preset through the Warp QP's
    ``qp_options`` (the CPU trackers' ``gains=`` is not a Warp option): the same output as passing
    ``QPOptions(gains=QPGains.generated())`` and generated motion's root foot lock by hand."""
    import physproj
    from physproj.diffusion.codecs import project_each

    m = generate("walk", duration=0.3).motion
    got = project_each(method="qp", backend="warp", device=DEV)([m])[0].positions
    want = physproj.project(m, method="qp", backend="warp", device=DEV, metrics=False,
                            qp_options=QPOptions(gains=QPGains.generated()), ground="root").motion.positions
    if wp.get_device(DEV).is_cuda:  # MuJoCo Warp's atomics: two runs differ slightly (H100: 1.4e-6 m)
        np.testing.assert_allclose(got, want, rtol=0.0, atol=1e-4)
    else:
        np.testing.assert_array_equal(got, want)


def test_qp_options_are_checked():
    from physproj.errors import UsageError

    hum, ref = _clip("stand", 0.2)
    with pytest.raises(UsageError, match="method 'qp' only"):
        track_batch_warp([hum.model], [ref], method="pd", qp_options=QPOptions(), device=DEV)
    with pytest.raises(UsageError, match="iters"):
        QPOptions(iters=0)
    with pytest.raises(UsageError, match="block_dim must be in 1..1024"):
        QPOptions(block_dim=0)
    with pytest.raises(UsageError, match="factor must be 'tree', 'tile' or None, got 'dense'"):
        QPOptions(factor="dense")
    with pytest.raises(UsageError, match="max_resolves must be >= 0"):
        QPOptions(max_resolves=-1)
    with pytest.raises(UsageError, match="limit_rounds must be >= 0"):
        QPOptions(limit_rounds=-1)
    with pytest.raises(UsageError, match="tile_block_dim must be in 1..1024"):
        QPOptions(tile_block_dim=0)


def test_round_support_points_match_cpu_lowest_points():
    """_support_point of rounded geoms (the humanoid's capsules, in a random pose) against
    trackers.contacts.lowest_geom_points on C MuJoCo's geom frames: within 1e-5 m (float32)."""
    from physproj.trackers.contacts import lowest_geom_points
    from physproj.warp import _qp_kernels as QK

    hum, ref = _clip("stand", 0.2)
    m = hum.model
    geoms = [g for g in range(m.ngeom) if int(m.geom_type[g]) in (int(mujoco.mjtGeom.mjGEOM_CAPSULE), int(mujoco.mjtGeom.mjGEOM_SPHERE))]
    assert geoms, "the humanoid has no rounded geoms"
    d = mujoco.MjData(m)
    d.qpos[:] = ref.qpos[0]
    mujoco.mj_integratePos(m, d.qpos, np.random.default_rng(2).normal(0, 1.0, m.nv), 1.0)
    mujoco.mj_kinematics(m, d)
    want = np.stack([lowest_geom_points(m, g, d.geom_xpos[g], d.geom_xmat[g])[0] for g in geoms])

    @wp.kernel
    def run(pl: wp.array2d(dtype=wp.vec3), kind: wp.array2d(dtype=int), geom: wp.array2d(dtype=int),
            gx: wp.array2d(dtype=wp.vec3), gm: wp.array2d(dtype=wp.mat33), out: wp.array(dtype=wp.vec3)):
        k = wp.tid()
        out[k] = QK._support_point(0, 0, k, 0, gx, gm, pl, kind, geom, gx, gm)

    f32 = np.float32
    with wp.ScopedDevice(DEV):
        pl = wp.array(np.array([m.geom_size[g] for g in geoms], f32)[None], dtype=wp.vec3)
        kind = wp.array(np.array([[1 + int(m.geom_type[g]) for g in geoms]], np.int32), dtype=int)
        geom = wp.array(np.array([geoms], np.int32), dtype=int)
        gx = wp.array(d.geom_xpos.astype(f32)[None], dtype=wp.vec3)
        gm = wp.array(d.geom_xmat.reshape(-1, 3, 3).astype(f32)[None], dtype=wp.mat33)
        out = wp.zeros(len(geoms), dtype=wp.vec3)
        wp.launch(run, dim=len(geoms), inputs=[pl, kind, geom, gx, gm], outputs=[out])
        got = out.numpy()
    assert np.max(np.abs(got - want)) < 1e-5, np.max(np.abs(got - want))


def test_device_replanning_after_drift():
    """max_replans: with a tight drift limit (3 cm) the Warp QP fails on drift without re-planning;
    with it, each drift moves the rest of the reference to the humanoid and the run goes on in one
    continuous simulation (no jump of the root between steps), here to the end of the clip. (At
    2 cm the walk drifts again in its last 25 steps, too soon after a re-plan for another one.)
    Without the path homing (QPGains.anchor_home), which keeps this walk within 3 cm."""
    hum, ref = _clip("walk", 2.0)
    crit = FailureCriteria(max_root_drift=0.03)
    qo = dataclasses.replace(QPOptions(), gains=QPGains(anchor_home=0.0))
    # deterministic: on CUDA two runs of one input otherwise part from step 3 (atomics order; an
    # H100 run of this test lost its drift at 1.28 s in one of three runs, docs/warp.md Determinism)
    kw = dict(method="qp", criteria=crit, device=DEV, qp_options=qo, deterministic=True)
    plain = track_batch_warp([hum.model], [ref], **kw)[0]
    assert not plain.success and plain.fail_reason.startswith("drift"), plain.fail_reason
    r = track_batch_warp([hum.model], [ref], max_replans=25, **kw)[0]
    assert r.info["replans"] >= 1, (r.success, r.fail_reason, r.frames_tracked, plain.frames_tracked, plain.fail_reason)
    assert r.success and r.frames_tracked > plain.frames_tracked, (r.fail_reason, r.frames_tracked, plain.frames_tracked)
    step = np.linalg.norm(np.diff(r.qpos[:, :3], axis=0), axis=1)
    assert step.max() < 0.02  # 2 ms steps of a walk: millimetres, never a re-anchoring jump
    assert r.residual_force_max == 0.0


def test_ddim_hook_projects_batch_with_the_warp_qp(mdm_joint_batch):
    """The DDIM hook with the Warp default (WarpMotionProjector(), method qp with the
    generated-motion gains QPGains.generated()): two HumanML3D joint clips (shared MDM outputs,
    first 0.8 s) in one Warp run, tensor in / tensor out, both tracked. Against
    physproj.project(method="qp", gains=QPGains.generated()) on the CPU: the same deviation from the
    input within 15 % (measured 96.3 vs 89.1 mm and 88.8 vs 91.1 mm), decoded positions within 40 mm
    mean of each other (measured 30.8 and 7.4 mm, max 145 mm: on these jittery samples the two QPs,
    which agree to 5 mm on a procedural walk, take visibly different but equally close paths; with
    the mocap gains 17.8 and 6.9 mm). Both ground the references with the root foot lock
    (``ground="root"``): with the default leg lock the CPU QP falls on the second sample at 0.74 s
    and the two QPs part ways on the first (106 mm mean), so there is nothing to compare."""
    import physproj
    from physproj.diffusion import JointPositionCodec, MotionTensorProjector
    from physproj.warp.motions import WarpMotionProjector

    x = mdm_joint_batch
    codec = JointPositionCodec()
    from physproj.projection import GENERATED_GROUND

    assert WarpMotionProjector().ground == GENERATED_GROUND  # generated motion's foot lock by default
    mp = WarpMotionProjector(device=DEV)
    assert mp.method == "qp"
    y = MotionTensorProjector(codec, mp)(x, 10)
    assert y.shape == x.shape and y.dtype == x.dtype
    assert mp.calls == 1 and mp.clips == 2 and mp.failures == 0, mp.reasons
    for m, o in zip(codec.decode(x), codec.decode(y)):
        cpu = physproj.project(m, method="qp", metrics=False, gains=QPGains.generated(), ground="root")  # the projector's preset
        assert cpu.success and cpu.motion.num_frames == o.num_frames
        e = np.linalg.norm(cpu.motion.positions - o.positions, axis=-1)
        assert e.mean() < 40e-3, (e.mean(), e.max())
        dev_w = 1e3 * np.linalg.norm(o.positions - m.positions, axis=-1).mean()
        assert abs(dev_w - cpu.deviation_mm) < 0.15 * cpu.deviation_mm, (dev_w, cpu.deviation_mm)
        assert dev_w > 5.0  # the projection moved it


def test_running_steps_reach_the_device_as_bit_30_of_the_support_bits():
    """``qp_tables``: bit RUN_BIT (30) of ``sup_bits`` is ``trackers.qp.running_steps`` of the
    schedule and the root's horizontal speed (the run forward gain's switch in ``_qp_setup``), and
    the contact bodies' bits below it are unchanged; a procedural run (3 m/s) runs, a walk not."""
    from physproj.trackers import contact_schedule, model_layout
    from physproj.trackers.qp import running_steps, travelling_steps
    from physproj.warp.qp import HOME_BIT, RUN_BIT, qp_tables

    for kind, runs in (("run", True), ("walk", False)):
        hum, ref = _clip(kind, 1.0)
        sched = contact_schedule(hum.model, ref)
        opts = QPOptions()
        lay = model_layout(hum.model)
        qt = qp_tables(hum.model, lay, ref, sched, opts)
        speed = np.linalg.norm(ref.qvel[:, list(lay.root_dofs[:2])], axis=1)
        want = running_steps(sched.steps, ref.dt, opts.gains.run_window, speed, opts.gains.run_speed)
        assert bool(want.any()) == runs
        np.testing.assert_array_equal((qt.sup_bits >> RUN_BIT) & 1, want.astype(np.int64))
        # bit 29: where the path homing acts (the root travels at >= home_speed): both clips, throughout
        home = travelling_steps(speed, ref.dt, opts.gains.run_window, opts.gains.home_speed)
        np.testing.assert_array_equal((qt.sup_bits >> HOME_BIT) & 1, home.astype(np.int64))
        assert home[len(home) // 4 : -len(home) // 4].all()
        body_bits = qt.sup_bits & ((1 << HOME_BIT) - 1)
        bit = 1 << np.arange(sched.steps.shape[1])
        assert np.all((body_bits & (bit.sum())) == body_bits)  # nothing between the bodies' bits and bit 29
        assert np.all(((body_bits[:, None] & bit) != 0) >= sched.steps)  # scheduled bodies are set


def test_warp_resets_cover_the_clip_and_match_the_first_run_before_the_reset():
    """project_motions_warp(max_resets=): under a fall test so strict (root 1 % below the
    reference's) that the Warp QP fails early, the failed clip is put back on its reference and
    tracked on in another batched run: every frame covered, the resets reported, no success; the
    simulation before the first reset is the plain run's, row for row."""
    from physproj.procedural import Artifacts, generate
    from physproj.projection import RESET_BACKUP_S
    from physproj.warp.motions import WarpMotionProjector, project_motions_warp

    m = generate("walk", duration=1.5, artifacts=Artifacts(skate=0.3, float=0.04), seed=1).motion
    crit = FailureCriteria(min_height_ratio=0.99, min_fall_drop=0.0)
    # deterministic: the row-for-row comparison of two runs needs it on CUDA (atomics reorder sums)
    plain = project_motions_warp([m], device=DEV, criteria=crit, deterministic=True)[0]
    assert not plain.success and plain.frames_tracked < m.num_frames and plain.resets == ()
    r = project_motions_warp([m], device=DEV, criteria=crit, max_resets=20, deterministic=True)[0]
    assert not r.success and 1 <= len(r.resets) <= 20 and list(r.resets) == sorted(r.resets)
    assert r.frames_tracked == m.num_frames and r.fail_reason.startswith("reset to the reference")
    assert r.motion.meta["projection"]["resets"] == list(r.resets)
    # the first piece is kept up to RESET_BACKUP_S before its failure (all of it when it failed sooner)
    fs = int(plain.track.fail_step)
    cut = fs - int(round(RESET_BACKUP_S / plain.track.dt))
    cut = cut if cut >= crit.check_every else fs
    np.testing.assert_array_equal(r.track.qpos[:cut], plain.track.qpos[:cut])
    assert np.abs(r.track.qpos[cut] - plain.track.qpos[cut]).max() > 1e-4  # the reset
    assert r.track.residual_force_max == 0.0
    # the DDIM hook's projector (generated-motion gains): the clip covered through resets is no failure
    wp_ = WarpMotionProjector(device=DEV, options={"criteria": crit}, max_resets=20)
    out = wp_([m])[0]
    assert wp_.failures == 0 and wp_.reset_clips == 1 and wp_.resets >= 1
    assert out.num_frames == m.num_frames


def test_project_and_project_batch_reset_on_the_warp_backend():
    """``project(backend="warp", max_resets=)`` and ``project_batch`` on the Warp backend reset as the
    CPU path does: the clip that falls under a strict fall test covers every frame through resets,
    is no success, reports its reset frames; in a batch the clip that does not fall is untouched."""
    import physproj
    from physproj.procedural import Artifacts, generate

    fall = generate("walk", duration=1.5, artifacts=Artifacts(skate=0.3, float=0.04), seed=1).motion
    crit = FailureCriteria(min_height_ratio=0.99, min_fall_drop=0.0)
    r = physproj.project(fall, backend="warp", device=DEV, criteria=crit, metrics=False, max_resets=20)
    assert not r.success and r.resets and r.motion.num_frames == fall.num_frames
    assert r.fail_reason.startswith("reset to the reference") and r.frames_tracked < fall.num_frames
    stand = generate("stand", duration=1.0).motion
    a, b = physproj.project_batch([stand, fall], backend="warp", device=DEV, metrics=False, max_resets=20,
                                  criteria=FailureCriteria(min_height_ratio=0.99, min_fall_drop=0.0))
    assert a.success and a.resets == ()
    assert not b.success and b.resets and b.motion.num_frames == fall.num_frames
