"""DeepMimic characters: the built-in ``humanoid3d`` and a parser for character files.

A DeepMimic character file is JSON: ``{"Skeleton": {"Joints": [...]}, "BodyDefs": [...], ...}``.
Each joint names its ``Parent`` (``-1`` for the root, parents before children), its ``Type``
(``none`` for the root's free joint, ``spherical``, ``revolute``, ``fixed``), its attachment
``AttachX/Y/Z`` (metres, in the parent's frame, Y-up) and ``AttachThetaX/Y/Z`` (Euler angles,
radians, ``R = Rz @ Ry @ Rx`` as DeepMimic's ``cMathUtil::RotateMat(euler)``), joint limits
``LimLow0..2`` / ``LimHigh0..2`` (radians; a missing limit is low 1, high 0, i.e. "no limit",
DeepMimic's default), ``TorqueLim`` (N m; missing = unlimited), ``IsEndEffector``, ``DiffWeight``.

DeepMimic's joint transform (child to parent) is ``T(attach) R(attach_theta) R(q)`` where ``R(q)`` is
the joint's own rotation: the frame quaternion of a spherical joint, a rotation by the frame angle
about the joint's local **z** axis for a revolute joint (``cKinTree::ChildParentTransRevolute``),
identity for a fixed joint. DeepMimic forces the root's attachment to zero.

physproj's :class:`~physproj.motion.Skeleton` has no rest rotation, so a joint's local rotation in a
:class:`~physproj.motion.Motion` is ``R(attach_theta) R(q)`` (conjugated into Z-up); offsets are the
attachments converted Y-up -> Z-up. Fixed joints (the humanoid3d wrists) stay ordinary skeleton
joints (``end_site`` False: they carry a body, the hand) whose rotation is always identity.

The ``humanoid3d`` numbers below are those of DeepMimic's published ``character_humanoid3d.txt``
(DeepMimic, X. B. Peng et al., MIT licence); the test suite checks them against that file.
"""

from __future__ import annotations

import math
import reprlib
from collections.abc import Mapping
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from ..errors import InputError
from ..motion import Skeleton
from ..rotations import Y_UP_TO_Z_UP, quat_from_euler
from ..units import to_z_up
from .common import MAX_JOINTS, parse_json, read_text

__all__ = [
    "JOINT_TYPES",
    "PARAM_SIZES",
    "REVOLUTE_AXIS",
    "CharacterJoint",
    "CharacterBody",
    "Character",
    "parse_character",
    "load_character",
    "humanoid3d",
    "HUMANOID3D_NAMES",
]

#: Joint types physproj reads. ``none`` is the root's free joint.
JOINT_TYPES = ("none", "spherical", "revolute", "fixed")
#: Values per joint in a motion frame (the root always has 7: position 3 + quaternion 4).
PARAM_SIZES = {"spherical": 4, "revolute": 1, "fixed": 0}
#: A revolute joint rotates about its local z axis (DeepMimic's Y-up joint frame).
REVOLUTE_AXIS = np.array([0.0, 0.0, 1.0])

_INF = math.inf


class CharacterJoint(NamedTuple):
    """One joint of a DeepMimic character, in the file's own Y-up frame."""

    name: str
    parent: int
    type: str  # one of JOINT_TYPES
    attach: tuple[float, float, float]  # metres, parent frame, Y-up
    lim_low: tuple[float, float, float]  # radians; low > high means "no limit"
    lim_high: tuple[float, float, float]
    torque_lim: float  # N m; inf when the file gives none; the root's 0 (unactuated)
    is_end_effector: bool
    diff_weight: float
    attach_theta: tuple[float, float, float] = (0.0, 0.0, 0.0)  # Euler x, y, z (R = Rz Ry Rx)


class CharacterBody(NamedTuple):
    """One rigid body (``BodyDefs`` entry), attached to the joint of the same index. Y-up.

    ``params`` as written in the file; DeepMimic reads them as full sizes (sphere: diameter;
    capsule: diameter, cylinder length; box: x, y, z extents).
    """

    name: str
    shape: str  # "sphere", "capsule", "box", ...
    mass: float  # kg
    col_group: int
    enable_fall_contact: bool  # DeepMimic ends an episode when this body touches the ground
    attach: tuple[float, float, float]  # body centre in the joint frame, metres, Y-up
    params: tuple[float, float, float]
    attach_theta: tuple[float, float, float] = (0.0, 0.0, 0.0)


# name, parent, type, attach (x, y, z), lim_low, lim_high, torque_lim, is_end_effector, diff_weight
_HUMANOID3D_JOINTS: tuple[tuple, ...] = (
    ("root", -1, "none", (0.0, 0.0, 0.0), (1.0, 1.0, 1.0), (0.0, 0.0, 0.0), 0.0, False, 1.0),
    ("chest", 0, "spherical", (0.0, 0.236151, 0.0), (-1.2, -1.2, -1.2), (1.2, 1.2, 1.2), 200.0, False, 0.5),
    ("neck", 1, "spherical", (0.0, 0.223894, 0.0), (-1.0, -1.0, -1.0), (1.0, 1.0, 1.0), 50.0, False, 0.3),
    ("right_hip", 0, "spherical", (0.0, 0.0, 0.084887), (-1.2, -1.0, -1.57), (1.2, 1.0, 2.57), 200.0, False, 0.5),
    ("right_knee", 3, "revolute", (0.0, -0.421546, 0.0), (-3.14, 1.0, 1.0), (0.0, 0.0, 0.0), 150.0, False, 0.3),
    ("right_ankle", 4, "spherical", (0.0, -0.40987, 0.0), (-1.0, -1.0, -1.57), (1.0, 1.0, 1.57), 90.0, True, 0.2),
    ("right_shoulder", 1, "spherical", (-0.02405, 0.2435, 0.18311), (-3.14, -1.5, -0.7), (0.5, 1.5, 3.14), 100.0,
     False, 0.3),
    ("right_elbow", 6, "revolute", (0.0, -0.274788, 0.0), (0.0, 1.0, 1.0), (3.14, 0.0, 0.0), 60.0, False, 0.2),
    ("right_wrist", 7, "fixed", (0.0, -0.258947, 0.0), (1.0, 1.0, 1.0), (0.0, 0.0, 0.0), _INF, True, 0.0),
    ("left_hip", 0, "spherical", (0.0, 0.0, -0.084887), (-1.2, -1.0, -1.57), (1.2, 1.0, 2.57), 200.0, False, 0.5),
    ("left_knee", 9, "revolute", (0.0, -0.421546, 0.0), (-3.14, 1.0, 1.0), (0.0, 0.0, 0.0), 150.0, False, 0.3),
    ("left_ankle", 10, "spherical", (0.0, -0.40987, 0.0), (-1.0, -1.0, -1.57), (1.0, 1.0, 1.57), 90.0, True, 0.2),
    ("left_shoulder", 1, "spherical", (-0.02405, 0.2435, -0.18311), (-0.5, -1.5, -0.7), (3.14, 1.5, 3.14), 100.0,
     False, 0.3),
    ("left_elbow", 12, "revolute", (0.0, -0.274788, 0.0), (0.0, 1.0, 1.0), (3.14, 0.0, 0.0), 60.0, False, 0.2),
    ("left_wrist", 13, "fixed", (0.0, -0.258947, 0.0), (1.0, 1.0, 1.0), (0.0, 0.0, 0.0), _INF, True, 0.0),
)

# name, shape, mass, col_group, enable_fall_contact, attach (x, y, z), params
_HUMANOID3D_BODIES: tuple[tuple, ...] = (
    ("root", "sphere", 6.0, 1, True, (0.0, 0.07, 0.0), (0.18, 0.18, 0.18)),
    ("chest", "sphere", 14.0, 1, True, (0.0, 0.12, 0.0), (0.22, 0.22, 0.22)),
    ("neck", "sphere", 2.0, 1, True, (0.0, 0.175, 0.0), (0.205, 0.205, 0.205)),
    ("right_hip", "capsule", 4.5, 1, False, (0.0, -0.21, 0.0), (0.11, 0.3, 0.11)),
    ("right_knee", "capsule", 3.0, 1, False, (0.0, -0.2, 0.0), (0.1, 0.31, 0.1)),
    ("right_ankle", "box", 1.0, 1, False, (0.045, -0.0225, 0.0), (0.177, 0.055, 0.09)),
    ("right_shoulder", "capsule", 1.5, 1, False, (0.0, -0.14, 0.0), (0.09, 0.18, 0.09)),
    ("right_elbow", "capsule", 1.0, 1, False, (0.0, -0.12, 0.0), (0.08, 0.135, 0.08)),
    ("right_wrist", "sphere", 0.5, 1, False, (0.0, 0.0, 0.0), (0.08, 0.08, 0.08)),
    ("left_hip", "capsule", 4.5, 1, False, (0.0, -0.21, 0.0), (0.11, 0.3, 0.11)),
    ("left_knee", "capsule", 3.0, 1, False, (0.0, -0.2, 0.0), (0.1, 0.31, 0.1)),
    ("left_ankle", "box", 1.0, 1, False, (0.045, -0.0225, 0.0), (0.177, 0.055, 0.09)),
    ("left_shoulder", "capsule", 1.5, 1, False, (0.0, -0.14, 0.0), (0.09, 0.18, 0.09)),
    ("left_elbow", "capsule", 1.0, 1, False, (0.0, -0.12, 0.0), (0.08, 0.135, 0.08)),
    ("left_wrist", "sphere", 0.5, 1, False, (0.0, 0.0, 0.0), (0.08, 0.08, 0.08)),
)

HUMANOID3D_NAMES: tuple[str, ...] = tuple(j[0] for j in _HUMANOID3D_JOINTS)


@dataclass(frozen=True)
class Character:
    """A DeepMimic character: joints (and bodies) in the file's Y-up frame, plus physproj views.

    Attributes:
        joints: ``(J,)`` joint descriptions, parents first.
        bodies: body definitions (may be empty when the file has no ``BodyDefs``).
        source: ``"humanoid3d"`` for the built-in character, else the file's path.
    """

    joints: tuple[CharacterJoint, ...]
    bodies: tuple[CharacterBody, ...] = ()
    source: str = "humanoid3d"

    # ------------------------------------------------------------------ plain views
    @property
    def names(self) -> tuple[str, ...]:
        return tuple(j.name for j in self.joints)

    @property
    def parents(self) -> np.ndarray:
        """``(J,)`` int parent indices."""
        return np.array([j.parent for j in self.joints], dtype=np.int64)

    @property
    def types(self) -> tuple[str, ...]:
        return tuple(j.type for j in self.joints)

    @property
    def limits_low(self) -> np.ndarray:
        """``(J, 3)`` lower joint limits, radians (revolute: column 0 only)."""
        return np.array([j.lim_low for j in self.joints], dtype=float)

    @property
    def limits_high(self) -> np.ndarray:
        """``(J, 3)`` upper joint limits, radians. ``low > high`` means "no limit"."""
        return np.array([j.lim_high for j in self.joints], dtype=float)

    @property
    def torque_limits(self) -> np.ndarray:
        """``(J,)`` torque limits, N m (inf: none given; the root's is 0, it is unactuated)."""
        return np.array([j.torque_lim for j in self.joints], dtype=float)

    @property
    def end_effectors(self) -> tuple[str, ...]:
        """Joints flagged ``IsEndEffector`` (humanoid3d: ankles and wrists)."""
        return tuple(j.name for j in self.joints if j.is_end_effector)

    @property
    def fixed_joints(self) -> tuple[str, ...]:
        """Joints with no degrees of freedom (humanoid3d: the wrists); no values in a frame row."""
        return tuple(j.name for j in self.joints if j.type == "fixed")

    def param_size(self, j: int) -> int:
        """Values joint ``j`` takes in a motion frame row (root: 7)."""
        return 7 if j == 0 else PARAM_SIZES[self.joints[j].type]

    @property
    def frame_size(self) -> int:
        """Values of a motion frame row, including the leading duration (humanoid3d: 44)."""
        return 1 + sum(self.param_size(j) for j in range(len(self.joints)))

    # ------------------------------------------------------------------ physproj views
    def attach_rotations(self) -> np.ndarray:
        """``(J, 4)`` wxyz rest rotations ``R(attach_theta)``, Y-up (identity for humanoid3d)."""
        th = np.array([j.attach_theta for j in self.joints], dtype=float)
        # DeepMimic: R = Rz(z) Ry(y) Rx(x), i.e. intrinsic Z-Y-X with angles (z, y, x).
        return quat_from_euler("ZYX", np.degrees(th[:, ::-1]))

    @property
    def has_attach_rotations(self) -> bool:
        return any(any(t != 0.0 for t in j.attach_theta) for j in self.joints)

    def revolute_axes(self) -> np.ndarray:
        """``(J, 3)`` rotation axis of each revolute joint in its parent's frame, Z-up (zeros for others).

        humanoid3d knees and elbows: ``(0, -1, 0)`` (DeepMimic's local +z mapped to Z-up); a knee
        bends (negative angle) as a positive rotation about +y, the shin swinging backwards.
        """
        from ..rotations import quat_rotate

        axes = np.zeros((len(self.joints), 3))
        rest = self.attach_rotations()
        for j, jd in enumerate(self.joints):
            if jd.type == "revolute":
                axes[j] = Y_UP_TO_Z_UP @ quat_rotate(rest[j], REVOLUTE_AXIS)
        return axes

    @property
    def skeleton(self) -> Skeleton:
        """The physproj :class:`Skeleton`: Z-up offsets from the attachments (root offset 0)."""
        offsets = to_z_up(np.array([j.attach for j in self.joints], dtype=float), "y")
        offsets[0] = 0.0  # DeepMimic ignores the root's attachment
        return Skeleton(self.names, self.parents, offsets, np.zeros(len(self.joints), bool))


# ---------------------------------------------------------------------------------------------
@lru_cache(maxsize=1)
def humanoid3d() -> Character:
    """The built-in DeepMimic humanoid3d character (15 joints, 44-value frame rows)."""
    joints = tuple(
        CharacterJoint(n, p, t, tuple(map(float, a)), tuple(map(float, lo)), tuple(map(float, hi)), float(tl), ee,
                       float(dw))
        for n, p, t, a, lo, hi, tl, ee, dw in _HUMANOID3D_JOINTS
    )
    bodies = tuple(
        CharacterBody(n, s, float(m), int(cg), fc, tuple(map(float, a)), tuple(map(float, pr)))
        for n, s, m, cg, fc, a, pr in _HUMANOID3D_BODIES
    )
    return Character(joints, bodies, "humanoid3d")


def load_character(path: str | Path) -> Character:
    """Read a DeepMimic character file. Raises :class:`InputError` naming the file."""
    p = Path(path)
    return parse_character(read_text(p), p)


def _number(path: Any, where: str, key: str, value: Any, default: float | None) -> float:
    if value is None:
        if default is None:
            raise InputError(path, f"{where} has no {key}")
        return default
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise InputError(path, f"{where} {key} is not a number ({reprlib.repr(value)})")
    try:
        v = float(value)
    except OverflowError:  # an integer beyond 1e308
        v = math.inf
    if math.isnan(v) or (math.isinf(v) and key != "TorqueLim"):
        raise InputError(path, f"{where} {key} is not finite ({reprlib.repr(value)})")
    return v


def _triple(path: Any, where: str, d: Mapping, keys: tuple[str, str, str], default: float) -> tuple[float, ...]:
    return tuple(_number(path, where, k, d.get(k), default) for k in keys)


def parse_character(text_or_dict: str | Mapping[str, Any], path: str | Path | None = None) -> Character:
    """Parse a DeepMimic character (JSON text or the decoded dict).

    Accepts ``{"Skeleton": {"Joints": [...]}, "BodyDefs": [...]}`` (DeepMimic's layout) or a bare
    ``{"Joints": [...]}``. Raises :class:`InputError` (naming ``path``) for malformed JSON, a missing
    ``Skeleton``/``Joints``, unsupported joint types (planar, prismatic), bad parents or non-finite
    numbers.
    """
    src = "humanoid3d" if path is None else str(path)
    if isinstance(text_or_dict, str):
        data = parse_json(path, text_or_dict, "JSON in character file")
    else:
        data = text_or_dict
    if not isinstance(data, Mapping):
        raise InputError(path, "character file is not a JSON object")
    skel = data.get("Skeleton", data if "Joints" in data else None)
    if not isinstance(skel, Mapping) or "Joints" not in skel:
        raise InputError(path, "character file has no Skeleton/Joints (not a DeepMimic character file)")
    jlist = skel["Joints"]
    if not isinstance(jlist, list) or not jlist:
        raise InputError(path, "character file's Skeleton/Joints is empty or not a list")
    if len(jlist) > MAX_JOINTS:
        raise InputError(path, f"character file has {len(jlist)} joints; at most {MAX_JOINTS} are supported")

    joints: list[CharacterJoint] = []
    names: set[str] = set()
    for i, jd in enumerate(jlist):
        where = f"joint {i}"
        if not isinstance(jd, Mapping):
            raise InputError(path, f"{where} is not a JSON object")
        name = jd.get("Name", f"joint_{i}")
        if not isinstance(name, str) or not name:
            raise InputError(path, f"{where} Name is not a string ({reprlib.repr(name)})")
        where = f"joint {i} ({name})"
        if name in names:
            raise InputError(path, f"{where}: duplicate joint name")
        names.add(name)
        jtype = jd.get("Type")
        parent = jd.get("Parent")
        if (
            isinstance(parent, bool)
            or not isinstance(parent, (int, float))
            or not -1e9 < parent < 1e9  # also keeps float(parent) and int(parent) from overflowing
            or float(parent) != int(parent)
        ):
            raise InputError(path, f"{where} Parent is not an integer ({reprlib.repr(parent)})")
        parent = int(parent)
        if i == 0:
            if parent != -1:
                raise InputError(path, f"{where}: the first joint must be the root (Parent -1), got {parent}")
            jtype = "none" if jtype is None else jtype
        elif not 0 <= parent < i:
            raise InputError(path, f"{where}: Parent {parent} must be an earlier joint (0..{i - 1})")
        if jtype not in JOINT_TYPES or (i > 0 and jtype == "none"):
            ok = ", ".join(t for t in JOINT_TYPES if t != "none")
            raise InputError(path, f"{where}: unsupported joint Type {reprlib.repr(jtype)}; physproj reads {ok}")
        attach = _triple(path, where, jd, ("AttachX", "AttachY", "AttachZ"), 0.0)
        theta = _triple(path, where, jd, ("AttachThetaX", "AttachThetaY", "AttachThetaZ"), 0.0)
        lo = _triple(path, where, jd, ("LimLow0", "LimLow1", "LimLow2"), 1.0)
        hi = _triple(path, where, jd, ("LimHigh0", "LimHigh1", "LimHigh2"), 0.0)
        tl = _number(path, where, "TorqueLim", jd.get("TorqueLim"), _INF)
        ee = bool(_number(path, where, "IsEndEffector", jd.get("IsEndEffector"), 0.0))
        dw = _number(path, where, "DiffWeight", jd.get("DiffWeight"), 1.0)
        joints.append(CharacterJoint(name, parent, jtype, attach, lo, hi, tl, ee, dw, theta))

    bodies: list[CharacterBody] = []
    bdefs = data.get("BodyDefs", [])
    if isinstance(bdefs, list):
        for b, bd in enumerate(bdefs):
            if not isinstance(bd, Mapping):
                raise InputError(path, f"BodyDefs entry {b} is not a JSON object")
            where = f"BodyDefs entry {b}"
            bodies.append(
                CharacterBody(
                    str(bd.get("Name", f"body_{b}")),
                    str(bd.get("Shape", "")),
                    _number(path, where, "Mass", bd.get("Mass"), 0.0),
                    int(_number(path, where, "ColGroup", bd.get("ColGroup"), -1.0)),
                    bool(_number(path, where, "EnableFallContact", bd.get("EnableFallContact"), 0.0)),
                    _triple(path, where, bd, ("AttachX", "AttachY", "AttachZ"), 0.0),
                    _triple(path, where, bd, ("Param0", "Param1", "Param2"), 0.0),
                    _triple(path, where, bd, ("AttachThetaX", "AttachThetaY", "AttachThetaZ"), 0.0),
                )
            )
    return Character(tuple(joints), tuple(bodies), src)
