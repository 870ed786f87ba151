"""Kinematic pre-correction of references (physproj.preprocess): floor, stance floor, spliced rest poses."""

import numpy as np
import pytest

from physproj.metrics.geometry import kinematics, lowest_points
from physproj.preprocess import GLITCH_SPEED, ground_reference, leading_glitch_frames
from physproj.procedural import generate


def _foot_heights(model, q, feet):
    kin = kinematics(model, q)
    return np.stack([lowest_points(model, kin, list(g))[1][..., 2].min(axis=1) for g in feet], axis=1)  # (T, 2)


def test_a_floating_clip_is_put_back_on_the_floor(retargeted_walk):
    model, motion, q, feet = retargeted_walk
    up = q.copy()
    up[:, 2] += 0.04
    g = ground_reference(model, up, motion.fps, feet)
    h0 = _foot_heights(model, q, feet).min(axis=1)
    h1 = _foot_heights(model, g.qpos, feet).min(axis=1)
    # the lowest foot per frame returns to where it was (the procedural clip is grounded)
    assert np.abs(h1 - h0).max() < 5e-3
    assert np.all(g.floor > 0.03)


def test_stance_floor_lands_feet_that_float_in_some_stances(retargeted_walk):
    """Generated clips float in some stances and not others (MDM): raise the body 3 cm while the
    right foot is the lowest, and only the stance floor puts that foot back down."""
    model, motion, q, feet = retargeted_walk
    h = _foot_heights(model, q, feet)
    right_low = h[:, 1] < h[:, 0] - 0.01
    assert right_low.sum() > 10 and (~right_low).sum() > 10
    bad = q.copy()
    bad[right_low, 2] += 0.03
    # (fix_hover off: 3 cm is also a hover, which it would put down on its own)
    plain = ground_reference(model, bad, motion.fps, feet, fix_skate=False, fix_hover=False)
    fixed = ground_reference(model, bad, motion.fps, feet, fix_skate=False, stance_floor=True, fix_hover=False)
    hp = _foot_heights(model, plain.qpos, feet).min(axis=1)
    hf = _foot_heights(model, fixed.qpos, feet).min(axis=1)
    mid = right_low.copy()
    mid[:5] = mid[-5:] = False  # away from the clip ends (smoothing)
    assert np.median(hp[mid]) > 0.02  # the rolling floor leaves those stances floating
    assert np.median(hf[mid]) < 0.01
    assert hf.min() > -1e-9  # and nothing is pushed below the floor


def test_a_spliced_rest_pose_is_counted_and_normal_motion_is_not(retargeted_walk):
    _, motion, _, _ = retargeted_walk
    p = motion.positions.copy()
    assert leading_glitch_frames(p, motion.fps) == 0
    t_pose = p[:1].copy()
    t_pose[..., 0] += 1.2  # a pose 1.2 m away: 36 m/s at 30 fps
    spliced = np.concatenate([t_pose, t_pose, p], axis=0)
    assert 1.2 * motion.fps > GLITCH_SPEED
    assert leading_glitch_frames(spliced, motion.fps) == 2


# ----------------------------------------------------------------------------- pointed feet
DATA = __import__("pathlib").Path(__file__).resolve().parents[1].parent / "shared" / "data"


class _Frames:
    def __init__(self, geom_xmat):
        self.geom_xmat = geom_xmat


def _tilted(deg: float) -> np.ndarray:
    a = np.radians(deg)
    return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])  # about y


def test_a_pointed_foot_does_not_define_the_floor_while_the_other_stands_flat():
    from physproj.preprocess import _support_heights

    geoms = np.array([3, 5, 7])  # 3: left foot, 5: right foot, 7: a hand
    xmat = np.zeros((3, 10, 3, 3))
    low = np.array([[-0.10, 0.00, 0.50], [-0.10, 0.20, 0.50], [0.02, 0.01, -0.01]])
    xmat[0, [3, 5, 7]] = [_tilted(60), _tilted(5), np.eye(3)]  # left pointed, right flat
    xmat[1, [3, 5, 7]] = [_tilted(60), _tilted(40), np.eye(3)]  # both feet tilted: keep all
    xmat[2, [3, 5, 7]] = [_tilted(60), np.eye(3), np.eye(3)]  # the hand is lowest: it counts
    h = _support_heights(_Frames(xmat), geoms, low, [(3,), (5,)], 30.0)
    np.testing.assert_allclose(h, [0.00, -0.10, -0.01])
    # without the rule (90 degrees) the pointed toe is the floor
    np.testing.assert_allclose(_support_heights(_Frames(xmat), geoms, low, [(3,), (5,)], 90.0), [-0.10, -0.10, -0.01])


def test_deepmimic_stealthy_walk_is_not_lifted_by_its_pointed_foot():
    """DeepMimic's character has shorter feet than the humanoid built for it: in the stealthy walk
    the pointed back foot's toe sinks 10-12 cm into the floor while the front foot stands flat on
    it. That toe used to be taken as the floor and lifted the clip 11.6 cm (both feet floated)."""
    f = DATA / "deepmimic" / "humanoid3d_stealthy_walk.txt"
    if not f.is_file():
        pytest.skip(f"{f} not found: shared data absent")
    from physproj.io import load
    from physproj.projection import prepare_reference

    hum, motion, ref_qpos, held, g = prepare_reference(load(f)[0])
    lift = g.qpos[:, 2] - ref_qpos[:, 2]
    assert lift[:15].max() < 0.03  # was 0.10-0.116
    feet = [tuple(hum.foot_geoms[s]) for s in ("left", "right")]
    h = _foot_heights(hum.model, g.qpos, feet)
    assert np.all(h[:15].min(axis=1) < 0.01)  # a foot on the floor in the first half second


# ----------------------------------------------------------------------------- low-pass
def test_smooth_qpos_is_a_gaussian_with_its_half_power_point_at_the_cutoff(retargeted_walk):
    from physproj.preprocess import smooth_qpos

    model, motion, q, feet = retargeted_walk
    fps, fc = 120.0, 8.0
    t = np.arange(1200) / fps
    adr = 0  # the root's x position
    qq = np.repeat(q[:1], len(t), axis=0)
    for f, gain in ((1.0, None), (fc, 1 / np.sqrt(2))):
        qq[:, adr] = 0.2 * np.sin(2 * np.pi * f * t)
        out = smooth_qpos(model, qq, fps, fc)[240:-240, adr]  # whole periods (6 s)
        amp = np.sqrt(2) * out.std()
        expect = 0.2 * np.exp(-((2 * np.pi * f) ** 2) * (np.log(2) / (2 * np.pi * fc) ** 2) / 2)
        assert abs(amp - expect) < 2e-3
        if gain is not None:
            assert abs(amp / 0.2 - gain) < 0.01


def test_smooth_qpos_keeps_unit_quaternions_and_ignores_sign_flips(retargeted_walk):
    from physproj.preprocess import smooth_qpos
    from physproj.trackers.reference import quaternion_blocks

    model, motion, q, feet = retargeted_walk
    rng = np.random.default_rng(0)
    noisy = q + rng.normal(0, 0.01, q.shape)
    flipped = noisy.copy()
    for adr in quaternion_blocks(model):
        flipped[1::2, adr : adr + 4] *= -1
    a = smooth_qpos(model, noisy, motion.fps, 4.0)
    b = smooth_qpos(model, flipped, motion.fps, 4.0)
    for adr in quaternion_blocks(model):
        np.testing.assert_allclose(np.linalg.norm(a[:, adr : adr + 4], axis=1), 1.0, atol=1e-12)
        dots = np.abs(np.einsum("ti,ti->t", a[:, adr : adr + 4], b[:, adr : adr + 4]))
        np.testing.assert_allclose(dots, 1.0, atol=1e-9)
    # white noise through the Gaussian (sigma ~1 frame here): std x (2 sqrt(pi) sigma)^-1/2 ~ 0.53
    resid = (a - smooth_qpos(model, q, motion.fps, 4.0))[:, 7:]
    assert 0.4 * 0.01 < resid[5:-5].std() < 0.65 * 0.01
    np.testing.assert_array_equal(smooth_qpos(model, noisy, motion.fps, 0.0), noisy)


def test_smooth_hz_is_validated():
    from physproj.errors import UsageError
    from physproj.projection import project

    clip = generate("stand", duration=0.5, fps=30)
    for bad in (-1.0, float("nan"), "fast"):
        with pytest.raises(UsageError, match="smooth_hz"):
            project(clip.motion, method="pd", smooth_hz=bad, metrics=False)


def test_hover_drop_tells_a_hover_from_a_flight():
    """The formula: an airborne stretch whose CoM parabola bends with less than half of g is a
    hover and is dropped by the lowest point's height; free fall (exactly -g/2 curvature) and
    stretches shorter than ``min_s`` are left alone."""
    from physproj.preprocess import hover_drop

    fps = 30.0
    t = np.arange(30) / fps  # 1 s
    # a 0.5 s flight: lowest point and CoM follow the same parabola
    flight = np.zeros(30)
    tt = t[8:23] - t[8]
    flight[8:23] = 0.035 + 2.45 * tt - 4.905 * tt**2
    assert flight[8:23].min() > 0.03
    assert not hover_drop(flight, 0.9 + flight, fps).any()
    # a 0.5 s float 10 cm up, level: dropped by exactly the lowest point's height there
    hover = np.zeros(30)
    hover[8:23] = 0.1
    d = hover_drop(hover, 0.9 + hover, fps)
    assert np.array_equal(d, hover)
    # curvature of 0.4 g (a slow rise and fall) is still a hover; 0.6 g is not
    for k, dropped in ((0.4, True), (0.6, False)):
        slow = np.zeros(30)
        slow[8:23] = 0.04 + 0.5 * 9.81 * k * tt * (tt[-1] - tt)
        assert hover_drop(slow, 0.9 + slow, fps).any() == dropped
    # 0.17 s (5 frames) of hover is below min_s = 0.2 s
    short = np.zeros(30)
    short[10:15] = 0.1
    assert not hover_drop(short, 0.9 + short, fps).any()


def test_a_clip_that_hovers_for_half_a_second_stands_on_the_floor(retargeted_walk):
    """Generated motion lifts the whole body for a while (a diffusion sample floated 0.7 s at
    1 m CoM height): ground_reference lowers those frames onto the floor and leaves the rest."""
    model, motion, q, feet = retargeted_walk
    bad = q.copy()
    lift = np.zeros(q.shape[0])
    lift[30:50] = 0.12  # 0.67 s, 12 cm up
    bad[:, 2] += lift
    off = ground_reference(model, bad, motion.fps, feet, fix_skate=False, fix_hover=False)
    on = ground_reference(model, bad, motion.fps, feet, fix_skate=False)
    h_off = _foot_heights(model, off.qpos, feet).min(axis=1)
    h_on = _foot_heights(model, on.qpos, feet).min(axis=1)
    h0 = _foot_heights(model, q, feet).min(axis=1)
    assert h_off[34:46].min() > 0.1  # the rolling floor leaves the hover in place
    assert np.abs(h_on[34:46] - h0[34:46]).max() < 0.01  # the lowest foot is back where it was
    assert h_on.min() > -1e-9  # nothing below the floor
    assert np.abs(h_on[:20] - h0[:20]).max() < 1e-3 and np.abs(h_on[60:] - h0[60:]).max() < 1e-3
