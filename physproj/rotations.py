"""Quaternion helpers. Convention: unit quaternions ``wxyz``, arrays shaped ``(..., 4)``.

Rotation matrices act on column vectors: ``v_parent = R @ v_child``.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

__all__ = [
    "quat_identity",
    "quat_normalize",
    "quat_mul",
    "quat_conj",
    "quat_rotate",
    "quat_to_matrix",
    "matrix_to_quat",
    "quat_from_euler",
    "quat_to_euler",
    "quat_canonical",
    "quat_angle",
    "quat_slerp",
    "Y_UP_TO_Z_UP",
]

# Maps a Y-up right-handed frame (x right, y up, z forward) to Z-up (x right, y back... ) as a
# proper rotation: (x, y, z) -> (x, -z, y). 90 degrees about +x.
Y_UP_TO_Z_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


def quat_identity(shape: tuple[int, ...] = ()) -> np.ndarray:
    q = np.zeros((*shape, 4))
    q[..., 0] = 1.0
    return q


def quat_normalize(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=float)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    return q / np.where(n > 0, n, 1.0)


def quat_canonical(q: np.ndarray) -> np.ndarray:
    """Sign-fix so that w >= 0 (q and -q are the same rotation)."""
    q = np.asarray(q, dtype=float)
    return np.where(q[..., :1] < 0, -q, q)


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a * b`` (apply b, then a)."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def quat_conj(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=float)
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def quat_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vectors ``v (..., 3)`` by quaternions ``q (..., 4)``."""
    q = np.asarray(q, dtype=float)
    v = np.asarray(v, dtype=float)
    w = q[..., :1]
    u = q[..., 1:]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def _xyzw(q: np.ndarray) -> np.ndarray:
    return np.concatenate([q[..., 1:], q[..., :1]], axis=-1)


def _wxyz(q: np.ndarray) -> np.ndarray:
    return np.concatenate([q[..., 3:], q[..., :3]], axis=-1)


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=float)
    flat = q.reshape(-1, 4)
    m = Rotation.from_quat(_xyzw(flat)).as_matrix()
    return m.reshape(*q.shape[:-1], 3, 3)


def matrix_to_quat(m: np.ndarray) -> np.ndarray:
    m = np.asarray(m, dtype=float)
    flat = m.reshape(-1, 3, 3)
    q = _wxyz(Rotation.from_matrix(flat).as_quat())
    return quat_canonical(q.reshape(*m.shape[:-2], 4))


def quat_from_euler(order: str, angles_deg: np.ndarray) -> np.ndarray:
    """Intrinsic Euler angles as BVH uses them: ``order`` like ``"ZYX"`` (uppercase = intrinsic).

    ``angles_deg (..., 3)`` in the order the letters give.
    """
    a = np.asarray(angles_deg, dtype=float)
    flat = a.reshape(-1, 3)
    q = _wxyz(Rotation.from_euler(order.upper(), flat, degrees=True).as_quat())
    return q.reshape(*a.shape[:-1], 4)


def quat_to_euler(order: str, q: np.ndarray) -> np.ndarray:
    """Inverse of :func:`quat_from_euler`; degrees, ``(..., 3)``."""
    q = np.asarray(q, dtype=float)
    flat = q.reshape(-1, 4)
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # gimbal lock warnings: the result is still a valid decomposition
        e = Rotation.from_quat(_xyzw(flat)).as_euler(order.upper(), degrees=True)
    return e.reshape(*q.shape[:-1], 3)


def quat_angle(q: np.ndarray) -> np.ndarray:
    """Rotation angle in radians, in [0, pi]."""
    q = quat_canonical(quat_normalize(q))
    return 2.0 * np.arctan2(np.linalg.norm(q[..., 1:], axis=-1), q[..., 0])


def quat_slerp(q0: np.ndarray, q1: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Spherical interpolation of unit quaternions ``(..., 4)`` at fractions ``u (...)`` (shortest arc).

    Near-identical quaternions (sin(theta) ~ 0) fall back to linear interpolation, exact to O(theta^2).
    """
    q0 = quat_normalize(q0)
    q1 = quat_normalize(q1)
    u = np.asarray(u, float)[..., None]
    d = np.sum(q0 * q1, axis=-1, keepdims=True)
    q1 = np.where(d < 0, -q1, q1)
    d = np.abs(d)
    theta = np.arccos(np.clip(d, -1.0, 1.0))
    s = np.sin(theta)
    small = s < 1e-9
    safe = np.where(small, 1.0, s)
    w0 = np.where(small, 1.0 - u, np.sin((1.0 - u) * theta) / safe)
    w1 = np.where(small, u, np.sin(u * theta) / safe)
    return quat_normalize(w0 * q0 + w1 * q1)
