"""HumanML3D joints and 263-dim features: skeleton, decoder, encoder, file formats, bad input."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pytest

from physproj.errors import InputError, UsageError
from physproj.io import hml263, hml_joints
from physproj.io.common import ReadOptions, WriteOptions
from physproj.motion import Motion, Skeleton
from physproj.rotations import Y_UP_TO_Z_UP
from physproj.skeletons import (
    HML_DEFAULT_BONE_LENGTHS,
    HML_JOINT_NAMES,
    HML_KINEMATIC_CHAINS,
    HML_RAW_OFFSETS_Y_UP,
    hml22_skeleton,
    hml_bone_lengths,
)
from physproj.units import from_z_up

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
RHYTHMIC = DATA / "mdm" / "rhythmic"
RHYTHMIC_JOINTS = DATA / "mdm" / "rhythmic_joints"
RESULTS = DATA / "mdm" / "results"
NORM = DATA / "humanml3d"


def _need(path: Path) -> Path:
    if not path.exists():
        pytest.skip(f"{path} not found: shared data absent")
    return path


def _rhythmic_pairs() -> list[tuple[Path, Path]]:
    _need(RHYTHMIC)
    _need(RHYTHMIC_JOINTS)
    pairs = [(p, RHYTHMIC_JOINTS / p.name) for p in sorted(RHYTHMIC.glob("*.npy"))]
    assert len(pairs) == 44 and all(j.exists() for _, j in pairs)
    return pairs


def _mdm_clips() -> list[np.ndarray]:
    """(T, 22, 3) Y-up clips of the MDM result files (trusted test data: plain np.load)."""
    out = []
    for name in ("running_in_circle.npy", "toolbox_x3.npy"):
        d = np.load(_need(RESULTS / name), allow_pickle=True).item()
        out += [m.transpose(2, 0, 1).astype(np.float64) for m in d["motion"]]
    return out


def _yaw(v: np.ndarray, angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    R = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    return v @ R.T


def _rest_y_up() -> np.ndarray:
    """(22, 3) rest pose with every bone along HumanML3D's raw direction, Y-up."""
    from physproj.skeletons import HML_DEFAULT_BONE_LENGTHS, HML_PARENTS

    off = HML_RAW_OFFSETS_Y_UP * np.asarray(HML_DEFAULT_BONE_LENGTHS)[:, None]
    p = np.zeros((22, 3))
    for j in range(1, 22):
        p[j] = p[HML_PARENTS[j]] + off[j]
    p[:, 1] += -p[:, 1].min()
    return p


# ------------------------------------------------------------------------------------ skeleton
def test_skeleton_tree_and_offsets():
    clip = np.load(_need(RHYTHMIC_JOINTS / "v2_pca__balanced_2.5_2.5__sample_mBR0_00.npy")).astype(float)
    sk = hml22_skeleton(clip)
    assert isinstance(sk, Skeleton) and sk.names == HML_JOINT_NAMES
    assert sk.names[:3] == ("pelvis", "left_hip", "right_hip")
    for chain in HML_KINEMATIC_CHAINS:
        for a, b in zip(chain[:-1], chain[1:]):
            assert sk.parents[b] == a
    # Offsets: HumanML3D's raw directions in Z-up, times the median bone length of the clip.
    lengths = np.linalg.norm(sk.offsets[1:], axis=1)
    bones = np.linalg.norm(clip[:, 1:] - clip[:, sk.parents[1:]], axis=-1)
    np.testing.assert_allclose(lengths, np.median(bones, axis=0), atol=1e-12)
    dirs = HML_RAW_OFFSETS_Y_UP.astype(float).copy()
    dirs[16], dirs[17] = (1.0, 0.0, 0.0), (-1.0, 0.0, 0.0)  # collar -> shoulder bones point outwards
    np.testing.assert_allclose(sk.offsets[1:] / lengths[:, None], dirs[1:] @ Y_UP_TO_Z_UP.T, atol=1e-12)
    # Bone lengths do not depend on the up axis of the positions given.
    assert hml22_skeleton(clip @ Y_UP_TO_Z_UP.T) == sk
    np.testing.assert_allclose(hml_bone_lengths(clip)[1:], lengths, atol=1e-12)
    # Defaults; the rest pose stands on z = 0 with the head up.
    d = hml22_skeleton()
    np.testing.assert_allclose(np.linalg.norm(d.offsets[1:], axis=1), HML_DEFAULT_BONE_LENGTHS[1:])
    rest = d.rest_positions()
    np.testing.assert_allclose(rest[[7, 8, 10, 11], 2], 0.0, atol=1e-12)
    assert rest[15, 2] > 1.2 and rest[10, 1] < rest[7, 1]  # toes forward: -y in Z-up is +z (forward) in Y-up


# ------------------------------------------------------------------------------------ decoder
def test_decode_matches_reference_joints_all_44():
    worst = 0.0
    for feat, joints in _rhythmic_pairs():
        dec = hml263.decode_263(np.load(feat))
        ref = np.load(joints)
        assert dec.shape == ref.shape == (196, 22, 3)
        worst = max(worst, float(np.abs(dec - ref).max()))
    assert worst < 1e-5, worst


def test_decode_ignores_rotation_velocity_and_contact_channels():
    f = np.load(_need(RHYTHMIC / "beataware_pca__balanced_2.5_2.5__sample_mBR0_00.npy")).astype(float)
    g = f.copy()
    g[:, 67:] = np.random.default_rng(0).normal(size=g[:, 67:].shape)
    np.testing.assert_array_equal(hml263.decode_263(f), hml263.decode_263(g))


# ------------------------------------------------------------------------------------ encoder
def test_round_trip_reference_and_mdm_joints():
    clips = [np.load(j).astype(np.float64) for _, j in _rhythmic_pairs()] + _mdm_clips()
    worst64 = worst32 = 0.0
    for p in clips:
        f = hml263.encode_263(p)
        assert f.shape == (len(p), 263)
        worst64 = max(worst64, float(np.abs(hml263.decode_263(f) - p).max()))
        worst32 = max(worst32, float(np.abs(hml263.decode_263(f.astype(np.float32)) - p).max()))
    assert worst64 < 1e-9, worst64
    assert worst32 < 1e-4, worst32  # as stored in a float32 file


def test_round_trip_of_a_turned_shifted_clip_and_heading_invariance():
    p = _mdm_clips()[0]  # running in a circle: the heading goes through +-180 degrees
    phi = 2.5
    q = _yaw(p, phi) + np.array([3.0, 0.0, -2.0])
    fq = hml263.encode_263(q)
    expect = q - q[0, 0] * np.array([1.0, 0.0, 1.0])  # the decoder starts the root at XZ = 0
    assert np.abs(hml263.decode_263(fq) - expect).max() < 1e-9
    # Frames 1.. are expressed in the (absolute) heading frame: identical to the unturned clip's;
    # the 6D rotations (world-axis IK in HumanML3D) are those of the clip turned to face +Z.
    fp = hml263.encode_263(p)
    np.testing.assert_allclose(fq[1:], fp[1:], atol=1e-9)
    np.testing.assert_allclose(fq[:, 67:193], fp[:, 67:193], atol=1e-9)
    assert np.abs(fq[0, 4:67] - fp[0, 4:67]).max() > 0.1  # frame 0 keeps the world facing
    # Only frame 0's yaw step carries the initial facing: half of -phi (wrapped to a half-turn).
    d = (fq[0, 0] - fp[0, 0] + 0.5 * phi + 0.5 * np.pi) % np.pi - 0.5 * np.pi
    assert abs(d) < 1e-9


def test_spinning_in_place_wraps_heading():
    # A pose spinning about +Y at 0.05 rad/frame for two turns: the half-angle heading crosses +-90
    # degrees many times (HumanML3D's arcsin encoding would flip the turn there).
    omega, T = 0.05, 260
    rest = _rest_y_up()
    p = np.stack([_yaw(rest, omega * t) for t in range(T)]) + np.array([0.0, 0.1, 0.0])
    f = hml263.encode_263(p)
    assert np.abs(hml263.decode_263(f) - p).max() < 1e-9
    # Heading step = -omega/2 (a half-angle) per frame where the Gaussian smoothing window
    # (sigma 20, 4 sigma wide) lies inside the clip: a symmetric average of a steadily turning
    # direction keeps its direction.
    np.testing.assert_allclose(f[81:-82, 0], -omega / 2, atol=1e-9)
    # Spinning in place: the root does not move; joint velocities in the heading frame are the
    # constant rotation's chord vectors, so their magnitudes are constant over time.
    np.testing.assert_allclose(f[:, 1:3], 0.0, atol=1e-12)
    speed = np.linalg.norm(f[:-1, 193:259].reshape(-1, 22, 3), axis=-1)
    np.testing.assert_allclose(speed, speed[:1].repeat(len(speed), 0), atol=1e-12)


def test_features_of_a_straight_glide_follow_the_layout():
    # The rest pose (every bone along HumanML3D's raw direction) gliding forward (+Z) at
    # 0.06 m/frame (1.2 m/s) for 10 frames, then standing still for 10.
    rest = _rest_y_up()
    z = np.concatenate([0.06 * np.arange(10), np.full(10, 0.54)])
    p = rest[None] + z[:, None, None] * np.array([0.0, 0.0, 1.0])
    f = hml263.encode_263(p)
    np.testing.assert_allclose(f[:, 0], 0.0, atol=1e-12)  # facing +Z all the time
    np.testing.assert_allclose(f[:9, 1:3], [[0.0, 0.06]] * 9, atol=1e-12)
    np.testing.assert_allclose(f[10:, 1:3], 0.0, atol=1e-12)
    np.testing.assert_allclose(f[:, 3], rest[0, 1])
    ric = (rest[1:] - rest[0] * np.array([1.0, 0.0, 1.0])).ravel()
    np.testing.assert_allclose(f[:, 4:67], np.tile(ric, (20, 1)), atol=1e-12)
    # Rest pose: every local rotation is the identity, whose 6D form is (1, 0, 0, 0, 1, 0).
    np.testing.assert_allclose(f[:, 67:193], np.tile([1.0, 0, 0, 0, 1, 0], (20, 21)), atol=1e-12)
    np.testing.assert_allclose(f[:9, 193:259], np.tile([0.0, 0.0, 0.06], (9, 22)), atol=1e-12)
    # Contacts: 0.06^2 = 0.0036 > 0.002 while gliding; standing still is contact.
    np.testing.assert_array_equal(f[:9, 259:], 0.0)
    np.testing.assert_array_equal(f[10:, 259:], 1.0)


def test_encoder_keeps_every_frame_including_single_frame_clips():
    p = _rest_y_up()[None]
    f = hml263.encode_263(p)
    assert f.shape == (1, 263)
    np.testing.assert_allclose(hml263.decode_263(f), p - p[0, 0] * np.array([1.0, 0.0, 1.0]), atol=1e-12)


# ------------------------------------------------------------------------------------ files
def test_hml_joints_read_dump_is_exact(tmp_path):
    src = _need(RHYTHMIC_JOINTS / "beataware_pca__balanced_2.5_2.5__sample_mJB0_00.npy")
    head = src.read_bytes()[:4096]
    assert hml_joints.sniff(src, head) and not hml263.sniff(src, head)
    (m,) = hml_joints.read(src, ReadOptions())
    raw = np.load(src)
    assert m.fps == 20.0 and m.num_frames == 196 and m.skeleton.names == HML_JOINT_NAMES
    assert m.meta["format"] == "hml-joints" and m.meta["dtype"] == "float32"
    # Y-up (x, y, z) -> Z-up (x, -z, y)
    np.testing.assert_array_equal(m.positions[..., 2], raw[..., 1])
    np.testing.assert_array_equal(m.positions[..., 1], -raw[..., 2])
    files = hml_joints.dump([m], tmp_path / "out.npy", WriteOptions())
    assert list(files) == [tmp_path / "out.npy"]
    assert files[tmp_path / "out.npy"] == src.read_bytes()  # bit-exact


def test_hml_joints_float64_and_several_clips(tmp_path):
    p = np.random.default_rng(1).normal(size=(7, 22, 3))
    src = tmp_path / "j.npy"
    np.save(src, p)
    (m,) = hml_joints.read(src, ReadOptions())
    files = hml_joints.dump([m, m.slice(0, 3)], tmp_path / "o.npy", WriteOptions())
    assert sorted(f.name for f in files) == ["o_000.npy", "o_001.npy"]
    np.testing.assert_array_equal(np.load(io.BytesIO(files[tmp_path / "o_000.npy"])), p)
    np.testing.assert_array_equal(np.load(io.BytesIO(files[tmp_path / "o_001.npy"])), p[:3])


def test_writers_resample_to_20_fps_and_refuse_other_skeletons(tmp_path):
    clip = _mdm_clips()[1][:41]
    z_up = clip @ Y_UP_TO_Z_UP.T
    m40 = Motion.from_positions(hml22_skeleton(z_up), 40.0, z_up)
    out = np.load(io.BytesIO(hml_joints.dump([m40], tmp_path / "a.npy", WriteOptions())[tmp_path / "a.npy"]))
    assert out.shape == (21, 22, 3)
    np.testing.assert_allclose(out, clip[::2], atol=1e-6)
    other = Motion.from_positions(Skeleton(("a", "b"), [-1, 0], np.zeros((2, 3))), 20.0, np.zeros((3, 2, 3)))
    with pytest.raises(UsageError, match="22 SMPL joints"):
        hml_joints.dump([other], tmp_path / "b.npy", WriteOptions())
    with pytest.raises(UsageError, match="22 SMPL joints"):
        hml263.dump([other], tmp_path / "b.npy", WriteOptions())


def test_hml263_read_dump_read(tmp_path):
    src = _need(RHYTHMIC / "v2_pca__balanced_2.5_2.5__sample_mHO0_00.npy")
    head = src.read_bytes()[:4096]
    assert hml263.sniff(src, head) and not hml_joints.sniff(src, head)
    (m,) = hml263.read(src, ReadOptions())
    ref = np.load(RHYTHMIC_JOINTS / src.name)
    np.testing.assert_allclose(from_z_up(m.positions, "y"), ref, atol=1e-5)
    # Unchanged positions: the model's own features are written back, byte for byte.
    out = tmp_path / "f.npy"
    files = hml263.dump([m], out, WriteOptions())
    assert files[out] == src.read_bytes()
    # Changed positions: re-encoded, and they decode to the new positions.
    lifted = m.replace(positions=m.positions + np.array([0.0, 0.0, 0.05]))
    out.write_bytes(hml263.dump([lifted], out, WriteOptions())[out])
    (back,) = hml263.read(out, ReadOptions())
    assert np.abs(back.positions - lifted.positions).max() < 1e-4
    assert not np.array_equal(np.load(out), np.load(src))


def test_hml263_normalisation_options(tmp_path):
    src = _need(RHYTHMIC / "beataware_pca__text_heavy_5.0_1.0__sample_mWA0_00.npy")
    mean_p, std_p = _need(NORM / "t2m_mean.npy"), _need(NORM / "t2m_std.npy")
    mean, std = np.load(mean_p), np.load(std_p)
    normed = tmp_path / "normed.npy"
    np.save(normed, ((np.load(src) - mean) / std).astype(np.float32))
    (plain,) = hml263.read(src, ReadOptions())
    (m,) = hml263.read(normed, ReadOptions(mean=str(mean_p), std=str(std_p)))
    assert m.meta["normalised"] is True
    assert np.abs(m.positions - plain.positions).max() < 1e-4
    out = tmp_path / "o.npy"
    data = hml263.dump([plain.replace(meta={})], out, WriteOptions(mean=str(mean_p), std=str(std_p)))[out]
    written = np.load(io.BytesIO(data)).astype(float)
    np.testing.assert_allclose(written * std + mean, hml263.encode_263(from_z_up(plain.positions, "y")), atol=2e-5)
    with pytest.raises(UsageError, match="both"):
        hml263.read(src, ReadOptions(mean=str(mean_p)))
    bad = tmp_path / "bad_mean.npy"
    np.save(bad, np.zeros(262))
    with pytest.raises(InputError, match="bad_mean.npy.*263"):
        hml263.read(src, ReadOptions(mean=str(bad), std=str(std_p)))
    zero = tmp_path / "zero_std.npy"
    np.save(zero, np.zeros(263))
    with pytest.raises(InputError, match="zero_std.npy.*positive"):
        hml263.read(src, ReadOptions(mean=str(mean_p), std=str(zero)))


# ------------------------------------------------------------------------------------ bad input
class _Boom:
    """Unpickling this runs a shell command (the marker proves whether it ran)."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        import os

        return (os.system, (f"touch {self.marker}",))


def _npy(path: Path, arr, allow_pickle: bool = False) -> Path:
    np.save(path, arr, allow_pickle=allow_pickle)
    return path


def _bad_files(tmp: Path, good_shape: tuple[int, ...]) -> dict[str, tuple[Path, str]]:
    rng = np.random.default_rng(2)
    good = rng.normal(size=good_shape).astype(np.float32)
    full = _npy(tmp / "full.npy", good).read_bytes()
    cases: dict[str, tuple[Path, str]] = {}

    def put(name: str, data: bytes, match: str) -> None:
        p = tmp / f"{name}.npy"
        p.write_bytes(data)
        cases[name] = (p, match)

    put("empty", b"", "empty")
    put("truncated", full[: len(full) - 100], "truncated")
    put("header_only", full[:60], "header|truncated")
    put("not_npy", b"pelvis,left_hip\n1,2\n", "not a .npy")
    wrong = (good_shape[0], 21, 3) if len(good_shape) == 3 else (good_shape[0], 262)
    put("wrong_shape", _npy(tmp / "w.npy", np.zeros(wrong, np.float32)).read_bytes(), "shape")
    put("strings", _npy(tmp / "s.npy", np.full(good_shape, "a")).read_bytes(), "dtype")
    nan = good.copy()
    nan[3, 4] = np.nan
    put("nan", _npy(tmp / "n.npy", nan).read_bytes(), "non-finite")
    inf = good.copy()
    inf[-1, 0] = -np.inf
    put("inf", _npy(tmp / "i.npy", inf).read_bytes(), "non-finite")
    obj = np.empty(good_shape[:1], dtype=object)
    obj[:] = [_Boom(tmp / "MARKER")] * good_shape[0]
    put("objects", _npy(tmp / "o.npy", obj, allow_pickle=True).read_bytes(), "objects")
    return cases


@pytest.mark.parametrize("fmt,shape", [(hml_joints, (12, 22, 3)), (hml263, (12, 263))])
def test_bad_input_raises_input_error_naming_the_file(tmp_path, fmt, shape):
    cases = _bad_files(tmp_path, shape)
    for name, (path, match) in cases.items():
        with pytest.raises(InputError, match=match) as e:
            fmt.read(path, ReadOptions())
        assert str(path) in str(e.value), name
        assert "\n" not in str(e.value)
    assert not (tmp_path / "MARKER").exists()  # object payloads are never unpickled here
    missing = tmp_path / "missing.npy"
    with pytest.raises(InputError, match="no such file"):
        fmt.read(missing, ReadOptions())
