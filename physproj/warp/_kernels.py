"""Device kernels of the Warp tracking backend, written the MuJoCo Warp way.

Every kernel is private (``_name``), takes the world index first from ``wp.tid()`` and groups
its arguments as ``# Model:`` (fields of ``mujoco_warp.Model``), ``# Data in:`` (fields of
``mujoco_warp.Data`` read), ``# In:`` (the tracker's own tables), ``# Data out:`` and ``# Out:``.
Floats are Warp's ``float`` (float32, MuJoCo Warp's precision).

Tables indexed by *row* hold per-clip data (the reference, gains, monitor thresholds); worlds
that track the same clip share a row (``ref_row (nworld,)``). Shapes::

    ref_qpos (nrow, Tmax, nq), ref_qvel (nrow, Tmax, nv), ref_ff (nrow, Tmax, nv)
    kp, kd (nrow, nv)                       act_coef (nrow, nu) vec3
    ctrl_lo, ctrl_hi, force_per_ctrl (nrow, nu)
    ref_xpos (nrow, K, nbody) vec3          (reference body origins at the check steps)
    ref_rel (nrow, K, nbody) vec3           (root-relative, in the reference root's heading frame)
    sched_bits (nrow, Tmax) int             (bit k: schedule body k on the floor at the step)
    body_col, body_ok, agg_col (nrow, nbody) int
    park_qpos (nrow, nq)

Per-world state: ``step (nworld,)`` (the world's simulation step; advanced by :func:`_post`),
``nstep (nworld,)`` (its clip's steps), ``done (nworld,)`` (finished or stopped: the world is
parked and no longer records), ``fail_code / fail_step / fail_val`` (first failure),
``stop_code / stop_step / stop_val`` (the failure that stopped the world, if one did).

One simulation step of the batch is::

    mujoco_warp.step1          kinematics, collision, constraints of state i
    _record_state              rows i of qpos / qvel (worlds still running)
    _contact_check             forbidden floor contacts of state i (check steps only)
    _monitor                   failure criteria of state i; root residual wrench (or balance wrench)
    _pd_control                ctrl = clip(P (ff + Kp dq + Kd dv [+ balance])) per actuator
    mujoco_warp.step2          actuation, constraint solve, implicitfast integration
    _post                      contact forces of step i; park done worlds; step += 1
"""

from __future__ import annotations

import warp as wp

# mujoco.mjtJoint values (MuJoCo Warp uses the same numbering)
JNT_FREE = wp.constant(0)
JNT_BALL = wp.constant(1)
JNT_SLIDE = wp.constant(2)
JNT_HINGE = wp.constant(3)

# failure codes (host formats the messages, see batch._reason)
FAIL_NONE = wp.constant(0)
FAIL_NONFINITE = wp.constant(1)
FAIL_QVEL = wp.constant(2)
FAIL_FALL = wp.constant(3)
FAIL_DRIFT = wp.constant(4)
FAIL_POSE = wp.constant(5)
FAIL_CONTACT = wp.constant(6)
FAIL_OVERFLOW = wp.constant(7)

#: "no forbidden contact" marker of ``bad_body`` (atomic_min keeps the lowest offending body id)
NO_BODY = 1 << 30
_NO_BODY = wp.constant(NO_BODY)
#: floor contacts closer than this count as touching (FailureMonitor's 1 mm)
_TOUCH_DIST = wp.constant(1.0e-3)
#: how far above its reference pose a done world is parked (no contacts, cheap, cannot diverge)
PARK_HEIGHT = 10.0


@wp.func
def _quat_mul(a: wp.vec4, b: wp.vec4) -> wp.vec4:
    """Hamilton product of wxyz quaternions stored as ``vec4`` (w first, as in qpos)."""
    return wp.vec4(
        a[0] * b[0] - a[1] * b[1] - a[2] * b[2] - a[3] * b[3],
        a[0] * b[1] + a[1] * b[0] + a[2] * b[3] - a[3] * b[2],
        a[0] * b[2] - a[1] * b[3] + a[2] * b[0] + a[3] * b[1],
        a[0] * b[3] + a[1] * b[2] - a[2] * b[1] + a[3] * b[0],
    )


@wp.func
def _quat_err(qa: wp.vec4, qb: wp.vec4) -> wp.vec3:
    """``mju_subQuat(qa, qb)``: the rotation vector ``r`` with ``qb * quat(r) = qa`` (local frame of
    ``qb``), the ball/free-joint rows of ``mj_differentiatePos(qb -> qa)`` for ``dt = 1``."""
    d = _quat_mul(wp.vec4(qb[0], -qb[1], -qb[2], -qb[3]), qa)
    axis = wp.vec3(d[1], d[2], d[3])
    s = wp.length(axis)
    if s == 0.0:
        return wp.vec3(0.0)
    ang = 2.0 * wp.atan2(s, d[0])
    # more than half a turn: the short way round is the other direction (as mju_quat2Vel)
    if ang > wp.pi:
        ang -= 2.0 * wp.pi
    return axis * (ang / s)


@wp.func
def _xf_vec(xf: wp.vec4, v: wp.vec3) -> wp.vec3:
    """Re-anchoring transform ``xf = (yaw, tx, ty, count)`` of a world-frame vector: turned about z."""
    c = wp.cos(xf[0])
    s = wp.sin(xf[0])
    return wp.vec3(c * v[0] - s * v[1], s * v[0] + c * v[1], v[2])


@wp.func
def _xf_point(xf: wp.vec4, p: wp.vec3) -> wp.vec3:
    """Re-anchoring transform of a world point: turned about z, then moved by ``(tx, ty)``."""
    r = _xf_vec(xf, p)
    return wp.vec3(r[0] + xf[1], r[1] + xf[2], r[2])


@wp.func
def _xf_quat(xf: wp.vec4, q: wp.vec4) -> wp.vec4:
    """Re-anchoring transform of a world orientation (wxyz): the yaw applied on the left."""
    h = 0.5 * xf[0]
    return _quat_mul(wp.vec4(wp.cos(h), 0.0, 0.0, wp.sin(h)), q)


@wp.func
def _qpos_quat(qpos: wp.array2d(dtype=float), worldid: int, adr: int) -> wp.vec4:
    return wp.vec4(qpos[worldid, adr], qpos[worldid, adr + 1], qpos[worldid, adr + 2], qpos[worldid, adr + 3])


@wp.func
def _ref_quat(ref_qpos: wp.array3d(dtype=float), row: int, t: int, adr: int) -> wp.vec4:
    return wp.vec4(
        ref_qpos[row, t, adr], ref_qpos[row, t, adr + 1], ref_qpos[row, t, adr + 2], ref_qpos[row, t, adr + 3]
    )


@wp.func
def _balance(
    worldid: int,
    row: int,
    t: int,
    dof: int,
    jnt: int,
    root_qposadr: int,
    qpos: wp.array2d(dtype=float),
    xanchor: wp.array2d(dtype=wp.vec3),
    cdof: wp.array2d(dtype=wp.spatial_vector),
    kp: wp.array2d(dtype=float),
    sched_bits: wp.array2d(dtype=int),
    bal_bits: wp.array2d(dtype=int),
    bal_hip: wp.array2d(dtype=float),
    bal_w: wp.array2d(dtype=float),
    bal_wrench: wp.array2d(dtype=wp.vec3),
) -> float:
    """Balance torque on ``dof`` (track_pd's module docstring): the stance-leg share of the root
    wrench ``-w cdof_rot . ((x_r - a) x F + T)`` on stance chains, the swing-foot placement
    ``Kp L^-1 cdof_rot . (e x z)`` on the hips of chains in the air."""
    sb = sched_bits[row, t]
    if sb == 0:
        return 0.0
    bits = bal_bits[row, dof]
    if bits == 0:
        return 0.0
    ax = wp.spatial_top(cdof[worldid, dof])
    out = float(0.0)
    if (bits & sb) != 0:
        xr = wp.vec3(qpos[worldid, root_qposadr], qpos[worldid, root_qposadr + 1], qpos[worldid, root_qposadr + 2])
        mom = wp.cross(xr - xanchor[worldid, jnt], bal_wrench[worldid, 0]) + bal_wrench[worldid, 1]
        out -= bal_w[row, t] * wp.dot(ax, mom)
    hk = bal_hip[row, dof]
    if hk > 0.0 and (bits & ~sb) != 0:
        e = bal_wrench[worldid, 2]
        out += kp[row, dof] * hk * (ax[0] * e[1] - ax[1] * e[0])
    return out


@wp.kernel
def _record_state(
    # Data in:
    qpos_in: wp.array2d(dtype=float),
    qvel_in: wp.array2d(dtype=float),
    # In:
    step_in: wp.array(dtype=int),
    nstep_in: wp.array(dtype=int),
    done_in: wp.array(dtype=int),
    # Out:
    rec_qpos_out: wp.array3d(dtype=float),
    rec_qvel_out: wp.array3d(dtype=float),
    nrows_out: wp.array(dtype=int),
):
    worldid, i = wp.tid()
    step = step_in[worldid]
    if done_in[worldid] != 0 or step >= nstep_in[worldid]:
        return
    if i < qpos_in.shape[1]:
        rec_qpos_out[worldid, step, i] = qpos_in[worldid, i]
    if i < qvel_in.shape[1]:
        rec_qvel_out[worldid, step, i] = qvel_in[worldid, i]
    if i == 0:
        nrows_out[worldid] = step + 1


@wp.func
def _floor_touch_body(
    conid: int,
    geom_bodyid: wp.array(dtype=int),
    body_weldid: wp.array(dtype=int),
    contact_dist_in: wp.array(dtype=float),
    contact_geom_in: wp.array(dtype=wp.vec2i),
) -> int:
    """The body that contact ``conid`` has touching the floor (dist < 1 mm, one side static), or -1
    (no touch, body-body or floor-floor)."""
    if contact_dist_in[conid] >= _TOUCH_DIST:
        return -1
    g = contact_geom_in[conid]
    if g[0] < 0 or g[1] < 0:
        return -1
    b0 = geom_bodyid[g[0]]
    b1 = geom_bodyid[g[1]]
    floor0 = body_weldid[b0] == 0
    floor1 = body_weldid[b1] == 0
    if floor0 == floor1:
        return -1
    if floor0:
        return b1
    return b0


@wp.kernel
def _contact_check(
    # Model:
    geom_bodyid: wp.array(dtype=int),
    body_weldid: wp.array(dtype=int),
    # Data in:
    naconmax_in: int,
    nacon_in: wp.array(dtype=int),
    contact_dist_in: wp.array(dtype=float),
    contact_geom_in: wp.array(dtype=wp.vec2i),
    contact_worldid_in: wp.array(dtype=int),
    # In:
    step_in: wp.array(dtype=int),
    nstep_in: wp.array(dtype=int),
    done_in: wp.array(dtype=int),
    ref_row_in: wp.array(dtype=int),
    sched_bits_in: wp.array2d(dtype=int),
    body_col_in: wp.array2d(dtype=int),
    body_ok_in: wp.array2d(dtype=int),
    check_every: int,
    # Out:
    bad_body_out: wp.array(dtype=int),
):
    """Rule 5 of :class:`~physproj.trackers.FailureMonitor`: a body the schedule does not allow on
    the floor touches it (dist < 1 mm). One thread per contact; the world's lowest offending body
    id wins (atomic_min), so the result does not depend on the contact order."""
    conid = wp.tid()
    if conid >= wp.min(nacon_in[0], naconmax_in):
        return
    worldid = contact_worldid_in[conid]
    step = step_in[worldid]
    if done_in[worldid] != 0 or step >= nstep_in[worldid] or step % check_every != 0:
        return
    other = _floor_touch_body(conid, geom_bodyid, body_weldid, contact_dist_in, contact_geom_in)
    if other < 0:
        return  # no touch, body-body or floor-floor: not this rule's business
    row = ref_row_in[worldid]
    ok = body_ok_in[row, other]
    col = body_col_in[row, other]
    if col >= 0:
        if (sched_bits_in[row, step] >> col) & 1 != 0:
            ok = 1
    if ok == 0:
        wp.atomic_min(bad_body_out, worldid, other)


@wp.kernel
def _monitor(
    # Model:
    root_body: int,
    root_qposadr: int,
    root_dofadr: int,
    # Data in:
    qpos_in: wp.array2d(dtype=float),
    qvel_in: wp.array2d(dtype=float),
    xpos_in: wp.array2d(dtype=wp.vec3),
    xmat_in: wp.array2d(dtype=wp.mat33),
    overflow_in: wp.array(dtype=int),
    # In:
    step_in: wp.array(dtype=int),
    nstep_in: wp.array(dtype=int),
    ref_row_in: wp.array(dtype=int),
    ref_qpos_in: wp.array3d(dtype=float),
    ref_qvel_in: wp.array3d(dtype=float),
    ref_ff_in: wp.array3d(dtype=float),
    ref_xpos_in: wp.array3d(dtype=wp.vec3),
    ref_rel_in: wp.array3d(dtype=wp.vec3),
    heading_axis_in: wp.array(dtype=int),
    kp_in: wp.array2d(dtype=float),
    kd_in: wp.array2d(dtype=float),
    check_every: int,
    min_height_ratio: float,
    min_fall_drop: float,
    max_root_drift: float,
    max_pose_error: float,
    max_qvel: float,
    overflow_mask: int,
    stop_on_failure: int,
    residual: int,
    balance: int,
    bal_cd: float,
    bal_cv: float,
    max_replans: int,
    replan_min_steps: int,
    replan_height_ratio: float,
    # Data out:
    qfrc_applied_out: wp.array2d(dtype=float),
    # Out:
    done_out: wp.array(dtype=int),
    fail_code_out: wp.array(dtype=int),
    fail_step_out: wp.array(dtype=int),
    fail_val_out: wp.array(dtype=wp.vec2),
    worst_out: wp.array(dtype=float),
    bad_body_out: wp.array(dtype=int),
    resmax_out: wp.array(dtype=wp.vec2),
    stop_code_out: wp.array(dtype=int),
    stop_step_out: wp.array(dtype=int),
    stop_val_out: wp.array(dtype=wp.vec2),
    bal_wrench_out: wp.array2d(dtype=wp.vec3),
    shift_out: wp.array(dtype=wp.vec4),
    last_shift_out: wp.array(dtype=int),
    anchor_out: wp.array(dtype=wp.vec3),
):
    """Failure criteria of state ``step`` (after ``step1``, so ``xpos`` is fresh), in
    FailureMonitor's order. A non-finite state and MuJoCo Warp capacity overflow are checked every
    step, the rest (``|qvel| > max_qvel``, fall, drift, pose, contact) every ``check_every`` steps
    like the CPU monitor.
    A world that diverged, overflowed or (with ``stop_on_failure``) failed is marked done.

    Root wrench: ``residual``: ff root rows + root PD, applied on the free joint; ``balance`` (pd
    only): the root PD (balance gains in the root rows of ``kp``/``kd``, ff root rows zero) is
    stored instead, as ``bal_wrench[w] = (F world, T world, e)`` with ``e`` the swing-foot
    placement vector ``bal_cd (x - x_ref) + bal_cv (v - v_ref)`` (horizontal) for :func:`_pd_control`
    (track_pd's balance feedback)."""
    worldid = wp.tid()
    bad = bad_body_out[worldid]
    bad_body_out[worldid] = _NO_BODY
    if done_out[worldid] != 0:
        return
    step = step_in[worldid]
    if step >= nstep_in[worldid]:
        done_out[worldid] = 1  # the clip ended: this world stops counting
        for j in range(6):
            qfrc_applied_out[worldid, root_dofadr + j] = 0.0
        return
    row = ref_row_in[worldid]
    code = int(FAIL_NONE)
    val = wp.vec2(0.0)
    # ---- divergence
    vmax = float(0.0)
    finite = int(1)
    for i in range(qpos_in.shape[1]):
        if not wp.isfinite(qpos_in[worldid, i]):
            finite = 0
    for i in range(qvel_in.shape[1]):
        v = qvel_in[worldid, i]
        if not wp.isfinite(v):
            finite = 0
        else:
            vmax = wp.max(vmax, wp.abs(v))
    check = step % check_every == 0
    if finite == 0:
        code = FAIL_NONFINITE  # every step: a non-finite world is parked at once
    elif check and vmax > max_qvel:
        code = FAIL_QVEL  # at the check steps, as the CPU monitor (a brief spike between them passes)
        val = wp.vec2(vmax, 0.0)
    ovf = overflow_in[worldid] & overflow_mask
    if code == FAIL_NONE and ovf != 0:
        code = FAIL_OVERFLOW
        val = wp.vec2(float(ovf), 0.0)
    # ---- posture, placement, contacts (check steps)
    if code == FAIL_NONE and check:
        kc = wp.min(step // check_every, ref_xpos_in.shape[1] - 1)
        nbody = xpos_in.shape[1]
        root = xpos_in[worldid, root_body]
        xf = shift_out[worldid]  # re-anchoring: the reference turned and moved on the floor
        ref_root = _xf_point(xf, ref_xpos_in[row, kc, root_body])
        # heading frame of the root (rotation about z by the yaw of its most horizontal axis,
        # FailureMonitor.axis): the pose error compares root-relative body positions in each
        # pose's own heading frame
        rm = xmat_in[worldid, root_body]
        ha = heading_axis_in[row]
        yaw = wp.atan2(rm[1, ha], rm[0, ha])
        cy = wp.cos(yaw)
        sy = wp.sin(yaw)
        dev = float(0.0)
        pose = float(0.0)
        for b in range(1, nbody):
            x = xpos_in[worldid, b]
            dev = wp.max(dev, wp.length(x - _xf_point(xf, ref_xpos_in[row, kc, b])))
            xr = x - root
            vh = wp.vec3(cy * xr[0] + sy * xr[1], -sy * xr[0] + cy * xr[1], xr[2])
            pose += wp.length(vh - ref_rel_in[row, kc, b])
        if nbody > 1:
            pose = pose / float(nbody - 1)
        worst_out[worldid] = wp.max(worst_out[worldid], dev)
        drift = wp.length(root - ref_root)
        if root[2] < min_height_ratio * ref_root[2] and ref_root[2] - root[2] > min_fall_drop:
            code = FAIL_FALL
            val = wp.vec2(root[2], ref_root[2])
        elif drift > max_root_drift or pose > max_pose_error:
            # re-plan (project's re-planning, on the device): an upright humanoid that has drifted
            # or lost the reference's posture gets the rest of its reference turned about the
            # vertical to its heading and moved on the floor to where it is (track_with_replanning's
            # _reanchored), and goes on; a posture that stays off fails at a later check (< 25 steps)
            if (
                int(xf[3]) < max_replans
                and step - last_shift_out[worldid] >= replan_min_steps
                and root[2] >= replan_height_ratio * ref_root[2]
            ):
                tq0 = wp.min(step, nstep_in[worldid] - 1)
                qr0 = _ref_quat(ref_qpos_in, row, tq0, root_qposadr + 3)
                Rr = wp.quat_to_matrix(wp.quat(qr0[1], qr0[2], qr0[3], qr0[0]))
                yaw_ref = wp.atan2(Rr[1, ha], Rr[0, ha]) + xf[0]
                dyaw = wp.atan2(rm[1, ha], rm[0, ha]) - yaw_ref
                dyaw = wp.atan2(wp.sin(dyaw), wp.cos(dyaw))
                # T'(p) = Rz(dyaw) (T(p) - pivot) + root, pivot = T(reference root now)
                tn = _xf_vec(wp.vec4(dyaw, 0.0, 0.0, 0.0), wp.vec3(xf[1] - ref_root[0], xf[2] - ref_root[1], 0.0))
                shift_out[worldid] = wp.vec4(xf[0] + dyaw, tn[0] + root[0], tn[1] + root[1], xf[3] + 1.0)
                last_shift_out[worldid] = step
                anchor_out[worldid] = wp.vec3(0.0)  # the controller starts anew on the new reference
            elif drift > max_root_drift:
                code = FAIL_DRIFT
                val = wp.vec2(drift, 0.0)
            else:
                code = FAIL_POSE
                val = wp.vec2(pose, 0.0)
        elif bad != _NO_BODY:
            code = FAIL_CONTACT
            val = wp.vec2(float(bad), 0.0)
    if code != FAIL_NONE:
        if fail_code_out[worldid] == FAIL_NONE:
            fail_code_out[worldid] = code
            fail_step_out[worldid] = step
            fail_val_out[worldid] = val
        # a diverged or overflowed world cannot go on; the others only when asked to stop
        if stop_on_failure != 0 or code == FAIL_NONFINITE or code == FAIL_QVEL or code == FAIL_OVERFLOW:
            done_out[worldid] = 1
            stop_code_out[worldid] = code  # why the world stopped (may differ from its first failure)
            stop_step_out[worldid] = step
            stop_val_out[worldid] = val
            for j in range(6):
                qfrc_applied_out[worldid, root_dofadr + j] = 0.0
            return
    # ---- root residual wrench (pd+residual): ff root rows + root PD, on the free joint
    if residual != 0 or balance != 0:
        t = wp.min(step, nstep_in[worldid] - 1)
        a = root_qposadr
        dv = root_dofadr
        xfr = shift_out[worldid]
        p_ref = _xf_point(xfr, wp.vec3(ref_qpos_in[row, t, a], ref_qpos_in[row, t, a + 1], ref_qpos_in[row, t, a + 2]))
        v_ref = _xf_vec(xfr, wp.vec3(ref_qvel_in[row, t, dv], ref_qvel_in[row, t, dv + 1], ref_qvel_in[row, t, dv + 2]))
        ff_lin = _xf_vec(xfr, wp.vec3(ref_ff_in[row, t, dv], ref_ff_in[row, t, dv + 1], ref_ff_in[row, t, dv + 2]))
        e_lin = wp.vec3(
            p_ref[0] - qpos_in[worldid, a], p_ref[1] - qpos_in[worldid, a + 1], p_ref[2] - qpos_in[worldid, a + 2]
        )
        e_ang = _quat_err(_xf_quat(xfr, _ref_quat(ref_qpos_in, row, t, a + 3)), _qpos_quat(qpos_in, worldid, a + 3))
        f = wp.vec3(0.0)
        tq = wp.vec3(0.0)
        for k in range(3):
            d0 = dv + k
            d1 = dv + 3 + k
            dv0 = v_ref[k] - qvel_in[worldid, d0]
            dv1 = ref_qvel_in[row, t, d1] - qvel_in[worldid, d1]
            f[k] = ff_lin[k] + kp_in[row, d0] * e_lin[k] + kd_in[row, d0] * dv0
            tq[k] = ref_ff_in[row, t, d1] + kp_in[row, d1] * e_ang[k] + kd_in[row, d1] * dv1
            if residual != 0:
                qfrc_applied_out[worldid, d0] = f[k]
                qfrc_applied_out[worldid, d1] = tq[k]
        if residual != 0:
            m = resmax_out[worldid]
            resmax_out[worldid] = wp.vec2(wp.max(m[0], wp.length(f)), wp.max(m[1], wp.length(tq)))
        else:
            qr = _qpos_quat(qpos_in, worldid, a + 3)
            tw = wp.quat_rotate(wp.quat(qr[1], qr[2], qr[3], qr[0]), tq)  # root-local -> world
            ex = -bal_cd * e_lin[0] + bal_cv * (qvel_in[worldid, dv] - v_ref[0])
            ey = -bal_cd * e_lin[1] + bal_cv * (qvel_in[worldid, dv + 1] - v_ref[1])
            bal_wrench_out[worldid, 0] = f
            bal_wrench_out[worldid, 1] = tw
            bal_wrench_out[worldid, 2] = wp.vec3(ex, ey, 0.0)


@wp.kernel
def _pd_control(
    # Model:
    jnt_type: wp.array(dtype=int),
    jnt_qposadr: wp.array(dtype=int),
    jnt_dofadr: wp.array(dtype=int),
    actuator_trnid: wp.array(dtype=wp.vec2i),
    # Data in:
    qpos_in: wp.array2d(dtype=float),
    qvel_in: wp.array2d(dtype=float),
    # In:
    step_in: wp.array(dtype=int),
    nstep_in: wp.array(dtype=int),
    done_in: wp.array(dtype=int),
    ref_row_in: wp.array(dtype=int),
    ref_qpos_in: wp.array3d(dtype=float),
    ref_qvel_in: wp.array3d(dtype=float),
    ref_ff_in: wp.array3d(dtype=float),
    kp_in: wp.array2d(dtype=float),
    kd_in: wp.array2d(dtype=float),
    act_coef_in: wp.array2d(dtype=wp.vec3),
    ctrl_lo_in: wp.array2d(dtype=float),
    ctrl_hi_in: wp.array2d(dtype=float),
    force_per_ctrl_in: wp.array2d(dtype=float),
    balance: int,
    root_qposadr: int,
    xanchor_in: wp.array2d(dtype=wp.vec3),
    cdof_in: wp.array2d(dtype=wp.spatial_vector),
    sched_bits_in: wp.array2d(dtype=int),
    bal_bits_in: wp.array2d(dtype=int),
    bal_hip_in: wp.array2d(dtype=float),
    bal_w_in: wp.array2d(dtype=float),
    bal_wrench_in: wp.array2d(dtype=wp.vec3),
    # Data out:
    ctrl_out: wp.array2d(dtype=float),
    # Out:
    rec_force_out: wp.array3d(dtype=float),
):
    """PD + feed-forward of :func:`~physproj.trackers.track_pd`, one thread per actuator::

        tau = ff[t] + Kp * dq + Kd * (qvel_ref[t] - qvel)   on the actuator's joint dofs
        dq  = mj_differentiatePos(qpos -> qpos_ref[t])     (quaternion error for ball joints)
        ctrl = clip(act_coef . tau, ctrl_lo, ctrl_hi)

    ``act_coef`` is the actuator's row of ``pinv(moment^T) / gain`` restricted to its joint's
    dofs (joint transmissions only touch their own joint). The free joint has no actuator, so the
    root is never driven here. Done worlds get ``ctrl = 0``.

    ``balance``: track_pd's balance feedback is added to ``tau`` of each dof (:func:`_balance`)."""
    worldid, actid = wp.tid()
    if done_in[worldid] != 0:
        ctrl_out[worldid, actid] = 0.0
        return
    step = step_in[worldid]
    t = wp.min(step, nstep_in[worldid] - 1)  # past its end a clip holds its last frame
    row = ref_row_in[worldid]
    jnt = actuator_trnid[actid][0]
    jt = jnt_type[jnt]
    qa = jnt_qposadr[jnt]
    da = jnt_dofadr[jnt]
    coef = act_coef_in[row, actid]
    force = float(0.0)
    if jt == JNT_BALL:
        dq = _quat_err(_ref_quat(ref_qpos_in, row, t, qa), _qpos_quat(qpos_in, worldid, qa))
        for k in range(3):
            d = da + k
            dv = ref_qvel_in[row, t, d] - qvel_in[worldid, d]
            tau = ref_ff_in[row, t, d] + kp_in[row, d] * dq[k] + kd_in[row, d] * dv
            if balance != 0:
                tau += _balance(
                    worldid, row, t, d, jnt, root_qposadr, qpos_in, xanchor_in, cdof_in, kp_in, sched_bits_in,
                    bal_bits_in, bal_hip_in, bal_w_in, bal_wrench_in,
                )
            force += coef[k] * tau
    elif jt == JNT_HINGE or jt == JNT_SLIDE:
        dq0 = ref_qpos_in[row, t, qa] - qpos_in[worldid, qa]
        dv0 = ref_qvel_in[row, t, da] - qvel_in[worldid, da]
        tau0 = ref_ff_in[row, t, da] + kp_in[row, da] * dq0 + kd_in[row, da] * dv0
        if balance != 0:
            tau0 += _balance(
                worldid, row, t, da, jnt, root_qposadr, qpos_in, xanchor_in, cdof_in, kp_in, sched_bits_in,
                bal_bits_in, bal_hip_in, bal_w_in, bal_wrench_in,
            )
        force = coef[0] * tau0
    ctrl = wp.clamp(force, ctrl_lo_in[row, actid], ctrl_hi_in[row, actid])
    ctrl_out[worldid, actid] = ctrl
    if step < nstep_in[worldid]:
        rec_force_out[worldid, step, actid] = ctrl * force_per_ctrl_in[row, actid]


@wp.kernel
def _post(
    # Data in:
    cfrc_ext_in: wp.array2d(dtype=wp.spatial_vector),
    # In:
    ref_row_in: wp.array(dtype=int),
    nstep_in: wp.array(dtype=int),
    done_in: wp.array(dtype=int),
    agg_col_in: wp.array2d(dtype=int),
    park_qpos_in: wp.array2d(dtype=float),
    record_contacts: int,
    # Data out:
    qpos_out: wp.array2d(dtype=float),
    qvel_out: wp.array2d(dtype=float),
    qacc_warmstart_out: wp.array2d(dtype=float),
    qfrc_applied_out: wp.array2d(dtype=float),
    # Out:
    step_out: wp.array(dtype=int),
    rec_cforce_out: wp.array3d(dtype=wp.vec3),
):
    """After ``step2``: the world-frame contact force on each schedule group (sum of the linear
    part of ``cfrc_ext`` over the group's bodies, static bodies left out), as the CPU tracker's
    ``store_contacts``; park done worlds above the floor at rest (no contacts, nothing to diverge,
    and a diverged world cannot flood the shared contact pool); advance the world's step."""
    worldid = wp.tid()
    step = step_out[worldid]
    row = ref_row_in[worldid]
    if done_in[worldid] == 0:
        if record_contacts != 0 and step < nstep_in[worldid]:
            ncol = rec_cforce_out.shape[2]
            for c in range(ncol):
                f = wp.vec3(0.0)
                for b in range(cfrc_ext_in.shape[1]):
                    if agg_col_in[row, b] == c:
                        s = cfrc_ext_in[worldid, b]
                        f += wp.vec3(s[3], s[4], s[5])
                rec_cforce_out[worldid, step, c] = f
    else:
        for i in range(qpos_out.shape[1]):
            qpos_out[worldid, i] = park_qpos_in[row, i]
        for i in range(qvel_out.shape[1]):
            qvel_out[worldid, i] = 0.0
            qacc_warmstart_out[worldid, i] = 0.0
            qfrc_applied_out[worldid, i] = 0.0
    step_out[worldid] = step + 1
