"""Built-in skeleton definitions: the HumanML3D / SMPL 22-joint skeleton.

HumanML3D (and every model trained on it, such as MDM) stores 22 SMPL body joints, in SMPL
order, 20 fps, metres, Y-up, floor at ``y = 0``. The data carry positions only; the skeleton
here gives them a tree (parents from HumanML3D's kinematic chains) and rest offsets: the
unit bone directions HumanML3D uses for its inverse kinematics (its ``t2m_raw_offsets``,
Y-up) turned into physproj's Z-up and scaled by bone lengths.
"""

from __future__ import annotations

import numpy as np

from .motion import Skeleton
from .rotations import Y_UP_TO_Z_UP

__all__ = [
    "HML_FPS",
    "HML_NUM_JOINTS",
    "HML_JOINT_NAMES",
    "HML_PARENTS",
    "HML_KINEMATIC_CHAINS",
    "HML_RAW_OFFSETS_Y_UP",
    "HML_DEFAULT_BONE_LENGTHS",
    "HML_FOOT_JOINTS",
    "HML_CONTACT_JOINTS",
    "HML_FACE_JOINTS",
    "hml22_skeleton",
    "hml_bone_lengths",
]

#: Frame rate of HumanML3D joints and features.
HML_FPS = 20.0
HML_NUM_JOINTS = 22

HML_JOINT_NAMES: tuple[str, ...] = (
    "pelvis",
    "left_hip",
    "right_hip",
    "spine1",
    "left_knee",
    "right_knee",
    "spine2",
    "left_ankle",
    "right_ankle",
    "spine3",
    "left_foot",
    "right_foot",
    "neck",
    "left_collar",
    "right_collar",
    "head",
    "left_shoulder",
    "right_shoulder",
    "left_elbow",
    "right_elbow",
    "left_wrist",
    "right_wrist",
)

#: HumanML3D's kinematic chains: right leg, left leg, spine to head, right arm, left arm.
HML_KINEMATIC_CHAINS: tuple[tuple[int, ...], ...] = (
    (0, 2, 5, 8, 11),
    (0, 1, 4, 7, 10),
    (0, 3, 6, 9, 12, 15),
    (9, 14, 17, 19, 21),
    (9, 13, 16, 18, 20),
)


def _parents_from_chains() -> np.ndarray:
    parents = np.full(HML_NUM_JOINTS, -1, dtype=np.int64)
    for chain in HML_KINEMATIC_CHAINS:
        for a, b in zip(chain[:-1], chain[1:]):
            parents[b] = a
    return parents


#: ``(22,)`` parent indices; ``-1`` for the pelvis.
HML_PARENTS: np.ndarray = _parents_from_chains()

#: ``(22, 3)`` unit direction of each joint from its parent in HumanML3D's rest pose, Y-up
#: (x = the body's left, z = forward): legs straight down, toes forward, arms hanging down.
#: These are the directions HumanML3D's inverse kinematics measures local rotations against.
HML_RAW_OFFSETS_Y_UP: np.ndarray = np.array(
    [
        [0, 0, 0],  # pelvis
        [1, 0, 0],  # left_hip
        [-1, 0, 0],  # right_hip
        [0, 1, 0],  # spine1
        [0, -1, 0],  # left_knee
        [0, -1, 0],  # right_knee
        [0, 1, 0],  # spine2
        [0, -1, 0],  # left_ankle
        [0, -1, 0],  # right_ankle
        [0, 1, 0],  # spine3
        [0, 0, 1],  # left_foot
        [0, 0, 1],  # right_foot
        [0, 1, 0],  # neck
        [1, 0, 0],  # left_collar
        [-1, 0, 0],  # right_collar
        [0, 0, 1],  # head
        [0, -1, 0],  # left_shoulder
        [0, -1, 0],  # right_shoulder
        [0, -1, 0],  # left_elbow
        [0, -1, 0],  # right_elbow
        [0, -1, 0],  # left_wrist
        [0, -1, 0],  # right_wrist
    ],
    dtype=float,
)
HML_RAW_OFFSETS_Y_UP.setflags(write=False)

#: ``(22,)`` default bone lengths in metres (joint ``j`` to its parent; 0 for the pelvis): an
#: adult of about 1.7 m, the left/right-symmetrised medians of the MDM outputs in the project's
#: test data (which follow HumanML3D's retargeting skeleton).
HML_DEFAULT_BONE_LENGTHS: np.ndarray = np.array(
    [
        0.0,  # pelvis
        0.13,  # left_hip
        0.13,  # right_hip
        0.10,  # spine1
        0.35,  # left_knee (thigh)
        0.35,  # right_knee
        0.15,  # spine2
        0.405,  # left_ankle (shin)
        0.405,  # right_ankle
        0.055,  # spine3
        0.13,  # left_foot
        0.13,  # right_foot
        0.22,  # neck
        0.15,  # left_collar
        0.15,  # right_collar
        0.10,  # head
        0.12,  # left_shoulder
        0.12,  # right_shoulder
        0.23,  # left_elbow (upper arm)
        0.23,  # right_elbow
        0.235,  # left_wrist (forearm)
        0.235,  # right_wrist
    ]
)
HML_DEFAULT_BONE_LENGTHS.setflags(write=False)

#: Toe joints (left_foot, right_foot): the lowest points of the feet.
HML_FOOT_JOINTS: tuple[int, int] = (10, 11)
#: The joints of the four binary contact channels of the 263 features, in their order:
#: left ankle, left toe, right ankle, right toe.
HML_CONTACT_JOINTS: tuple[int, int, int, int] = (7, 10, 8, 11)
#: (right_hip, left_hip, right_shoulder, left_shoulder): the joints that define the facing.
HML_FACE_JOINTS: tuple[int, int, int, int] = (2, 1, 17, 16)


def hml_bone_lengths(positions: np.ndarray) -> np.ndarray:
    """``(22,)`` median bone lengths of ``positions (T, 22, 3)`` (any up axis; pelvis 0)."""
    p = np.asarray(positions, dtype=float)
    if p.ndim != 3 or p.shape[1:] != (HML_NUM_JOINTS, 3):
        raise ValueError(f"positions must be (T, {HML_NUM_JOINTS}, 3), got {p.shape}")
    bones = np.linalg.norm(p[:, 1:] - p[:, HML_PARENTS[1:]], axis=-1)  # (T, 21)
    lengths = np.zeros(HML_NUM_JOINTS)
    lengths[1:] = np.median(bones, axis=0)
    return lengths


def hml22_skeleton(positions: np.ndarray | None = None) -> Skeleton:
    """The HumanML3D 22-joint skeleton, Z-up metres.

    Args:
        positions: optional ``(T, 22, 3)`` joint positions (metres, any up axis: only bone lengths
            are used). Each bone's length is its median over frames; non-finite or zero lengths
            fall back to :data:`HML_DEFAULT_BONE_LENGTHS`. ``None``: the default lengths.

    The rest pose has HumanML3D's raw bone directions (legs straight down, arms hanging down,
    toes and head forward), except the collar -> shoulder bones, which point outwards; the pelvis rests at ``z = thigh + shin`` so the ankles touch z = 0.
    """
    lengths = np.array(HML_DEFAULT_BONE_LENGTHS, dtype=float)
    if positions is not None:
        measured = hml_bone_lengths(positions)
        ok = np.isfinite(measured) & (measured > 1e-6)
        lengths[ok] = measured[ok]
    dirs = HML_RAW_OFFSETS_Y_UP.astype(float).copy()
    # HumanML3D's raw offsets point the collar -> shoulder bones down; anatomically (and for the
    # humanoid's joint ranges, which assume a standing rest pose) they point outwards.
    dirs[16] = (1.0, 0.0, 0.0)
    dirs[17] = (-1.0, 0.0, 0.0)
    offsets = (dirs @ Y_UP_TO_Z_UP.T) * lengths[:, None]
    leg = 0.5 * (lengths[4] + lengths[7] + lengths[5] + lengths[8])
    offsets[0] = (0.0, 0.0, leg)
    return Skeleton(HML_JOINT_NAMES, HML_PARENTS.copy(), offsets)
