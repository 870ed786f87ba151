"""Footskate clean-up by leg inverse kinematics: planted feet held on their footprints, the root left alone.

A reference whose planted foot slides cannot be tracked as it is: the simulated foot sticks to the
floor. :func:`~physproj.preprocess.ground_reference` used to cancel the slide by translating the
whole body (the root) by minus the planted feet's slide, integrated over the clip. That removes the
skate but moves everything else: on real mocap, which barely skates, the integrated correction
drifts the path by 12-53 mm on average over 4 s (the grounded reference's own deviation from the
input, session 17), and on generated motion by 0.1-0.35 m.

The clean-up here is the classic one (Kovar, Schreiner, Gleicher, "Footskate cleanup for
motion capture editing", SCA 2002): each stance of each foot gets one footprint, where the foot's
pivot (the material point under it that slides least) sits on average over the stance; in every
stance frame the foot is translated horizontally onto it, keeping its orientation, and the leg's
joints (hip to ankle) are solved for that foot pose by damped least squares on MuJoCo's body
Jacobians. Between stances the offset is eased from one footprint's to the next (or to zero), so
the swing stays smooth; the root and every other joint keep the input's values. What a leg cannot
reach (a slide longer than the leg's slack) stays as a residual, reported per frame.

Offsets per stance (``d`` the pivot's slide integrated from the stance's first frame):
``o(t) = -(d(t) - mean_stance(d))``, so ``o(t + 1) - o(t) = -slide(t)``: the pivot stays put.
"""

from __future__ import annotations

from typing import NamedTuple

import mujoco
import numpy as np

__all__ = ["FootLock", "stance_offsets", "lock_feet", "leg_dofs"]


class FootLock(NamedTuple):
    """Result of :func:`lock_feet`.

    Attributes:
        qpos: ``(T, nq)`` the clip with the legs re-solved (root and other joints untouched).
        offset: ``(T, F, 2)`` horizontal (or ``(T, F, 3)``) foot offsets asked for, m (``foot_bodies`` order).
        residual: ``(T, F)`` foot position error left by the inverse kinematics, m.
    """

    qpos: np.ndarray
    offset: np.ndarray
    residual: np.ndarray


def _ease(s: np.ndarray) -> np.ndarray:
    """Smoothstep on ``[0, 1]`` (zero slope at both ends)."""
    s = np.clip(s, 0.0, 1.0)
    return s * s * (3.0 - 2.0 * s)


def stance_offsets(slide: np.ndarray, planted: np.ndarray, blend: int) -> np.ndarray:
    """Horizontal offsets ``(T, 2)`` that hold one foot's pivot still through each stance.

    Args:
        slide: ``(T-1, 2)`` the pivot's horizontal slide from frame ``t`` to ``t + 1``, m.
        planted: ``(T-1,)`` bool, the pair ``(t, t + 1)`` belongs to a stance.
        blend: frames over which an offset eases to zero after a stance and in before one; a
            gap of at most ``2 blend`` frames eases straight from one stance's offset to the next.
    """
    n = planted.shape[0]
    T = n + 1
    out = np.zeros((T, 2))
    runs: list[tuple[int, int]] = []  # stance frames a..b inclusive
    t = 0
    while t < n:
        if planted[t]:
            a = t
            while t < n and planted[t]:
                t += 1
            runs.append((a, t))
        else:
            t += 1
    ends: list[tuple[int, np.ndarray, int, np.ndarray]] = []
    for a, b in runs:
        d = np.zeros((b - a + 1, 2))
        d[1:] = np.cumsum(slide[a:b], axis=0)
        o = -(d - d.mean(axis=0))
        out[a : b + 1] = o
        ends.append((a, o[0], b, o[-1]))
    blend = max(1, int(blend))
    for i, (a, oa, b, ob) in enumerate(ends):
        # ease out after this stance, into the next one
        nxt = ends[i + 1] if i + 1 < len(ends) else None
        if nxt is not None and nxt[0] - b <= 2 * blend:
            a2, oa2 = nxt[0], nxt[1]
            gap = a2 - b
            s = _ease((np.arange(b + 1, a2) - b) / gap)[:, None]
            out[b + 1 : a2] = ob + (oa2 - ob) * s
            continue
        hi = min(T, b + 1 + blend)
        out[b + 1 : hi] += ob * (1.0 - _ease((np.arange(b + 1, hi) - b) / blend))[:, None]
        if nxt is not None:
            a2, oa2 = nxt[0], nxt[1]
            lo = max(b + 1, a2 - blend)
            out[lo:a2] += oa2 * (1.0 - _ease((a2 - np.arange(lo, a2)) / blend))[:, None]
    if ends:  # ease into the first stance from the clip's start
        a, oa = ends[0][0], ends[0][1]
        lo = max(0, a - blend)
        out[lo:a] += oa * (1.0 - _ease((a - np.arange(lo, a)) / blend))[:, None]
    return out


def leg_dofs(model: mujoco.MjModel, body: int) -> np.ndarray:
    """Dof addresses of the joints from ``body`` up to (not including) the free-jointed root."""

    def free(b: int) -> bool:
        j0, n = int(model.body_jntadr[b]), int(model.body_jntnum[b])
        return any(model.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE for j in range(j0, j0 + n))

    dofs: list[int] = []
    b = int(body)
    while b > 0 and not free(b):
        adr = int(model.body_dofadr[b])
        dofs.extend(range(adr, adr + int(model.body_dofnum[b])))
        b = int(model.body_parentid[b])
    return np.array(sorted(dofs), dtype=int)


def lock_feet(
    model: mujoco.MjModel,
    qpos: np.ndarray,
    foot_bodies: list[int],
    offsets: np.ndarray,
    *,
    iters: int = 20,
    tol: float = 1e-4,
    damping: float = 1e-2,
) -> FootLock:
    """Translate each foot body by ``offsets (T, F, 2)`` (horizontal) or ``(T, F, 3)`` keeping
    its orientation.

    The leg dofs (:func:`leg_dofs`) are solved per frame by damped least squares on the foot's
    6-D pose error (position and orientation), Gauss-Newton steps from the input pose, at most
    ``iters`` per frame and foot, until the position error is below ``tol`` m; the root and all
    other joints keep the input's values. ``qpos (T, nq)`` is not modified.
    """
    q = np.array(qpos, dtype=float)
    T = q.shape[0]
    F = len(foot_bodies)
    offsets = np.asarray(offsets, dtype=float)
    dim = offsets.shape[-1] if offsets.ndim == 3 else 2
    offsets = offsets.reshape(T, F, dim)
    residual = np.zeros((T, F))
    data = mujoco.MjData(model)
    chains = [leg_dofs(model, b) for b in foot_bodies]
    jacp = np.zeros((3, model.nv))
    jacr = np.zeros((3, model.nv))
    v = np.zeros(model.nv)
    for t in range(T):
        if not np.any(np.abs(offsets[t]) > 1e-6):
            continue
        data.qpos[:] = q[t]
        mujoco.mj_kinematics(model, data)
        targets = [(data.xpos[b] + np.r_[offsets[t, f], np.zeros(3 - dim)], data.xmat[b].reshape(3, 3).copy()) for f, b in enumerate(foot_bodies)]
        for f, b in enumerate(foot_bodies):
            if not np.any(np.abs(offsets[t, f]) > 1e-6) or chains[f].size == 0:
                continue
            cols = chains[f]
            p_t, R_t = targets[f]
            for _ in range(iters):
                mujoco.mj_kinematics(model, data)
                mujoco.mj_comPos(model, data)
                e_p = p_t - data.xpos[b]
                if np.linalg.norm(e_p) < tol:
                    break
                Re = R_t @ data.xmat[b].reshape(3, 3).T
                e_r = 0.5 * np.array([Re[2, 1] - Re[1, 2], Re[0, 2] - Re[2, 0], Re[1, 0] - Re[0, 1]])
                mujoco.mj_jacBody(model, data, jacp, jacr, b)
                J = np.vstack([jacp[:, cols], jacr[:, cols]])
                e = np.r_[e_p, e_r]
                v[:] = 0.0
                v[cols] = J.T @ np.linalg.solve(J @ J.T + damping**2 * np.eye(6), e)
                mujoco.mj_integratePos(model, data.qpos, v, 1.0)
            mujoco.mj_kinematics(model, data)
            residual[t, f] = float(np.linalg.norm(p_t - data.xpos[b]))
        q[t] = data.qpos
    return FootLock(q, offsets, residual)
