"""Recognising feet and body sides from joint / body names of common rigs."""

from __future__ import annotations

import re

__all__ = ["FOOT_RE", "is_foot", "joint_side"]

#: Joint or body names that belong to a foot (CMU LeftFoot/LeftToeBase, SMPL L_ankle/L_foot,
#: Bandai Foot_L/Toes_L, DeepMimic left_ankle, MuJoCo humanoids' foot/toe bodies).
FOOT_RE = re.compile(r"foot|toe|ankle|heel", re.IGNORECASE)


def _strip(name: str) -> str:
    # "mixamorig:LeftFoot" -> "LeftFoot"
    return re.split(r"[:|]", name)[-1]


def is_foot(name: str) -> bool:
    return bool(FOOT_RE.search(_strip(name)))


def joint_side(name: str) -> str | None:
    """``"left"``, ``"right"`` or None (LeftFoot, L_ankle, Foot_L, lfoot, left_toe, LToe)."""
    raw = _strip(name)
    low = raw.lower()
    for side, letter in (("left", "l"), ("right", "r")):
        if side in low:
            return side
        if re.match(rf"^{letter}[_\-. ]", low) or re.search(rf"[_\-. ]{letter}$", low):
            return side
        if re.match(rf"^{letter.upper()}[A-Z][a-z]", raw) or re.match(rf"^{letter}(foot|toe|ankle|heel)", low):
            return side
    return None
