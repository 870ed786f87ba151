"""Joint-based physical-plausibility metrics: PhysDiff / CLoSD and GMD, on joint positions.

These are the numbers text-to-motion papers report, reproduced formula for formula from the public
code so that physproj's values can be compared with published tables:

* ``penetrate``, ``float``, ``skate`` (and their sum ``phys_err``): PhysDiff (Yuan et al., ICCV 2023,
  "PhysDiff: Physics-Guided Human Motion Diffusion Model"), as implemented in CLoSD (Tevet et al.,
  ICLR 2025), ``closd/diffusion_planner/data_loaders/humanml/utils/metrics.py``:
  ``calculate_penetration``, ``calculate_floating``, ``calculate_foot_sliding``.
* ``skate_ratio``: GMD (Karunratanakul et al., ICCV 2023, "Guided Motion Diffusion for Controllable
  Human Motion Synthesis"), ``data_loaders/humanml/utils/metrics.py``: ``calculate_skating_ratio``
  (copied unchanged into CLoSD).

Notation. ``p[t, j]`` is joint ``j``'s position at frame ``t`` (physproj's Z-up frame, metres, floor
``z = 0``; HumanML3D's Y-up height ``y`` is physproj's ``z``), ``h[t] = min_j p[t, j].z`` the lowest
joint's height, ``tol = 0.005`` m, ``T`` the clip length (clips are trimmed to their length first).

* penetrate (mm) = mean_t  1000 * max(0, -(h[t] + tol))
  (CLoSD: ``(lowest + tol).clamp_max(0) * 1000 * -1``: only depth beyond 5 mm counts, minus the 5 mm)
* float (mm) = mean_t  1000 * max(0, h[t] - tol)
* skate (mm) = mean over the ``T - 1`` frame pairs of
  ``1000 * |p[t+1, c].xy - p[t, c].xy|`` if ``p[t, c].z <= tol`` and ``p[t+1, c].z <= tol``, else 0,
  where ``c = argmin_j p[t, j].z`` is the lowest joint at frame ``t`` (the same joint is followed to
  ``t + 1``; ``<=`` as in CLoSD).
* phys_err (mm) = penetrate + float + skate (PhysDiff's "Phys-Err"; CLoSD's code reports the three
  terms, the sum is the paper's definition).
* skate_ratio = (1 / (T - 1)) * #{t : OR_f skating[f, t]} over the foot joints ``f`` (HumanML3D: 10
  L_foot and 11 R_foot), where, with ``fps`` the clip's rate (GMD hard-codes 20, HumanML3D's rate),
  ``v[f, t] = fps * |p[t+1, f].xy - p[t, f].xy|`` (``T - 1`` values),
  ``vbar = scipy.ndimage.uniform_filter1d(v, size=5, mode="constant", origin=0)`` (a centred
  5-sample moving average with zero padding, so the first/last two samples are averaged with zeros;
  5 samples at any rate, as GMD),
  ``contact[f, t] = p[t, f].z < 0.05 and p[t+1, f].z < 0.05`` (strict, as GMD) and
  ``skating[f, t] = contact[f, t] and v[f, t] > 0.5 and vbar[f, t] > 0.5`` (m/s).

Pooling over several clips (:func:`pooled_joint_metrics`) follows CLoSD's evaluation: ``penetrate``
and ``float`` are means over all frames of all clips, ``skate`` the mean over all frame pairs of all
clips (each clip contributes ``T_i - 1``), ``phys_err`` the sum of the three pooled values, and
``skate_ratio`` the mean over clips of the per-clip ratios (CLoSD averages GMD's per-clip ratios).
One deliberate difference: GMD/CLoSD compute ``skate_ratio`` on the padded 196-frame tensor whatever
the clip length; here every metric uses the trimmed clip.

A clip with one frame has no frame pairs: its ``skate`` and ``skate_ratio`` are 0.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
from scipy.ndimage import uniform_filter1d

from ..errors import InputError
from ..motion import Skeleton

__all__ = [
    "CONTACT_TOLERANCE",
    "SKATE_HEIGHT",
    "SKATE_VELOCITY",
    "SKATE_WINDOW",
    "JointFrameMetrics",
    "joint_frame_metrics",
    "joint_metrics",
    "pooled_joint_metrics",
    "foot_joints",
]

#: PhysDiff/CLoSD floor tolerance (m) for penetrate, float and skate.
CONTACT_TOLERANCE = 0.005
#: GMD foot-contact height threshold (m).
SKATE_HEIGHT = 0.05
#: GMD sliding-velocity threshold (m/s).
SKATE_VELOCITY = 0.5
#: GMD moving-average window (samples).
SKATE_WINDOW = 5


class JointFrameMetrics(NamedTuple):
    """Per-frame terms of one clip (what the scalar metrics average).

    Attributes:
        penetrate: ``(T,)`` mm.
        floating: ``(T,)`` mm (the ``float`` metric).
        skate: ``(T-1,)`` mm, per frame pair.
        skating: ``(T-1,)`` bool, GMD's "some foot skates" per frame pair.
    """

    penetrate: np.ndarray
    floating: np.ndarray
    skate: np.ndarray
    skating: np.ndarray


def _check(positions: np.ndarray, fps: float, foot_joints: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
    p = np.asarray(positions, dtype=float)
    if p.ndim != 3 or p.shape[2] != 3 or p.shape[0] < 1 or p.shape[1] < 1:
        raise InputError(None, f"joint positions must be (T, J, 3) with T, J >= 1, got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise InputError(None, "joint positions hold non-finite values")
    if not (np.isfinite(fps) and fps > 0):
        raise InputError(None, f"fps must be positive and finite, got {fps}")
    feet = np.asarray(list(foot_joints), dtype=np.int64).reshape(-1)
    if feet.size == 0:
        raise InputError(None, "no foot joints given for skate_ratio")
    if np.any(feet < 0) or np.any(feet >= p.shape[1]):
        raise InputError(None, f"foot joints {feet.tolist()} out of range for {p.shape[1]} joints")
    return p, feet


def joint_frame_metrics(positions: np.ndarray, fps: float, foot_joints: Sequence[int]) -> JointFrameMetrics:
    """Per-frame PhysDiff/GMD terms of one clip.

    Args:
        positions: ``(T, J, 3)`` joint positions, Z-up, metres, floor ``z = 0`` (already trimmed).
        fps: the clip's frame rate (used by skate_ratio's velocities).
        foot_joints: indices of the foot joints GMD's skate_ratio watches.
    """
    p, feet = _check(positions, fps, foot_joints)
    tol = CONTACT_TOLERANCE
    z = p[..., 2]  # (T, J)
    lowest = z.min(axis=1)
    penetrate = np.maximum(0.0, -(lowest + tol)) * 1000.0
    floating = np.maximum(0.0, lowest - tol) * 1000.0

    # PhysDiff skate: follow the joint that is lowest at t into t + 1.
    c = np.argmin(z[:-1], axis=1)  # (T-1,)
    t = np.arange(len(c))
    z0, z1 = z[t, c], z[t + 1, c]
    step = np.linalg.norm(p[t + 1, c, :2] - p[t, c, :2], axis=-1) * 1000.0
    skate = np.where((z0 <= tol) & (z1 <= tol), step, 0.0)

    # GMD skate_ratio on the foot joints, (F, T-1) arrays.
    if p.shape[0] > 1:
        pf = p[:, feet]  # (T, F, 3)
        vel = (np.linalg.norm(pf[1:, :, :2] - pf[:-1, :, :2], axis=-1) * fps).T  # (F, T-1)
        vel_avg = uniform_filter1d(vel, size=SKATE_WINDOW, axis=-1, mode="constant", origin=0)
        hf = pf[..., 2].T  # (F, T)
        contact = (hf[:, :-1] < SKATE_HEIGHT) & (hf[:, 1:] < SKATE_HEIGHT)
        skating = (contact & (vel > SKATE_VELOCITY) & (vel_avg > SKATE_VELOCITY)).any(axis=0)
    else:
        skating = np.zeros(0, dtype=bool)
    return JointFrameMetrics(penetrate, floating, skate, skating)


def _scalars(frames: Sequence[JointFrameMetrics]) -> dict[str, float]:
    def mean(parts: list[np.ndarray]) -> float:
        a = np.concatenate(parts)
        return float(a.mean()) if a.size else 0.0

    pen = mean([f.penetrate for f in frames])
    flo = mean([f.floating for f in frames])
    ska = mean([f.skate for f in frames])
    ratios = [float(f.skating.mean()) if f.skating.size else 0.0 for f in frames]
    return {
        "penetrate": pen,
        "float": flo,
        "skate": ska,
        "phys_err": pen + flo + ska,
        "skate_ratio": float(np.mean(ratios)),
    }


def joint_metrics(
    positions: np.ndarray, fps: float, foot_joints: Sequence[int], length: int | None = None
) -> dict[str, float]:
    """PhysDiff's penetrate/float/skate/phys_err (mm) and GMD's skate_ratio of one clip.

    Formulas and sources: see the module docstring.

    Args:
        positions: ``(T, J, 3)`` joint positions, Z-up, metres, floor ``z = 0``.
        fps: the clip's frame rate.
        foot_joints: foot joint indices for skate_ratio (HumanML3D: ``(10, 11)``).
        length: trim to the first ``length`` frames (MDM-style padded outputs).

    Returns:
        ``{"penetrate", "float", "skate", "phys_err", "skate_ratio"}``.
    """
    p = np.asarray(positions, dtype=float)
    if length is not None:
        p = p[: int(length)]
    return _scalars([joint_frame_metrics(p, fps, foot_joints)])


def pooled_joint_metrics(
    clips: Sequence[np.ndarray],
    fps: float | Sequence[float],
    foot_joints: Sequence[int],
    lengths: Sequence[int] | None = None,
) -> dict[str, float]:
    """The same metrics over several clips, pooled as CLoSD's evaluation pools them.

    ``penetrate``/``float`` are frame-pooled, ``skate`` pooled over frame pairs, ``phys_err`` their
    sum and ``skate_ratio`` the mean of per-clip ratios (module docstring).

    Args:
        clips: ``(T_i, J, 3)`` arrays.
        fps: one rate for all clips or one per clip.
        foot_joints: foot joint indices (shared skeleton).
        lengths: optional per-clip lengths to trim to.
    """
    clips = list(clips)
    if not clips:
        raise InputError(None, "no clips to pool")
    rates = [float(fps)] * len(clips) if np.isscalar(fps) else [float(f) for f in fps]  # type: ignore[union-attr]
    if len(rates) != len(clips):
        raise InputError(None, f"{len(rates)} frame rates for {len(clips)} clips")
    if lengths is not None and len(lengths) != len(clips):
        raise InputError(None, f"{len(lengths)} lengths for {len(clips)} clips")
    frames = []
    for i, (c, r) in enumerate(zip(clips, rates)):
        c = np.asarray(c, dtype=float)
        if lengths is not None:
            c = c[: int(lengths[i])]
        frames.append(joint_frame_metrics(c, r, foot_joints))
    return _scalars(frames)


def foot_joints(skeleton: Skeleton, positions: np.ndarray | None = None) -> tuple[int, ...]:
    """The joints GMD's skate_ratio watches, chosen from the skeleton.

    Joints whose name contains ``toe`` (case-insensitive); else those containing ``foot``
    (HumanML3D's ``left_foot``/``right_foot``, joints 10 and 11, the SMPL toe-base joints GMD uses);
    else the two lowest leaf joints, by mean height over ``positions (T, J, 3)`` when given, else in
    the rest pose.
    """
    names = [n.lower() for n in skeleton.names]
    for key in ("toe", "foot"):
        hit = tuple(j for j, n in enumerate(names) if key in n)
        if hit:
            return hit
    leaves = [j for j in range(skeleton.num_joints) if not skeleton.children(j)]
    if positions is not None:
        height = np.asarray(positions, dtype=float)[..., 2].mean(axis=0)
    else:
        height = skeleton.rest_positions()[:, 2]
    return tuple(sorted(sorted(leaves, key=lambda j: height[j])[:2]))
