"""Motion <-> humanoid qpos trajectories.

Rotation data maps directly (the humanoid's body frames are the skeleton's joint frames in the rest
pose, so a ball joint's quaternion is the joint's local rotation).

Position-only data (HumanML3D joints, MDM outputs) goes through inverse kinematics:

1. *Analytic bone alignment* per frame. A joint with one child gets the smallest rotation that
   turns its rest bone (in the parent's current frame) onto the observed bone: the swing, with zero
   twist about the bone (twist regularisation: twist is unobservable from positions). A joint with
   several children (pelvis, chest) gets the weighted Kabsch fit of its rest bones onto the observed
   ones. Leaf joints keep zero local rotation.
2. *Temporal smoothing*: the local quaternions (sign-aligned along time) are filtered with a
   Gaussian of ``smooth_sigma`` frames and renormalised; 0 disables it.

Step 1 reproduces every bone direction exactly; what remains in the round trip
motion -> qpos -> motion is the difference between the data's per-frame bone lengths and the
humanoid's (median) ones, which :func:`retarget_error` reports.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from scipy.ndimage import gaussian_filter1d

from .motion import Motion, Skeleton
from .rotations import matrix_to_quat, quat_canonical, quat_conj, quat_identity, quat_mul, quat_normalize, quat_rotate

__all__ = ["rotations_from_positions", "with_rotations", "retarget_error", "RetargetError", "solve_ik", "IKResult", "fit_branch_offsets"]


class RetargetError(NamedTuple):
    """Round-trip error motion -> rotations -> FK positions, metres."""

    mean: float
    max: float


def _swing(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Smallest rotation (T, 4) turning unit vectors a (T, 3) onto b (T, 3)."""
    a = a / np.maximum(np.linalg.norm(a, axis=-1, keepdims=True), 1e-12)
    b = b / np.maximum(np.linalg.norm(b, axis=-1, keepdims=True), 1e-12)
    c = np.cross(a, b)
    d = np.sum(a * b, axis=-1)
    q = np.concatenate([(1.0 + d)[:, None], c], axis=-1)
    # Opposite vectors: rotate pi about any axis orthogonal to a.
    opp = d < -1.0 + 1e-9
    if np.any(opp):
        ax = np.cross(a[opp], np.array([1.0, 0.0, 0.0]))
        bad = np.linalg.norm(ax, axis=-1) < 1e-6
        ax[bad] = np.cross(a[opp][bad], np.array([0.0, 1.0, 0.0]))
        q[opp] = np.concatenate([np.zeros((int(opp.sum()), 1)), ax], axis=-1)
    return quat_normalize(q)


def _kabsch(src: np.ndarray, dst: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Rotations (T, 4) best mapping src (K, 3) vectors onto dst (T, K, 3), weights (K,)."""
    H = np.einsum("k,ki,tkj->tij", w, src, dst)
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(np.einsum("tij,tjk->tik", U, Vt)))
    D = np.zeros((len(d), 3, 3))
    D[:, 0, 0] = 1.0
    D[:, 1, 1] = 1.0
    D[:, 2, 2] = d
    R = np.einsum("tji,tjk,tlk->til", Vt, D, U)  # V D U^T
    return matrix_to_quat(R)


def rotations_from_positions(
    skeleton: Skeleton, positions: np.ndarray, smooth_sigma: float = 1.0
) -> tuple[np.ndarray, np.ndarray]:
    """Root positions ``(T, 3)`` and local rotations ``(T, J, 4)`` explaining ``positions (T, J, 3)``."""
    P = np.asarray(positions, float)
    T, J = P.shape[:2]
    parents = skeleton.parents
    off = skeleton.offsets
    children = [skeleton.children(j) for j in range(J)]
    grot = np.zeros((T, J, 4))
    local = quat_identity((T, J))
    for j in range(J):
        p = parents[j]
        parent_g = quat_identity((T,)) if p < 0 else grot[:, p]
        kids = [c for c in children[j] if np.linalg.norm(off[c]) > 1e-9]
        if not kids:
            grot[:, j] = parent_g
            continue
        if len(kids) == 1 and p >= 0:
            c = kids[0]
            rest = quat_rotate(parent_g, np.broadcast_to(off[c], (T, 3)))
            g = quat_mul(_swing(rest, P[:, c] - P[:, j]), parent_g)
        else:
            src = off[kids]  # (K, 3) rest bones in the joint's own frame
            dst = P[:, kids] - P[:, j : j + 1]  # (T, K, 3)
            if len(kids) == 1:
                # The root with a single child: swing from the world rest direction.
                g = _swing(np.broadcast_to(src[0], (T, 3)), dst[:, 0])
            else:
                w = 1.0 / np.maximum(np.linalg.norm(src, axis=-1), 1e-3)
                g = _kabsch(src, dst, w)
        grot[:, j] = g
        local[:, j] = quat_mul(quat_conj(parent_g), g)
    local = quat_canonical(local)
    if smooth_sigma > 0 and T > 2:
        # Sign-align along time so filtering does not cross the q / -q cut.
        for j in range(J):
            q = local[:, j]
            for t in range(1, T):
                if np.dot(q[t], q[t - 1]) < 0:
                    q[t] = -q[t]
            local[:, j] = quat_normalize(gaussian_filter1d(q, smooth_sigma, axis=0, mode="nearest"))
    root = int(np.nonzero(parents < 0)[0][0])
    return P[:, root].copy(), local


def with_rotations(motion: Motion, smooth_sigma: float = 1.0) -> Motion:
    """``motion`` with rotations: unchanged if it has them, else solved by :func:`rotations_from_positions`.

    The returned motion's ``positions`` are the FK of the solved rotations on the skeleton's bone
    lengths; ``meta['ik_source_positions']`` is not kept (the input motion still holds them).
    """
    if motion.has_rotations:
        return motion
    root_pos, rot = rotations_from_positions(motion.skeleton, motion.positions, smooth_sigma)
    return Motion.from_rotations(motion.skeleton, motion.fps, root_pos, rot, meta=motion.meta)


def retarget_error(motion: Motion, solved: Motion) -> RetargetError:
    d = np.linalg.norm(motion.positions - solved.positions, axis=-1)
    return RetargetError(float(d.mean()), float(d.max()))


class IKResult(NamedTuple):
    """Position-only data fitted onto a humanoid.

    Attributes:
        qpos: ``(T, nq)`` humanoid trajectory.
        error_mean: mean joint position error, m.
        error_max: max joint position error, m.
    """

    qpos: np.ndarray
    error_mean: float
    error_max: float


def solve_ik(humanoid, motion: Motion, *, iters: int = 6, posture: float = 1e-2, smooth: float = 1e-2, damping: float = 1e-4) -> IKResult:
    """Fit the humanoid to ``motion.positions`` by damped Gauss-Newton on joint positions.

    Per frame, minimise ``sum_j |x_j(q) - p_j|^2 + posture |q - q_a|^2 + smooth |q - q_prev|^2``
    where ``q_a`` is the analytic bone-alignment solution (:func:`rotations_from_positions`: zero
    twist about the bones, the twist regulariser) and ``q_prev`` the previous frame's solution
    (temporal smoothness; it is also the warm start). Differences of configurations are taken in
    MuJoCo's tangent space (``mj_differentiatePos``), steps applied with ``mj_integratePos``.
    The analytic solution reproduces bone *directions* exactly; the least-squares pass trades
    them for *positions* where the data's bone lengths differ from the humanoid's.
    """
    import mujoco

    model = humanoid.model
    data = mujoco.MjData(model)
    q_a = humanoid.qpos_from_motion(with_rotations(motion))
    P = motion.positions
    T = P.shape[0]
    bodies = np.asarray(humanoid.body_of_joint)
    js = np.nonzero(bodies >= 0)[0]
    bs = bodies[js]
    target = P[:, js]  # (T, K, 3)
    nv = model.nv
    jac = np.zeros((3, nv))
    out = np.zeros_like(q_a)
    dq_a = np.zeros(nv)
    dq_p = np.zeros(nv)
    err_all = np.zeros((T, len(js)))
    for t in range(T):
        q = (out[t - 1] if t > 0 else q_a[0]).copy()
        if t > 0:
            # Carry the analytic frame-to-frame change so the warm start moves with the data.
            step = np.zeros(nv)
            mujoco.mj_differentiatePos(model, step, 1.0, q_a[t - 1], q_a[t])
            mujoco.mj_integratePos(model, q, step, 1.0)
        for _ in range(iters):
            data.qpos[:] = q
            mujoco.mj_kinematics(model, data)
            mujoco.mj_comPos(model, data)
            r = (target[t] - data.xpos[bs]).reshape(-1)
            Jm = np.zeros((3 * len(bs), nv))
            for k, b in enumerate(bs):
                mujoco.mj_jacBody(model, data, jac, None, int(b))
                Jm[3 * k : 3 * k + 3] = jac
            mujoco.mj_differentiatePos(model, dq_a, 1.0, q, q_a[t])
            H = Jm.T @ Jm + (posture + damping) * np.eye(nv)
            g = Jm.T @ r + posture * dq_a
            if t > 0:
                mujoco.mj_differentiatePos(model, dq_p, 1.0, q, out[t - 1])
                H += smooth * np.eye(nv)
                g += smooth * dq_p
            dq = np.linalg.solve(H, g)
            mujoco.mj_integratePos(model, q, dq, 1.0)
            if np.linalg.norm(dq) < 1e-6:
                break
        mujoco.mj_normalizeQuat(model, q)
        out[t] = q
        data.qpos[:] = q
        mujoco.mj_kinematics(model, data)
        err_all[t] = np.linalg.norm(target[t] - data.xpos[bs], axis=-1)
    return IKResult(out, float(err_all.mean()), float(err_all.max()))


def fit_branch_offsets(skeleton: Skeleton, positions: np.ndarray) -> Skeleton:
    """``skeleton`` with the rest offsets of branching joints' children fitted to ``positions``.

    A joint with several children (pelvis, upper spine) is rigid in the humanoid, but position
    data fixes the relative geometry of its children (hip width, how far the hips sit below and
    behind the spine). Its orientation per frame is the Kabsch fit of the rest offsets onto the
    data; the children's data vectors, taken into that frame, have a median over frames, which
    becomes their offset (scaled to the median bone length). Two passes settle the fit. The rest
    pose stays close to the original one, so joint ranges keep their meaning.
    """
    P = np.asarray(positions, float)
    off = skeleton.offsets.copy()
    for _ in range(2):
        for j in range(skeleton.num_joints):
            kids = [c for c in skeleton.children(j) if np.linalg.norm(off[c]) > 1e-9]
            if len(kids) < 2:
                continue
            src = off[kids]
            dst = P[:, kids] - P[:, j : j + 1]
            w = 1.0 / np.maximum(np.linalg.norm(src, axis=-1), 1e-3)
            R = quat_to_matrix_safe(_kabsch(src, dst, w))  # (T, 3, 3)
            local = np.einsum("tji,tkj->tki", R, dst)  # R^T dst
            med = np.median(local, axis=0)
            L = np.median(np.linalg.norm(dst, axis=-1), axis=0)
            off[kids] = med / np.maximum(np.linalg.norm(med, axis=-1, keepdims=True), 1e-9) * L[:, None]
    off = _fit_foot_slope(skeleton, off, P)
    return Skeleton(skeleton.names, skeleton.parents, off, skeleton.end_site)


def _fit_foot_slope(skeleton: Skeleton, off: np.ndarray, P: np.ndarray) -> np.ndarray:
    """Tilt each rest foot bone (ankle -> toe) to the data's planted slope.

    The humanoid's sole is flat in the rest pose; if the rest foot bone is level but planted
    feet in the data slope down from ankle to toe, the IK tilts the box and its heel digs in.
    Foot bones are the last non-trivial bones of the downward leg chains (the lowest leaf joints).
    """
    from .metrics import foot_joints

    try:
        toes = list(foot_joints(skeleton, P))
    except Exception:  # no recognisable feet: nothing to fit
        return off
    for t in toes:
        a = int(skeleton.parents[t])
        if a < 0 or np.linalg.norm(off[t]) < 1e-6:
            continue
        v = P[:, t] - P[:, a]
        z = P[:, t, 2]
        planted = z <= np.percentile(z, 5) + 0.02
        if planted.sum() < 1:
            continue
        horiz = np.median(np.linalg.norm(v[planted, :2], axis=-1))
        drop = np.median(v[planted, 2])
        f = off[t].copy()
        f[2] = 0.0
        if np.linalg.norm(f) < 1e-6:
            continue
        f /= np.linalg.norm(f)
        new = f * horiz + np.array([0.0, 0.0, drop])
        off[t] = new / max(np.linalg.norm(new), 1e-9) * np.linalg.norm(off[t])
    return off


def quat_to_matrix_safe(q: np.ndarray) -> np.ndarray:
    from .rotations import quat_to_matrix

    return quat_to_matrix(quat_normalize(q))
