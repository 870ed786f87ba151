"""What a diff shows, on one timeline: both motions resampled onto ``before``'s frames.

Every plot and render reads a :class:`DiffScene`, so the filmstrip, the video and the per-frame
plots agree frame for frame. ``after`` may have another length or rate than ``before`` (a
simulation often runs at its own rate): its frame for ``before``'s time ``t`` is interpolated
linearly (positions) or taken from the nearest frame (qpos, contacts: quaternions and booleans
do not interpolate linearly); times past its end hold its last frame.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import UsageError
from ..motion import Motion, Skeleton
from .geometry import Humanoid, humanoid_poses
from .names import is_foot, joint_side

__all__ = [
    "FootGroup",
    "Track",
    "DiffScene",
    "foot_groups",
    "detect_contacts",
    "resample_linear",
    "resample_nearest",
    "prepare",
    "CONTACT_HEIGHT_MARGIN",
    "CONTACT_SPEED",
]

#: A foot joint touches the floor when it is at most this much higher than in the standing rest
#: pose (metres) ...
CONTACT_HEIGHT_MARGIN = 0.05
#: ... and moves horizontally slower than this (m/s). Same spirit as HumanML3D's foot-contact labels.
CONTACT_SPEED = 0.5

@dataclass(frozen=True)
class FootGroup:
    """The joints of one foot (``name`` is ``"left"``, ``"right"`` or a joint name)."""

    name: str
    joints: tuple[int, ...]


@dataclass(frozen=True, eq=False)
class Track:
    """One motion on the common timeline (``T`` = ``before``'s frame count).

    Attributes:
        label: ``"before"`` or ``"after"``.
        skeleton: the motion's own skeleton (its ``parents`` give the tube figure's edges).
        positions: ``(T, J, 3)`` joint positions, metres, Z-up.
        feet: the foot groups of ``skeleton``.
        contacts: ``(T, G)`` bool, one column per foot group.
        qpos: ``(T, nq)`` humanoid pose per frame, or None (then the skeleton is drawn).
        geom_xpos: ``(T, G', 3)`` drawn humanoid geoms' positions, or None.
        geom_xmat: ``(T, G', 3, 3)`` their orientations, or None.
        lowest: ``(T,)`` z of the lowest body point: the humanoid's lowest geom surface point when
            qpos is given, else the lowest joint.
    """

    label: str
    skeleton: Skeleton
    positions: np.ndarray
    feet: tuple[FootGroup, ...]
    contacts: np.ndarray
    qpos: np.ndarray | None
    geom_xpos: np.ndarray | None
    geom_xmat: np.ndarray | None
    lowest: np.ndarray

    @property
    def root(self) -> np.ndarray:
        """``(T, 3)`` root joint path."""
        return self.positions[:, 0]


@dataclass(frozen=True, eq=False)
class DiffScene:
    """Both motions on ``before``'s timeline, plus what the plots need.

    Attributes:
        fps: ``before``'s frame rate.
        times: ``(T,)`` seconds.
        before, after: the two tracks.
        humanoid: the humanoid geometry when one was given, else None.
        body_height: a typical standing height of ``before`` (metres), to scale radii and cameras.
        root_force_before, root_force_after: ``(T,)`` N, or None.
        title: report title.
        after_fps: ``after``'s own rate, ``after_frames``: its own frame count (for the summary).
    """

    fps: float
    times: np.ndarray
    before: Track
    after: Track
    humanoid: Humanoid | None
    body_height: float
    root_force_before: np.ndarray | None
    root_force_after: np.ndarray | None
    title: str
    after_fps: float
    after_frames: int

    @property
    def num_frames(self) -> int:
        return len(self.times)

    def matched_joints(self) -> tuple[tuple[str, ...], np.ndarray, np.ndarray]:
        """Joints present in both motions: ``(names, before indices, after indices)``.

        Same joint count and names -> all joints in order; otherwise the joints with equal names;
        if no names match but the counts agree, joints are paired by index.
        """
        sb, sa = self.before.skeleton, self.after.skeleton
        if sb.names == sa.names or (sb.num_joints == sa.num_joints and not set(sb.names) & set(sa.names)):
            idx = np.arange(sb.num_joints)
            return sb.names, idx, idx
        common = [n for n in sb.names if n in sa.names]
        return (
            tuple(common),
            np.array([sb.index(n) for n in common], dtype=int),
            np.array([sa.index(n) for n in common], dtype=int),
        )

    def deviation(self) -> tuple[tuple[str, ...], np.ndarray]:
        """Per-joint distance between before and after: ``(names, (T, K) metres)``."""
        names, ib, ia = self.matched_joints()
        d = np.linalg.norm(self.before.positions[:, ib] - self.after.positions[:, ia], axis=-1)
        return names, d


# ---------------------------------------------------------------------------------- feet & contacts


def foot_groups(skeleton: Skeleton, positions: np.ndarray | None = None) -> tuple[FootGroup, ...]:
    """The feet of a skeleton, left first, then right, then any foot joint of unknown side.

    Foot joints are those named like a foot (``foot``, ``toe``, ``ankle``, ``heel``). A skeleton
    without such names gets one group per leaf joint in the lowest quarter of its height
    (``positions (T, J, 3)``, when given, decides the height; else the rest pose).
    """
    J = skeleton.num_joints
    feet = [j for j in range(J) if is_foot(skeleton.names[j])]
    if feet:
        groups: dict[str, list[int]] = {}
        for j in feet:
            side = joint_side(skeleton.names[j]) or skeleton.names[j]
            groups.setdefault(side, []).append(j)
        order = [k for k in ("left", "right") if k in groups] + [k for k in groups if k not in ("left", "right")]
        return tuple(FootGroup(k, tuple(groups[k])) for k in order)
    z = np.median(positions[..., 2], axis=0) if positions is not None else skeleton.rest_positions()[:, 2]
    leaves = [j for j in range(J) if not skeleton.children(j) and j != 0]
    span = float(np.ptp(z)) if J > 1 else 0.0
    low = [j for j in leaves if z[j] <= z.min() + 0.25 * span]
    return tuple(FootGroup(skeleton.names[j], (j,)) for j in low)


def _rest_heights(skeleton: Skeleton, positions: np.ndarray) -> np.ndarray:
    """``(J,)`` each joint's height above the sole when standing (rest pose, or the clip's own lows)."""
    rz = skeleton.rest_positions()[:, 2]
    if np.ptp(rz) >= 0.3:  # a real standing rest pose
        return np.clip(rz - rz.min(), 0.0, 0.25)
    # position-only data without offsets: the joint's usual low point above the clip's usual low point
    z = positions[..., 2]
    return np.clip(np.percentile(z, 5, axis=0) - np.percentile(z.min(axis=1), 5), 0.0, 0.25)


def detect_contacts(motion: Motion, feet: tuple[FootGroup, ...]) -> np.ndarray:
    """``(T, G)`` bool foot contacts of ``motion`` at its own rate, by height and horizontal speed.

    A joint is in contact when ``z <= rest height + CONTACT_HEIGHT_MARGIN`` and its horizontal speed
    (central differences) is below ``CONTACT_SPEED``; a foot when any of its joints is.
    """
    pos = motion.positions
    T = pos.shape[0]
    h = _rest_heights(motion.skeleton, pos)
    if T > 1:
        vel = np.gradient(pos[..., :2], axis=0) * motion.fps
    else:
        vel = np.zeros_like(pos[..., :2])
    speed = np.linalg.norm(vel, axis=-1)
    joint_contact = (pos[..., 2] <= h + CONTACT_HEIGHT_MARGIN) & (speed < CONTACT_SPEED)
    out = np.zeros((T, len(feet)), bool)
    for g, grp in enumerate(feet):
        out[:, g] = joint_contact[:, list(grp.joints)].any(axis=1)
    return out


# ---------------------------------------------------------------------------------- resampling


def _source_index(n_src: int, fps_src: float, times: np.ndarray) -> np.ndarray:
    return np.clip(np.asarray(times, float) * fps_src, 0.0, n_src - 1)


def resample_linear(values: np.ndarray, fps_src: float, times: np.ndarray) -> np.ndarray:
    """``values (N, ...)`` sampled at ``fps_src`` -> ``(len(times), ...)``, linear, held past the ends."""
    values = np.asarray(values, float)
    f = _source_index(len(values), fps_src, times)
    i0 = np.floor(f).astype(int)
    i1 = np.minimum(i0 + 1, len(values) - 1)
    w = (f - i0).reshape((-1,) + (1,) * (values.ndim - 1))
    return values[i0] * (1.0 - w) + values[i1] * w


def resample_nearest(values: np.ndarray, fps_src: float, times: np.ndarray) -> np.ndarray:
    """Nearest source frame for each time (qpos, booleans)."""
    values = np.asarray(values)
    i = np.rint(_source_index(len(values), fps_src, times)).astype(int)
    return values[i]


# ---------------------------------------------------------------------------------- preparation


def _contacts(arg: Any, motion: Motion, feet: tuple[FootGroup, ...], times: np.ndarray, label: str) -> np.ndarray:
    T, Tm, G, J = len(times), motion.num_frames, len(feet), motion.skeleton.num_joints
    if arg is None:
        return resample_nearest(detect_contacts(motion, feet), motion.fps, times).reshape(T, G)
    if isinstance(arg, Mapping):
        cols = []
        for grp in feet:
            keys = [grp.name] + [motion.skeleton.names[j] for j in grp.joints]
            found = [np.asarray(arg[k], bool).reshape(-1) for k in keys if k in arg]
            cols.append(np.any(found, axis=0) if found else None)
        n = next((len(c) for c in cols if c is not None), None)
        if n is None:
            raise UsageError(
                f"contacts_{label}: no key names a foot; use foot names "
                f"{', '.join(g.name for g in feet) or '(none found)'} or foot joint names"
            )
        arr = np.stack([np.zeros(n, bool) if c is None else c for c in cols], axis=1)
    else:
        arr = np.asarray(arg)
        if arr.dtype.kind not in "biuf":
            raise UsageError(f"contacts_{label} must be a boolean array, got dtype {arr.dtype}")
        arr = arr.astype(bool)
        if arr.ndim == 1:
            arr = arr[:, None]
        if arr.ndim != 2:
            raise UsageError(f"contacts_{label} must be (T, feet) or (T, joints), got shape {arr.shape}")
        if arr.shape[1] == J and J != G:
            arr = np.stack([arr[:, list(g.joints)].any(axis=1) for g in feet], axis=1).reshape(len(arr), G)
        elif arr.shape[1] != G:
            raise UsageError(
                f"contacts_{label} has {arr.shape[1]} columns; expected {G} (feet: "
                f"{', '.join(g.name for g in feet)}) or {J} (joints)"
            )
    if len(arr) == Tm:
        return resample_nearest(arr, motion.fps, times)
    if len(arr) == T:
        return arr
    raise UsageError(f"contacts_{label} has {len(arr)} frames; the {label} motion has {Tm} (the diff timeline {T})")


def _qpos_rate(qpos: np.ndarray, motion: Motion, from_motion: bool) -> float:
    if from_motion and motion.qpos_fps:
        return float(motion.qpos_fps)
    if len(qpos) == motion.num_frames:
        return motion.fps
    if motion.qpos_fps:
        return float(motion.qpos_fps)
    return len(qpos) / motion.duration  # assume it spans the clip


def _qpos(arg: Any, motion: Motion, humanoid: Humanoid | None, times: np.ndarray, label: str) -> np.ndarray | None:
    if humanoid is None:
        if arg is not None:
            raise UsageError(f"{label}_qpos needs a humanoid (humanoid=...) to draw it")
        return None
    from_motion = arg is None
    if from_motion:
        if motion.qpos is None or motion.qpos.shape[1] != humanoid.model.nq:
            return None
        arg = motion.qpos
    q = np.asarray(arg, float)
    if q.ndim != 2 or q.shape[1] != humanoid.model.nq or len(q) == 0:
        raise UsageError(f"{label}_qpos must be (T, {humanoid.model.nq}) for this humanoid, got shape {q.shape}")
    if not np.all(np.isfinite(q)):
        raise UsageError(f"{label}_qpos holds non-finite values")
    return resample_nearest(q, _qpos_rate(q, motion, from_motion), times)


def _force(arg: Any, T: int, label: str) -> np.ndarray | None:
    if arg is None:
        return None
    f = np.asarray(arg, float).reshape(-1)
    if len(f) != T:
        raise UsageError(f"root_force_{label} must be ({T},) on before's timeline, got {len(f)} values")
    return f


def _track(label, motion, contacts, qpos, humanoid, times) -> Track:
    positions = resample_linear(motion.positions, motion.fps, times)
    feet = foot_groups(motion.skeleton, motion.positions)
    c = _contacts(contacts, motion, feet, times, label)
    q = _qpos(qpos, motion, humanoid, times, label)
    xpos = xmat = None
    lowest = positions[..., 2].min(axis=1)
    if q is not None:
        xpos, xmat = humanoid_poses(humanoid, q)
        lowest = humanoid.lowest_points(xpos, xmat)
    return Track(label, motion.skeleton, positions, feet, c, q, xpos, xmat, lowest)


def prepare(
    before: Motion,
    after: Motion,
    *,
    humanoid: Any = None,
    before_qpos: Any = None,
    after_qpos: Any = None,
    contacts_before: Any = None,
    contacts_after: Any = None,
    root_force_before: Any = None,
    root_force_after: Any = None,
    title: str | None = None,
) -> DiffScene:
    """Build the :class:`DiffScene` for ``before`` vs ``after`` (see :func:`physproj.plots.diff`)."""
    for name, m in (("before", before), ("after", after)):
        if not isinstance(m, Motion):
            raise UsageError(f"{name} must be a physproj Motion, got {type(m).__name__}")
        if not np.all(np.isfinite(m.positions)):
            raise UsageError(f"{name} motion holds non-finite positions")
    hum = Humanoid.of(humanoid) if humanoid is not None else None
    times = np.arange(before.num_frames) / before.fps
    tb = _track("before", before, contacts_before, before_qpos, hum, times)
    ta = _track("after", after, contacts_after, after_qpos, hum, times)
    ptp = np.ptp(before.positions[..., 2], axis=1)
    height = float(np.clip(np.percentile(ptp, 90), 0.3, 3.0)) if before.skeleton.num_joints > 1 else 1.7
    if title is None:
        source = before.meta.get("source") or before.meta.get("path")
        title = str(before.meta.get("name") or (Path(str(source)).name if source else "motion diff"))
    return DiffScene(
        before.fps,
        times,
        tb,
        ta,
        hum,
        height,
        _force(root_force_before, len(times), "before"),
        _force(root_force_after, len(times), "after"),
        title,
        after.fps,
        after.num_frames,
    )
