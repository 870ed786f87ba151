"""Device kernels of the Warp backend's whole-body QP (``method="qp"``).

The CPU default :mod:`physproj.trackers.qp` in a form GPU threads solve in a bounded number of
operations, in phases (:meth:`physproj.warp.qp.DeviceQP.launch` launches them in order; each
kernel returns at once for worlds that do not solve at this step): setup (one thread per world),
Jacobian columns (per world and dof), task targets (per world and task row), the task Hessian's
rows (per world and dof), its factor (per world), the solves for ``u`` and the root rows' ``Y``
(per world and column), then the force problem per equality row / force variable / dof with its
active set per world, repeated in rounds for torque-limit rows, and the torques (per world).
On CUDA the task Hessian is factored by Warp's tile Cholesky (:func:`tile_factor_solve`, one block
per world) instead of the tree factor. Measured on an H100 (session 8), 1024 worlds, 10 s walks:
358,568 world-steps/s against 171,186 for the same QP in one thread per world (docs/warp.md).
Every ``ctrl_every`` steps, per world, over

    x = [qacc (nv), beta (4 P)]        beta >= 0: friction-pyramid coefficients, f_p = G beta_p

    minimise   1/2 sum_d w_d (qacc_d - a*_d)^2                  pose and root (PD at the acceleration level)
             + 1/2 w_com |sum_p f_p / m + g - a*_com|^2         centre of mass, through the contact forces
             + 1/2 w_st sum_p |J_p qacc + Jdot_p qvel + k_v v_p|^2   no slip of the support points
             + 1/2 w_sw sum_b |J_b qacc + Jdot_b qvel - a*_b|^2      swing bodies: 6-D pose
             + 1/2 w_f |beta|^2 + 1/2 w_q |qacc|^2              regularisation
    subject to M_r qacc + c_r = sum_p J_p,r^T f_p               the 6 root rows of the equations of
                                                                 motion: no root actuation
               lo <= tau_a(qacc, beta) <= hi                     actuator limits (below)

(``a* = a_ref + Kp e + Kd e_dot``; ``c = qfrc_bias - qfrc_passive``; ``P`` support points: the sole
corners of the contact bodies that are scheduled down or landing within ``early_contact``, that
MuJoCo has touching the floor (:func:`_touching`) and are within ``contact_tol`` of it, reduced to
each body's floor-plane convex hull vertices as in the CPU QP (:func:`_hull_filter`)). Every
reference quantity is read through the world's re-anchoring transform ``shift`` (yaw, tx, ty; the
monitor's re-plans, :func:`._kernels._xf_point`). As in the CPU QP: the CoM and root targets move by
the low-passed offset of the stance feet from their reference positions (support anchoring, state
``anchor``), less its part given back to the reference's path (``anchor_home``, state ``home``); the swing targets by ``anchor_swing`` of it plus the capture-point shift (sideways
``step_adjust``, forward ``step_forward``, or ``step_forward_run`` where ``sup_bits``' bit
``RUN_BIT`` marks the reference running, capped at ``step_max``; also in flight with
``flight_adjust``),
grounded (a scheduled foot 2 mm into the floor). The joint torques follow from the joint rows,
``tau = (M qacc + c - sum_p J_p^T f_p)_joints``. ``Jdot qvel`` is MuJoCo Warp's ``jac_dot_dof``.
Not modelled: the CPU QP's weak angular-momentum task (weight 0.05) and its torque regularisation
(1e-8 per (N m)^2).

Solve, exactly for the qacc part: with ``H = diag(w) + w_q I + w_st sum J_p^T J_p + w_sw sum J_b^T
J_b`` (factored ``L^T D L`` on the kinematic tree's sparsity, as MuJoCo factors ``M``:
:func:`_tree_factor`; every task row is one body's Jacobian, so ``H`` has ``M``'s pattern and
the factor no fill-in) and
the equality rows ``A qacc - D beta = -c`` (first the 6 root rows: ``A = M_r``, ``D = [J_p,r^T G]``,
``c = c_r``), ``u = H^-1 h``, ``Y = H^-1 A^T``, ``S = A Y`` (Cholesky), ``e = c + A u``, the best
``qacc`` for given forces is ``u - Y S^-1 (e - D beta)`` and the problem reduces to
``min 1/2 beta^T R beta - r^T beta, beta >= 0`` with ``R = H_beta + D^T S^-1 D``,
``r = h_beta + D^T S^-1 e``, solved exactly by a primal active-set method (:func:`_nnqp`, at most
``iters`` iterations, warm-started from the previous control step's forces). Projected
Gauss-Seidel was tried first: ``R`` couples the points through the root rows and 400 sweeps
still left qacc 3e-3 off DAQP's optimum (100 sweeps: 3e-2).

Torque limits: after a solve, the actuator that exceeds its limit most becomes one more equality
row (its torque at the limit: ``A_i = coef M_j``, ``D_i = coef (J^T G)_j``, ``c_i = coef c_j -
limit``) and the problem is solved again, up to ``NE - 6`` such rows (``NE = Ae.shape[1]``); a row
whose multiplier says the limit holds the torque back from the optimum is released again (an
active-set method on the limits, at most ``QPOptions.max_resolves`` re-solves, default 4); what
still exceeds is clipped.
Clipping alone, without the rows, breaks the root balance the QP planned: without swing tasks
the formulation in float64 on C MuJoCo lost a 3 s procedural walk at 2.2 s with clipping and
tracked it with the limits as constraints (DAQP), as the CPU QP does.

Scratch (per world, global memory), **world index first** (each world's scratch contiguous).
``H (nworld, nv, nv)`` (lower triangle on the tree pattern; with ``factor="tree"`` its factor in
place, with ``"tile"`` the dense factor in ``Lh (nworld, nv, nv)``), ``U (nworld, 1, nv)`` (``h``,
then ``u``), ``Jp (nworld, NT, nv)`` (task-row Jacobians: ``3 P`` no-slip rows, then 6 per swing
body; ``NT = 3 P + 6 B``), ``Cv, Cd (nworld, NT, nv)`` (each dof's share of ``J qvel`` and ``Jdot
qvel``), ``tw, tt, tr (nworld, NT)`` (row weight, target, reference velocity), ``Xp (nworld, 3 P,
1)`` (support point positions), ``need (nworld,)`` (the CoM task's net force), ``Ae, Yt (nworld,
NE, nv)``, ``De (nworld, NE, 4 P)``, ``Zt (nworld, 4 P, NE)``, ``Ls (nworld, NE, NE)``, ``ev
(nworld, 3, NE)`` (``c``, ``e``, ``lambda``), ``tq (nworld, 1, nv)`` (joint torques), ``erow
(nworld, NE)`` (actuator of each limit row), ``lim (nworld, 3)`` (rows, solves, go), ``R (nworld,
4 P, 4 P)``, ``rl (nworld, 4 P)``, ``free, idx (nworld, 4 P)``, ``Lf (nworld, 4 P, 4 P)``, ``z
(nworld, 1, 4 P)``, ``touch (nworld, B)``; state: ``beta (nworld, 4 P)``, ``anchor (nworld,)``;
outputs: ``qp_qacc (nworld, nv)`` (the last solution), ``qp_iters`` (active-set iterations),
``qp_nsat`` (limit rows at the end).
"""

from __future__ import annotations

import warp as wp

from mujoco_warp._src.support import jac_dot_dof  # MuJoCo Warp's mj_jacDot per dof (pinned version)

from ._kernels import (
    JNT_BALL,
    JNT_FREE,
    _floor_touch_body,
    _qpos_quat,
    _quat_err,
    _ref_quat,
    _xf_point,
    _xf_quat,
    _xf_vec,
)
from .qp import HOME_BIT as _HOME_BIT
from .qp import RUN_BIT as _RUN_BIT

RUN_BIT = wp.constant(_RUN_BIT)  # the bit of ``sup_bits`` that marks the reference running
HOME_BIT = wp.constant(_HOME_BIT)  # the bit of ``sup_bits`` that marks where the path homing acts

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
def _tree_zero(H: wp.array3d(dtype=float), w: int, nv: int, dof_parentid: wp.array(dtype=int)):
    """Zero the tree pattern of ``H[w]``: ``H[k, i]`` for ``i`` = ``k`` and its ancestor dofs."""
    for k in range(nv):
        i = k
        while i >= 0:
            H[w, k, i] = 0.0
            i = dof_parentid[i]


@wp.func
def _tree_factor(H: wp.array3d(dtype=float), w: int, nv: int, dof_parentid: wp.array(dtype=int)):
    """In-place ``H = L^T D L`` of a matrix with the kinematic tree's sparsity (``H[k, i] != 0``
    only for ``i`` an ancestor dof of ``k`` or ``k`` itself; lower triangle stored), as MuJoCo's
    ``mj_factorM``: no fill-in, ``sum_k depth_k^2`` operations instead of ``nv^3 / 6``. Afterwards
    ``H[k, k] = D_k`` and ``H[k, i] = L_ki`` (unit diagonal). Every task Hessian here has this
    pattern: each task row is one body's Jacobian, non-zero on the body's ancestor dofs only, which
    lie on one chain of the tree."""
    for kk in range(nv):
        k = nv - 1 - kk
        inv = 1.0 / wp.max(H[w, k, k], 1.0e-12)
        i = dof_parentid[k]
        while i >= 0:
            tmp = H[w, k, i] * inv
            j = i
            while j >= 0:
                H[w, i, j] = H[w, i, j] - tmp * H[w, k, j]
                j = dof_parentid[j]
            H[w, k, i] = tmp
            i = dof_parentid[i]
        H[w, k, k] = wp.max(H[w, k, k], 1.0e-12)


@wp.func
def _tree_solve_rows(H: wp.array3d(dtype=float), w: int, nv: int, dof_parentid: wp.array(dtype=int), X: wp.array3d(dtype=float), r0: int, r1: int):
    """``X[w, r, :nv] <- H^-1 X[w, r, :nv]`` for rows ``r0 <= r < r1``, with ``H[w]`` factored by
    :func:`_tree_factor` (as MuJoCo's ``mj_solveM``: ``L^-T``, ``D^-1``, ``L^-1``), in one pass over
    the factor: each factor entry is read once for all rows, each row sees the same operations in
    the same order as alone."""
    for kk in range(nv):
        k = nv - 1 - kk
        i = dof_parentid[k]
        while i >= 0:
            lki = H[w, k, i]
            for r in range(r0, r1):
                X[w, r, i] = X[w, r, i] - lki * X[w, r, k]
            i = dof_parentid[i]
    for k in range(nv):
        dk = H[w, k, k]
        for r in range(r0, r1):
            X[w, r, k] = X[w, r, k] / dk
    for k in range(nv):
        i = dof_parentid[k]
        while i >= 0:
            lki = H[w, k, i]
            for r in range(r0, r1):
                X[w, r, k] = X[w, r, k] - lki * X[w, r, i]
            i = dof_parentid[i]


@wp.func
def _nnqp(
    w: int,
    NB: int,
    R: wp.array3d(dtype=float),
    rl: wp.array2d(dtype=float),
    act: wp.array2d(dtype=int),
    max_iter: int,
    beta: wp.array2d(dtype=float),
    free: wp.array2d(dtype=int),
    idx: wp.array2d(dtype=int),
    Lf: wp.array3d(dtype=float),
    z: wp.array3d(dtype=float),
) -> int:
    """``min 1/2 b^T R b - r^T b`` s.t. ``b >= 0`` (variables of inactive points fixed at 0) by a
    primal active-set method (Lawson-Hanson), warm-started from ``beta``: solve the free
    variables' system (Cholesky); if a variable would turn negative, step to the bound and fix
    it there; otherwise free the bound variable whose gradient most wants it to grow. The free set
    is kept in the order freed, so a freed variable extends the factor by one row (O(nf^2)); only a
    variable leaving the set makes it factor again (O(nf^3)); the gradient sums over the free set
    only (O(nf) per coefficient: every nonzero coefficient is free). Returns the
    number of iterations (``max_iter`` if the KKT conditions were not met)."""
    scale = float(0.0)
    for a in range(NB):
        if act[w, a // 4] == 0:
            beta[w, a] = 0.0
            free[w, a] = 0
        else:
            beta[w, a] = wp.max(beta[w, a], 0.0)
            free[w, a] = int(beta[w, a] > 0.0)
            scale = wp.max(scale, wp.abs(rl[w, a]))
    tol = 1.0e-6 * scale
    # free set in idx[:nf] (in the order freed); Lf[:nf, :nf] its Cholesky factor while ``fresh``
    nf = int(0)
    for a in range(NB):
        if free[w, a] != 0:
            idx[w, nf] = a
            nf += 1
    fresh = int(nf == 0)
    NP = NB // 4
    it = int(0)
    while it < max_iter:
        it += 1
        if nf > 0:
            if fresh == 0:
                for i in range(nf):
                    for j in range(i + 1):
                        Lf[w, i, j] = R[w, idx[w, i], idx[w, j]]
                _cholesky(Lf, w, nf)
                fresh = 1
            for i in range(nf):
                z[w, 0, i] = rl[w, idx[w, i]]
            _chol_solve(Lf, w, nf, z, 0)
            alpha = float(1.0)
            blocked = int(-1)
            for i in range(nf):
                zi = z[w, 0, i]
                if zi <= 0.0:
                    bi = beta[w, idx[w, i]]
                    ratio = bi / (bi - zi)
                    if ratio < alpha or blocked < 0:
                        alpha = wp.min(ratio, alpha)
                        blocked = i
            if blocked >= 0:
                keep = int(0)
                for i in range(nf):
                    a = idx[w, i]
                    nb = beta[w, a] + alpha * (z[w, 0, i] - beta[w, a])
                    if i == blocked or nb <= 0.0:
                        nb = 0.0
                        free[w, a] = 0
                    else:
                        idx[w, keep] = a
                        keep += 1
                    beta[w, a] = nb
                nf = keep
                fresh = int(nf == 0)  # variables left the set: factor again
                continue
            for i in range(nf):
                beta[w, idx[w, i]] = z[w, 0, i]
        best = tol
        add = int(-1)
        for ka in range(NP):  # only active points' coefficients (the others are held at 0)
            if act[w, ka] == 0:
                continue
            for ja in range(4):
                a = 4 * ka + ja
                if free[w, a] != 0:
                    continue
                g = rl[w, a]
                for i in range(nf):  # the nonzero coefficients are all in the free set
                    b = idx[w, i]
                    g -= R[w, a, b] * beta[w, b]
                if g > best:
                    best = g
                    add = a
        if add < 0:
            return it
        free[w, add] = 1
        if fresh != 0:  # one more row of the factor instead of factoring the grown set again
            for j in range(nf):
                sj = R[w, add, idx[w, j]]
                for k in range(j):
                    sj -= Lf[w, nf, k] * Lf[w, j, k]
                Lf[w, nf, j] = sj / Lf[w, j, j]
            dd = R[w, add, add]
            for k in range(nf):
                dd -= Lf[w, nf, k] * Lf[w, nf, k]
            Lf[w, nf, nf] = wp.sqrt(wp.max(dd, 1.0e-12))
        idx[w, nf] = add
        nf += 1
    return it


@wp.func
def _hull_filter(
    w: int, row: int, col: int, P: int, act: wp.array2d(dtype=int), pts_col_in: wp.array2d(dtype=int), Jp: wp.array3d(dtype=float)
):
    """Keep only the vertices of the floor-plane convex hull of contact body ``col``'s active
    points (positions in ``Jp[w, 3k:3k+3, 0]``), as the CPU QP's ``support_points(hull=True)``:
    pyramids at the hull vertices span the same contact wrenches on a flat floor with fewer
    variables. Gift wrapping from the lowest-x point (collinear points: the farthest one is the
    vertex); all points stay when there are fewer than 4 or the hull has fewer than 3 vertices."""
    n = int(0)
    start = int(-1)
    for k in range(P):
        if act[w, k] != 0 and pts_col_in[row, k] == col:
            n += 1
            if start < 0:
                start = k
            else:
                x = Jp[w, 3 * k, 0]
                y = Jp[w, 3 * k + 1, 0]
                sx = Jp[w, 3 * start, 0]
                sy = Jp[w, 3 * start + 1, 0]
                if x < sx or (x == sx and y < sy):
                    start = k
    if n < 4:
        return
    p = start
    nh = int(0)
    for _guard in range(n):
        act[w, p] = 2
        nh += 1
        px = Jp[w, 3 * p, 0]
        py = Jp[w, 3 * p + 1, 0]
        q = int(-1)
        for r in range(P):
            if r == p or act[w, r] == 0 or pts_col_in[row, r] != col:
                continue
            if q < 0:
                q = r
                continue
            qx = Jp[w, 3 * q, 0] - px
            qy = Jp[w, 3 * q + 1, 0] - py
            rx = Jp[w, 3 * r, 0] - px
            ry = Jp[w, 3 * r + 1, 0] - py
            turn = qx * ry - qy * rx
            if turn < -1.0e-9 or (turn <= 1.0e-9 and rx * rx + ry * ry > qx * qx + qy * qy):
                q = r
        if q < 0 or q == start or act[w, q] == 2:
            break
        p = q
    for k in range(P):
        if act[w, k] != 0 and pts_col_in[row, k] == col:
            if nh < 3:
                act[w, k] = 1
            elif act[w, k] == 2:
                act[w, k] = 1
            else:
                act[w, k] = 0


@wp.func
def _support_point(
    w: int,
    row: int,
    k: int,
    b: int,
    xpos_in: wp.array2d(dtype=wp.vec3),
    xmat_in: wp.array2d(dtype=wp.mat33),
    pts_local_in: wp.array2d(dtype=wp.vec3),
    pts_kind_in: wp.array2d(dtype=int),
    pts_geom_in: wp.array2d(dtype=int),
    geom_xpos_in: wp.array2d(dtype=wp.vec3),
    geom_xmat_in: wp.array2d(dtype=wp.mat33),
) -> wp.vec3:
    """World position of candidate point ``k``: a box corner (kind 0) or the lowest point of a
    rounded geom (kind 1 + mjtGeom type; as :func:`physproj.trackers.contacts.lowest_geom_points`)."""
    kind = pts_kind_in[row, k]
    if kind == 0:
        return xpos_in[w, b] + xmat_in[w, b] * pts_local_in[row, k]
    g = pts_geom_in[row, k]
    c = geom_xpos_in[w, g]
    R = geom_xmat_in[w, g]
    s = pts_local_in[row, k]
    t = kind - 1
    if t == 3 or t == 5:  # capsule, cylinder: the lower end of the axis
        ax = wp.vec3(R[0, 2], R[1, 2], R[2, 2])
        sg = float(1.0)
        if ax[2] > 0.0:
            sg = -1.0
        end = c + sg * s[1] * ax
        if t == 3:
            return end - wp.vec3(0.0, 0.0, s[0])
        radial = -(wp.vec3(0.0, 0.0, 1.0) - ax[2] * ax)
        n = wp.length(radial)
        if n > 1.0e-9:
            radial = radial / n
        else:
            radial = wp.vec3(0.0)
        return end + s[0] * radial
    if t == 4:  # ellipsoid: minimise z over x = R diag(s) u, |u| = 1
        up = wp.vec3(R[2, 0], R[2, 1], R[2, 2])
        u = -wp.cw_mul(s, up)
        u = u / wp.max(wp.length(u), 1.0e-12)
        return c + R * wp.cw_mul(s, u)
    return c - wp.vec3(0.0, 0.0, s[0])  # sphere (and the bounding sphere of anything else)


@wp.func
def _add_task_row(
    H: wp.array3d(dtype=float),
    U: wp.array3d(dtype=float),
    J: wp.array3d(dtype=float),
    r: int,
    w: int,
    nv: int,
    weight: float,
    target: float,
    dof_parentid: wp.array(dtype=int),
):
    """Task row ``J[r] qacc = target`` with ``weight``: ``H += weight J_r^T J_r`` (lower triangle,
    on the tree pattern of :func:`_tree_factor`: a body's Jacobian row is non-zero on one chain of
    ancestor dofs only), ``h += weight J_r^T target`` (``h`` in ``U[0]``); zero entries skipped."""
    for d in range(nv):
        jd = J[w, r, d]
        if jd != 0.0:
            U[w, 0, d] += weight * jd * target
            c2 = d
            while c2 >= 0:
                H[w, d, c2] += weight * jd * J[w, r, c2]
                c2 = dof_parentid[c2]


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


@wp.func
def _row_m(
    w: int,
    d: int,
    scale: float,
    M_mulm_rowadr: wp.array(dtype=int),
    M_mulm_col: wp.array(dtype=int),
    M_mulm_madr: wp.array(dtype=int),
    M_in: wp.array2d(dtype=float),
    out: wp.array3d(dtype=float),
    r: int,
    clear: bool,
):
    """``out[w, r, :] (+)= scale * M[d, :]`` from MuJoCo Warp's gather table of the sparse ``M``."""
    if clear:
        for c in range(out.shape[2]):
            out[w, r, c] = 0.0
    for kk in range(M_mulm_rowadr[d], M_mulm_rowadr[d + 1]):
        out[w, r, M_mulm_col[kk]] += scale * M_in[w, M_mulm_madr[kk]]


@wp.func
def _jg(w: int, k: int, d: int, mu: float, j: int, act: wp.array2d(dtype=int), Jp: wp.array3d(dtype=float)) -> float:
    """``(J_k^T g_j)[d]``: dof ``d``'s share of pyramid generator ``j`` at support point ``k``."""
    if act[w, k] == 0:
        return 0.0
    g = _gen(mu, j)
    return Jp[w, 3 * k, d] * g[0] + Jp[w, 3 * k + 1, d] * g[1] + Jp[w, 3 * k + 2, d] * g[2]


@wp.func
def _act_ctrl(
    a: int,
    row: int,
    actuator_trnid: wp.array(dtype=wp.vec2i),
    jnt_type: wp.array(dtype=int),
    jnt_dofadr: wp.array(dtype=int),
    act_coef: wp.array2d(dtype=wp.vec3),
    tq: wp.array3d(dtype=float),
    w: int,
) -> float:
    """Actuator ``a``'s control for the joint torques ``tq[w, 0]`` (its own joint's dofs)."""
    jn = actuator_trnid[a][0]
    da = jnt_dofadr[jn]
    nd = 1
    if jnt_type[jn] == JNT_BALL:
        nd = 3
    coef = act_coef[row, a]
    out = float(0.0)
    for k in range(nd):
        out += coef[k] * tq[w, 0, da + k]
    return out


@wp.kernel
def _touching(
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
    ctrl_every: int,
    ref_row_in: wp.array(dtype=int),
    body_col_in: wp.array2d(dtype=int),
    # Out:
    touch_out: wp.array2d(dtype=int),
):
    """Which contact bodies MuJoCo has touching the floor (a contact closer than 1 mm, the body or
    a descendant in its group), as the CPU QP's ``_touching``: ``touch[col, world] = 1``, at the
    worlds' control steps (the only ones :func:`_qp_setup` reads it). One thread per contact;
    ``touch`` is zeroed before the launch."""
    conid = wp.tid()
    if conid >= wp.min(nacon_in[0], naconmax_in):
        return
    w = contact_worldid_in[conid]
    if step_in[w] % ctrl_every != 0:
        return
    other = _floor_touch_body(conid, geom_bodyid, body_weldid, contact_dist_in, contact_geom_in)
    if other < 0:
        return
    col = body_col_in[ref_row_in[w], other]
    if col >= 0 and col < touch_out.shape[1]:
        touch_out[w, col] = 1


@wp.func
def _solving(w: int, step_in: wp.array(dtype=int), done_in: wp.array(dtype=int), ctrl_every: int) -> bool:
    """Whether world ``w`` solves the QP at this step (not finished, a control step)."""
    return done_in[w] == 0 and step_in[w] % ctrl_every == 0


@wp.kernel
def _qp_setup(
    # Model:
    jnt_type: wp.array(dtype=int),
    jnt_qposadr: wp.array(dtype=int),
    jnt_dofadr: wp.array(dtype=int),
    body_rootid: wp.array(dtype=int),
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
    cvel_in: wp.array2d(dtype=wp.spatial_vector),
    xquat_in: wp.array2d(dtype=wp.quat),
    geom_xpos_in: wp.array2d(dtype=wp.vec3),
    geom_xmat_in: wp.array2d(dtype=wp.mat33),
    # In:
    step_in: wp.array(dtype=int),
    nstep_in: wp.array(dtype=int),
    done_in: wp.array(dtype=int),
    ref_row_in: wp.array(dtype=int),
    ref_qpos_in: wp.array3d(dtype=float),
    ref_qvel_in: wp.array3d(dtype=float),
    ref_qacc_in: wp.array3d(dtype=float),
    ref_com_in: wp.array3d(dtype=wp.vec3),
    ref_body_in: wp.array4d(dtype=wp.vec3),
    ref_quat_in: wp.array3d(dtype=wp.vec4),
    ref_low_in: wp.array3d(dtype=float),
    sup_bits_in: wp.array2d(dtype=int),
    cb_body_in: wp.array2d(dtype=int),
    fwd_axis_in: wp.array(dtype=int),
    fwd_sign_in: wp.array(dtype=float),
    sched_bits_in: wp.array2d(dtype=int),
    w_dof_in: wp.array2d(dtype=float),
    kp_dof_in: wp.array2d(dtype=float),
    kd_dof_in: wp.array2d(dtype=float),
    pts_body_in: wp.array2d(dtype=int),
    pts_local_in: wp.array2d(dtype=wp.vec3),
    pts_col_in: wp.array2d(dtype=int),
    pts_kind_in: wp.array2d(dtype=int),
    pts_geom_in: wp.array2d(dtype=int),
    mass_in: wp.array(dtype=float),
    body_mass_in: wp.array2d(dtype=float),
    force_per_ctrl_in: wp.array2d(dtype=float),
    com_kp: float,
    com_kd: float,
    w_stance: float,
    pose_ff: float,
    contact_tol: float,
    use_hull: int,
    ctrl_every: int,
    w_swing: float,
    sw_kp: float,
    sw_kd: float,
    step_adjust: float,
    step_forward: float,
    step_forward_run: float,
    step_max: float,
    flight_adjust: int,
    anchor_gain: float,
    anchor_alpha: float,
    anchor_swing: float,
    anchor_home_alpha: float,
    shift_in: wp.array(dtype=wp.vec4),
    touch_in: wp.array2d(dtype=int),
    # Out:
    act_out: wp.array2d(dtype=int),
    Xp_out: wp.array3d(dtype=float),
    U_out: wp.array3d(dtype=float),
    tw_out: wp.array2d(dtype=float),
    tt_out: wp.array2d(dtype=float),
    tr_out: wp.array2d(dtype=float),
    need_out: wp.array(dtype=wp.vec3),
    anchor_out: wp.array(dtype=wp.vec3),
    home_out: wp.array(dtype=wp.vec2),
    ctrl_out: wp.array2d(dtype=float),
    rec_force_out: wp.array3d(dtype=float),
):
    """Phase 1 of the QP, one thread per world: support points (``act``, positions in ``Xp``),
    anchoring, CoM target (``need``: the net contact force it asks for), capture-point shift, the
    pose / root task (``U[w, 0] = w_d a*_d``), and per task row ``r`` (``3 P`` no-slip rows, then
    ``6`` per swing body) its weight ``tw`` (0: not in the QP) and the velocity-independent part
    of its target ``tt`` (:func:`_qp_jac` / :func:`_qp_targets` add the rest). Off control steps:
    records the held actuator forces; finished worlds: ctrl 0."""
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
    kc = wp.min(step // ctrl_every, ref_com_in.shape[1] - 1)
    NBODY = cb_body_in.shape[1]
    xf = shift_in[w]  # re-anchoring of the reference (the monitor's re-plans): yaw, tx, ty
    # ---- support points in contact (scheduled or landing soon, within contact_tol of the floor)
    sbits = sup_bits_in[row, t]
    stance = int(0)
    zsum = float(0.0)
    nact = int(0)
    for k in range(P):
        act_out[w, k] = 0
        b = pts_body_in[row, k]
        if b < 0:
            continue
        col = pts_col_in[row, k]
        if (sbits >> col) & 1 == 0 or touch_in[w, col] == 0:
            continue
        p = _support_point(w, row, k, b, xpos_in, xmat_in, pts_local_in, pts_kind_in, pts_geom_in, geom_xpos_in, geom_xmat_in)
        Xp_out[w, 3 * k, 0] = p[0]
        Xp_out[w, 3 * k + 1, 0] = p[1]
        Xp_out[w, 3 * k + 2, 0] = p[2]
        if p[2] > contact_tol:
            continue
        act_out[w, k] = 1
    if use_hull != 0:
        for col in range(NBODY):
            _hull_filter(w, row, col, P, act_out, pts_col_in, Xp_out)
    for k in range(P):
        wk = float(0.0)
        if act_out[w, k] != 0:
            stance = stance | (1 << pts_col_in[row, k])
            zsum += Xp_out[w, 3 * k + 2, 0]
            nact += 1
            wk = w_stance
        for i in range(3):
            tw_out[w, 3 * k + i] = wk
            tt_out[w, 3 * k + i] = 0.0
            tr_out[w, 3 * k + i] = 0.0
    # ---- support anchoring: low-passed offset of the scheduled stance feet from the reference
    ab = stance & sched_bits_in[row, t]
    meas = wp.vec3(0.0)
    nm = int(0)
    for k in range(NBODY):
        b = cb_body_in[row, k]
        if b < 0:
            continue
        if (ab >> k) & 1 != 0:
            meas += xpos_in[w, b] - _xf_point(xf, ref_body_in[row, kc, k, 0])
            nm += 1
    an = anchor_out[w]
    hm = home_out[w]
    if nm > 0:
        mm = meas / float(nm)
        if an[2] == 0.0:
            an = wp.vec3(mm[0], mm[1], 1.0)
            hm = wp.vec2(0.0, 0.0)  # a new run or re-anchoring: the homing starts anew too
        else:
            an = wp.vec3(an[0] + anchor_alpha * (mm[0] - an[0]), an[1] + anchor_alpha * (mm[1] - an[1]), 1.0)
        anchor_out[w] = an
    offx = float(0.0)
    offy = float(0.0)
    if an[2] != 0.0:
        # anchor_home: the part of the anchor given back to the reference's path (QPGains)
        # as a blend (1 - alpha) h + alpha a: exactly a at alpha 1 also where the compiler fuses
        # multiply-adds (CUDA does; h + alpha (a - h) is then not a, and "homing at once" not "no anchor")
        if anchor_home_alpha > 0.0 and (sbits >> HOME_BIT) & 1 != 0:
            hm = wp.vec2(
                (1.0 - anchor_home_alpha) * hm[0] + anchor_home_alpha * an[0],
                (1.0 - anchor_home_alpha) * hm[1] + anchor_home_alpha * an[1],
            )
        home_out[w] = hm
        offx = anchor_gain * (an[0] - hm[0])
        offy = anchor_gain * (an[1] - hm[1])
    # ---- centre of mass
    m = mass_in[row]
    com = subtree_com_in[w, root_body]
    cv = wp.vec3(0.0)
    for b in range(1, xipos_in.shape[1]):
        sv = cvel_in[w, b]
        cv += body_mass_in[row, b] * (
            wp.spatial_bottom(sv) + wp.cross(wp.spatial_top(sv), xipos_in[w, b] - subtree_com_in[w, body_rootid[b]])
        )
    cv = cv / m
    com_ref0 = _xf_point(xf, ref_com_in[row, kc, 0])
    comvel_ref = _xf_vec(xf, ref_com_in[row, kc, 1])
    com_ref = com_ref0 + wp.vec3(offx, offy, 0.0)
    a_com = _xf_vec(xf, ref_com_in[row, kc, 2]) + com_kp * (com_ref - com) + com_kd * (comvel_ref - cv)
    need_out[w] = (a_com - wp.vec3(0.0, 0.0, -9.81)) * m  # total contact force the CoM task asks for
    # ---- foot placement: the capture-point error shifts the swing-foot targets
    shx = float(0.0)
    shy = float(0.0)
    all_down = int(1)
    for k in range(NBODY):
        if cb_body_in[row, k] >= 0 and (stance >> k) & 1 == 0:
            all_down = 0
    if step_adjust != 0.0 and (stance != 0 or flight_adjust != 0) and all_down == 0:
        zs = float(0.0)
        if nact > 0:
            zs = zsum / float(nact)
        hh = wp.max(com[2] - zs, 0.1)
        w0 = wp.sqrt(9.81 / hh)
        ex = (com[0] - com_ref0[0] - offx) + (cv[0] - comvel_ref[0]) / w0
        ey = (com[1] - com_ref0[1] - offy) + (cv[1] - comvel_ref[1]) / w0
        rm = xmat_in[w, root_body]
        ax = fwd_axis_in[row]
        fx = fwd_sign_in[row] * rm[0, ax]
        fy = fwd_sign_in[row] * rm[1, ax]
        fn = wp.max(wp.sqrt(fx * fx + fy * fy), 1.0e-9)
        fx = fx / fn
        fy = fy / fn
        sx = -fy
        sy = fx
        es = sx * ex + sy * ey
        ef = fx * ex + fy * ey
        kf = step_forward
        if (sbits >> RUN_BIT) & 1 != 0:  # the reference runs here
            kf = step_forward_run
        shx = step_adjust * sx * es + kf * fx * ef
        shy = step_adjust * sy * es + kf * fy * ef
        nrm = wp.sqrt(shx * shx + shy * shy)
        if nrm > step_max:
            shx = shx * step_max / nrm
            shy = shy * step_max / nrm
    # ---- pose / root tasks: h = w_d a*_d (in U); the diagonal of H is _qp_assemble's
    for jn in range(njnt):
        jt = jnt_type[jn]
        qa = jnt_qposadr[jn]
        da = jnt_dofadr[jn]
        if jt == JNT_FREE:
            pref = _xf_point(xf, wp.vec3(ref_qpos_in[row, t, qa], ref_qpos_in[row, t, qa + 1], ref_qpos_in[row, t, qa + 2]))
            for k in range(3):
                U_out[w, 0, da + k] = pref[k] - qpos_in[w, qa + k]
            U_out[w, 0, da] += offx
            U_out[w, 0, da + 1] += offy
            er = _quat_err(_xf_quat(xf, _ref_quat(ref_qpos_in, row, t, qa + 3)), _qpos_quat(qpos_in, w, qa + 3))
            for k in range(3):
                U_out[w, 0, da + 3 + k] = er[k]
        elif jt == JNT_BALL:
            er = _quat_err(_ref_quat(ref_qpos_in, row, t, qa), _qpos_quat(qpos_in, w, qa))
            for k in range(3):
                U_out[w, 0, da + k] = er[k]
        else:
            U_out[w, 0, da] = ref_qpos_in[row, t, qa] - qpos_in[w, qa]
    rdl = root_dofadr  # the free joint's linear rows are world-frame: turned with the reference
    vr_lin = _xf_vec(xf, wp.vec3(ref_qvel_in[row, t, rdl], ref_qvel_in[row, t, rdl + 1], ref_qvel_in[row, t, rdl + 2]))
    ar_lin = _xf_vec(xf, wp.vec3(ref_qacc_in[row, t, rdl], ref_qacc_in[row, t, rdl + 1], ref_qacc_in[row, t, rdl + 2]))
    for d in range(nv):
        vr = ref_qvel_in[row, t, d]
        ar = ref_qacc_in[row, t, d]
        if d >= rdl and d < rdl + 3:
            vr = vr_lin[d - rdl]
            ar = ar_lin[d - rdl]
        a_star = pose_ff * ar + kp_dof_in[row, d] * U_out[w, 0, d] + kd_dof_in[row, d] * (vr - qvel_in[w, d])
        U_out[w, 0, d] = w_dof_in[row, d] * a_star
    # ---- swing bodies: 6-D pose toward the grounded, shifted reference pose (tt: reference
    # acceleration + sw_kp error; tr: reference velocity; _qp_targets adds sw_kd (tr - J_b qvel) -
    # Jdot_b qvel)
    for k in range(NBODY):
        b = cb_body_in[row, k]
        r0 = 3 * P + 6 * k
        if b < 0 or (stance >> k) & 1 != 0 or w_swing == 0.0:
            for i in range(6):
                tw_out[w, r0 + i] = 0.0
            continue
        x = xpos_in[w, b]
        pr = _xf_point(xf, ref_body_in[row, kc, k, 0])
        low = ref_low_in[row, t, k]
        dz = wp.min(low, 0.0)
        if (sbits >> k) & 1 != 0:
            dz = low + 0.002  # a scheduled foot goes 2 mm into the floor, so that it lands
        pr = wp.vec3(pr[0] + shx + anchor_swing * offx, pr[1] + shy + anchor_swing * offy, pr[2] - dz)
        qb = xquat_in[w, b]
        e_rot = xmat_in[w, b] * _quat_err(_xf_quat(xf, ref_quat_in[row, kc, k]), wp.vec4(qb[0], qb[1], qb[2], qb[3]))
        t_ang = _xf_vec(xf, ref_body_in[row, kc, k, 3]) + sw_kp * e_rot
        t_lin = _xf_vec(xf, ref_body_in[row, kc, k, 4]) + sw_kp * (pr - x)
        v_ang = _xf_vec(xf, ref_body_in[row, kc, k, 1])
        v_lin = _xf_vec(xf, ref_body_in[row, kc, k, 2])
        for i in range(3):
            tw_out[w, r0 + i] = w_swing
            tw_out[w, r0 + 3 + i] = w_swing
            tt_out[w, r0 + i] = t_ang[i]
            tt_out[w, r0 + 3 + i] = t_lin[i]
            tr_out[w, r0 + i] = v_ang[i]
            tr_out[w, r0 + 3 + i] = v_lin[i]


@wp.kernel
def _qp_jac(
    # Model:
    body_parentid: wp.array(dtype=int),
    body_rootid: wp.array(dtype=int),
    jnt_type: wp.array(dtype=int),
    jnt_dofadr: wp.array(dtype=int),
    dof_bodyid: wp.array(dtype=int),
    dof_jntid: wp.array(dtype=int),
    body_isdofancestor: wp.array2d(dtype=int),
    # Data in:
    qvel_in: wp.array2d(dtype=float),
    xpos_in: wp.array2d(dtype=wp.vec3),
    subtree_com_in: wp.array2d(dtype=wp.vec3),
    cdof_in: wp.array2d(dtype=wp.spatial_vector),
    cvel_in: wp.array2d(dtype=wp.spatial_vector),
    cdof_dot_in: wp.array2d(dtype=wp.spatial_vector),
    # In:
    step_in: wp.array(dtype=int),
    done_in: wp.array(dtype=int),
    ctrl_every: int,
    ref_row_in: wp.array(dtype=int),
    pts_body_in: wp.array2d(dtype=int),
    cb_body_in: wp.array2d(dtype=int),
    act_in: wp.array2d(dtype=int),
    Xp_in: wp.array3d(dtype=float),
    tw_in: wp.array2d(dtype=float),
    # Out:
    Jp_out: wp.array3d(dtype=float),
    Cv_out: wp.array3d(dtype=float),
    Cd_out: wp.array3d(dtype=float),
):
    """Phase 2, one thread per (world, dof ``d``): column ``d`` of every task row's Jacobian
    (``Jp[w, r, d]``: translational at the active support points, rotational then translational at
    the swing bodies) and its shares of the row's velocity, ``Cv[w, r, d] = J_rd qvel_d``, and of
    ``Jdot qvel``, ``Cd[w, r, d] = Jdot_rd qvel_d``."""
    w, d = wp.tid()
    if not _solving(w, step_in, done_in, ctrl_every):
        return
    row = ref_row_in[w]
    P = pts_body_in.shape[1]
    qd = qvel_in[w, d]
    for k in range(P):
        if act_in[w, k] == 0:
            continue
        b = pts_body_in[row, k]
        jp = wp.vec3(0.0)
        jdp = wp.vec3(0.0)
        if body_isdofancestor[b, d] != 0:
            p = wp.vec3(Xp_in[w, 3 * k, 0], Xp_in[w, 3 * k + 1, 0], Xp_in[w, 3 * k + 2, 0])
            cd = cdof_in[w, d]
            jp = wp.spatial_bottom(cd) + wp.cross(wp.spatial_top(cd), p - subtree_com_in[w, body_rootid[b]])
            jdp, jdr = jac_dot_dof(
                body_parentid, body_rootid, jnt_type, jnt_dofadr, dof_bodyid, dof_jntid, body_isdofancestor,
                subtree_com_in, cdof_in, cvel_in, cdof_dot_in, p, b, d, w,
            )
        for i in range(3):
            Jp_out[w, 3 * k + i, d] = jp[i]
            Cv_out[w, 3 * k + i, d] = jp[i] * qd
            Cd_out[w, 3 * k + i, d] = jdp[i] * qd
    for k in range(cb_body_in.shape[1]):
        r0 = 3 * P + 6 * k
        if tw_in[w, r0] == 0.0:
            continue
        b = cb_body_in[row, k]
        ja = wp.vec3(0.0)
        jl = wp.vec3(0.0)
        jdp = wp.vec3(0.0)
        jdr = wp.vec3(0.0)
        if body_isdofancestor[b, d] != 0:
            x = xpos_in[w, b]
            cd = cdof_in[w, d]
            ja = wp.spatial_top(cd)
            jl = wp.spatial_bottom(cd) + wp.cross(ja, x - subtree_com_in[w, body_rootid[b]])
            jdp, jdr = jac_dot_dof(
                body_parentid, body_rootid, jnt_type, jnt_dofadr, dof_bodyid, dof_jntid, body_isdofancestor,
                subtree_com_in, cdof_in, cvel_in, cdof_dot_in, x, b, d, w,
            )
        for i in range(3):
            Jp_out[w, r0 + i, d] = ja[i]
            Jp_out[w, r0 + 3 + i, d] = jl[i]
            Cv_out[w, r0 + i, d] = ja[i] * qd
            Cv_out[w, r0 + 3 + i, d] = jl[i] * qd
            Cd_out[w, r0 + i, d] = jdr[i] * qd
            Cd_out[w, r0 + 3 + i, d] = jdp[i] * qd


@wp.kernel
def _qp_targets(
    step_in: wp.array(dtype=int),
    done_in: wp.array(dtype=int),
    ctrl_every: int,
    npt: int,
    k_stance: float,
    sw_kd: float,
    tw_in: wp.array2d(dtype=float),
    tr_in: wp.array2d(dtype=float),
    Cv_in: wp.array3d(dtype=float),
    Cd_in: wp.array3d(dtype=float),
    tt_out: wp.array2d(dtype=float),
):
    """Phase 3, one thread per (world, task row ``r``): the row's target ``tt + k (tr - J_r qvel)
    - Jdot_r qvel`` (``k``: the no-slip damping ``k_stance`` for the ``npt`` point rows, else the
    swing gain ``sw_kd``; no-slip rows have ``tt = tr = 0``)."""
    w, r = wp.tid()
    if not _solving(w, step_in, done_in, ctrl_every) or tw_in[w, r] == 0.0:
        return
    sv = float(0.0)
    sd = float(0.0)
    for d in range(Cv_in.shape[2]):
        sv += Cv_in[w, r, d]
        sd += Cd_in[w, r, d]
    k = sw_kd
    if r < npt:
        k = k_stance
    tt_out[w, r] = tt_out[w, r] + k * (tr_in[w, r] - sv) - sd


@wp.kernel
def _qp_assemble(
    dof_parentid: wp.array(dtype=int),
    step_in: wp.array(dtype=int),
    done_in: wp.array(dtype=int),
    ctrl_every: int,
    ref_row_in: wp.array(dtype=int),
    w_dof_in: wp.array2d(dtype=float),
    w_qacc: float,
    tw_in: wp.array2d(dtype=float),
    tt_in: wp.array2d(dtype=float),
    Jp_in: wp.array3d(dtype=float),
    H_out: wp.array3d(dtype=float),
    U_out: wp.array3d(dtype=float),
):
    """Phase 4, one thread per (world, dof ``d``): row ``d`` of the task Hessian on the tree
    pattern, ``H[d, e] = [d = e] (w_d + w_q) + sum_r tw_r J_rd J_re`` for ``e`` = ``d`` and its
    ancestor dofs (lower triangle, as :func:`_tree_factor` reads it), and ``h_d += sum_r tw_r J_rd
    tt_r``; task rows in their order (no-slip, then swing), zero Jacobian entries skipped."""
    w, d = wp.tid()
    if not _solving(w, step_in, done_in, ctrl_every):
        return
    e = dof_parentid[d]
    while e >= 0:
        H_out[w, d, e] = 0.0
        e = dof_parentid[e]
    H_out[w, d, d] = w_dof_in[ref_row_in[w], d] + w_qacc
    h = U_out[w, 0, d]
    for r in range(tw_in.shape[1]):
        wr = tw_in[w, r]
        if wr == 0.0:
            continue
        jd = Jp_in[w, r, d]
        if jd != 0.0:
            h += wr * jd * tt_in[w, r]
            e = d
            while e >= 0:
                H_out[w, d, e] += wr * jd * Jp_in[w, r, e]
                e = dof_parentid[e]
    U_out[w, 0, d] = h


@wp.kernel
def _qp_factor(
    dof_parentid: wp.array(dtype=int),
    M_mulm_rowadr: wp.array(dtype=int),
    M_mulm_col: wp.array(dtype=int),
    M_mulm_madr: wp.array(dtype=int),
    root_dofadr: int,
    M_in: wp.array2d(dtype=float),
    qfrc_bias_in: wp.array2d(dtype=float),
    qfrc_passive_in: wp.array2d(dtype=float),
    step_in: wp.array(dtype=int),
    done_in: wp.array(dtype=int),
    ctrl_every: int,
    ref_row_in: wp.array(dtype=int),
    mu_in: wp.array(dtype=float),
    act_in: wp.array2d(dtype=int),
    Jp_in: wp.array3d(dtype=float),
    tree: int,
    H_out: wp.array3d(dtype=float),
    Ae_out: wp.array3d(dtype=float),
    De_out: wp.array3d(dtype=float),
    ev_out: wp.array3d(dtype=float),
    Yt_out: wp.array3d(dtype=float),
    lim_out: wp.array2d(dtype=int),
    qp_iters_out: wp.array(dtype=int),
):
    """Phase 5, one thread per world: ``H = L^T D L`` in place (:func:`_tree_factor`; with
    ``tree``, else :func:`tile_factor_solve` factors it in phase 6) and the 6
    root rows of the equality constraints (``A = M_r`` in ``Ae`` and, to be solved, ``Yt``;
    ``D = (J^T G)_r``; ``c_r``); the solve state ``lim[w] = (rows, solves, go)`` starts at
    ``(6, 0, 1)``."""
    w = wp.tid()
    if not _solving(w, step_in, done_in, ctrl_every):
        return
    nv = Jp_in.shape[2]
    P = act_in.shape[1]
    if tree != 0:
        _tree_factor(H_out, w, nv, dof_parentid)
    mu = mu_in[ref_row_in[w]]
    for r in range(6):
        d = root_dofadr + r
        _row_m(w, d, 1.0, M_mulm_rowadr, M_mulm_col, M_mulm_madr, M_in, Ae_out, r, True)
        for k in range(P):
            for j in range(4):
                De_out[w, r, 4 * k + j] = _jg(w, k, d, mu, j, act_in, Jp_in)
        ev_out[w, 0, r] = qfrc_bias_in[w, d] - qfrc_passive_in[w, d]
        for c in range(nv):
            Yt_out[w, r, c] = Ae_out[w, r, c]
    lim_out[w, 0] = 6
    lim_out[w, 1] = 0
    lim_out[w, 2] = 1
    qp_iters_out[w] = 0


_TILE_FACTOR: dict = {}


def tile_factor_solve(nv: int, ne: int):
    """Phase 5-6 on CUDA (``QPOptions.factor = "tile"``), one block of threads per world: the dense
    Cholesky factor of the task Hessian (``H``'s lower triangle: its tree pattern, zeros elsewhere)
    into ``Lh`` with Warp's cooperative ``tile_cholesky`` (cuSolverDx, as MuJoCo Warp factors its
    Newton Hessian), then ``u = H^-1 h`` and ``Y = H^-1 A^T`` for all ``ne`` equality rows
    (the root rows, warm-started limit rows, and unused rows, harmless: they are rebuilt before
    use) with ``tile_cholesky_solve``. A kernel per ``(nv, ne)`` (tile shapes are compile-time
    constants)."""
    if (nv, ne) in _TILE_FACTOR:
        return _TILE_FACTOR[(nv, ne)]

    @wp.kernel(module="unique", enable_backward=False)
    def kernel(
        step_in: wp.array(dtype=int),
        done_in: wp.array(dtype=int),
        ctrl_every: int,
        H_in: wp.array3d(dtype=float),
        U_out: wp.array3d(dtype=float),
        Yt_out: wp.array3d(dtype=float),
        Lh_out: wp.array3d(dtype=float),
    ):
        w = wp.tid()
        if not _solving(w, step_in, done_in, ctrl_every):
            return
        L = wp.tile_load(H_in[w], shape=(nv, nv), storage="shared")
        wp.tile_cholesky_inplace(L, fill_mode="lower")
        wp.tile_store(Lh_out[w], L)
        u = wp.tile_load(U_out[w], shape=(1, nv), storage="shared")
        xu = wp.tile_cholesky_solve(L, wp.tile_transpose(u))
        wp.tile_store(U_out[w], wp.tile_transpose(xu))
        y = wp.tile_load(Yt_out[w], shape=(ne, nv), storage="shared")
        xy = wp.tile_cholesky_solve(L, wp.tile_transpose(y))
        wp.tile_store(Yt_out[w], wp.tile_transpose(xy))

    _TILE_FACTOR[(nv, ne)] = kernel
    return kernel


@wp.kernel
def _qp_warm_rows(
    jnt_type: wp.array(dtype=int),
    jnt_dofadr: wp.array(dtype=int),
    actuator_trnid: wp.array(dtype=wp.vec2i),
    M_mulm_rowadr: wp.array(dtype=int),
    M_mulm_col: wp.array(dtype=int),
    M_mulm_madr: wp.array(dtype=int),
    M_in: wp.array2d(dtype=float),
    qfrc_bias_in: wp.array2d(dtype=float),
    qfrc_passive_in: wp.array2d(dtype=float),
    step_in: wp.array(dtype=int),
    done_in: wp.array(dtype=int),
    ctrl_every: int,
    ref_row_in: wp.array(dtype=int),
    mu_in: wp.array(dtype=float),
    act_coef_in: wp.array2d(dtype=wp.vec3),
    ctrl_lo_in: wp.array2d(dtype=float),
    ctrl_hi_in: wp.array2d(dtype=float),
    act: wp.array2d(dtype=int),
    Jp: wp.array3d(dtype=float),
    nsat_in: wp.array(dtype=int),
    Ae: wp.array3d(dtype=float),
    Yt: wp.array3d(dtype=float),
    De: wp.array3d(dtype=float),
    ev: wp.array3d(dtype=float),
    erow: wp.array2d(dtype=int),
    lim: wp.array2d(dtype=int),
):
    """Phase 5b, one thread per world (``QPOptions.warm_limits``): the torque-limit rows the last
    control step ended with start this one's active set (saturation persists from step to step, so
    the limits' active set usually needs no re-solve); rows that no longer hold are released after
    the first solve as any other. Their ``Y`` rows are solved with the root rows' (phase 6)."""
    w = wp.tid()
    if not _solving(w, step_in, done_in, ctrl_every):
        return
    row = ref_row_in[w]
    mu = mu_in[row]
    ne = int(6)
    for i in range(wp.min(nsat_in[w], Ae.shape[1] - 6)):
        code = erow[w, 6 + i]
        a = code
        bound = ctrl_hi_in[row, code]
        if code < 0:
            a = -code - 1
            bound = ctrl_lo_in[row, a]
        _limit_row(
            w, row, ne, a, code, bound, mu, jnt_type, jnt_dofadr, actuator_trnid, M_mulm_rowadr, M_mulm_col, M_mulm_madr, M_in,
            qfrc_bias_in, qfrc_passive_in, act_coef_in, act, Jp, Ae, Yt, De, ev, erow,
        )
        ne += 1
    lim[w, 0] = ne


@wp.kernel
def _qp_solve(
    dof_parentid: wp.array(dtype=int),
    step_in: wp.array(dtype=int),
    done_in: wp.array(dtype=int),
    ctrl_every: int,
    lim: wp.array2d(dtype=int),
    H_in: wp.array3d(dtype=float),
    U_out: wp.array3d(dtype=float),
    Yt_out: wp.array3d(dtype=float),
):
    """Phase 6, one thread per (world, column ``c``): ``u = H^-1 h`` (``c = 0``) or ``Y_r =
    H^-1 A_r^T`` for equality row ``r = c - 1`` (the root rows and any warm-started limit rows;
    :func:`_tree_solve_rows`)."""
    w, c = wp.tid()
    if not _solving(w, step_in, done_in, ctrl_every) or c > lim[w, 0]:
        return
    nv = H_in.shape[2]
    if c == 0:
        _tree_solve_rows(H_in, w, nv, dof_parentid, U_out, 0, 1)
    else:
        _tree_solve_rows(H_in, w, nv, dof_parentid, Yt_out, c - 1, c)


# ---- phase 7: the reduced force problem and the torque limits' active set. Each solve runs in
# parallel kernels, one thread per (world, row / force variable / dof), for the worlds whose
# ``lim[w, 2]`` ("go") is set: the first one (the 6 root rows) and then up to
# ``QPOptions.limit_rounds`` re-solves after :func:`_qp_limit_step` added or released a limit row
# (91 % of a walk's control steps need none, 2 % more than one); :func:`_qp_finish` does any
# further re-solves in one thread per world with the same helpers, then writes the torques.
# ``lim[w] = (rows ne, solves so far, go)``.


@wp.func
def _go(w: int, step_in: wp.array(dtype=int), done_in: wp.array(dtype=int), ctrl_every: int, lim: wp.array2d(dtype=int)) -> bool:
    """Whether world ``w`` solves (again) in this launch."""
    return _solving(w, step_in, done_in, ctrl_every) and lim[w, 2] != 0


@wp.func
def _schur_row(w: int, i: int, Ae: wp.array3d(dtype=float), Yt: wp.array3d(dtype=float), U: wp.array3d(dtype=float), ev: wp.array3d(dtype=float), Ls: wp.array3d(dtype=float)):
    """Row ``i`` of ``S = A H^-1 A^T`` (lower triangle, in ``Ls``) and ``e_i = c_i + A_i u``."""
    nv = Ae.shape[2]
    for j in range(i + 1):
        sij = float(0.0)
        for d in range(nv):
            sij += Ae[w, i, d] * Yt[w, j, d]
        Ls[w, i, j] = sij
    ei = ev[w, 0, i]
    for d in range(nv):
        ei += Ae[w, i, d] * U[w, 0, d]
    ev[w, 1, i] = ei


@wp.func
def _reduce_col(
    w: int, a: int, ne: int, mu: float, cw: float, need: wp.vec3, act: wp.array2d(dtype=int), De: wp.array3d(dtype=float),
    Ls: wp.array3d(dtype=float), ev: wp.array3d(dtype=float), Zt: wp.array3d(dtype=float), rl: wp.array2d(dtype=float),
):
    """Force variable ``a`` of an active point: ``Z_a = S^-1 D_a`` and ``r_a = cw g_a . need +
    Z_a . e`` (``cw = w_com / m^2``; ``Ls`` factored)."""
    if act[w, a // 4] == 0:
        return
    for i in range(ne):
        Zt[w, a, i] = De[w, i, a]
    _chol_solve(Ls, w, ne, Zt, a)
    ra = cw * wp.dot(_gen(mu, a % 4), need)
    for i in range(ne):
        ra += Zt[w, a, i] * ev[w, 1, i]
    rl[w, a] = ra


@wp.func
def _r_row(
    w: int, a: int, ne: int, mu: float, cw: float, w_force: float, act: wp.array2d(dtype=int), De: wp.array3d(dtype=float),
    Zt: wp.array3d(dtype=float), R: wp.array3d(dtype=float),
):
    """``R[a, b] = R[b, a] = cw g_a . g_b + D_a . Z_b (+ w_force if a = b)`` for active ``b <= a``
    (the entries of inactive points are never read: their beta is held at 0)."""
    if act[w, a // 4] == 0:
        return
    ga = _gen(mu, a % 4)
    for bb in range(a + 1):
        if act[w, bb // 4] == 0:
            continue
        v = cw * wp.dot(ga, _gen(mu, bb % 4))
        for i in range(ne):
            v += De[w, i, a] * Zt[w, bb, i]
        if a == bb:
            v += w_force
        R[w, a, bb] = v
        R[w, bb, a] = v


@wp.func
def _multipliers(
    w: int, ne: int, mu: float, act: wp.array2d(dtype=int), De: wp.array3d(dtype=float), beta: wp.array2d(dtype=float),
    Ls: wp.array3d(dtype=float), ev: wp.array3d(dtype=float), z: wp.array3d(dtype=float),
):
    """``lambda = S^-1 (e - D beta)`` (in ``ev[w, 2]``) and each active point's force ``G beta_p``
    (in ``z[w, 0, 3 p:3 p + 3]``: free after the force solve)."""
    NB = De.shape[2]
    for i in range(ne):
        sl = ev[w, 1, i]
        for a in range(NB):
            sl -= De[w, i, a] * beta[w, a]
        ev[w, 2, i] = sl
    _chol_solve(Ls, w, ne, ev, 2)
    for kp in range(act.shape[1]):
        if act[w, kp] != 0:
            f = wp.vec3(0.0)
            for j in range(4):
                f += _gen(mu, j) * beta[w, 4 * kp + j]
            for i in range(3):
                z[w, 0, 3 * kp + i] = f[i]


@wp.func
def _qacc_dof(w: int, d: int, ne: int, U: wp.array3d(dtype=float), Yt: wp.array3d(dtype=float), ev: wp.array3d(dtype=float), qacc: wp.array2d(dtype=float)):
    """``qacc_d = u_d - (Y lambda)_d``."""
    q = U[w, 0, d]
    for i in range(ne):
        q -= Yt[w, i, d] * ev[w, 2, i]
    qacc[w, d] = q


@wp.func
def _tau_dof(
    w: int, d: int, M_mulm_rowadr: wp.array(dtype=int), M_mulm_col: wp.array(dtype=int), M_mulm_madr: wp.array(dtype=int),
    M_in: wp.array2d(dtype=float), qfrc_bias_in: wp.array2d(dtype=float), qfrc_passive_in: wp.array2d(dtype=float),
    qacc: wp.array2d(dtype=float), act: wp.array2d(dtype=int), Jp: wp.array3d(dtype=float), z: wp.array3d(dtype=float),
    tq: wp.array3d(dtype=float),
):
    """Generalised force ``(M qacc + c - sum_p J_p^T f_p)_d`` (the joint torque at a joint dof)."""
    tau = qfrc_bias_in[w, d] - qfrc_passive_in[w, d]
    for kk in range(M_mulm_rowadr[d], M_mulm_rowadr[d + 1]):
        tau += M_in[w, M_mulm_madr[kk]] * qacc[w, M_mulm_col[kk]]
    for kp in range(act.shape[1]):
        if act[w, kp] != 0:
            tau -= Jp[w, 3 * kp, d] * z[w, 0, 3 * kp] + Jp[w, 3 * kp + 1, d] * z[w, 0, 3 * kp + 1] + Jp[w, 3 * kp + 2, d] * z[w, 0, 3 * kp + 2]
    tq[w, 0, d] = tau


@wp.kernel
def _qp_schur(
    step_in: wp.array(dtype=int), done_in: wp.array(dtype=int), ctrl_every: int, lim: wp.array2d(dtype=int),
    Ae: wp.array3d(dtype=float), Yt: wp.array3d(dtype=float), U: wp.array3d(dtype=float), ev: wp.array3d(dtype=float),
    Ls: wp.array3d(dtype=float),
):
    """One thread per (world, equality row ``i``): :func:`_schur_row`."""
    w, i = wp.tid()
    if _go(w, step_in, done_in, ctrl_every, lim) and i < lim[w, 0]:
        _schur_row(w, i, Ae, Yt, U, ev, Ls)


@wp.kernel
def _qp_schur_factor(step_in: wp.array(dtype=int), done_in: wp.array(dtype=int), ctrl_every: int, lim: wp.array2d(dtype=int), Ls: wp.array3d(dtype=float)):
    """One thread per world: Cholesky factor of ``S`` (``ne x ne``) in place."""
    w = wp.tid()
    if _go(w, step_in, done_in, ctrl_every, lim):
        _cholesky(Ls, w, lim[w, 0])


@wp.kernel
def _qp_reduce(
    step_in: wp.array(dtype=int), done_in: wp.array(dtype=int), ctrl_every: int, lim: wp.array2d(dtype=int),
    ref_row_in: wp.array(dtype=int), mu_in: wp.array(dtype=float), mass_in: wp.array(dtype=float), w_com: float,
    need_in: wp.array(dtype=wp.vec3), act: wp.array2d(dtype=int), De: wp.array3d(dtype=float), Ls: wp.array3d(dtype=float),
    ev: wp.array3d(dtype=float), Zt: wp.array3d(dtype=float), rl: wp.array2d(dtype=float),
):
    """One thread per (world, force variable ``a``): :func:`_reduce_col`."""
    w, a = wp.tid()
    if _go(w, step_in, done_in, ctrl_every, lim):
        row = ref_row_in[w]
        m = mass_in[row]
        _reduce_col(w, a, lim[w, 0], mu_in[row], w_com / (m * m), need_in[w], act, De, Ls, ev, Zt, rl)


@wp.kernel
def _qp_rmat(
    step_in: wp.array(dtype=int), done_in: wp.array(dtype=int), ctrl_every: int, lim: wp.array2d(dtype=int),
    ref_row_in: wp.array(dtype=int), mu_in: wp.array(dtype=float), mass_in: wp.array(dtype=float), w_com: float,
    w_force: float, act: wp.array2d(dtype=int), De: wp.array3d(dtype=float), Zt: wp.array3d(dtype=float),
    R: wp.array3d(dtype=float),
):
    """One thread per (world, force variable ``a``): :func:`_r_row` (row ``a`` left of the
    diagonal and its mirror: no two threads write one entry)."""
    w, a = wp.tid()
    if _go(w, step_in, done_in, ctrl_every, lim):
        row = ref_row_in[w]
        m = mass_in[row]
        _r_row(w, a, lim[w, 0], mu_in[row], w_com / (m * m), w_force, act, De, Zt, R)


@wp.kernel
def _qp_forces(
    step_in: wp.array(dtype=int), done_in: wp.array(dtype=int), ctrl_every: int, lim: wp.array2d(dtype=int),
    ref_row_in: wp.array(dtype=int), mu_in: wp.array(dtype=float), iters: int, act: wp.array2d(dtype=int),
    De: wp.array3d(dtype=float), R: wp.array3d(dtype=float), rl: wp.array2d(dtype=float), Ls: wp.array3d(dtype=float),
    ev: wp.array3d(dtype=float), free: wp.array2d(dtype=int), idx: wp.array2d(dtype=int), Lf: wp.array3d(dtype=float),
    z: wp.array3d(dtype=float), beta_out: wp.array2d(dtype=float), qp_iters_out: wp.array(dtype=int),
):
    """One thread per world: the force active set (:func:`_nnqp`, warm-started from ``beta``;
    its iterations added to ``qp_iters``) and :func:`_multipliers`."""
    w = wp.tid()
    if not _go(w, step_in, done_in, ctrl_every, lim):
        return
    qp_iters_out[w] = qp_iters_out[w] + _nnqp(w, De.shape[2], R, rl, act, iters, beta_out, free, idx, Lf, z)
    _multipliers(w, lim[w, 0], mu_in[ref_row_in[w]], act, De, beta_out, Ls, ev, z)


@wp.kernel
def _qp_qacc(
    step_in: wp.array(dtype=int), done_in: wp.array(dtype=int), ctrl_every: int, lim: wp.array2d(dtype=int),
    U: wp.array3d(dtype=float), Yt: wp.array3d(dtype=float), ev: wp.array3d(dtype=float), qp_qacc_out: wp.array2d(dtype=float),
):
    """One thread per (world, dof): :func:`_qacc_dof`."""
    w, d = wp.tid()
    if _go(w, step_in, done_in, ctrl_every, lim):
        _qacc_dof(w, d, lim[w, 0], U, Yt, ev, qp_qacc_out)


@wp.kernel
def _qp_tau(
    M_mulm_rowadr: wp.array(dtype=int), M_mulm_col: wp.array(dtype=int), M_mulm_madr: wp.array(dtype=int),
    M_in: wp.array2d(dtype=float), qfrc_bias_in: wp.array2d(dtype=float), qfrc_passive_in: wp.array2d(dtype=float),
    step_in: wp.array(dtype=int), done_in: wp.array(dtype=int), ctrl_every: int, lim: wp.array2d(dtype=int),
    qacc: wp.array2d(dtype=float), act: wp.array2d(dtype=int), Jp: wp.array3d(dtype=float), z: wp.array3d(dtype=float),
    tq: wp.array3d(dtype=float),
):
    """One thread per (world, dof): :func:`_tau_dof`."""
    w, d = wp.tid()
    if _go(w, step_in, done_in, ctrl_every, lim):
        _tau_dof(w, d, M_mulm_rowadr, M_mulm_col, M_mulm_madr, M_in, qfrc_bias_in, qfrc_passive_in, qacc, act, Jp, z, tq)


@wp.func
def _limit_update(
    w: int,
    row: int,
    mu: float,
    jnt_type: wp.array(dtype=int),
    jnt_dofadr: wp.array(dtype=int),
    dof_parentid: wp.array(dtype=int),
    actuator_trnid: wp.array(dtype=wp.vec2i),
    M_mulm_rowadr: wp.array(dtype=int),
    M_mulm_col: wp.array(dtype=int),
    M_mulm_madr: wp.array(dtype=int),
    M_in: wp.array2d(dtype=float),
    qfrc_bias_in: wp.array2d(dtype=float),
    qfrc_passive_in: wp.array2d(dtype=float),
    act_coef_in: wp.array2d(dtype=wp.vec3),
    ctrl_lo_in: wp.array2d(dtype=float),
    ctrl_hi_in: wp.array2d(dtype=float),
    act: wp.array2d(dtype=int),
    Jp: wp.array3d(dtype=float),
    H: wp.array3d(dtype=float),
    Ae: wp.array3d(dtype=float),
    Yt: wp.array3d(dtype=float),
    De: wp.array3d(dtype=float),
    ev: wp.array3d(dtype=float),
    tq: wp.array3d(dtype=float),
    erow: wp.array2d(dtype=int),
    lim: wp.array2d(dtype=int),
    max_resolves: int,
    tree: int,
    Lh: wp.array3d(dtype=float),
) -> int:
    """After a solve: release a limit row whose multiplier has the wrong sign, else add the most
    violated actuator's limit as an equality row (``A_i = coef M_j``, ``D_i = coef (J^T G)_j``,
    ``c_i = coef c_j - limit``; its ``Y_i`` solved on the task Hessian's factor). Returns 1 if the QP must be
    solved again, 0 when done (nothing violated, ``NE`` rows, or ``1 + max_resolves`` solves
    (at most ``3 NE + 1``) reached: what still exceeds its limit is clipped)."""
    NE = Ae.shape[1]
    nv = Ae.shape[2]
    NB = De.shape[2]
    outer = lim[w, 1] + 1
    lim[w, 1] = outer
    if outer > wp.min(max_resolves, 3 * NE):
        return 0
    ne = lim[w, 0]
    # a limit row whose multiplier has the wrong sign holds the torque against the optimum:
    # release it (lambda > 0 keeps an upper limit, < 0 a lower one; erow: a or -(a + 1))
    rel = int(-1)
    wrong = float(0.0)
    for i in range(6, ne):
        li = ev[w, 2, i]
        if erow[w, i] < 0:
            li = -li
        if li < wrong:
            wrong = li
            rel = i
    if rel >= 0:
        ne -= 1
        if rel != ne:
            erow[w, rel] = erow[w, ne]
            ev[w, 0, rel] = ev[w, 0, ne]
            for d in range(nv):
                Ae[w, rel, d] = Ae[w, ne, d]
                Yt[w, rel, d] = Yt[w, ne, d]
            for a in range(NB):
                De[w, rel, a] = De[w, ne, a]
        lim[w, 0] = ne
        return 1
    if ne >= NE:
        return 0
    # torque limits: the most violated actuator becomes an equality row at its limit
    worst = float(0.0)
    wa = int(-1)
    bound = float(0.0)
    code = int(0)
    for a in range(act_coef_in.shape[1]):
        taken = int(0)
        for i in range(6, ne):
            if erow[w, i] == a or erow[w, i] == -(a + 1):
                taken = 1
        if taken != 0:
            continue
        ctrl = _act_ctrl(a, row, actuator_trnid, jnt_type, jnt_dofadr, act_coef_in, tq, w)
        lo = ctrl_lo_in[row, a]
        hi = ctrl_hi_in[row, a]
        tol = 1.0e-3 * (hi - lo)
        if ctrl - hi > tol and ctrl - hi > worst:
            worst = ctrl - hi
            wa = a
            bound = hi
            code = a
        if lo - ctrl > tol and lo - ctrl > worst:
            worst = lo - ctrl
            wa = a
            bound = lo
            code = -(a + 1)
    if wa < 0:
        return 0
    _limit_row(
        w, row, ne, wa, code, bound, mu, jnt_type, jnt_dofadr, actuator_trnid, M_mulm_rowadr, M_mulm_col, M_mulm_madr, M_in,
        qfrc_bias_in, qfrc_passive_in, act_coef_in, act, Jp, Ae, Yt, De, ev, erow,
    )
    _solve_rows(w, ne, ne + 1, tree, H, Lh, dof_parentid, Yt)
    lim[w, 0] = ne + 1
    return 1


@wp.func
def _limit_row(
    w: int,
    row: int,
    ne: int,
    a: int,
    code: int,
    bound: float,
    mu: float,
    jnt_type: wp.array(dtype=int),
    jnt_dofadr: wp.array(dtype=int),
    actuator_trnid: wp.array(dtype=wp.vec2i),
    M_mulm_rowadr: wp.array(dtype=int),
    M_mulm_col: wp.array(dtype=int),
    M_mulm_madr: wp.array(dtype=int),
    M_in: wp.array2d(dtype=float),
    qfrc_bias_in: wp.array2d(dtype=float),
    qfrc_passive_in: wp.array2d(dtype=float),
    act_coef_in: wp.array2d(dtype=wp.vec3),
    act: wp.array2d(dtype=int),
    Jp: wp.array3d(dtype=float),
    Ae: wp.array3d(dtype=float),
    Yt: wp.array3d(dtype=float),
    De: wp.array3d(dtype=float),
    ev: wp.array3d(dtype=float),
    erow: wp.array2d(dtype=int),
):
    """Equality row ``ne``: actuator ``a``'s force at ``bound`` (``A = coef M_j``, ``D = coef (J^T
    G)_j``, ``c = coef c_j - bound``; ``erow = code``: ``a`` upper, ``-(a + 1)`` lower); its ``Y``
    row holds ``A`` until :func:`_solve_rows`."""
    nv = Ae.shape[2]
    NB = De.shape[2]
    jn = actuator_trnid[a][0]
    da = jnt_dofadr[jn]
    nd = 1
    if jnt_type[jn] == JNT_BALL:
        nd = 3
    coef = act_coef_in[row, a]
    for d in range(nv):
        Ae[w, ne, d] = 0.0
    for b in range(NB):
        De[w, ne, b] = 0.0
    cc = -bound
    for k in range(nd):
        _row_m(w, da + k, coef[k], M_mulm_rowadr, M_mulm_col, M_mulm_madr, M_in, Ae, ne, False)
        for kp in range(act.shape[1]):
            for j in range(4):
                De[w, ne, 4 * kp + j] += coef[k] * _jg(w, kp, da + k, mu, j, act, Jp)
        cc += coef[k] * (qfrc_bias_in[w, da + k] - qfrc_passive_in[w, da + k])
    ev[w, 0, ne] = cc
    erow[w, ne] = code
    for d in range(nv):
        Yt[w, ne, d] = Ae[w, ne, d]


@wp.func
def _solve_rows(
    w: int, r0: int, r1: int, tree: int, H: wp.array3d(dtype=float), Lh: wp.array3d(dtype=float), dof_parentid: wp.array(dtype=int),
    Yt: wp.array3d(dtype=float),
):
    """``Y_r = H^-1 A_r^T`` for rows ``r0 <= r < r1`` on the tree factor (``tree``) or the dense one."""
    if tree != 0:
        _tree_solve_rows(H, w, Yt.shape[2], dof_parentid, Yt, r0, r1)
    else:
        for r in range(r0, r1):
            _chol_solve(Lh, w, Yt.shape[2], Yt, r)


@wp.kernel
def _qp_limit_step(
    jnt_type: wp.array(dtype=int),
    jnt_dofadr: wp.array(dtype=int),
    dof_parentid: wp.array(dtype=int),
    actuator_trnid: wp.array(dtype=wp.vec2i),
    M_mulm_rowadr: wp.array(dtype=int),
    M_mulm_col: wp.array(dtype=int),
    M_mulm_madr: wp.array(dtype=int),
    M_in: wp.array2d(dtype=float),
    qfrc_bias_in: wp.array2d(dtype=float),
    qfrc_passive_in: wp.array2d(dtype=float),
    step_in: wp.array(dtype=int),
    done_in: wp.array(dtype=int),
    ctrl_every: int,
    max_resolves: int,
    ref_row_in: wp.array(dtype=int),
    mu_in: wp.array(dtype=float),
    act_coef_in: wp.array2d(dtype=wp.vec3),
    ctrl_lo_in: wp.array2d(dtype=float),
    ctrl_hi_in: wp.array2d(dtype=float),
    act: wp.array2d(dtype=int),
    Jp: wp.array3d(dtype=float),
    H: wp.array3d(dtype=float),
    tree: int,
    Lh: wp.array3d(dtype=float),
    tq: wp.array3d(dtype=float),
    Ae: wp.array3d(dtype=float),
    Yt: wp.array3d(dtype=float),
    De: wp.array3d(dtype=float),
    ev: wp.array3d(dtype=float),
    erow: wp.array2d(dtype=int),
    lim: wp.array2d(dtype=int),
):
    """One thread per world that just solved: :func:`_limit_update`; ``go`` says whether it
    solves again."""
    w = wp.tid()
    if not _go(w, step_in, done_in, ctrl_every, lim):
        return
    row = ref_row_in[w]
    lim[w, 2] = _limit_update(
        w, row, mu_in[row], jnt_type, jnt_dofadr, dof_parentid, actuator_trnid, M_mulm_rowadr, M_mulm_col, M_mulm_madr,
        M_in, qfrc_bias_in, qfrc_passive_in, act_coef_in, ctrl_lo_in, ctrl_hi_in, act, Jp, H, Ae, Yt, De, ev, tq, erow, lim,
        max_resolves, tree, Lh,
    )


@wp.kernel
def _qp_finish(
    # Model:
    jnt_type: wp.array(dtype=int),
    jnt_dofadr: wp.array(dtype=int),
    dof_parentid: wp.array(dtype=int),
    actuator_trnid: wp.array(dtype=wp.vec2i),
    M_mulm_rowadr: wp.array(dtype=int),
    M_mulm_col: wp.array(dtype=int),
    M_mulm_madr: wp.array(dtype=int),
    # Data in:
    M_in: wp.array2d(dtype=float),
    qfrc_bias_in: wp.array2d(dtype=float),
    qfrc_passive_in: wp.array2d(dtype=float),
    # In:
    step_in: wp.array(dtype=int),
    nstep_in: wp.array(dtype=int),
    done_in: wp.array(dtype=int),
    ref_row_in: wp.array(dtype=int),
    mu_in: wp.array(dtype=float),
    mass_in: wp.array(dtype=float),
    act_coef_in: wp.array2d(dtype=wp.vec3),
    ctrl_lo_in: wp.array2d(dtype=float),
    ctrl_hi_in: wp.array2d(dtype=float),
    force_per_ctrl_in: wp.array2d(dtype=float),
    w_com: float,
    w_force: float,
    ctrl_every: int,
    max_resolves: int,
    iters: int,
    need_in: wp.array(dtype=wp.vec3),
    act: wp.array2d(dtype=int),
    Jp: wp.array3d(dtype=float),
    H: wp.array3d(dtype=float),
    tree: int,
    Lh: wp.array3d(dtype=float),
    U: wp.array3d(dtype=float),
    # Scratch:
    Ae: wp.array3d(dtype=float),
    Yt: wp.array3d(dtype=float),
    De: wp.array3d(dtype=float),
    Zt: wp.array3d(dtype=float),
    Ls: wp.array3d(dtype=float),
    ev: wp.array3d(dtype=float),
    tq: wp.array3d(dtype=float),
    erow: wp.array2d(dtype=int),
    R: wp.array3d(dtype=float),
    rl: wp.array2d(dtype=float),
    free: wp.array2d(dtype=int),
    idx: wp.array2d(dtype=int),
    Lf: wp.array3d(dtype=float),
    z: wp.array3d(dtype=float),
    lim: wp.array2d(dtype=int),
    # Data out:
    ctrl_out: wp.array2d(dtype=float),
    # Out:
    beta_out: wp.array2d(dtype=float),
    qp_qacc_out: wp.array2d(dtype=float),
    qp_iters_out: wp.array(dtype=int),
    qp_nsat_out: wp.array(dtype=int),
    rec_force_out: wp.array3d(dtype=float),
):
    """Phase 8, one thread per world: the re-solves the parallel rounds left (each serial, same
    helpers and order), then the torques to ``ctrl`` (held between control steps) and the actuator
    forces recorded."""
    w = wp.tid()
    if not _solving(w, step_in, done_in, ctrl_every):
        return
    step = step_in[w]
    row = ref_row_in[w]
    nu = ctrl_out.shape[1]
    nv = Jp.shape[2]
    NB = De.shape[2]
    m = mass_in[row]
    cw = w_com / (m * m)
    mu = mu_in[row]
    need = need_in[w]
    nit = qp_iters_out[w]
    while lim[w, 2] != 0:  # S, Z, the reduced problem, its forces, qacc and the torques, as the round kernels
        ne = lim[w, 0]
        for i in range(ne):
            _schur_row(w, i, Ae, Yt, U, ev, Ls)
        _cholesky(Ls, w, ne)
        for a in range(NB):
            _reduce_col(w, a, ne, mu, cw, need, act, De, Ls, ev, Zt, rl)
        for a in range(NB):
            _r_row(w, a, ne, mu, cw, w_force, act, De, Zt, R)
        nit += _nnqp(w, NB, R, rl, act, iters, beta_out, free, idx, Lf, z)
        _multipliers(w, ne, mu, act, De, beta_out, Ls, ev, z)
        for d in range(nv):
            _qacc_dof(w, d, ne, U, Yt, ev, qp_qacc_out)
        for d in range(nv):
            _tau_dof(w, d, M_mulm_rowadr, M_mulm_col, M_mulm_madr, M_in, qfrc_bias_in, qfrc_passive_in, qp_qacc_out, act, Jp, z, tq)
        lim[w, 2] = _limit_update(
            w, row, mu, jnt_type, jnt_dofadr, dof_parentid, actuator_trnid, M_mulm_rowadr, M_mulm_col, M_mulm_madr,
            M_in, qfrc_bias_in, qfrc_passive_in, act_coef_in, ctrl_lo_in, ctrl_hi_in, act, Jp, H, Ae, Yt, De, ev, tq, erow, lim,
            max_resolves, tree, Lh,
        )
    qp_iters_out[w] = nit
    qp_nsat_out[w] = lim[w, 0] - 6
    for a in range(nu):
        ctrl = wp.clamp(
            _act_ctrl(a, row, actuator_trnid, jnt_type, jnt_dofadr, act_coef_in, tq, w), ctrl_lo_in[row, a], ctrl_hi_in[row, a]
        )
        ctrl_out[w, a] = ctrl
        if step < nstep_in[w]:
            rec_force_out[w, step, a] = ctrl * force_per_ctrl_in[row, a]
