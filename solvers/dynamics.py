"""Symbolic rigid-body dynamics of a MuJoCo model, written in CasADi from the model's own numbers.

:func:`rigid_body_model` reads the body tree of a ``mujoco.MjModel`` (``body_parentid``,
``body_pos``/``body_quat``, joint types/axes/anchors, ``body_mass``, ``body_ipos``,
``body_iquat``, ``body_inertia``, ``dof_armature``, ``dof_damping``, hinge/slide stiffness) and
returns a :class:`RigidBodyModel` whose methods build CasADi expressions (SX, MX or numeric DM)
for

* forward kinematics (``xpos``, ``xquat``, ``xmat`` exactly as ``mj_kinematics``; points and
  point velocities on bodies),
* inverse dynamics by the recursive Newton-Euler algorithm in MuJoCo's generalised coordinates
  (``rne(q, v, a) = M(q) a + c(q, v) - qfrc_passive``, i.e. ``qfrc_inverse`` of ``mj_inverse``
  with constraints disabled), optionally minus ``J^T F`` of external point forces,
* the joint-space mass matrix (``mj_fullM``, armature included),
* position integration ``q (+) v dt`` on the quaternion manifold (``mj_integratePos``).

Coordinates (MuJoCo's, checked against ``mj_integratePos`` in the tests):

* free joint: ``qpos = (x, y, z, qw, qx, qy, qz)``; ``qvel = (world-frame linear velocity of the
  body origin, BODY-frame angular velocity)``; ``quat_next = quat * exp(omega dt)``;
* ball joint: ``qpos`` a unit quaternion (child relative to parent), ``qvel`` the angular
  velocity in the child (body) frame; ``quat_next = quat * exp(omega dt)``;
* hinge/slide: one scalar; the angle/offset is ``qpos - qpos0`` (``qpos0`` is the joint's
  ``ref``).

Spatial algebra: every motion/force vector is 6-D ``(angular; linear)`` in world axes referred
to the world origin (MuJoCo refers its ``cdof``/``cvel`` to the subtree centre of mass instead;
the joint-space results are identical). The degree-of-freedom axes follow ``mj_comPos``
(ball/free rotational axes are the body's final frame axes) and the velocity-product terms follow
``mj_comVel`` (free-joint translations are world-fixed; the other axes move with the velocity
accumulated before them), so the symbolic results equal MuJoCo's to rounding error.

Not modelled (a :class:`~physproj.errors.UsageError` says so): mocap bodies, gravity
compensation, ball/free joint springs. Contacts, joint limits and other constraints are the
caller's business (``spacetime`` adds them).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import casadi as ca
import mujoco
import numpy as np

from physproj.errors import UsageError

__all__ = [
    "RigidBodyModel",
    "Kinematics",
    "ExternalForce",
    "rigid_body_model",
    "rne",
    "quat_mul",
    "quat_conj",
    "quat_to_matrix",
    "quat_exp",
    "quat_gibbs",
]

_FREE = int(mujoco.mjtJoint.mjJNT_FREE)
_BALL = int(mujoco.mjtJoint.mjJNT_BALL)
_SLIDE = int(mujoco.mjtJoint.mjJNT_SLIDE)
_HINGE = int(mujoco.mjtJoint.mjJNT_HINGE)

Expr = Any  # ca.SX | ca.MX | ca.DM


# ---------------------------------------------------------------------------------------------
# quaternion helpers on CasADi column vectors (wxyz)
# ---------------------------------------------------------------------------------------------


def quat_mul(a: Expr, b: Expr) -> Expr:
    """Hamilton product ``a * b`` of ``(4, 1)`` quaternions (apply ``b`` then ``a``)."""
    aw, ax, ay, az = a[0], a[1], a[2], a[3]
    bw, bx, by, bz = b[0], b[1], b[2], b[3]
    return ca.vertcat(
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


def quat_conj(q: Expr) -> Expr:
    return ca.vertcat(q[0], -q[1], -q[2], -q[3])


def quat_to_matrix(q: Expr) -> Expr:
    """``(3, 3)`` rotation matrix of a unit ``(4, 1)`` quaternion (``v_parent = R v_child``)."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    return ca.vertcat(
        ca.horzcat(1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
        ca.horzcat(2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
        ca.horzcat(2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)),
    )


# Taylor coefficients of cos(t/2) and sin(t/2)/t in s = t^2 (smooth at t = 0, unlike the closed form,
# whose derivatives are 0/0 there). Evaluated on t / 4 and squared twice, 9 terms are exact to
# ~1e-15 for |t| <= pi and to ~1e-12 for |t| <= 4 pi.
_N_TAYLOR = 9


def _coeffs() -> tuple[list[float], list[float]]:
    from math import factorial

    cos_c = [(-1.0) ** n / (4.0**n * factorial(2 * n)) for n in range(_N_TAYLOR)]
    sin_c = [(-1.0) ** n / (2.0 ** (2 * n + 1) * factorial(2 * n + 1)) for n in range(_N_TAYLOR)]
    return cos_c, sin_c


_COS_C, _SIN_C = _coeffs()


def _horner(c: list[float], s: Expr) -> Expr:
    out = c[-1]
    for coef in reversed(c[:-1]):
        out = out * s + coef
    return out


def quat_exp(w: Expr) -> Expr:
    """Unit quaternion ``exp(w)`` of a rotation vector ``w (3, 1)`` (angle ``|w|`` about ``w/|w|``).

    Smooth everywhere (Taylor series of the quarter angle, then two squarings); accurate to
    ~1e-12 for ``|w| <= 4 pi``.
    """
    u = w / 4.0
    s = ca.dot(u, u)
    e = ca.vertcat(_horner(_COS_C, s), _horner(_SIN_C, s) * u)
    e = quat_mul(e, e)
    return quat_mul(e, e)


def quat_gibbs(d: Expr) -> Expr:
    """Unit quaternion ``normalize(1, d/2)`` of a Gibbs vector ``d (3, 1)``.

    A smooth chart of the rotations within 180 degrees of the identity; ``quat_gibbs(d)`` equals
    ``exp(d)`` to second order, so ``d`` is the rotation vector for small rotations.
    """
    h = d / 2.0
    return ca.vertcat(1.0, h) / ca.sqrt(1.0 + ca.dot(h, h))


def _quat_normalize(q: Expr) -> Expr:
    return q / ca.sqrt(ca.dot(q, q))


def _axis_angle(axis: np.ndarray, angle: Expr) -> Expr:
    return ca.vertcat(ca.cos(angle / 2), ca.sin(angle / 2) * ca.DM(axis))


def _cross_motion(v: Expr, m: Expr) -> Expr:
    """Spatial motion cross product ``v x m`` of 6-D ``(angular; linear)`` vectors."""
    w, vl = v[0:3], v[3:6]
    return ca.vertcat(ca.cross(w, m[0:3]), ca.cross(w, m[3:6]) + ca.cross(vl, m[0:3]))


def _cross_force(v: Expr, f: Expr) -> Expr:
    """Spatial force cross product ``v x* f``."""
    w, vl = v[0:3], v[3:6]
    return ca.vertcat(ca.cross(w, f[0:3]) + ca.cross(vl, f[3:6]), ca.cross(w, f[3:6]))


def _as_expr(x: Any) -> Expr:
    if isinstance(x, (ca.SX, ca.MX, ca.DM)):
        return x
    return ca.DM(np.asarray(x, dtype=float).reshape(-1, 1))


# ---------------------------------------------------------------------------------------------
# model description
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Joint:
    id: int
    type: int
    qadr: int
    dadr: int
    axis: np.ndarray  # (3,) body frame
    pos: np.ndarray  # (3,) anchor, body frame
    qpos0: float  # hinge/slide reference


@dataclass(frozen=True)
class _Body:
    id: int
    parent: int
    pos: np.ndarray
    quat: np.ndarray
    mass: float
    ipos: np.ndarray
    iquat: np.ndarray
    inertia: np.ndarray
    joints: tuple[_Joint, ...]


@dataclass(frozen=True)
class ExternalForce:
    """A world-frame force ``force (3, 1)`` applied at the world point ``point (3, 1)`` of ``body``."""

    body: int
    point: Expr
    force: Expr


@dataclass(frozen=True, eq=False)
class Kinematics:
    """Result of :meth:`RigidBodyModel.kinematics` (lists indexed by body id; world body = 0).

    Attributes:
        xpos: ``(3, 1)`` body frame origins (world).
        xquat: ``(4, 1)`` body orientations (wxyz).
        xmat: ``(3, 3)`` body rotation matrices.
        xipos: ``(3, 1)`` body centres of mass.
        cdof: ``(6, nv)`` degree-of-freedom motion axes (angular; linear at the world origin).
    """

    xpos: list
    xquat: list
    xmat: list
    xipos: list
    cdof: list  # per dof (6, 1)


@dataclass(frozen=True, eq=False)
class RigidBodyModel:
    """Symbolic dynamics of one MuJoCo model (build with :func:`rigid_body_model`).

    Attributes:
        nq, nv, nbody: sizes as in the MjModel.
        gravity: ``(3,)`` ``opt.gravity``.
        armature, damping: ``(nv,)`` ``dof_armature``, ``dof_damping``.
        stiffness: ``(nv,)`` hinge/slide spring stiffness per dof, ``qpos_spring`` in ``spring_ref``.
        total_mass: sum of ``body_mass``.
    """

    nq: int
    nv: int
    nbody: int
    gravity: np.ndarray
    armature: np.ndarray
    damping: np.ndarray
    stiffness: np.ndarray
    spring_ref: np.ndarray  # (nv,) qpos_spring of hinge/slide dofs
    total_mass: float
    bodies: tuple[_Body, ...]
    dof_qadr: np.ndarray  # (nv,) qpos address of a hinge/slide dof (-1 otherwise)
    body_names: tuple[str, ...]

    # ----------------------------------------------------------------------------- kinematics
    def kinematics(self, q: Expr, *, normalize: bool = True) -> Kinematics:
        """Forward kinematics of ``q (nq,)`` (``mj_kinematics`` + the ``cdof`` of ``mj_comPos``).

        ``normalize`` divides free/ball quaternions by their norm as MuJoCo does; pass False when
        they are unit by construction (shorter expressions).
        """
        q = _as_expr(q)
        xpos: list = [ca.DM.zeros(3, 1)] * self.nbody
        xquat: list = [ca.DM([1.0, 0.0, 0.0, 0.0])] * self.nbody
        xmat: list = [ca.DM.eye(3)] * self.nbody
        xipos: list = [ca.DM.zeros(3, 1)] * self.nbody
        cdof: list = [None] * self.nv
        for b in self.bodies:
            free = len(b.joints) == 1 and b.joints[0].type == _FREE
            anchors = []
            if free:
                j = b.joints[0]
                p = q[j.qadr : j.qadr + 3]
                qt = q[j.qadr + 3 : j.qadr + 7]
                qt = _quat_normalize(qt) if normalize else qt
                R = quat_to_matrix(qt)
                anchors.append((j, p, None))
            else:
                Rp = xmat[b.parent]
                p = xpos[b.parent] + ca.mtimes(Rp, ca.DM(b.pos))
                qt = quat_mul(xquat[b.parent], ca.DM(b.quat)) if b.parent > 0 else ca.DM(b.quat)
                R = quat_to_matrix(qt) if b.parent > 0 else ca.DM(_np_quat_to_matrix(b.quat))
                for j in b.joints:
                    if j.type == _FREE:
                        raise UsageError(f"body {self.body_names[b.id]!r}: a free joint must be the body's only joint")
                    anchor = p + ca.mtimes(R, ca.DM(j.pos))
                    axis = ca.mtimes(R, ca.DM(j.axis))
                    if j.type == _SLIDE:
                        p = p + axis * (q[j.qadr] - j.qpos0)
                        anchors.append((j, anchor, axis))
                        continue
                    if j.type == _BALL:
                        ql = q[j.qadr : j.qadr + 4]
                        ql = _quat_normalize(ql) if normalize else ql
                    else:  # hinge
                        ql = _axis_angle(j.axis, q[j.qadr] - j.qpos0)
                    qt = quat_mul(qt, ql)
                    R = quat_to_matrix(qt)
                    p = anchor - ca.mtimes(R, ca.DM(j.pos))  # rotation about the anchor
                    anchors.append((j, anchor, axis))
            xpos[b.id] = p
            xquat[b.id] = qt
            xmat[b.id] = R
            xipos[b.id] = p + ca.mtimes(R, ca.DM(b.ipos))
            # dof axes (mj_comPos): ball/free rotations use the body's final frame axes
            for j, anchor, axis in anchors:
                if j.type == _FREE:
                    for i in range(3):
                        e = np.zeros(3)
                        e[i] = 1.0
                        cdof[j.dadr + i] = ca.vertcat(ca.DM.zeros(3, 1), ca.DM(e))
                    for i in range(3):
                        ax = R[:, i]
                        cdof[j.dadr + 3 + i] = ca.vertcat(ax, ca.cross(anchor, ax))
                elif j.type == _BALL:
                    for i in range(3):
                        ax = R[:, i]
                        cdof[j.dadr + i] = ca.vertcat(ax, ca.cross(anchor, ax))
                elif j.type == _HINGE:
                    cdof[j.dadr] = ca.vertcat(axis, ca.cross(anchor, axis))
                else:
                    cdof[j.dadr] = ca.vertcat(ca.DM.zeros(3, 1), axis)
        return Kinematics(xpos=xpos, xquat=xquat, xmat=xmat, xipos=xipos, cdof=cdof)

    def point(self, kin: Kinematics, body: int, local: Any) -> Expr:
        """World position ``(3, 1)`` of the body-frame point ``local (3,)`` of ``body``."""
        return kin.xpos[body] + ca.mtimes(kin.xmat[body], _as_expr(local))

    # ----------------------------------------------------------------------------- velocities
    def _velocities(self, kin: Kinematics, v: Expr) -> tuple[list, list]:
        """Body spatial velocities ``cvel`` and the velocity-product accelerations ``sum cdofdot v``
        per body (``mj_comVel``)."""
        cvel: list = [ca.DM.zeros(6, 1)] * self.nbody
        cbias: list = [ca.DM.zeros(6, 1)] * self.nbody
        for b in self.bodies:
            V = cvel[b.parent]
            bias = ca.DM.zeros(6, 1)
            for j in b.joints:
                if j.type == _FREE:
                    # translations are world-fixed (no cdofdot); rotations see the translated velocity
                    V = V + ca.vertcat(ca.DM.zeros(3, 1), v[j.dadr : j.dadr + 3])
                    rot = _dofs_times(kin.cdof, j.dadr + 3, 3, v)
                    bias = bias + _cross_motion(V, rot)
                    V = V + rot
                elif j.type == _BALL:
                    rot = _dofs_times(kin.cdof, j.dadr, 3, v)
                    bias = bias + _cross_motion(V, rot)
                    V = V + rot
                else:
                    m = kin.cdof[j.dadr] * v[j.dadr]
                    bias = bias + _cross_motion(V, m)
                    V = V + m
            cvel[b.id] = V
            cbias[b.id] = bias
        return cvel, cbias

    def point_velocity(self, kin: Kinematics, v: Expr, body: int, point: Expr) -> Expr:
        """World velocity ``(3, 1)`` of the material point of ``body`` now at world ``point``."""
        cvel, _ = self._velocities(kin, _as_expr(v))
        V = cvel[body]
        return V[3:6] + ca.cross(V[0:3], point)

    # ----------------------------------------------------------------------------- dynamics
    def rne(
        self,
        q: Expr,
        v: Expr,
        a: Expr,
        external: tuple[ExternalForce, ...] | list[ExternalForce] = (),
        *,
        gravity: bool = True,
        passive: bool = True,
        normalize: bool = True,
        kin: Kinematics | None = None,
    ) -> Expr:
        """Inverse dynamics ``tau (nv, 1) = M(q) a + c(q, v) - qfrc_passive - J^T F``.

        With ``passive`` the armature (``+ armature * a``), damping (``+ damping * v``) and
        hinge/slide springs (``+ k (q - qpos_spring)``) are included, matching ``qfrc_inverse``
        of ``mj_inverse`` when constraints are disabled. ``external`` forces act on the bodies
        (world frame, at world points), e.g. contact forces: a motion that they (plus ``tau``)
        explain has ``rne(...) == tau``.
        """
        q, v, a = _as_expr(q), _as_expr(v), _as_expr(a)
        if kin is None:
            kin = self.kinematics(q, normalize=normalize)
        cvel, cbias = self._velocities(kin, v)
        g = np.asarray(self.gravity, float) if gravity else np.zeros(3)
        cacc: list = [ca.vertcat(ca.DM.zeros(3, 1), ca.DM(-g))] * self.nbody  # world accelerates up
        cfrc: list = [ca.DM.zeros(6, 1)] * self.nbody
        for b in self.bodies:
            A = cacc[b.parent] + cbias[b.id]
            for j in b.joints:
                n = _ndof(j.type)
                A = A + _dofs_times(kin.cdof, j.dadr, n, a)
            cacc[b.id] = A
            if b.mass > 0 or np.any(b.inertia > 0):
                I = _world_inertia(kin, b)
                cfrc[b.id] = _inertia_times(b.mass, kin.xipos[b.id], I, A) + _cross_force(
                    cvel[b.id], _inertia_times(b.mass, kin.xipos[b.id], I, cvel[b.id])
                )
        for e in external:
            p, f = _as_expr(e.point), _as_expr(e.force)
            cfrc[e.body] = cfrc[e.body] - ca.vertcat(ca.cross(p, f), f)
        for b in reversed(self.bodies):  # children after parents: accumulate backwards
            if b.parent > 0:
                cfrc[b.parent] = cfrc[b.parent] + cfrc[b.id]
        tau = [None] * self.nv
        for b in self.bodies:
            for j in b.joints:
                for i in range(_ndof(j.type)):
                    tau[j.dadr + i] = ca.dot(kin.cdof[j.dadr + i], cfrc[b.id])
        tau = ca.vertcat(*tau)
        if passive:
            if np.any(self.armature):
                tau = tau + ca.DM(self.armature) * a
            if np.any(self.damping):
                tau = tau + ca.DM(self.damping) * v
            if np.any(self.stiffness):
                qs = ca.vertcat(*[q[int(i)] if i >= 0 else 0.0 for i in self.dof_qadr])
                tau = tau + ca.DM(self.stiffness) * (qs - ca.DM(self.spring_ref))
        return tau

    def mass_matrix(self, q: Expr) -> Expr:
        """Joint-space inertia ``M(q) (nv, nv)`` including armature (as ``mj_fullM``)."""
        q = _as_expr(q)
        sym = ca.MX if isinstance(q, ca.MX) else ca.SX
        a = sym.sym("a", self.nv)
        tau = self.rne(q, ca.DM.zeros(self.nv, 1), a, gravity=False, passive=False)
        M = ca.jacobian(tau, a)
        if np.any(self.armature):
            M = M + ca.diag(ca.DM(self.armature))
        if isinstance(q, ca.DM):
            return ca.Function("M", [a], [M])(ca.DM.zeros(self.nv, 1))
        return ca.substitute(M, a, ca.DM.zeros(self.nv, 1)) if isinstance(M, ca.SX) else M

    # ----------------------------------------------------------------------------- configurations
    def integrate(self, q: Expr, v: Expr, dt: Any = 1.0) -> Expr:
        """``q (+) v dt`` as ``mj_integratePos``: vector joints add, quaternions ``quat * exp(omega dt)``."""
        q, v = _as_expr(q), _as_expr(v)
        parts: list = [None] * self.nq
        for b in self.bodies:
            for j in b.joints:
                if j.type == _FREE:
                    for i in range(3):
                        parts[j.qadr + i] = q[j.qadr + i] + v[j.dadr + i] * dt
                    qn = quat_mul(q[j.qadr + 3 : j.qadr + 7], quat_exp(v[j.dadr + 3 : j.dadr + 6] * dt))
                    for i in range(4):
                        parts[j.qadr + 3 + i] = qn[i]
                elif j.type == _BALL:
                    qn = quat_mul(q[j.qadr : j.qadr + 4], quat_exp(v[j.dadr : j.dadr + 3] * dt))
                    for i in range(4):
                        parts[j.qadr + i] = qn[i]
                else:
                    parts[j.qadr] = q[j.qadr] + v[j.dadr] * dt
        return ca.vertcat(*parts)

    # ----------------------------------------------------------------------------- functions
    def rne_function(self, *, normalize: bool = True) -> ca.Function:
        """CasADi ``Function('rne', [q, v, a], [tau])`` (SX inside)."""
        q, v, a = ca.SX.sym("q", self.nq), ca.SX.sym("v", self.nv), ca.SX.sym("a", self.nv)
        return ca.Function("rne", [q, v, a], [self.rne(q, v, a, normalize=normalize)], ["q", "v", "a"], ["tau"])

    def kinematics_function(self) -> ca.Function:
        """``Function('fk', [q], [xpos (3, nbody), xquat (4, nbody)])``."""
        q = ca.SX.sym("q", self.nq)
        kin = self.kinematics(q)
        return ca.Function("fk", [q], [ca.horzcat(*kin.xpos), ca.horzcat(*kin.xquat)], ["q"], ["xpos", "xquat"])


def _ndof(t: int) -> int:
    return 6 if t == _FREE else 3 if t == _BALL else 1


def _dofs_times(cdof: list, adr: int, n: int, x: Expr) -> Expr:
    out = cdof[adr] * x[adr]
    for i in range(1, n):
        out = out + cdof[adr + i] * x[adr + i]
    return out


def _np_quat_to_matrix(q: np.ndarray) -> np.ndarray:
    m = np.zeros(9)
    mujoco.mju_quat2Mat(m, np.asarray(q, float))
    return m.reshape(3, 3)


def _world_inertia(kin: Kinematics, b: _Body) -> Expr:
    """Rotational inertia about the centre of mass in world axes, ``R_i diag(I) R_i^T``."""
    R = ca.mtimes(kin.xmat[b.id], ca.DM(_np_quat_to_matrix(b.iquat)))
    return ca.mtimes(ca.mtimes(R, ca.diag(ca.DM(b.inertia))), R.T)


def _inertia_times(m: float, c: Expr, I: Expr, V: Expr) -> Expr:
    """Spatial inertia (mass ``m`` at world ``c``, central inertia ``I``) times motion ``V``,
    both referred to the world origin."""
    w = V[0:3]
    lin = m * (V[3:6] + ca.cross(w, c))
    return ca.vertcat(ca.mtimes(I, w) + ca.cross(c, lin), lin)


def rigid_body_model(model: mujoco.MjModel) -> RigidBodyModel:
    """Read ``model``'s body tree, joints and inertias into a :class:`RigidBodyModel`."""
    if model.nmocap:
        raise UsageError("symbolic dynamics: mocap bodies are not supported")
    if np.any(model.body_gravcomp != 0):
        raise UsageError("symbolic dynamics: body_gravcomp is not supported")
    names = tuple(mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, i) or f"body{i}" for i in range(model.nbody))
    stiffness = np.zeros(model.nv)
    spring_ref = np.zeros(model.nv)
    dof_qadr = np.full(model.nv, -1, dtype=np.int64)
    bodies = []
    for i in range(1, model.nbody):
        joints = []
        for j in range(int(model.body_jntadr[i]), int(model.body_jntadr[i]) + int(model.body_jntnum[i])):
            t = int(model.jnt_type[j])
            qadr, dadr = int(model.jnt_qposadr[j]), int(model.jnt_dofadr[j])
            k = float(model.jnt_stiffness[j])
            if t in (_HINGE, _SLIDE):
                dof_qadr[dadr] = qadr
                stiffness[dadr] = k
                spring_ref[dadr] = float(model.qpos_spring[qadr])
            elif k != 0.0:
                raise UsageError(
                    f"symbolic dynamics: joint {j} (ball/free) has stiffness {k}; "
                    "only hinge/slide springs are supported"
                )
            joints.append(
                _Joint(
                    id=j,
                    type=t,
                    qadr=qadr,
                    dadr=dadr,
                    axis=np.array(model.jnt_axis[j], float),
                    pos=np.array(model.jnt_pos[j], float),
                    qpos0=float(model.qpos0[qadr]) if t in (_HINGE, _SLIDE) else 0.0,
                )
            )
        bodies.append(
            _Body(
                id=i,
                parent=int(model.body_parentid[i]),
                pos=np.array(model.body_pos[i], float),
                quat=np.array(model.body_quat[i], float),
                mass=float(model.body_mass[i]),
                ipos=np.array(model.body_ipos[i], float),
                iquat=np.array(model.body_iquat[i], float),
                inertia=np.array(model.body_inertia[i], float),
                joints=tuple(joints),
            )
        )
    return RigidBodyModel(
        nq=int(model.nq),
        nv=int(model.nv),
        nbody=int(model.nbody),
        gravity=np.array(model.opt.gravity, float),
        armature=np.array(model.dof_armature, float),
        damping=np.array(model.dof_damping, float),
        stiffness=stiffness,
        spring_ref=spring_ref,
        total_mass=float(np.sum(model.body_mass)),
        bodies=tuple(bodies),
        dof_qadr=dof_qadr,
        body_names=names,
    )


def rne(model: mujoco.MjModel | RigidBodyModel, q: Any, v: Any, a: Any) -> np.ndarray:
    """Numeric ``tau (nv,)`` = :meth:`RigidBodyModel.rne` at one state (no external forces)."""
    rbm = model if isinstance(model, RigidBodyModel) else rigid_body_model(model)
    return np.asarray(rbm.rne(q, v, a), float).reshape(-1)
