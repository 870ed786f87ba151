"""physproj's npz format: lossless, deterministic, validated."""

from __future__ import annotations

import io
import json
import zipfile
from pathlib import Path

import numpy as np
import pytest

import physproj.io as pio
from physproj.errors import InputError, UsageError
from physproj.io import deepmimic as dm
from physproj.io import npz
from physproj.io.common import ReadOptions, WriteOptions
from physproj.io.humanoid3d import humanoid3d
from physproj.motion import Motion, Skeleton
from physproj.rotations import quat_normalize

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "deepmimic"


def skeleton() -> Skeleton:
    return Skeleton(
        ("hips", "spine", "head", "l_leg", "l_toe_end"),
        [-1, 0, 1, 0, 3],
        [[0, 0, 0.9], [0, 0, 0.2], [0, 0, 0.3], [0, 0.1, -0.4], [0.1, 0, -0.4]],
        [False, False, False, False, True],
    )


def rot_motion(seed: int = 0, T: int = 7, **kw) -> Motion:
    rng = np.random.default_rng(seed)
    q = quat_normalize(rng.normal(size=(T, 5, 4)))
    meta = {
        "format": "bvh",
        "up": "y",
        "unit_scale": 0.01,
        "channels": {"hips": ["Xposition", "Yposition", "Zposition", "Zrotation", "Yrotation", "Xrotation"],
                     "spine": ["Zrotation", "Xrotation", "Yrotation"]},
        "euler_orders": np.array(["ZYX", "ZXY"]),
        "rest": rng.normal(size=(2, 3)),
        "index": np.int64(2),
        "scale": np.float32(0.5),
        "flags": np.array([True, False]),
        "pair": (1, 2),
        "source": Path("/tmp/a.bvh"),
        "empty": np.zeros((0, 3)),
        "nothing": None,
        "inf": float("inf"),
    }
    return Motion.from_rotations(skeleton(), 30.0, rng.normal(size=(T, 3)), q, meta=meta, **kw)


def roundtrip(m: Motion, tmp_path: Path, name: str = "clip.npz") -> Motion:
    files = npz.dump([m], tmp_path / name, WriteOptions())
    assert list(files) == [tmp_path / name]
    (tmp_path / name).write_bytes(files[tmp_path / name])
    (m2,) = npz.read(tmp_path / name, ReadOptions())
    return m2


def assert_same(a: Motion, b: Motion) -> None:
    assert a.skeleton == b.skeleton and np.array_equal(a.skeleton.offsets, b.skeleton.offsets)
    assert a.fps == b.fps
    for k in ("positions", "root_pos", "rotations", "translations", "qpos"):
        x, y = getattr(a, k), getattr(b, k)
        assert (x is None) == (y is None), k
        if x is not None:
            assert np.array_equal(x, y), k
    assert a.qpos_fps == b.qpos_fps and a.mjcf == b.mjcf


# ================================================================== round trips
def test_rotation_motion_round_trip_exact(tmp_path):
    m = rot_motion()
    m2 = roundtrip(m, tmp_path)
    assert_same(m, m2)
    meta = m2.meta
    assert meta["channels"] == m.meta["channels"] and list(meta["channels"]) == ["hips", "spine"]
    for k in ("euler_orders", "rest", "flags", "empty"):
        assert isinstance(meta[k], np.ndarray) and meta[k].dtype == m.meta[k].dtype
        assert np.array_equal(meta[k], m.meta[k])
    assert meta["index"] == 2 and meta["scale"] == 0.5 and meta["pair"] == [1, 2]
    assert meta["source"] == "/tmp/a.bvh" and meta["nothing"] is None and meta["inf"] == float("inf")


def test_translations_qpos_mjcf_round_trip(tmp_path):
    rng = np.random.default_rng(1)
    base = rot_motion(T=5)
    tr = rng.normal(size=(5, 5, 3))
    # a stored model must compile with qpos's width (nq = 7 + 28 hinges = 35)
    hinges = "".join(f'<body><joint type="hinge"/><geom size="0.1"/>' for _ in range(28)) + "</body>" * 28
    mjcf = f'<mujoco model="h\u00e9"><worldbody><body><freejoint/><geom size="0.1"/>{hinges}</body></worldbody></mujoco>'
    m = Motion.from_rotations(base.skeleton, 30, base.root_pos, base.rotations, tr, base.meta,
                              qpos=rng.normal(size=(11, 35)), qpos_fps=60.0, mjcf=mjcf)
    m2 = roundtrip(m, tmp_path)
    assert_same(m, m2)
    assert m2.mjcf == mjcf and m2.qpos.shape == (11, 35)
    # one that does not is refused on reading, naming the file
    bad = m.replace(mjcf='<mujoco model="x"><worldbody/></mujoco>')
    (tmp_path / "bad.npz").write_bytes(npz.dump([bad], tmp_path / "bad.npz", WriteOptions())[tmp_path / "bad.npz"])
    with pytest.raises(InputError, match="bad.npz: qpos has 35 columns but the stored mjcf's model has nq = 0"):
        npz.read(tmp_path / "bad.npz", ReadOptions())


def test_position_only_round_trip(tmp_path):
    rng = np.random.default_rng(2)
    m = Motion.from_positions(skeleton(), 20.0, rng.normal(size=(9, 5, 3)), meta={"format": "mdm", "text": "a hop"})
    files = npz.dump([m], tmp_path / "p.npz")
    with np.load(io.BytesIO(files[tmp_path / "p.npz"]), allow_pickle=False) as z:
        assert "rotations" not in z.files and "root_pos" not in z.files
    m2 = roundtrip(m, tmp_path, "p.npz")
    assert_same(m, m2)
    assert m2.rotations is None and m2.meta == {"format": "mdm", "text": "a hop"}


def test_keys_and_loadable_without_pickle(tmp_path):
    m = rot_motion(qpos=np.zeros((3, 4)), qpos_fps=100.0, mjcf="<mujoco/>")
    data = npz.encode(m)
    with np.load(io.BytesIO(data), allow_pickle=False) as z:
        assert z.files == ["npz_version", "joint_names", "parents", "offsets", "end_site", "fps", "positions",
                           "root_pos", "rotations", "qpos", "qpos_fps", "mjcf", "meta_json"]
        assert z["joint_names"].dtype.kind == "U" and z["joint_names"].tolist() == list(m.skeleton.names)
        assert z["rotations"].shape == (7, 5, 4) and z["offsets"].dtype == np.float64
        assert z["mjcf"].shape == () and str(z["mjcf"]) == "<mujoco/>"
        assert json.loads(str(z["meta_json"]))["format"] == "bvh"


def test_deterministic_bytes(tmp_path):
    a, b = npz.encode(rot_motion(4)), npz.encode(rot_motion(4))
    assert a == b
    assert npz.encode(rot_motion(5)) != a
    # equal content from another construction path (copies, non-contiguous input) -> equal bytes
    m = rot_motion(4)
    m_copy = Motion(m.skeleton, m.fps, np.asfortranarray(m.positions), m.root_pos.copy(), m.rotations[::1].copy(),
                    meta=dict(m.meta))
    assert npz.encode(m_copy) == a
    with zipfile.ZipFile(io.BytesIO(a)) as zf:
        assert all(i.date_time == (1980, 1, 1, 0, 0, 0) for i in zf.infolist())
        assert zf.testzip() is None
    # and via the registry's atomic writer, twice
    p1, p2 = tmp_path / "one.npz", tmp_path / "two.npz"
    pio.save([rot_motion(4)], p1, format="npz")
    pio.save([rot_motion(4)], p2, format="npz")
    assert p1.read_bytes() == p2.read_bytes() == a
    (m2,) = pio.load(p1, format="npz")
    assert_same(m, m2)


def test_multi_clip_naming():
    files = npz.dump([rot_motion(0), rot_motion(1), rot_motion(2)], Path("out/NAME.npz"))
    assert list(files) == [Path("out/NAME_000.npz"), Path("out/NAME_001.npz"), Path("out/NAME_002.npz")]
    assert list(npz.dump([rot_motion(0)], Path("out/NAME.npz"))) == [Path("out/NAME.npz")]
    with pytest.raises(UsageError):
        npz.dump([], Path("x.npz"))


def test_deepmimic_survives_npz(tmp_path):
    """A DeepMimic clip saved to npz and read back writes the same DeepMimic file."""
    p = DATA / "humanoid3d_cartwheel.txt"
    if not p.is_file():
        pytest.skip(f"{p} not found: shared data absent")
    (m,) = dm.read(p, ReadOptions())
    m2 = roundtrip(m, tmp_path)
    assert_same(m, m2)
    assert m2.meta == m.meta
    assert dm.dump([m2], Path("c.txt")) == dm.dump([m], Path("c.txt"))


def test_deepmimic_synthetic_survives_npz(tmp_path):
    frames = [[0.05, 0, 0.9, 0] + [1, 0, 0, 0] * 4 + [-0.5] + [1, 0, 0, 0] * 2 + [0.3]
              + [1, 0, 0, 0] + [-0.2] + [1, 0, 0, 0] * 2 + [1.0]] * 3
    m = dm.parse({"Loop": "wrap", "RightJoints": [3, 4], "Frames": frames}, "s.txt", humanoid3d())
    m2 = roundtrip(m, tmp_path)
    assert dm.encode(m2) == dm.encode(m)


def test_sniff(tmp_path):
    data = npz.encode(rot_motion())
    assert npz.sniff(tmp_path / "x.npz", data[:4096])
    buf = io.BytesIO()
    np.savez(buf, a=np.zeros(3))
    assert npz.sniff(tmp_path / "y.npz", buf.getvalue()[:4096])
    assert not npz.sniff(tmp_path / "z.npz", b"\x93NUMPY\x01\x00")
    assert not npz.sniff(tmp_path / "w.npz", b'{"Frames": []}')


# ================================================================== bad inputs
def entries(m: Motion) -> dict[str, np.ndarray]:
    with np.load(io.BytesIO(npz.encode(m)), allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def write_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    path.write_bytes(buf.getvalue())


def _drop(k):
    return lambda e: {x: v for x, v in e.items() if x != k}


def _set(k, v):
    return lambda e: {**e, k: v(e) if callable(v) else v}


BAD = [
    ("missing_names", _drop("joint_names"), "missing joint_names"),
    ("missing_positions", _drop("positions"), "missing positions"),
    ("rot_without_root", _drop("root_pos"), "both be present"),
    ("positions_J", _set("positions", lambda e: e["positions"][:, :4]), r"positions has shape \(7, 4, 3\)"),
    ("rotations_T", _set("rotations", lambda e: e["rotations"][:5]), r"rotations has shape \(5, 5, 4\)"),
    ("offsets_shape", _set("offsets", lambda e: e["offsets"][:, :2]), "offsets has shape"),
    ("parents_len", _set("parents", lambda e: e["parents"][:3]), "parents must be"),
    ("parents_order", _set("parents", np.array([-1, 2, 0, 0, 3])), "bad skeleton"),
    ("names_dtype", _set("joint_names", np.arange(5)), "joint_names must be"),
    ("end_site_dtype", _set("end_site", np.zeros(5)), "end_site must be"),
    ("nan_positions", _set("positions", lambda e: np.where(np.arange(3) == 1, np.nan, e["positions"])),
     "positions holds non-finite"),
    ("inf_rotations", _set("rotations", lambda e: np.full_like(e["rotations"], np.inf)), "rotations holds non-finite"),
    ("zero_quat", _set("rotations", lambda e: np.zeros_like(e["rotations"])), "zero quaternion"),
    ("fps_zero", _set("fps", np.array(0.0)), "fps must be positive"),
    ("fps_text", _set("fps", np.array("30")), "fps is not a float array"),
    ("no_frames", _set("positions", np.zeros((0, 5, 3))), "no frames"),
    ("meta_bad", _set("meta_json", np.array("{oops")), "meta_json is not valid"),
    ("meta_list", _set("meta_json", np.array("[1]")), "meta_json is not valid"),
    ("mjcf_bytes", _set("mjcf", np.array(b"<mujoco/>")), "mjcf is not a unicode string"),
    ("qpos_1d", _set("qpos", np.zeros(4)), "qpos has shape"),
    ("version", _set("npz_version", np.array(99)), "newer"),
]


@pytest.mark.parametrize("name, edit, needle", BAD, ids=[b[0] for b in BAD])
def test_bad_npz_contents(tmp_path, name, edit, needle):
    p = tmp_path / f"{name}.npz"
    write_npz(p, edit(entries(rot_motion())))
    with pytest.raises(InputError, match=needle) as e:
        npz.read(p, ReadOptions())
    assert str(p) in str(e.value)


def test_object_array_refused(tmp_path):
    p = tmp_path / "pickled.npz"
    e = entries(rot_motion())
    e["meta_json"] = np.array([{"evil": 1}], dtype=object)
    write_npz(p, e)
    with pytest.raises(InputError, match="object array") as err:
        npz.read(p, ReadOptions())
    assert str(p) in str(err.value)


@pytest.mark.parametrize(
    "content, needle",
    [
        (b"hello, not a zip", "not a zip archive"),
        (b"\x93NUMPY\x01\x00v\x00{'descr': '<f8', 'fortran_order': False, 'shape': (1,), }", "single .npy"),
        (b"", "empty"),
        ("truncated", "corrupt or truncated"),
        ("flipped", "corrupt or truncated"),
    ],
)
def test_not_an_npz(tmp_path, content, needle):
    p = tmp_path / "broken.npz"
    good = npz.encode(rot_motion())
    if content == "truncated":
        content = good[: len(good) // 2]
    elif content == "flipped":
        b = bytearray(good)
        i = b.find(b"positions.npy") + 400  # inside the positions data: CRC mismatch
        b[i] ^= 0xFF
        content = bytes(b)
    p.write_bytes(content)
    with pytest.raises(InputError, match=needle) as e:
        npz.read(p, ReadOptions())
    assert str(p) in str(e.value)


@pytest.mark.parametrize("rel", ["bvh/cmu/131_03.bvh", "mdm/results/running_in_circle.npy"])
def test_other_formats_survive_npz(tmp_path, rel):
    """A BVH / MDM clip saved to npz and read back writes its own format byte for byte the same."""
    src = DATA.parent / rel
    if not src.is_file():
        pytest.skip(f"{src} not found: shared data absent")
    fmt = "bvh" if src.suffix == ".bvh" else "mdm"
    try:
        pio.format_module(fmt)
    except ImportError:
        pytest.skip(f"the {fmt} format module is not available")
    (m, *_) = pio.load(src, format=fmt)
    (m2,) = pio.load(pio.save([m], tmp_path / "x.npz", format="npz")[0], format="npz")
    out = tmp_path / f"back{src.suffix}"
    assert pio.dump([m2], out, fmt) == pio.dump([m], out, fmt)
