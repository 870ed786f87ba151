"""Which bodies the reference puts on the floor, and where a body can push on it.

Contact schedule
----------------
For each contact body (by default the feet plus every other body that the reference puts on the
floor, :func:`reference_contact_bodies`: hands, knees, the back in crawls, rolls and get-ups), a
flag per reference frame says whether the reference has it on the floor. The evidence is the body's
**lowest geom point** (over its own geoms and those of descendants that are not contact bodies
themselves, so a toe body counts for its foot) and the **speed of that material point**
(central difference of the body-fixed point that is lowest at the frame, so a foot rolling over
its heel or toe has a slow contact point even while the ankle moves).

Hysteresis (defaults; heights in metres above ``z = 0``, speeds in m/s):

* off -> on when ``height < h_on`` (0.03) **and** ``speed < v_on`` (0.3);
* on -> off when ``height > h_off`` (0.05) **or** ``speed > v_off`` (0.6).

Heights are measured from ``z = 0``: the clip must be grounded (its stance feet at the floor to
within a couple of centimetres). Stance feet in mocap jitter at up to ~0.2 m/s; a walking swing
foot clears the floor by only 1-2 cm but moves at 2-4 m/s, so the speed test separates it, while
the height test separates slow steps in place. ``h_on < h_off`` and ``v_on < v_off`` keep the
flags from chattering. The first frame uses the "on" rule.

Support points
--------------
:func:`support_points` gives the points where a body can carry floor force: the 8 corners of
its box geoms (the lowest 4 touch a flat floor) and, for rounded geoms (sphere, capsule,
cylinder, ellipsoid), their current lowest point; only points within ``tol`` of the floor
count.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass, replace

import mujoco
import numpy as np

from physproj.errors import UsageError

from .reference import Reference, kinematics

__all__ = [
    "ContactSchedule",
    "contact_schedule",
    "slice_schedule",
    "default_contact_bodies",
    "reference_contact_bodies",
    "contact_groups",
    "floor_geoms",
    "touching_floor",
    "lowest_geom_points",
    "SupportGeometry",
    "support_geometry",
    "support_points",
    "H_ON",
    "H_OFF",
    "V_ON",
    "V_OFF",
    "SUPPORT_ON",
    "H_SUPPORT",
]

H_ON = 0.03
H_OFF = 0.05
V_ON = 0.3
V_OFF = 0.6
#: Required vertical support (fraction of body weight) above which low feet count as planted.
SUPPORT_ON = 1.1
H_SUPPORT = 0.06

_FOOT_WORDS = ("foot", "toe", "ankle", "heel")


def _body_name(model: mujoco.MjModel, b: int) -> str:
    return mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, b) or f"body{b}"


def default_contact_bodies(model: mujoco.MjModel) -> tuple[str, ...]:
    """The feet: bodies named like foot/toe/ankle/heel that have geoms, outermost first.

    A toe body below a foot body is not listed separately (it is grouped with its foot).
    Falls back to the bodies carrying box geoms when no name matches.
    """
    has_geom = np.zeros(model.nbody, bool)
    has_geom[model.geom_bodyid] = True
    has_geom[0] = False
    cand = [
        b for b in range(1, model.nbody) if has_geom[b] and any(w in _body_name(model, b).lower() for w in _FOOT_WORDS)
    ]
    if not cand:
        boxes = model.geom_type == mujoco.mjtGeom.mjGEOM_BOX
        cand = sorted({int(b) for b in model.geom_bodyid[boxes]})
        cand = [b for b in cand if b != 0]
    # drop bodies whose ancestor is already a candidate
    chosen = []
    for b in cand:
        p = int(model.body_parentid[b])
        anc = False
        while p > 0:
            if p in cand:
                anc = True
                break
            p = int(model.body_parentid[p])
        if not anc:
            chosen.append(b)
    if not chosen:
        raise UsageError(
            "no contact bodies found: the skeleton has no foot, toe, ankle or heel and no box geoms, so the humanoid "
            "has nothing to stand on (the API's contact_bodies= names them)"
        )
    return tuple(_body_name(model, b) for b in chosen)


#: A body other than the feet whose own geoms come this close to the floor (m) in the reference ...
TOUCH_HEIGHT = 0.03
#: ... for at least this long (s) in all is a contact body (:func:`reference_contact_bodies`).
TOUCH_MIN_S = 0.05


def body_low_heights(model: mujoco.MjModel, qpos: np.ndarray, chunk: int = 1024) -> Iterator[np.ndarray]:
    """Per chunk of ``chunk`` frames of ``qpos (T, nq)``: ``(T_c, nbody)`` lowest height of each
    body's own collision geoms (inf for bodies without one). Chunked so that a 10-minute clip
    does not hold every frame's geom frames at once."""
    coll = (model.geom_contype != 0) | (model.geom_conaffinity != 0)
    geoms = np.nonzero(coll & (model.geom_type != mujoco.mjtGeom.mjGEOM_PLANE) & (model.geom_bodyid > 0))[0]
    for t0 in range(0, qpos.shape[0], chunk):
        kin = kinematics(model, qpos[t0 : t0 + chunk])
        out = np.full((kin.geom_xpos.shape[0], model.nbody), np.inf)
        for g in geoms:
            b = int(model.geom_bodyid[g])
            out[:, b] = np.minimum(out[:, b], lowest_geom_points(model, int(g), kin.geom_xpos[:, g], kin.geom_xmat[:, g])[:, 2])
        yield out


def reference_contact_bodies(
    model: mujoco.MjModel, qpos_frames: np.ndarray, fps: float, *, height: float = TOUCH_HEIGHT, min_s: float = TOUCH_MIN_S
) -> tuple[str, ...]:
    """The feet (:func:`default_contact_bodies`) and, after them in body order, every other body
    whose own collision geoms come within ``height`` of the floor in at least ``min_s`` seconds of
    the (grounded) reference frames ``qpos_frames (T, nq)``.

    Crawling puts hands and knees down, rolls and get-ups the back, the pelvis and the arms, a
    cartwheel the hands: with the feet alone in the schedule those contacts are forbidden (the
    failure monitor stops the run as soon as the back that the reference lies on touches the
    floor) and the trackers cannot push on them. Bodies grouped with the feet (toes) are not listed
    again. For a walk nothing but the feet comes this low, so the schedule stays the feet.
    """
    feet = default_contact_bodies(model)
    foot_ids = _body_ids(model, feet)
    group = contact_groups(model, foot_ids)
    q = np.asarray(qpos_frames, dtype=float)
    if q.ndim != 2 or q.shape[0] == 0:
        return feet
    need = min(max(1, int(np.ceil(min_s * fps))), q.shape[0])
    counts = np.zeros(model.nbody, dtype=np.int64)
    for low in body_low_heights(model, q):
        counts += np.count_nonzero(low < height, axis=0)
    extra = [_body_name(model, b) for b in range(1, model.nbody) if group[b] >= len(foot_ids) and counts[b] >= need]
    return tuple(feet) + tuple(extra)


def _body_ids(model: mujoco.MjModel, bodies: Sequence[str]) -> np.ndarray:
    ids = []
    for n in bodies:
        b = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, n)
        if b < 0:
            names = [_body_name(model, i) for i in range(1, model.nbody)]
            raise UsageError(f"unknown contact body {n!r}; choose from: {', '.join(names)}")
        ids.append(b)
    return np.asarray(ids, dtype=np.int64)


def contact_groups(model: mujoco.MjModel, body_ids: Sequence[int]) -> np.ndarray:
    """``(nbody,)`` column of each body: ``k`` if it is ``body_ids[k]`` or a descendant of it
    that is not itself listed, ``len(body_ids)`` otherwise ("other")."""
    B = len(body_ids)
    pos = {int(b): k for k, b in enumerate(body_ids)}
    group = np.full(model.nbody, B, dtype=np.int64)
    for b in range(1, model.nbody):
        p = b
        while p > 0 and p not in pos:
            p = int(model.body_parentid[p])
        if p > 0:
            group[b] = pos[p]
    return group


def floor_geoms(model: mujoco.MjModel) -> np.ndarray:
    """``(ngeom,)`` bool: geoms welded to the world, the floor's side of a floor contact."""
    return model.body_weldid[model.geom_bodyid] == 0


def touching_floor(data: mujoco.MjData, floor: np.ndarray, dist: float = 1e-3) -> np.ndarray:
    """The moving geom of each contact in ``data`` between a ``floor`` geom (:func:`floor_geoms`)
    and another one, closer than ``dist`` (m): touching, not merely inside a collision margin.
    Body-body contacts are left out."""
    n = data.ncon
    if not n:
        return np.zeros(0, np.int64)
    con = data.contact  # one struct view (each attribute access of data.contact allocates one)
    geom = con.geom[:n]
    f = floor[geom]
    sel = (f[:, 0] ^ f[:, 1]) & (con.dist[:n] < dist)
    g = geom[sel]
    return np.where(f[sel, 0], g[:, 1], g[:, 0])


def _collision_geoms(model: mujoco.MjModel, group: np.ndarray, k: int) -> np.ndarray:
    gb = group[model.geom_bodyid]
    ok = (gb == k) & (model.geom_type != mujoco.mjtGeom.mjGEOM_PLANE)
    # prefer geoms that can collide; visual-only geoms (contype = conaffinity = 0) do not touch the floor
    coll = ok & ((model.geom_contype != 0) | (model.geom_conaffinity != 0))
    return np.nonzero(coll if coll.any() else ok)[0]


def lowest_geom_points(model: mujoco.MjModel, g: int, xpos: np.ndarray, xmat: np.ndarray) -> np.ndarray:
    """World position of geom ``g``'s lowest point (smallest z).

    Args:
        xpos: ``(K, 3)`` geom centres; xmat: ``(K, 3, 3)`` geom orientations.

    Returns:
        ``(K, 3)``. Exact for box, sphere, capsule, cylinder, ellipsoid; the bounding sphere's
        bottom for other types (meshes, hfields).
    """
    t = model.geom_type[g]
    s = model.geom_size[g]
    xpos = np.asarray(xpos, float).reshape(-1, 3)
    R = np.asarray(xmat, float).reshape(-1, 3, 3)
    up = R[:, 2, :]  # z-components of the geom's local axes, (K, 3)
    G = mujoco.mjtGeom
    if t == G.mjGEOM_BOX:
        sign = -np.sign(up)
        return xpos + np.einsum("kij,kj->ki", R, sign * s[None, :3])
    if t == G.mjGEOM_SPHERE:
        return xpos - np.array([0.0, 0.0, s[0]])
    if t == G.mjGEOM_CAPSULE:
        end = -np.sign(up[:, 2:3]) * s[1] * R[:, :, 2]
        return xpos + end - np.array([0.0, 0.0, s[0]])
    if t == G.mjGEOM_CYLINDER:
        end = -np.sign(up[:, 2:3]) * s[1] * R[:, :, 2]
        # lowest point of the rim: radial direction opposite to the horizontal part of z
        radial = -(np.array([0.0, 0.0, 1.0]) - up[:, 2:3] * R[:, :, 2])
        n = np.linalg.norm(radial, axis=1, keepdims=True)
        radial = np.where(n > 1e-9, radial / np.maximum(n, 1e-12), 0.0)
        return xpos + end + s[0] * radial
    if t == G.mjGEOM_ELLIPSOID:
        # minimise z over the ellipsoid x = R diag(s) u, |u| = 1: u ~ -diag(s) up
        u = -(s[None, :3] * up)
        u /= np.maximum(np.linalg.norm(u, axis=1, keepdims=True), 1e-12)
        return xpos + np.einsum("kij,kj->ki", R, s[None, :3] * u)
    return xpos - np.array([0.0, 0.0, model.geom_rbound[g]])


@dataclass(frozen=True, eq=False)
class ContactSchedule:
    """Per-body in-contact flags of a reference.

    Attributes:
        bodies: ``(B,)`` contact body names.
        body_ids: ``(B,)`` their body ids.
        frames: ``(T, B)`` bool flags per reference frame.
        steps: ``(N, B)`` bool flags per simulation step (nearest frame).
        heights: ``(T, B)`` lowest geom point z (m).
        speeds: ``(T, B)`` speed of that point (m/s).
        h_on, h_off, v_on, v_off: the hysteresis thresholds used.
    """

    bodies: tuple[str, ...]
    body_ids: np.ndarray
    frames: np.ndarray
    steps: np.ndarray
    heights: np.ndarray
    speeds: np.ndarray
    h_on: float
    h_off: float
    v_on: float
    v_off: float


def slice_schedule(schedule: ContactSchedule, reference: Reference, start: int, stop: int | None = None) -> ContactSchedule:
    """``schedule`` (of ``reference``) cut to simulation steps ``start:stop``, matching
    :meth:`Reference.slice_steps` of the same steps: ``steps`` sliced exactly, the per-frame arrays
    to the frames that overlap the slice (a tracker handed a sliced reference with a schedule of
    the whole one would read flags of the wrong steps)."""
    if schedule.steps.shape[0] != reference.num_steps:
        raise UsageError(f"schedule has {schedule.steps.shape[0]} steps but the reference {reference.num_steps}")
    f0 = int(reference.frame_of_step(start))
    f1 = None if stop is None else int(reference.frame_of_step(stop)) + 1
    return replace(
        schedule, frames=schedule.frames[f0:f1], heights=schedule.heights[f0:f1], speeds=schedule.speeds[f0:f1],
        steps=schedule.steps[start:stop],
    )


def contact_schedule(
    model: mujoco.MjModel,
    reference: Reference,
    bodies: Sequence[str] | None = None,
    *,
    h_on: float = H_ON,
    h_off: float = H_OFF,
    v_on: float = V_ON,
    v_off: float = V_OFF,
    support_on: float | None = SUPPORT_ON,
    h_support: float = H_SUPPORT,
) -> ContactSchedule:
    """Contact flags of ``reference`` for ``bodies`` (default :func:`reference_contact_bodies` of
    its frames).

    ``support_on``: frames where the reference's CoM needs a vertical force above ``support_on`` x
    its weight (``m (g + a_z)``, ``a_z`` from the CoM's second differences, smoothed over 40 ms)
    turn on the lowest body (with any within 1 cm of it) if below ``h_support`` (and keep it on), whatever its
    speed: mocap feet land and push off rolling and sliding faster than ``v_off``, and a running
    stance missed by the speed test leaves the tracker no way to stop the fall. None disables it.
    """
    if not (0 <= h_on <= h_off and 0 <= v_on <= v_off):
        raise UsageError(f"need 0 <= h_on <= h_off and 0 <= v_on <= v_off, got {h_on}, {h_off}, {v_on}, {v_off}")
    names = tuple(reference_contact_bodies(model, reference.qpos_frames, reference.fps) if bodies is None else bodies)
    ids = _body_ids(model, names)
    group = contact_groups(model, ids)
    kin = kinematics(model, reference.qpos_frames)
    T, B = reference.num_frames, len(ids)
    heights = np.full((T, B), np.inf)
    low_pts = np.zeros((T, B, 3))
    owner = np.zeros((T, B), dtype=np.int64)  # body that owns the lowest point
    for k in range(B):
        for g in _collision_geoms(model, group, k):
            p = lowest_geom_points(model, g, kin.geom_xpos[:, g], kin.geom_xmat[:, g])
            better = p[:, 2] < heights[:, k]
            heights[better, k] = p[better, 2]
            low_pts[better, k] = p[better]
            owner[better, k] = model.geom_bodyid[g]
    if np.any(~np.isfinite(heights)):
        bad = [names[k] for k in range(B) if not np.all(np.isfinite(heights[:, k]))]
        raise UsageError(f"contact bodies without collision geoms: {', '.join(bad)}")

    # speed of the material point that is lowest at frame t: express it in its body's frame,
    # move it with the body to frames t-1 and t+1
    speeds = np.zeros((T, B))
    if T >= 2:
        tt = np.arange(T)
        prv = np.maximum(tt - 1, 0)
        nxt = np.minimum(tt + 1, T - 1)
        span = (nxt - prv) / reference.fps
        for k in range(B):
            ob = owner[:, k]
            Rb = kin.xmat[tt, ob]
            local = np.einsum("kji,kj->ki", Rb, low_pts[:, k] - kin.xpos[tt, ob])
            pn = kin.xpos[nxt, ob] + np.einsum("kij,kj->ki", kin.xmat[nxt, ob], local)
            pp = kin.xpos[prv, ob] + np.einsum("kij,kj->ki", kin.xmat[prv, ob], local)
            speeds[:, k] = np.linalg.norm(pn - pp, axis=1) / span

    support = np.zeros((T, B), bool)
    if support_on is not None and T >= 3:
        g = float(-model.opt.gravity[2]) or 9.81
        acc = np.zeros(T)
        acc[1:-1] = (kin.com[2:, 2] - 2 * kin.com[1:-1, 2] + kin.com[:-2, 2]) * reference.fps**2
        acc[0], acc[-1] = acc[1], acc[-2]
        sig = 0.02 * reference.fps
        if sig > 0.3:
            from scipy.ndimage import gaussian_filter1d

            acc = gaussian_filter1d(acc, sig, mode="nearest")
        need = (g + acc) / g
        # only the lowest body (and those within 1 cm of it): a walking swing foot passing low
        # while the other stands is not the support
        low = heights <= heights.min(axis=1, keepdims=True) + 0.01
        support = (need[:, None] > support_on) & (heights < h_support) & low
    flags = np.zeros((T, B), bool)
    state = ((heights[0] < h_on) & (speeds[0] < v_on)) | support[0]
    flags[0] = state
    for t in range(1, T):
        on = ((heights[t] < h_on) & (speeds[t] < v_on)) | support[t]
        off = ((heights[t] > h_off) | (speeds[t] > v_off)) & ~support[t]
        state = np.where(state, ~off, on)
        flags[t] = state
    steps = flags[reference.frame_of_step(np.arange(reference.num_steps))]
    return ContactSchedule(
        names, ids, flags, steps, heights, speeds, float(h_on), float(h_off), float(v_on), float(v_off)
    )


def _box_corners(model: mujoco.MjModel, g: int) -> np.ndarray:
    """``(8, 3)`` corners of box geom ``g`` in its body's frame."""
    s = model.geom_size[g]
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, model.geom_quat[g])
    return model.geom_pos[g] + (signs * s[:3]) @ R.reshape(3, 3).T


@dataclass(frozen=True, eq=False)
class SupportGeometry:
    """Precomputed candidate support points of the contact bodies.

    Attributes:
        corner_body: ``(P,)`` body id of each box corner; corner_local: ``(P, 3)`` in that body's frame;
        corner_group: ``(P,)`` contact-body index (column) of each corner.
        round_geoms: ``(R,)`` non-box geoms (lowest point computed on the fly); round_group: ``(R,)``.
    """

    corner_body: np.ndarray
    corner_local: np.ndarray
    corner_group: np.ndarray
    round_geoms: np.ndarray
    round_group: np.ndarray


def support_geometry(model: mujoco.MjModel, body_ids: Sequence[int]) -> SupportGeometry:
    group = contact_groups(model, body_ids)
    cb, cl, cg, rg, rgg = [], [], [], [], []
    for k in range(len(body_ids)):
        for g in _collision_geoms(model, group, k):
            if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX:
                c = _box_corners(model, g)
                cl.append(c)
                cb += [int(model.geom_bodyid[g])] * 8
                cg += [k] * 8
            else:
                rg.append(int(g))
                rgg.append(k)
    return SupportGeometry(
        np.asarray(cb, np.int64),
        np.concatenate(cl) if cl else np.zeros((0, 3)),
        np.asarray(cg, np.int64),
        np.asarray(rg, np.int64),
        np.asarray(rgg, np.int64),
    )


def support_points(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    geometry: SupportGeometry,
    active: np.ndarray,
    tol: float,
    *,
    relative: bool = False,
    hull: bool = False,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Support points of the active contact bodies that are within ``tol`` of the floor.

    Args:
        geometry: from :func:`support_geometry`.
        active: ``(B,)`` bool, which contact bodies may carry force now.
        tol: height (m) below which a point counts as touching.
        relative: measure ``tol`` above each body's lowest candidate point instead of above
            ``z = 0`` (for reference poses that float or sink a little).
        hull: keep only each body's vertices of the convex hull in the floor plane: on a flat
            floor with one friction coefficient, pyramids at the hull vertices generate the same
            set of total contact wrenches as at all points, with fewer variables.

    Returns:
        ``(points (P, 3) world, body ids (P,), contact-body index (P,))``; uses ``data.xpos``/``xmat``/
        ``geom_xpos``/``geom_xmat`` (kinematics must be current).
    """
    pts, bods, grp = [], [], []
    if geometry.corner_body.size:
        use = active[geometry.corner_group]
        if use.any():
            b = geometry.corner_body[use]
            R = data.xmat[b].reshape(-1, 3, 3)
            pts.append(data.xpos[b] + np.einsum("kij,kj->ki", R, geometry.corner_local[use]))
            bods.append(b)
            grp.append(geometry.corner_group[use])
    for g, k in zip(geometry.round_geoms, geometry.round_group):
        if active[k]:
            pts.append(lowest_geom_points(model, int(g), data.geom_xpos[g], data.geom_xmat[g]))
            bods.append(np.array([model.geom_bodyid[g]], np.int64))
            grp.append(np.array([k], np.int64))
    if not pts:
        return np.zeros((0, 3)), np.zeros(0, np.int64), np.zeros(0, np.int64)
    P, Bd, G = np.concatenate(pts), np.concatenate(bods), np.concatenate(grp)
    if relative:
        low = np.full(len(active), np.inf)
        np.minimum.at(low, G, P[:, 2])
        keep = P[:, 2] < low[G] + tol
    else:
        keep = P[:, 2] < tol
    P, Bd, G = P[keep], Bd[keep], G[keep]
    if hull and len(P) > 3:
        # per contact body in ascending order, its points' hull (plain Python on lists: this runs
        # on every control step, where numpy's per-call overhead on a few points dominated)
        xy = P[:, :2].tolist()
        groups: dict[int, list[int]] = {}
        for i, k in enumerate(G.tolist()):
            groups.setdefault(k, []).append(i)
        sel: list[int] = []
        for k in sorted(groups):
            sel += _hull_of(groups[k], xy)
        if sel != list(range(len(P))):  # the hull drops points or reorders them
            P, Bd, G = P[sel], Bd[sel], G[sel]
    return P, Bd, G


def _hull_xy(p: np.ndarray) -> np.ndarray:
    """Indices of the 2-D convex hull vertices of ``p[:, :2]`` (monotone chain); all points when
    there are fewer than 4 or they are (nearly) collinear."""
    return np.asarray(_hull_of(list(range(len(p))), p[:, :2].tolist()), dtype=np.int64)


def _hull_of(idx: list[int], xy: list[list[float]]) -> list[int]:
    """The points ``idx`` (ascending) of ``xy`` that are vertices of their 2-D convex hull, in
    monotone-chain order (lower chain, then upper); ``idx`` itself when there are fewer than 4 or
    they are (nearly) collinear."""
    n = len(idx)
    if n < 4:
        return idx
    order = sorted(idx, key=xy.__getitem__)  # stable: ties keep ascending index

    def turn(o: int, a: int, b: int) -> float:
        (ox, oy), (ax, ay), (bx, by) = xy[o], xy[a], xy[b]
        return (ax - ox) * (by - oy) - (ay - oy) * (bx - ox)

    lower: list[int] = []
    for i in order:
        while len(lower) >= 2 and turn(lower[-2], lower[-1], i) <= 1e-9:
            lower.pop()
        lower.append(i)
    upper: list[int] = []
    for i in reversed(order):
        while len(upper) >= 2 and turn(upper[-2], upper[-1], i) <= 1e-9:
            upper.pop()
        upper.append(i)
    h = lower[:-1] + upper[:-1]
    return h if len(h) >= 3 else idx
