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

__all__ = ["rotations_from_positions", "with_rotations", "retarget_error", "RetargetError"]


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
