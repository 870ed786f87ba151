"""BVH reader/writer: real-clip round trips, hand-computed FK, unit detection, bad input."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from physproj.errors import InputError, UsageError
from physproj.io import bvh, detect_format, load
from physproj.io.common import ReadOptions, WriteOptions
from physproj.motion import Motion, Skeleton
from physproj.rotations import quat_from_euler, quat_mul, quat_normalize, quat_rotate

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "bvh"
CMU = ["01_01", "08_01_trimmed", "131_01", "131_02", "131_03"]
CMU31 = ["01_01", "131_01", "131_02", "131_03"]  # the 31-joint skeleton in CMU units
BANDAI = [
    "dataset-1_walk_normal_001",
    "dataset-2_run_normal_003",
    "dataset-1_bow_happy_001",
    "dataset-1_kick_normal_001",
    "dataset-2_walk-turn-left_feminine_001",
    "dataset-1_dance-short_normal_001",
]
OPTS = ReadOptions()


def _clip(folder: str, name: str) -> Path:
    p = DATA / folder / f"{name}.bvh"
    if not p.exists():
        pytest.skip(f"{p} not found: shared data absent")
    return p


def _write(tmp_path: Path, text: str | bytes, name: str = "clip.bvh") -> Path:
    p = tmp_path / name
    p.write_bytes(text if isinstance(text, bytes) else text.encode())
    return p


def _roundtrip(path: Path, tmp_path: Path, options: ReadOptions = OPTS) -> tuple[Motion, Motion, Path]:
    m = bvh.read(path, options)[0]
    out = tmp_path / ("rt_" + path.name)
    files = bvh.dump([m], out, WriteOptions())
    assert list(files) == [out]
    out.write_bytes(files[out])
    return m, bvh.read(out, options)[0], out


def _assert_same_file_content(a: Path, b: Path, tol: float = 1e-4) -> float:
    """Same hierarchy and channel layout, raw channel values equal to ``tol``."""
    cols_a, va = bvh.channel_table(a)
    cols_b, vb = bvh.channel_table(b)
    assert cols_a == cols_b
    assert va.shape == vb.shape
    err = float(np.abs(va - vb).max())
    assert err <= tol, f"raw channel values differ by {err}"
    return err


# --------------------------------------------------------------------------- real clips


@pytest.mark.parametrize(("folder", "name"), [("cmu", n) for n in CMU] + [("bandai", n) for n in BANDAI])
def test_real_clip_round_trip(folder: str, name: str, tmp_path: Path) -> None:
    src = _clip(folder, name)
    m1, m2, out = _roundtrip(src, tmp_path)
    err = _assert_same_file_content(src, out)
    assert err <= 1e-6  # 6 decimals written
    assert m1.skeleton.names == m2.skeleton.names
    assert np.array_equal(m1.skeleton.end_site, m2.skeleton.end_site)
    assert np.allclose(m1.skeleton.offsets, m2.skeleton.offsets, atol=1e-8)
    assert np.abs(m1.positions - m2.positions).max() < 1e-6  # metres
    assert np.abs(m1.root_pos - m2.root_pos).max() < 1e-8
    assert m2.fps == m1.fps
    for key in ("channels", "frame_time_text", "unit", "up", "root_offset", "end_sites"):
        assert m2.meta[key] == m1.meta[key], key
    src_head = src.read_text().split("MOTION")[0].split()
    out_head = out.read_text().split("MOTION")[0].split()
    assert [t for t in src_head if not _is_number(t)] == [t for t in out_head if not _is_number(t)]


def _is_number(t: str) -> bool:
    try:
        float(t)
        return True
    except ValueError:
        return False


def test_real_clip_layout_and_fps() -> None:
    m = bvh.read(_clip("cmu", "131_01"), OPTS)[0]
    assert m.fps == 120.0  # "Frame Time: .0083333", snapped
    assert m.num_frames == 994 and m.skeleton.num_joints == 31 + 7  # 7 End Sites
    assert m.translations is None
    assert m.meta["channels"][0] == ["Xposition", "Yposition", "Zposition", "Zrotation", "Yrotation", "Xrotation"]
    assert m.skeleton.end_site.sum() == 7 and m.skeleton.names[6] == "LeftToe_End"
    b = bvh.read(_clip("bandai", BANDAI[0]), OPTS)[0]
    assert b.fps == 30.0 and b.translations is not None
    # Bandai: non-root position channels equal the offsets, except Hips, which carries the body.
    hips = b.skeleton.index("Hips")
    still = [j for j in range(2, b.skeleton.num_joints)]
    assert np.abs(b.translations[:, still] - b.skeleton.offsets[still]).max() < 1e-6
    assert np.ptp(b.translations[:, hips, :2], axis=0).max() > 1.0  # walks (metres)


@pytest.mark.parametrize("name", CMU31)
def test_cmu_units_detected(name: str) -> None:
    m = bvh.read(_clip("cmu", name), OPTS)[0]
    assert m.meta["unit"] == "cmu" and m.meta["unit_scale"] == pytest.approx(0.0565)
    hips_z = np.median(m.root_pos[:, 2])
    assert 0.85 <= hips_z <= 1.05
    # Z-up and floor: the lowest joint of the median frame is within a few cm of z = 0.
    assert -0.05 < np.median(m.positions[..., 2].min(axis=1)) < 0.1
    extent = np.median(np.ptp(m.positions[..., 2], axis=1))
    assert 1.3 <= extent <= 2.0


@pytest.mark.parametrize(("folder", "name"), [("cmu", "08_01_trimmed")] + [("bandai", n) for n in BANDAI[:3]])
def test_centimetre_units_detected(folder: str, name: str) -> None:
    m = bvh.read(_clip(folder, name), OPTS)[0]
    assert m.meta["unit"] == "cm"
    hips = m.skeleton.index("Hips" if folder == "bandai" else "hip")
    assert 0.8 <= np.median(m.positions[:, hips, 2]) <= 1.0
    # Feet to head joint (the head joint sits ~0.1-0.2 m below the crown): a standing adult.
    extent = np.median(np.ptp(m.positions[..., 2], axis=1))
    assert 1.3 <= extent <= 2.0


def test_explicit_units_and_registry() -> None:
    src = _clip("cmu", "131_02")
    auto = bvh.read(src, OPTS)[0]
    cm = bvh.read(src, ReadOptions(units="cm"))[0]
    assert cm.meta["unit"] == "cm"
    assert np.allclose(cm.positions, auto.positions * (0.01 / 0.0565))
    assert detect_format(src) == "bvh"
    (m,) = load(src)
    assert np.array_equal(m.positions, auto.positions)
    with pytest.raises(UsageError, match="choose one of"):
        bvh.read(src, ReadOptions(units="furlong"))
    with pytest.raises(UsageError, match="choose one of"):
        bvh.read(src, ReadOptions(up="x"))


# --------------------------------------------------------------------------- synthetic files

TWO_JOINT = """HIERARCHY
ROOT root
{
  OFFSET 0 100 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Yrotation Xrotation
  JOINT child
  {
    OFFSET 0 10 0
    CHANNELS 3 Xrotation Yrotation Zrotation
    End Site
    {
      OFFSET 0 5 0
    }
  }
}
MOTION
Frames: 2
Frame Time: 0.04
1 2 3 90 0 0 90 90 0
0 0 0 0 0 0 0 0 0
"""


def test_fk_hand_computed(tmp_path: Path) -> None:
    """Root world = OFFSET + channels; intrinsic Euler (X then Y about the new Y, = Rx @ Ry);
    Y-up -> Z-up (x, y, z) -> (x, -z, y); centimetres -> metres."""
    m = bvh.read(_write(tmp_path, TWO_JOINT), ReadOptions(units="cm"))[0]
    assert m.skeleton.names == ("root", "child", "child_End")
    assert m.fps == 25.0
    # Frame 0, file frame (cm): root (1, 102, 3); Rz(90) takes the child offset (0, 10, 0) to
    # (-10, 0, 0): child (-9, 102, 3); Rx(90) @ Ry(90) takes (0, 5, 0) to (0, 0, 5), Rz(90)
    # keeps it: end (-9, 102, 8). (Extrinsic X-then-Y would give (5, 0, 0) instead.)
    expect_y_up = np.array([[1, 102, 3], [-9, 102, 3], [-9, 102, 8]]) * 0.01
    expect = np.stack([expect_y_up[:, 0], -expect_y_up[:, 2], expect_y_up[:, 1]], axis=1)
    assert np.allclose(m.positions[0], expect, atol=1e-12)
    assert np.allclose(m.root_pos[0], expect[0], atol=1e-12)
    # Frame 1: rest pose standing up +Z: root (0, 0, 1), child 0.1 above, end 0.05 above that.
    assert np.allclose(m.positions[1], [[0, 0, 1.0], [0, 0, 1.1], [0, 0, 1.15]], atol=1e-12)
    # The file's Rz(90) (about its forward axis z, which is -y in Z-up): 90 degrees about -Y.
    s = np.sqrt(0.5)
    q = m.rotations[0, 0] * np.sign(m.rotations[0, 0, 0])
    assert np.allclose(q, [s, 0, -s, 0], atol=1e-12)
    assert m.meta["root_offset"] == [0.0, 100.0, 0.0]
    assert np.allclose(m.skeleton.offsets[0], [0, 0, 1.0])


def test_up_z_option(tmp_path: Path) -> None:
    m = bvh.read(_write(tmp_path, TWO_JOINT), ReadOptions(units="m", up="z"))[0]
    assert m.meta["up"] == "z"
    assert np.allclose(m.positions[1], [[0, 100, 0], [0, 110, 0], [0, 115, 0]])


SIX_CHANNEL_CRLF = (
    "\ufeffHIERARCHY\r\n"
    "ROOT\tHips\r\n{\r\n"
    "\tOFFSET\t1.5 90 -2\r\n"
    "\tCHANNELS 6 Zposition Xposition Yposition Xrotation Yrotation Zrotation\r\n"
    "\tJOINT Spine\r\n\t{\r\n"
    "\t\tOFFSET 0 10 0\r\n"
    "\t\tCHANNELS 6 Xrotation Xposition Yposition Zposition Yrotation Zrotation\r\n"
    "\t\tJOINT Head {\r\n"
    "\t\t\tOFFSET 0 20 0\r\n"
    "\t\t\tCHANNELS 3 Yrotation Xrotation Zrotation\r\n"
    "\t\t\tEnd Site\r\n\t\t\t{\r\n\t\t\t\tOFFSET 0 8 1\r\n\t\t\t}\r\n"
    "\t\t}\r\n"
    "\t\tJOINT Arm\r\n\t\t{\r\n"
    "\t\t\tOFFSET 5 15 0\r\n"
    "\t\t\tCHANNELS 3 Xrotation Yrotation Zrotation\r\n"
    "\t\t\tEnd Site\r\n\t\t\t{\r\n\t\t\t\tOFFSET 20 0 0\r\n\t\t\t}\r\n"
    "\t\t}\r\n"
    "\t}\r\n"
    "}\r\n"
    "MOTION\r\n"
    "Frames:\t3\r\n"
    "Frame Time:\t0.0083333\r\n"
    "0.5 1 2   10 20 30   5 0.25 11 -0.5 -7 3   170 80 -170   -95 12 250\r\n"
    "0.6 1.1 2.2   -179.5 89.9 45   6 0.5 12 -0.25 -8 4   -175 85 179   -96 13 251\r\n"
    "\t0.7 1.2 2.4 -178 88 46 7 0.75 13 0 -9 5 -170 87 178 -97 14 252\r\n"
    "\r\n"
)


def test_six_channel_nonroot_crlf_bom_end_sites(tmp_path: Path) -> None:
    src = _write(tmp_path, SIX_CHANNEL_CRLF)
    m = bvh.read(src, ReadOptions(units="cm"))[0]
    sk = m.skeleton
    assert sk.names == ("Hips", "Spine", "Head", "Head_End", "Arm", "Arm_End")
    assert sk.end_site.tolist() == [False, False, False, True, False, True]
    assert m.meta["channels"][1] == ["Xrotation", "Xposition", "Yposition", "Zposition", "Yrotation", "Zrotation"]
    assert m.translations is not None
    # Root: OFFSET + channels, channel order Z X Y: file (1.5 + 1, 90 + 2, -2 + 0.5) cm.
    assert np.allclose(m.root_pos[0], np.array([2.5, 1.5, 92.0]) * 0.01)
    # Spine's position channels (file x=0.25, y=11, z=-0.5) replace its offset (0, 10, 0).
    assert np.allclose(m.translations[0, 1], np.array([0.25, 0.5, 11.0]) * 0.01)
    # Its world position: root + R_root @ t, R_root = Rx(10) Ry(20) Rz(30) in the file frame.
    r_root = quat_from_euler("XYZ", [10.0, 20.0, 30.0])
    p_file = np.array([2.5, 92.0, -1.5]) + quat_rotate(r_root, [0.25, 11.0, -0.5])
    assert np.allclose(m.positions[0, 1], np.array([p_file[0], -p_file[2], p_file[1]]) * 0.01)
    # Round trip: same layout and raw channels (including 250 > 180 and 89.9 near gimbal).
    out = tmp_path / "out.bvh"
    out.write_bytes(bvh.dump([m], out, WriteOptions())[out])
    _assert_same_file_content(src, out, tol=1e-6)
    m2 = bvh.read(out, ReadOptions(units="cm"))[0]
    assert np.abs(m2.positions - m.positions).max() < 1e-9
    assert m2.meta["frame_time_text"] == "0.0083333" and m2.fps == 120.0


def test_position_channels_equal_to_offsets_round_trip(tmp_path: Path) -> None:
    six = "CHANNELS 6 Xposition Yposition Zposition Xrotation Yrotation Zrotation"
    text = TWO_JOINT.replace("CHANNELS 3 Xrotation Yrotation Zrotation", six)
    text = text.replace("1 2 3 90 0 0 90 90 0", "1 2 3 90 0 0 0 10 0 90 90 0")
    text = text.replace("0 0 0 0 0 0 0 0 0", "0 0 0 0 0 0 0 10 0 0 0 0")
    src = _write(tmp_path, text)
    m = bvh.read(src, ReadOptions(units="cm"))[0]
    ref = bvh.read(_write(tmp_path, TWO_JOINT, "ref.bvh"), ReadOptions(units="cm"))[0]
    assert np.allclose(m.positions, ref.positions, atol=1e-12)
    out = tmp_path / "out.bvh"
    out.write_bytes(bvh.dump([m], out, WriteOptions())[out])
    _assert_same_file_content(src, out, tol=1e-6)


def _random_motion(T: int = 40, seed: int = 0) -> Motion:
    rng = np.random.default_rng(seed)
    # Not depth-first ordered (a writer must nest children correctly) and with an end site.
    parents = [-1, 0, 0, 1, 2, 3]
    offsets = rng.normal(0, 0.2, (6, 3))
    sk = Skeleton(("pelvis", "l hip", "r_hip", "l_knee", "r_knee", "l_toe"), parents, offsets, [0, 0, 0, 0, 0, 1])
    rot = quat_normalize(rng.normal(size=(T, 6, 4)))
    rot[:, 5] = [1, 0, 0, 0]
    root = np.cumsum(rng.normal(0, 0.01, (T, 3)), axis=0) + [0, 0, 0.9]
    return Motion.from_rotations(sk, 30.0, root, rot, meta={"format": "deepmimic"})


def test_default_layout_from_other_format(tmp_path: Path) -> None:
    m = _random_motion()
    out = tmp_path / "default.bvh"
    text = bvh.dump([m], out, WriteOptions())[out].decode()
    assert "CHANNELS 6 Xposition Yposition Zposition Zrotation Yrotation Xrotation" in text
    assert text.count("CHANNELS 3 Zrotation Yrotation Xrotation") == 4
    assert "JOINT l_hip" in text and text.count("End Site") == 1
    assert "Frame Time: 0.0333333333" in text
    out.write_text(text)
    # (A 0.3 m random rig is too small for unit detection: say cm.)
    r = bvh.read(out, ReadOptions(units="cm"))[0]
    assert r.meta["up"] == "y" and r.meta["root_offset"] == [0.0, 0.0, 0.0]
    # Joints come back in depth-first order; the End Site gets its BVH name.
    assert r.skeleton.names == ("pelvis", "l_hip", "l_knee", "l_knee_End", "r_hip", "r_knee")
    assert r.skeleton.end_site.tolist() == [False, False, False, True, False, False]
    order = [0, 1, 3, 5, 2, 4]
    assert r.fps == 30.0
    assert np.abs(r.positions - m.positions[:, order]).max() < 1e-7


def test_default_layout_angles_continuous(tmp_path: Path) -> None:
    """A root spinning 2 turns about the vertical and tilting over 90 degrees: written angles
    never jump (no +-180 wraps or Euler branch flips), and the rotation survives the trip."""
    T = 200
    yaw = np.linspace(0, 720, T)
    tilt = 120 * np.sin(np.linspace(0, np.pi, T))
    q = quat_mul(quat_from_euler("ZYX", np.stack([yaw, np.zeros(T), np.zeros(T)], 1)),
                 quat_from_euler("ZYX", np.stack([np.zeros(T), tilt, np.zeros(T)], 1)))
    sk = Skeleton(("root", "tip"), [-1, 0], [[0, 0, 1.0], [0.3, 0, 0]])
    rot = np.stack([q, np.tile([1.0, 0, 0, 0], (T, 1))], axis=1)
    m = Motion.from_rotations(sk, 100.0, np.tile([0, 0, 1.0], (T, 1)), rot)
    out = tmp_path / "spin.bvh"
    out.write_bytes(bvh.dump([m], out, WriteOptions())[out])
    _, values = bvh.channel_table(out)
    assert np.abs(np.diff(values[:, 3:6], axis=0)).max() < 20.0
    assert np.ptp(values[:, 3:6]) > 360.0  # unwrapped, not folded into (-180, 180]
    r = bvh.read(out, ReadOptions(units="cm"))[0]
    assert np.abs(r.positions - m.positions).max() < 1e-7


def test_fps_change_rewrites_frame_time(tmp_path: Path) -> None:
    m = bvh.read(_write(tmp_path, TWO_JOINT), ReadOptions(units="cm"))[0].replace(fps=50.0)
    out = tmp_path / "out.bvh"
    assert "Frame Time: 0.02\n" in bvh.dump([m], out, WriteOptions())[out].decode()


def test_animated_translation_gains_position_channels(tmp_path: Path) -> None:
    m = bvh.read(_write(tmp_path, TWO_JOINT), ReadOptions(units="cm"))[0]
    tr = np.broadcast_to(m.skeleton.offsets, (m.num_frames, 3, 3)).copy()
    tr[:, 1, 0] += [0.0, 0.05]
    m2 = Motion.from_rotations(m.skeleton, m.fps, m.root_pos, m.rotations, tr, m.meta)
    out = tmp_path / "out.bvh"
    out.write_bytes(bvh.dump([m2], out, WriteOptions())[out])
    r = bvh.read(out, ReadOptions(units="cm"))[0]
    assert r.meta["channels"][1] == ["Xposition", "Yposition", "Zposition", "Xrotation", "Yrotation", "Zrotation"]
    assert np.abs(r.positions - m2.positions).max() < 1e-8


def test_several_motions_numbered_files(tmp_path: Path) -> None:
    m = _random_motion()
    files = bvh.dump([m, m], tmp_path / "many.bvh", WriteOptions())
    assert sorted(p.name for p in files) == ["many_00.bvh", "many_01.bvh"]


def test_position_only_motion_refused(tmp_path: Path) -> None:
    m = _random_motion().with_positions_only()
    with pytest.raises(UsageError, match="position-only"):
        bvh.dump([m], tmp_path / "x.bvh", WriteOptions())


def test_euler_to_quat_matches_rotations_module() -> None:
    rng = np.random.default_rng(3)
    e = rng.uniform(-400, 400, (500, 3))
    for order in ("XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX"):
        a, b = bvh.euler_to_quat(order, e), quat_from_euler(order, e)
        assert np.minimum(np.abs(a - b).max(-1), np.abs(a + b).max(-1)).max() < 1e-14


def test_number_formatting() -> None:
    v = np.array([[100.0, 10.05, -1e-7, 0.5, -0.0, 1234567.1234564, -20.000001, 3.0000004]])
    s = bvh._fmt_table(v)
    assert s == "100 10.05 0 0.5 0 1234567.123456 -20.000001 3\n"


def test_sniff() -> None:
    assert bvh.sniff(Path("a.bvh"), b"\xef\xbb\xbf \r\nHIERARCHY\r\nROOT")
    assert bvh.sniff(Path("a.txt"), b"\tHIERARCHY")
    assert not bvh.sniff(Path("a.bvh"), b"{\"Frames\": []}")


# --------------------------------------------------------------------------- bad input

_HEAD, _MOTION = TWO_JOINT.split("MOTION\n")
_GARBAGE = np.random.default_rng(0).integers(1, 256, 3000, dtype=np.uint8).tobytes()  # no NUL
BAD = {
    "empty": ("", "empty"),
    "blank": ("  \n\n", "empty"),
    "missing_brace": (TWO_JOINT.replace("    }\n  }\n}\n", "    }\n  }\n"), "never closed"),
    "extra_brace": (TWO_JOINT.replace("}\nMOTION", "}\n}\nMOTION"), "after the ROOT block"),
    "no_motion": (_HEAD, "no MOTION"),
    "header_cut": (TWO_JOINT[:60], "truncated"),
    "no_offset": (TWO_JOINT.replace("    OFFSET 0 10 0\n", ""), "no OFFSET"),
    "unknown_keyword": (TWO_JOINT.replace("JOINT child", "BONE child"), "unexpected 'BONE'"),
    "no_frames_line": (_HEAD + "MOTION\nFrame Time: 0.04\n1 2 3 90 0 0 90 90 0\n", "Frames"),
    "frames_zero": (TWO_JOINT.replace("Frames: 2", "Frames: 0"), "0 frames"),
    "frames_text": (TWO_JOINT.replace("Frames: 2", "Frames: two"), "not an integer"),
    "truncated_rows": (TWO_JOINT.replace("Frames: 2", "Frames: 5"), "truncated"),
    "no_rows": (_HEAD + "MOTION\nFrames: 2\nFrame Time: 0.04\n", "truncated"),
    "last_row_cut": (TWO_JOINT[:-8], "truncated"),
    "short_row": (TWO_JOINT.replace("1 2 3 90 0 0 90 90 0", "1 2 3 90 0 0 90 90"), "has 8 values, expected 9"),
    "long_row": (TWO_JOINT.replace("1 2 3 90 0 0 90 90 0", "1 2 3 90 0 0 90 90 0 7"), "has 10 values, expected 9"),
    "long_rows": (_HEAD + "MOTION\n" + _MOTION.replace(" 0\n", " 0 7\n"), "expected 9"),
    "more_rows": (TWO_JOINT.replace("Frames: 2", "Frames: 1"), "more rows than declared"),
    "non_numeric": (TWO_JOINT.replace("1 2 3 90", "1 2 abc 90"), "non-numeric value 'abc'"),
    "nan": (TWO_JOINT.replace("1 2 3 90", "1 2 nan 90"), "non-finite value nan in frame 1, joint 'root'"),
    "inf": (TWO_JOINT.replace("0 0 0 0 0 0 0 0 0", "0 0 0 0 0 0 0 -inf 0"), "non-finite"),
    "zero_frame_time": (TWO_JOINT.replace("Frame Time: 0.04", "Frame Time: 0"), "positive"),
    "negative_frame_time": (TWO_JOINT.replace("Frame Time: 0.04", "Frame Time: -0.04"), "positive"),
    "text_frame_time": (TWO_JOINT.replace("Frame Time: 0.04", "Frame Time: fast"), "not a number"),
    "unknown_channel": (TWO_JOINT.replace("Yrotation Zrotation", "Yrotation Wrotation"), "unknown channel 'Wrotation'"),
    "channel_count": (TWO_JOINT.replace("CHANNELS 3", "CHANNELS 4"), "declares CHANNELS 4 but lists 3"),
    "duplicate_channel": (TWO_JOINT.replace("Xrotation Yrotation Zrotation", "Xrotation Yrotation Xrotation"), "twice"),
    "duplicate_joint": (TWO_JOINT.replace("JOINT child", "JOINT root"), "appears twice"),
    "nan_offset": (TWO_JOINT.replace("OFFSET 0 10 0", "OFFSET 0 nan 0"), "not finite"),
    "not_bvh": ("Frames: 3\n1 2 3\n", "not a BVH file"),
    "binary_nul": (bytes(range(256)) * 4, "binary"),
    "binary_garbage": (_GARBAGE, "not a BVH file"),
    "hierarchy_garbage": (b"HIERARCHY\n" + _GARBAGE[:500].replace(b"\x00", b"x"), "in HIERARCHY"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_input_raises_input_error(case: str, tmp_path: Path) -> None:
    text, needle = BAD[case]
    p = _write(tmp_path, text, f"bad_{case}.bvh")
    with pytest.raises(InputError) as ei:
        bvh.read(p, ReadOptions(units="cm"))
    msg = str(ei.value)
    assert p.name in msg and "\n" not in msg
    assert needle in msg, msg
    # The registry path (format detection by extension) reports the same kind of error.
    with pytest.raises(InputError):
        load(p)


def test_cr_only_line_ends_read_like_lf(tmp_path: Path) -> None:
    """Old-Mac CR-only files: the MOTION line was not found (a contradictory "unexpected 'MOTION'
    ...; no MOTION section" error); they read exactly as the same text with LF line ends."""
    lf = SIX_CHANNEL_CRLF.lstrip("\ufeff").replace("\r\n", "\n")
    a = bvh.read(_write(tmp_path, lf, "lf.bvh"), ReadOptions(units="cm"))[0]
    b = bvh.read(_write(tmp_path, lf.replace("\n", "\r"), "cr.bvh"), ReadOptions(units="cm"))[0]
    assert a.skeleton.names == b.skeleton.names and np.array_equal(a.positions, b.positions)
