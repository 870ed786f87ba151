"""The simulated humanoid: a MuJoCo model built from any skeleton, and the map between clips and ``qpos``.

:func:`build_humanoid` turns a :class:`~physproj.motion.Skeleton` into a MuJoCo model with
:class:`mujoco.MjSpec` (no XML templates). The model is made so that rotation data maps onto it
without any retargeting:

* The simulated root (the *pelvis*) is the first joint from the skeleton root with at least two
  children that are not end sites (Bandai: ``Hips``, not the static ``joint_Root``). It gets a free
  joint; its ancestors are not simulated and are folded into its world pose.
* Every other joint below it that is not an end site is a body whose frame is the skeleton joint's
  frame in the rest pose (body ``pos`` = the joint's offset, body ``quat`` = identity). A ball
  joint's ``qpos`` quaternion is therefore exactly the skeleton's local rotation, and a body's
  ``xpos`` is the joint's position. 1-DoF joints (``joint_types``, e.g. DeepMimic's revolute knees)
  are hinges whose angle is the twist of the local rotation about the hinge axis; fixed joints are
  welded bodies.
* Geometry: a capsule per bone (parent joint to child joint; radius from the bone's length and
  segment), box feet whose soles lie where the data's feet meet the floor, hand spheres and a head
  sphere. Geoms collide with the floor (plane z = 0) only: self-collision is off.
* Mass and inertia per body from the de Leva (1996) segment table
  (:mod:`physproj.anthropometry`); total mass ``22 h^2`` kg (BMI 22) for standing height ``h``
  unless ``mass`` is given.
* Actuators: torque motors, three per ball joint (gear axes x, y, z of the joint frame: MuJoCo's
  joint transmission on a ball joint applies ``ctrl * gear[0:3]`` as a torque in the child body's
  frame) and one per hinge; ``ctrlrange`` = +-torque limit (Nm), scaled with body mass.
* Options: timestep 1/500 s: the contact time constant (5 ms, ``solref = (0.005, 1)``, stiff enough
  that a standing body sinks < 1 mm) must span at least two steps, and 500 Hz keeps the lightest
  segments (fingers, toes) stable; ``implicitfast`` integrator; friction 1.0.
* Joints carry armature (1e-4 kg m^2 per Nm of torque limit) and no damping. Controllers should make
  their damping implicit (stable PD): explicit PD damping at 500 Hz on the ~10 kg pelvis, pulled by
  three strong joints, diverges.
* The MJCF text (``mjcf``) prints 6 significant digits; ``model`` is the exact compiled model.

Coordinates follow physproj: Z-up, metres, quaternions wxyz.
"""

from __future__ import annotations

import hashlib
import math
import warnings
from collections import OrderedDict
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import mujoco
import numpy as np

from . import anthropometry as anth
from .errors import UsageError
from .motion import Motion, Skeleton, forward_kinematics
from .rotations import matrix_to_quat, quat_conj, quat_mul, quat_normalize, quat_rotate

__all__ = [
    "Humanoid",
    "CONTACT_SOLREF",
    "FRICTION",
    "build_humanoid",
    "export_mjcf",
    "clear_cache",
    "geom_lowest_z",
    "TIMESTEP",
    "TORQUE_LIMITS_70KG",
]

#: Simulation step (s): 500 Hz.
TIMESTEP = 1.0 / 500.0
#: Contact softness: time constant 5 ms (>= 2 timesteps, MuJoCo's stable minimum), critically damped.
CONTACT_SOLREF = (0.005, 1.0)
FRICTION = (1.0, 0.005, 0.0001)

#: Torque limit (Nm) of the joint starting each segment, for a 70 kg body; scaled with mass.
#: Lower-limb values are peak human joint moments in running and jumping (hip ~5, knee ~4.3,
#: ankle ~3.6, toe ~0.9 Nm/kg, from the sprinting / jumping biomechanics literature): with the
#: earlier 150 Nm ankle and 30 Nm toe limits a Bandai run saturated both at push-off and could
#: not leave the floor.
TORQUE_LIMITS_70KG: dict[str, float] = {
    "trunk": 300.0,
    "hip_helper": 350.0,
    "thigh": 350.0,  # hip
    "shank": 300.0,  # knee
    "foot": 250.0,  # ankle
    "toe": 60.0,
    "neck": 50.0,
    "head": 50.0,
    "head_extra": 30.0,
    "clavicle": 120.0,
    "upper_arm": 120.0,  # shoulder
    "forearm": 80.0,  # elbow
    "hand": 30.0,  # wrist
    "finger": 30.0,
    "other": 30.0,
}

# Ball joints: the largest rotation (degrees) away from an anatomical rest pose (generous).
_BALL_RANGE_DEG: dict[str, float] = {
    "trunk": 80.0,
    "neck": 80.0,
    "head": 80.0,
    "head_extra": 60.0,
    "hip_helper": 60.0,
    "thigh": 150.0,
    "shank": 170.0,
    "foot": 90.0,
    "toe": 90.0,
    "clavicle": 60.0,
    "upper_arm": 180.0,
    "forearm": 170.0,
    "hand": 110.0,
    "finger": 120.0,
    "other": 180.0,
}
# Hinges, flexion positive (knee and elbow): [lo, hi] degrees.
_HINGE_RANGE_DEG: dict[str, tuple[float, float]] = {"shank": (-10.0, 170.0), "forearm": (-10.0, 170.0)}
_RANGE_MARGIN = math.radians(10.0)

# Capsule radius as a fraction of the bone's length, clipped to [lo, hi] x height, per segment.
_LIMB_RADIUS: dict[str, tuple[float, float, float]] = {
    "thigh": (0.14, 0.025, 0.045),
    "shank": (0.11, 0.02, 0.035),
    "upper_arm": (0.15, 0.018, 0.03),
    "forearm": (0.13, 0.015, 0.026),
    "clavicle": (0.2, 0.015, 0.025),
    "hip_helper": (0.3, 0.02, 0.04),
    "finger": (0.15, 0.002, 0.006),
    "toe": (0.15, 0.005, 0.015),
    "other": (0.12, 0.003, 0.03),
}
_TRUNK_RADIUS = 0.055  # x height
_PELVIS_RADIUS = 0.05
_NECK_RADIUS = 0.025
_GIRDLE_RADIUS = 0.03  # chest -> arm roots
_HEAD_RADIUS = 0.055
_HAND_RADIUS = 0.025
_TINY_MASS_FRACTION = 1e-3  # bodies carrying no segment (helpers) get this share of the total
_ARMATURE_PER_NM = 1e-4  # kg m^2 of rotor inertia per Nm of torque limit: keeps light segments stable
_KIND_ALIASES = {
    "ball": "ball",
    "spherical": "ball",
    "3": "ball",
    "hinge": "hinge",
    "revolute": "hinge",
    "1": "hinge",
    "fixed": "fixed",
    "weld": "fixed",
    "0": "fixed",
    "none": "none",
    "free": "none",
}


# ----------------------------------------------------------------------------------------- model
@dataclass(frozen=True, eq=False)
class Humanoid:
    """A MuJoCo humanoid made for one skeleton (see the module docstring).

    Attributes:
        model: the compiled ``mujoco.MjModel`` (shared by the cache: copy it before changing it).
        mjcf: the model as MJCF (``MjSpec.to_xml``; floor at z = 0).
        skeleton: the skeleton it was built from.
        root_joint: skeleton index of the pelvis (free joint).
        body_of_joint: ``(J,)`` MuJoCo body id of each skeleton joint, -1 for end sites and the
            pelvis' ancestors.
        qpos_adr, dof_adr: ``(J,)`` first ``qpos`` / ``qvel`` index of each joint's MuJoCo joint, -1
            where it has none.
        joint_kind: ``(J,)`` ``"free"`` (pelvis), ``"ball"``, ``"hinge"``, ``"fixed"`` (welded body)
            or ``"none"`` (end site or ancestor of the pelvis: no body).
        hinge_axis: ``(J, 3)`` hinge axis in the joint frame (zero for other kinds).
        segment: ``(J,)`` anthropometric segment each joint starts (see
            :class:`physproj.anthropometry.BodyPlan`).
        total_mass: kg. height: standing height, m.
        torque_limit: ``(nu,)`` Nm; ``ctrlrange`` is ``[-torque_limit, torque_limit]``.
        actuator_joint: ``(nu,)`` skeleton joint each actuator drives.
        foot_geoms: ``{"left": geom ids, "right": geom ids}`` of the foot and toe boxes.
        sole_height: ``{"left": (ankle, toe), ...}``: the soles' depth below the ankle and toe
            joints (metres; toe 0 when the foot has no toe joint).
        contact_bodies: body names by role: ``left_foot``, ``right_foot``, ``left_hand``,
            ``right_hand``, ``left_knee``, ``right_knee`` (thigh and shank), ``back`` (pelvis and
            trunk), ``head``.
    """

    model: mujoco.MjModel
    mjcf: str
    skeleton: Skeleton
    root_joint: int
    body_of_joint: np.ndarray
    qpos_adr: np.ndarray
    dof_adr: np.ndarray
    joint_kind: tuple[str, ...]
    hinge_axis: np.ndarray
    segment: tuple[str, ...]
    total_mass: float
    height: float
    torque_limit: np.ndarray
    actuator_joint: np.ndarray
    foot_geoms: Mapping[str, tuple[int, ...]]
    sole_height: Mapping[str, tuple[float, float]]
    contact_bodies: Mapping[str, tuple[str, ...]]
    _ancestors: tuple[int, ...] = field(default=(), repr=False)

    # ------------------------------------------------------------------ properties
    @property
    def spec_xml(self) -> str:
        return self.mjcf

    @property
    def nq(self) -> int:
        return int(self.model.nq)

    @property
    def nv(self) -> int:
        return int(self.model.nv)

    @property
    def nu(self) -> int:
        return int(self.model.nu)

    @property
    def all_foot_geoms(self) -> tuple[int, ...]:
        return tuple(g for side in ("left", "right") for g in self.foot_geoms.get(side, ()))

    # ------------------------------------------------------------------ mapping
    def _check_skeleton(self, sk: Skeleton, what: str) -> None:
        if sk.names != self.skeleton.names or not np.array_equal(sk.parents, self.skeleton.parents):
            raise UsageError(
                f"{what} has a different skeleton ({sk.num_joints} joints) from the humanoid's "
                f"({self.skeleton.num_joints} joints); build the humanoid from this skeleton"
            )

    def qpos_from_motion(self, motion: Motion) -> np.ndarray:
        """``(T, nq)`` for a motion with rotations.

        Root: the pelvis' world position and quaternion (its ancestors' motion folded in); ball:
        the local quaternion; hinge: the twist angle of the local rotation about the hinge axis.
        Animated translations of joints below the pelvis are not simulated (offsets are used).
        """
        self._check_skeleton(motion.skeleton, "the motion")
        if motion.rotations is None:
            raise UsageError(
                "qpos_from_motion needs a motion with rotations; position-only data needs inverse kinematics first"
            )
        gpos, grot = forward_kinematics(motion.skeleton, motion.root_pos, motion.rotations, motion.translations)
        rot = quat_normalize(motion.rotations)
        T = motion.num_frames
        q = np.tile(self.model.qpos0, (T, 1))
        for j, kind in enumerate(self.joint_kind):
            a = int(self.qpos_adr[j])
            if kind == "free":
                q[:, a : a + 3] = gpos[:, j]
                q[:, a + 3 : a + 7] = _wpos(quat_normalize(grot[:, j]))
            elif kind == "ball":
                q[:, a : a + 4] = _wpos(rot[:, j])
            elif kind == "hinge":
                q[:, a] = _twist_angle(rot[:, j], self.hinge_axis[j])
        return q

    def motion_from_qpos(self, qpos: np.ndarray, fps: float, template: Motion) -> Motion:
        """The motion ``qpos (T, nq)`` describes, on ``template``'s skeleton and with its ``meta``.

        The pelvis' ancestors keep the template's values (frame nearest in time); the pelvis'
        local rotation and translation are recomputed; joints below it use their offsets; end sites
        keep the template's rotations (they move nothing). The result carries ``qpos``,
        ``qpos_fps`` and this model's ``mjcf``.
        """
        self._check_skeleton(template.skeleton, "the template")
        qpos = np.asarray(qpos, float)
        if qpos.ndim != 2 or qpos.shape[1] != self.nq:
            raise UsageError(f"qpos must be (T, {self.nq}), got {qpos.shape}")
        if not (np.isfinite(fps) and fps > 0):
            raise UsageError(f"fps must be positive, got {fps}")
        sk = self.skeleton
        T, J = qpos.shape[0], sk.num_joints
        k = np.clip(np.rint(np.arange(T) * template.fps / fps).astype(int), 0, template.num_frames - 1)
        rot = np.zeros((T, J, 4))
        rot[..., 0] = 1.0
        if template.rotations is not None:
            keep = [j for j in range(J) if j in self._ancestors or sk.end_site[j]]
            rot[:, keep] = template.rotations[k][:, keep]
        need_trans = template.translations is not None or self.root_joint != 0
        trans = np.broadcast_to(sk.offsets, (T, J, 3)).copy()
        if template.translations is not None and self._ancestors:
            anc = list(self._ancestors)
            trans[:, anc] = template.translations[k][:, anc]
        root_pos = np.broadcast_to(sk.offsets[0], (T, 3)).copy()
        if template.root_pos is not None and self.root_joint != 0:
            root_pos = template.root_pos[k].copy()
        # the ancestors' world transforms: FK over the chain above the pelvis
        p_par = np.zeros((T, 3))
        q_par = np.zeros((T, 4))
        q_par[:, 0] = 1.0
        chain = list(reversed(self._ancestors))  # root first
        for j in chain:
            if j == 0:
                p_par, q_par = root_pos.copy(), quat_normalize(rot[:, 0])
            else:
                p_par = p_par + quat_rotate(q_par, trans[:, j])
                q_par = quat_mul(q_par, quat_normalize(rot[:, j]))
        pel = self.root_joint
        a = int(self.qpos_adr[pel])
        p_w = qpos[:, a : a + 3]
        q_w = quat_normalize(qpos[:, a + 3 : a + 7])
        if pel == 0:
            root_pos = p_w.copy()
            rot[:, 0] = q_w
        else:
            rot[:, pel] = quat_mul(quat_conj(q_par), q_w)
            trans[:, pel] = quat_rotate(quat_conj(q_par), p_w - p_par)
        for j, kind in enumerate(self.joint_kind):
            a = int(self.qpos_adr[j])
            if kind == "ball":
                rot[:, j] = quat_normalize(qpos[:, a : a + 4])
            elif kind == "hinge":
                ang = qpos[:, a]
                rot[:, j] = np.concatenate(
                    [np.cos(ang / 2)[:, None], np.sin(ang / 2)[:, None] * self.hinge_axis[j]], axis=1
                )
        return Motion.from_rotations(
            sk,
            fps,
            root_pos,
            rot,
            trans if need_trans else None,
            meta=template.meta,
            qpos=qpos.copy(),
            qpos_fps=float(fps),
            mjcf=self.mjcf,
        )

    def body_positions(self, qpos: np.ndarray) -> np.ndarray:
        """``(T, J, 3)`` skeleton joint positions of ``qpos (T, nq)`` (or ``(nq,)``) by ``mj_kinematics``.

        End sites follow their parent body; the pelvis' ancestors stay at their rest positions.
        """
        qpos = np.asarray(qpos, float)
        single = qpos.ndim == 1
        qpos = np.atleast_2d(qpos)
        if qpos.shape[1] != self.nq:
            raise UsageError(f"qpos must be (T, {self.nq}), got {qpos.shape}")
        sk = self.skeleton
        m = self.model
        d = mujoco.MjData(m)
        bodies = self.body_of_joint
        sim = np.nonzero(bodies >= 0)[0]
        ends = [
            j for j in range(sk.num_joints) if bodies[j] < 0 and sk.parents[j] >= 0 and bodies[sk.parents[j]] >= 0
        ]
        out = np.broadcast_to(sk.rest_positions(), (qpos.shape[0], sk.num_joints, 3)).copy()
        for t in range(qpos.shape[0]):
            d.qpos[:] = qpos[t]
            mujoco.mj_kinematics(m, d)
            out[t, sim] = d.xpos[bodies[sim]]
            for j in ends:
                b = bodies[sk.parents[j]]
                out[t, j] = d.xpos[b] + d.xmat[b].reshape(3, 3) @ sk.offsets[j]
        return out[0] if single else out


def _wpos(q: np.ndarray) -> np.ndarray:
    """Quaternions with w >= 0 (the same rotations; keeps qpos continuous-ish and comparable)."""
    return np.where(q[..., :1] < 0, -q, q)


def _twist_angle(q: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """Angle (rad, in (-pi, pi]) of the twist of ``q (..., 4)`` about the unit ``axis``."""
    q = quat_normalize(q)
    ang = 2.0 * np.arctan2(q[..., 1:] @ axis, q[..., 0])
    return (ang + np.pi) % (2 * np.pi) - np.pi


def geom_lowest_z(model: mujoco.MjModel, data: mujoco.MjData, geom_ids: Any) -> float:
    """Lowest world z of the given geoms (boxes by their corners, spheres/capsules by radius)."""
    lo = np.inf
    for g in np.atleast_1d(np.asarray(geom_ids, int)):
        R = data.geom_xmat[g].reshape(3, 3)
        p = data.geom_xpos[g]
        s = model.geom_size[g]
        t = model.geom_type[g]
        if t == mujoco.mjtGeom.mjGEOM_BOX:
            corners = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)]) * s
            z = (p + corners @ R.T)[:, 2].min()
        elif t == mujoco.mjtGeom.mjGEOM_SPHERE:
            z = p[2] - s[0]
        elif t == mujoco.mjtGeom.mjGEOM_CAPSULE:
            z = p[2] - abs(R[2, 2]) * s[1] - s[0]
        else:
            z = p[2]
        lo = min(lo, float(z))
    return lo


# ----------------------------------------------------------------------------------------- geometry
@dataclass
class _Shape:
    kind: str  # capsule | sphere | box
    pos: np.ndarray  # centre, body frame
    rot: np.ndarray  # 3x3, columns = shape axes in the body frame (capsule axis = column 2)
    size: np.ndarray  # capsule (r, half length), sphere (r,), box half sizes
    group: str  # mass group key ("foot:left", "hand:right", "" = none)
    name: str

    def volume(self) -> float:
        if self.kind == "capsule":
            r, h = self.size[:2]
            return math.pi * r * r * 2 * h + 4.0 / 3.0 * math.pi * r**3
        if self.kind == "sphere":
            return 4.0 / 3.0 * math.pi * self.size[0] ** 3
        return 8.0 * float(np.prod(self.size[:3]))

    def inertia(self, mass: float) -> np.ndarray:
        """3x3 inertia about the shape's centre in the body frame, solid of ``mass``."""
        if self.kind == "sphere":
            d = np.full(3, 0.4 * mass * self.size[0] ** 2)
        elif self.kind == "box":
            a, b, c = (2 * self.size[:3]) ** 2
            d = mass / 12.0 * np.array([b + c, a + c, a + b])
        else:
            r, h = self.size[:2]
            L = 2 * h
            vc, vh = math.pi * r * r * L, 2.0 / 3.0 * math.pi * r**3
            rho = mass / (vc + 2 * vh)
            mc, mh = rho * vc, rho * vh
            ax = mc * r * r / 2 + 2 * 0.4 * mh * r * r
            perp = mc * (r * r / 4 + L * L / 12) + 2 * (mh * 83.0 / 320.0 * r * r + mh * (h + 3 * r / 8) ** 2)
            d = np.array([perp, perp, ax])
        return self.rot @ np.diag(d) @ self.rot.T


def _frame_from_axis(z: np.ndarray, hint: np.ndarray) -> np.ndarray:
    z = anth._unit(z, [0.0, 0.0, 1.0])
    x = hint - np.dot(hint, z) * z
    if np.linalg.norm(x) < 1e-6:
        x = np.cross(z, [1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.cross(z, [0.0, 1.0, 0.0])
    x = anth._unit(x)
    return np.column_stack([x, np.cross(z, x), z])


def _capsule(p0: np.ndarray, p1: np.ndarray, r: float, name: str, group: str = "", hint=None) -> _Shape:
    v = p1 - p0
    L = float(np.linalg.norm(v))
    R = _frame_from_axis(v, np.array([1.0, 0.0, 0.0]) if hint is None else hint)
    return _Shape("capsule", 0.5 * (p0 + p1), R, np.array([r, L / 2, 0.0]), group, name)


@dataclass
class _FootFrame:
    down: np.ndarray  # in the body frame
    fwd: np.ndarray
    depth: float  # sole below the joint


def _planted_frames(z_a: np.ndarray, h_a: float, z_t: np.ndarray | None, h_t: float) -> np.ndarray:
    ok = z_a < h_a + 0.02
    if z_t is not None:
        ok &= z_t < h_t + 0.02
    if ok.sum() < 1:
        ok = z_a <= np.percentile(z_a, 10)
    return np.nonzero(ok)[0]


def _foot_frames(plan: anth.BodyPlan, sk: Skeleton, ref: Motion | None, height: float) -> dict[str, dict[str, Any]]:
    """Per leg: the foot (ankle) and toe frames' down/forward axes and sole depths."""
    out: dict[str, dict[str, Any]] = {}
    grot = None
    if ref is not None and ref.rotations is not None:
        grot = ref.global_rotations()
    for side, leg in plan.legs.items():
        a, t = leg.distal, leg.tip
        info: dict[str, Any] = {}
        z_a = ref.positions[:, a, 2] if ref is not None else None
        z_t = ref.positions[:, t, 2] if (ref is not None and t >= 0) else None
        if z_a is not None:
            h_a = float(np.clip(np.percentile(z_a, 5), 0.015, 0.2))
        else:
            h_a = anth.ANKLE_HEIGHT * height
        if z_t is not None:
            h_t = float(np.clip(np.percentile(z_t, 5), 0.005, 0.12))
        else:
            # the toe joint's height when the sole is flat in the rest foot
            h_t = -1.0
        d_a, f_a = _rest_foot_axes(plan, sk, leg)
        d_t, f_t = d_a, f_a
        if grot is not None:
            frames = _planted_frames(z_a, h_a, z_t, h_t)
            down_w = np.broadcast_to([0.0, 0.0, -1.0], (len(frames), 3))
            Ra = grot[frames, a]
            d_a = anth._unit(quat_rotate(quat_conj(Ra), down_w).mean(0), d_a)
            heading = quat_rotate(grot[frames, plan.pelvis], np.broadcast_to(plan.forward, (len(frames), 3)))
            heading[:, 2] = 0.0
            heading /= np.maximum(np.linalg.norm(heading, axis=1, keepdims=True), 1e-9)
            f_a = anth._unit(quat_rotate(quat_conj(Ra), heading).mean(0), f_a)
            if t >= 0:
                Rt = grot[frames, t]
                d_t = anth._unit(quat_rotate(quat_conj(Rt), down_w).mean(0), d_a)
                f_t = anth._unit(quat_rotate(quat_conj(Rt), heading).mean(0), f_a)
        # forward along the foot's own bones where it has them
        front_a = sk.offsets[t] if t >= 0 else (sk.offsets[leg.tip_end] if leg.tip_end >= 0 else None)
        if front_a is not None and np.linalg.norm(front_a - np.dot(front_a, d_a) * d_a) > 1e-3:
            f_a = front_a
        f_a = anth._unit(f_a - np.dot(f_a, d_a) * d_a, _perp(d_a))
        if t >= 0:
            has_tip = leg.tip_end >= 0 and np.linalg.norm(sk.offsets[leg.tip_end]) > 0.01
            ft = sk.offsets[leg.tip_end] if has_tip else sk.offsets[t]
            if np.linalg.norm(ft - np.dot(ft, d_t) * d_t) > 1e-3:
                f_t = ft
            f_t = anth._unit(f_t - np.dot(f_t, d_t) * d_t, _perp(d_t))
            if h_t < 0:
                h_t = max(h_a - float(np.dot(sk.offsets[t], d_a)), 0.01)  # toe joint above the ankle's sole
        info["ankle"] = _FootFrame(d_a, f_a, h_a)
        info["toe"] = _FootFrame(d_t, f_t, h_t if t >= 0 else 0.0)
        out[side] = info
    return out


def _perp(d: np.ndarray) -> np.ndarray:
    return anth._unit(np.cross(d, [1.0, 0.0, 0.0]) if abs(d[0]) < 0.9 else np.cross(d, [0.0, 1.0, 0.0]))


def _rest_foot_axes(plan: anth.BodyPlan, sk: Skeleton, leg: anth.Limb) -> tuple[np.ndarray, np.ndarray]:
    """Down and forward of a foot frame without data: the rest pose's, turned into standing if needed.

    A standing rest pose's feet take the legs' rest direction (hip to ankle, both legs' mean) as
    down, not the body plan's up axis (mid-hip to chest): the two differ where the rest spine leans, and the sole
    must be level when the legs stand, not square to the trunk. HumanML3D's rest chest is 9 degrees
    in front of its hips, so its soles pitched 9 degrees toe-down: a generated clip then stood with
    its heels 3 cm up, on the boxes' front edges, its CoM behind them, and fell backward while
    standing still (session 21; the diffusion example's 64 samples, ``--method qp`` post hoc:
    tracked to the end 25 -> 34 with level soles). Rotation data sets its feet from the planted
    frames instead (:func:`_foot_frames`).
    """
    U, L, F = plan.up, plan.left, plan.forward
    if plan.anatomical_rest:
        # hip -> knee -> ankle of both legs, averaged: a rest pose with its legs a little apart
        # would otherwise roll each sole outward by the leg's own slant
        dirs = [sk.offsets[lg.middle] + sk.offsets[lg.distal] for lg in plan.legs.values()]
        dirs = [v / np.linalg.norm(v) for v in dirs if np.linalg.norm(v) > 1e-6]
        if dirs:
            down = anth._unit(np.sum(dirs, axis=0), -U)
            if float(np.dot(down, -U)) > math.cos(math.radians(25.0)):
                return down, anth._unit(F - np.dot(F, down) * down, F)
        return -U, F
    # A rest pose that is not standing (e.g. Bandai's, bones along local x): stand the foot up by
    # the rotation about the body's left axis that takes its bone to the body's forward. Only a
    # guess: legs twisted in the rest pose (Bandai's are) turn the foot the other way round.
    t = leg.tip if leg.tip >= 0 else leg.tip_end
    if t < 0:
        return -U, F
    b = sk.offsets[t] - np.dot(sk.offsets[t], L) * L
    if np.linalg.norm(b) < 1e-6:
        return -U, F
    b = anth._unit(b)
    ang = math.atan2(float(np.dot(np.cross(b, F), L)), float(np.dot(b, F)))
    R = _axis_angle_matrix(L, ang)  # R b = F
    return R.T @ (-U), R.T @ F


def _axis_angle_matrix(axis: np.ndarray, ang: float) -> np.ndarray:
    k = anth._unit(axis)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(ang) * K + (1 - math.cos(ang)) * K @ K


def _foot_box(fr: _FootFrame, back: float, front: float, width: float, thick: float, name: str, group: str) -> _Shape:
    up = -fr.down
    f = fr.fwd
    lat = np.cross(up, f)
    R = np.column_stack([f, lat, up])
    centre = f * (front - back) / 2 + up * (-fr.depth + thick / 2)
    return _Shape("box", centre, R, np.array([(front + back) / 2, width / 2, thick / 2]), group, name)


def _shapes(plan: anth.BodyPlan, sk: Skeleton, bodies: list[int], feet: dict, H: float) -> dict[int, list[_Shape]]:
    seg = plan.segment
    names = sk.names
    shapes: dict[int, list[_Shape]] = {j: [] for j in bodies}
    body_set = set(bodies)
    axial_next = {plan.axial[i]: plan.axial[i + 1] for i in range(len(plan.axial) - 1)}
    arm_roots = {limb.path[0] for limb in plan.arms.values()}
    leg_roots = {limb.path[0] for limb in plan.legs.values()}
    s_of = {j: plan.s[i] for i, j in enumerate(plan.axial)}
    children: dict[int, list[int]] = {j: [] for j in range(sk.num_joints)}
    for c in range(1, sk.num_joints):
        children[int(sk.parents[c])].append(c)

    def radius(role: str, L: float) -> float:
        k, lo, hi = _LIMB_RADIUS.get(role, _LIMB_RADIUS["other"])
        return float(np.clip(k * L, lo * H, hi * H))

    for j in bodies:
        role = seg[j]
        nm = names[j]
        if role in ("foot", "toe", "head", "head_extra"):
            pass
        else:
            for c in children[j]:
                off = sk.offsets[c]
                L = float(np.linalg.norm(off))
                if L < 1e-3:
                    continue
                if seg[c] == "head_extra":
                    continue
                gname = f"{nm}:bone:{names[c]}"
                p0 = np.zeros(3)
                p1 = off.copy()
                if role in ("pelvis", "trunk", "neck"):
                    if c == axial_next.get(j):
                        # trunk-thick below C7, neck-thin above it
                        mid = 0.5 * (s_of[j] + s_of[c])
                        if mid > plan.s_cerv:
                            r = _NECK_RADIUS * H
                        else:
                            r = (_PELVIS_RADIUS if role == "pelvis" else _TRUNK_RADIUS) * H
                    elif c in arm_roots:
                        r = _GIRDLE_RADIUS * H
                    elif c in leg_roots:
                        r = 0.8 * _PELVIS_RADIUS * H
                    else:
                        r = radius("other", L)
                    shapes[j].append(_capsule(p0, p1, r, gname))
                elif role == "hand":
                    if not sk.end_site[c]:
                        shapes[j].append(_capsule(p0, p1, radius("finger", L), gname, group=f"hand:{plan.side[j]}"))
                else:
                    r = radius(role, L)
                    if role == "shank" and L > 2.5 * r:
                        p1 = off * (1 - r / L)  # keep the capsule's end at the ankle, above the sole
                    grp = f"hand:{plan.side[j]}" if role == "finger" else ""
                    shapes[j].append(_capsule(p0, p1, r, gname, group=grp))
        if role == "head":
            r = _HEAD_RADIUS * H
            reach = plan.s_vert - plan.s[-1]
            c = max(reach - r, 0.3 * r)
            shapes[j].append(_Shape("sphere", plan.head_dir * c, np.eye(3), np.array([r, 0, 0]), "", f"{nm}:head"))
    # hands: a sphere beyond the wrist, along the hand's bones or the forearm
    for side, arm in plan.arms.items():
        w = arm.distal
        if w == arm.middle:
            continue
        carrier = w if w in body_set else arm.middle
        base = np.zeros(3) if carrier == w else sk.offsets[w]
        kids = [c for c in children[w] if np.linalg.norm(sk.offsets[c]) > 0.01]
        direction = np.mean([anth._unit(sk.offsets[c]) for c in kids], axis=0) if kids else sk.offsets[w]
        direction = anth._unit(direction, plan.up * -1)
        r = _HAND_RADIUS * H
        centre = base + direction * max(0.4 * anth.HAND_LENGTH * H, r * 0.8)
        hand = _Shape("sphere", centre, np.eye(3), np.array([r, 0, 0]), f"hand:{side}", f"{names[w]}:hand")
        shapes[carrier].append(hand)
    # feet: boxes with their soles on the floor when the data's foot is planted
    width = anth.FOOT_WIDTH * H
    for side, leg in plan.legs.items():
        a, t = leg.distal, leg.tip
        if a == leg.middle:
            continue
        fr = feet[side]
        carrier = a if a in body_set else leg.middle
        fa: _FootFrame = fr["ankle"]
        if t >= 0:
            front = float(np.dot(sk.offsets[t], fa.fwd))
        elif leg.tip_end >= 0 and np.linalg.norm(sk.offsets[leg.tip_end]) > 0.01:
            # an end site under the ankle often marks the ball of the foot, not the toe tip
            shortest = 0.8 * (anth.FOOT_LENGTH - anth.HEEL_BEHIND_ANKLE) * H
            front = max(float(np.dot(sk.offsets[leg.tip_end], fa.fwd)), shortest)
        else:
            front = (anth.FOOT_LENGTH - anth.HEEL_BEHIND_ANKLE) * H
        front = max(front, 0.03 * H)
        back = anth.HEEL_BEHIND_ANKLE * H
        thick = max(fa.depth, 0.02)
        box = _foot_box(fa, back, front, width, thick, f"{sk.names[a]}:foot", f"foot:{side}")
        if carrier != a:  # the ankle is an end site: the box hangs off the shank at the ankle
            box.pos = box.pos + sk.offsets[a]
        shapes[carrier].append(box)
        if t >= 0 and t in body_set:
            ft: _FootFrame = fr["toe"]
            if leg.tip_end >= 0 and np.linalg.norm(sk.offsets[leg.tip_end]) > 0.01:
                tl = max(float(np.dot(sk.offsets[leg.tip_end], ft.fwd)), 0.01)
            else:
                tl = anth.TOE_LENGTH * H
            tthick = float(np.clip(ft.depth + 0.005, 0.015, max(thick, 0.015)))
            shapes[t].append(_foot_box(ft, 0.005, tl, 0.9 * width, tthick, f"{sk.names[t]}:toe", f"foot:{side}"))
    return shapes


# ----------------------------------------------------------------------------------------- mass
def _axial_pieces(
    plan: anth.BodyPlan, sk: Skeleton, M: float, H: float
) -> list[tuple[int, float, np.ndarray, np.ndarray]]:
    """(body, mass, com, inertia about com) along the trunk-and-head line, densities from de Leva."""
    trunk_len = plan.s_cerv - plan.s_midh
    bounds = [plan.s_midh]
    dens = []  # (s0, s1, mass, a, b)
    tot_mm = sum(x[2] for x in anth.TRUNK_SUBSEGMENTS)
    for _name, frac, mm, com in anth.TRUNK_SUBSEGMENTS:
        s0 = bounds[-1]
        s1 = s0 + trunk_len * mm / tot_mm
        bounds.append(s1)
        a, b = anth.linear_density(com)
        dens.append((s0, s1, frac * M, a, b))
    a, b = anth.linear_density(1.0 - anth.DE_LEVA_MALE["head"].com)
    dens.append((plan.s_cerv, plan.s_vert, anth.DE_LEVA_MALE["head"].mass * M, a, b))

    def rho(s: np.ndarray) -> np.ndarray:
        out = np.zeros_like(s)
        for s0, s1, m, a_, b_ in dens:
            if s1 - s0 <= 1e-9:
                continue
            x = (s - s0) / (s1 - s0)
            inside = (x >= 0) & (x < 1) if s1 < plan.s_vert else (x >= 0) & (x <= 1)
            out = np.where(inside, m / (s1 - s0) * (a_ + b_ * x), out)
        return out

    k_trunk = anth.DE_LEVA_MALE["trunk"].r_longitudinal * (603.3 / 1741.0) * H
    k_head = anth.DE_LEVA_MALE["head"].r_longitudinal * anth.HEAD_NECK_LENGTH * H
    pieces: list[tuple[int, np.ndarray, np.ndarray, float, float]] = []  # body, p0, p1, s0, s1 (local frame)
    ax = plan.axial
    if plan.s_midh < 0:
        pieces.append((ax[0], plan.midh_local.copy(), np.zeros(3), plan.s_midh, 0.0))
    for i in range(len(ax) - 1):
        pieces.append((ax[i], np.zeros(3), sk.offsets[ax[i + 1]].copy(), float(plan.s[i]), float(plan.s[i + 1])))
    pieces.append((ax[-1], np.zeros(3), plan.head_dir * (plan.s_vert - plan.s[-1]), float(plan.s[-1]), plan.s_vert))
    out = []
    n = 400
    for body, p0, p1, s0, s1 in pieces:
        if s1 - s0 <= 1e-6:
            continue
        ss = s0 + (np.arange(n) + 0.5) / n * (s1 - s0)
        w = rho(ss) * (s1 - s0) / n
        m = float(w.sum())
        if m <= 0:
            continue
        sc = float((w * ss).sum() / m)
        var = float((w * (ss - sc) ** 2).sum() / m)
        x = (sc - s0) / (s1 - s0)
        com = p0 + x * (p1 - p0)
        u = anth._unit(p1 - p0, plan.up)
        k = k_head if sc > plan.s_cerv else k_trunk
        scale = (np.linalg.norm(p1 - p0) / (s1 - s0)) ** 2  # arclength -> straight piece in the frame
        i_long = m * k * k
        i_perp = m * (var * scale + k * k / 2)
        R = _frame_from_axis(u, plan.forward)
        out.append((body, m, com, R @ np.diag([i_perp, i_perp, i_long]) @ R.T))
    return out


def _limb_piece(plan: anth.BodyPlan, sk: Skeleton, j: int, nxt: int, params: anth.SegmentParams, M: float):
    off = sk.offsets[nxt]
    L = float(np.linalg.norm(off))
    m = params.mass * M
    if L < 1e-4:
        r = (3 * m / (4 * math.pi * 1000.0)) ** (1 / 3)
        return m, np.zeros(3), np.eye(3) * 0.4 * m * r * r
    R = _frame_from_axis(off, plan.forward)  # columns: sagittal-ish (forward), lateral, long
    # about the antero-posterior axis (in the frontal plane) and about the lateral axis (sagittal plane)
    I = m * (L * np.array([params.r_sagittal, params.r_transverse, params.r_longitudinal])) ** 2
    return m, params.com * off, R @ np.diag(I) @ R.T


def _inertials(
    plan: anth.BodyPlan, sk: Skeleton, bodies: list[int], shapes: dict[int, list[_Shape]], M: float, H: float
) -> dict[int, list]:
    """Per body: (mass, com (3), inertia 3x3 about com), summing to ``M`` exactly."""
    parts: dict[int, list[tuple[float, np.ndarray, np.ndarray]]] = {j: [] for j in bodies}
    body_set = set(bodies)
    if plan.humanoid:
        for body, m, com, I in _axial_pieces(plan, sk, M, H):
            if body in body_set:
                parts[body].append((m, com, I))
        for limbs, segs in ((plan.legs, ("thigh", "shank")), (plan.arms, ("upper_arm", "forearm"))):
            for limb in limbs.values():
                for j, nxt, name in ((limb.proximal, limb.middle, segs[0]), (limb.middle, limb.distal, segs[1])):
                    if j in body_set and nxt != j:
                        parts[j].append(_limb_piece(plan, sk, j, nxt, anth.DE_LEVA_MALE[name], M))
        # foot and hand groups: the segment's mass over its shapes, by volume
        groups: dict[str, list[tuple[int, _Shape]]] = {}
        for j, lst in shapes.items():
            for sh in lst:
                if sh.group:
                    groups.setdefault(sh.group, []).append((j, sh))
        for g, members in groups.items():
            seg_name = g.split(":")[0]
            mg = anth.DE_LEVA_MALE[seg_name].mass * M
            vol = sum(sh.volume() for _, sh in members)
            for j, sh in members:
                m = mg * sh.volume() / vol
                parts[j].append((m, sh.pos.copy(), sh.inertia(m)))
    else:
        for j, lst in shapes.items():
            for sh in lst:
                m = 1000.0 * sh.volume()
                parts[j].append((m, sh.pos.copy(), sh.inertia(m)))
    tiny = _TINY_MASS_FRACTION * M
    r_tiny = 0.02 * H
    out = {}
    for j in bodies:
        ps = parts[j]
        if not ps or sum(p[0] for p in ps) <= 0.0:  # a helper that carries no segment
            c = np.mean([sh.pos for sh in shapes[j]], axis=0) if shapes[j] else np.zeros(3)
            ps = [*ps, (tiny, c, np.eye(3) * 0.4 * tiny * r_tiny**2)]
        m = sum(p[0] for p in ps)
        com = sum(p[0] * p[1] for p in ps) / m
        I = np.zeros((3, 3))
        for mi, ci, Ii in ps:
            d = ci - com
            I += Ii + mi * (np.dot(d, d) * np.eye(3) - np.outer(d, d))
        out[j] = [m, com, I]
    total = sum(v[0] for v in out.values())
    s = M / total
    for v in out.values():
        v[0] *= s
        v[2] = v[2] * s
    return out


def _principal(I: np.ndarray, m: float) -> tuple[np.ndarray, np.ndarray]:
    """Diagonal inertia and its frame quaternion; eigenvalues floored for a valid (PD) tensor."""
    I = 0.5 * (I + I.T)
    w, V = np.linalg.eigh(I)
    # eigenvectors are defined up to sign, and LAPACK's choice flips with round-off in I: each of
    # the first two axes is signed by its first clearly non-zero component and the third
    # completes a right-handed frame; the quaternion (q ~ -q) likewise, with round-off-sized
    # components zeroed, so that the same body gives the same MJCF text however its inertia was
    # accumulated
    for k in range(2):
        V[:, k] = _signed(V[:, k])
    V[:, 2] = np.cross(V[:, 0], V[:, 1])
    floor = max(m * 1e-6, 1e-10)  # (1 mm)^2 radius of gyration
    w = np.maximum(w, floor)
    q = matrix_to_quat(V)
    q = np.where(np.abs(q) < 1e-12, 0.0, q)
    return w, _signed(q / np.linalg.norm(q))


def _signed(v: np.ndarray, tol: float = 1e-6) -> np.ndarray:
    """``v`` or ``-v``, whichever has its first component above ``tol`` in magnitude positive."""
    big = np.nonzero(np.abs(v) > tol)[0]
    return -v if big.size and v[big[0]] < 0 else v


# ----------------------------------------------------------------------------------------- joints
def _hinge_axis(plan: anth.BodyPlan, sk: Skeleton, j: int, ref: Motion | None) -> np.ndarray:
    """Default: knee flexes the shank backward, elbow the forearm forward (rest pose frames)."""
    seg = plan.segment[j]
    limb = plan.limb_of(j)
    default = plan.left.copy()
    if limb is not None and j == limb.middle and limb.distal != j:
        b = anth._unit(sk.offsets[limb.distal])
        d = -plan.forward if seg == "shank" else plan.forward
        ax = np.cross(b, d)
        if np.linalg.norm(ax) > 1e-3:
            default = anth._unit(ax)
        elif seg == "forearm":
            default = -plan.left
    if ref is not None and ref.rotations is not None:
        q = quat_normalize(ref.rotations[:, j])
        q = np.where(q[:, :1] < 0, -q, q)
        ang = 2 * np.arctan2(np.linalg.norm(q[:, 1:], axis=1), q[:, 0])
        v = q[:, 1:]
        n = np.linalg.norm(v, axis=1, keepdims=True)
        rv = np.where(n > 1e-12, v / np.maximum(n, 1e-12), 0.0) * ang[:, None]
        C = rv.T @ rv
        if np.trace(C) > 1e-10:
            w, V = np.linalg.eigh(C)
            ax = V[:, -1]
            if np.dot(ax, default) < 0:
                ax = -ax
            return ax
    return default


def _parse_kinds(joint_types: Mapping[str, str] | None, sk: Skeleton) -> dict[int, tuple[str, np.ndarray | None]]:
    out: dict[int, tuple[str, np.ndarray | None]] = {}
    if not joint_types:
        return out
    for name, kind in joint_types.items():
        if name not in sk.names:
            raise UsageError(f"joint_types names {name!r}, which is not a joint; joints: {', '.join(sk.names)}")
        text = str(kind).strip().lower()
        axis = None
        if ":" in text:
            text, ax = text.split(":", 1)
            try:
                axis = np.array([float(x) for x in ax.split(",")], float)
            except ValueError:
                axis = None
            if axis is None or axis.shape != (3,) or np.linalg.norm(axis) < 1e-9:
                raise UsageError(
                    f"joint_types[{name!r}] = {kind!r}: the axis must be three numbers, e.g. 'hinge:0,1,0'"
                )
            axis = axis / np.linalg.norm(axis)
        if text not in _KIND_ALIASES:
            raise UsageError(f"joint_types[{name!r}] = {kind!r}; choose one of: ball, hinge, hinge:x,y,z, fixed")
        out[sk.index(name)] = (_KIND_ALIASES[text], axis)
    return out


# ----------------------------------------------------------------------------------------- build
_CACHE: OrderedDict[tuple, Humanoid] = OrderedDict()
_CACHE_SIZE = 16


def clear_cache() -> None:
    _CACHE.clear()


def _fingerprint(m: Motion | None) -> str | None:
    if m is None:
        return None
    h = hashlib.sha1()
    h.update(np.round(m.positions, 4).tobytes())
    if m.rotations is not None:
        h.update(np.round(m.rotations, 5).tobytes())
    h.update(repr(sorted((str(k), str(v)) for k, v in m.meta.items() if k == "joint_types")).encode())
    return h.hexdigest()


def _meta_joint_types(value: Any, sk: Skeleton) -> dict[str, str] | None:
    """A loader's ``meta["joint_types"]``: a name -> type mapping or one type per joint (DeepMimic)."""
    if isinstance(value, Mapping):
        out = {str(k): str(v) for k, v in value.items() if k in sk.names}
    elif isinstance(value, (list, tuple)) and len(value) == sk.num_joints:
        out = {sk.names[j]: str(v) for j, v in enumerate(value)}
    else:
        return None
    # the root's "none" and any types this model has no use for are left to the defaults
    keep = set(_KIND_ALIASES) - {"none", "free"}
    out = {k: v for k, v in out.items() if str(v).strip().lower() in keep}
    return out or None


def build_humanoid(
    skeleton: Skeleton,
    *,
    reference: Motion | None = None,
    mass: float | None = None,
    joint_types: Mapping[str, str] | None = None,
) -> Humanoid:
    """The MuJoCo humanoid for ``skeleton`` (cached on the skeleton and the rounded parameters).

    Args:
        reference: a clip on this skeleton. Its low foot-joint heights (5th percentile) set how far
            the soles lie below the ankle and toe joints, its planted feet set the soles'
            orientation, its rotations widen joint ranges and fit hinge axes. Without it,
            anthropometric defaults and the rest pose are used (fine when the rest pose stands).
        mass: total mass, kg (default ``22 h^2`` for the standing height ``h``).
        joint_types: joint name -> ``"ball"`` | ``"hinge"`` (axis fitted to the reference's
            rotations, else the anatomical flexion axis) | ``"hinge:x,y,z"`` | ``"fixed"``.
            Aliases ``spherical``/``revolute`` are accepted. Default: the reference's
            ``meta["joint_types"]`` if any (DeepMimic), else ball joints.
    """
    if reference is not None:
        rs = reference.skeleton
        if rs.names != skeleton.names or not np.array_equal(rs.parents, skeleton.parents):
            raise UsageError("the reference motion's skeleton differs from the skeleton to build")
    if mass is not None and not (np.isfinite(mass) and mass > 0):
        raise UsageError(f"mass must be a positive number of kg, got {mass}")
    if joint_types is None and reference is not None:
        joint_types = _meta_joint_types(reference.meta.get("joint_types"), skeleton)
    key = (
        skeleton.key(),
        tuple(skeleton.end_site.tolist()),
        None if mass is None else round(float(mass), 6),
        None if joint_types is None else tuple(sorted((str(k), str(v)) for k, v in joint_types.items())),
        _fingerprint(reference),
    )
    hit = _CACHE.get(key)
    if hit is not None:
        _CACHE.move_to_end(key)
        return hit
    h = _build(skeleton, reference, mass, joint_types)
    _CACHE[key] = h
    while len(_CACHE) > _CACHE_SIZE:
        _CACHE.popitem(last=False)
    return h


def _build(sk: Skeleton, ref: Motion | None, mass: float | None, joint_types: Mapping[str, str] | None) -> Humanoid:
    plan0 = anth.body_plan(sk)
    ankle_h = None
    if ref is not None and plan0.legs:
        za = np.concatenate([ref.positions[:, leg.distal, 2] for leg in plan0.legs.values()])
        ankle_h = float(np.clip(np.percentile(za, 5), 0.015, 0.2))
    plan = anth.body_plan(sk, ankle_height=ankle_h)
    if plan.humanoid and not plan.anatomical_rest and (ref is None or ref.rotations is None):
        warnings.warn(
            "the skeleton's rest pose is not a standing pose: without a reference motion with rotations the "
            "soles' orientation is a guess; pass reference=",
            stacklevel=3,
        )
    H = plan.height
    M = float(mass) if mass is not None else anth.mass_from_height(H)
    J = sk.num_joints
    pel = plan.pelvis
    anc = []
    j = int(sk.parents[pel])
    while j >= 0:
        anc.append(j)
        j = int(sk.parents[j])
    anc_set = set(anc)
    bodies = [j for j in range(J) if j not in anc_set and not sk.end_site[j]]
    body_set = set(bodies)
    kinds = _parse_kinds(joint_types, sk)
    feet = _foot_frames(plan, sk, ref, H) if plan.humanoid else {}
    shapes = _shapes(plan, sk, bodies, feet, H) if plan.humanoid else _generic_shapes(sk, bodies, H)
    inert = _inertials(plan, sk, bodies, shapes, M, H)
    mscale = M / 70.0

    spec = mujoco.MjSpec()
    spec.modelname = "physproj_humanoid"
    spec.compiler.degree = False
    spec.compiler.autolimits = True
    spec.compiler.fusestatic = False
    spec.option.timestep = TIMESTEP
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.gravity = [0.0, 0.0, -9.81]
    floor = spec.worldbody.add_geom(
        name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[0.0, 0.0, 0.05], pos=[0.0, 0.0, 0.0]
    )
    floor.contype, floor.conaffinity = 1, 1
    floor.friction = list(FRICTION)
    floor.solref = list(CONTACT_SOLREF)
    floor.rgba = [0.8, 0.8, 0.8, 1.0]
    spec.worldbody.add_light(
        name="sun", pos=[0.0, 0.0, 5.0], dir=[0.0, 0.0, -1.0], type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL
    )

    rest = sk.rest_positions()
    mj_body: dict[int, Any] = {}
    kind_of = ["none"] * J
    axis_of = np.zeros((J, 3))
    actuators: list[tuple[str, int, list[float], float]] = []
    ref_rot = quat_normalize(ref.rotations) if (ref is not None and ref.rotations is not None) else None

    for j in bodies:
        parent = int(sk.parents[j])
        if j == pel:
            b = spec.worldbody.add_body(name=sk.names[j], pos=rest[j].tolist(), quat=[1.0, 0.0, 0.0, 0.0])
            b.add_freejoint(name=sk.names[j])
            kind_of[j] = "free"
        else:
            b = mj_body[parent].add_body(name=sk.names[j], pos=sk.offsets[j].tolist(), quat=[1.0, 0.0, 0.0, 0.0])
            seg = plan.segment[j]
            kind, axis = kinds.get(j, ("ball", None))
            if kind == "none":
                kind = "ball"
            tau = TORQUE_LIMITS_70KG.get(seg, TORQUE_LIMITS_70KG["other"]) * mscale
            arm = _ARMATURE_PER_NM * tau
            if kind == "ball":
                jt = b.add_joint(name=sk.names[j], type=mujoco.mjtJoint.mjJNT_BALL, armature=arm)
                lim = _ball_limit(plan, seg, None if ref_rot is None else ref_rot[:, j])
                if lim is not None:
                    jt.limited = mujoco.mjtLimited.mjLIMITED_TRUE
                    jt.range = [0.0, lim]
                else:
                    jt.limited = mujoco.mjtLimited.mjLIMITED_FALSE
                for ax_name, g in (("x", [1.0, 0, 0]), ("y", [0, 1.0, 0]), ("z", [0, 0, 1.0])):
                    actuators.append((f"{sk.names[j]}:{ax_name}", j, g, tau))
            elif kind == "hinge":
                if axis is None:
                    axis = _hinge_axis(plan, sk, j, ref)
                axis_of[j] = axis
                jt = b.add_joint(name=sk.names[j], type=mujoco.mjtJoint.mjJNT_HINGE, axis=axis.tolist(), armature=arm)
                lo_hi = _hinge_limit(plan, seg, None if ref_rot is None else _twist_angle(ref_rot[:, j], axis))
                if lo_hi is not None:
                    jt.limited = mujoco.mjtLimited.mjLIMITED_TRUE
                    jt.range = list(lo_hi)
                else:
                    jt.limited = mujoco.mjtLimited.mjLIMITED_FALSE
                actuators.append((sk.names[j], j, [1.0, 0, 0], tau))
            kind_of[j] = kind
        mj_body[j] = b
        m, com, I = inert[j]
        diag, iq = _principal(I, m)
        b.mass = float(m)
        b.ipos = com.tolist()
        b.inertia = diag.tolist()
        b.iquat = iq.tolist()
        b.explicitinertial = True
        for sh in shapes[j]:
            g = b.add_geom(name=sh.name, pos=sh.pos.tolist(), quat=matrix_to_quat(sh.rot).tolist())
            if sh.kind == "capsule":
                g.type = mujoco.mjtGeom.mjGEOM_CAPSULE
                g.size = [float(sh.size[0]), float(max(sh.size[1], 1e-6)), 0.0]
            elif sh.kind == "sphere":
                g.type = mujoco.mjtGeom.mjGEOM_SPHERE
                g.size = [float(sh.size[0]), 0.0, 0.0]
            else:
                g.type = mujoco.mjtGeom.mjGEOM_BOX
                g.size = [float(x) for x in sh.size[:3]]
            g.contype, g.conaffinity = 0, 1  # touches the floor (contype 1), never another body geom
            g.friction = list(FRICTION)
            g.solref = list(CONTACT_SOLREF)
            g.rgba = [0.45, 0.55, 0.7, 1.0] if not sh.group.startswith("foot") else [0.35, 0.35, 0.4, 1.0]
    for name, j, gear, tau in actuators:
        a = spec.add_actuator(name=name, target=sk.names[j], trntype=mujoco.mjtTrn.mjTRN_JOINT)
        a.set_to_motor()
        a.gear = [*gear, 0.0, 0.0, 0.0]
        a.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
        a.ctrlrange = [-tau, tau]

    spec.compile()
    xml = spec.to_xml()
    # Simulate the model *of the MJCF text*: the text rounds masses, inertias and sizes to 6
    # significant digits, so the compiled spec differs from it by ~1e-6 relative, which a replay
    # of the output's torques on the output's MJCF amplified to millimetres within 0.4 s.
    model = mujoco.MjModel.from_xml_string(xml)
    body_of = np.full(J, -1, int)
    qadr = np.full(J, -1, int)
    vadr = np.full(J, -1, int)
    for j in bodies:
        bid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, sk.names[j])
        body_of[j] = bid
        if kind_of[j] in ("free", "ball", "hinge"):
            jid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, sk.names[j])
            qadr[j] = model.jnt_qposadr[jid]
            vadr[j] = model.jnt_dofadr[jid]
    foot_geoms: dict[str, tuple[int, ...]] = {}
    for side in plan.legs:
        ids = []
        for j, lst in shapes.items():
            for sh in lst:
                if sh.group == f"foot:{side}" and sh.kind == "box":
                    ids.append(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, sh.name))
        foot_geoms[side] = tuple(sorted(ids))
    sole = {side: (feet[side]["ankle"].depth, feet[side]["toe"].depth) for side in feet}
    contact = _contact_bodies(plan, sk, body_set)
    return Humanoid(
        model=model,
        mjcf=xml,
        skeleton=sk,
        root_joint=pel,
        body_of_joint=body_of,
        qpos_adr=qadr,
        dof_adr=vadr,
        joint_kind=tuple(kind_of),
        hinge_axis=axis_of,
        segment=plan.segment,
        total_mass=float(np.sum(model.body_mass)),
        height=float(H),
        torque_limit=model.actuator_ctrlrange[:, 1] * model.actuator_gainprm[:, 0],
        actuator_joint=np.array([a[1] for a in actuators], int),
        foot_geoms=foot_geoms,
        sole_height=sole,
        contact_bodies=contact,
        _ancestors=tuple(anc),
    )


def _ball_limit(plan: anth.BodyPlan, seg: str, ref_q: np.ndarray | None) -> float | None:
    """Max rotation angle (rad) of a ball joint, or None for unlimited."""
    obs = None
    if ref_q is not None:
        obs = float(np.max(2 * np.arctan2(np.linalg.norm(ref_q[:, 1:], axis=1), np.abs(ref_q[:, 0]))))
    if plan.anatomical_rest:
        lim = math.radians(_BALL_RANGE_DEG.get(seg, 180.0))
        if obs is not None:
            lim = max(lim, obs + _RANGE_MARGIN)
    elif obs is not None:
        lim = obs + 2 * _RANGE_MARGIN  # a rest pose that does not stand: only the data tells
    else:
        return None
    return None if lim >= 0.97 * math.pi else lim


def _hinge_limit(plan: anth.BodyPlan, seg: str, ref_ang: np.ndarray | None) -> tuple[float, float] | None:
    lo, hi = (math.radians(x) for x in _HINGE_RANGE_DEG.get(seg, (-180.0, 180.0)))
    if not plan.anatomical_rest:
        lo, hi = -math.pi, math.pi
    if ref_ang is not None and len(ref_ang):
        lo = min(lo, float(ref_ang.min()) - _RANGE_MARGIN)
        hi = max(hi, float(ref_ang.max()) + _RANGE_MARGIN)
    if hi - lo >= 1.97 * math.pi:
        return None
    return lo, hi


def _contact_bodies(plan: anth.BodyPlan, sk: Skeleton, body_set: set[int]) -> dict[str, tuple[str, ...]]:
    names = sk.names
    out: dict[str, tuple[str, ...]] = {}
    for side, leg in plan.legs.items():
        foot = [j for j in (leg.distal, leg.tip) if j >= 0 and j in body_set and plan.segment[j] in ("foot", "toe")]
        if not foot and leg.middle in body_set:
            foot = [leg.middle]
        out[f"{side}_foot"] = tuple(names[j] for j in foot)
        out[f"{side}_knee"] = tuple(names[j] for j in (leg.proximal, leg.middle) if j in body_set)
    for side, arm in plan.arms.items():
        hand = [
            j
            for j in range(sk.num_joints)
            if j in body_set and plan.side[j] == side and plan.segment[j] in ("hand", "finger")
        ]
        if not hand and arm.middle in body_set:
            hand = [arm.middle]
        out[f"{side}_hand"] = tuple(names[j] for j in hand)
    out["back"] = tuple(names[j] for j in plan.axial if j in body_set and plan.segment[j] in ("pelvis", "trunk"))
    if plan.head in body_set and plan.segment[plan.head] == "head":
        out["head"] = (names[plan.head],)
    return out


def _generic_shapes(sk: Skeleton, bodies: list[int], H: float) -> dict[int, list[_Shape]]:
    """Non-human skeletons: a capsule per bone, a sphere for bodies without bones."""
    shapes: dict[int, list[_Shape]] = {j: [] for j in bodies}
    for c in range(1, sk.num_joints):
        p = int(sk.parents[c])
        if p in shapes and np.linalg.norm(sk.offsets[c]) > 1e-3:
            L = float(np.linalg.norm(sk.offsets[c]))
            r = float(np.clip(0.12 * L, 0.005, 0.05 * H))
            shapes[p].append(_capsule(np.zeros(3), sk.offsets[c].copy(), r, f"{sk.names[p]}:bone:{sk.names[c]}"))
    for j, lst in shapes.items():
        if not lst:
            ball = _Shape("sphere", np.zeros(3), np.eye(3), np.array([0.02 * H, 0, 0]), "", f"{sk.names[j]}:sphere")
            lst.append(ball)
    return shapes


def export_mjcf(humanoid: Humanoid) -> str:
    """The humanoid's MJCF text (floor, bodies, joints, actuators, options)."""
    return humanoid.mjcf
