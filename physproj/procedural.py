"""Procedural reference clips: walk, run, jump and stand on a built-in humanoid skeleton.

These are physproj's embedded default clips (no downloaded data) and the ground truth for the
metrics: the clean clip is kinematically exact (stance feet do not move, every stance rests at the
same foot height, swing feet clear the floor, the jump's flight is an exact g = 9.81 parabola),
and :class:`Artifacts` then adds the defects the metrics must detect (skating, floating,
penetration, jitter) by a known amount.

How a clip is made (analytic; the only search is a 1-D one over where the feet land):

1. World-space foot plans: per foot the toe (ball) joint position, the foot's pitch and the toe
   segment's pitch. In stance the toe joint is fixed on the floor; the foot is flat, then rolls
   over the toe joint (heel-off) with the toe segment staying flat, so ``l_toe`` and
   ``l_toe_end`` never move during a contact. In swing the toe travels on a quintic path that
   starts with a kick and lands with zero velocity and acceleration, under a lift profile.
2. A pelvis trajectory (speed, sway, pelvic rotation/obliquity, height). Walk: the height the
   stance legs give when they follow a knee pattern (inverted-pendulum vault), smoothed from
   below. Run: a spring-mass pattern, an exact ballistic parabola in flight and a half-sine dip
   in stance matching the flight's velocities, as high as the stance legs reach. Swing legs
   that would overstretch are pulled in softly (the knee stays a little bent).
3. Analytic 2-link IK per leg (knee in the foot's heading plane), trunk counter-rotation, arms
   swinging opposite to the legs; FK through :meth:`physproj.motion.Motion.from_rotations`.

Sizes scale with ``height`` and times with its square root (dynamic similarity, g unchanged).
Conventions: Z-up metres, floor z = 0, walking along +x, +y is the body's left.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
from scipy.interpolate import CubicHermiteSpline
from scipy.optimize import minimize_scalar

from .errors import UsageError
from .motion import Motion, Skeleton, forward_kinematics
from .rotations import matrix_to_quat, quat_to_matrix

__all__ = [
    "KINDS",
    "GRAVITY",
    "Artifacts",
    "ProceduralClip",
    "generate",
    "humanoid_skeleton",
    "center_of_mass",
    "FOOT_JOINTS",
]

KINDS: tuple[str, ...] = ("walk", "run", "jump", "stand")
GRAVITY = 9.81
#: Reference height the segment table below is written for (metres).
_REF_HEIGHT = 1.75
#: Foot joints per side (left, right), the ones a contact metric looks at.
FOOT_JOINTS: tuple[tuple[str, ...], tuple[str, ...]] = (
    ("l_ankle", "l_toe", "l_toe_end"),
    ("r_ankle", "r_toe", "r_toe_end"),
)

# name, parent, offset from the parent at 1.75 m (Z-up, x forward, y left), end site.
# Proportions follow Winter's anthropometric table (hip 0.53 H, knee 0.285 H, ankle 0.039 H,
# shoulder 0.818 H, elbow 0.63 H, wrist 0.485 H).
_ANKLE_H = 0.068  # ankle joint height above the floor with the foot flat
_TOE_H = 0.025  # toe (ball) joint height above the floor: the stance foot height
_FOOT_FWD = 0.13  # ankle -> ball, horizontal
_TOE_LEN = 0.055  # ball -> toe tip
_THIGH = 0.43
_SHANK = 0.43
_HIP = (0.0, 0.09, -0.052)
_JOINTS: tuple[tuple[str, str | None, tuple[float, float, float], bool], ...] = (
    ("pelvis", None, (0.0, 0.0, _TOE_H + (_ANKLE_H - _TOE_H) + _SHANK + _THIGH - _HIP[2]), False),
    ("l_hip", "pelvis", _HIP, False),
    ("l_knee", "l_hip", (0.0, 0.0, -_THIGH), False),
    ("l_ankle", "l_knee", (0.0, 0.0, -_SHANK), False),
    ("l_toe", "l_ankle", (_FOOT_FWD, 0.0, _TOE_H - _ANKLE_H), False),
    ("l_toe_end", "l_toe", (_TOE_LEN, 0.0, 0.0), True),
    ("r_hip", "pelvis", (_HIP[0], -_HIP[1], _HIP[2]), False),
    ("r_knee", "r_hip", (0.0, 0.0, -_THIGH), False),
    ("r_ankle", "r_knee", (0.0, 0.0, -_SHANK), False),
    ("r_toe", "r_ankle", (_FOOT_FWD, 0.0, _TOE_H - _ANKLE_H), False),
    ("r_toe_end", "r_toe", (_TOE_LEN, 0.0, 0.0), True),
    ("spine", "pelvis", (0.0, 0.0, 0.12), False),
    ("chest", "spine", (0.0, 0.0, 0.20), False),
    ("neck", "chest", (0.0, 0.0, 0.16), False),
    ("head", "neck", (0.0, 0.0, 0.10), False),
    ("head_end", "head", (0.0, 0.0, 0.19), True),
    ("l_shoulder", "chest", (0.0, 0.18, 0.13), False),
    ("l_elbow", "l_shoulder", (0.0, 0.0, -0.3255), False),
    ("l_wrist", "l_elbow", (0.0, 0.0, -0.2555), False),
    ("l_hand", "l_wrist", (0.0, 0.0, -0.09), True),
    ("r_shoulder", "chest", (0.0, -0.18, 0.13), False),
    ("r_elbow", "r_shoulder", (0.0, 0.0, -0.3255), False),
    ("r_wrist", "r_elbow", (0.0, 0.0, -0.2555), False),
    ("r_hand", "r_wrist", (0.0, 0.0, -0.09), True),
)
_NAMES = tuple(j[0] for j in _JOINTS)
_IDX = {n: i for i, n in enumerate(_NAMES)}

# Segment masses (fractions of body mass, Winter / de Leva) and where each segment's centre of
# mass lies between its proximal and distal joint.
_SEGMENTS: tuple[tuple[str, str, float, float], ...] = (
    ("pelvis", "spine", 0.142, 0.2),
    ("spine", "chest", 0.139, 0.5),
    ("chest", "neck", 0.216, 0.5),
    ("head", "head_end", 0.081, 0.45),
    *(
        seg
        for side in "lr"
        for seg in (
            (f"{side}_shoulder", f"{side}_elbow", 0.028, 0.436),
            (f"{side}_elbow", f"{side}_wrist", 0.016, 0.43),
            (f"{side}_wrist", f"{side}_hand", 0.006, 0.5),
            (f"{side}_hip", f"{side}_knee", 0.100, 0.433),
            (f"{side}_knee", f"{side}_ankle", 0.0465, 0.433),
            (f"{side}_ankle", f"{side}_toe_end", 0.0145, 0.45),
        )
    ),
)


def humanoid_skeleton(height: float = _REF_HEIGHT) -> Skeleton:
    """The procedural humanoid (24 joints, 5 of them end sites) scaled to ``height`` metres.

    Rest pose: standing upright, arms hanging, feet flat with the toe joints at the stance foot
    height; the top of the head (``head_end``) is at ``height``.
    """
    s = float(height) / _REF_HEIGHT
    parents = [-1 if p is None else _IDX[p] for _, p, _, _ in _JOINTS]
    offsets = np.array([o for _, _, o, _ in _JOINTS]) * s
    return Skeleton(_NAMES, np.array(parents), offsets, np.array([e for *_, e in _JOINTS]))


def center_of_mass(motion: Motion) -> np.ndarray:
    """``(T, 3)`` whole-body centre of mass of a clip on :func:`humanoid_skeleton` (segment table)."""
    p = motion.positions
    idx = motion.skeleton.index
    com = np.zeros((p.shape[0], 3))
    for a, b, m, f in _SEGMENTS:
        com += m * ((1.0 - f) * p[:, idx(a)] + f * p[:, idx(b)])
    return com


# --------------------------------------------------------------------------------------------
# Public result types


@dataclass(frozen=True)
class Artifacts:
    """Defects to add to a clean clip, each by a known amount (all zero: none).

    Attributes:
        skate: m/s of horizontal drift of the whole body along +x, so stance feet slide at this
            speed (the root is translated by ``skate * t``).
        float: metres the whole body is lifted (added to the root's z).
        penetrate: metres the whole body is sunk (subtracted from the root's z).
        jitter: metres, standard deviation of the per-frame Gaussian noise aimed at each joint
            position; realised as small per-joint rotation noise (and root noise), so positions
            stay the FK of rotations and bone lengths are kept.
    """

    skate: float = 0.0
    float: float = 0.0  # noqa: A003 - the brief's name for it
    penetrate: float = 0.0
    jitter: float = 0.0

    def __post_init__(self) -> None:
        for name in ("skate", "float", "penetrate", "jitter"):
            v = getattr(self, name)
            try:
                ok = np.isfinite(v) and v >= 0
            except TypeError:
                ok = False
            if not ok:
                raise UsageError(f"artifact {name} must be a finite number >= 0, got {v!r}")

    @property
    def any(self) -> bool:
        return bool(self.skate or self.float or self.penetrate or self.jitter)


@dataclass(frozen=True, eq=False)
class ProceduralClip:
    """A generated clip.

    Attributes:
        motion: the clip with ``artifacts`` applied.
        clean: the same clip without artifacts (ground truth).
        contacts: ``(T, 2)`` bool ground-truth foot contact, columns (left, right).
        artifacts: what was applied.
    """

    motion: Motion
    clean: Motion
    contacts: np.ndarray
    artifacts: Artifacts


# --------------------------------------------------------------------------------------------
# Small math helpers (vectorised over time)


def _rx(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a, float)
    c, s = np.cos(a), np.sin(a)
    R = np.zeros((*a.shape, 3, 3))
    R[..., 0, 0] = 1.0
    R[..., 1, 1], R[..., 1, 2], R[..., 2, 1], R[..., 2, 2] = c, -s, s, c
    return R


def _ry(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a, float)
    c, s = np.cos(a), np.sin(a)
    R = np.zeros((*a.shape, 3, 3))
    R[..., 1, 1] = 1.0
    R[..., 0, 0], R[..., 0, 2], R[..., 2, 0], R[..., 2, 2] = c, s, -s, c
    return R


def _rz(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a, float)
    c, s = np.cos(a), np.sin(a)
    R = np.zeros((*a.shape, 3, 3))
    R[..., 2, 2] = 1.0
    R[..., 0, 0], R[..., 0, 1], R[..., 1, 0], R[..., 1, 1] = c, -s, s, c
    return R


def _ypr(yaw: np.ndarray, pitch: np.ndarray, roll: np.ndarray) -> np.ndarray:
    """Heading first: ``Rz(yaw) Ry(pitch) Rx(roll)``; positive pitch leans forward."""
    return _rz(yaw) @ _ry(pitch) @ _rx(roll)


def _mv(R: np.ndarray, v: np.ndarray) -> np.ndarray:
    return np.einsum("...ij,...j->...i", R, v)


def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def _keys(t: np.ndarray, times: list[float], values: list[float]) -> np.ndarray:
    """C1 keyframe channel: smooth (zero-slope) transitions between successive keys, held outside."""
    spl = CubicHermiteSpline(np.asarray(times, float), np.asarray(values, float), np.zeros(len(times)))
    return spl(np.clip(t, times[0], times[-1]))


def _quintic(t: np.ndarray, t0: float, t1: float, a: tuple[float, float, float], b: tuple[float, float, float]):
    """Quintic from state ``a = (p, v, acc)`` at ``t0`` to ``b`` at ``t1`` (C2 joins)."""
    d = t1 - t0
    M = np.array(
        [
            [1, 0, 0, 0, 0, 0],
            [0, 1, 0, 0, 0, 0],
            [0, 0, 2, 0, 0, 0],
            [1, d, d**2, d**3, d**4, d**5],
            [0, 1, 2 * d, 3 * d**2, 4 * d**3, 5 * d**4],
            [0, 0, 2, 6 * d, 12 * d**2, 20 * d**3],
        ],
        float,
    )
    c = np.linalg.solve(M, np.array([*a, *b], float))
    x = np.asarray(t, float) - t0
    return sum(c[k] * x**k for k in range(6))


def _hermite(t: np.ndarray, t0: float, t1: float, p0, m0, p1, m1) -> np.ndarray:
    """Cubic Hermite between values/derivatives (any trailing channel shape), ``t`` in [t0, t1]."""
    d = t1 - t0
    s = np.clip((np.asarray(t, float) - t0) / d, 0.0, 1.0)
    s = s.reshape(s.shape + (1,) * np.ndim(p0))
    h00 = 2 * s**3 - 3 * s**2 + 1
    h10 = s**3 - 2 * s**2 + s
    h01 = -2 * s**3 + 3 * s**2
    h11 = s**3 - s**2
    return h00 * p0 + h10 * d * m0 + h01 * p1 + h11 * d * m1


# --------------------------------------------------------------------------------------------
# Body geometry at a given height


@dataclass(frozen=True)
class _Geom:
    s: float  # height / 1.75
    skel: Skeleton

    @property
    def thigh(self) -> float:
        return _THIGH * self.s

    @property
    def shank(self) -> float:
        return _SHANK * self.s

    @property
    def leg(self) -> float:
        return (_THIGH + _SHANK) * self.s

    @property
    def toe_h(self) -> float:
        return _TOE_H * self.s

    def hip(self, side: int) -> np.ndarray:
        return np.array([_HIP[0], _HIP[1] * (1 - 2 * side), _HIP[2]]) * self.s

    @property
    def ankle_to_toe(self) -> np.ndarray:
        """Toe joint minus ankle in the foot frame."""
        return np.array([_FOOT_FWD, 0.0, _TOE_H - _ANKLE_H]) * self.s


def _ankle_from_toe(geom: _Geom, toe: np.ndarray, Rf: np.ndarray) -> np.ndarray:
    return toe - _mv(Rf, geom.ankle_to_toe)


def _foot_rot(yaw: float, pitch: np.ndarray) -> np.ndarray:
    """Foot (or toe segment) global rotation; positive pitch lifts the heel (toes point down)."""
    return _rz(np.full(np.shape(pitch), yaw)) @ _ry(pitch)


def _height_offset(geom: _Geom, pelvis: np.ndarray, Rp: np.ndarray, ankles: list[np.ndarray], e_max: float) -> float:
    """Largest constant to add to ``pelvis`` z so every hip-ankle distance is <= ``e_max`` leg lengths."""
    reach = e_max * geom.leg
    best = np.inf
    for side, ankle in enumerate(ankles):
        hip = pelvis + _mv(Rp, geom.hip(side))
        dxy2 = np.sum((hip[:, :2] - ankle[:, :2]) ** 2, axis=1)
        if np.any(dxy2 >= reach**2):
            raise UsageError("the requested gait needs longer steps than the legs can reach; lower the speed")
        best = min(best, float(np.min(ankle[:, 2] - hip[:, 2] + np.sqrt(reach**2 - dxy2))))
    return best


# --------------------------------------------------------------------------------------------
# Leg IK


def _leg_ik(geom: _Geom, Rp: np.ndarray, hip: np.ndarray, ankle: np.ndarray, Rf: np.ndarray, yaw: float):
    """Hip, knee and ankle local rotations ((T, 3, 3) each) placing the ankle at ``ankle`` with the
    foot at ``Rf``, and the hip-ankle distance. The knee bends in the plane of the foot's heading."""
    l1, l2 = geom.thigh, geom.shank
    v = np.einsum("tji,tj->ti", Rp, ankle - hip)  # in the pelvis frame
    d = np.linalg.norm(v, axis=1)
    if np.any(d > (l1 + l2) * (1 - 1e-9)) or np.any(d < abs(l1 - l2) + 0.3 * (l1 + l2)):
        raise UsageError("procedural gait out of the legs' reach; choose a more moderate speed or height")
    phi = np.arccos(np.clip((d**2 - l1**2 - l2**2) / (2 * l1 * l2), -1.0, 1.0))  # knee flexion
    u = np.stack([-l2 * np.sin(phi), np.zeros_like(phi), -l1 - l2 * np.cos(phi)], axis=1)
    uh = u / np.linalg.norm(u, axis=1, keepdims=True)
    ey = np.broadcast_to([0.0, 1.0, 0.0], uh.shape)
    E = np.stack([uh, ey, np.cross(uh, ey)], axis=2)  # columns
    k = np.einsum("tji,j->ti", Rp, np.array([-math.sin(yaw), math.cos(yaw), 0.0]))  # knee axis, pelvis frame
    vh = v / d[:, None]
    yt = k - np.sum(k * vh, axis=1, keepdims=True) * vh
    yt /= np.linalg.norm(yt, axis=1, keepdims=True)
    F = np.stack([vh, yt, np.cross(vh, yt)], axis=2)
    R_hip = F @ np.swapaxes(E, 1, 2)
    R_knee = _ry(phi)
    R_ankle = np.swapaxes(Rp @ R_hip @ R_knee, 1, 2) @ Rf
    return R_hip, R_knee, R_ankle, d


# --------------------------------------------------------------------------------------------
# Pose assembly: global trajectories -> local rotations


@dataclass
class _Plan:
    """Everything a frame needs, as global quantities (T frames)."""

    pelvis: np.ndarray  # (T, 3)
    Rp: np.ndarray  # (T, 3, 3) pelvis global
    toe: list[np.ndarray]  # per side (T, 3) toe joint world position
    foot_pitch: list[np.ndarray]  # per side (T,)
    toe_pitch: list[np.ndarray]  # per side (T,) toe segment global pitch
    yaw: tuple[float, float]  # foot heading per side
    chest_ypr: tuple[np.ndarray, np.ndarray, np.ndarray]
    head_pitch: np.ndarray
    shoulder: list[np.ndarray]  # per side flexion (rad, + forward)
    elbow: list[np.ndarray]
    abduction: float
    contacts: np.ndarray  # (T, 2)
    ankle: list[np.ndarray] | None = None  # explicit ankle targets (else from toe and foot pitch)


def _assemble(geom: _Geom, plan: _Plan) -> tuple[np.ndarray, np.ndarray]:
    """Root position ``(T, 3)`` and local quaternions ``(T, J, 4)``."""
    T = plan.pelvis.shape[0]
    J = geom.skel.num_joints
    R = np.broadcast_to(np.eye(3), (T, J, 3, 3)).copy()
    Rp = plan.Rp
    R[:, _IDX["pelvis"]] = Rp
    for side, pre in enumerate("lr"):
        Rf = _foot_rot(plan.yaw[side], plan.foot_pitch[side])
        Rt = _foot_rot(plan.yaw[side], plan.toe_pitch[side])
        ankle = _ankle_from_toe(geom, plan.toe[side], Rf) if plan.ankle is None else plan.ankle[side]
        hip = plan.pelvis + _mv(Rp, geom.hip(side))
        R_hip, R_knee, R_ankle, _ = _leg_ik(geom, Rp, hip, ankle, Rf, plan.yaw[side])
        R[:, _IDX[f"{pre}_hip"]] = R_hip
        R[:, _IDX[f"{pre}_knee"]] = R_knee
        R[:, _IDX[f"{pre}_ankle"]] = R_ankle
        R[:, _IDX[f"{pre}_toe"]] = np.swapaxes(Rf, 1, 2) @ Rt
    # Trunk: the chest follows its own heading/lean; the spine takes half of the pelvis-chest turn.
    cy, cp, cr = plan.chest_ypr
    p_yaw, p_pitch, p_roll = _matrix_ypr(Rp)
    Rc = _ypr(cy, cp, cr)
    Rs = _ypr(0.5 * (cy + p_yaw), 0.5 * (cp + p_pitch), 0.5 * (cr + p_roll))
    Rh = _ypr(np.zeros(T), plan.head_pitch, np.zeros(T))
    Rn = _ypr(0.5 * cy, 0.5 * (cp + plan.head_pitch), 0.5 * cr)
    R[:, _IDX["spine"]] = np.swapaxes(Rp, 1, 2) @ Rs
    R[:, _IDX["chest"]] = np.swapaxes(Rs, 1, 2) @ Rc
    R[:, _IDX["neck"]] = np.swapaxes(Rc, 1, 2) @ Rn
    R[:, _IDX["head"]] = np.swapaxes(Rn, 1, 2) @ Rh
    for side, pre in enumerate("lr"):
        sign = 1.0 - 2.0 * side
        R[:, _IDX[f"{pre}_shoulder"]] = _ry(-plan.shoulder[side]) @ _rx(np.full(T, sign * plan.abduction))
        R[:, _IDX[f"{pre}_elbow"]] = _ry(-plan.elbow[side])
    return plan.pelvis, matrix_to_quat(R)


def _matrix_ypr(R: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Inverse of :func:`_ypr`."""
    yaw = np.arctan2(R[:, 1, 0], R[:, 0, 0])
    pitch = np.arcsin(np.clip(-R[:, 2, 0], -1.0, 1.0))
    roll = np.arctan2(R[:, 2, 1], R[:, 2, 2])
    return yaw, pitch, roll


# --------------------------------------------------------------------------------------------
# Walk and run: a periodic biped gait


@dataclass(frozen=True)
class _Gait:
    speed: float
    step: float  # step period (half a stride), s
    contact: float  # stance duration per foot, s
    heel_off: float  # fraction of stance at which the heel starts to rise
    pitch_off: float  # foot pitch at toe-off, rad
    pitch_land: float  # toes-up foot pitch late in swing, rad (negative)
    lift: tuple[tuple[float, ...], tuple[float, ...], tuple[float, ...]]  # swing fraction, m, dm/ds
    toe_y: float
    toe_yaw: float
    e_max: float  # run: most stance hip-ankle distance, fraction of leg length (walk: _WALK_KNEE)
    swing_reach: tuple[float, float]  # swing legs: soft clamp from, to (fractions of leg length)
    surge: float  # walk: relative forward speed fluctuation
    sway: float  # lateral pelvis amplitude, m
    pelvis_yaw: float
    pelvis_roll: float
    pelvis_pitch: float
    chest_yaw: float
    lean: float
    shoulder: tuple[float, float]  # mean, amplitude (rad)
    elbow: tuple[float, float]
    abduction: float
    running: bool

    @property
    def stride(self) -> float:
        return 2.0 * self.step


#: Walking stance knee pattern as leg extension (hip-ankle distance / leg length) over the stance
#: fraction: nearly straight at contact (knee ~10 deg), loading flexion (~17 deg), straight in
#: mid-stance (~6 deg); after heel-off the extension is whatever the rolling foot leaves.
_WALK_KNEE = ((0.0, 0.2, 0.6, 0.85, 1.0), (0.99, 0.986, 0.995, 0.99, 0.985))


def _walk_gait(v: float, s: float) -> _Gait:
    # Gaits are written for the 1.75 m body and scaled dynamically (Froude): lengths by s, times
    # by sqrt(s), speeds by sqrt(s), so accelerations (and g) stay the same.
    r = math.sqrt(s)
    vr = v / r
    # Walk ratio (step length / cadence) is nearly constant across speeds: 0.0065 m/(step/min).
    step = math.sqrt(0.0065 * 60.0 * vr) / vr * r
    duty = float(np.clip(0.67 - 0.045 * vr, 0.56, 0.68))
    d = math.radians
    return _Gait(
        speed=v, step=step, contact=duty * 2 * step, heel_off=0.55, pitch_off=d(42), pitch_land=d(-8),
        lift=((0.0, 0.25, 0.7, 1.0), (0.0, 0.075 * s, 0.035 * s, 0.0), (0.0, 0.0, -0.06 * s, 0.0)),
        toe_y=0.075 * s, toe_yaw=d(6), e_max=0.998, swing_reach=(0.99, 0.9985), surge=0.05, sway=0.022 * s,
        pelvis_yaw=d(4), pelvis_roll=d(4), pelvis_pitch=d(3), chest_yaw=d(3), lean=d(3),
        shoulder=(d(-4), d(16)), elbow=(d(18), d(8)), abduction=d(7), running=False,
    )  # fmt: skip


def _run_gait(v: float, s: float) -> _Gait:
    r = math.sqrt(s)  # Froude scaling as in _walk_gait
    vr = v / r
    step = r / (2.55 + 0.1 * vr)  # cadence 2.85 steps/s at 3 m/s
    contact = 0.24 * (3.0 / vr) ** 0.45 * r
    d = math.radians
    lift_pk = (0.06 + 0.04 * vr) * s
    return _Gait(
        speed=v, step=step, contact=min(contact, 0.9 * step), heel_off=0.45, pitch_off=d(38), pitch_land=d(-5),
        lift=((0.0, 0.25, 0.6, 1.0), (0.0, lift_pk, 0.35 * lift_pk, 0.0), (0.0, 0.0, -0.5 * lift_pk, 0.0)),
        toe_y=0.05 * s, toe_yaw=d(5), e_max=0.975, swing_reach=(0.975, 0.995), surge=0.0, sway=0.006 * s,
        pelvis_yaw=d(6), pelvis_roll=d(4), pelvis_pitch=d(6), chest_yaw=d(7), lean=d(9),
        shoulder=(d(-8), d(32)), elbow=(d(85), d(12)), abduction=d(10), running=True,
    )  # fmt: skip


def _gait_pelvis(t: np.ndarray, g: _Gait) -> tuple[np.ndarray, np.ndarray]:
    """Pelvis position with the vertical pattern around 0 (height added later) and rotation."""
    P, Ts, tc = g.stride, g.step, g.contact
    ph_step = 2 * np.pi * (t - tc / 2) / Ts  # 0 at each mid-stance
    x = g.speed * t - g.speed * g.surge * Ts / (2 * np.pi) * np.sin(ph_step)  # slowest at mid-stance
    y = g.sway * np.cos(2 * np.pi * (t - tc / 2) / P)  # over the stance foot (left first)
    if g.running:
        # Spring-mass: ballistic in flight, half-sine dip in stance with matching velocities.
        tf = Ts - tc
        tau = np.mod(t, Ts)
        B = GRAVITY * tf * tc / (2 * np.pi)
        vup = GRAVITY * tf / 2
        z = np.where(tau < tc, -B * np.sin(np.pi * tau / tc), vup * (tau - tc) - 0.5 * GRAVITY * (tau - tc) ** 2)
    else:
        z = np.zeros_like(t)  # the walk's height comes from the legs (_gait_height)
    yaw = -g.pelvis_yaw * np.cos(2 * np.pi * t / P)  # forward leg's hip forward
    roll = g.pelvis_roll * np.cos(2 * np.pi * (t - tc / 2) / P)  # swing side drops
    pitch = g.pelvis_pitch + np.radians(1.0) * np.cos(ph_step)
    return np.stack([x, y, z], axis=1), _ypr(yaw, pitch, roll)


def _gait_feet(t: np.ndarray, g: _Gait, geom: _Geom, beta: float):
    """Per side: toe joint position, foot pitch, toe segment pitch, contact."""
    P, tc = g.stride, g.contact
    Tsw = P - tc
    t_ho = g.heel_off * tc
    m_off = 2 * g.pitch_off / (tc - t_ho)  # quadratic heel rise
    dpk = 0.15 * Tsw
    pitch_pk = g.pitch_off + 0.5 * m_off * dpk  # keeps rolling just after toe-off, then swings back
    pitch = CubicHermiteSpline(
        [0.0, t_ho, tc, tc + dpk, tc + 0.85 * Tsw, P],
        [0.0, 0.0, g.pitch_off, pitch_pk, g.pitch_land, 0.0],
        [0.0, 0.0, m_off, 0.0, 0.0, 0.0],
    )
    lift = CubicHermiteSpline(*g.lift)
    out = []
    for side in (0, 1):
        t0 = side * g.step
        sign = 1.0 - 2.0 * side
        yaw = sign * g.toe_yaw
        n = (t - t0) / P
        k = np.floor(n)
        u = (n - k) * P
        x0 = g.speed * (t0 + beta * tc) + geom.ankle_to_toe[0] * math.cos(yaw)  # ankle under hip at beta
        stride_len = g.speed * P
        stance = u < tc
        sw = np.clip((u - tc) / Tsw, 0.0, 1.0)
        # The swing starts with a kick (initial acceleration) and lands smoothly.
        x = x0 + k * stride_len + np.where(stance, 0.0, stride_len * _quintic(sw, 0.0, 1.0, (0, 0, 8.0), (1, 0, 0)))
        z = geom.toe_h + np.where(stance, 0.0, lift(sw))
        toe = np.stack([x, np.full_like(x, sign * g.toe_y), z], axis=1)
        fp = pitch(u)
        tp = np.where(stance, 0.0, fp * _smoothstep((sw - 0.1) / 0.35))  # toes relax after toe-off
        out.append((toe, fp, tp, stance, yaw))
    return out


def _fourier_eval(coef: np.ndarray, period: float, t: np.ndarray) -> np.ndarray:
    """Evaluate a real periodic signal from its ``rfft`` coefficients (``n`` samples per period)."""
    n = 2 * (len(coef) - 1)
    k = np.arange(len(coef))
    w = np.where((k == 0) | (k == n // 2), 1.0, 2.0) / n
    ph = 2 * np.pi * np.outer(np.asarray(t, float) / period, k)
    return np.cos(ph) @ (w * coef.real) - np.sin(ph) @ (w * coef.imag)


def _gait_height(g: _Gait, geom: _Geom, beta: float) -> tuple[np.ndarray, float, float]:
    """Pelvis height pattern over one stride: ``rfft`` coefficients, its mean, and (run) the offset
    to add to the spring-mass shape of :func:`_gait_pelvis`.

    Only stance legs set it (swing legs are kept in reach by :func:`_reach_clamp`). Run: the
    spring-mass shape at the highest offset where no stance leg passes ``e_max``. Walk: the
    height the stance legs give when they follow a knee pattern (:data:`_WALK_KNEE`: the
    inverted-pendulum vault), smoothed from below so that it is nowhere above what they allow.
    """
    n = 480
    tg = np.arange(n) * g.stride / n
    pelvis, Rp = _gait_pelvis(tg, g)
    feet = _gait_feet(tg, g, geom, beta)
    ext = CubicHermiteSpline(_WALK_KNEE[0], _WALK_KNEE[1], np.zeros(len(_WALK_KNEE[0])))
    allowed = np.full(n, np.inf)
    for side, (toe, fp, _, stance, yaw) in enumerate(feet):
        ankle = _ankle_from_toe(geom, toe, _foot_rot(yaw, fp))
        hip = pelvis + _mv(Rp, geom.hip(side))
        sigma = np.clip(np.mod(tg - side * g.step, g.stride) / g.contact, 0.0, 1.0)
        reach = (g.e_max if g.running else ext(sigma)) * geom.leg
        dxy2 = np.sum((hip[:, :2] - ankle[:, :2]) ** 2, axis=1)
        if np.any(stance & (dxy2 >= reach**2)):
            raise UsageError("the requested gait needs longer steps than the legs can reach; lower the speed")
        h = ankle[:, 2] - hip[:, 2] + np.sqrt(np.maximum(reach**2 - dxy2, 0.0))
        allowed = np.where(stance, np.minimum(allowed, h), allowed)
    offset = 0.0
    if g.running:
        offset = float(np.min(allowed - pelvis[:, 2]))
        z = pelvis[:, 2] + offset
    else:
        # Smooth from below: a running minimum over +-w then a Hann average over +-w never rises
        # above what the stance legs allow (every averaged value is a minimum that includes t).
        w = max(2, int(round(0.04 / g.stride * n)))
        idx = np.arange(-w, w + 1)
        eroded = np.min(allowed[(np.arange(n)[:, None] + idx) % n], axis=1)
        kern = np.cos(0.5 * np.pi * idx / (w + 1)) ** 2
        z = (eroded[(np.arange(n)[:, None] + idx) % n] @ kern) / kern.sum()
    return np.fft.rfft(z), float(np.mean(z)), offset


def _reach_clamp(geom: _Geom, hip: np.ndarray, ankle: np.ndarray, e0: float, e1: float) -> np.ndarray:
    """Pull ankles towards the hip where the hip-ankle distance passes ``e0`` leg lengths, softly
    (tanh, C2 at ``e0``) so that it never passes ``e1``: the swing leg's knee stays just bent."""
    v = ankle - hip
    d = np.linalg.norm(v, axis=1)
    e = d / geom.leg
    w = e1 - e0
    e_new = np.where(e > e0, e0 + w * np.tanh((e - e0) / w), e)
    return hip + v * (e_new / e)[:, None]


def _gait_plan(t: np.ndarray, g: _Gait, geom: _Geom) -> _Plan:
    # Where the hip passes over the flat foot (fraction of stance): the one that lets the pelvis
    # ride highest, i.e. the straightest legs. Searched on a fixed grid, so it is deterministic.
    # (The mean height is a tent in beta: landing reach on one side, toe-off reach on the other.)
    betas = np.linspace(0.1, 0.8, 15)
    means = [_gait_height(g, geom, b)[1] for b in betas]
    i = int(np.argmax(means))
    res = minimize_scalar(
        lambda b: -_gait_height(g, geom, b)[1],
        bounds=(betas[max(i - 1, 0)], betas[min(i + 1, len(betas) - 1)]),
        method="bounded",
        options={"xatol": 1e-4},
    )
    beta = float(res.x)
    coef, _, offset = _gait_height(g, geom, beta)
    pelvis, Rp = _gait_pelvis(t, g)
    if g.running:
        pelvis[:, 2] += offset  # analytic: the flight stays an exact parabola
    else:
        pelvis[:, 2] = _fourier_eval(coef, g.stride, t)
    feet = _gait_feet(t, g, geom, beta)
    ankles, toes = [], []
    for side, (toe, fp, _, stance, yaw) in enumerate(feet):
        Rf = _foot_rot(yaw, fp)
        ankle = _ankle_from_toe(geom, toe, Rf)
        hip = pelvis + _mv(Rp, geom.hip(side))
        ankle = np.where(stance[:, None], ankle, _reach_clamp(geom, hip, ankle, *g.swing_reach))
        ankles.append(ankle)
        toes.append(ankle + _mv(Rf, geom.ankle_to_toe))
    P = g.stride
    # Arms swing opposite to the legs: the left arm is furthest forward when the left foot is
    # furthest behind the hip (the phase of the foot's fundamental over one stride).
    tg = np.arange(240) * P / 240
    pel_g, Rp_g = _gait_pelvis(tg, g)
    toe_g, fp_g, _, _, yaw_g = _gait_feet(tg, g, geom, beta)[0]
    rel = _ankle_from_toe(geom, toe_g, _foot_rot(yaw_g, fp_g))[:, 0] - (pel_g + _mv(Rp_g, geom.hip(0)))[:, 0]
    theta = np.angle(np.sum(rel * np.exp(-2j * np.pi * tg / P)))  # rel ~ cos(w t + theta)
    t_back = (np.pi - theta) / (2 * np.pi) * P  # where -rel peaks
    ph = [2 * np.pi * (t - t_back) / P, 2 * np.pi * (t - t_back - g.step) / P]
    return _Plan(
        pelvis=pelvis,
        Rp=Rp,
        toe=toes,
        foot_pitch=[f[1] for f in feet],
        toe_pitch=[f[2] for f in feet],
        yaw=(feet[0][4], feet[1][4]),
        chest_ypr=(g.chest_yaw * np.cos(ph[0]), np.full_like(t, g.lean), np.zeros_like(t)),  # with the arms
        head_pitch=np.full_like(t, -0.5 * g.lean),
        shoulder=[g.shoulder[0] + g.shoulder[1] * np.cos(p) for p in ph],
        elbow=[g.elbow[0] + g.elbow[1] * np.cos(p) for p in ph],
        abduction=g.abduction,
        contacts=np.stack([feet[0][3], feet[1][3]], axis=1),
        ankle=ankles,
    )


# --------------------------------------------------------------------------------------------
# Stand: quiet standing with postural sway and breathing


def _stand_plan(t: np.ndarray, geom: _Geom) -> _Plan:
    s = geom.s
    d = math.radians
    yaw = (d(8), -d(8))
    ankle_x = -0.03 * s  # the body's centre of mass sits a few cm in front of the ankles
    toe = [
        np.tile([ankle_x + geom.ankle_to_toe[0] * math.cos(y), 0.10 * s * (1 - 2 * i), geom.toe_h], (len(t), 1))
        for i, y in enumerate(yaw)
    ]

    def body(x):
        # Postural sway (incommensurate slow frequencies) and a breathing-rate bob.
        yaw_p = d(1.5) * np.sin(2 * np.pi * 0.07 * x)
        Rp = _ypr(yaw_p, np.full_like(x, d(4)), d(1.0) * np.sin(2 * np.pi * 0.11 * x + 1.0))
        sway = np.stack(
            [
                0.010 * s * np.sin(2 * np.pi * 0.17 * x),
                0.012 * s * np.sin(2 * np.pi * 0.11 * x + 0.5),
                0.0015 * s * np.sin(2 * np.pi * 0.25 * x),
            ],
            axis=1,
        )
        return sway, Rp

    # Height: the highest keeping the knees just short of straight, on a fixed minute-long grid
    # so that it does not depend on the clip's length.
    tg = np.arange(0.0, 60.0, 0.05)
    sway_g, Rp_g = body(tg)
    flat_g = [
        _ankle_from_toe(geom, np.resize(toe[i][:1], (len(tg), 3)), _foot_rot(yaw[i], np.zeros_like(tg))) for i in (0, 1)
    ]
    c = _height_offset(geom, sway_g, Rp_g, flat_g, 0.997)
    sway, Rp = body(t)
    pelvis = sway + np.array([0.0, 0.0, c])
    zero = np.zeros_like(t)
    breathe = d(0.8) * np.sin(2 * np.pi * 0.25 * t)
    return _Plan(
        pelvis=pelvis,
        Rp=Rp,
        toe=toe,
        foot_pitch=[zero, zero],
        toe_pitch=[zero, zero],
        yaw=yaw,
        chest_ypr=(-0.5 * _matrix_ypr(Rp)[0], d(2) + breathe, zero),
        head_pitch=d(-1) + 0.5 * breathe,
        shoulder=[d(2) + d(3) * np.sin(2 * np.pi * 0.17 * t + ph) for ph in (1.0, 2.5)],
        elbow=[np.full_like(t, d(12)), np.full_like(t, d(12))],
        abduction=d(6),
        contacts=np.ones((len(t), 2), bool),
    )


# --------------------------------------------------------------------------------------------
# Jump: countermovement vertical jump, repeated every cycle


@dataclass(frozen=True)
class _JumpTimes:
    t0: float  # countermovement starts
    t1: float  # lowest point
    t2: float  # take-off
    t3: float  # landing
    t4: float  # lowest point of the landing
    t5: float  # standing again
    period: float
    v0: float  # take-off vertical speed


def _jump_times(s: float) -> _JumpTimes:
    r = math.sqrt(s)  # Froude scaling: times by sqrt(height / 1.75)
    v0 = math.sqrt(2 * GRAVITY * 0.30 * s)  # 30 cm rise of the root
    t0, t1, t2 = 0.35 * r, 0.90 * r, 1.20 * r
    t3 = t2 + 2 * v0 / GRAVITY
    t4 = t3 + 0.30 * r
    t5 = t4 + 0.60 * r
    return _JumpTimes(t0, t1, t2, t3, t4, t5, t5 + 0.35 * r, v0)


def _jump_plan(t: np.ndarray, geom: _Geom) -> _Plan:
    s = geom.s
    d = math.radians
    J = _jump_times(s)
    tau = np.mod(t, J.period)
    yaw = (d(10), -d(10))
    ankle_x = -0.03 * s
    toe_fixed = [
        np.array([ankle_x + geom.ankle_to_toe[0] * math.cos(y), 0.12 * s * (1 - 2 * i), geom.toe_h])
        for i, y in enumerate(yaw)
    ]
    pitch_to = d(40)
    r = math.sqrt(s)
    hold0, hold1 = J.t2 - 0.06 * r, J.t3 + 0.06 * r  # no turning around take-off, through flight, landing
    kt = [0.0, J.t0, J.t1, hold0, hold1, J.t4, J.t5, J.period]

    def pelvis_xr(x):
        px = _keys(x, kt, [0.0, 0.0, -0.08 * s, 0.02 * s, 0.02 * s, -0.07 * s, 0.0, 0.0])
        pp = _keys(x, kt, [d(4), d(4), d(32), d(3), d(3), d(28), d(4), d(4)])
        return px, _ypr(np.zeros_like(x), pp, np.zeros_like(x))

    def foot_pitch(x):
        rise = J.t2 - 0.18 * r
        land = 0.12 * r
        up = pitch_to * np.clip((x - rise) / (J.t2 - rise), 0.0, 1.0) ** 2
        down = pitch_to * np.clip((J.t3 + land - x) / land, 0.0, 1.0) ** 2
        return np.where(x <= J.t2, up, down)

    def stance_heights(x, e):
        """Pelvis height giving hip-ankle distance ``e`` leg lengths at times ``x`` (flat orientation)."""
        px, Rp = pelvis_xr(x)
        pel = np.stack([px, np.zeros_like(px), np.zeros_like(px)], axis=1)
        ankles = [
            _ankle_from_toe(geom, np.tile(toe_fixed[i], (len(x), 1)), _foot_rot(yaw[i], foot_pitch(x))) for i in (0, 1)
        ]
        return _height_offset(geom, pel, Rp, ankles, e)

    z_s = stance_heights(np.array([0.0]), 0.99)
    z_low = stance_heights(np.array([J.t1]), 0.70)
    z_to = stance_heights(np.array([J.t2]), 0.955)
    z_abs = stance_heights(np.array([J.t4]), 0.78)

    def pelvis_z(x):
        g = GRAVITY
        z = np.full_like(x, z_s)
        segs = [
            (J.t0, J.t1, (z_s, 0, 0), (z_low, 0, 6.0)),
            (J.t1, J.t2, (z_low, 0, 6.0), (z_to, J.v0, -g)),
            (J.t3, J.t4, (z_to, -J.v0, -g), (z_abs, 0, 8.0)),
            (J.t4, J.t5, (z_abs, 0, 8.0), (z_s, 0, 0)),
        ]
        for a, b, sa, sb in segs:
            m = (x >= a) & (x <= b)
            z[m] = _quintic(x[m], a, b, sa, sb)
        m = (x > J.t2) & (x < J.t3)
        f = x[m] - J.t2
        z[m] = z_to + J.v0 * f - 0.5 * g * f * f  # ballistic flight
        return z

    def pelvis_state(x):
        px, Rp = pelvis_xr(x)
        return np.stack([px, np.zeros_like(px), pelvis_z(x)], axis=1), Rp

    def stance_rel(x, side):
        """Ankle relative to the hip in the pelvis frame, foot pitch, for stance times ``x``."""
        pel, Rp = pelvis_state(x)
        hip = pel + _mv(Rp, geom.hip(side))
        fp = foot_pitch(x)
        ankle = _ankle_from_toe(geom, np.tile(toe_fixed[side], (len(x), 1)), _foot_rot(yaw[side], fp))
        rel = np.einsum("tji,tj->ti", Rp, ankle - hip)
        return np.concatenate([rel, fp[:, None], np.zeros((len(x), 1))], axis=1)  # + toe segment pitch

    def one_sided(f, x0, h):
        """Value and derivative at ``x0`` from samples on one side (h < 0: before)."""
        y = f(np.array([x0, x0 + h, x0 + 2 * h]))
        return y[0], (-3 * y[0] + 4 * y[1] - y[2]) / (2 * h)

    pelvis, Rp = pelvis_state(tau)
    flight = (tau > J.t2) & (tau < J.t3)
    blend = 0.05 * r  # the legs stop extending ~50 ms after take-off (and mirror before landing)
    ankles, toes, fps, tps = [], [], [], []
    for side in (0, 1):
        st = stance_rel(tau, side)
        a_val, a_der = one_sided(lambda x, sd=side: stance_rel(x, sd), J.t2, -1e-4)
        b_val, b_der = one_sided(lambda x, sd=side: stance_rel(x, sd), J.t3, 1e-4)
        fly = a_val.copy()  # flight pose: knees tuck a little, feet point further, toes follow halfway
        fly[:3] += np.array([0.01, 0.0, 0.03]) * s
        fly[3] += d(10)
        fly[4] = 0.5 * fly[3]
        tf = tau[flight]
        rel = np.where(
            (tf < J.t2 + blend)[:, None],
            _hermite(tf, J.t2, J.t2 + blend, a_val, a_der, fly, 0 * fly),
            np.where(
                (tf > J.t3 - blend)[:, None],
                _hermite(tf, J.t3 - blend, J.t3, fly, 0 * fly, b_val, b_der),
                fly,
            ),
        )
        st[flight] = rel
        hip = pelvis + _mv(Rp, geom.hip(side))
        ankle = hip + _mv(Rp, st[:, :3])
        Rf = _foot_rot(yaw[side], st[:, 3])
        ankles.append(ankle)
        toes.append(ankle + _mv(Rf, geom.ankle_to_toe))
        fps.append(st[:, 3])
        tps.append(st[:, 4])
    chest = _keys(tau, kt, [d(2), d(2), d(40), d(0), d(0), d(35), d(2), d(2)])
    ka = [0.0, J.t0, J.t1, J.t2, J.t3, J.t4, J.t5, J.period]
    # Arms swing back in the countermovement, up for the take-off, and hold still in flight.
    shoulder = _keys(tau, ka, [0.0, 0.0, d(-40), d(120), d(120), d(35), 0.0, 0.0])
    elbow = _keys(tau, ka, [d(8), d(8), d(15), d(10), d(10), d(35), d(8), d(8)])
    contact = ~flight
    return _Plan(
        pelvis=pelvis,
        Rp=Rp,
        toe=toes,
        foot_pitch=fps,
        toe_pitch=tps,
        yaw=yaw,
        chest_ypr=(np.zeros_like(tau), chest, np.zeros_like(tau)),
        head_pitch=0.35 * chest,
        shoulder=[shoulder, shoulder],
        elbow=[elbow, elbow],
        abduction=d(6),
        contacts=np.stack([contact, contact], axis=1),
        ankle=ankles,
    )


# --------------------------------------------------------------------------------------------
# Artifacts


def _rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``(T, 3, 3)`` smallest rotations taking directions ``a`` to ``b`` ((T, 3) each)."""
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b / np.linalg.norm(b, axis=-1, keepdims=True)
    axis = np.cross(a, b)
    sin = np.linalg.norm(axis, axis=-1)
    cos = np.sum(a * b, axis=-1)
    k = axis / np.where(sin > 1e-12, sin, 1.0)[:, None]
    K = np.zeros((len(a), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    K = K - np.swapaxes(K, 1, 2)
    return np.eye(3) + sin[:, None, None] * K + (1 - cos)[:, None, None] * (K @ K)


def _kabsch(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``(T, 3, 3)`` rotations best mapping vector sets ``a`` to ``b`` ((T, n, 3) each)."""
    H = np.swapaxes(a, 1, 2) @ b
    U, _, Vt = np.linalg.svd(H)
    dd = np.sign(np.linalg.det(np.swapaxes(Vt, 1, 2) @ np.swapaxes(U, 1, 2)))
    D = np.zeros_like(H)
    D[:, 0, 0] = D[:, 1, 1] = 1.0
    D[:, 2, 2] = dd
    return np.swapaxes(Vt, 1, 2) @ D @ np.swapaxes(U, 1, 2)


def _jitter(skel: Skeleton, root: np.ndarray, rot: np.ndarray, sigma: float, rng: np.random.Generator):
    """Aim every bone at a noisy copy of its child's position (noise std ``sigma`` per axis).

    Each joint's rotation turns its bones from the clean directions towards the noisy targets as
    seen from the already-perturbed joint, so errors do not accumulate down the chain and the
    result stays an exact FK pose with the skeleton's bone lengths.
    """
    pos, grot = forward_kinematics(skel, root, rot)
    target = pos + rng.normal(0.0, sigma, pos.shape)
    G = quat_to_matrix(grot)
    T, J = rot.shape[:2]
    newG = np.empty_like(G)
    newP = np.empty_like(pos)
    newP[:, 0] = target[:, 0]
    for j in range(J):
        p = skel.parents[j]
        if p >= 0:
            newP[:, j] = newP[:, p] + _mv(newG[:, p], skel.offsets[j])
        kids = skel.children(j)
        if not kids:
            newG[:, j] = G[:, j] if p < 0 else newG[:, p] @ (np.swapaxes(G[:, p], 1, 2) @ G[:, j])
            continue
        a = np.stack([_mv(G[:, j], skel.offsets[c]) for c in kids], axis=1)
        b = np.stack([target[:, c] - newP[:, j] for c in kids], axis=1)
        b = b / np.linalg.norm(b, axis=-1, keepdims=True) * np.linalg.norm(a, axis=-1, keepdims=True)
        dR = _rotation_between(a[:, 0], b[:, 0]) if len(kids) == 1 else _kabsch(a, b)
        newG[:, j] = dR @ G[:, j]
    local = newG.copy()
    for j in range(1, J):
        local[:, j] = np.swapaxes(newG[:, skel.parents[j]], 1, 2) @ newG[:, j]
    return newP[:, 0], matrix_to_quat(local)


def _apply(clean: Motion, art: Artifacts, seed: int) -> Motion:
    if not art.any:
        return clean
    t = np.arange(clean.num_frames) / clean.fps
    root = clean.root_pos.copy()
    root[:, 0] += art.skate * t
    root[:, 2] += art.float - art.penetrate
    rot = clean.rotations
    if art.jitter > 0:
        root, rot = _jitter(clean.skeleton, root, rot, art.jitter, np.random.default_rng(seed))
    meta = dict(clean.meta, artifacts=asdict(art), seed=int(seed))
    return Motion.from_rotations(clean.skeleton, clean.fps, root, rot, meta=meta)


# --------------------------------------------------------------------------------------------
# Entry point

#: default, slowest, fastest speed (m/s) for the 1.75 m body; scaled by sqrt(height / 1.75).
_SPEEDS = {"walk": (1.3, 0.3, 1.9), "run": (3.0, 1.5, 5.0)}


def generate(
    kind: str = "walk",
    *,
    duration: float = 4.0,
    fps: float = 30.0,
    speed: float | None = None,
    height: float = 1.75,
    artifacts: Artifacts | None = None,
    seed: int = 0,
) -> ProceduralClip:
    """Generate a procedural clip on :func:`humanoid_skeleton` (``round(duration * fps)`` frames).

    Args:
        kind: ``walk`` (1.3 m/s), ``run`` (3 m/s, with a flight phase), ``jump`` (countermovement
            vertical jump, repeated every ~2.9 s) or ``stand`` (quiet standing).
        speed: forward speed in m/s for walk (default 1.3, 0.3-1.9) and run (default 3, 1.5-5);
            these are for a 1.75 m body and scale with sqrt(height / 1.75). Jump and stand stay
            in place (None or 0).
        height: body height in metres (0.8-2.5); lengths scale with it, times with its square
            root (dynamic similarity, so g stays 9.81).
        artifacts: defects to add to :attr:`ProceduralClip.motion` (``clean`` never has them).
        seed: seeds the jitter noise; everything else is deterministic.
    """
    if kind not in KINDS:
        raise UsageError(f"unknown procedural clip {kind!r}; choose one of: {', '.join(KINDS)}")
    for name, v in (("duration", duration), ("fps", fps), ("height", height)):
        if not isinstance(v, (int, float, np.floating, np.integer)) or not np.isfinite(v) or v <= 0:
            raise UsageError(f"{name} must be a positive number, got {v!r}")
    if not 0.8 <= height <= 2.5:
        raise UsageError(f"height must be between 0.8 and 2.5 m, got {height}")
    T = int(round(duration * fps))
    if T < 1:
        raise UsageError(f"duration {duration} s at {fps} fps gives no frames")
    artifacts = Artifacts() if artifacts is None else artifacts
    if not isinstance(artifacts, Artifacts):
        raise UsageError(f"artifacts must be a physproj.procedural.Artifacts, got {type(artifacts).__name__}")
    if kind in _SPEEDS:
        r = math.sqrt(height / _REF_HEIGHT)
        default, lo, hi = (x * r for x in _SPEEDS[kind])
        v = default if speed is None else speed
        try:
            ok = bool(np.isfinite(v) and lo - 1e-9 <= v <= hi + 1e-9)
        except TypeError:
            ok = False
        if not ok:
            raise UsageError(
                f"{kind} speed must be between {lo:.3g} and {hi:.3g} m/s at height {height:g} m, got {v!r}"
            )
    else:
        if speed not in (None, 0, 0.0):
            raise UsageError(f"{kind} stays in place; speed must be None or 0, got {speed!r}")
        v = 0.0
    geom = _Geom(height / _REF_HEIGHT, humanoid_skeleton(height))
    t = np.arange(T) / fps
    if kind == "walk":
        plan = _gait_plan(t, _walk_gait(float(v), geom.s), geom)
    elif kind == "run":
        plan = _gait_plan(t, _run_gait(float(v), geom.s), geom)
    elif kind == "jump":
        plan = _jump_plan(t, geom)
    else:
        plan = _stand_plan(t, geom)
    root, quats = _assemble(geom, plan)
    meta = {
        "format": "procedural",
        "kind": kind,
        "speed": float(v),
        "height": float(height),
        "foot_height": geom.toe_h,
        "foot_joints": {"left": list(FOOT_JOINTS[0]), "right": list(FOOT_JOINTS[1])},
    }
    clean = Motion.from_rotations(geom.skel, fps, root, quats, meta=meta)
    motion = _apply(clean, artifacts, seed)
    return ProceduralClip(motion, clean, plan.contacts.astype(bool), artifacts)
