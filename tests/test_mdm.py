"""MDM results.npy: safe unpickling, reading, writing, bad input."""

from __future__ import annotations

import io
import os
import pickle
import subprocess
from pathlib import Path

import numpy as np
import pytest

import physproj.io as pio
from physproj.errors import InputError
from physproj.io import hml263, hml_joints, mdm
from physproj.io.common import ReadOptions, WriteOptions
from physproj.io.safe_pickle import RestrictedUnpickler, load_npy, safe_loads
from physproj.motion import Motion
from physproj.skeletons import HML_JOINT_NAMES, hml22_skeleton
from physproj.units import from_z_up

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
RESULTS = DATA / "mdm" / "results"


def _need(path: Path) -> Path:
    if not path.exists():
        pytest.skip(f"{path} not found: shared data absent")
    return path


def _trusted_load(data: bytes) -> dict:
    """numpy's own loader, for files this test wrote itself."""
    return np.load(io.BytesIO(data), allow_pickle=True).item()


def _save_obj(path: Path, obj) -> Path:
    arr = np.empty((), dtype=object)
    arr[()] = obj
    np.save(path, arr, allow_pickle=True)
    return path


def _assert_same_value(a, b, key):
    assert type(a) is type(b), key
    if isinstance(a, np.ndarray):
        assert a.dtype == b.dtype and a.shape == b.shape, key
        np.testing.assert_array_equal(a, b, err_msg=key)
    else:
        assert a == b, key


# ------------------------------------------------------------------------------------ reading
def test_read_running_in_circle():
    src = _need(RESULTS / "running_in_circle.npy")
    assert mdm.sniff(src, src.read_bytes()[:4096])
    assert not hml_joints.sniff(src, src.read_bytes()[:4096]) and not hml263.sniff(src, src.read_bytes()[:4096])
    ref = np.load(src, allow_pickle=True).item()  # trusted test data
    (m,) = mdm.read(src, ReadOptions())
    assert m.fps == 20.0 and m.num_frames == 196 and m.skeleton.names == HML_JOINT_NAMES
    assert m.meta["text"] == "A person is running in circle" and m.meta["index"] == 0
    assert m.meta["padded_frames"] == 196
    assert set(m.meta["mdm"]) == {"text", "lengths", "hint", "num_samples", "num_repetitions"}
    pos_y = ref["motion"][0].transpose(2, 0, 1)
    np.testing.assert_array_equal(from_z_up(m.positions, "y"), pos_y)
    np.testing.assert_array_equal(m.positions[..., 2], pos_y[..., 1])  # Y-up -> Z-up
    # The same file through the registry, by name.
    (m2,) = pio.load(src, format="mdm")
    np.testing.assert_array_equal(m2.positions, m.positions)


def test_read_repetitions_and_trim_to_lengths(tmp_path):
    src = _need(RESULTS / "toolbox_x3.npy")
    ms = mdm.read(src, ReadOptions())
    assert [m.meta["index"] for m in ms] == [0, 1, 2] and all(m.num_frames == 60 for m in ms)
    assert all(m.meta["text"].startswith("the person walked forward") for m in ms)
    # Clips shorter than the padded length are trimmed; the padding survives a rewrite.
    rng = np.random.default_rng(0)
    motion = rng.normal(size=(2, 22, 3, 50)).astype(np.float32)
    d = {"motion": motion, "text": ["a", "b"], "lengths": np.array([30, 50]), "num_samples": 2, "num_repetitions": 1}
    p = _save_obj(tmp_path / "results.npy", d)
    a, b = mdm.read(p, ReadOptions())
    assert (a.num_frames, b.num_frames) == (30, 50) and (a.meta["text"], b.meta["text"]) == ("a", "b")
    np.testing.assert_array_equal(from_z_up(a.positions, "y"), motion[0, :, :, :30].transpose(2, 0, 1))
    out = _trusted_load(mdm.dump([a, b], tmp_path / "o.npy", WriteOptions())[tmp_path / "o.npy"])
    np.testing.assert_array_equal(out["motion"], motion)
    np.testing.assert_array_equal(out["lengths"], [30, 50])
    # A shortened clip: lengths follow, padding holds the clip's last frame.
    out = _trusted_load(mdm.dump([a.slice(0, 20), b], tmp_path / "o.npy", WriteOptions())[tmp_path / "o.npy"])
    assert out["motion"].shape == (2, 22, 3, 50) and out["lengths"].tolist() == [20, 50]
    np.testing.assert_array_equal(out["motion"][0, :, :, :20], motion[0, :, :, :20])
    np.testing.assert_array_equal(out["motion"][0, :, :, 20:], np.repeat(motion[0, :, :, 19:20], 30, axis=2))


@pytest.mark.parametrize("name", ["running_in_circle.npy", "toolbox_x3.npy"])
def test_read_dump_read_preserves_every_key_and_value(tmp_path, name):
    src = _need(RESULTS / name)
    orig = np.load(src, allow_pickle=True).item()  # trusted test data
    ms = mdm.read(src, ReadOptions())
    data = pio.dump(ms, tmp_path / "out.npy", "mdm")[tmp_path / "out.npy"]
    back = _trusted_load(data)  # loadable by numpy's own np.load(allow_pickle=True).item()
    assert list(back) == list(orig)
    for k in orig:
        _assert_same_value(back[k], orig[k], k)
    (tmp_path / "out.npy").write_bytes(data)
    ms2 = mdm.read(tmp_path / "out.npy", ReadOptions())
    assert len(ms2) == len(ms)
    for m, m2 in zip(ms, ms2):
        np.testing.assert_array_equal(m2.positions, m.positions)
        assert m2.meta["text"] == m.meta["text"] and m2.meta["index"] == m.meta["index"]


def test_dump_of_motions_from_elsewhere(tmp_path):
    rng = np.random.default_rng(3)
    clips = [rng.normal(size=(n, 22, 3)) for n in (12, 7)]
    ms = [Motion.from_positions(hml22_skeleton(c), 20.0, c, meta={"format": "hml-joints"}) for c in clips]
    out = _trusted_load(mdm.dump(ms, tmp_path / "r.npy", WriteOptions())[tmp_path / "r.npy"])
    assert out["motion"].shape == (2, 22, 3, 12) and out["motion"].dtype == np.float32
    assert out["lengths"].tolist() == [12, 7] and out["num_samples"] == 2 and out["num_repetitions"] == 1
    np.testing.assert_allclose(out["motion"][1, :, :, :7], from_z_up(clips[1], "y").transpose(1, 2, 0), atol=1e-6)


# ------------------------------------------------------------------------------------ safety
class _Evil:
    def __init__(self, func, args):
        self.func, self.args = func, args

    def __reduce__(self):
        return (self.func, self.args)


def _evil_results(tmp_path: Path, func, args, where: str = "value") -> Path:
    payload = _Evil(func, args)
    if where == "value":
        d = {"motion": np.zeros((1, 22, 3, 4), np.float32), "text": ["x"], "lengths": np.array([4]), "evil": payload}
    else:  # inside the list of prompts
        d = {"motion": np.zeros((1, 22, 3, 4), np.float32), "text": [payload], "lengths": np.array([4])}
    return _save_obj(tmp_path / f"evil_{where}.npy", d)


@pytest.mark.parametrize("where", ["value", "text"])
def test_malicious_pickle_is_refused_and_not_run(tmp_path, where):
    marker = tmp_path / "MARKER"
    p = _evil_results(tmp_path, os.system, (f"touch {marker}",), where)
    # The payload is live: numpy's own loader would run the command.
    with open(p, "rb") as fh:
        np.lib.format.read_magic(fh)
        np.lib.format.read_array_header_1_0(fh)
        pickle.loads(fh.read())
    assert marker.exists()
    marker.unlink()
    with pytest.raises(InputError, match=r"refusing to unpickle (posix|os)\.system") as e:
        mdm.read(p, ReadOptions())
    assert str(p) in str(e.value)
    assert not marker.exists()
    with pytest.raises(InputError, match="refusing to unpickle"):
        pio.load(p, format="mdm")
    assert not marker.exists()


@pytest.mark.parametrize(
    "func,args,name",
    [
        (eval, ("1+1",), "builtins.eval"),
        (subprocess.Popen, (["true"],), "subprocess.Popen"),
        (getattr, ("abc", "upper"), "builtins.getattr"),
        (np.load, ("x.npy",), "numpy.load"),
    ],
)
def test_other_dangerous_globals_are_refused(tmp_path, func, args, name):
    p = _evil_results(tmp_path, func, args)
    with pytest.raises(InputError, match=f"refusing to unpickle {name}"):
        mdm.read(p, ReadOptions())


def test_restricted_unpickler_allows_plain_values_and_arrays():
    obj = {
        "a": np.arange(6, dtype=np.int16).reshape(2, 3),
        "f": np.float32(1.5),
        "l": [1, 2.5, "s", None, True, (1, 2)],
        "set": {1, 2},
        "c": 1 + 2j,
        "b": b"xy",
        "o": np.array([None, [1]], dtype=object),
        "u": np.array(["ab", "c"]),
    }
    for proto in (2, 3, 4, 5):
        got = safe_loads(pickle.dumps(obj, protocol=proto), "mem")
        assert got.keys() == obj.keys()
        np.testing.assert_array_equal(got["a"], obj["a"])
        assert got["f"] == np.float32(1.5) and got["l"] == obj["l"] and got["set"] == {1, 2}
        assert got["c"] == 1 + 2j and got["b"] == b"xy" and list(got["u"]) == ["ab", "c"]
    # Direct calls to ndarray (allocation out of nothing) are not part of a legitimate pickle.
    bad = pickle.dumps(_Evil(np.ndarray, ((10**6,),)))
    with pytest.raises(InputError, match="malformed"):
        safe_loads(bad, "mem")
    assert issubclass(RestrictedUnpickler, pickle.Unpickler)


# ------------------------------------------------------------------------------------ bad input
def _bad_cases(tmp: Path) -> dict[str, tuple[Path, str]]:
    good = {"motion": np.zeros((2, 22, 3, 10), np.float32), "text": ["a", "b"], "lengths": np.array([10, 8])}
    cases: dict[str, tuple[Path, str]] = {}

    def obj(name: str, value, match: str) -> None:
        cases[name] = (_save_obj(tmp / f"{name}.npy", value), match)

    obj("list", [1, 2, 3], "list, not an MDM results dict")
    obj("no_motion", {"text": ["a"], "lengths": np.array([3])}, "no 'motion' key")
    obj("motion_shape", {**good, "motion": np.zeros((2, 21, 3, 10), np.float32)}, r"\(N, 22, 3, T\)")
    obj("motion_3d", {**good, "motion": np.zeros((22, 3, 10), np.float32)}, r"\(N, 22, 3, T\)")
    obj("motion_strings", {**good, "motion": np.full((2, 22, 3, 10), "x")}, "dtype")
    obj("motion_list", {**good, "motion": [[1.0]]}, "not an array")
    obj("lengths_too_long", {**good, "lengths": np.array([10, 11])}, "outside 1..10")
    obj("lengths_zero", {**good, "lengths": np.array([0, 10])}, "outside 1..10")
    obj("lengths_count", {**good, "lengths": np.array([10])}, "expected \\(2,\\)")
    nan = good["motion"].copy()
    nan[1, 5, 1, 3] = np.nan
    obj("nan", {**good, "motion": nan}, "non-finite")
    inf = good["motion"].copy()
    inf[0, 0, 0, 0] = np.inf
    obj("inf", {**good, "motion": inf}, "non-finite")
    arr1 = np.empty((2,), dtype=object)
    arr1[:] = [good, good]
    cases["object_vector"] = (tmp / "object_vector.npy", "shape \\(2,\\)")
    np.save(cases["object_vector"][0], arr1, allow_pickle=True)
    cases["floats"] = (tmp / "floats.npy", "not an MDM results file")
    np.save(cases["floats"][0], np.zeros((5, 22, 3), np.float32))
    full = _save_obj(tmp / "full.npy", good).read_bytes()
    for name, data, match in (
        ("empty", b"", "empty"),
        ("truncated", full[: len(full) // 2], "truncated|malformed"),
        ("header_only", full[:40], "header"),
        ("garbage", b"\x93NUMPY\x01\x00" + b"\xff" * 50, "header"),
        ("not_npy", b"{'motion': 1}", "not a .npy"),
    ):
        p = tmp / f"{name}.npy"
        p.write_bytes(data)
        cases[name] = (p, match)
    return cases


def test_bad_input_raises_input_error_naming_the_file(tmp_path):
    for name, (path, match) in _bad_cases(tmp_path).items():
        with pytest.raises(InputError, match=match) as e:
            mdm.read(path, ReadOptions())
        msg = str(e.value)
        assert str(path) in msg and "\n" not in msg, name


def test_load_npy_refuses_objects_unless_asked(tmp_path):
    marker = tmp_path / "MARKER"
    p = _evil_results(tmp_path, os.system, (f"touch {marker}",))
    with pytest.raises(InputError, match="dtype object"):
        load_npy(p, p.read_bytes(), allow_objects=False)
    assert not marker.exists()


def test_format_detection_by_content(tmp_path):
    src = _need(RESULTS / "running_in_circle.npy")
    joints = tmp_path / "joints.npy"
    np.save(joints, np.zeros((5, 22, 3), np.float32))
    feats = tmp_path / "feats.npy"
    np.save(feats, np.zeros((5, 263), np.float32))
    try:
        found = [pio.detect_format(p) for p in (src, joints, feats)]
    except ImportError as e:  # another format module of the registry is missing
        pytest.skip(f"format registry incomplete: {e}")
    assert found == ["mdm", "hml-joints", "hml263"]
