"""Anthropometric segment model: the de Leva (1996) table and the mapping of skeleton joints to segments.

Any skeleton (BVH rigs, HumanML3D, DeepMimic, hand-made) is read as a human body by its topology
(leg chains hang from the pelvis, arm chains branch from the chest, the head chain is the remaining
chest branch) and, only to tell left from right, by joint names. The result, :class:`BodyPlan`,
says which segment every joint starts (``thigh`` for a hip joint, ``shank`` for a knee, ...), and
carries the standing height and the body axes of the rest frame that :mod:`physproj.humanoid`
needs for geometry, mass, joint ranges and torque limits.

Reference: P. de Leva, "Adjustments to Zatsiorsky-Seluyanov's segment inertia parameters",
J. Biomechanics 29(9):1223-1230, 1996 (Table 4, adult males; stature 1741 mm).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from .motion import Skeleton

__all__ = [
    "SegmentParams",
    "DE_LEVA_MALE",
    "TRUNK_SUBSEGMENTS",
    "HEAD_NECK_LENGTH",
    "ANKLE_HEIGHT",
    "FOOT_LENGTH",
    "FOOT_WIDTH",
    "HEEL_BEHIND_ANKLE",
    "TOE_LENGTH",
    "HAND_LENGTH",
    "BMI_DEFAULT",
    "mass_from_height",
    "Limb",
    "BodyPlan",
    "body_plan",
    "find_pelvis",
    "linear_density",
]


@dataclass(frozen=True)
class SegmentParams:
    """One row of the segment table.

    Attributes:
        mass: fraction of the total body mass.
        com: centre of mass from the ``proximal`` landmark, fraction of the segment length.
        r_sagittal, r_transverse, r_longitudinal: radii of gyration about the segment's
            sagittal, transverse and long axes, fractions of the segment length.
        proximal, distal: the de Leva landmarks that define the segment length.
    """

    mass: float
    com: float
    r_sagittal: float
    r_transverse: float
    r_longitudinal: float
    proximal: str
    distal: str


#: de Leva (1996) Table 4, males. Landmarks: VERT vertex, CERV 7th cervical vertebra, MIDH mid
#: hip joint centres, XYPH xyphion, OMPH omphalion, SJC/EJC/WJC shoulder/elbow/wrist joint centres,
#: MET3 3rd metacarpale, HJC/KJC hip/knee joint centres, LMAL lateral malleolus, HEEL, TTIP toe tip.
DE_LEVA_MALE: dict[str, SegmentParams] = {
    "head": SegmentParams(0.0694, 0.5002, 0.303, 0.315, 0.261, "VERT", "CERV"),
    "trunk": SegmentParams(0.4346, 0.5138, 0.328, 0.306, 0.169, "CERV", "MIDH"),
    "upper_arm": SegmentParams(0.0271, 0.5772, 0.285, 0.269, 0.158, "SJC", "EJC"),
    "forearm": SegmentParams(0.0162, 0.4574, 0.276, 0.265, 0.121, "EJC", "WJC"),
    "hand": SegmentParams(0.0061, 0.7900, 0.628, 0.513, 0.401, "WJC", "MET3"),
    "thigh": SegmentParams(0.1416, 0.4095, 0.329, 0.329, 0.149, "HJC", "KJC"),
    "shank": SegmentParams(0.0433, 0.4459, 0.255, 0.249, 0.103, "KJC", "LMAL"),
    "foot": SegmentParams(0.0137, 0.4415, 0.257, 0.245, 0.124, "HEEL", "TTIP"),
}

#: The trunk's three sub-segments, bottom to top: (name, mass fraction of the body, length in mm
#: of the 1741 mm reference male, CoM from the segment's LOWER end as a fraction of its length).
#: de Leva measures the CoM from the upper landmark (OMPH 61.15 %, XYPH 45.02 %, CERV 50.66 %).
TRUNK_SUBSEGMENTS: tuple[tuple[str, float, float, float], ...] = (
    ("lower_trunk", 0.1117, 145.7, 1.0 - 0.6115),  # OMPH-MIDH
    ("mid_trunk", 0.1633, 215.5, 1.0 - 0.4502),  # XYPH-OMPH
    ("upper_trunk", 0.1596, 242.1, 1.0 - 0.5066),  # CERV-XYPH
)

# Lengths as fractions of stature (de Leva's reference male, and for the foot/hand the usual
# Drillis-Contini proportions): used where the skeleton does not show them.
HEAD_NECK_LENGTH = 242.9 / 1741.0  #: CERV to VERT
ANKLE_HEIGHT = 0.039  #: lateral malleolus above the floor
FOOT_LENGTH = 0.152  #: heel to toe tip
FOOT_WIDTH = 0.055
HEEL_BEHIND_ANKLE = 0.035
TOE_LENGTH = 0.03  #: metatarsophalangeal joint to toe tip
HAND_LENGTH = 0.108  #: wrist to fingertip

#: Body mass index behind the default mass ``m = BMI * h**2``.
BMI_DEFAULT = 22.0


def mass_from_height(height: float, bmi: float = BMI_DEFAULT) -> float:
    """Total body mass (kg) of a person ``height`` metres tall with body mass index ``bmi``."""
    return float(bmi) * float(height) ** 2


def linear_density(com: float) -> tuple[float, float]:
    """``(a, b)`` of the density ``rho(x) = a + b x`` on ``[0, 1]`` with unit integral and centroid ``com``.

    ``com`` must lie in ``[1/3, 2/3]`` for the density to stay non-negative (it is clipped).
    """
    c = float(np.clip(com, 1.0 / 3.0, 2.0 / 3.0))
    b = 12.0 * (c - 0.5)
    return 1.0 - b / 2.0, b


# ----------------------------------------------------------------------------------------- plan
@dataclass(frozen=True)
class Limb:
    """A leg or an arm.

    Attributes:
        side: ``"left"`` or ``"right"``.
        path: skeleton indices along the limb's main path, from the branch root to its farthest
            point (an end site or a leaf joint).
        proximal, middle, distal: hip/knee/ankle or shoulder/elbow/wrist.
        tip: the joint after ``distal`` on the path (toe joint for a leg, a finger for an arm), or -1.
        tip_end: the path point after ``tip`` (toe tip), or -1.
    """

    side: str
    path: tuple[int, ...]
    proximal: int
    middle: int
    distal: int
    tip: int
    tip_end: int


@dataclass(frozen=True)
class BodyPlan:
    """How a skeleton maps onto a human body.

    Attributes:
        pelvis: the simulated root: the first joint from the skeleton root with >= 2 children
            that are not end sites.
        humanoid: False when no two legs were found (then every body is ``"other"``).
        segment: ``(J,)`` label of the segment each joint starts: ``above`` (ancestor of the
            pelvis), ``end`` (end site), ``pelvis``, ``trunk``, ``neck``, ``head``, ``head_extra``,
            ``hip_helper`` (between the pelvis and a hip, e.g. CMU ``LHipJoint``), ``thigh``,
            ``shank``, ``foot``, ``toe``, ``clavicle``, ``upper_arm``, ``forearm``, ``hand``,
            ``finger``, ``other``.
        side: ``(J,)`` ``"left"``, ``"right"`` or ``""``.
        legs, arms: ``{"left": Limb, "right": Limb}`` (arms may be empty).
        axial: pelvis, spine joints, chest, neck joints, head (skeleton indices, bottom to top).
        chest: where the arms branch off (-1 if no arms).
        head: top of the axial chain.
        s: ``(len(axial),)`` arclength of each axial joint above the pelvis (metres, rest bones).
        s_midh, s_cerv, s_vert: arclengths of the mid-hip point, the 7th cervical vertebra and the
            vertex; the trunk spans [s_midh, s_cerv] and the head and neck [s_cerv, s_vert].
        midh_local: mid-hip point in the pelvis frame.
        head_dir: unit direction, in the head joint's frame, from the head joint to the vertex.
        up, left, forward: body axes of the rest frame (every joint frame coincides with it in the
            rest pose, so these are also each joint's local axes).
        anatomical_rest: the rest pose is a standing pose (head above pelvis, legs hanging down),
            so rotations from it are anatomical angles.
        leg_length: mean hip-to-ankle bone length.
        height: standing height (metres) with the given ``ankle_height`` (or the default).
        ankle_height: the ankle joint's height above the sole used for ``height``.
    """

    pelvis: int
    humanoid: bool
    segment: tuple[str, ...]
    side: tuple[str, ...]
    legs: dict[str, Limb]
    arms: dict[str, Limb]
    axial: tuple[int, ...]
    chest: int
    head: int
    s: np.ndarray
    s_midh: float
    s_cerv: float
    s_vert: float
    midh_local: np.ndarray
    head_dir: np.ndarray
    up: np.ndarray
    left: np.ndarray
    forward: np.ndarray
    anatomical_rest: bool
    leg_length: float
    height: float
    ankle_height: float

    def limb_of(self, j: int) -> Limb | None:
        for limb in (*self.legs.values(), *self.arms.values()):
            if j in limb.path:
                return limb
        return None


_BODY_WORDS = (
    "hand|foot|arm|leg|hip|knee|toe|shoulder|elbow|wrist|collar|clav|thigh|shin|finger|thumb|index|mid|ring|"
    "pinky|ankle|upleg|buttock|ball|heel|forearm|shldr|calf|eye|ear"
)


def _side_score(name: str) -> int:
    """+1 if the name says left, -1 if it says right, 0 if it does not say."""
    low = name.lower()
    score = 0
    if "left" in low:
        score += 1
    if "right" in low:
        score -= 1
    for letter, sign in (("l", 1), ("r", -1)):
        # "L_hip", "Hand_L", "lButtock", "lhand"
        if (
            re.search(rf"(^|[^a-z]){letter}($|[^a-z])", low)
            or re.match(rf"^{letter}(?=[A-Z])", name)
            or re.match(rf"^{letter}(?={_BODY_WORDS})", low)
        ):
            score += sign
    if re.match(r"^L(?=[A-Z])", name):
        score += 1
    if re.match(r"^R(?=[A-Z])", name):
        score -= 1
    return int(np.sign(score))


def _unit(v: np.ndarray, fallback: np.ndarray | None = None) -> np.ndarray:
    n = float(np.linalg.norm(v))
    if n < 1e-9:
        return np.zeros(3) if fallback is None else np.asarray(fallback, float)
    return np.asarray(v, float) / n


class _Tree:
    def __init__(self, sk: Skeleton) -> None:
        self.sk = sk
        J = sk.num_joints
        self.children = [[] for _ in range(J)]
        for j in range(1, J):
            self.children[int(sk.parents[j])].append(j)
        self.bone = np.linalg.norm(sk.offsets, axis=1)
        self.bone[0] = 0.0
        # deepest cumulative bone length below each joint (end sites included)
        self.depth = np.zeros(J)
        self.size = np.ones(J, int)
        for j in range(J - 1, -1, -1):
            for c in self.children[j]:
                self.depth[j] = max(self.depth[j], self.depth[c] + self.bone[c])
                self.size[j] += self.size[c]
        self.rest = sk.rest_positions()

    def sim_children(self, j: int) -> list[int]:
        return [c for c in self.children[j] if not self.sk.end_site[c]]

    def subtree(self, j: int) -> list[int]:
        out, stack = [], [j]
        while stack:
            k = stack.pop()
            out.append(k)
            stack.extend(self.children[k])
        return sorted(out)

    def main_path(self, j: int) -> list[int]:
        path = [j]
        while self.children[path[-1]]:
            k = path[-1]
            path.append(max(self.children[k], key=lambda c: (self.depth[c] + self.bone[c], -c)))
        return path


def find_pelvis(skeleton: Skeleton) -> int:
    """The simulated root: the first joint from the skeleton root with >= 2 non-end-site children.

    A skeleton without any branching joint (a chain) is simulated from its root.
    """
    t = _Tree(skeleton)
    j = 0
    while True:
        sc = t.sim_children(j)
        if len(sc) >= 2:
            return j
        if not sc:
            return 0
        j = sc[0]


def _limb(t: _Tree, root: int, side: str, arm: bool) -> Limb:
    path = t.main_path(root)
    bones = np.array([t.bone[path[k + 1]] for k in range(len(path) - 1)])
    if len(bones) < 2:
        # a stub: use what there is
        prox = path[0]
        mid = path[1] if len(path) > 1 else path[0]
        return Limb(side, tuple(path), prox, mid, mid, -1, -1)
    start = 0
    if arm and len(bones) >= 3 and np.sum(bones >= 0.25 * bones.max()) >= 3:
        start = 1  # the first long bone of an arm chain is the clavicle (collar -> shoulder)
    ks = range(start, len(bones) - 1)
    k = max(ks, key=lambda i: (bones[i] + bones[i + 1], -i))
    prox, mid, dist = path[k], path[k + 1], path[k + 2]
    tip = path[k + 3] if k + 3 < len(path) else -1
    tip_end = path[k + 4] if k + 4 < len(path) else -1
    if tip >= 0 and t.sk.end_site[tip]:
        tip, tip_end = -1, tip
    return Limb(side, tuple(path), prox, mid, dist, tip, tip_end)


def _assign_sides(t: _Tree, roots: list[int], fallback_axis: np.ndarray) -> tuple[int, int]:
    """(left root, right root) of a pair of limb branches, by names, else by geometry."""
    a, b = roots
    sa = sum(_side_score(t.sk.names[j]) for j in t.subtree(a))
    sb = sum(_side_score(t.sk.names[j]) for j in t.subtree(b))
    if sa != sb:
        return (a, b) if sa > sb else (b, a)
    # the names say nothing: the branch whose root lies further along ``fallback_axis`` is left
    da = float(np.dot(t.rest[a], fallback_axis))
    db = float(np.dot(t.rest[b], fallback_axis))
    if abs(da - db) < 1e-9:
        da = float(np.dot(t.rest[t.main_path(a)[-1]], fallback_axis))
        db = float(np.dot(t.rest[t.main_path(b)[-1]], fallback_axis))
    return (a, b) if da >= db else (b, a)


def body_plan(skeleton: Skeleton, ankle_height: float | None = None) -> BodyPlan:
    """Read ``skeleton`` as a human body (see :class:`BodyPlan`).

    Args:
        ankle_height: the ankle joint's height above the sole (from data); default
            :data:`ANKLE_HEIGHT` times the height.
    """
    t = _Tree(skeleton)
    sk = skeleton
    J = sk.num_joints
    pelvis = find_pelvis(sk)
    seg = ["other"] * J
    side = [""] * J
    anc = []
    j = int(sk.parents[pelvis])
    while j >= 0:
        anc.append(j)
        j = int(sk.parents[j])
    for a in anc:
        seg[a] = "above"
    seg[pelvis] = "pelvis"

    branches = t.sim_children(pelvis)
    # the spine branch is the one carrying a branching joint with the most joints below it
    def branching(j: int) -> bool:
        return any(len(t.sim_children(k)) >= 2 for k in t.subtree(j))

    spine_root = -1
    cand = [b for b in branches if branching(b)]
    if cand:
        spine_root = max(cand, key=lambda b: (t.size[b], -b))
    rest_br = [b for b in branches if b != spine_root]
    rest_br.sort(key=lambda b: (-(t.depth[b] + t.bone[b]), b))
    humanoid = len(rest_br) >= 2
    legs: dict[str, Limb] = {}
    arms: dict[str, Limb] = {}
    axial = [pelvis]
    chest = -1
    head = pelvis

    # provisional up (pelvis to the chest) and left (+y across it) for the name-free side fallback
    up0 = np.array([0.0, 0.0, 1.0])
    if spine_root >= 0:
        k = spine_root
        while len(t.sim_children(k)) == 1:
            k = t.sim_children(k)[0]
        up0 = _unit(t.rest[k] - t.rest[pelvis], up0)
    left0 = np.array([0.0, 1.0, 0.0]) - up0[1] * up0
    left0 = _unit(left0, _unit(np.cross(up0, [1.0, 0.0, 0.0]), [1.0, 0.0, 0.0]))

    if spine_root >= 0:
        j = spine_root
        while True:
            axial.append(j)
            sc = t.sim_children(j)
            if len(sc) != 1:
                break
            j = sc[0]
        tip = axial[-1]
        sc = t.sim_children(tip)
        if len(sc) >= 2:
            chest = tip
            lens = {c: t.depth[c] + t.bone[c] for c in sc}
            pairs = [(a, b) for i, a in enumerate(sc) for b in sc[i + 1 :]]

            def dissim(p: tuple[int, int]) -> float:
                la, lb = lens[p[0]], lens[p[1]]
                return abs(la - lb) / max(la, lb, 1e-9) + abs(int(t.size[p[0]]) - int(t.size[p[1]])) / 10.0

            arm_pair = min(pairs, key=lambda p: (dissim(p), p))
            others = [c for c in sc if c not in arm_pair]
            if others:
                # head chain: the remaining branch reaching highest along the spine direction
                hroot = max(others, key=lambda c: (float(np.dot(t.rest[t.main_path(c)[-1]] - t.rest[chest], up0)), -c))
                hc = [hroot]
                while True:
                    k = hc[-1]
                    if re.search("head", sk.names[k], re.I):
                        break
                    kc = t.sim_children(k)
                    if len(kc) != 1:
                        break
                    hc.append(kc[0])
                axial.extend(hc)  # the head: the first joint named "head", else the chain's last joint
            lr = _assign_sides(t, list(arm_pair), left0)
            for s_name, root in zip(("left", "right"), lr):
                arms[s_name] = _limb(t, root, s_name, arm=True)
        head = axial[-1]

    if humanoid:
        leg_roots = rest_br[:2]
        lr = _assign_sides(t, leg_roots, left0)
        for s_name, root in zip(("left", "right"), lr):
            legs[s_name] = _limb(t, root, s_name, arm=False)

    # ------------------------------------------------------------------ labels
    for k in axial[1:]:
        seg[k] = "trunk"
    if chest >= 0:
        ci = axial.index(chest)
        for k in axial[ci + 1 :]:
            seg[k] = "neck"
    if head != pelvis:
        seg[head] = "head"
        for k in t.subtree(head)[1:]:
            seg[k] = "head_extra"
    limb_segments = (
        (legs, ("hip_helper", "thigh", "shank", "foot", "toe")),
        (arms, ("clavicle", "upper_arm", "forearm", "hand", "finger")),
    )
    for limbs, (helper, upper, lower, distal, beyond) in limb_segments:
        for s_name, limb in limbs.items():
            for k in t.subtree(limb.path[0]):
                side[k] = s_name
            for k in limb.path:
                if k == limb.proximal:
                    break
                seg[k] = helper
            seg[limb.proximal] = upper
            seg[limb.middle] = lower
            if limb.distal != limb.middle:
                seg[limb.distal] = distal
                for k in t.subtree(limb.distal)[1:]:
                    seg[k] = beyond
            # side branches off the main path before the ankle / wrist stay "other"
    for k in range(J):
        if sk.end_site[k]:
            seg[k] = "end"
    if not humanoid:
        seg = ["end" if sk.end_site[k] else "other" for k in range(J)]
        for a in anc:
            seg[a] = "above"
        seg[pelvis] = "pelvis"

    # ------------------------------------------------------------------ axes of the rest frame
    rest = t.rest
    if humanoid:
        hips = [legs["left"].proximal, legs["right"].proximal]
        midh = 0.5 * (rest[hips[0]] + rest[hips[1]])
        # the chest, not the head: a head joint may sit in front of the neck (HumanML3D)
        top_j = chest if chest >= 0 else head
        up = _unit(rest[top_j] - midh, up0) if top_j != pelvis else up0
        left = rest[hips[0]] - rest[hips[1]]
    else:
        midh = rest[pelvis].copy()
        up = up0
        left = np.array([0.0, 1.0, 0.0])
    left = _unit(left - np.dot(left, up) * up, _unit(np.cross(up, [1.0, 0.0, 0.0]), [0.0, 1.0, 0.0]))
    forward = np.cross(left, up)
    midh_local = midh - rest[pelvis]
    anatomical = bool(up[2] > 0.9)
    if humanoid:
        for limb in legs.values():
            d = _unit(rest[limb.distal] - rest[limb.proximal])
            anatomical = anatomical and bool(d[2] < -0.8)

    # ------------------------------------------------------------------ arclengths, height
    s = np.zeros(len(axial))
    for i in range(1, len(axial)):
        s[i] = s[i - 1] + t.bone[axial[i]]
    spine_dir = _unit(rest[axial[1]] - rest[pelvis], up) if len(axial) > 1 else up
    s_midh = min(0.0, float(np.dot(midh_local, spine_dir)))
    if chest >= 0 and arms:
        sjc = 0.5 * (rest[arms["left"].proximal] + rest[arms["right"].proximal])
        above = _unit(rest[head] - rest[chest], up) if head != chest else up
        s_cerv = float(s[axial.index(chest)] + max(0.0, np.dot(sjc - rest[chest], above)))
    else:
        s_cerv = float(s[-1])
    s_head = float(s[-1])
    leg_length = (
        float(np.mean([t.bone[limb.middle] + t.bone[limb.distal] for limb in legs.values()])) if legs else 0.0
    )
    hip_drop = float(-np.dot(midh_local, up)) if humanoid else 0.0

    # head direction and the vertex
    hp = int(sk.parents[head]) if head != pelvis else -1
    head_dir = _unit(sk.offsets[head], up) if hp >= 0 else up
    top_end = [c for c in t.children[head] if sk.end_site[c] and t.bone[c] > 1e-3]
    top_known = None
    if top_end:
        c = max(top_end, key=lambda c: (float(np.dot(_unit(sk.offsets[c]), head_dir)), -c))
        if np.dot(_unit(sk.offsets[c]), head_dir) > 0.5:
            top_known = float(t.bone[c])
            head_dir = _unit(sk.offsets[c])

    if not humanoid:
        ext = rest @ up
        height = float(ext.max() - ext.min()) if J > 1 else 1.0
        height = max(height, 0.1)
        return BodyPlan(
            pelvis, False, tuple(seg), tuple(side), {}, {}, tuple(axial), chest, head, s, s_midh, s_cerv,
            s_head, midh_local, head_dir, up, left, forward, anatomical, 0.0, height, 0.0,
        )

    height = 1.7
    for _ in range(20):  # fixed point: the defaults below depend on the height they produce
        top = top_known if top_known is not None else max(HEAD_NECK_LENGTH * height - (s_head - s_cerv), 0.06 * height)
        s_vert = s_head + top
        ah = ankle_height if ankle_height is not None else ANKLE_HEIGHT * height
        new = ah + leg_length + hip_drop + s_vert
        if abs(new - height) < 1e-12:
            break
        height = new
    height = max(float(height), 0.1)
    top = top_known if top_known is not None else max(HEAD_NECK_LENGTH * height - (s_head - s_cerv), 0.06 * height)
    s_vert = s_head + top
    ah = ankle_height if ankle_height is not None else ANKLE_HEIGHT * height
    # C7 is no lower than one head-and-neck length below the vertex (the shoulder joints of some rigs
    # hang below their collars in the rest pose, which would put it too low)
    s_cerv = float(np.clip(max(s_cerv, s_vert - HEAD_NECK_LENGTH * height), s_midh, s_vert))
    return BodyPlan(
        pelvis, True, tuple(seg), tuple(side), legs, arms, tuple(axial), chest, head, s, s_midh, s_cerv, s_vert,
        midh_local, head_dir, up, left, forward, anatomical, leg_length, height, float(ah),
    )
