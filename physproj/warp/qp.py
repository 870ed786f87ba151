"""Host side of the Warp backend's whole-body QP (``method="qp"``): per-clip tables and options.

The formulation and its solve are in :mod:`._qp_kernels` (the CPU default
:mod:`physproj.trackers.qp` in a form a GPU thread solves in a bounded number of operations: the
same pose, root, centre-of-mass, no-slip and swing-foot tasks with the same weights and gains,
capture-point foot placement and support anchoring, the same friction pyramids at the same box
corners, torque limits; not modelled: the angular-momentum task). The reference
quantities come from the CPU controller itself (:class:`~physproj.trackers.qp.QPController`'s
reference cache at the control steps), so the two cannot drift apart. Tables per clip (one row of
the device tables each; ``K`` control steps, ``B`` contact bodies)::

    ref_qvel, ref_qacc (N, nv)     reference velocities clipped to SAFE_QVEL, accelerations (zero where
                                   the velocity is wild), as the CPU QP
    ref_com (K, 3, 3)              reference CoM position, velocity, acceleration
    ref_body (K, B, 5, 3)          contact bodies' reference position, angular and linear velocity and
                                   acceleration (world); ref_quat (K, B, 4) their orientation
    ref_low (N, B)                 their lowest geom point in the reference (grounding of swing targets)
    sup_bits (N,)                  bit k: body k scheduled down or landing within early_contact; bit
                                   RUN_BIT (30): the reference runs there (QPController.running);
                                   HOME_BIT (29): the path homing acts there (QPController.homing)
    cb_body (B,)                   their body ids
    w_dof, kp_dof, kd_dof (nv,)    pose-task weight and PD gains per dof (root rows: root task)
    pts_body (P,), pts_local (P, 3), pts_col (P,), pts_kind (P,), pts_geom (P,)   candidate support
                                   points: the 4 sole corners of each box geom of the contact bodies
                                   (kind 0, body-frame position), and for each rounded geom its
                                   lowest point (kind 1 + mjtGeom type, geom size in pts_local)
    mu, mass, body_mass (nbody,), fwd_axis, fwd_sign (the root axis that points forward), dt
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import mujoco
import numpy as np

from physproj.errors import UsageError
from physproj.trackers.base import SAFE_QVEL, ModelLayout
from physproj.trackers.contacts import ContactSchedule
from physproj.trackers.pd import floor_friction
from physproj.trackers.qp import QPController, QPGains, QPWeights, flags_within
from physproj.trackers.reference import Reference

RUN_BIT = 30  # sup_bits: the bit that marks running steps (QPController.running)
HOME_BIT = 29  # sup_bits: the bit that marks the path homing's steps (QPController.homing); contact bodies below it

__all__ = ["QPOptions", "QPTables", "qp_tables", "DeviceQP"]


@dataclass(frozen=True)
class QPOptions:
    """Options of the Warp QP. ``gains`` / ``weights``: as the CPU QP's (its defaults, except the
    force regularisation ``weights.force`` 1e-5 instead of 1e-7: in float32 a weight that small
    leaves the split of the force between the corners of a foot to round-off, and the active-set
    solve lands on two loaded corners per foot; measured on Warp's CPU device, 1 s procedural stand:
    mean body deviation 7.0 mm and mean |torque| 7.1 N m with 1e-7, 0.1 mm and 1.8 N m with 1e-5
    (1e-4: 0.1 mm, 1.76; the CPU QP: 1.8 N m); the 3 s and 10 s walks tracked to the end with all three);
    ``ctrl_every``: simulation steps per QP solve (3: 167 Hz at 2 ms, the CPU default);
    ``iters``: most active-set iterations over the force coefficients per solve (warm-started
    from the last solve's forces; an iteration frees or bounds one coefficient; a solve stopped
    there keeps its feasible forces, and the next one goes on from them). Default 16 since
    session 9 (was 64): over a 10 s walk and a 4 s run (Warp's CPU device) the first solve of a
    control step took 3.7 iterations on average, 2 at the median, 9 at p90 but 32 at p99 (46 at
    most), and on a GPU the batch's slowest world sets the force kernel's time; sweep sets
    (Warp's CPU device, benchmarks/results/tracking_sweep.md) 28/50 (0.783) + 24/34 (0.880)
    tracked with 16, 26/50 (0.775) + 20/34 (0.818) with 12, 27/50 (0.780) + 20/34 (0.848) with 64
    (27/50 + 22/34 with 16 and the later free-set gradient); tests of the solve's optimum pass 64;
    ``contact_tol``: support points below this height (m) carry force; ``mu_scale``: fraction of
    MuJoCo's friction coefficient the pyramids use (both the CPU QP's); ``max_saturated``: most
    actuators held at their torque limit as equality rows per solve (the rest are clipped);
    ``block_dim``: CUDA threads per block of the QP's one-thread-per-world kernels (setup, factor,
    force active set, the last limit re-solves). Those threads are serial and diverge between
    worlds (active points, active-set iterations, limit rows), so worlds are spread thin:
    measured on an H100, 1024 worlds, 2 s walk, when the whole QP was one such kernel
    (benchmarks/results/warp_h100.md, session 7): 129,249 world-steps/s with 1 thread per block,
    55,335 with 32, 43,414 with Warp's default 256. Results do not depend on it; ignored on Warp's
    CPU device; ``limit_rounds``: re-solves after torque-limit rows are added or released that run
    as parallel kernels (one thread per row / force variable / dof) before the rest are done in
    one thread per world (results do not depend on it; ``None``: all of ``max_resolves`` on CUDA,
    none on Warp's CPU device); ``max_resolves``: re-solves per control step after torque-limit
    rows were added or released; what still exceeds its limit after them is clipped (6 s walk on
    Warp's CPU device: 91 % of the control steps solve once, 7 % twice, 0.3 % more than 5 times,
    up to 10; the worst world of a batch sets the kernels' time, so the default 4 instead of the
    earlier 54 (``3 NE``): sweep sets 25/50 + 22/34 tracked with either, benchmarks/results/
    tracking_sweep.md, session 8; the 10 s procedural walk, one world on Warp's CPU device, drifted
    out at 6.0 s with 4 and tracked to the end with 8 or 54 before ``warm_limits``, and tracks with
    4 since; the clip is marginal: on an H100 880 of 1024 identical worlds tracked it with 4);
    ``factor``: how the task Hessian is factored: ``"tree"``
    ``L^T D L`` on the kinematic tree's sparsity (one thread per world, 11,467 multiply-adds for
    60 dofs), ``"tile"`` dense Cholesky with Warp's cooperative tile routines (cuSolverDx on
    CUDA, one block of ``tile_block_dim`` threads per world, as MuJoCo Warp factors its own
    Hessian; H100, 1024 worlds, 10 s walks: 358,568 world-steps/s against 326,125 with the tree
    factor, session 8); ``None``: tile on CUDA, tree on Warp's CPU device; ``warm_limits``: the
    torque-limit rows the last control step ended with start this one's active set (torque
    saturation persists from step to step; a 6 s walk on Warp's CPU device: 94 % of the control
    steps solve once against 91 % cold; the 10 s walk tracked to the end with ``max_resolves`` 4,
    worst deviation 0.14 m, where it drifted out at 6.0 s cold);
    ``hull``: only the vertices of each contact body's floor-plane convex hull of touching corners
    carry force, as in the CPU QP (pyramids there span the same wrenches with fewer variables; a
    2 s walk: 6.3 instead of 8.3 points, 4.9 instead of 5.8 active-set iterations per solve)."""

    gains: QPGains = QPGains()
    weights: QPWeights = QPWeights(force=1.0e-5)
    ctrl_every: int = 3
    iters: int = 16
    contact_tol: float = 0.005
    mu_scale: float = 0.8
    max_saturated: int = 12
    block_dim: int = 1
    hull: bool = True
    limit_rounds: int | None = None
    max_resolves: int = 4
    factor: str | None = None
    tile_block_dim: int = 64
    warm_limits: bool = True

    def __post_init__(self) -> None:
        if not 1 <= int(self.block_dim) <= 1024:
            raise UsageError(f"block_dim must be in 1..1024, got {self.block_dim}")
        if int(self.ctrl_every) < 1:
            raise UsageError(f"ctrl_every must be >= 1, got {self.ctrl_every}")
        if int(self.iters) < 1:
            raise UsageError(f"iters must be >= 1, got {self.iters}")
        if int(self.max_saturated) < 0:
            raise UsageError(f"max_saturated must be >= 0, got {self.max_saturated}")
        if not 1 <= int(self.tile_block_dim) <= 1024:
            raise UsageError(f"tile_block_dim must be in 1..1024, got {self.tile_block_dim}")
        if self.factor not in (None, "tree", "tile"):
            raise UsageError(f"factor must be 'tree', 'tile' or None, got {self.factor!r}")
        if int(self.max_resolves) < 0:
            raise UsageError(f"max_resolves must be >= 0, got {self.max_resolves}")
        if self.limit_rounds is not None and int(self.limit_rounds) < 0:
            raise UsageError(f"limit_rounds must be >= 0, got {self.limit_rounds}")


@dataclass(frozen=True, eq=False)
class QPTables:
    """One clip's QP tables (module docstring for the shapes)."""

    ref_qvel: np.ndarray
    ref_qacc: np.ndarray
    ref_com: np.ndarray
    ref_body: np.ndarray
    ref_quat: np.ndarray
    ref_low: np.ndarray
    sup_bits: np.ndarray
    cb_body: np.ndarray
    w_dof: np.ndarray
    kp_dof: np.ndarray
    kd_dof: np.ndarray
    pts_body: np.ndarray
    pts_local: np.ndarray
    pts_col: np.ndarray
    pts_kind: np.ndarray
    pts_geom: np.ndarray
    mu: float
    mass: float
    body_mass: np.ndarray
    fwd_axis: int
    fwd_sign: float
    dt: float


#: rounded geom types whose lowest point the kernel computes exactly (others: bounding sphere)
_ROUND = tuple(int(t) for t in (mujoco.mjtGeom.mjGEOM_SPHERE, mujoco.mjtGeom.mjGEOM_CAPSULE, mujoco.mjtGeom.mjGEOM_CYLINDER, mujoco.mjtGeom.mjGEOM_ELLIPSOID))


def _sole_corners(model: mujoco.MjModel, ref: Reference, geo: Any, steps: np.ndarray) -> np.ndarray:
    """Indices of the support-geometry corners kept as candidate points: of each box (blocks of 8,
    in :func:`~physproj.trackers.contacts.support_geometry`'s sign order), the 4 corners of the face
    that looks most downward in the reference while its body is scheduled on the floor (all
    frames if never). The other 4 cannot touch a floor the box lies on, and halve the QP."""
    from physproj.trackers.reference import kinematics

    n = len(geo.corner_body)
    if not n:
        return np.zeros(0, np.int64)
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
    xmat = kinematics(model, ref.qpos_frames).xmat  # (F, nbody, 3, 3)
    fs = np.minimum(np.round(np.arange(ref.num_frames) / ref.fps / ref.dt).astype(np.int64), len(steps) - 1)
    down = steps[fs] if len(steps) else None
    keep = []
    for blk in range(n // 8):
        C = geo.corner_local[8 * blk : 8 * blk + 8]
        b = int(geo.corner_body[8 * blk])
        col = int(geo.corner_group[8 * blk])
        frames = np.arange(ref.num_frames)
        if down is not None and down[:, col].any():
            frames = np.nonzero(down[:, col])[0]
        best, pick = np.inf, None
        for a in range(3):
            for sgn in (-1.0, 1.0):
                nrm = sgn * (C[signs[:, a] > 0].mean(0) - C[signs[:, a] < 0].mean(0))
                nz = float(np.mean(xmat[frames, b] @ nrm, axis=0)[2])
                if nz < best:
                    best, pick = nz, np.nonzero(signs[:, a] == sgn)[0]
        keep.extend(8 * blk + pick)
    return np.asarray(keep, np.int64)


def qp_tables(model: mujoco.MjModel, lay: ModelLayout, ref: Reference, sched: ContactSchedule, opts: QPOptions) -> QPTables:
    """The tables of one clip (module docstring), from the CPU controller's own setup."""
    if len(sched.body_ids) > HOME_BIT:
        raise UsageError(f"the Warp QP takes at most {HOME_BIT} contact bodies, got {len(sched.body_ids)}")
    ctl = QPController(
        model, lay, ref, sched, weights=opts.weights, gains=opts.gains, contact_tol=opts.contact_tol,
        mu_scale=opts.mu_scale, ctrl_every=opts.ctrl_every,
    )
    g, w = opts.gains, opts.weights
    nv = model.nv
    rd = np.asarray(lay.root_dofs)
    kp, kd = g.kp_kd(g.pose)
    krp, krd = g.kp_kd(g.root)
    kp_dof, kd_dof = np.full(nv, kp), np.full(nv, kd)
    kp_dof[rd], kd_dof[rd] = krp, krd
    w_dof = np.full(nv, w.pose)
    w_dof[rd[:3]] = w.root_pos
    w_dof[rd[3:]] = w.root_rot
    vr = np.asarray(ref.qvel, float)
    wild = np.abs(vr) > SAFE_QVEL[1]
    geo = ctl.geo
    steps = np.asarray(sched.steps, bool)
    keep = _sole_corners(model, ref, geo, steps)
    # rounded geoms (capsules of knees, spheres of hands, ...): one candidate point each, their
    # lowest point, found on the device (kind 1 + mjtGeom type, size in pts_local)
    rg = np.asarray(geo.round_geoms, np.int64)
    r_size = np.array([[*model.geom_size[g][:3]] if int(model.geom_type[g]) in _ROUND else [model.geom_rbound[g], 0.0, 0.0] for g in rg]).reshape(-1, 3)
    r_kind = np.array([1 + int(model.geom_type[g]) if int(model.geom_type[g]) in _ROUND else 1 + int(mujoco.mjtGeom.mjGEOM_SPHERE) for g in rg], np.int64)
    c = ctl.cache
    sup = steps | flags_within(steps, int(round(g.early_contact / ref.dt)))
    bit = np.int64(1) << np.arange(steps.shape[1], dtype=np.int64)
    run = (ctl.running.astype(np.int64) << RUN_BIT) | (ctl.homing.astype(np.int64) << HOME_BIT)
    return QPTables(
        ref_qvel=np.clip(vr, -SAFE_QVEL[1], SAFE_QVEL[1]),
        ref_qacc=np.where(wild, 0.0, np.asarray(ref.qacc, float)),
        ref_com=np.stack([c.com, c.comvel, c.comacc], axis=1),
        ref_body=np.stack([c.bpos, c.bvel[..., :3], c.bvel[..., 3:], c.bacc[..., :3], c.bacc[..., 3:]], axis=2),
        ref_quat=np.asarray(c.bquat, float),
        ref_low=np.asarray(ctl.ref_low, float),
        sup_bits=(sup.astype(np.int64) * bit).sum(axis=1) | run,
        cb_body=np.asarray(sched.body_ids, np.int64),
        w_dof=w_dof,
        kp_dof=kp_dof,
        kd_dof=kd_dof,
        pts_body=np.r_[geo.corner_body[keep], model.geom_bodyid[rg]].astype(np.int64),
        pts_local=np.concatenate([geo.corner_local[keep], r_size]),
        pts_col=np.r_[geo.corner_group[keep], np.asarray(geo.round_group, np.int64)].astype(np.int64),
        pts_kind=np.r_[np.zeros(len(keep), np.int64), r_kind],
        pts_geom=np.r_[np.full(len(keep), -1, np.int64), rg],
        mu=float(opts.mu_scale) * floor_friction(model, sched.body_ids),
        mass=float(model.body_subtreemass[lay.root_body]),
        body_mass=np.asarray(model.body_mass, float).copy(),
        fwd_axis=int(ctl.fwd_axis),
        fwd_sign=float(ctl.fwd_sign),
        dt=float(ref.dt),
    )


class DeviceQP:
    """The QP's device tables (one row per clip), scratch and warm-start state for ``nworld``
    worlds; :meth:`launch` runs the QP kernels for all worlds (under the device's scope)."""

    def __init__(self, tables: list[QPTables], nworld: int, T: int, opts: QPOptions) -> None:
        import warp as wp

        from .batch import _pad as _pad_rows  # rows padded to a common length (the batch tracker's)

        f32 = np.float32
        self.opts = opts
        P = max(max(len(t.pts_body) for t in tables), 1)
        NB = 4 * P
        nv = tables[0].w_dof.shape[0]

        def padp(a: np.ndarray, fill: float) -> np.ndarray:
            out = np.full((P,) + a.shape[1:], fill, dtype=a.dtype)
            out[: len(a)] = a
            return out

        self.ref_qvel = wp.array(_pad_rows([t.ref_qvel for t in tables], T, True).astype(f32), dtype=float)
        self.ref_qacc = wp.array(_pad_rows([t.ref_qacc for t in tables], T, False).astype(f32), dtype=float)
        K = max(len(t.ref_com) for t in tables)
        B = max(max(len(t.cb_body) for t in tables), 1)

        def padb(a: np.ndarray, axis: int, fill: float) -> np.ndarray:
            width = [(0, 0)] * a.ndim
            width[axis] = (0, B - a.shape[axis])
            return np.pad(a, width, constant_values=fill)

        self.ref_com = wp.array(_pad_rows([t.ref_com for t in tables], K, True).astype(f32), dtype=wp.vec3)
        self.ref_body = wp.array(_pad_rows([padb(t.ref_body, 1, 0.0) for t in tables], K, True).astype(f32), dtype=wp.vec3)
        self.ref_quat = wp.array(_pad_rows([padb(t.ref_quat, 1, 1.0) for t in tables], K, True).astype(f32), dtype=wp.vec4)
        self.ref_low = wp.array(_pad_rows([padb(t.ref_low, 1, 0.0) for t in tables], T, True).astype(f32), dtype=float)
        self.sup_bits = wp.array(_pad_rows([t.sup_bits for t in tables], T, True).astype(np.int32), dtype=int)
        self.cb_body = wp.array(np.stack([padb(t.cb_body, 0, -1) for t in tables]).astype(np.int32), dtype=int)
        self.fwd_axis = wp.array(np.array([t.fwd_axis for t in tables], np.int32), dtype=int)
        self.fwd_sign = wp.array(np.array([t.fwd_sign for t in tables], f32), dtype=float)
        self.anchor = wp.zeros(nworld, dtype=wp.vec3)
        self.home = wp.zeros(nworld, dtype=wp.vec2)
        self.touch = wp.zeros((nworld, B), dtype=int)
        self.w_dof = wp.array(np.stack([t.w_dof for t in tables]).astype(f32), dtype=float)
        self.kp_dof = wp.array(np.stack([t.kp_dof for t in tables]).astype(f32), dtype=float)
        self.kd_dof = wp.array(np.stack([t.kd_dof for t in tables]).astype(f32), dtype=float)
        self.pts_body = wp.array(np.stack([padp(t.pts_body, -1) for t in tables]).astype(np.int32), dtype=int)
        self.pts_local = wp.array(np.stack([padp(t.pts_local, 0.0) for t in tables]).astype(f32), dtype=wp.vec3)
        self.pts_col = wp.array(np.stack([padp(t.pts_col, 0) for t in tables]).astype(np.int32), dtype=int)
        self.pts_kind = wp.array(np.stack([padp(t.pts_kind, 0) for t in tables]).astype(np.int32), dtype=int)
        self.pts_geom = wp.array(np.stack([padp(t.pts_geom, -1) for t in tables]).astype(np.int32), dtype=int)
        self.mu = wp.array(np.array([t.mu for t in tables], f32), dtype=float)
        self.mass = wp.array(np.array([t.mass for t in tables], f32), dtype=float)
        self.body_mass = wp.array(np.stack([t.body_mass for t in tables]).astype(f32), dtype=float)
        self.H = wp.zeros((nworld, nv, nv), dtype=float)
        NT = 3 * P + 6 * B  # task rows: no slip at each support point, 6-D at each swing body
        self.Jp = wp.zeros((nworld, NT, nv), dtype=float)
        self.Cv = wp.zeros((nworld, NT, nv), dtype=float)
        self.Cd = wp.zeros((nworld, NT, nv), dtype=float)
        self.tr = wp.zeros((nworld, NT), dtype=float)
        self.Xp = wp.zeros((nworld, 3 * P, 1), dtype=float)
        self.tw = wp.zeros((nworld, NT), dtype=float)
        self.tt = wp.zeros((nworld, NT), dtype=float)
        self.need = wp.zeros(nworld, dtype=wp.vec3)
        self.lim = wp.zeros((nworld, 3), dtype=int)  # (equality rows, solves, go) of the current solve
        factor = opts.factor if opts.factor is not None else ("tree" if wp.get_device().is_cpu else "tile")
        self.tree = factor == "tree"
        self.Lh = wp.zeros((1, 1, 1) if self.tree else (nworld, nv, nv), dtype=float)  # the dense factor (tile)
        NE = 6 + int(opts.max_saturated)
        self.U = wp.zeros((nworld, 1, nv), dtype=float)
        self.Ae = wp.zeros((nworld, NE, nv), dtype=float)
        self.Yt = wp.zeros((nworld, NE, nv), dtype=float)
        self.De = wp.zeros((nworld, NE, NB), dtype=float)
        self.Zt = wp.zeros((nworld, NB, NE), dtype=float)
        self.Ls = wp.zeros((nworld, NE, NE), dtype=float)
        self.ev = wp.zeros((nworld, 3, NE), dtype=float)
        self.tq = wp.zeros((nworld, 1, nv), dtype=float)
        self.erow = wp.zeros((nworld, NE), dtype=int)
        self.nsat = wp.zeros(nworld, dtype=int)
        self.R = wp.zeros((nworld, NB, NB), dtype=float)
        self.rl = wp.zeros((nworld, NB), dtype=float)
        self.act = wp.zeros((nworld, P), dtype=int)
        self.beta = wp.zeros((nworld, NB), dtype=float)
        self.qacc = wp.zeros((nworld, nv), dtype=float)
        self.iters = wp.zeros(nworld, dtype=int)
        self.free = wp.zeros((nworld, NB), dtype=int)
        self.idx = wp.zeros((nworld, NB), dtype=int)
        self.Lf = wp.zeros((nworld, NB, NB), dtype=float)
        self.z = wp.zeros((nworld, 1, NB), dtype=float)
        g = opts.gains
        self.com_kp, self.com_kd = g.kp_kd(g.com)
        dt = float(tables[0].dt)
        self.anchor_alpha = min(1.0, opts.ctrl_every * dt / max(g.anchor_tau, 1e-9))
        self.home_alpha = min(1.0, opts.ctrl_every * dt / g.anchor_home) if g.anchor_home > 0 else 0.0

    def reset(self) -> None:
        """Forget the warm start (forces, limit rows) and the anchor (a new run)."""
        self.beta.zero_()
        self.nsat.zero_()
        self.anchor.zero_()
        self.home.zero_()

    def launch(self, dm, dd, mjm, root_body, root_dofadr, step, nstep, done, ref_row, ref_qpos, sched_bits, act_coef, ctrl_lo, ctrl_hi, force_per_ctrl, rec_force, shift=None, body_col=None, control=None) -> None:  # noqa: ANN001
        """:func:`._touching` (one thread per contact), then the QP's phase kernels (module
        docstring of :mod:`._qp_kernels`) on MuJoCo Warp model ``dm`` / data ``dd`` after ``step1``; the other
        arguments are the batch tracker's tables (``shift (nworld,) vec4``: the monitor's
        re-anchoring transforms (yaw, tx, ty, count), none if ``None``; ``body_col (nrow, nbody)``:
        each body's contact-body column or -1, the monitor's; ``None``: every contact body counts
        as touching).

        ``control``: whether this is a control step for every world still running (the caller
        knows when all worlds step together from step 0, as :func:`.batch.track_batch_warp`'s do):
        ``False`` launches only the setup kernel (it records the held actuator forces), skipping
        the ~45 launches that would return at once; ``None``: launch everything, each kernel
        checks ``step % ctrl_every`` per world."""
        import warp as wp

        from . import _qp_kernels as QK

        if control is False:
            self._setup(dm, dd, mjm, root_body, root_dofadr, step, nstep, done, ref_row, ref_qpos, sched_bits, force_per_ctrl, rec_force, shift)
            return
        if body_col is None:
            self.touch.fill_(1)
        else:
            self.touch.zero_()
            wp.launch(
                QK._touching,
                dim=dd.naconmax,
                inputs=[dm.geom_bodyid, dm.body_weldid, dd.naconmax, dd.nacon, dd.contact.dist, dd.contact.geom,
                        dd.contact.worldid, step, int(self.opts.ctrl_every), ref_row, body_col],
                outputs=[self.touch],
            )

        self._tasks(dm, dd, mjm, root_body, root_dofadr, step, nstep, done, ref_row, ref_qpos, sched_bits, force_per_ctrl, rec_force, shift)
        self._factor(dm, dd, root_dofadr, step, done, ref_row, act_coef, ctrl_lo, ctrl_hi)
        rounds = self.opts.limit_rounds
        if rounds is None:  # on the CPU the kernels run serially anyway
            rounds = 0 if dd.qpos.device.is_cpu else int(self.opts.max_resolves)
        for _ in range(1 + min(int(rounds), int(self.opts.max_resolves))):  # the first solve, then re-solves after limit rows
            self._force_round(dm, dd, step, done, ref_row, act_coef, ctrl_lo, ctrl_hi)
        self._finish(dm, dd, step, nstep, done, ref_row, act_coef, ctrl_lo, ctrl_hi, force_per_ctrl, rec_force)

    def _setup(self, dm, dd, mjm, root_body, root_dofadr, step, nstep, done, ref_row, ref_qpos, sched_bits, force_per_ctrl, rec_force, shift) -> None:  # noqa: ANN001
        """Phase 1 (:func:`._qp_setup`; off control steps it records the held actuator forces)."""
        import warp as wp

        from . import _qp_kernels as QK

        o, g, w = self.opts, self.opts.gains, self.opts.weights
        ksp, ksd = g.kp_kd(g.swing)
        nworld = dd.nworld
        wp.launch(
            QK._qp_setup,
            dim=nworld,
            inputs=[
                dm.jnt_type, dm.jnt_qposadr, dm.jnt_dofadr, dm.body_rootid, int(mjm.njnt), int(root_body), int(root_dofadr),
                dd.qpos, dd.qvel, dd.xpos, dd.xmat, dd.xipos, dd.subtree_com, dd.cvel, dd.xquat, dd.geom_xpos, dd.geom_xmat,
                step, nstep, done, ref_row, ref_qpos, self.ref_qvel, self.ref_qacc, self.ref_com, self.ref_body,
                self.ref_quat, self.ref_low, self.sup_bits, self.cb_body, self.fwd_axis, self.fwd_sign, sched_bits,
                self.w_dof, self.kp_dof, self.kd_dof, self.pts_body, self.pts_local, self.pts_col, self.pts_kind,
                self.pts_geom, self.mass, self.body_mass, force_per_ctrl, float(self.com_kp), float(self.com_kd),
                float(w.stance), float(g.pose_ff), float(o.contact_tol), int(bool(o.hull)), int(o.ctrl_every), float(w.swing),
                float(ksp), float(ksd), float(g.step_adjust), float(g.step_adjust_forward),
                float(g.step_adjust_forward_run), float(g.step_adjust_max),
                int(bool(g.flight_adjust)), float(g.anchor), float(self.anchor_alpha), float(g.anchor_swing), float(self.home_alpha),
                shift if shift is not None else wp.zeros(nworld, dtype=wp.vec4), self.touch,
            ],
            outputs=[self.act, self.Xp, self.U, self.tw, self.tt, self.tr, self.need, self.anchor, self.home, dd.ctrl, rec_force],
            block_dim=int(o.block_dim),
        )

    def _tasks(self, dm, dd, mjm, root_body, root_dofadr, step, nstep, done, ref_row, ref_qpos, sched_bits, force_per_ctrl, rec_force, shift) -> None:  # noqa: ANN001
        """Phases 1-4: setup, Jacobian columns, task targets, the task Hessian's rows."""
        import warp as wp

        from . import _qp_kernels as QK

        self._setup(dm, dd, mjm, root_body, root_dofadr, step, nstep, done, ref_row, ref_qpos, sched_bits, force_per_ctrl, rec_force, shift)
        g, w = self.opts.gains, self.opts.weights
        ksd = g.kp_kd(g.swing)[1]
        ce = int(self.opts.ctrl_every)
        nworld, nv = dd.nworld, mjm.nv
        wp.launch(
            QK._qp_jac,
            dim=(nworld, nv),
            inputs=[
                dm.body_parentid, dm.body_rootid, dm.jnt_type, dm.jnt_dofadr, dm.dof_bodyid, dm.dof_jntid,
                dm.body_isdofancestor, dd.qvel, dd.xpos, dd.subtree_com, dd.cdof, dd.cvel, dd.cdof_dot, step, done, ce,
                ref_row, self.pts_body, self.cb_body, self.act, self.Xp, self.tw,
            ],
            outputs=[self.Jp, self.Cv, self.Cd],
        )
        wp.launch(
            QK._qp_targets,
            dim=self.tw.shape,
            inputs=[step, done, ce, int(self.Xp.shape[1]), float(g.stance_damping), float(ksd), self.tw, self.tr, self.Cv, self.Cd],
            outputs=[self.tt],
        )
        wp.launch(
            QK._qp_assemble,
            dim=(nworld, nv),
            inputs=[dm.dof_parentid, step, done, ce, ref_row, self.w_dof, float(w.qacc), self.tw, self.tt, self.Jp],
            outputs=[self.H, self.U],
        )

    def _factor(self, dm, dd, root_dofadr, step, done, ref_row, act_coef, ctrl_lo, ctrl_hi) -> None:  # noqa: ANN001
        """Phases 5-6: the factor of the task Hessian, the root rows, ``u`` and ``Y``; the last
        control step's limit rows (``warm_limits``)."""
        import warp as wp

        from . import _qp_kernels as QK

        o, ce, nworld, nv = self.opts, int(self.opts.ctrl_every), dd.nworld, self.H.shape[1]
        wp.launch(
            QK._qp_factor,
            dim=nworld,
            inputs=[
                dm.dof_parentid, dm.M_mulm_rowadr, dm.M_mulm_col, dm.M_mulm_madr, int(root_dofadr), dd.M, dd.qfrc_bias,
                dd.qfrc_passive, step, done, ce, ref_row, self.mu, self.act, self.Jp, int(self.tree),
            ],
            outputs=[self.H, self.Ae, self.De, self.ev, self.Yt, self.lim, self.iters],
            block_dim=int(o.block_dim),
        )
        if o.warm_limits:
            wp.launch(
                QK._qp_warm_rows,
                dim=nworld,
                inputs=[
                    dm.jnt_type, dm.jnt_dofadr, dm.actuator_trnid, *_mass_rows(dm, dd), step, done, ce, ref_row, self.mu,
                    act_coef, ctrl_lo, ctrl_hi, self.act, self.Jp, self.nsat,
                ],
                outputs=[self.Ae, self.Yt, self.De, self.ev, self.erow, self.lim],
                block_dim=int(o.block_dim),
            )
        NE = self.Ae.shape[1]
        if self.tree:
            wp.launch(QK._qp_solve, dim=(nworld, 1 + NE), inputs=[dm.dof_parentid, step, done, ce, self.lim, self.H], outputs=[self.U, self.Yt])
        else:
            wp.launch_tiled(
                QK.tile_factor_solve(nv, NE), dim=nworld, inputs=[step, done, ce, self.H], outputs=[self.U, self.Yt, self.Lh],
                block_dim=int(o.tile_block_dim),
            )

    def _force_round(self, dm, dd, step, done, ref_row, act_coef, ctrl_lo, ctrl_hi) -> None:  # noqa: ANN001
        """Phase 7, one solve of the reduced force problem for the worlds whose ``go`` is set, and
        the limit update after it."""
        import warp as wp

        from . import _qp_kernels as QK

        o, w, ce, serial = self.opts, self.opts.weights, int(self.opts.ctrl_every), int(self.opts.block_dim)
        nworld, nv = dd.nworld, self.H.shape[1]
        NB, NE = self.beta.shape[1], self.Ae.shape[1]
        go = (step, done, ce, self.lim)
        model_m = _mass_rows(dm, dd)
        limit_in = _limit_model(dm, dd)
        wp.launch(QK._qp_schur, dim=(nworld, NE), inputs=[*go, self.Ae, self.Yt, self.U, self.ev], outputs=[self.Ls])
        wp.launch(QK._qp_schur_factor, dim=nworld, inputs=[*go], outputs=[self.Ls], block_dim=serial)
        wp.launch(
            QK._qp_reduce,
            dim=(nworld, NB),
            inputs=[*go, ref_row, self.mu, self.mass, float(w.com), self.need, self.act, self.De, self.Ls, self.ev],
            outputs=[self.Zt, self.rl],
        )
        wp.launch(
            QK._qp_rmat,
            dim=(nworld, NB),
            inputs=[*go, ref_row, self.mu, self.mass, float(w.com), float(w.force), self.act, self.De, self.Zt],
            outputs=[self.R],
        )
        wp.launch(
            QK._qp_forces,
            dim=nworld,
            inputs=[*go, ref_row, self.mu, int(o.iters), self.act, self.De, self.R, self.rl, self.Ls, self.ev, self.free, self.idx, self.Lf, self.z],
            outputs=[self.beta, self.iters],
            block_dim=serial,
        )
        wp.launch(QK._qp_qacc, dim=(nworld, nv), inputs=[*go, self.U, self.Yt, self.ev], outputs=[self.qacc])
        wp.launch(QK._qp_tau, dim=(nworld, nv), inputs=[*model_m, *go, self.qacc, self.act, self.Jp, self.z], outputs=[self.tq])
        wp.launch(
            QK._qp_limit_step,
            dim=nworld,
            inputs=[*limit_in, step, done, ce, int(o.max_resolves), ref_row, self.mu, act_coef, ctrl_lo, ctrl_hi, self.act, self.Jp, self.H, int(self.tree), self.Lh, self.tq],
            outputs=[self.Ae, self.Yt, self.De, self.ev, self.erow, self.lim],
            block_dim=serial,
        )

    def _finish(self, dm, dd, step, nstep, done, ref_row, act_coef, ctrl_lo, ctrl_hi, force_per_ctrl, rec_force) -> None:  # noqa: ANN001
        """Phase 8: the re-solves left (serial), the torques to ``ctrl``, the recorded forces."""
        import warp as wp

        from . import _qp_kernels as QK

        o, w, ce = self.opts, self.opts.weights, int(self.opts.ctrl_every)
        limit_in = _limit_model(dm, dd)
        wp.launch(
            QK._qp_finish,
            dim=dd.nworld,
            inputs=[
                *limit_in, step, nstep, done, ref_row, self.mu, self.mass, act_coef, ctrl_lo, ctrl_hi, force_per_ctrl,
                float(w.com), float(w.force), ce, int(o.max_resolves), int(o.iters), self.need, self.act, self.Jp, self.H, int(self.tree), self.Lh, self.U, self.Ae,
                self.Yt, self.De, self.Zt, self.Ls, self.ev, self.tq, self.erow, self.R, self.rl, self.free, self.idx,
                self.Lf, self.z, self.lim,
            ],
            outputs=[dd.ctrl, self.beta, self.qacc, self.iters, self.nsat, rec_force],
            block_dim=int(o.block_dim),
        )


def _mass_rows(dm, dd) -> tuple:  # noqa: ANN001
    """Rows of ``M`` (MuJoCo Warp's gather table and values) and the bias and passive forces."""
    return dm.M_mulm_rowadr, dm.M_mulm_col, dm.M_mulm_madr, dd.M, dd.qfrc_bias, dd.qfrc_passive


def _limit_model(dm, dd) -> tuple:  # noqa: ANN001
    """The model and data arrays of the torque-limit kernels' first parameters."""
    return (dm.jnt_type, dm.jnt_dofadr, dm.dof_parentid, dm.actuator_trnid, *_mass_rows(dm, dd))
