"""Balance feedback of the residual-free PD tracker (trackers/pd.py, ``balance > 0``).

* the stance-leg map realizes the root wrench: with the stance foot held still, the power of the
  joint torques equals the power of the wrench (F, T) on the root for any motion (virtual work);
* the swing-foot term turns the swing hip so that the foot moves towards ``e``;
* on the 10 s procedural walk, residual-free PD falls at 1.36 s; with balance it lasts at least
  1.5 x longer (measured 2.70 s); the stand clip still tracks to the end within 5 mm.
"""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from physproj.humanoid import build_humanoid
from physproj.procedural import generate
from physproj.trackers import Reference, track_pd
from physproj.trackers.base import model_layout
from physproj.trackers.contacts import contact_schedule
from physproj.trackers.pd import balance_tables, balance_torque


def _clip(kind: str, dur: float):
    mo = generate(kind, duration=dur).motion
    hum = build_humanoid(mo.skeleton, reference=mo)
    ref = Reference.from_qpos(hum.model, hum.qpos_from_motion(mo), mo.fps, duration=mo.num_frames / mo.fps)
    return hum, ref


@pytest.fixture(scope="module")
def walk():
    return _clip("walk", 10.0)


def _single_stance_step(tables, bit):
    return int(np.nonzero(tables.sched_bits == bit)[0][0])


def test_stance_map_is_the_root_wrench(walk):
    """Virtual work: leg-joint velocities that keep the stance foot still while the root moves
    with (v, w); the balance torques deliver F.v + T.w_world to the root."""
    hum, ref = walk
    m = hum.model
    lay = model_layout(m)
    sched = contact_schedule(m, ref, None)
    tab = balance_tables(m, lay, sched, ref.qpos[0])
    rng = np.random.default_rng(1)
    for c, foot in enumerate(sched.body_ids):
        i = _single_stance_step(tab, 1 << c)
        d = mujoco.MjData(m)
        d.qpos[:] = ref.qpos[i]
        mujoco.mj_forward(m, d)
        F, T = rng.normal(0, 100, 3), rng.normal(0, 30, 3)
        tau = balance_torque(m, lay, d, tab, np.zeros(m.nv), i, F, T, np.zeros(3))
        on = np.nonzero(tau)[0]
        assert set(on) == set(np.nonzero(tab.bits & (1 << c))[0])  # only the stance chain
        jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        mujoco.mj_jacBody(m, d, jp, jr, int(foot))
        J = np.vstack([jp, jr])
        qd = np.zeros(m.nv)
        qd[:6] = rng.normal(size=6)
        qd[on] = -np.linalg.lstsq(J[:, on], J[:, :6] @ qd[:6], rcond=None)[0]
        assert np.abs(J @ qd).max() < 1e-9  # the foot is still
        w_world = d.xmat[lay.root_body].reshape(3, 3) @ qd[3:6]
        want = tab.weight[i] * (F @ qd[:3] + T @ w_world)
        assert abs(tau @ qd - want) < 1e-9 * max(1.0, abs(want))
        assert abs(want) > 1.0


def test_swing_term_moves_the_foot_towards_e(walk):
    """Hip torque of the swing leg, as a target offset Kp^-1 tau, moves the swing foot by ~e."""
    hum, ref = walk
    m = hum.model
    lay = model_layout(m)
    sched = contact_schedule(m, ref, None)
    tab = balance_tables(m, lay, sched, ref.qpos[0])
    i = _single_stance_step(tab, 1)  # body 0 down, body 1 swinging
    d = mujoco.MjData(m)
    d.qpos[:] = ref.qpos[i]
    mujoco.mj_forward(m, d)
    kp = np.full(m.nv, 50.0)
    for e in (np.array([0.03, 0.0, 0.0]), np.array([0.0, -0.02, 0.0])):
        tau = balance_torque(m, lay, d, tab, kp, i, np.zeros(3), np.zeros(3), e)
        hip = np.nonzero(tau)[0]
        assert set(hip) == set(np.nonzero(tab.hip_inv_len * ((tab.bits & 2) != 0))[0])
        q = ref.qpos[i].copy()
        dq = np.zeros(m.nv)
        dq[hip] = tau[hip] / kp[hip]
        mujoco.mj_integratePos(m, q, dq, 1.0)
        d2 = mujoco.MjData(m)
        d2.qpos[:] = q
        mujoco.mj_kinematics(m, d2)
        moved = d2.xpos[sched.body_ids[1]] - d.xpos[sched.body_ids[1]]
        assert np.linalg.norm(moved[:2] - e[:2]) < 0.25 * np.linalg.norm(e)


def test_balance_delays_the_fall_and_keeps_standing(walk):
    hum, ref = walk
    off = track_pd(hum.model, ref)
    on = track_pd(hum.model, ref, balance=1.0)
    assert not off.success and off.fail_step < 800
    assert on.fail_step is None or on.fail_step >= 1.5 * off.fail_step, (off.fail_step, on.fail_step)
    hs, rs = _clip("stand", 3.0)
    st = track_pd(hs.model, rs, balance=1.0)
    assert st.success and st.worst_deviation < 5e-3
    assert off.residual_force_max == on.residual_force_max == 0.0  # the root is never actuated
