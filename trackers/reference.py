"""The reference trajectory a tracker follows, resampled to the simulation timestep.

A :class:`Reference` holds the kinematic clip as MuJoCo generalized coordinates of one model
(``qpos (T, nq)`` at ``fps``) and the same trajectory at the simulation rate ``1 / dt``:

* positions: linear interpolation between frames, except quaternions (free-joint orientation,
  ball joints), which are slerped (after sign-fixing so that consecutive frames lie in the same
  hemisphere, and normalizing);
* velocities: central differences of the *frames* with :func:`mujoco.mj_differentiatePos`
  (quaternion-correct: the rotational part is the angular velocity MuJoCo uses, not a
  difference of quaternion components), one-sided at the ends; then linear interpolation to
  the simulation steps;
* accelerations: second differences of the frames (difference of the forward and backward
  velocities), then linear interpolation.

Why differences of the frames rather than of the resampled trajectory: differencing the
piecewise-linear resampled positions gives a piecewise-constant velocity and an acceleration
that is zero inside each frame interval and impulsive at the frames. Differencing at the frame
rate and interpolating gives the same mean acceleration without the impulses.

``T == 1`` (a single pose) is accepted when ``duration`` is given: the pose is held.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from physproj.rotations import quat_slerp

from physproj.errors import InputError

__all__ = ["Reference", "Kinematics", "kinematics", "quaternion_blocks", "slerp"]


def quaternion_blocks(model: mujoco.MjModel) -> np.ndarray:
    """``(K,)`` qpos addresses where a unit quaternion (4 numbers, wxyz) starts.

    One per free joint (at ``qposadr + 3``) and per ball joint (at ``qposadr``).
    """
    out = []
    for j in range(model.njnt):
        t = model.jnt_type[j]
        adr = int(model.jnt_qposadr[j])
        if t == mujoco.mjtJoint.mjJNT_FREE:
            out.append(adr + 3)
        elif t == mujoco.mjtJoint.mjJNT_BALL:
            out.append(adr)
    return np.asarray(out, dtype=np.int64)


def slerp(q0: np.ndarray, q1: np.ndarray, a: np.ndarray) -> np.ndarray:
    """Spherical linear interpolation of unit quaternions.

    Args:
        q0, q1: ``(..., 4)`` wxyz; ``q1`` is sign-flipped where needed (shortest arc).
        a: ``(...)`` interpolation parameter in ``[0, 1]``.

    Returns:
        ``(..., 4)`` unit quaternions.
    """
    return quat_slerp(q0, q1, a)


@dataclass(frozen=True, eq=False)
class Reference:
    """A reference trajectory for one MuJoCo model.

    Attributes:
        qpos_frames: ``(T, nq)`` reference frames (quaternions normalized and sign-continuous).
        fps: frame rate of ``qpos_frames``.
        dt: simulation timestep the trajectory is resampled to (the model's ``opt.timestep``).
        qpos: ``(N, nq)`` positions at the simulation steps ``t_i = i * dt``, ``i < N``.
        qvel: ``(N, nv)`` velocities (MuJoCo tangent space: free-joint linear part in world
            frame, angular parts in the local frame).
        qacc: ``(N, nv)`` accelerations.
    """

    qpos_frames: np.ndarray
    fps: float
    dt: float
    qpos: np.ndarray
    qvel: np.ndarray
    qacc: np.ndarray

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_qpos(
        cls,
        model: mujoco.MjModel,
        qpos: np.ndarray,
        fps: float,
        *,
        duration: float | None = None,
        timestep: float | None = None,
    ) -> Reference:
        """Build from reference frames ``qpos (T, nq)`` at ``fps``.

        Args:
            duration: clip length in seconds; default ``(T - 1) / fps``. Required for ``T == 1``
                (the pose is held). A longer duration holds the last frame.
            timestep: simulation step; default ``model.opt.timestep``.
        """
        q = np.array(qpos, dtype=float, copy=True)
        if q.ndim == 1:
            q = q[None]
        if q.ndim != 2 or q.shape[1] != model.nq:
            raise InputError(None, f"reference qpos must be (T, {model.nq}), got {np.shape(qpos)}")
        if q.shape[0] < 1:
            raise InputError(None, "reference qpos has no frames")
        if not np.all(np.isfinite(q)):
            bad = np.argwhere(~np.isfinite(q))[0]
            raise InputError(None, f"reference qpos holds non-finite values (first at frame {bad[0]}, index {bad[1]})")
        if not (np.isfinite(fps) and fps > 0):
            raise InputError(None, f"reference fps must be positive and finite, got {fps}")
        dt = float(model.opt.timestep if timestep is None else timestep)
        if not dt > 0:
            raise InputError(None, f"timestep must be positive, got {dt}")
        T = q.shape[0]
        if duration is None:
            if T == 1:
                raise InputError(None, "a single-frame reference needs a duration")
            duration = (T - 1) / fps
        duration = float(duration)
        if not (np.isfinite(duration) and duration >= 0):
            raise InputError(None, f"duration must be finite and >= 0, got {duration}")

        # Quaternions: normalize and make consecutive frames lie in the same hemisphere, so that
        # interpolation and differences take the short arc.
        for adr in quaternion_blocks(model):
            blk = q[:, adr : adr + 4]
            n = np.linalg.norm(blk, axis=1, keepdims=True)
            if np.any(n < 1e-9):
                raise InputError(None, f"reference qpos has a zero quaternion at qpos[{adr}:{adr + 4}]")
            blk = blk / n
            for t in range(1, T):
                if np.dot(blk[t], blk[t - 1]) < 0:
                    blk[t] = -blk[t]
            q[:, adr : adr + 4] = blk

        # Frame velocities (central differences) and accelerations (second differences).
        nv = model.nv
        fwd = np.zeros((max(T - 1, 0), nv))  # velocity over interval [t, t+1]
        for t in range(T - 1):
            mujoco.mj_differentiatePos(model, fwd[t], 1.0 / fps, q[t], q[t + 1])
        vel_f = np.zeros((T, nv))
        acc_f = np.zeros((T, nv))
        if T >= 2:
            vel_f[0] = fwd[0]
            vel_f[-1] = fwd[-1]
            if T >= 3:
                # central difference = mean of the backward and forward interval velocities
                vel_f[1:-1] = 0.5 * (fwd[:-1] + fwd[1:])
                acc_f[1:-1] = (fwd[1:] - fwd[:-1]) * fps
                acc_f[0] = acc_f[1]
                acc_f[-1] = acc_f[-2]

        N = int(np.floor(duration / dt + 1e-9)) + 1
        times = np.arange(N) * dt
        u = np.minimum(times * fps, T - 1)
        k = np.minimum(np.floor(u).astype(np.int64), max(T - 2, 0))
        a = u - k
        if T == 1:
            qs = np.repeat(q, N, axis=0)
            vs = np.zeros((N, nv))
            accs = np.zeros((N, nv))
        else:
            a1 = a[:, None]
            qs = (1.0 - a1) * q[k] + a1 * q[k + 1]
            for adr in quaternion_blocks(model):
                qs[:, adr : adr + 4] = slerp(q[k, adr : adr + 4], q[k + 1, adr : adr + 4], a)
            vs = (1.0 - a1) * vel_f[k] + a1 * vel_f[k + 1]
            accs = (1.0 - a1) * acc_f[k] + a1 * acc_f[k + 1]
            # past the last frame (duration longer than the clip): hold still
            hold = times * fps > T - 1 + 1e-9
            vs[hold] = 0.0
            accs[hold] = 0.0
        return cls(q, float(fps), dt, qs, vs, accs)

    @classmethod
    def static(cls, model: mujoco.MjModel, qpos: np.ndarray, duration: float, *, fps: float = 30.0) -> Reference:
        """Hold one pose ``qpos (nq,)`` for ``duration`` seconds."""
        return cls.from_qpos(model, np.asarray(qpos, float).reshape(1, -1), fps, duration=duration)

    # ------------------------------------------------------------------ queries
    @property
    def num_frames(self) -> int:
        return self.qpos_frames.shape[0]

    @property
    def num_steps(self) -> int:
        return self.qpos.shape[0]

    @property
    def duration(self) -> float:
        return (self.num_steps - 1) * self.dt

    def frame_of_step(self, step: int | np.ndarray) -> np.ndarray | int:
        """Nearest reference frame of simulation step(s) (clipped to the last frame)."""
        f = np.minimum(np.rint(np.asarray(step) * self.dt * self.fps).astype(np.int64), self.num_frames - 1)
        return int(f) if np.ndim(f) == 0 else f

    def frames_before_step(self, step: int) -> int:
        """How many reference frames lie strictly before simulation step ``step`` (in time)."""
        return int(min(self.num_frames, max(0, np.ceil(step * self.dt * self.fps - 1e-9))))

    def slice_steps(self, start: int, stop: int | None = None) -> Reference:
        """Steps ``start:stop`` as a new reference (for re-planning after a failure).

        The simulation-rate arrays are sliced exactly; ``qpos_frames`` keeps the source frames
        that overlap the slice (their timing is approximate: the slice's step 0 maps to frame 0).
        """
        qs = self.qpos[start:stop]
        if qs.shape[0] < 1:
            raise InputError(None, f"empty reference slice {start}:{stop}")
        return Reference(
            self.qpos_frames[self.frame_of_step(start) : None if stop is None else self.frame_of_step(stop) + 1],
            self.fps,
            self.dt,
            qs.copy(),
            self.qvel[start:stop].copy(),
            self.qacc[start:stop].copy(),
        )


@dataclass(frozen=True, eq=False)
class Kinematics:
    """Forward kinematics of a batch of configurations.

    Attributes:
        xpos: ``(K, nbody, 3)`` body origins.
        xmat: ``(K, nbody, 3, 3)`` body orientations.
        geom_xpos: ``(K, ngeom, 3)``; geom_xmat: ``(K, ngeom, 3, 3)``.
        com: ``(K, 3)`` whole-model centre of mass.
    """

    xpos: np.ndarray
    xmat: np.ndarray
    geom_xpos: np.ndarray
    geom_xmat: np.ndarray
    com: np.ndarray


def kinematics(model: mujoco.MjModel, qpos: np.ndarray) -> Kinematics:
    """Forward kinematics (``mj_kinematics`` + ``mj_comPos``) of ``qpos (K, nq)``."""
    qpos = np.atleast_2d(np.asarray(qpos, float))
    K = qpos.shape[0]
    d = mujoco.MjData(model)
    xpos = np.empty((K, model.nbody, 3))
    xmat = np.empty((K, model.nbody, 3, 3))
    gpos = np.empty((K, model.ngeom, 3))
    gmat = np.empty((K, model.ngeom, 3, 3))
    com = np.empty((K, 3))
    # whole-model CoM: mass-weighted subtree CoMs of the world's children
    tops = [b for b in range(1, model.nbody) if model.body_parentid[b] == 0]
    mtop = np.array([model.body_subtreemass[b] for b in tops])
    for k in range(K):
        d.qpos[:] = qpos[k]
        mujoco.mj_kinematics(model, d)
        mujoco.mj_comPos(model, d)
        xpos[k] = d.xpos
        xmat[k] = d.xmat.reshape(-1, 3, 3)
        gpos[k] = d.geom_xpos
        gmat[k] = d.geom_xmat.reshape(-1, 3, 3)
        com[k] = mtop @ d.subtree_com[tops] / max(mtop.sum(), 1e-12)
    return Kinematics(xpos, xmat, gpos, gmat, com)
