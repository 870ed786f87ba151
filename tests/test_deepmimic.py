"""DeepMimic motion files and the humanoid3d character."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from physproj.errors import InputError, UsageError
from physproj.io import deepmimic as dm
from physproj.io.common import ReadOptions, WriteOptions
from physproj.io.humanoid3d import humanoid3d, load_character, parse_character
from physproj.motion import Motion, Skeleton
from physproj.rotations import Y_UP_TO_Z_UP, quat_angle, quat_conj, quat_mul

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "deepmimic"
CHAR_FILE = DATA / "character_humanoid3d.txt"


def clips() -> list[Path]:
    if not DATA.is_dir():
        pytest.skip(f"{DATA} not found: shared data absent")
    return sorted(DATA.glob("*humanoid3d_*.txt"))


def clip(name: str) -> Path:
    p = DATA / f"{name}.txt"
    if not p.is_file():
        pytest.skip(f"{p} not found: shared data absent")
    return p


def read(path: Path, **kw) -> Motion:
    (m,) = dm.read(path, ReadOptions(**kw))
    return m


def rot_dist(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Rotation angle (rad) between quaternion arrays."""
    return quat_angle(quat_mul(quat_conj(a), b))


# ------------------------------------------------------------------ independent reference FK (DeepMimic's maths)
def euler_mat(x: float, y: float, z: float) -> np.ndarray:
    """cMathUtil::RotateMat(euler), written out: Rz(z) Ry(y) Rx(x)."""
    xs, xc, ys, yc, zs, zc = math.sin(x), math.cos(x), math.sin(y), math.cos(y), math.sin(z), math.cos(z)
    return np.array(
        [
            [yc * zc, xs * ys * zc - xc * zs, xc * ys * zc + xs * zs],
            [yc * zs, xs * ys * zs + xc * zc, xc * ys * zs - xs * zc],
            [-ys, xs * yc, xc * yc],
        ]
    )


def reference_fk(char, row: np.ndarray) -> np.ndarray:
    """Joint world positions (J, 3), Y-up, by DeepMimic's child-to-parent 4x4 transforms."""
    J = len(char.joints)
    world = [None] * J
    col = 8
    for j, jd in enumerate(char.joints):
        A = np.eye(4)
        A[:3, :3] = euler_mat(*jd.attach_theta)
        if j > 0:
            A[:3, 3] = jd.attach
        R = np.eye(4)
        if j == 0:
            T = np.eye(4)
            T[:3, 3] = row[1:4]
            R[:3, :3] = Rotation.from_quat(np.r_[row[5:8], row[4]]).as_matrix()
            world[0] = A @ T @ R
            continue
        if jd.type == "spherical":
            q = row[col : col + 4]
            R[:3, :3] = Rotation.from_quat(np.r_[q[1:], q[0]]).as_matrix()
            col += 4
        elif jd.type == "revolute":
            R[:3, :3] = Rotation.from_rotvec([0, 0, row[col]]).as_matrix()
            col += 1
        world[j] = world[jd.parent] @ A @ R
    return np.array([w[:3, 3] for w in world])


# ------------------------------------------------------------------ synthetic clip (no shared data needed)
def synthetic_frames(char, T: int, rng: np.random.Generator, dt: float = 1 / 30) -> list[list[float]]:
    rows = []
    for _ in range(T):
        q = Rotation.random(random_state=rng.integers(1 << 31)).as_quat()
        row = [dt, *rng.uniform(-1, 1, 2).tolist(), 0.0, q[3], q[0], q[1], q[2]]
        row[3] = float(rng.uniform(-1, 1))
        row[2] = float(rng.uniform(0.5, 1.0))
        for jd in char.joints[1:]:
            if jd.type == "spherical":
                q = Rotation.random(random_state=rng.integers(1 << 31)).as_quat()
                row += [q[3], q[0], q[1], q[2]]
            elif jd.type == "revolute":
                row.append(float(rng.uniform(-3.0, 3.0)))
        rows.append([float(v) for v in row])
    rows[-1][0] = 0.0
    return rows


CUSTOM_CHAR = {
    "Skeleton": {
        "Joints": [
            {"Name": "base", "Type": "none", "Parent": -1, "AttachThetaX": 0.2, "AttachThetaY": -0.1,
             "AttachThetaZ": 0.3},
            {"Name": "a", "Type": "spherical", "Parent": 0, "AttachX": 0.1, "AttachY": 0.3, "AttachZ": -0.05,
             "AttachThetaX": 0.4, "AttachThetaY": 0.7, "AttachThetaZ": -0.2},
            {"Name": "b", "Type": "revolute", "Parent": 1, "AttachY": -0.4, "AttachThetaX": 1.1,
             "AttachThetaY": -0.3, "AttachThetaZ": 0.25, "TorqueLim": 80},
            {"Name": "c", "Type": "fixed", "Parent": 2, "AttachX": 0.2, "AttachThetaZ": 0.5, "IsEndEffector": 1},
            {"Name": "d", "Type": "revolute", "Parent": 0, "AttachZ": 0.2},
        ]
    }
}


# ================================================================== the character
def test_builtin_humanoid3d_equals_published_character_file():
    if not CHAR_FILE.is_file():
        pytest.skip(f"{CHAR_FILE} not found: shared data absent")
    ref = load_character(CHAR_FILE)
    built = humanoid3d()
    assert ref.joints == built.joints
    assert ref.bodies == built.bodies
    assert ref.skeleton == built.skeleton
    assert ref.frame_size == built.frame_size == 44


def test_humanoid3d_views():
    c = humanoid3d()
    assert c.names[0] == "root" and len(c.names) == 15
    assert c.fixed_joints == ("right_wrist", "left_wrist")
    assert c.end_effectors == ("right_ankle", "right_wrist", "left_ankle", "left_wrist")
    assert c.types.count("revolute") == 4 and c.types.count("spherical") == 8
    tl = c.torque_limits
    assert tl[c.names.index("right_hip")] == 200 and tl[0] == 0 and math.isinf(tl[c.names.index("left_wrist")])
    assert c.limits_low[c.names.index("right_knee"), 0] == -3.14
    assert c.limits_high[c.names.index("left_elbow"), 0] == 3.14
    sk = c.skeleton
    assert not sk.end_site.any()
    # left is +y in Z-up (x forward, y left, z up); the chest is above the root
    np.testing.assert_allclose(sk.offsets[c.names.index("left_hip")], [0, 0.084887, 0])
    np.testing.assert_allclose(sk.offsets[c.names.index("chest")], [0, 0, 0.236151])
    axes = c.revolute_axes()
    for n in ("right_knee", "left_knee", "right_elbow", "left_elbow"):
        np.testing.assert_allclose(axes[c.names.index(n)], [0, -1, 0], atol=1e-15)
    assert np.all(axes[[c.names.index("chest"), 0]] == 0)
    # body masses add up to DeepMimic's humanoid total
    assert sum(b.mass for b in c.bodies) == pytest.approx(45.0)


def test_attach_theta_euler_order_matches_deepmimic():
    char = parse_character(CUSTOM_CHAR, "custom.txt")
    q = char.attach_rotations()
    for j, jd in enumerate(char.joints):
        m = Rotation.from_quat(np.r_[q[j, 1:], q[j, 0]]).as_matrix()
        np.testing.assert_allclose(m, euler_mat(*jd.attach_theta), atol=1e-14)
    assert char.torque_limits[2] == 80 and math.isinf(char.torque_limits[1])
    assert char.frame_size == 1 + 7 + 4 + 1 + 0 + 1


# ================================================================== reading the published clips
def test_all_clips_read():
    paths = clips()
    assert len(paths) == 21
    for p in paths:
        m = read(p)
        raw = json.loads(p.read_text())
        assert m.skeleton.num_joints == 15 and m.skeleton.names == humanoid3d().names
        assert 15.9 < m.fps < 121
        assert m.meta["format"] == "deepmimic" and m.meta["loop"] == raw["Loop"]
        assert m.meta["joint_types"] == list(humanoid3d().types)
        assert np.all(np.isfinite(m.positions))
        if p.stem != "humanoid3d_roll":
            assert m.num_frames == len(raw["Frames"]) and "durations" not in m.meta
        # the wrists (fixed joints) keep identity local rotation
        wr = [m.skeleton.index("right_wrist"), m.skeleton.index("left_wrist")]
        assert np.max(quat_angle(m.rotations[:, wr])) < 1e-12


@pytest.mark.parametrize("name", ["humanoid3d_walk", "humanoid3d_cartwheel", "humanoid3d_roll"])
def test_positions_match_deepmimic_kinematics(name):
    p = clip(name)
    m = read(p)
    F = np.array(json.loads(p.read_text())["Frames"])
    char = humanoid3d()
    frames = range(len(F)) if name != "humanoid3d_roll" else range(5)  # roll: before its long frame
    for t in frames:
        ref = reference_fk(char, F[t]) @ Y_UP_TO_Z_UP.T
        np.testing.assert_allclose(m.positions[t], ref, atol=1e-9)


def test_walk_fk_sanity():
    m = read(clip("humanoid3d_walk"))
    z = m.root_pos[:, 2]
    assert 0.8 < z.min() and z.max() < 0.9
    feet = [m.skeleton.index("right_ankle"), m.skeleton.index("left_ankle")]
    lowest = m.positions[:, feet, 2].min(axis=0)
    assert np.all((-0.05 <= lowest) & (lowest <= 0.15)), lowest
    # walks forward along +x; the left hip is on +y of the heading
    assert m.root_pos[-1, 0] - m.root_pos[0, 0] > 0.5
    lh, rh = m.skeleton.index("left_hip"), m.skeleton.index("right_hip")
    assert np.all(m.positions[:, lh, 1] > m.positions[:, rh, 1])
    # knees bend forward-convex: the ankle lies behind the hip-knee line's extension when flexed
    knee = m.skeleton.index("right_knee")
    a = m.rotations[:, knee]
    np.testing.assert_allclose(a[:, [1, 3]], 0, atol=1e-12)  # rotation about the y axis only
    assert np.all(a[:, 2] >= -1e-12)  # negative DeepMimic angle = positive rotation about +y


def test_roll_is_resampled_to_uniform_rate():
    p = clip("humanoid3d_roll")
    F = np.array(json.loads(p.read_text())["Frames"])
    m = read(p)
    assert m.fps == pytest.approx(1 / 0.016666, rel=1e-12)
    durs = m.meta["durations"]
    assert len(durs) == len(F) and durs[5] == pytest.approx(0.032666)
    t = np.concatenate([[0], np.cumsum(F[:-1, 0])])
    assert m.num_frames == math.floor(t[-1] * m.fps + 1e-6) + 1
    # before the long frame the samples are the original frames
    root = Rotation.from_quat(F[:, [5, 6, 7, 4]])
    for k in range(6):
        assert rot_dist(m.rotations[k, 0], reference_root_z_up(F[k])) < 1e-12
        np.testing.assert_allclose(m.root_pos[k], F[k, 1:4] @ Y_UP_TO_Z_UP.T, atol=1e-12)
    # after it: slerp / lerp between the bracketing frames at k / fps (scipy's Slerp as the reference)
    slerp = Slerp(t, root)
    for k in (6, 7, 50, m.num_frames - 1):
        tk = k / m.fps
        q = slerp([tk]).as_quat()[0]
        ref = np.array([q[3], q[0], q[1], q[2]])
        assert rot_dist(m.rotations[k, 0], reference_root_z_up(np.r_[0, 0, 0, 0, ref])) < 1e-9
        pos = np.array([np.interp(tk, t, F[:, c]) for c in (1, 2, 3)])
        np.testing.assert_allclose(m.root_pos[k], pos @ Y_UP_TO_Z_UP.T, atol=1e-12)
        knee = np.interp(tk, t, F[:, 20])  # right_knee angle column
        kz = m.rotations[k, m.skeleton.index("right_knee")]
        assert 2 * math.atan2(-kz[2], kz[0]) == pytest.approx(knee, abs=1e-9)


def reference_root_z_up(row: np.ndarray) -> np.ndarray:
    R = Rotation.from_quat(row[[5, 6, 7, 4]]).as_matrix()
    q = Rotation.from_matrix(Y_UP_TO_Z_UP @ R @ Y_UP_TO_Z_UP.T).as_quat()
    return np.array([q[3], q[0], q[1], q[2]])


# ================================================================== writing
def test_round_trip_all_uniform_clips(tmp_path):
    for p in clips():
        m = read(p)
        raw = json.loads(p.read_text())
        (out, data), = dm.dump([m], tmp_path / p.name, WriteOptions()).items()
        assert out == tmp_path / p.name
        out.write_bytes(data)
        back = json.loads(data)
        assert back["Loop"] == raw["Loop"]
        for k in raw:
            if k not in ("Frames",):
                assert back[k] == raw[k], k
        m2 = read(out)
        assert m2.num_frames == m.num_frames and m2.fps == pytest.approx(m.fps, rel=1e-12)
        assert np.max(rot_dist(m.rotations, m2.rotations)) < 1e-6
        assert np.max(np.abs(m.root_pos - m2.root_pos)) < 1e-6
        assert np.max(np.abs(m.positions - m2.positions)) < 1e-6
        if p.stem == "humanoid3d_roll":
            d = np.array(back["Frames"])[:, 0]
            np.testing.assert_allclose(d, 1 / m.fps, rtol=1e-15)
            assert "durations" not in m2.meta
            continue
        # the written values are the file's own (revolute angles exact, quaternions up to sign)
        Fa, Fb = np.array(raw["Frames"]), np.array(back["Frames"])
        np.testing.assert_allclose(Fb[:, 1:4], Fa[:, 1:4], atol=1e-12)
        c = 4
        for j in range(15):
            size = 4 if j == 0 else humanoid3d().param_size(j)
            if size == 4:
                qa = Fa[:, c : c + 4] / np.linalg.norm(Fa[:, c : c + 4], axis=1, keepdims=True)
                s = np.sign(np.sum(qa * Fb[:, c : c + 4], axis=1, keepdims=True))
                np.testing.assert_allclose(Fb[:, c : c + 4] * s, qa, atol=1e-12)
            elif size == 1:
                np.testing.assert_allclose(Fb[:, c], Fa[:, c], atol=1e-12)
            c += size if j else 4


def test_synthetic_round_trip_without_data(tmp_path):
    rng = np.random.default_rng(3)
    char = humanoid3d()
    data = {"Loop": "none", "Frames": synthetic_frames(char, 12, rng)}
    m = dm.parse(data, "synthetic.txt", char)
    assert m.num_frames == 12 and m.fps == pytest.approx(30.0)
    text = dm.encode(m)
    m2 = dm.parse(json.loads(text), "again.txt", char)
    assert np.max(rot_dist(m.rotations, m2.rotations)) < 1e-9
    np.testing.assert_allclose(m2.root_pos, m.root_pos, atol=1e-12)
    F, F2 = np.array(data["Frames"]), np.array(json.loads(text)["Frames"])
    for col in (20, 29, 34, 43):  # revolute columns: right knee, right elbow, left knee, left elbow
        np.testing.assert_allclose(F2[:, col], F[:, col], atol=1e-12)
    for t in range(12):
        np.testing.assert_allclose(m.positions[t], reference_fk(char, F[t]) @ Y_UP_TO_Z_UP.T, atol=1e-12)


def test_custom_character_with_rest_rotations(tmp_path):
    cpath = tmp_path / "char.json"
    cpath.write_text(json.dumps(CUSTOM_CHAR))
    char = load_character(cpath)
    rng = np.random.default_rng(5)
    mpath = tmp_path / "clip.txt"
    frames = synthetic_frames(char, 6, rng)
    mpath.write_text(json.dumps({"Loop": "wrap", "Frames": frames}))
    m = read(mpath, skeleton=str(cpath))
    assert m.meta["character"] == str(cpath) and m.skeleton.names == ("base", "a", "b", "c", "d")
    for t in range(6):
        ref = reference_fk(char, np.array(frames[t])) @ Y_UP_TO_Z_UP.T
        np.testing.assert_allclose(m.positions[t], ref, atol=1e-12)
    (out, data), = dm.dump([m], tmp_path / "out.txt").items()
    F2 = np.array(json.loads(data)["Frames"])
    F = np.array(frames)
    np.testing.assert_allclose(F2[:, 1:4], F[:, 1:4], atol=1e-12)
    np.testing.assert_allclose(F2[:, [12, 13]], F[:, [12, 13]], atol=1e-12)  # the two revolute angles


def test_options_skeleton_reads_same_character():
    p = clip("humanoid3d_walk")
    if not CHAR_FILE.is_file():
        pytest.skip("character file absent")
    a, b = read(p), read(p, skeleton=str(CHAR_FILE))
    assert a.skeleton == b.skeleton and np.array_equal(a.positions, b.positions)
    assert b.meta["character"] == str(CHAR_FILE)


def test_single_frame_and_multi_clip_dump(tmp_path):
    rng = np.random.default_rng(1)
    m = dm.parse({"Frames": synthetic_frames(humanoid3d(), 1, rng)}, "one.txt")
    assert m.num_frames == 1 and m.fps == dm.SINGLE_FRAME_FPS and m.meta["loop"] is None
    files = dm.dump([m, m], tmp_path / "clip.txt")
    assert list(files) == [tmp_path / "clip_000.txt", tmp_path / "clip_001.txt"]
    assert json.loads(files[tmp_path / "clip_000.txt"])["Loop"] == "none"


def test_dump_refuses_non_deepmimic_motions():
    sk = Skeleton(("a", "b"), [-1, 0], [[0, 0, 1], [0, 0, -0.5]])
    q = np.zeros((3, 2, 4))
    q[..., 0] = 1
    m = Motion.from_rotations(sk, 30, np.zeros((3, 3)), q, meta={"format": "bvh"})
    with pytest.raises(UsageError, match="deepmimic output needs a DeepMimic-character motion"):
        dm.dump([m], Path("x.txt"))
    walk = dm.parse({"Frames": synthetic_frames(humanoid3d(), 3, np.random.default_rng(0))})
    with pytest.raises(UsageError, match="position-only"):
        dm.dump([walk.with_positions_only()], Path("x.txt"))
    with pytest.raises(UsageError):
        dm.dump([], Path("x.txt"))


def test_sniff(tmp_path):
    if DATA.is_dir():
        p = clip("humanoid3d_walk")
        assert dm.sniff(p, p.read_bytes()[:4096])
        assert not dm.sniff(CHAR_FILE, CHAR_FILE.read_bytes()[:4096])
    big = tmp_path / "big.json"
    big.write_text(json.dumps({"Other": "x" * 5000, "Frames": [[0.0] * 44]}))
    assert dm.sniff(big, big.read_bytes()[:4096])
    assert not dm.sniff(tmp_path / "h.bvh", b"HIERARCHY\nROOT Hips\n")


# ================================================================== bad inputs
_Q = [1, 0, 0, 0]
# duration, root pos, root quat, chest, neck, r hip, r knee, r ankle, r shoulder, r elbow, l hip, l knee, ...
GOOD_ROW = [0.0333, 0, 0.9, 0] + _Q * 4 + [0.0] + _Q * 2 + [0.0] + _Q + [0.0] + _Q * 2 + [0.0]
assert len(GOOD_ROW) == 44


@pytest.mark.parametrize(
    "text, needle",
    [
        ('{"Frames": [[0.1, 2, 3', "malformed JSON"),
        ('{"Loop": "wrap"}', "no Frames"),
        ('{"Skeleton": {"Joints": []}}', "character file"),
        ("[1, 2, 3]", "not a JSON object"),
        ('{"Frames": []}', "Frames is empty"),
        ('{"Frames": 3}', "Frames is not a list"),
        (json.dumps({"Frames": [GOOD_ROW, GOOD_ROW[:-1]]}), "Frames row 1 has 43 values, expected 44"),
        (json.dumps({"Frames": [GOOD_ROW, GOOD_ROW[:5] + ["x"] + GOOD_ROW[6:]]}), "row 1 value 5 is not a number"),
        (json.dumps({"Frames": [GOOD_ROW[:3] + [True] + GOOD_ROW[4:]]}), "row 0 value 3 is not a number"),
        ('{"Frames": [' + json.dumps(GOOD_ROW).replace("0.9", "NaN") + "]}", "row 0 value 2 is not finite"),
        ('{"Frames": [' + json.dumps(GOOD_ROW).replace("0.9", "Infinity") + "]}", "not finite"),
        (json.dumps({"Frames": [GOOD_ROW, [0.0] + GOOD_ROW[1:], GOOD_ROW]}), "row 1 has a non-positive duration"),
        (json.dumps({"Frames": [GOOD_ROW, [-0.1] + GOOD_ROW[1:]]}), "negative duration"),
        (json.dumps({"Frames": [GOOD_ROW[:4] + [0, 0, 0, 0] + GOOD_ROW[8:]]}), "zero quaternion"),
        ("", "empty"),
    ],
)
def test_bad_motion_files(tmp_path, text, needle):
    p = tmp_path / "bad_clip.txt"
    p.write_text(text)
    with pytest.raises(InputError, match=needle) as e:
        dm.read(p, ReadOptions())
    assert str(p) in str(e.value)


def test_good_row_is_good(tmp_path):
    p = tmp_path / "ok.txt"
    p.write_text(json.dumps({"Frames": [GOOD_ROW, GOOD_ROW]}))
    (m,) = dm.read(p, ReadOptions())
    assert m.num_frames == 2 and m.fps == pytest.approx(1 / 0.0333)


def test_bad_bytes_and_missing(tmp_path):
    p = tmp_path / "bin.txt"
    p.write_bytes(b"\xff\xfe\x00\x81{")
    with pytest.raises(InputError, match="UTF-8") as e:
        dm.read(p, ReadOptions())
    assert str(p) in str(e.value)
    with pytest.raises(InputError, match="no such file"):
        dm.read(tmp_path / "missing.txt", ReadOptions())


@pytest.mark.parametrize(
    "char, needle",
    [
        ("{not json", "malformed JSON"),
        ('{"BodyDefs": []}', "no Skeleton/Joints"),
        ('{"Skeleton": {"Bones": []}}', "no Skeleton/Joints"),
        ('{"Skeleton": {"Joints": []}}', "empty"),
        ('{"Skeleton": {"Joints": [{"Name": "r", "Parent": 0}]}}', "root"),
        ('{"Skeleton": {"Joints": [{"Name": "r", "Parent": -1}, {"Name": "a", "Parent": 3, "Type": "fixed"}]}}',
         "earlier joint"),
        ('{"Skeleton": {"Joints": [{"Name": "r", "Parent": -1}, {"Name": "a", "Parent": 0, "Type": "planar"}]}}',
         "unsupported joint Type 'planar'"),
        ('{"Skeleton": {"Joints": [{"Name": "r", "Parent": -1}, {"Name": "a", "Parent": 0, "Type": "fixed", '
         '"AttachX": "far"}]}}', "AttachX is not a number"),
        ('{"Skeleton": {"Joints": [{"Name": "r", "Parent": -1}, {"Name": "r", "Parent": 0, "Type": "fixed"}]}}',
         "duplicate"),
    ],
)
def test_bad_character_files(tmp_path, char, needle):
    cp = tmp_path / "bad_char.txt"
    cp.write_text(char)
    mp = tmp_path / "clip.txt"
    mp.write_text(json.dumps({"Frames": [GOOD_ROW]}))
    with pytest.raises(InputError, match=needle) as e:
        dm.read(mp, ReadOptions(skeleton=str(cp)))
    assert str(cp) in str(e.value)
