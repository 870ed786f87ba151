"""Planted feet of position-only clips put flat on the floor (a reference pre-correction).

Joint positions (HumanML3D joints, its 263 features, MDM outputs) fix a foot's direction only by
its ankle -> toe bone, and in generated motion that bone wobbles: a foot that stands still points
5-15 degrees toe-down or rolls onto an edge from one frame to the next. The retargeted humanoid's
foot box then stands on its toes or one edge, its centre of pressure confined to that line, and
the tracker topples over it even where the clip itself is balanced (the 64 samples of
``examples/diffusion_physdiff.py``, session 22: a standing sample whose heel stood 2-3 cm up and
whose other sole hovered tilted stepped off its supports and fell after 2 s).

:func:`level_planted_feet` rotates each planted foot about its ankle (the ankle's ball joint)
by the smallest rotation that makes its sole level (the foot box's local z axis vertical; yaw
kept), with weight

    w = planted * clip((max_tilt - tilt) / ramp, 0, 1),

``planted``: the foot's lowest point within ``height`` of the clip's floor (its 5th percentile)
and its ankle slower than ``speed``; ``tilt``: the sole's angle to the floor. The weight is
blended over ``blend_s`` seconds (Gaussian) so the foot eases into and out of its level pose. A
foot tilted beyond ``max_tilt`` (heel-off, toe-off, a kick) is left as it is; nothing but the two
ankle joints changes, and the ankles stay where they are.

Rotation data (BVH, DeepMimic) measure the foot's orientation and are not levelled
(:func:`physproj.projection.prepare_reference` calls this for position-only clips only).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import NamedTuple

import mujoco
import numpy as np
from scipy.ndimage import gaussian_filter1d

from .errors import UsageError
from .metrics.geometry import lowest_points
from .trackers.reference import kinematics

__all__ = ["LevelledFeet", "level_planted_feet", "DroppedFeet", "drop_standing_feet"]


class LevelledFeet(NamedTuple):
    """Result of :func:`level_planted_feet`.

    Attributes:
        qpos: ``(T, nq)`` the clip with its planted feet levelled.
        weight: ``(T, F)`` how much of each foot's tilt was removed (0-1), feet in ``foot_geoms`` order.
        tilt: ``(T, F)`` each sole's angle to the floor before, degrees.
    """

    qpos: np.ndarray
    weight: np.ndarray
    tilt: np.ndarray


def _ankle(model: mujoco.MjModel, geoms: Sequence[int]) -> tuple[int, int, np.ndarray] | None:
    """``(body, qpos address of its ball joint, sole normal in the body frame)`` of a foot whose
    first geom (the foot box) hangs on a body with one ball joint; None otherwise."""
    box = int(geoms[0])
    body = int(model.geom_bodyid[box])
    j = int(model.body_jntadr[body])
    if model.body_jntnum[body] != 1 or model.jnt_type[j] != mujoco.mjtJoint.mjJNT_BALL:
        return None
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, model.geom_quat[box])
    return body, int(model.jnt_qposadr[j]), R.reshape(3, 3)[:, 2].copy()


def level_planted_feet(
    model: mujoco.MjModel,
    qpos: np.ndarray,
    fps: float,
    foot_geoms: Mapping[str, Sequence[int]] | Sequence[Sequence[int]],
    *,
    height: float = 0.05,
    speed: float = 0.5,
    max_tilt: float = 15.0,
    ramp: float = 10.0,
    blend_s: float = 0.1,
) -> LevelledFeet:
    """Level the soles of planted feet (module docstring).

    Args:
        model: the humanoid; qpos: ``(T, nq)``; fps: its rate.
        foot_geoms: per foot its geoms, the foot box first (``Humanoid.foot_geoms`` or a list).
        height: m above the clip's floor within which a foot's lowest point counts as planted.
        speed: m/s, the ankle's speed below which it counts as planted.
        max_tilt: degrees; soles tilted more are left alone; ``ramp``: degrees over which the
            weight falls from 1 to 0 below ``max_tilt``.
        blend_s: s, the Gaussian blend of the weight in time (0: none).
    """
    for name, v in (("height", height), ("speed", speed), ("max_tilt", max_tilt), ("ramp", ramp), ("blend_s", blend_s), ("fps", fps)):
        if not (np.isfinite(v) and v >= 0) or (name in ("ramp", "fps") and v <= 0):
            raise UsageError(f"level_planted_feet: {name} must be {'> 0' if name in ('ramp', 'fps') else '>= 0'}, got {v}")
    q = np.array(qpos, dtype=float, copy=True)
    if q.ndim != 2 or q.shape[1] != model.nq:
        raise UsageError(f"level_planted_feet: qpos must be (T, {model.nq}), got {q.shape}")
    groups = list(foot_geoms.values()) if isinstance(foot_geoms, Mapping) else list(foot_geoms)
    T, F = q.shape[0], len(groups)
    weight = np.zeros((T, F))
    tilt = np.zeros((T, F))
    if T == 0 or F == 0:
        return LevelledFeet(q, weight, tilt)
    kin = kinematics(model, q)  # body frames, and the geom frames lowest_points reads: one pass
    feet = []
    for f, geoms in enumerate(groups):
        a = _ankle(model, geoms)
        low = lowest_points(model, kin, np.asarray(geoms, dtype=int))[1][..., 2].min(axis=1)
        feet.append((f, a, low))
    floor = float(np.percentile(np.concatenate([low for _, _, low in feet]), 5.0))
    up = np.array([0.0, 0.0, 1.0])
    for f, a, low in feet:
        if a is None:
            continue
        body, adr, n0 = a
        R = kin.xmat[:, body]  # (T, 3, 3)
        n = np.einsum("tij,j->ti", R, n0)  # sole normal, world
        ang = np.arccos(np.clip(n[:, 2], -1.0, 1.0))
        tilt[:, f] = np.degrees(ang)
        planted = ((low - floor) < height) & (_speed(kin.xpos[:, body], fps) < speed)
        w = _blend(planted * np.clip((max_tilt - tilt[:, f]) / ramp, 0.0, 1.0), blend_s, fps)
        weight[:, f] = w
        axis_w = np.cross(n, up)
        nrm = np.linalg.norm(axis_w, axis=1)
        for t in np.flatnonzero((w > 1e-9) & (nrm > 1e-12)):
            # the world rotation about axis_w by w * ang, applied to the body: q <- q * dq with
            # dq about the same axis in the body's frame
            axis_b = R[t].T @ (axis_w[t] / nrm[t])
            half = 0.5 * w[t] * ang[t]
            dq = np.array([np.cos(half), *(np.sin(half) * axis_b)])
            out = np.zeros(4)
            mujoco.mju_mulQuat(out, q[t, adr : adr + 4], dq)
            q[t, adr : adr + 4] = out / np.linalg.norm(out)
    return LevelledFeet(q, weight, tilt)


def _speed(p: np.ndarray, fps: float) -> np.ndarray:
    """``(T,)`` speed of positions ``p (T, k)`` by central differences (the ends copy their neighbours')."""
    T = p.shape[0]
    v = np.zeros(T)
    if T > 2:
        v[1:-1] = np.linalg.norm(p[2:] - p[:-2], axis=1) * fps / 2.0
        v[0], v[-1] = v[1], v[-2]
    return v


def _blend(w: np.ndarray, blend_s: float, fps: float) -> np.ndarray:
    """Weights ``w (T,)`` blended by a Gaussian of ``blend_s`` seconds, kept in [0, 1] (0 s: as they are)."""
    if blend_s > 0 and w.shape[0] > 1:
        return np.clip(gaussian_filter1d(w, blend_s * fps, mode="nearest"), 0.0, 1.0)
    return w


class DroppedFeet(NamedTuple):
    """Result of :func:`drop_standing_feet`.

    Attributes:
        qpos: ``(T, nq)`` the clip with its standing feet on the floor.
        drop: ``(T, F)`` how far each foot was lowered, m (>= 0; feet in ``foot_geoms`` order).
        residual: ``(T, F)`` foot position error the leg inverse kinematics left, m.
    """

    qpos: np.ndarray
    drop: np.ndarray
    residual: np.ndarray


def drop_standing_feet(
    model: mujoco.MjModel,
    qpos: np.ndarray,
    fps: float,
    foot_geoms: Mapping[str, Sequence[int]] | Sequence[Sequence[int]],
    *,
    height: float = 0.05,
    speed: float = 0.5,
    blend_s: float = 0.05,
) -> DroppedFeet:
    """Lower each standing foot that hovers above the floor (z = 0) onto it by leg inverse kinematics.

    The floor fix of :func:`~physproj.preprocess.ground_reference` moves the whole body, so it
    can put one standing foot on the floor, not two: in generated motion the other foot of a
    double stance often hovers 2-5 cm up (MDM's "float"), and the simulated humanoid, which
    cannot stand on air, stands on one leg and topples (the diffusion example's samples,
    session 24). Here a foot whose lowest point is within ``height`` of the floor and whose
    ankle is slower than ``speed`` counts as standing; its ankle body is translated down by its
    lowest point's height, weighted by that flag blended over ``blend_s`` seconds (Gaussian),
    with the leg's joints re-solved (:func:`~physproj.footlock.lock_feet`, orientation kept); the
    root and every other joint keep their values. A foot below the floor is not raised; a leg
    that cannot reach (straight: the solve misses by more than a quarter of the drop + 2 mm)
    keeps its pose in that frame (``drop`` 0 there).
    """
    for name, v in (("height", height), ("speed", speed), ("blend_s", blend_s), ("fps", fps)):
        if not (np.isfinite(v) and v >= 0) or (name == "fps" and v <= 0):
            raise UsageError(f"drop_standing_feet: {name} must be {'> 0' if name == 'fps' else '>= 0'}, got {v}")
    q = np.asarray(qpos, dtype=float)
    if q.ndim != 2 or q.shape[1] != model.nq:
        raise UsageError(f"drop_standing_feet: qpos must be (T, {model.nq}), got {q.shape}")
    from .footlock import leg_dofs, lock_feet

    groups = list(foot_geoms.values()) if isinstance(foot_geoms, Mapping) else list(foot_geoms)
    T, F = q.shape[0], len(groups)
    kin = kinematics(model, q)  # body frames, and the geom frames lowest_points reads
    drop = np.zeros((T, F))
    bodies = []
    for f, grp in enumerate(groups):
        g = np.asarray(grp, dtype=int)
        z = lowest_points(model, kin, g)[1][..., 2].min(axis=1)
        body = int(model.geom_bodyid[g[0]])
        bodies.append(body)
        standing = (z < height) & (_speed(kin.xpos[:, body, :2], fps) < speed)
        drop[:, f] = np.clip(z, 0.0, None) * _blend(standing.astype(float), blend_s, fps)
    offsets = np.zeros((T, F, 3))
    offsets[..., 2] = -drop
    lock = lock_feet(model, q, bodies, offsets)
    out, residual = lock.qpos, lock.residual
    # A straight leg cannot lower its foot (and damped least squares at that singularity wanders):
    # where the inverse kinematics missed by more than a quarter of the drop, the leg keeps its pose.
    missed = residual > 0.25 * drop + 0.002
    for f in np.flatnonzero(missed.any(axis=0)):
        cols = _joint_qpos(model, leg_dofs(model, bodies[f]))
        rows = np.flatnonzero(missed[:, f])
        out[np.ix_(rows, cols)] = q[np.ix_(rows, cols)]
        drop[rows, f] = 0.0
        residual[rows, f] = 0.0
    return DroppedFeet(out, drop, residual)


def _joint_qpos(model: mujoco.MjModel, dofs: np.ndarray) -> np.ndarray:
    """qpos addresses of the joints that own ``dofs``."""
    width = {int(mujoco.mjtJoint.mjJNT_FREE): 7, int(mujoco.mjtJoint.mjJNT_BALL): 4}
    cols: set[int] = set()
    for j in {int(model.dof_jntid[d]) for d in dofs}:
        a = int(model.jnt_qposadr[j])
        cols.update(range(a, a + width.get(int(model.jnt_type[j]), 1)))
    return np.array(sorted(cols), dtype=int)
