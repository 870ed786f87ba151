"""Kinematic pre-correction of a reference before it is tracked.

A tracker that is asked to follow a clip floating 4 cm above the floor sees no foot contacts, and
one asked to follow a skating clip sees its feet sliding at the contact speed; either way its
contact schedule is wrong and it falls. Before tracking, the humanoid-retargeted reference is
therefore *grounded*:

1. **Floor**: per frame the lowest point of the humanoid's collision geometry, ``z_min(t)``. The
   apparent floor is its rolling minimum over ``floor_window`` seconds (long enough to span a
   jump's flight), smoothed; the root is shifted by minus that floor, so planted parts touch z = 0
   and flight phases stay in the air.
2. **Foot lock**: frames where a foot's lowest point is within ``contact_height`` of the floor
   (in two consecutive frames, sliding slower than ``skate_speed``) mark it planted. By default
   (``skate_lock="legs"``, :mod:`physproj.footlock`) each stance's foot is held on one footprint
   by leg inverse kinematics and the root keeps the input's path (the classic footskate clean-up,
   Kovar et al. 2002). ``skate_lock="root"`` (sessions 1-18) instead corrects the root's
   horizontal velocity by minus the mean slide of the planted feet, integrated over the clip: the
   feet stop too, but the whole path drifts by the clip's total skate (12-53 mm on 4 s of real
   mocap, 0.1-0.35 m on generated dances).

The corrected reference is what the tracker follows; the projection's deviation is still measured
against the untouched input.
"""

from __future__ import annotations

from typing import NamedTuple

import mujoco
import numpy as np
from scipy.ndimage import gaussian_filter1d, minimum_filter1d

from .errors import UsageError
from .footlock import lock_feet, stance_offsets
from .metrics.geometry import collision_geoms, kinematics, lowest_points
from .trackers.reference import kinematics as com_kinematics

SKATE_LOCKS = ("legs", "root")
"""The foot locks of :func:`ground_reference` (``skate_lock``)."""

__all__ = ["GroundedReference", "SKATE_LOCKS", "ground_reference", "hover_drop", "smooth_qpos", "leading_glitch_frames", "GLITCH_SPEED"]


def smooth_qpos(model: mujoco.MjModel, qpos: np.ndarray, fps: float, cutoff_hz: float) -> np.ndarray:
    """``(T, nq)`` ``qpos`` low-passed in time by a zero-phase Gaussian whose -3 dB point is
    ``cutoff_hz`` (sigma = sqrt(ln 2) / (2 pi f_c) s); quaternions (free and ball joints) are
    filtered sign-aligned, component-wise, and re-normalised.

    Why: the tracker takes the reference's velocities and accelerations as feed-forward, and
    differencing amplifies measurement noise by ``fps`` and ``fps**2``: 4 mm of per-frame jitter
    at 30 fps is ~7 m/s^2 of acceleration noise (more at mocap's 120 fps). Human joint motion is
    mostly below 6-8 Hz (walking below 6, running below 10), so a 6-8 Hz low-pass keeps the motion
    and removes the noise. ``cutoff_hz <= 0`` or a cut-off at or above the Nyquist rate returns a
    copy.
    """
    from .trackers.reference import quaternion_blocks

    q = np.array(qpos, dtype=float, copy=True)
    T = q.shape[0]
    if cutoff_hz <= 0 or T < 3 or cutoff_hz >= fps / 2:
        return q
    sigma = np.sqrt(np.log(2.0)) / (2 * np.pi * cutoff_hz) * fps  # frames
    blocks = quaternion_blocks(model)
    for adr in blocks:
        blk = q[:, adr : adr + 4]
        flip = np.ones(T)
        dots = np.einsum("ti,ti->t", blk[1:], blk[:-1])
        flip[1:] = np.cumprod(np.where(dots < 0, -1.0, 1.0))
        q[:, adr : adr + 4] = blk * flip[:, None]
    q = gaussian_filter1d(q, sigma=sigma, axis=0, mode="nearest")
    for adr in blocks:
        blk = q[:, adr : adr + 4]
        q[:, adr : adr + 4] = blk / np.linalg.norm(blk, axis=1, keepdims=True)
    return q


class GroundedReference(NamedTuple):
    """Result of :func:`ground_reference`.

    Attributes:
        qpos: ``(T, nq)`` corrected reference.
        floor: ``(T,)`` apparent floor height removed, m.
        slide: ``(T, 2)`` horizontal root offset applied by the foot lock, m.
        planted: ``(T, F)`` bool, feet (``foot_groups`` order) taken as planted.
        foot_offset: ``(T, F, 2)`` horizontal foot offsets of the leg foot lock, m (zeros with
            ``skate_lock="root"`` or without the foot lock).
        lock_residual: ``(T, F)`` what the leg inverse kinematics left of those offsets, m.
    """

    qpos: np.ndarray
    floor: np.ndarray
    slide: np.ndarray
    planted: np.ndarray
    foot_offset: np.ndarray | None = None
    lock_residual: np.ndarray | None = None


def ground_reference(
    model: mujoco.MjModel,
    qpos: np.ndarray,
    fps: float,
    foot_groups: list[tuple[int, ...]],
    *,
    root_qpos: int = 0,
    floor_window: float = 1.5,
    contact_height: float = 0.015,
    skate_speed: float = 1.0,
    smooth_s: float = 0.1,
    fix_floor: bool = True,
    fix_skate: bool = True,
    stance_floor: bool = False,
    max_foot_tilt: float = 30.0,
    fix_hover: bool = True,
    hover_height: float = 0.03,
    skate_lock: str = "legs",
    blend_s: float = 0.15,
) -> GroundedReference:
    """Ground ``qpos (T, nq)`` at ``fps``; ``foot_groups`` lists each foot's geom ids.

    ``root_qpos`` is the qpos address of the free joint (position xyz first). ``stance_floor``:
    put every standing foot on the floor (:func:`_stance_floor`), for data whose floor is known
    and whose floating stance feet are an artifact (generated HumanML3D-convention motion).
    ``max_foot_tilt`` (degrees): see :func:`_support_heights`. ``fix_hover``: put the lowest
    point on the floor through every airborne stretch that is no flight (:func:`hover_drop`,
    ``hover_height``). ``skate_lock``: how planted feet are stopped, one of :data:`SKATE_LOCKS`:
    ``"legs"`` (default) holds each stance's foot on its footprint by leg inverse kinematics and
    leaves the root alone (:mod:`physproj.footlock`; offsets eased over ``blend_s`` seconds of
    swing), ``"root"`` translates the whole body by minus the planted feet's slide integrated over
    the clip (the path drifts by the clip's total skate).
    """
    if skate_lock not in SKATE_LOCKS:
        raise UsageError(f"skate_lock must be one of {', '.join(SKATE_LOCKS)}, got {skate_lock!r}")
    q = np.array(qpos, dtype=float)
    T = q.shape[0]
    # One forward-kinematics pass: the floor shift below only translates the root vertically, so
    # the geoms' orientations stay and their heights drop by the same amount.
    kin = kinematics(model, q)
    geoms = collision_geoms(model)
    floor = np.zeros(T)
    if fix_floor and geoms.size:
        low = _support_heights(kin, geoms, lowest_points(model, kin, geoms)[1][..., 2], foot_groups, max_foot_tilt)
        w = max(1, int(round(floor_window * fps)))
        env = minimum_filter1d(low, size=w, mode="nearest")
        floor = gaussian_filter1d(env, sigma=max(1.0, w / 6), mode="nearest") if T > 2 else env
        if stance_floor and foot_groups and T > 2:
            floor = _stance_floor(model, kin, foot_groups, fps, low, floor)
        # The smoothing must not push any frame below the floor it is meant to fix.
        floor = np.minimum(floor, low)
        lifted = low - floor > hover_height
        if fix_hover and T > 2 and lifted.sum() >= 3:
            # the CoM only where the whole body is off the floor (hover_drop reads nothing else)
            com_z = np.zeros(T)
            com_z[lifted] = com_kinematics(model, q[lifted]).com[:, 2] - floor[lifted]
            drop = hover_drop(low - floor, com_z, fps, height=hover_height)
            if drop.any():  # eased in and out (no step in the root height), never below the floor
                floor = np.minimum(floor + gaussian_filter1d(drop, sigma=max(1.0, 0.05 * fps), mode="nearest"), low)
        q[:, root_qpos + 2] -= floor
    slide = np.zeros((T, 2))
    planted = np.zeros((T, len(foot_groups)), dtype=bool)
    if fix_skate and foot_groups and T > 1:
        vel = []
        low = []
        for grp in foot_groups:
            g = np.array(grp, dtype=int)
            local, world = lowest_points(model, kin, g)  # (T, G, 3)
            world[..., 2] -= floor[:, None]
            # The material points lowest at t, seen at t + 1: their slide is the skate (not the
            # jump of the lowest point from heel to toe as the foot rolls). A foot rolling over a
            # pivot has one point that does not slide, so the foot's slide is that of its
            # least-sliding geom among those touching.
            nxt = kin.geom_xpos[1:, g, :2] + np.einsum("tgij,tgj->tgi", kin.geom_xmat[1:, g], local[:-1])[..., :2]
            d = nxt - world[:-1, :, :2]  # (T-1, G, 2)
            touching = world[:-1, :, 2] < contact_height
            speed = np.where(touching, np.linalg.norm(d, axis=-1), np.inf)
            k = np.argmin(speed, axis=1)
            vel.append(d[np.arange(T - 1), k])
            low.append(world[..., 2].min(axis=1))
        V = np.stack(vel, axis=1)  # (T-1, F, 2)
        planted = np.stack(low, axis=1) < contact_height  # (T, F)
        # Sliding faster than ``skate_speed`` is a swing foot passing low, not a skating stance.
        both = planted[1:] & planted[:-1] & (np.linalg.norm(V, axis=-1) * fps < skate_speed)
        if skate_lock == "legs":
            blend = max(1, int(round(blend_s * fps)))
            offset = np.stack([stance_offsets(V[:, f], both[:, f], blend) for f in range(len(foot_groups))], axis=1)
            lock = lock_feet(model, q, [_top_body(model, grp) for grp in foot_groups], offset)
            return GroundedReference(lock.qpos, floor, slide, planted, lock.offset, lock.residual)
        n = both.sum(axis=1)
        corr = np.where(n[:, None] > 0, -(V * both[..., None]).sum(axis=1) / np.maximum(n, 1)[:, None], 0.0)
        slide[1:] = np.cumsum(corr, axis=0)
        # Per-frame corrections carry the clip's jitter; a jagged root path would demand large
        # accelerations of the tracker, so the offset is smoothed (``smooth_s`` seconds).
        if smooth_s > 0 and T > 2:
            slide = gaussian_filter1d(slide, sigma=smooth_s * fps, axis=0, mode="nearest")
        q[:, root_qpos : root_qpos + 2] += slide
    return GroundedReference(q, floor, slide, planted, np.zeros((T, len(foot_groups), 2)), np.zeros((T, len(foot_groups))))


def _top_body(model: mujoco.MjModel, geoms: tuple[int, ...]) -> int:
    """The body of ``geoms`` nearest the root (the foot, when the group also holds toe geoms):
    MuJoCo numbers bodies parents first, so the lowest id."""
    return int(min(model.geom_bodyid[g] for g in geoms))


def hover_drop(feet: np.ndarray, com_z: np.ndarray, fps: float, *, height: float = 0.03, min_s: float = 0.2, min_gravity: float = 0.5) -> np.ndarray:
    """``(T,)`` extra downward shift that puts the lowest point on the floor where the clip hovers.

    ``feet (T,)``: the lowest body point's height above the floor (feet or anything else that
    supports: a roll's back), ``com_z (T,)`` the CoM height, at ``fps``. In a flight the CoM
    falls freely: a parabola with curvature ``-g / 2``. An airborne stretch (the whole body above
    ``height``) of at least ``min_s`` seconds whose least-squares parabola bends with less than
    ``min_gravity`` x g is a hover, not a flight (generated motion lifts the whole body for a
    while: a 0.7 s float at 1 m CoM height in a diffusion sample, where a real flight that long
    rises 0.6 m). Its frames are shifted down by the lowest point's height, so the body stands on
    the floor and the tracker plans a stance instead of a flight that physics cannot produce.
    Real flights pass (a retargeted DeepMimic backflip or spin kick bends with 0.8-1.3 g: the
    humanoid's mass distribution is not the data's), and so does anything shorter than
    ``min_s``.
    """
    feet = np.asarray(feet, dtype=float)
    T = feet.shape[0]
    drop = np.zeros(T)
    air = feet > height
    n_min = max(3, int(np.ceil(min_s * fps)))
    t = 0
    while t < T:
        if not air[t]:
            t += 1
            continue
        e = t
        while e < T and air[e]:
            e += 1
        if e - t >= n_min:
            tt = np.arange(e - t) / fps
            c2 = np.polyfit(tt, com_z[t:e], 2)[0]
            if -2.0 * c2 < min_gravity * 9.81:
                drop[t:e] = feet[t:e]
        t = e
    return drop


def _support_heights(kin, geoms: np.ndarray, low: np.ndarray, foot_groups: list[tuple[int, ...]], max_tilt: float) -> np.ndarray:
    """``(T,)`` per-frame height of the lowest point that can stand on the floor, from ``low (T, G)``,
    the lowest points of ``geoms``.

    A foot box tilted more than ``max_tilt`` degrees from flat (sole normal against world z) does
    not define the floor while another foot box is flatter: the humanoid's foot is longer than the
    data's (DeepMimic's character has short feet), so a pointed foot's toe tip sinks into the floor
    that the other, flat foot stands on. Taken as the floor, that toe lifted DeepMimic's stealthy
    walk by 11.6 cm and left both feet floating; the flat foot is the support. Frames where every
    foot box is tilted (tiptoes) keep them all.
    """
    foot = np.array(sorted({int(g) for grp in foot_groups for g in grp}), dtype=int)
    if not foot.size:
        return low.min(axis=1)
    is_foot = np.isin(geoms, foot)[None, :]
    tilted = is_foot & (kin.geom_xmat[:, geoms, 2, 2] < np.cos(np.radians(max_tilt)))
    flat_foot = (is_foot & ~tilted).any(axis=1)
    use = np.where(flat_foot[:, None], ~tilted, True)
    return np.where(use, low, np.inf).min(axis=1)


def _stance_floor(model, kin, foot_groups, fps, low, floor, height: float = 0.06, speed: float = 0.5):
    """``(T,)`` floor that puts every standing foot on it.

    The rolling minimum puts the lowest frame of a 1.5 s window on the floor; a generated clip
    whose planted feet float 2-4 cm in other frames (MDM's "float" artifact) keeps them floating,
    and the tracker, whose feet cannot stand in the air, runs that much lower than its targets.
    Here a frame where some foot stands (its lowest point within ``height`` above the rolling
    floor, that material point slower than ``speed`` m/s) gets the floor at the lowest standing
    foot; frames without a standing foot (flight) interpolate between stance values; smoothed
    over 40 ms. Not used for mocap: there it measured worse (4/18 clips tracked against 6/18 on
    Bandai and CMU locomotion), where stance feet differ in height through foot fitting, not
    floating.
    """
    T = low.shape[0]
    best = np.full(T, np.inf)
    t = np.arange(T)
    nxt, prv = np.minimum(t + 1, T - 1), np.maximum(t - 1, 0)
    for grp in foot_groups:
        g = np.array(grp, dtype=int)
        local, world = lowest_points(model, kin, g)  # (T, G, 3)
        k = np.argmin(world[..., 2], axis=1)
        z = world[t, k, 2]
        gk = g[k]

        def at(dst: np.ndarray) -> np.ndarray:  # the material point lowest at t, seen at frame dst
            return kin.geom_xpos[dst, gk] + np.einsum("tij,tj->ti", kin.geom_xmat[dst, gk], local[t, k])

        v = np.linalg.norm(at(nxt) - at(prv), axis=-1) * fps / np.maximum(nxt - prv, 1)
        stands = (z - floor < height) & (v < speed)
        best = np.where(stands, np.minimum(best, z), best)
    have = np.flatnonzero(np.isfinite(best))
    if have.size < 2:
        return floor
    out = np.interp(t, have, best[have])
    return gaussian_filter1d(out, sigma=max(1.0, 0.04 * fps), mode="nearest")


#: A joint moving faster than this (m/s) between two frames is a glitch, not motion (the fastest
#: human segments, a pitcher's hand, reach ~40 m/s only at the very end of a throw; mocap rest
#: poses spliced before the take jump at 80+ m/s).
GLITCH_SPEED = 30.0


def leading_glitch_frames(positions: np.ndarray, fps: float, *, speed: float = GLITCH_SPEED, max_fraction: float = 0.25) -> int:
    """Number of leading frames of ``positions (T, J, 3)`` cut off from the take by a jump.

    Many mocap files (CMU's among them) start with a calibration rest pose: frame 0 is a T-pose
    and frame 1 the take, 0.5-1 m away for some joints. Tracked as motion, that jump asks for
    hundreds of rad/s in one frame and ends the simulation at once. Returns ``k``: the frames
    ``< k`` precede the last joint jump faster than ``speed`` within the first ``max_fraction``
    of the clip (0 when there is none). The projection holds the tracker on frame ``k`` for them.
    """
    p = np.asarray(positions, dtype=float)
    T = p.shape[0]
    if T < 3:
        return 0
    lim = max(1, int(max_fraction * T))
    v = np.linalg.norm(np.diff(p[: lim + 1], axis=0), axis=-1).max(axis=1) * fps  # (lim,)
    jumps = np.flatnonzero(v > speed)
    return int(jumps[-1] + 1) if jumps.size else 0
