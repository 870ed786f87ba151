"""Map mocap skeletons onto HumanML3D's 22 joints by name, for the diffusion example's training data.

A joint-subset mapping, not a retargeting: each of the 22 SMPL joints takes the position of the
source joint at the same anatomical place (or a point between two of them), so the body keeps the
source's proportions. One table per rig in the shared data, recognised by a signature joint: the
Bandai Namco rig (``UpperLeg_L`` ...), the CMU 31-joint rig in both of its namings (``LeftUpLeg``
... and ``LeftHip`` ...) and the 43-joint ``hip``/``lThigh`` rig. DeepMimic's humanoid3d has no
toe and no collar joints and is not mapped.

A table entry is a joint name, or ``(name_a, name_b, w)`` for the point ``(1 - w) a + w b``;
``{side}`` expands to the rig's spelling of left/right.
"""

from __future__ import annotations

import numpy as np

from physproj.motion import Motion
from physproj.skeletons import HML_JOINT_NAMES

__all__ = ["RIGS", "mapping_for", "to_hml22"]

_Entry = str | tuple[str, str, float]

# HumanML3D joint order: pelvis, L/R hip, spine1, L/R knee, spine2, L/R ankle, spine3, L/R foot
# (toe base), neck, L/R collar, head, L/R shoulder, L/R elbow, L/R wrist.
_ORDER = ("pelvis", "hip", "spine1", "knee", "spine2", "ankle", "spine3", "foot", "neck", "collar", "head", "shoulder", "elbow", "wrist")

#: rig name -> (signature joint, {left, right} spellings, table by HumanML3D joint kind)
RIGS: dict[str, tuple[str, tuple[str, str], dict[str, _Entry]]] = {
    "bandai": ("UpperLeg_L", ("L", "R"), {
        "pelvis": "Hips", "hip": "UpperLeg_{side}", "spine1": "Spine", "knee": "LowerLeg_{side}",
        "spine2": ("Spine", "Chest", 0.6), "ankle": "Foot_{side}", "spine3": "Chest", "foot": "Toes_{side}",
        "neck": "Neck", "collar": "Shoulder_{side}", "head": "Head", "shoulder": "UpperArm_{side}",
        "elbow": "LowerArm_{side}", "wrist": "Hand_{side}",
    }),
    "cmu": ("LeftUpLeg", ("Left", "Right"), {
        # LowerBack, Neck and the Shoulder (clavicle) joints sit on other joints in this rig.
        "pelvis": "Hips", "hip": "{side}UpLeg", "spine1": "Spine", "knee": "{side}Leg",
        "spine2": "Spine1", "ankle": "{side}Foot", "spine3": ("Spine1", "Neck1", 0.3), "foot": "{side}ToeBase",
        "neck": "Neck1", "collar": ("Spine1", "{side}Arm", 0.4), "head": "Head", "shoulder": "{side}Arm",
        "elbow": "{side}ForeArm", "wrist": "{side}Hand",
    }),
    "cmu-b": ("LeftHip", ("Left", "Right"), {
        # lowerback, lowerneck and the Collar joints sit on other joints in this rig.
        "pelvis": "Hips", "hip": "{side}Hip", "spine1": "Chest", "knee": "{side}Knee",
        "spine2": "Chest2", "ankle": "{side}Ankle", "spine3": ("Chest2", "Neck", 0.3), "foot": "{side}Toe",
        "neck": "Neck", "collar": ("Chest2", "{side}Shoulder", 0.4), "head": "Head", "shoulder": "{side}Shoulder",
        "elbow": "{side}Elbow", "wrist": "{side}Wrist",
    }),
    "rig43": ("lThigh", ("l", "r"), {
        "pelvis": "hip", "hip": "{side}Thigh", "spine1": "abdomen", "knee": "{side}Shin",
        "spine2": ("abdomen", "chest", 0.6), "ankle": "{side}Foot", "spine3": "chest", "foot": "{side}Foot_End",
        "neck": "neck", "collar": "{side}Collar", "head": "head", "shoulder": "{side}Shldr",
        "elbow": "{side}ForeArm", "wrist": "{side}Hand",
    }),
}


def _entries(rig: str) -> list[_Entry]:
    _, (left, right), table = RIGS[rig]
    out: list[_Entry] = []
    for name in HML_JOINT_NAMES:
        side, kind = (left, name[5:]) if name.startswith("left_") else (right, name[6:]) if name.startswith("right_") else ("", name)
        e = table[kind]
        out.append(e.format(side=side) if isinstance(e, str) else (e[0].format(side=side), e[1].format(side=side), e[2]))
    return out


def mapping_for(names: tuple[str, ...]) -> tuple[str, list[tuple[int, int, float]]] | None:
    """``(rig, per HumanML3D joint (a, b, w))`` for a skeleton's joint names, or None if no rig fits."""
    index = {n: i for i, n in enumerate(names)}
    for rig, (signature, _, _) in RIGS.items():
        if signature not in index:
            continue
        out = []
        for e in _entries(rig):
            a, b, w = (e, e, 0.0) if isinstance(e, str) else e
            if a not in index or b not in index:
                return None
            out.append((index[a], index[b], float(w)))
        return rig, out
    return None


def to_hml22(motion: Motion) -> np.ndarray | None:
    """``(T, 22, 3)`` Z-up positions of ``motion`` at the HumanML3D joints, or None if unmapped."""
    found = mapping_for(motion.skeleton.names)
    if found is None:
        return None
    mp = found[1]
    a = np.array([m[0] for m in mp])
    b = np.array([m[1] for m in mp])
    w = np.array([m[2] for m in mp])[None, :, None]
    p = motion.positions
    return (1.0 - w) * p[:, a] + w * p[:, b]
