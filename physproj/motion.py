"""The one in-memory motion representation.

Conventions (everything inside physproj):

* **Z-up, metres**, right-handed, floor at ``z = 0``. Loaders convert Y-up data with
  :data:`physproj.rotations.Y_UP_TO_Z_UP` ((x, y, z) -> (x, -z, y)) and scale units to metres;
  writers convert back to the file's own convention (kept in ``Motion.meta``).
* Quaternions are ``wxyz``. ``rotations[t, j]`` is joint ``j``'s rotation relative to its parent
  (the root's is global). Global pose by forward kinematics:
  ``R_j = R_parent(j) * rotations[j]``, ``p_j = p_parent(j) + R_parent(j) @ t_j``, where ``t_j`` is
  ``translations[t, j]`` if the joint's translation is animated, else ``skeleton.offsets[j]``; the
  root's position is ``root_pos``.
* ``positions`` are global joint positions. They are derived by FK when rotations exist and are
  primary for position-only data (HumanML3D joints, MDM outputs).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from .errors import InputError
from .rotations import quat_mul, quat_normalize, quat_rotate

__all__ = ["Skeleton", "Motion", "forward_kinematics"]


@dataclass(frozen=True, eq=False)
class Skeleton:
    """A kinematic tree.

    Attributes:
        names: ``(J,)`` joint names, unique.
        parents: ``(J,)`` int parent indices, ``-1`` for the root; ``parents[j] < j``.
        offsets: ``(J, 3)`` rest offsets from the parent joint, metres, Z-up (the root's is its
            rest position).
        end_site: ``(J,)`` bool; True for leaf markers that carry no rotation of their own
            (BVH ``End Site``, toe tips); they have a position but are not simulated joints.
    """

    names: tuple[str, ...]
    parents: np.ndarray
    offsets: np.ndarray
    end_site: np.ndarray = field(default=None)  # type: ignore[assignment]

    def __post_init__(self) -> None:
        names = tuple(str(n) for n in self.names)
        parents = np.asarray(self.parents, dtype=np.int64).reshape(-1)
        offsets = np.asarray(self.offsets, dtype=float)
        J = len(names)
        end = np.zeros(J, bool) if self.end_site is None else np.asarray(self.end_site, bool).reshape(-1)
        if J == 0:
            raise ValueError("skeleton has no joints")
        if parents.shape != (J,) or offsets.shape != (J, 3) or end.shape != (J,):
            raise ValueError(
                f"skeleton arrays disagree: {J} names, parents {parents.shape}, "
                f"offsets {offsets.shape}, end_site {end.shape}"
            )
        if parents[0] != -1 or np.any(parents[1:] < 0) or np.any(parents[1:] >= np.arange(1, J)):
            raise ValueError("skeleton parents must be topologically ordered with the root first")
        if len(set(names)) != J:
            raise ValueError("skeleton joint names must be unique")
        if not np.all(np.isfinite(offsets)):
            raise ValueError("skeleton offsets are not finite")
        object.__setattr__(self, "names", names)
        object.__setattr__(self, "parents", parents)
        object.__setattr__(self, "offsets", offsets)
        object.__setattr__(self, "end_site", end)

    @property
    def num_joints(self) -> int:
        return len(self.names)

    def index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise KeyError(f"no joint named {name!r}; joints: {', '.join(self.names)}") from None

    def children(self, j: int) -> list[int]:
        return [int(c) for c in np.nonzero(self.parents == j)[0]]

    def rest_positions(self) -> np.ndarray:
        """``(J, 3)`` joint positions in the rest pose (all rotations identity)."""
        p = np.zeros((self.num_joints, 3))
        for j in range(self.num_joints):
            pj = self.parents[j]
            p[j] = self.offsets[j] if pj < 0 else p[pj] + self.offsets[j]
        return p

    def key(self) -> tuple:
        """Hashable identity of the skeleton (names, parents, offsets rounded to 0.1 mm)."""
        return (self.names, tuple(self.parents.tolist()), tuple(np.round(self.offsets, 4).ravel().tolist()))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Skeleton):
            return NotImplemented
        return (
            self.names == other.names
            and np.array_equal(self.parents, other.parents)
            and np.allclose(self.offsets, other.offsets, atol=1e-9)
            and np.array_equal(self.end_site, other.end_site)
        )

    __hash__ = None  # type: ignore[assignment]


def forward_kinematics(
    skeleton: Skeleton,
    root_pos: np.ndarray,
    rotations: np.ndarray,
    translations: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Global joint positions ``(T, J, 3)`` and rotations ``(T, J, 4)``.

    Args:
        root_pos: ``(T, 3)`` root position.
        rotations: ``(T, J, 4)`` local quaternions wxyz.
        translations: optional ``(T, J, 3)`` local translations (replacing ``offsets``).
    """
    T, J = rotations.shape[:2]
    rot = quat_normalize(rotations)
    gpos = np.zeros((T, J, 3))
    grot = np.zeros((T, J, 4))
    for j in range(J):
        p = skeleton.parents[j]
        t = skeleton.offsets[j] if translations is None else translations[:, j]
        if p < 0:
            gpos[:, j] = root_pos
            grot[:, j] = rot[:, j]
        else:
            gpos[:, j] = gpos[:, p] + quat_rotate(grot[:, p], np.broadcast_to(t, (T, 3)))
            grot[:, j] = quat_mul(grot[:, p], rot[:, j])
    return gpos, grot


@dataclass(frozen=True, eq=False)
class Motion:
    """One clip.

    Attributes:
        skeleton: the kinematic tree.
        fps: frames per second of ``positions`` / ``rotations``.
        positions: ``(T, J, 3)`` global joint positions, metres, Z-up.
        root_pos: ``(T, 3)`` root position, or None for position-only data.
        rotations: ``(T, J, 4)`` local quaternions wxyz, or None for position-only data.
        translations: ``(T, J, 3)`` animated local translations, or None (offsets are used).
        meta: format-specific information a writer needs to reproduce the source file
            (``format``, ``up``, ``unit_scale``, BVH channel layout, MDM text/index, ...).
        qpos: ``(T', nq)`` simulated humanoid trajectory, when a simulation produced this motion.
        qpos_fps: rate of ``qpos``.
        mjcf: the humanoid's MJCF (floor at z = 0) that ``qpos`` belongs to.
    """

    skeleton: Skeleton
    fps: float
    positions: np.ndarray
    root_pos: np.ndarray | None = None
    rotations: np.ndarray | None = None
    translations: np.ndarray | None = None
    meta: Mapping[str, Any] = field(default_factory=dict)
    qpos: np.ndarray | None = None
    qpos_fps: float | None = None
    mjcf: str | None = None

    def __post_init__(self) -> None:
        J = self.skeleton.num_joints
        pos = np.asarray(self.positions, dtype=float)
        if pos.ndim != 3 or pos.shape[1:] != (J, 3):
            raise ValueError(f"positions must be (T, {J}, 3), got {pos.shape}")
        T = pos.shape[0]
        if T < 1:
            raise ValueError("motion has no frames")
        if not (np.isfinite(self.fps) and self.fps > 0):
            raise ValueError(f"fps must be positive and finite, got {self.fps}")
        object.__setattr__(self, "positions", pos)
        object.__setattr__(self, "fps", float(self.fps))
        for name, shape in (("root_pos", (T, 3)), ("rotations", (T, J, 4)), ("translations", (T, J, 3))):
            v = getattr(self, name)
            if v is None:
                continue
            v = np.asarray(v, dtype=float)
            if v.shape != shape:
                raise ValueError(f"{name} must be {shape}, got {v.shape}")
            object.__setattr__(self, name, v)
        if (self.rotations is None) != (self.root_pos is None):
            raise ValueError("root_pos and rotations come together")
        if self.qpos is not None:
            q = np.asarray(self.qpos, dtype=float)
            if q.ndim != 2:
                raise ValueError(f"qpos must be (T', nq), got {q.shape}")
            object.__setattr__(self, "qpos", q)
        object.__setattr__(self, "meta", dict(self.meta))

    # ------------------------------------------------------------------ constructors
    @classmethod
    def from_rotations(
        cls,
        skeleton: Skeleton,
        fps: float,
        root_pos: np.ndarray,
        rotations: np.ndarray,
        translations: np.ndarray | None = None,
        meta: Mapping[str, Any] | None = None,
        **kw: Any,
    ) -> Motion:
        """Build from root translation and local rotations; positions by FK."""
        root_pos = np.asarray(root_pos, float)
        rotations = quat_normalize(np.asarray(rotations, float))
        pos, _ = forward_kinematics(skeleton, root_pos, rotations, translations)
        return cls(skeleton, fps, pos, root_pos, rotations, translations, meta or {}, **kw)

    @classmethod
    def from_positions(
        cls, skeleton: Skeleton, fps: float, positions: np.ndarray, meta: Mapping[str, Any] | None = None, **kw: Any
    ) -> Motion:
        return cls(skeleton, fps, np.asarray(positions, float), meta=meta or {}, **kw)

    # ------------------------------------------------------------------ properties
    @property
    def num_frames(self) -> int:
        return self.positions.shape[0]

    @property
    def duration(self) -> float:
        return self.num_frames / self.fps

    @property
    def has_rotations(self) -> bool:
        return self.rotations is not None

    def global_rotations(self) -> np.ndarray:
        """``(T, J, 4)`` global joint rotations (requires rotations)."""
        if self.rotations is None:
            raise ValueError("position-only motion has no rotations")
        return forward_kinematics(self.skeleton, self.root_pos, self.rotations, self.translations)[1]

    def replace(self, **changes: Any) -> Motion:
        return replace(self, **changes)

    def with_positions_only(self) -> Motion:
        return Motion(self.skeleton, self.fps, self.positions, meta=self.meta)

    def slice(self, start: int, stop: int) -> Motion:
        """Frames ``start:stop`` (simulation fields dropped)."""
        s = slice(start, stop)
        return Motion(
            self.skeleton,
            self.fps,
            self.positions[s],
            None if self.root_pos is None else self.root_pos[s],
            None if self.rotations is None else self.rotations[s],
            None if self.translations is None else self.translations[s],
            self.meta,
        )


def check_finite(path: Any, name: str, arr: np.ndarray) -> None:
    """Raise :class:`InputError` naming ``path`` if ``arr`` holds NaN or Inf."""
    a = np.asarray(arr)
    if a.dtype.kind not in "fiub":
        raise InputError(path, f"{name} is not numeric (dtype {a.dtype})")
    if a.dtype.kind == "f" and not np.all(np.isfinite(a)):
        bad = np.argwhere(~np.isfinite(a))[0]
        raise InputError(path, f"{name} holds non-finite values (first at index {tuple(int(i) for i in bad)})")


def stack_positions(motions: Sequence[Motion]) -> np.ndarray:
    """Concatenate all frames' positions ``(sum T, J, 3)`` (motions must share a skeleton size)."""
    return np.concatenate([m.positions for m in motions], axis=0)
