"""Triangle meshes of the figures, as plain numpy (no VTK), rebuilt cheaply every frame.

Every figure has a fixed topology (faces never change); a frame only moves its vertices. That
keeps a 300-frame video to numpy work plus one render per frame.

* Skeleton figure: one open cylinder per bone (``parents`` edge) and one sphere per joint.
* Humanoid figure: the MuJoCo geoms (sphere, capsule, ellipsoid, cylinder, box, mesh) placed at
  ``geom_xpos`` / ``geom_xmat`` by ``mj_kinematics``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ..errors import UsageError
from .names import is_foot, joint_side

__all__ = ["Mesh", "sphere", "open_cylinder", "box", "SkeletonFigure", "Humanoid", "humanoid_poses"]


@dataclass(frozen=True, eq=False)
class Mesh:
    """``points (P, 3)``, unit ``normals (P, 3)``, triangle ``faces (F, 3)``."""

    points: np.ndarray
    normals: np.ndarray
    faces: np.ndarray


def sphere(n_lon: int = 12, n_lat: int = 8) -> Mesh:
    """Unit UV sphere (poles duplicated per longitude, which keeps the face list regular)."""
    th = np.linspace(0.0, np.pi, n_lat + 1)  # polar
    ph = np.linspace(0.0, 2 * np.pi, n_lon, endpoint=False)
    st, ct = np.sin(th)[:, None], np.cos(th)[:, None]
    p = np.stack([st * np.cos(ph), st * np.sin(ph), np.broadcast_to(ct, (n_lat + 1, n_lon))], -1).reshape(-1, 3)
    faces = []
    for i in range(n_lat):
        for k in range(n_lon):
            a, b = i * n_lon + k, i * n_lon + (k + 1) % n_lon
            c, d = a + n_lon, b + n_lon
            if i > 0:
                faces.append((a, b, c))
            if i < n_lat - 1:
                faces.append((b, d, c))
    return Mesh(p, p.copy(), np.array(faces, dtype=np.int64))


def open_cylinder(n: int = 12) -> Mesh:
    """Unit-radius side wall from ``z = 0`` to ``z = 1`` (ends are hidden by joint spheres / caps)."""
    ph = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    ring = np.stack([np.cos(ph), np.sin(ph), np.zeros(n)], -1)
    p = np.concatenate([ring, ring + [0.0, 0.0, 1.0]])
    nrm = np.concatenate([ring, ring])
    k = np.arange(n)
    k1 = (k + 1) % n
    faces = np.concatenate([np.stack([k, k1, k + n], 1), np.stack([k1, k1 + n, k + n], 1)])
    return Mesh(p, nrm, faces)


def box() -> Mesh:
    """Cube ``[-1, 1]^3`` with flat (per-face) normals."""
    pts, nrm, faces = [], [], []
    for axis in range(3):
        for sign in (-1.0, 1.0):
            n = np.zeros(3)
            n[axis] = sign
            u, v = np.eye(3)[(axis + 1) % 3], np.eye(3)[(axis + 2) % 3]
            if sign < 0:
                u, v = v, u  # keep outward winding
            base = len(pts)
            for a, b in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
                pts.append(n + a * u + b * v)
                nrm.append(n)
            faces += [(base, base + 1, base + 2), (base, base + 2, base + 3)]
    return Mesh(np.array(pts), np.array(nrm), np.array(faces, dtype=np.int64))


def _merge(meshes: list[Mesh]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Concatenate meshes: points, normals, faces (re-indexed), owner ``(P,)`` mesh index per vertex."""
    pts, nrm, faces, owner, off = [], [], [], [], 0
    for i, m in enumerate(meshes):
        pts.append(m.points)
        nrm.append(m.normals)
        faces.append(m.faces + off)
        owner.append(np.full(len(m.points), i))
        off += len(m.points)
    return np.concatenate(pts), np.concatenate(nrm), np.concatenate(faces), np.concatenate(owner)


# ---------------------------------------------------------------------------------- skeleton figure


class SkeletonFigure:
    """Tubes along the skeleton's edges plus joint spheres, for ``(J, 3)`` poses.

    ``bone_radius`` and ``joint_radius`` are metres; feet get a slightly larger sphere so their
    contact colour reads at a glance.
    """

    def __init__(self, parents: np.ndarray, feet: list[int], bone_radius: float, joint_radius: float):
        parents = np.asarray(parents)
        self.child = np.nonzero(parents >= 0)[0]
        self.parent = parents[self.child]
        self.J = len(parents)
        self._cyl = open_cylinder()
        self._sph = sphere()
        radii = np.full(self.J, joint_radius)
        radii[list(feet)] = joint_radius * 1.35
        self.radii = radii
        self.bone_radius = bone_radius
        nb, P = len(self.child), len(self._cyl.points)
        S = len(self._sph.points)
        self.n_bone_points = nb * P
        bone_faces = (self._cyl.faces[None] + P * np.arange(nb)[:, None, None]).reshape(-1, 3)
        joint_faces = (self._sph.faces[None] + S * np.arange(self.J)[:, None, None]).reshape(-1, 3)
        self.faces = np.concatenate([bone_faces, joint_faces + self.n_bone_points])
        #: ``(P_total,)`` joint owning each sphere vertex, -1 for bone vertices (colour lookup)
        self.vertex_joint = np.concatenate([np.full(self.n_bone_points, -1), np.repeat(np.arange(self.J), S)])

    def centre_heights(self, p: np.ndarray) -> np.ndarray:
        """``(P,)`` per vertex, the z of the skeleton point it surrounds: along a bone's centre line
        for tube vertices (linear along the bone), the joint's z for sphere vertices."""
        s = self._cyl.points[:, 2]  # 0 at the parent end, 1 at the child end
        za, zb = p[self.parent, 2], p[self.child, 2]
        bone = za[:, None] + s[None] * (zb - za)[:, None]
        joint = np.repeat(p[:, 2], len(self._sph.points))
        return np.concatenate([bone.ravel(), joint])

    def pose(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World ``points`` and ``normals`` for joint positions ``p (J, 3)``."""
        a, b = p[self.parent], p[self.child]
        d = b - a
        L = np.linalg.norm(d, axis=1, keepdims=True)
        z = np.where(L > 1e-9, d / np.maximum(L, 1e-12), [0.0, 0.0, 1.0])
        helper = np.where(np.abs(z[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
        u = np.cross(z, helper)
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        v = np.cross(z, u)
        c = self._cyl.points  # (P, 3): cos, sin, s
        radial = c[None, :, 0:1] * u[:, None] + c[None, :, 1:2] * v[:, None]  # (nb, P, 3)
        bone_pts = a[:, None] + self.bone_radius * radial + c[None, :, 2:3] * (L[:, None] * z[:, None])
        s = self._sph.points
        joint_pts = p[:, None] + self.radii[:, None, None] * s[None]
        pts = np.concatenate([bone_pts.reshape(-1, 3), joint_pts.reshape(-1, 3)])
        nrm = np.concatenate([radial.reshape(-1, 3), np.broadcast_to(s, (self.J,) + s.shape).reshape(-1, 3)])
        return pts, nrm


# ---------------------------------------------------------------------------------- humanoid


def _geom_mesh(model: Any, g: int, mujoco: Any) -> Mesh | None:
    """Geom ``g``'s surface in its own frame (size applied)."""
    t, size = int(model.geom_type[g]), np.array(model.geom_size[g], float)
    G = mujoco.mjtGeom
    if t == G.mjGEOM_SPHERE:
        s = sphere(16, 10)
        return Mesh(s.points * size[0], s.normals, s.faces)
    if t == G.mjGEOM_ELLIPSOID:
        s = sphere(16, 10)
        n = s.points / size
        return Mesh(s.points * size, n / np.linalg.norm(n, axis=1, keepdims=True), s.faces)
    if t == G.mjGEOM_CAPSULE:
        r, h = size[0], size[1]
        s = sphere(16, 10)
        c = open_cylinder(16)
        cp = c.points * [r, r, 2 * h] - [0.0, 0.0, h]
        top = Mesh(s.points * r + [0.0, 0.0, h], s.normals, s.faces)
        bot = Mesh(s.points * r - [0.0, 0.0, h], s.normals, s.faces)
        p, n, f, _ = _merge([Mesh(cp, c.normals, c.faces), top, bot])
        return Mesh(p, n, f)
    if t == G.mjGEOM_CYLINDER:
        r, h = size[0], size[1]
        c = open_cylinder(16)
        side = Mesh(c.points * [r, r, 2 * h] - [0.0, 0.0, h], c.normals, c.faces)
        caps = []
        for sgn in (-1.0, 1.0):
            ring = c.points[:16] * [r, r, 0.0] + [0.0, 0.0, sgn * h]
            pts = np.concatenate([[[0.0, 0.0, sgn * h]], ring])
            k = np.arange(16)
            f = np.stack([np.zeros(16, int), 1 + k, 1 + (k + 1) % 16], 1)
            caps.append(Mesh(pts, np.tile([0.0, 0.0, sgn], (17, 1)), f if sgn > 0 else f[:, [0, 2, 1]]))
        p, n, f, _ = _merge([side, *caps])
        return Mesh(p, n, f)
    if t == G.mjGEOM_BOX:
        b = box()
        return Mesh(b.points * size, b.normals, b.faces)
    if t == G.mjGEOM_MESH and model.geom_dataid[g] >= 0:
        m = int(model.geom_dataid[g])
        va, vn = int(model.mesh_vertadr[m]), int(model.mesh_vertnum[m])
        fa, fn = int(model.mesh_faceadr[m]), int(model.mesh_facenum[m])
        pts = np.array(model.mesh_vert[va : va + vn], float)
        faces = np.array(model.mesh_face[fa : fa + fn], np.int64)
        # area-weighted vertex normals: smooth enough for a preview
        fnrm = np.cross(pts[faces[:, 1]] - pts[faces[:, 0]], pts[faces[:, 2]] - pts[faces[:, 0]])
        nrm = np.zeros_like(pts)
        for k in range(3):
            np.add.at(nrm, faces[:, k], fnrm)
        nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
        return Mesh(pts, nrm, faces)
    return None  # plane, hfield, sdf: not part of the body


@dataclass(frozen=True, eq=False)
class Humanoid:
    """The drawable body geoms of a MuJoCo model.

    Attributes:
        model: the ``MjModel``.
        geoms: ``(G,)`` ids of the drawn geoms (visible groups 0-2, alpha > 0, not plane/hfield).
        foot_side: per drawn geom, ``"left"`` / ``"right"`` / ``"foot"`` for foot geoms, else None.
        points, normals: ``(P, 3)`` all drawn geoms' vertices in their geom frames.
        faces: ``(F, 3)`` triangles into ``points``.
        owner: ``(P,)`` index into ``geoms`` of each vertex.
    """

    model: Any
    geoms: np.ndarray
    foot_side: tuple[str | None, ...]
    points: np.ndarray
    normals: np.ndarray
    faces: np.ndarray
    owner: np.ndarray

    @classmethod
    def of(cls, humanoid: Any) -> Humanoid:
        """From an object with ``.model`` (an ``MjModel``), or an ``MjModel`` itself."""
        import mujoco

        if isinstance(humanoid, Humanoid):
            return humanoid
        model = getattr(humanoid, "model", humanoid)
        if not isinstance(model, mujoco.MjModel):
            raise UsageError(f"humanoid must have .model (a mujoco.MjModel); got {type(humanoid).__name__}")
        # feet: the humanoid's own list when it has one (physproj.humanoid.Humanoid.all_foot_geoms),
        # else geoms of bodies named like a foot (geom names such as "l_knee:bone:l_ankle" mislead)
        listed = getattr(humanoid, "all_foot_geoms", None)
        listed = set(int(g) for g in (listed() if callable(listed) else listed)) if listed is not None else None
        meshes, ids, sides = [], [], []
        candidates = [g for g in range(model.ngeom) if model.geom_group[g] <= 2 and model.geom_rgba[g, 3] > 0]
        if not candidates:  # e.g. every geom in a hidden group: draw them all anyway
            candidates = list(range(model.ngeom))
        for g in candidates:
            m = _geom_mesh(model, g, mujoco)
            if m is None:
                continue
            meshes.append(m)
            ids.append(g)
            body = model.body(int(model.geom_bodyid[g])).name
            gname = model.geom(g).name
            foot = g in listed if listed is not None else is_foot(body)
            side = joint_side(body) or (joint_side(gname) if gname else None)
            sides.append((side or "foot") if foot else None)
        if not meshes:
            raise UsageError("humanoid has no drawable body geoms (only planes / height fields)")
        p, n, f, owner = _merge(meshes)
        return cls(model, np.array(ids), tuple(sides), p, n, f, owner)

    def pose(self, xpos: np.ndarray, xmat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points and normals for one frame's ``xpos (G, 3)``, ``xmat (G, 3, 3)``."""
        R = xmat[self.owner]
        pts = np.einsum("pij,pj->pi", R, self.points) + xpos[self.owner]
        nrm = np.einsum("pij,pj->pi", R, self.normals)
        return pts, nrm

    def geom_lowest(self, xpos: np.ndarray, xmat: np.ndarray) -> np.ndarray:
        """``(T, G)`` z of each drawn geom's lowest surface point, exact for primitives."""
        import mujoco

        GT = mujoco.mjtGeom
        T = xpos.shape[0]
        out = np.empty((T, len(self.geoms)))
        for k, g in enumerate(self.geoms):
            t, s = int(self.model.geom_type[g]), self.model.geom_size[g]
            z, r2 = xpos[:, k, 2], xmat[:, k, 2, :]  # third row of R: local axes' z components
            if t == GT.mjGEOM_SPHERE:
                out[:, k] = z - s[0]
            elif t == GT.mjGEOM_CAPSULE:
                out[:, k] = z - np.abs(r2[:, 2]) * s[1] - s[0]
            elif t == GT.mjGEOM_CYLINDER:
                out[:, k] = z - np.abs(r2[:, 2]) * s[1] - s[0] * np.sqrt(np.clip(1 - r2[:, 2] ** 2, 0, 1))
            elif t == GT.mjGEOM_BOX:
                out[:, k] = z - np.abs(r2) @ s[:3]
            elif t == GT.mjGEOM_ELLIPSOID:
                out[:, k] = z - np.sqrt(((r2 * s[:3]) ** 2).sum(axis=1))
            else:  # mesh: lowest vertex
                v = self.points[self.owner == k]
                out[:, k] = z + (r2 @ v.T).min(axis=1)
        return out

    def lowest_points(self, xpos: np.ndarray, xmat: np.ndarray) -> np.ndarray:
        """``(T,)`` z of the body's lowest surface point."""
        return self.geom_lowest(xpos, xmat).min(axis=1)


def humanoid_poses(humanoid: Humanoid, qpos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``mj_kinematics`` per frame: drawn geoms' ``xpos (T, G, 3)`` and ``xmat (T, G, 3, 3)``."""
    import mujoco

    model = humanoid.model
    data = mujoco.MjData(model)
    T, G = len(qpos), len(humanoid.geoms)
    xpos = np.empty((T, G, 3))
    xmat = np.empty((T, G, 3, 3))
    for t in range(T):
        data.qpos[:] = qpos[t]
        mujoco.mj_kinematics(model, data)
        xpos[t] = data.geom_xpos[humanoid.geoms]
        xmat[t] = data.geom_xmat[humanoid.geoms].reshape(G, 3, 3)
    return xpos, xmat
