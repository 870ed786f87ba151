"""A few numbers that say what the projection changed (the report's table and the batch index)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .scene import DiffScene, Track

__all__ = ["TrackSummary", "DiffSummary", "summarize", "PENETRATION_TOLERANCE", "AIRBORNE_HEIGHT"]

#: a frame penetrates when the lowest body point is deeper than this below the floor (m)
PENETRATION_TOLERANCE = 0.01
#: a frame is airborne (floating, or a real flight phase) when the lowest point is above this (m)
AIRBORNE_HEIGHT = 0.05


@dataclass(frozen=True)
class TrackSummary:
    """One motion on the diff timeline.

    Attributes:
        max_penetration: deepest point below the floor over the clip (m, >= 0).
        penetrating: fraction of frames with the lowest point below ``-PENETRATION_TOLERANCE``.
        airborne: fraction of frames with the lowest point above ``AIRBORNE_HEIGHT``.
        foot_skate: mean horizontal speed of feet while in contact (m/s); NaN without contacts.
        contact: fraction of (frame, foot) pairs in contact.
    """

    max_penetration: float
    penetrating: float
    airborne: float
    foot_skate: float
    contact: float


@dataclass(frozen=True)
class DiffSummary:
    """``before`` vs ``after``: their own sizes, per-track numbers and the deviation between them.

    ``mpjpe``: mean over frames and matching joints of the joint distance (m); ``max_deviation``:
    the largest one, at joint ``worst_joint``; ``root_deviation``: mean root distance (m).
    """

    frames_before: int
    fps_before: float
    frames_after: int
    fps_after: float
    before: TrackSummary
    after: TrackSummary
    mpjpe: float
    max_deviation: float
    worst_joint: str
    root_deviation: float


def _track_summary(tr: Track, fps: float) -> TrackSummary:
    low = tr.lowest
    skates = []
    for gi, g in enumerate(tr.feet):
        p = tr.positions[:, list(g.joints)].mean(axis=1)
        v = np.linalg.norm(np.gradient(p[:, :2], axis=0) * fps, axis=1) if len(p) > 1 else np.zeros(len(p))
        skates.append(v[tr.contacts[:, gi]])
    sk = np.concatenate(skates) if skates else np.zeros(0)
    return TrackSummary(
        float(max(0.0, -low.min())),
        float(np.mean(low < -PENETRATION_TOLERANCE)),
        float(np.mean(low > AIRBORNE_HEIGHT)),
        float(sk.mean()) if sk.size else float("nan"),
        float(tr.contacts.mean()) if tr.contacts.size else 0.0,
    )


def summarize(scene: DiffScene) -> DiffSummary:
    names, dev = scene.deviation()
    if dev.shape[1]:
        per_joint_max = dev.max(axis=0)
        worst = names[int(per_joint_max.argmax())]
        mpjpe, mx = float(dev.mean()), float(per_joint_max.max())
    else:
        worst, mpjpe, mx = "", float("nan"), float("nan")
    root = float(np.linalg.norm(scene.before.root - scene.after.root, axis=1).mean())
    return DiffSummary(
        scene.num_frames,
        scene.fps,
        scene.after_frames,
        scene.after_fps,
        _track_summary(scene.before, scene.fps),
        _track_summary(scene.after, scene.fps),
        mpjpe,
        mx,
        worst,
        root,
    )
