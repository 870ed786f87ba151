"""Device kernel of the Warp backend's whole-body QP (``method="qp"``), one thread per world.

The reduced form of :mod:`physproj.trackers.qp` (the CPU default) that a GPU thread can solve in
a fixed number of operations. Every ``ctrl_every`` steps, per world, over

    x = [qacc (nv), beta (4 P)]        beta >= 0: friction-pyramid coefficients, f_p = G beta_p

    minimise   1/2 sum_d w_d (qacc_d - a*_d)^2                  pose and root (PD at the acceleration level)
             + 1/2 w_com |sum_p f_p / m + g - a*_com|^2         centre of mass, through the contact forces
             + 1/2 w_st sum_p |J_p qacc + k_v v_p|^2            no slip of the support points
             + 1/2 w_f |beta|^2 + 1/2 w_q |qacc|^2              regularisation
    subject to M_r qacc + c_r = sum_p J_p,r^T f_p               the 6 root rows of the equations of
                                                                 motion: no root actuation

(``a* = a_ref + Kp e + Kd e_dot``; ``c = qfrc_bias - qfrc_passive``; ``P`` support points: box
corners of the contact bodies that the schedule puts on the floor and that are within
``contact_tol`` of it). The joint torques then follow from the joint rows,
``tau = (M qacc + c - sum_p J_p^T f_p)_joints``, and are clipped to the actuator limits.

Solve, exactly for the qacc part: with ``H = diag(w) + w_q I + w_st sum J_p^T J_p`` (Cholesky),
``u = H^-1 h``, ``Y = H^-1 M_r^T``, ``S = M_r Y`` (6 x 6, Cholesky), ``e = c_r + M_r u``, the best
``qacc`` for given forces is ``u - Y S^-1 (e - D beta)`` (``D = [J_p,r^T G]``, 6 x 4P) and the
problem reduces to ``min 1/2 beta^T R beta - r^T beta, beta >= 0`` with ``R = H_beta + D^T S^-1 D``,
``r = h_beta + D^T S^-1 e``, solved by projected Gauss-Seidel (``iters`` sweeps, warm-started from
the previous control step). Not modelled, unlike the CPU QP: torque limits as constraints (the
torques are clipped instead), swing-foot targets with capture-point step adjustment, support
anchoring, angular momentum; ``Jdot qvel`` of the no-slip rows is left out.

Scratch (per world, global memory): ``H (nworld, nv, nv)`` (its Cholesky factor in place), ``Jp
(nworld, 3 P, nv)``, ``Yu (nworld, 7, nv)`` (rows 0-5: ``Y^T``, row 6: ``u``), ``Mr (nworld, 6,
nv)``, ``Dz (nworld, 12, 4 P)`` (rows 0-5: ``D``, 6-11: ``S^-1 D``), ``R (nworld, 4 P, 4 P)``,
``rl (nworld, 4 P)``; state: ``beta (nworld, 4 P)``; outputs: ``qp_qacc (nworld, nv)`` (the
solution of the last control step), ``qp_beta`` is ``beta``.
"""

from __future__ import annotations

import warp as wp

from ._kernels import JNT_BALL, JNT_FREE, JNT_HINGE, JNT_SLIDE, _qpos_quat, _quat_err, _ref_quat

mat66 = wp.types.matrix(shape=(6, 6), dtype=float)
vec6 = wp.types.vector(length=6, dtype=float)


@wp.func
def _cholesky(A: wp.array3d(dtype=float), w: int, n: int):
    """In-place lower Cholesky factor of ``A[w, :n, :n]`` (only the lower triangle is read)."""
    for j in range(n):
        s = A[w, j, j]
        for k in range(j):
            s -= A[w, j, k] * A[w, j, k]
        s = wp.sqrt(wp.max(s, 1.0e-12))
        A[w, j, j] = s
        for i in range(j + 1, n):
            a = A[w, i, j]
            for k in range(j):
                a -= A[w, i, k] * A[w, j, k]
            A[w, i, j] = a / s


@wp.func
def _chol_solve(L: wp.array3d(dtype=float), w: int, n: int, X: wp.array3d(dtype=float), r: int):
    """``X[w, r, :n] <- (L L^T)^-1 X[w, r, :n]`` with ``L = L[w]`` from :func:`_cholesky`."""
    for i in range(n):
        s = X[w, r, i]
        for k in range(i):
            s -= L[w, i, k] * X[w, r, k]
        X[w, r, i] = s / L[w, i, i]
    for ii in range(n):
        i = n - 1 - ii
        s = X[w, r, i]
        for k in range(i + 1, n):
            s -= L[w, k, i] * X[w, r, k]
        X[w, r, i] = s / L[w, i, i]


@wp.func
def _chol6(S: mat66) -> mat66:
    """Lower Cholesky factor of a symmetric positive definite 6 x 6 matrix."""
    L = mat66()
    for j in range(6):
        s = S[j, j]
        for k in range(j):
            s -= L[j, k] * L[j, k]
        s = wp.sqrt(wp.max(s, 1.0e-20))
        L[j, j] = s
        for i in range(j + 1, 6):
            a = S[i, j]
            for k in range(j):
                a -= L[i, k] * L[j, k]
            L[i, j] = a / s
    return L


@wp.func
def _solve6(L: mat66, b: vec6) -> vec6:
    x = vec6()
    for i in range(6):
        s = b[i]
        for k in range(i):
            s -= L[i, k] * x[k]
        x[i] = s / L[i, i]
    for ii in range(6):
        i = 5 - ii
        s = x[i]
        for k in range(i + 1, 6):
            s -= L[k, i] * x[k]
        x[i] = s / L[i, i]
    return x


@wp.func
def _gen(mu: float, j: int) -> wp.vec3:
    """Generator ``j`` of :func:`physproj.trackers.pd.pyramid` (columns of ``G``)."""
    if j == 0:
        return wp.vec3(mu, 0.0, 1.0)
    if j == 1:
        return wp.vec3(-mu, 0.0, 1.0)
    if j == 2:
        return wp.vec3(0.0, mu, 1.0)
    return wp.vec3(0.0, -mu, 1.0)


@wp.kernel
def _qp_control(
    # Model:
    jnt_type: wp.array(dtype=int),
    jnt_qposadr: wp.array(dtype=int),
    jnt_dofadr: wp.array(dtype=int),
    body_rootid: wp.array(dtype=int),
    body_isdofancestor: wp.array2d(dtype=int),
    actuator_trnid: wp.array(dtype=wp.vec2i),
    M_mulm_rowadr: wp.array(dtype=int),
    M_mulm_col: wp.array(dtype=int),
    M_mulm_madr: wp.array(dtype=int),
    njnt: int,
    root_body: int,
    root_dofadr: int,
    # Data in:
    qpos_in: wp.array2d(dtype=float),
    qvel_in: wp.array2d(dtype=float),
    xpos_in: wp.array2d(dtype=wp.vec3),
    xmat_in: wp.array2d(dtype=wp.mat33),
    xipos_in: wp.array2d(dtype=wp.vec3),
    subtree_com_in: wp.array2d(dtype=wp.vec3),
    cdof_in: wp.array2d(dtype=wp.spatial_vector),
    cvel_in: wp.array2d(dtype=wp.spatial_vector),
    M_in: wp.array2d(dtype=float),
    qfrc_bias_in: wp.array2d(dtype=float),
    qfrc_passive_in: wp.array2d(dtype=float),
    # In:
    step_in: wp.array(dtype=int),
    nstep_in: wp.array(dtype=int),
    done_in: wp.array(dtype=int),
    ref_row_in: wp.array(dtype=int),
    ref_qpos_in: wp.array3d(dtype=float),
    ref_qvel_in: wp.array3d(dtype=float),
    ref_qacc_in: wp.array3d(dtype=float),
    ref_com_in: wp.array3d(dtype=wp.vec3),
    sched_bits_in: wp.array2d(dtype=int),
    w_dof_in: wp.array2d(dtype=float),
    kp_dof_in: wp.array2d(dtype=float),
    kd_dof_in: wp.array2d(dtype=float),
    pts_body_in: wp.array2d(dtype=int),
    pts_local_in: wp.array2d(dtype=wp.vec3),
    pts_col_in: wp.array2d(dtype=int),
    mu_in: wp.array(dtype=float),
    mass_in: wp.array(dtype=float),
    body_mass_in: wp.array2d(dtype=float),
    act_coef_in: wp.array2d(dtype=wp.vec3),
    ctrl_lo_in: wp.array2d(dtype=float),
    ctrl_hi_in: wp.array2d(dtype=float),
    force_per_ctrl_in: wp.array2d(dtype=float),
    com_kp: float,
    com_kd: float,
    w_com: float,
    w_stance: float,
    k_stance: float,
    w_force: float,
    w_qacc: float,
    pose_ff: float,
    contact_tol: float,
    ctrl_every: int,
    iters: int,
    # Scratch:
    H: wp.array3d(dtype=float),
    Jp: wp.array3d(dtype=float),
    Yu: wp.array3d(dtype=float),
    Mr: wp.array3d(dtype=float),
    Dz: wp.array3d(dtype=float),
    R: wp.array3d(dtype=float),
    rl: wp.array2d(dtype=float),
    act: wp.array2d(dtype=int),
    # Data out:
    ctrl_out: wp.array2d(dtype=float),
    # Out:
    beta_out: wp.array2d(dtype=float),
    qp_qacc_out: wp.array2d(dtype=float),
    rec_force_out: wp.array3d(dtype=float),
):
    """The module docstring's QP for world ``wp.tid()``; torques to ``ctrl`` (held between control
    steps), actuator forces recorded every step."""
    w = wp.tid()
    nu = ctrl_out.shape[1]
    if done_in[w] != 0:
        for a in range(nu):
            ctrl_out[w, a] = 0.0
        return
    step = step_in[w]
    row = ref_row_in[w]
    if step % ctrl_every != 0:
        if step < nstep_in[w]:
            for a in range(nu):
                rec_force_out[w, step, a] = ctrl_out[w, a] * force_per_ctrl_in[row, a]
        return
    t = wp.min(step, nstep_in[w] - 1)
    nv = qvel_in.shape[1]
    P = pts_body_in.shape[1]
    NB = 4 * P
    # ---- pose / root tasks: H diagonal, h (in Yu row 6)
    for i in range(nv):
        for j in range(nv):
            H[w, i, j] = 0.0
    for jn in range(njnt):
        jt = jnt_type[jn]
        qa = jnt_qposadr[jn]
        da = jnt_dofadr[jn]
        if jt == JNT_FREE:
            for k in range(3):
                Yu[w, 6, da + k] = ref_qpos_in[row, t, qa + k] - qpos_in[w, qa + k]
            er = _quat_err(_ref_quat(ref_qpos_in, row, t, qa + 3), _qpos_quat(qpos_in, w, qa + 3))
            for k in range(3):
                Yu[w, 6, da + 3 + k] = er[k]
        elif jt == JNT_BALL:
            er = _quat_err(_ref_quat(ref_qpos_in, row, t, qa), _qpos_quat(qpos_in, w, qa))
            for k in range(3):
                Yu[w, 6, da + k] = er[k]
        else:
            Yu[w, 6, da] = ref_qpos_in[row, t, qa] - qpos_in[w, qa]
    for d in range(nv):
        a_star = (
            pose_ff * ref_qacc_in[row, t, d]
            + kp_dof_in[row, d] * Yu[w, 6, d]
            + kd_dof_in[row, d] * (ref_qvel_in[row, t, d] - qvel_in[w, d])
        )
        wd = w_dof_in[row, d]
        H[w, d, d] = wd + w_qacc
        Yu[w, 6, d] = wd * a_star
    # ---- support points: Jacobians, no-slip rows
    bits = sched_bits_in[row, t]
    for k in range(P):
        act[w, k] = 0
        b = pts_body_in[row, k]
        if b < 0:
            continue
        if (bits >> pts_col_in[row, k]) & 1 == 0:
            continue
        p = xpos_in[w, b] + xmat_in[w, b] * pts_local_in[row, k]
        if p[2] > contact_tol:
            continue
        act[w, k] = 1
        off = p - subtree_com_in[w, body_rootid[b]]
        vp = wp.vec3(0.0)
        for d in range(nv):
            jp = wp.vec3(0.0)
            if body_isdofancestor[b, d] != 0:
                cd = cdof_in[w, d]
                jp = wp.spatial_bottom(cd) + wp.cross(wp.spatial_top(cd), off)
            for i in range(3):
                Jp[w, 3 * k + i, d] = jp[i]
            vp += jp * qvel_in[w, d]
        for i in range(3):
            for d in range(nv):
                jd = Jp[w, 3 * k + i, d]
                if jd != 0.0:
                    Yu[w, 6, d] += w_stance * jd * (-k_stance * vp[i])
                    for c2 in range(d + 1):
                        H[w, d, c2] += w_stance * jd * Jp[w, 3 * k + i, c2]
    # ---- exact elimination of qacc
    _cholesky(H, w, nv)
    rd = root_dofadr
    for r in range(6):
        for d in range(nv):
            Mr[w, r, d] = 0.0
        for kk in range(M_mulm_rowadr[rd + r], M_mulm_rowadr[rd + r + 1]):
            Mr[w, r, M_mulm_col[kk]] = M_in[w, M_mulm_madr[kk]]
        for d in range(nv):
            Yu[w, r, d] = Mr[w, r, d]
        _chol_solve(H, w, nv, Yu, r)
    _chol_solve(H, w, nv, Yu, 6)
    S = mat66()
    e = vec6()
    for r in range(6):
        s = qfrc_bias_in[w, rd + r] - qfrc_passive_in[w, rd + r]
        for d in range(nv):
            s += Mr[w, r, d] * Yu[w, 6, d]
        e[r] = s
        for c in range(6):
            sc = float(0.0)
            for d in range(nv):
                sc += Mr[w, r, d] * Yu[w, c, d]
            S[r, c] = sc
    Ls = _chol6(S)
    mu = mu_in[row]
    for k in range(P):
        for j in range(4):
            col = 4 * k + j
            dcol = vec6()
            if act[w, k] != 0:
                gj = _gen(mu, j)
                for r in range(6):
                    dcol[r] = (
                        Jp[w, 3 * k, rd + r] * gj[0] + Jp[w, 3 * k + 1, rd + r] * gj[1] + Jp[w, 3 * k + 2, rd + r] * gj[2]
                    )
            z = _solve6(Ls, dcol)
            for r in range(6):
                Dz[w, r, col] = dcol[r]
                Dz[w, 6 + r, col] = z[r]
    # ---- centre of mass and the reduced problem over beta
    m = mass_in[row]
    com = subtree_com_in[w, root_body]
    cv = wp.vec3(0.0)
    for b in range(1, xipos_in.shape[1]):
        sv = cvel_in[w, b]
        cv += body_mass_in[row, b] * (
            wp.spatial_bottom(sv) + wp.cross(wp.spatial_top(sv), xipos_in[w, b] - subtree_com_in[w, body_rootid[b]])
        )
    cv = cv / m
    a_com = ref_com_in[row, t, 2] + com_kp * (ref_com_in[row, t, 0] - com) + com_kd * (ref_com_in[row, t, 1] - cv)
    need = (a_com - wp.vec3(0.0, 0.0, -9.81)) * m  # total contact force the CoM task asks for
    for a in range(NB):
        ka = a // 4
        ga = _gen(mu, a % 4)
        ra = float(0.0)
        if act[w, ka] != 0:
            ra = w_com / (m * m) * wp.dot(ga, need)
            for r in range(6):
                ra += Dz[w, 6 + r, a] * e[r]
        rl[w, a] = ra
        for bb in range(NB):
            kb = bb // 4
            v = float(0.0)
            if act[w, ka] != 0 and act[w, kb] != 0:
                v = w_com / (m * m) * wp.dot(ga, _gen(mu, bb % 4))
                for r in range(6):
                    v += Dz[w, r, a] * Dz[w, 6 + r, bb]
            if a == bb:
                v += w_force
            R[w, a, bb] = v
    # projected Gauss-Seidel, warm start
    for a in range(NB):
        if act[w, a // 4] == 0:
            beta_out[w, a] = 0.0
    for it in range(iters):
        for a in range(NB):
            if act[w, a // 4] != 0:
                grad = rl[w, a]
                for bb in range(NB):
                    grad -= R[w, a, bb] * beta_out[w, bb]
                beta_out[w, a] = wp.max(0.0, beta_out[w, a] + grad / R[w, a, a])
    # ---- back-substitution: lambda, qacc, joint torques
    res = vec6()
    for r in range(6):
        s = e[r]
        for a in range(NB):
            s -= Dz[w, r, a] * beta_out[w, a]
        res[r] = s
    lam = _solve6(Ls, res)
    for d in range(nv):
        q = Yu[w, 6, d]
        for r in range(6):
            q -= Yu[w, r, d] * lam[r]
        qp_qacc_out[w, d] = q
    for a in range(nu):
        jn = actuator_trnid[a][0]
        jt = jnt_type[jn]
        da = jnt_dofadr[jn]
        nd = 1
        if jt == JNT_BALL:
            nd = 3
        coef = act_coef_in[row, a]
        force = float(0.0)
        for k in range(nd):
            d = da + k
            tau = qfrc_bias_in[w, d] - qfrc_passive_in[w, d]
            for kk in range(M_mulm_rowadr[d], M_mulm_rowadr[d + 1]):
                tau += M_in[w, M_mulm_madr[kk]] * qp_qacc_out[w, M_mulm_col[kk]]
            for kp in range(P):
                if act[w, kp] != 0:
                    f = wp.vec3(0.0)
                    for j in range(4):
                        f += _gen(mu, j) * beta_out[w, 4 * kp + j]
                    tau -= Jp[w, 3 * kp, d] * f[0] + Jp[w, 3 * kp + 1, d] * f[1] + Jp[w, 3 * kp + 2, d] * f[2]
            force += coef[k] * tau
        ctrl = wp.clamp(force, ctrl_lo_in[row, a], ctrl_hi_in[row, a])
        ctrl_out[w, a] = ctrl
        if step < nstep_in[w]:
            rec_force_out[w, step, a] = ctrl * force_per_ctrl_in[row, a]
