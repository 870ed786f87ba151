"""physproj.plots: filmstrip / video / HTML diffs of a motion before and after projection.

Renders are small (a few panels of 120x160 px, 20-frame clips of 160x96 px) so the whole file stays
fast on two shared cores; what they check does not depend on size: which colours cover how much of
the 3D panels, frame counts and rates of the animations, self-containment of the HTML.
"""

from __future__ import annotations

import base64
import colorsys
import re

import imageio.v3 as iio
import mujoco
import numpy as np
import pytest

from physproj.errors import OutputError, UsageError
from physproj.motion import Motion, Skeleton
from physproj.plots import EXTENSIONS, diff, diff_batch, foot_groups, frame_plots, gif_delays, prepare, summarize
from physproj.plots.filmstrip import HEADER_HEIGHT, keyframe_indices
from physproj.plots.scene import detect_contacts, resample_linear
from physproj.plots.style import AFTER, BEFORE, CONTACT, PENETRATION

PANEL = (120, 160)
VIDEO = (160, 96)

# --------------------------------------------------------------------------- test motions

NAMES = ("pelvis", "spine", "head", "L_hip", "L_knee", "L_ankle", "L_toe",
         "R_hip", "R_knee", "R_ankle", "R_toe", "L_shoulder", "L_hand", "R_shoulder", "R_hand")  # fmt: skip
PARENTS = (-1, 0, 1, 0, 3, 4, 5, 0, 7, 8, 9, 1, 11, 1, 13)
ANKLE_H, TOE_H, STRIDE, PERIOD = 0.08, 0.02, 1.2, 1.0


def _foot_x(t: np.ndarray, phase: float) -> tuple[np.ndarray, np.ndarray]:
    """Foot x and lift: stance (fixed on the floor) for the first half of each cycle, then a swing."""
    u = t / PERIOD + phase
    k, frac = np.floor(u), u - np.floor(u)
    swing = np.clip((frac - 0.5) / 0.5, 0.0, 1.0)
    x = (k + 0.25 - phase) * STRIDE + STRIDE * (1 - np.cos(np.pi * swing)) / 2
    return x, 0.1 * np.sin(np.pi * swing)


def walker(T: int = 30, fps: float = 30.0, dz: float = 0.0, dy: float = 0.0) -> Motion:
    """A 15-joint figure walking along +x at 1.2 m/s with planted stance feet; ``dz`` sinks /
    lifts the whole body (negative: feet below the floor), ``dy`` moves it sideways."""
    t = np.arange(T) / fps
    P = np.zeros((T, 15, 3))
    root = np.stack([STRIDE / PERIOD * t, np.full(T, dy), np.full(T, 0.95 + dz)], 1)
    P[:, 0], P[:, 1], P[:, 2] = root, root + [0, 0, 0.3], root + [0, 0, 0.7]
    for hip, y, phase in ((3, 0.1, 0.0), (7, -0.1, 0.5)):
        fx, lift = _foot_x(t, phase)
        P[:, hip] = root + [0, y, -0.05]
        ankle = np.stack([fx, np.full(T, y + dy), ANKLE_H + lift + dz], 1)
        P[:, hip + 2] = ankle
        P[:, hip + 1] = (P[:, hip] + ankle) / 2 + [0.08, 0, 0]
        P[:, hip + 3] = ankle + [0.15, 0, TOE_H - ANKLE_H]
    for j, y in ((11, 0.2), (13, -0.2)):
        P[:, j], P[:, j + 1] = root + [0, y, 0.55], root + [0, y, 0.05]
    rest = P[0] - [0, dy, dz]  # rest pose standing on the floor
    off = np.array([rest[j] - (rest[p] if p >= 0 else 0) for j, p in enumerate(PARENTS)])
    off[0] = rest[0]
    return Motion.from_positions(Skeleton(NAMES, np.array(PARENTS), off), fps, P, meta={"name": "walker"})


def stance_truth(T: int, fps: float) -> np.ndarray:
    """``(T, 2)`` the walker's stance phases (left, right)."""
    t = np.arange(T) / fps
    return np.stack([((t / PERIOD + ph) % 1.0) < 0.5 for ph in (0.0, 0.5)], axis=1)


def _hsv(img: np.ndarray) -> np.ndarray:
    f = img.reshape(-1, 3) / 255.0
    return np.array([colorsys.rgb_to_hsv(*p) for p in f]).reshape(img.shape)


def colour_share(img: np.ndarray, rgb: tuple[int, int, int], hue_tol: float = 12.0) -> float:
    """Fraction of pixels with ``rgb``'s hue (shaded versions included: any brightness), saturated."""
    hsv = _hsv(img[::2, ::2])  # every other pixel: plenty for shares, 4x faster
    h0 = colorsys.rgb_to_hsv(*(np.array(rgb) / 255.0))[0] * 360
    dh = np.abs((hsv[..., 0] * 360 - h0 + 180) % 360 - 180)
    return float(np.mean((dh < hue_tol) & (hsv[..., 1] > 0.45) & (hsv[..., 2] > 0.2)))


# --------------------------------------------------------------------------- PNG filmstrip


def test_png_filmstrip_shows_both_motions_contacts_and_penetration(tmp_path):
    before = walker(dz=-0.08)  # sunk 8 cm: feet below the floor
    after = walker(dy=0.35)  # on the floor, moved aside so neither hides the other
    out = tmp_path / "diff.png"
    assert diff(before, after, out, keyframes=3, panel_size=PANEL) == [out]
    img = iio.imread(out)
    assert img.shape == (HEADER_HEIGHT + PANEL[1], 3 * PANEL[0] + 2 * 4, 3)
    panels = img[HEADER_HEIGHT:]  # the 3D panels only: the legend strip is above them
    assert colour_share(panels, BEFORE) > 0.002
    assert colour_share(panels, AFTER) > 0.002
    assert colour_share(panels, PENETRATION, hue_tol=15) > 0.0005
    assert colour_share(panels, CONTACT) > 0.0005
    # each panel on its own shows both figures (the camera follows them)
    for k in range(3):
        p = panels[:, k * (PANEL[0] + 4) : k * (PANEL[0] + 4) + PANEL[0]]
        assert colour_share(p, BEFORE) > 0.002 and colour_share(p, AFTER) > 0.002
    assert sorted(x.name for x in tmp_path.iterdir()) == ["diff.png"]  # no temp file left


def test_no_penetration_colour_when_both_stay_above_the_floor(tmp_path):
    # toe joints 2 cm above the floor: their marker spheres dip below it, but the skeleton does not
    out = tmp_path / "clean.png"
    diff(walker(), walker(dy=0.35), out, keyframes=2, panel_size=PANEL)
    panels = iio.imread(out)[HEADER_HEIGHT:]
    assert colour_share(panels, PENETRATION, hue_tol=15) < 1e-4


def test_side_layout_separates_identical_motions(tmp_path):
    m = walker()
    out = tmp_path / "side.png"
    diff(m, m, out, keyframes=1, panel_size=(200, 160), layout="side")
    panels = iio.imread(out)[HEADER_HEIGHT:]
    # identical motions overlaid would hide before under after; side by side both show
    assert colour_share(panels, BEFORE) > 0.002 and colour_share(panels, AFTER) > 0.002


def test_humanoid_geoms_are_drawn_and_lowest_point_is_exact(tmp_path):
    xml = """<mujoco><worldbody><geom type="plane" size="5 5 .1"/>
      <body name="pelvis" pos="0 0 0.95"><freejoint/>
        <geom type="capsule" fromto="0 0 0 0 0 0.5" size="0.08"/><geom type="sphere" pos="0 0 .68" size=".1"/>
        <body name="left_thigh" pos="0 .1 0"><joint type="hinge" axis="0 1 0"/>
          <geom name="l_knee:bone:l_ankle" type="capsule" fromto="0 0 0 0 0 -.45" size=".05"/>
          <body name="left_foot" pos="0 0 -.9"><geom type="box" pos=".05 0 0" size=".1 .04 .025"/></body></body>
        <body name="right_thigh" pos="0 -.1 0"><joint type="hinge" axis="0 1 0"/>
          <geom type="cylinder" fromto="0 0 0 0 0 -.45" size=".05"/>
          <body name="right_foot" pos="0 0 -.9"><geom type="box" pos=".05 0 0" size=".1 .04 .025"/></body></body>
      </body></worldbody></mujoco>"""

    class Hum:
        model = mujoco.MjModel.from_xml_string(xml)

    T, fps = 20, 30.0
    t = np.arange(T) / fps
    q = np.zeros((T, 9))
    q[:, 0], q[:, 2], q[:, 3] = 1.2 * t, 0.95, 1.0
    q[:, 7], q[:, 8] = 0.4 * np.sin(2 * np.pi * t), -0.4 * np.sin(2 * np.pi * t)
    qb = q.copy()
    qb[:, 2] -= 0.06  # before sinks 6 cm
    qa = q.copy()
    qa[:, 1] += 0.4
    before, after = walker(T, fps), walker(T, fps)
    scene = prepare(before, after, humanoid=Hum(), before_qpos=qb, after_qpos=qa)
    # standing straight at t=0: foot box bottoms at 0.95 - 0.9 - 0.025 = 0.025
    assert scene.after.lowest[0] == pytest.approx(0.025, abs=1e-9)
    assert scene.before.lowest[0] == pytest.approx(0.025 - 0.06, abs=1e-9)
    # with the legs swung the box corner is lowest: exact against its 8 vertices
    hum = scene.humanoid
    for k in (5, 12):
        pts, _ = hum.pose(scene.after.geom_xpos[k], scene.after.geom_xmat[k])
        assert scene.after.lowest[k] == pytest.approx(pts[:, 2].min(), abs=1e-9)
    # feet by body name: the thigh geom named "...ankle" is not a foot
    assert hum.foot_side.count("left") == 1 and hum.foot_side.count("right") == 1
    out = tmp_path / "hum.png"
    diff(before, after, out, humanoid=Hum(), before_qpos=qb, after_qpos=qa, keyframes=2, panel_size=PANEL)
    panels = iio.imread(out)[HEADER_HEIGHT:]
    assert colour_share(panels, BEFORE) > 0.002 and colour_share(panels, AFTER) > 0.002
    assert colour_share(panels, PENETRATION, hue_tol=15) > 0.0002  # before's sunk feet


# --------------------------------------------------------------------------- animations


@pytest.mark.parametrize("ext", [".mp4", ".gif"])
def test_animation_has_one_frame_per_clip_frame(tmp_path, ext):
    before = walker(20, 24.0, dz=-0.05)
    after = walker(15, 18.0, dy=0.3)  # another rate and length: resampled onto before's frames
    out = tmp_path / f"anim{ext}"
    assert diff(before, after, out, video_size=VIDEO) == [out]
    frames = iio.imread(out, index=None)
    assert frames.shape[0] == before.num_frames
    assert frames.shape[1:3] == (VIDEO[1], VIDEO[0])
    assert colour_share(frames[10], BEFORE) > 0.002 and colour_share(frames[10], AFTER) > 0.002
    if ext == ".mp4":
        assert iio.immeta(out, plugin="FFMPEG")["fps"] == pytest.approx(24.0)
    else:
        from PIL import Image, ImageSequence

        with Image.open(out) as im:
            delays = [f.info["duration"] for f in ImageSequence.Iterator(im)]
        assert delays == (10 * gif_delays(20, 24.0)).tolist()
    assert sorted(x.name for x in tmp_path.iterdir()) == [out.name]


def test_gif_delays_keep_the_clip_duration():
    d = gif_delays(90, 30.0)  # 3.33 cs per frame: 3, 3, 4, ...
    assert set(d.tolist()) == {3, 4} and d.sum() == 300
    assert gif_delays(7, 20.0).tolist() == [5] * 7
    assert gif_delays(5, 120.0).tolist() == [2] * 5  # browsers play < 2 cs as 10 cs: cap at 50 fps
    d = gif_delays(1000, 29.97)
    assert abs(d.sum() - 100 * 1000 / 29.97) <= 0.5


# --------------------------------------------------------------------------- HTML


def test_html_report_is_self_contained(tmp_path):
    before, after = walker(30, 30.0, dz=-0.05), walker(30, 30.0, dy=0.2)
    out = tmp_path / "report.html"
    force = np.linspace(0, 300, 30)
    diff(before, after, out, keyframes=2, panel_size=PANEL, root_force_before=force, root_force_after=force / 10)
    text = out.read_text(encoding="utf-8")
    assert text.startswith("<!DOCTYPE html>")
    assert not re.search(r"""(src|href)\s*=\s*["']?(https?:|//|file:)""", text, re.I)
    assert "<script" not in text.lower() and "<link" not in text.lower()
    images = re.findall(r'src="data:image/png;base64,([A-Za-z0-9+/=]+)"', text)
    assert len(images) == 2  # filmstrip and per-frame plots
    for b64 in images:
        png = base64.b64decode(b64)
        assert png[:8] == b"\x89PNG\r\n\x1a\n"
        assert iio.imread(png).ndim == 3
    # the table reports before's 5 cm penetration (joint-based lowest point: toe at 2 cm - 5 cm)
    assert "deepest point below the floor (cm)</td><td>3.0</td><td>0.0</td>" in text


def test_frame_plots_panels_follow_inputs():
    before, after = walker(30), walker(30, dz=0.1)
    scene = prepare(before, after)
    n_feet = len(scene.before.feet)
    assert n_feet == 2
    fig = frame_plots(scene)
    assert len(fig.axes) == 2 * n_feet + 4  # foot height+speed per foot, lowest, deviation, path, per joint
    scene_f = prepare(before, after, root_force_after=np.ones(30))
    assert len(frame_plots(scene_f).axes) == 2 * n_feet + 5


def test_diff_batch_writes_reports_and_index(tmp_path):
    a, b = walker(12), walker(12, dz=0.05)
    pairs = [("walk one", a, b), (a, b, {"contacts_after": stance_truth(12, 30.0)})]
    paths = diff_batch(pairs, tmp_path / "reports", keyframes=1, panel_size=(80, 100))
    names = [p.name for p in paths]
    assert names == ["walk_one.html", "walker.html", "index.html"]
    index = (tmp_path / "reports" / "index.html").read_text()
    assert 'href="walk_one.html"' in index and 'href="walker.html"' in index
    for p in paths[:2]:
        assert "data:image/png;base64," in p.read_text()
    with pytest.raises(UsageError, match="unknown option"):
        diff_batch([(a, b)], tmp_path / "r2", colour="red")
    assert not (tmp_path / "r2").exists()


# --------------------------------------------------------------------------- errors and atomicity


def test_unknown_extension_lists_valid_ones(tmp_path):
    m = walker(5)
    with pytest.raises(UsageError) as e:
        diff(m, m, tmp_path / "x.jpg")
    for ext in EXTENSIONS:
        assert ext in str(e.value)
    with pytest.raises(UsageError, match="no extension"):
        diff(m, m, tmp_path / "noext")
    with pytest.raises(UsageError, match="overlay"):
        diff(m, m, tmp_path / "x.png", layout="diagonal")
    assert list(tmp_path.iterdir()) == []


def test_missing_output_folder_is_an_output_error(tmp_path):
    m = walker(5)
    with pytest.raises(OutputError):
        diff(m, m, tmp_path / "missing" / "x.png", keyframes=1, panel_size=(40, 40))
    with pytest.raises(OutputError):
        diff(m, m, tmp_path / "missing" / "x.mp4", video_size=(32, 32))


def test_bad_contacts_and_qpos_are_usage_errors():
    m = walker(10)
    with pytest.raises(UsageError, match="left, right"):
        prepare(m, m, contacts_before=np.zeros((10, 3), bool))
    with pytest.raises(UsageError, match="frames"):
        prepare(m, m, contacts_before=np.zeros((7, 2), bool))
    with pytest.raises(UsageError, match="humanoid"):
        prepare(m, m, before_qpos=np.zeros((10, 9)))


# --------------------------------------------------------------------------- timeline and numbers


def test_after_is_resampled_linearly_onto_before_timeline():
    # constant-velocity motion: linear interpolation is exact; past after's end its last frame holds
    before = walker(30, 30.0)
    T_a, fps_a = 14, 20.0
    sk = before.skeleton
    v = np.array([0.7, -0.2, 0.1])
    pos_a = sk.rest_positions()[None] + (np.arange(T_a) / fps_a)[:, None, None] * v
    after = Motion.from_positions(sk, fps_a, pos_a)
    scene = prepare(before, after)
    t = scene.times
    expect = sk.rest_positions()[None] + np.minimum(t, (T_a - 1) / fps_a)[:, None, None] * v
    np.testing.assert_allclose(scene.after.positions, expect, atol=1e-12)
    np.testing.assert_allclose(resample_linear(pos_a, fps_a, [0.025])[0], (pos_a[0] + pos_a[1]) / 2, atol=1e-12)


def test_summary_deviation_and_penetration_are_exact():
    before = walker(30)
    after = Motion.from_positions(before.skeleton, before.fps, before.positions + [0.03, 0.0, -0.04])
    s = summarize(prepare(before, after))
    assert s.mpjpe == pytest.approx(0.05, abs=1e-12)  # |(0.03, 0, -0.04)|
    assert s.max_deviation == pytest.approx(0.05, abs=1e-12)
    assert s.root_deviation == pytest.approx(0.05, abs=1e-12)
    assert s.before.max_penetration == 0.0
    assert s.after.max_penetration == pytest.approx(0.04 - TOE_H, abs=1e-12)
    assert s.frames_after == 30


def test_contact_detection_matches_stance_phases():
    T, fps = 60, 30.0
    m = walker(T, fps)
    feet = foot_groups(m.skeleton)
    assert [(g.name, g.joints) for g in feet] == [("left", (5, 6)), ("right", (9, 10))]
    detected = detect_contacts(m, feet)
    truth = stance_truth(T, fps)
    # planted feet are in contact; mid-swing (foot lifted > 5 cm, moving fast) is not
    assert detected[truth].all()
    t = np.arange(T) / fps
    for g, ph in enumerate((0.0, 0.5)):
        frac = (t / PERIOD + ph) % 1.0
        mid_swing = (frac > 0.6) & (frac < 0.9)
        assert not detected[mid_swing, g].any()


def test_contact_detection_on_procedural_clips():
    procedural = pytest.importorskip("physproj.procedural")
    for kind, need in (("walk", 0.9), ("run", 0.9), ("stand", 1.0)):
        clip = procedural.generate(kind, duration=2.0, fps=30.0)
        feet = foot_groups(clip.motion.skeleton)
        assert [g.name for g in feet] == ["left", "right"]
        agree = (detect_contacts(clip.motion, feet) == clip.contacts).mean()
        assert agree >= need, (kind, agree)


def test_keyframes_are_even_and_include_both_ends():
    assert keyframe_indices(300, 30.0).tolist() == [0, 43, 85, 128, 171, 214, 256, 299]
    assert keyframe_indices(10, 30.0, 3).tolist() == [0, 4, 9]
    assert keyframe_indices(2, 30.0, 5).tolist() == [0, 1]
    with pytest.raises(UsageError):
        keyframe_indices(10, 30.0, [0, 10])
