"""The procedural clips are ground truth for the metrics: check the physical quantities they promise."""

from __future__ import annotations

import numpy as np
import pytest

from physproj.errors import UsageError
from physproj.motion import forward_kinematics
from physproj.procedural import (
    FOOT_JOINTS,
    GRAVITY,
    KINDS,
    Artifacts,
    ProceduralClip,
    center_of_mass,
    generate,
    humanoid_skeleton,
)
from physproj.rotations import quat_angle

_CACHE: dict[tuple, ProceduralClip] = {}


def clip(kind: str, **kw) -> ProceduralClip:
    """Generated once per argument set (the tests only read them)."""
    key = (kind, tuple(sorted(kw.items())))
    if key not in _CACHE:
        _CACHE[key] = generate(kind, **kw)
    return _CACHE[key]


def foot_positions(m, side: int) -> np.ndarray:
    """``(T, 3, 3)`` ankle, toe, toe end of one side."""
    return m.positions[:, [m.skeleton.index(n) for n in FOOT_JOINTS[side]]]


def runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """``[start, stop)`` of each run of True frames."""
    m = np.concatenate([[False], mask, [False]]).astype(int)
    d = np.diff(m)
    return list(zip(np.nonzero(d == 1)[0], np.nonzero(d == -1)[0]))


# ------------------------------------------------------------------------------------ skeleton


def test_skeleton_proportions():
    sk = humanoid_skeleton(1.75)
    assert sk.num_joints == 24
    for n in ("pelvis", "spine", "chest", "neck", "head", "l_hip", "r_knee", "l_ankle", "r_toe", "l_toe_end",
              "r_shoulder", "l_elbow", "r_wrist", "l_hand"):  # fmt: skip
        sk.index(n)
    rest = sk.rest_positions()
    assert rest[sk.index("head_end"), 2] == pytest.approx(1.75)
    # Winter's table: hip ~0.53 H, knee ~0.285 H, shoulder ~0.818 H, wrist ~0.485 H.
    for name, frac in (("l_hip", 0.53), ("l_knee", 0.285), ("l_shoulder", 0.818), ("l_wrist", 0.485)):
        assert rest[sk.index(name), 2] / 1.75 == pytest.approx(frac, abs=0.01)
    assert sk.end_site[sk.index("l_toe_end")] and sk.end_site[sk.index("r_hand")] and not sk.end_site[0]
    # Left is +y.
    assert rest[sk.index("l_hip"), 1] > 0 > rest[sk.index("r_hip"), 1]
    # Everything scales with the height.
    np.testing.assert_allclose(humanoid_skeleton(1.4).offsets, sk.offsets * 1.4 / 1.75)


# ------------------------------------------------------------------------------------ API


@pytest.mark.parametrize("kind", KINDS)
def test_lengths_fk_and_contacts_shape(kind):
    c = clip(kind, duration=2.5, fps=24.0)
    m = c.motion
    assert m.num_frames == 60 == c.clean.num_frames
    assert m.fps == 24.0
    assert c.contacts.shape == (60, 2) and c.contacts.dtype == bool
    assert c.artifacts == Artifacts()
    pos, _ = forward_kinematics(m.skeleton, m.root_pos, m.rotations)
    np.testing.assert_allclose(pos, m.positions, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(m.rotations, axis=-1), 1.0, atol=1e-12)
    assert np.all(np.isfinite(m.positions))


def test_frame_count_is_duration_times_fps():
    assert clip("walk", duration=3.0, fps=60.0).motion.num_frames == 180
    assert generate("stand", duration=1.0, fps=29.97).motion.num_frames == 30


def test_usage_errors():
    with pytest.raises(UsageError, match="walk, run, jump, stand"):
        generate("dance")
    with pytest.raises(UsageError, match="speed"):
        generate("run", speed=20.0)
    with pytest.raises(UsageError, match="speed"):
        generate("stand", speed=1.0)
    with pytest.raises(UsageError, match="fps"):
        generate("walk", fps=0)
    with pytest.raises(UsageError, match="duration"):
        generate("walk", duration=-1.0)
    with pytest.raises(UsageError, match="height"):
        generate("walk", height=5.0)
    with pytest.raises(UsageError, match="float"):
        Artifacts(float=-0.1)
    with pytest.raises(UsageError, match="jitter"):
        Artifacts(jitter=float("nan"))


def test_determinism():
    art = Artifacts(jitter=0.01, skate=0.2)
    a = generate("walk", duration=2.0, artifacts=art, seed=7)
    b = generate("walk", duration=2.0, artifacts=art, seed=7)
    c = generate("walk", duration=2.0, artifacts=art, seed=8)
    np.testing.assert_array_equal(a.motion.positions, b.motion.positions)
    np.testing.assert_array_equal(a.motion.rotations, b.motion.rotations)
    np.testing.assert_array_equal(a.clean.positions, c.clean.positions)  # the seed only drives noise
    assert np.abs(a.motion.positions - c.motion.positions).max() > 1e-3


# ------------------------------------------------------------------------------------ clean gaits


@pytest.mark.parametrize("kind", KINDS)
def test_stance_feet_do_not_slide_and_rest_at_foot_height(kind):
    c = clip(kind, duration=6.0)
    m = c.clean
    h = m.meta["foot_height"]
    assert h == pytest.approx(0.025)
    assert m.positions[:, :, 2].min() == pytest.approx(h, abs=1e-9)  # nothing below the stance foot height
    for side in (0, 1):
        feet = foot_positions(m, side)
        con = c.contacts[:, side]
        assert con.any()
        both = con[1:] & con[:-1]
        # The toe (ball) and toe tip carry the weight through the whole contact.
        slide = np.linalg.norm(np.diff(feet[:, 1:, :2], axis=0), axis=-1).max(axis=-1)
        assert slide[both].max() < 1e-3 * 1e-6  # exact, well under the 1 mm/frame promise
        np.testing.assert_allclose(feet[con, 1:, 2], h, atol=1e-9)
        # Lowest foot joint is at the same height in every stance.
        low = feet[:, :, 2].min(axis=1)
        np.testing.assert_allclose(low[con], h, atol=1e-9)


@pytest.mark.parametrize("kind", ["walk", "run", "jump"])
def test_swing_feet_clear_the_floor(kind):
    c = clip(kind, duration=6.0)
    m = c.clean
    h = m.meta["foot_height"]
    for side in (0, 1):
        low = foot_positions(m, side)[:, :, 2].min(axis=1)
        swing = ~c.contacts[:, side]
        assert np.all(low[swing] >= h - 1e-9)
        spans = [(a, b) for a, b in runs(swing) if a > 0 and b < len(swing)]  # complete swings only
        assert len(spans) >= 2
        for a, b in spans:
            n = b - a
            mid = low[a + n // 4 : b - n // 4]
            assert mid.min() > h + 0.01, (side, a, b)


def test_walk_has_double_support_run_has_flight():
    walk = clip("walk", duration=6.0)
    assert np.all(walk.contacts.any(axis=1))  # walking: never airborne
    assert (walk.contacts.all(axis=1)).sum() > 10  # double support
    run = clip("run", duration=6.0)
    assert not np.any(run.contacts.all(axis=1))  # running: never double support
    off = ~run.contacts.any(axis=1)
    assert off.sum() > 20
    h = run.clean.meta["foot_height"]
    lows = np.stack([foot_positions(run.clean, s)[:, :, 2].min(axis=1) for s in (0, 1)], axis=1).min(axis=1)
    assert (lows > h + 0.01).sum() >= 10  # frames with both feet clearly in the air


@pytest.mark.parametrize("speed", [0.8, 1.3, 1.8])
def test_walk_speed(speed):
    m = clip("walk", duration=6.0, speed=speed).clean
    x = m.root_pos[:, 0]
    avg = (x[-1] - x[0]) / ((m.num_frames - 1) / m.fps)
    assert avg == pytest.approx(speed, rel=0.10)
    assert np.abs(m.root_pos[:, 1]).max() < 0.05  # straight line, some lateral sway


def test_run_speed_and_default_speeds():
    run = clip("run", duration=6.0).clean
    assert run.meta["speed"] == 3.0
    x = run.root_pos[:, 0]
    assert (x[-1] - x[0]) / ((run.num_frames - 1) / run.fps) == pytest.approx(3.0, rel=0.02)
    assert clip("walk", duration=6.0).clean.meta["speed"] == 1.3


def test_run_flight_is_ballistic():
    c = generate("run", duration=2.0, fps=240.0)
    z = c.clean.root_pos[:, 2]
    off = ~c.contacts.any(axis=1)
    inner = off[1:-1] & off[:-2] & off[2:]
    acc = np.diff(z, 2) * c.clean.fps**2
    assert inner.sum() > 30
    np.testing.assert_allclose(acc[inner], -GRAVITY, rtol=1e-6)
    assert np.all(acc[c.contacts.any(axis=1)[1:-1]] > -GRAVITY - 1e-6)  # stance pushes up


def test_jump_flight_follows_gravity():
    c = clip("jump", duration=3.0, fps=30.0)
    m = c.clean
    off = ~c.contacts.any(axis=1)
    assert off.sum() >= 12  # ~0.49 s flight
    inner = off[1:-1] & off[:-2] & off[2:]
    acc = np.diff(m.root_pos[:, 2], 2) * m.fps**2
    assert inner.sum() >= 10
    np.testing.assert_allclose(acc[inner], -GRAVITY, rtol=0.02)
    # Flight apex: 30 cm above the take-off height.
    (a, b), = runs(off)
    rise = m.root_pos[a:b, 2].max() - m.root_pos[a - 1, 2]
    assert 0.25 < rise <= 0.30 + 1e-9
    # The pose is frozen in mid-flight, so the centre of mass is exactly ballistic there too.
    com = center_of_mass(m)
    acc_com = np.diff(com[:, 2], 2) * m.fps**2
    mid = np.zeros_like(inner)
    mid[a + 2 : b - 4] = True
    np.testing.assert_allclose(acc_com[mid], -GRAVITY, rtol=1e-6)
    # No horizontal motion in flight.
    assert np.ptp(m.root_pos[a:b, 0]) < 1e-9
    # Crouch before and after: pelvis well below its standing height.
    z = m.root_pos[:, 2]
    assert z[:a].min() < z[0] - 0.15 and z[b:].min() < z[0] - 0.1


def test_stand_is_still_and_upright():
    c = clip("stand", duration=6.0)
    m = c.clean
    assert c.contacts.all()
    assert np.ptp(m.root_pos[:, 0]) < 0.03 and np.ptp(m.root_pos[:, 1]) < 0.03
    knee = np.degrees(quat_angle(m.rotations[:, m.skeleton.index("l_knee")]))
    assert knee.max() < 20.0


def test_joint_angles_are_human():
    """Knee and arm ranges of a normal gait, arms swinging opposite to the legs."""
    for kind, knee_lo, knee_hi in (("walk", (3, 12), (55, 80)), ("run", (5, 30), (85, 125))):
        m = clip(kind, duration=6.0).clean
        sk = m.skeleton
        knee = np.degrees(quat_angle(m.rotations[:, sk.index("l_knee")]))
        assert knee_lo[0] < knee.min() < knee_lo[1], (kind, knee.min())
        assert knee_hi[0] < knee.max() < knee_hi[1], (kind, knee.max())
        p = m.positions
        foot = p[:, sk.index("l_ankle"), 0] - p[:, sk.index("l_hip"), 0]
        arm = p[:, sk.index("l_elbow"), 0] - p[:, sk.index("l_shoulder"), 0]
        assert np.corrcoef(foot, arm)[0, 1] < -0.8
        # The pelvis bobs a few centimetres.
        assert 0.02 < np.ptp(m.root_pos[:, 2]) < 0.09


def test_height_scaling_is_dynamically_similar():
    """Lengths scale with the height, times with its square root: positions map exactly."""
    a = generate("run", duration=2.0, fps=30.0)
    k = 1.4 / 1.75
    b = generate("run", duration=2.0 * np.sqrt(k), fps=30.0 / np.sqrt(k), height=1.4)
    assert b.clean.meta["speed"] == pytest.approx(3.0 * np.sqrt(k))
    np.testing.assert_allclose(b.clean.positions, a.clean.positions * k, atol=1e-6)
    np.testing.assert_array_equal(a.contacts, b.contacts)


# ------------------------------------------------------------------------------------ artifacts


@pytest.mark.parametrize("kind", ["walk", "stand"])
def test_float_and_penetrate_shift_the_body(kind):
    clean = clip(kind, duration=3.0).clean
    up = generate(kind, duration=3.0, artifacts=Artifacts(float=0.1)).motion
    down = generate(kind, duration=3.0, artifacts=Artifacts(penetrate=0.04)).motion
    low = clean.positions[:, :, 2].min(axis=1)
    np.testing.assert_allclose(up.positions[:, :, 2].min(axis=1), low + 0.1, atol=1e-12)
    np.testing.assert_allclose(down.positions[:, :, 2].min(axis=1), low - 0.04, atol=1e-12)
    np.testing.assert_allclose(up.positions[..., :2], clean.positions[..., :2], atol=1e-12)


@pytest.mark.parametrize("kind", ["walk", "run", "stand"])
def test_skate_slides_stance_feet(kind):
    c = generate(kind, duration=3.0, artifacts=Artifacts(skate=0.5))
    assert c.artifacts.skate == 0.5
    m = c.motion
    for side in (0, 1):
        toe = foot_positions(m, side)[:, 1]
        con = c.contacts[:, side]
        both = con[1:] & con[:-1]
        speed = np.linalg.norm(np.diff(toe[:, :2], axis=0), axis=1) * m.fps
        np.testing.assert_allclose(speed[both], 0.5, rtol=1e-9)
    np.testing.assert_array_equal(c.contacts, clip(kind, duration=3.0).contacts)  # ground truth unchanged


def test_jitter_magnitude_and_consistency():
    c = generate("walk", duration=4.0, artifacts=Artifacts(jitter=0.01), seed=3)
    d = c.motion.positions - c.clean.positions
    per_joint = np.sqrt((d**2).mean(axis=(0, 2)))  # per-axis std of each joint's noise
    assert np.all((per_joint > 0.007) & (per_joint < 0.013)), per_joint
    assert abs(d.mean()) < 1e-3
    sk = c.motion.skeleton
    # Still an FK pose on the same skeleton: bone lengths kept exactly.
    p = c.motion.positions
    bones = np.linalg.norm(p[:, 1:] - p[:, sk.parents[1:]], axis=-1)
    np.testing.assert_allclose(bones, np.broadcast_to(np.linalg.norm(sk.offsets[1:], axis=-1), bones.shape), atol=1e-12)
    # Noise is independent frame to frame: the jittered clip's accelerations are far larger.
    acc = np.abs(np.diff(p, 2, axis=0)).mean() * c.motion.fps**2
    acc_clean = np.abs(np.diff(c.clean.positions, 2, axis=0)).mean() * c.motion.fps**2
    assert acc > 3 * acc_clean


def test_combined_artifacts_and_meta():
    art = Artifacts(skate=0.3, float=0.05, jitter=0.002)
    c = generate("run", duration=2.0, artifacts=art, seed=1)
    assert c.artifacts is art
    assert c.motion.meta["artifacts"] == {"skate": 0.3, "float": 0.05, "penetrate": 0.0, "jitter": 0.002}
    assert "artifacts" not in c.clean.meta
    lift = c.motion.positions[:, :, 2].mean() - c.clean.positions[:, :, 2].mean()
    assert lift == pytest.approx(0.05, abs=0.002)
