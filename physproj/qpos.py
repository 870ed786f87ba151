"""Helpers on MuJoCo generalised-coordinate trajectories (quaternion-aware)."""

from __future__ import annotations

import mujoco
import numpy as np

from .rotations import quat_canonical, quat_slerp

__all__ = ["resample_qpos", "quat_slerp", "qpos_quat_slices"]


def qpos_quat_slices(model: mujoco.MjModel) -> list[slice]:
    """qpos slices that hold unit quaternions (free joints' and ball joints')."""
    out = []
    for j in range(model.njnt):
        adr = int(model.jnt_qposadr[j])
        t = model.jnt_type[j]
        if t == mujoco.mjtJoint.mjJNT_FREE:
            out.append(slice(adr + 3, adr + 7))
        elif t == mujoco.mjtJoint.mjJNT_BALL:
            out.append(slice(adr, adr + 4))
    return out


def resample_qpos(model: mujoco.MjModel, qpos: np.ndarray, fps_in: float, fps_out: float, n_out: int | None = None) -> np.ndarray:
    """Resample ``qpos (T, nq)`` from ``fps_in`` to ``fps_out``: linear for scalars, slerp for quaternions.

    The output covers the same time span ``[0, (T-1)/fps_in]``; ``n_out`` forces its length
    (times past the end hold the last frame).
    """
    qpos = np.asarray(qpos, float)
    T = qpos.shape[0]
    if n_out is None:
        n_out = int(np.floor((T - 1) / fps_in * fps_out + 1e-9)) + 1
    t = np.arange(n_out) / fps_out * fps_in  # fractional input frame index
    t = np.clip(t, 0, T - 1)
    i0 = np.floor(t).astype(int)
    i1 = np.minimum(i0 + 1, T - 1)
    u = t - i0
    out = qpos[i0] * (1 - u[:, None]) + qpos[i1] * u[:, None]
    for s in qpos_quat_slices(model):
        out[:, s] = quat_slerp(qpos[i0, s], qpos[i1, s], u)
    return out


def canonical_quats(model: mujoco.MjModel, qpos: np.ndarray) -> np.ndarray:
    """Sign-fix every quaternion in ``qpos (T, nq)`` to w >= 0 (for byte-stable outputs)."""
    q = np.array(qpos, float)
    for s in qpos_quat_slices(model):
        q[:, s] = quat_canonical(q[:, s])
    return q
