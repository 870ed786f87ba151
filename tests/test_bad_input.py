"""Hostile and broken inputs through the real CLI: ``physproj convert`` and ``physproj metrics``.

Every case is generated here (in ``tmp_path``) from the synthetic samples of
:mod:`physproj.io.samples`. For each one both commands must exit 2 with exactly one stderr line
that names the file and the problem, print no traceback, leave no output (not even a ``.part``
temporary) and leave the input's bytes and mtime untouched. Most cases run in-process through
:func:`physproj.cli.main` (warnings are errors there: in a real run a warning would be a second
stderr line); a subset runs as real subprocesses to prove the whole stack prints one line.
"""

from __future__ import annotations

import io
import json
import os
import pickle
import re
import shutil
import subprocess
import sys
import zipfile
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from physproj.cli import main
from physproj.errors import InputError
from physproj.io import load
from physproj.io.atomic import write_atomic
from physproj.io.samples import SAMPLE_BVH, hml_joints_y_up, sample_files

S = sample_files()
DIR, MISSING, FIFO = "<dir>", "<missing>", "<fifo>"


# ----------------------------------------------------------------------------------- builders
def _npy(arr, allow_pickle: bool = False) -> bytes:
    buf = io.BytesIO()
    np.save(buf, arr, allow_pickle=allow_pickle)
    return buf.getvalue()


def _obj(value) -> bytes:
    """A 0-d object array holding ``value``, as MDM saves its results."""
    a = np.empty((), dtype=object)
    a[()] = value
    return _npy(a, allow_pickle=True)


def _recon():
    """numpy's ``_reconstruct`` (``numpy.core`` or ``numpy._core`` by version), as its pickles name it."""
    return np.arange(2).__reduce__()[0]


class _Dtype:
    """Pickles to ``numpy.dtype(code)`` with the given ``__setstate__`` state."""

    def __init__(self, code: str, state: tuple):
        self.code, self.state = code, state

    def __reduce__(self):
        return (np.dtype, (self.code, False, True), self.state)


class _Array:
    """Pickles to ``_reconstruct(ndarray, (0,), b"b")`` with the given ``__setstate__`` state (or none)."""

    def __init__(self, state: tuple | None):
        self.state = state

    def __reduce__(self):
        base = (_recon(), (np.ndarray, (0,), b"b"))
        return base if self.state is None else (*base, self.state)


class _Exec:
    """Pickles to a call of ``func(*args)``: what a crafted results.npy does."""

    def __init__(self, func, *args):
        self.func, self.args = func, args

    def __reduce__(self):
        return (self.func, self.args)


def _marker_cmd(tmp: Path) -> str:
    return f"touch {tmp / 'PWNED'}"


def _results(**override) -> dict:
    j = hml_joints_y_up()
    d = {"motion": np.ascontiguousarray(np.stack([j, j]).transpose(0, 2, 3, 1)), "text": ["a", "b"],
         "lengths": np.array([6, 6])}
    d.update(override)
    return d


def _bvh(text: str) -> bytes:
    return text.encode()


def _bvh_rows(fn: Callable[[list[str]], list[str]]) -> bytes:
    head, rows = SAMPLE_BVH.split("Frame Time: 0.0333333\n")
    return (head + "Frame Time: 0.0333333\n" + "\n".join(fn(rows.splitlines())) + "\n").encode()


def _dm(fn: Callable[[dict], object]) -> bytes:
    d = json.loads(S["deepmimic"][1])
    return json.dumps(fn(d)).encode()


def _dm_set(row: int, col: int, value) -> Callable[[dict], dict]:
    def f(d):
        d["Frames"][row][col] = value
        return d

    return f


def _dm_durations(*durs) -> Callable[[dict], dict]:
    def f(d):
        rows = d["Frames"]
        while len(rows) < len(durs):
            rows.append(list(rows[-1]))
        for r, v in zip(rows, durs):
            r[0] = v
        return d

    return f


def _npz(**arrays) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def _npz_entries() -> dict[str, np.ndarray]:
    with np.load(io.BytesIO(S["npz"][1])) as z:
        return {k: z[k] for k in z.files}


def _npz_with(**changes) -> bytes:
    e = _npz_entries()
    e.update(changes)
    return _npz(**{k: v for k, v in e.items() if v is not None})


def _npz_huge_entry() -> bytes:
    """An npz whose positions.npy header declares 10**12 float64 values (8 TB) but holds none."""
    hdr = io.BytesIO()
    np.lib.format.write_array_header_1_0(hdr, {"descr": "<f8", "fortran_order": False, "shape": (10**12, 3, 3)})
    e = _npz_entries()
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for k, v in e.items():
            if k == "positions":
                zf.writestr("positions.npy", b"\x93NUMPY\x01\x00" + hdr.getvalue()[8:])
            else:
                b = io.BytesIO()
                np.lib.format.write_array(b, v)
                zf.writestr(f"{k}.npy", b.getvalue())
    return buf.getvalue()


def _garbage(n: int, seed: int) -> bytes:
    return np.random.default_rng(seed).integers(0, 256, n, dtype=np.uint8).tobytes()


def _nan_joints(value: float) -> bytes:
    j = hml_joints_y_up()
    j[2, 7, 1] = value
    return _npy(j)


def _mdm_nan() -> dict:
    d = _results()
    d["motion"] = d["motion"].copy()
    d["motion"][1, 3, 0, 2] = np.nan
    return d


def _npz_nan() -> bytes:
    p = _npz_entries()["positions"].copy()
    p[1, 2, 0] = np.inf
    return _npz_with(positions=p)


_J = S["hml-joints"][1]
_F = S["hml263"][1]
_R = S["mdm"][1]
_D = S["deepmimic"][1]
_Z = S["npz"][1]
_B = SAMPLE_BVH

# id -> (file name, content or DIR / MISSING / FIFO, problem regex (case-insensitive))
CASES: dict[str, tuple[str, object, str]] = {
    # ---- BVH
    "bvh-empty": ("clip.bvh", b"", "file is empty"),
    "bvh-whitespace": ("clip.bvh", b"  \n\t\n", "file is empty"),
    "bvh-truncated-header": ("clip.bvh", _bvh(_B[:90]), "truncated"),
    "bvh-truncated-motion": ("clip.bvh", _bvh(_B[:-9]), "truncated"),
    "bvh-no-rows": ("clip.bvh", _bvh(_B.split("0 0 0 0")[0]), "truncated"),
    "bvh-short-rows": ("clip.bvh", _bvh_rows(lambda rs: [" ".join(r.split()[:-2]) for r in rs]), "expected 12"),
    "bvh-frames-too-many": ("clip.bvh", _bvh(_B.replace("Frames: 3", "Frames: 7")), "declares 7 frames but only 3"),
    "bvh-frames-too-few": ("clip.bvh", _bvh(_B.replace("Frames: 3", "Frames: 2")), "more rows than declared"),
    "bvh-frames-huge": ("clip.bvh", _bvh(_B.replace("Frames: 3", "Frames: 99999999999999999999")), "declares"),
    "bvh-nan": ("clip.bvh", _bvh_rows(lambda rs: [rs[0], rs[1].replace(" 5 ", " nan "), rs[2]]),
                "non-finite value nan"),
    "bvh-inf": ("clip.bvh", _bvh_rows(lambda rs: rs[:2] + ["-inf" + rs[2][1:]]), "non-finite value -inf"),
    "bvh-frame-time-huge": ("clip.bvh", _bvh(_B.replace("Frame Time: 0.0333333", "Frame Time: 1e30")), r"outside \[1, "),
    "bvh-frame-time-100s": ("clip.bvh", _bvh(_B.replace("Frame Time: 0.0333333", "Frame Time: 100")), r"frame time 100 s"),
    "bvh-teleport": ("clip.bvh", _bvh_rows(lambda rs: [rs[0], "100000 " + rs[1].split(" ", 1)[1], rs[2]]), r"moves .* m between frames [01] and [12]"),
    "bvh-offset-inf": ("clip.bvh", _bvh(_B.replace("OFFSET 0 20 0", "OFFSET 0 1e999 0")), "not finite"),
    "bvh-frame-time-tiny": ("clip.bvh", _bvh(_B.replace("0.0333333", "1e-320")), "frame time"),
    "bvh-frame-time-zero": ("clip.bvh", _bvh(_B.replace("0.0333333", "0")), "positive"),
    "bvh-binary": ("clip.bvh", _garbage(3000, 1), "binary|not a BVH"),
    "bvh-utf16": ("clip.bvh", _B.encode("utf-16"), "binary|not a BVH"),
    "bvh-many-joints": ("clip.bvh", "<bvh-many-joints>", "more than 4096 joints"),
    "bvh-unknown-channel": ("clip.bvh", _bvh(_B.replace("Zrotation Xrotation Yrotation\n    JOINT head",
                                                         "Zrotation Xrotation Wrotation\n    JOINT head")),
                            "unknown channel"),
    # ---- npy (hml-joints, hml263)
    "npy-empty": ("joints.npy", b"", "file is empty"),
    "npy-truncated-header": ("joints.npy", _J[:40], "header"),
    "npy-truncated-data": ("joints.npy", _J[:-100], "truncated"),
    "npy-garbage": ("joints.npy", _garbage(2000, 2), "not a .npy"),
    "npy-bad-magic-version": ("joints.npy", b"\x93NUMPY\x09\x00" + _J[8:], "header|version"),
    "joints-wrong-shape": ("joints.npy", _npy(np.zeros((6, 21, 3), np.float32)), r"shape \(T, 22, 3\)"),
    "joints-1d": ("joints.npy", _npy(np.zeros(7, np.float32)), "shape"),
    "joints-scalar": ("joints.npy", _npy(np.float64(3.0)), "shape"),
    "joints-strings": ("joints.npy", _npy(np.full((6, 22, 3), "x")), "numbers"),
    "joints-complex": ("joints.npy", _npy(np.zeros((6, 22, 3), np.complex128)), "numbers"),
    "joints-structured": ("joints.npy", _npy(np.zeros((6, 22, 3), [("a", "<f4")])), "numbers"),
    "joints-no-frames": ("joints.npy", _npy(np.zeros((0, 22, 3), np.float32)), "no frames"),
    "joints-nan": ("joints.npy", _nan_joints(np.nan), "non-finite"),
    "joints-inf": ("joints.npy", _nan_joints(-np.inf), "non-finite"),
    "joints-huge": ("joints.npy", _npy(hml_joints_y_up().astype(np.float64) * 1e300), "from the origin"),
    "joints-kilometres": ("joints.npy", _npy(hml_joints_y_up().astype(np.float64) * 1e4), r"span .* m, not a human"),
    "joints-millimetres-as-metres": ("joints.npy", _npy(hml_joints_y_up().astype(np.float64) * 1e-3), r"span .* m, not a human"),
    "joints-object-array": ("joints.npy", _npy(np.array([1, "a", None], dtype=object), True), "pickled Python objects"),
    "hml263-wrong-width": ("feats.npy", _npy(np.zeros((6, 262), np.float32)), "shape"),
    "hml263-nan": ("feats.npy", _F[:-4] + np.float32(np.nan).tobytes(), "non-finite"),
    "hml263-overflow": ("feats.npy", _npy(np.full((6, 263), 1e308)), "corrupt values"),
    "hml263-huge-ignored-channel": ("feats.npy", "<hml263-huge>", "corrupt values"),
    # ---- MDM results
    "mdm-list": ("results.npy", _obj([1, 2, 3]), "not an MDM results dict"),
    "mdm-string": ("results.npy", _obj("hello"), "not an MDM results dict"),
    "mdm-object-vector": ("results.npy", _npy(np.array([{}, {}], dtype=object), True), "pickled Python objects"),
    "mdm-no-motion": ("results.npy", _obj({"text": ["a"]}), "no 'motion' key"),
    "mdm-motion-shape": ("results.npy", _obj(_results(motion=np.zeros((2, 21, 3, 6), np.float32))), r"\(N, 22, 3, T\)"),
    "mdm-motion-strings": ("results.npy", _obj(_results(motion=np.full((2, 22, 3, 6), "a"))), "dtype"),
    "mdm-nan": ("results.npy", _obj(_mdm_nan()), "non-finite"),
    "mdm-lengths": ("results.npy", _obj(_results(lengths=np.array([6, 60]))), "outside 1..6"),
    "mdm-lengths-text": ("results.npy", _obj(_results(lengths="six")), "lengths"),
    "mdm-truncated-pickle": ("results.npy", _R[: len(_R) // 2], "truncated|malformed"),
    "mdm-raw-pickle": ("results.npy", pickle.dumps(_results()), "not a .npy"),
    "mdm-cycle": ("results.npy", "<mdm-cycle>", "reference cycle"),
    "mdm-structured-dtype": ("results.npy", "<mdm-structured>", "not a plain numeric"),
    "mdm-array-no-state": ("results.npy", "<mdm-no-state>", "never came"),
    "mdm-array-short-data": ("results.npy", "<mdm-short-data>", "array data has 3 bytes"),
    "mdm-deep-text": ("results.npy", "<mdm-deep>", "nested more than"),
    "mdm-bytearray-bomb": ("results.npy", "<exec:bytearray>", "bytearray"),
    # pickles that try to run code: refused before the call (the marker file must not appear)
    "mdm-exec-os-system": ("results.npy", "<exec:os.system>", "refusing to unpickle (posix|os)\\.system"),
    "mdm-exec-eval": ("results.npy", "<exec:eval>", "refusing to unpickle builtins\\.eval"),
    "mdm-exec-subprocess": ("results.npy", "<exec:subprocess>", "refusing to unpickle subprocess"),
    "mdm-exec-in-text": ("results.npy", "<exec:text>", "refusing to unpickle"),
    # ---- DeepMimic
    "dm-empty": ("walk.txt", b"", "file is empty"),
    "dm-malformed-json": ("walk.txt", _D[:-30], "malformed JSON"),
    "dm-json-garbage": ("walk.json", b'{"Frames": [[1, 2,, 3]]}', "malformed JSON"),
    "dm-json-array": ("walk.txt", b"[1, 2, 3]", "not a JSON object"),
    "dm-no-frames": ("walk.txt", b'{"Loop": "wrap"}', "no Frames"),
    "dm-frames-not-list": ("walk.txt", b'{"Frames": 3}', "not a list"),
    "dm-short-row": ("walk.txt", _dm(lambda d: {**d, "Frames": [d["Frames"][0][:-1]] + d["Frames"][1:]}),
                     "has 43 values, expected 44"),
    "dm-nan": ("walk.txt", _D.replace(b"0.9", b"NaN", 1), "not finite"),
    "dm-infinity": ("walk.txt", _D.replace(b"0.9", b"-Infinity", 1), "not finite"),
    "dm-string-value": ("walk.txt", _dm(_dm_set(1, 3, "x")), "not a number"),
    "dm-zero-quat": ("walk.txt", _dm(lambda d: {**d, "Frames": [r[:4] + [0.0] * 4 + r[8:] for r in d["Frames"]]}),
                     "zero quaternion"),
    "dm-negative-duration": ("walk.txt", _dm(_dm_durations(0.03, -0.03, 0.03)), "non-positive duration"),
    "dm-tiny-duration": ("walk.txt", _dm(_dm_durations(5e-324, 5e-324, 5e-324)), "duration"),
    "dm-irregular-durations": ("walk.txt", _dm(_dm_durations(0.03, 0.03, 0.03, 1e6, 0.0)), "too irregular"),
    "dm-deep-nesting": ("walk.txt", b'{"Frames": ' + b"[" * 200_000 + b"]" * 200_000 + b"}", "nested too deeply"),
    "dm-huge-integer": ("walk.txt", _D.replace(b"0.9", b"1" + b"0" * 400, 1), "not finite"),
    "dm-integer-too-long": ("walk.txt", _D.replace(b"0.9", b"1" + b"0" * 5000, 1), "malformed JSON"),
    "dm-deep-extra-key": ("walk.txt", _D[:-1] + b', "Extra": ' + b"[" * 40 + b"]" * 40 + b"}", "nested too deeply"),
    "dm-latin1": ("walk.txt", b'{"Frames": [], "Loop": "\xff"}', "UTF-8"),
    "dm-character-file": ("walk.txt", b'{"Skeleton": {"Joints": []}}', "character file"),
    # ---- npz
    "npz-mjcf-include": ("clip.npz", _npz_with(mjcf=np.array('<mujoco><include file="/etc/passwd"/></mujoco>')), "refers to other files"),
    "npz-mjcf-garbage": ("clip.npz", _npz_with(mjcf=np.array("<garbage")), "mjcf does not compile"),
    "npz-empty": ("clip.npz", b"", "file is empty"),
    "npz-truncated": ("clip.npz", _Z[: len(_Z) // 2], "corrupt or truncated"),
    "npz-garbage": ("clip.npz", b"PK\x03\x04" + _garbage(1000, 3), "corrupt|not a valid"),
    "npz-plain-npy": ("clip.npz", _npy(np.zeros((5, 5))), "not an npz"),
    "npz-missing-entries": ("clip.npz", _npz(positions=np.zeros((3, 3, 3))), "missing"),
    "npz-object-entry": ("clip.npz", "<npz-object>", "object array"),
    "npz-not-npy-entry": ("clip.npz", "<npz-raw-entry>", "not a valid .npy"),
    "npz-member-without-npy": ("clip.npz", "<npz-bare-member>", "missing joint_names"),
    "npz-nan": ("clip.npz", _npz_nan(), "non-finite"),
    "npz-wrong-shape": ("clip.npz", _npz_with(positions=np.zeros((3, 3, 2))), "shape"),
    "npz-wrong-dtype": ("clip.npz", _npz_with(fps=np.array("thirty")), "fps"),
    "npz-huge-entry": ("clip.npz", _npz_huge_entry(), "positions"),
    "npz-bad-meta-json": ("clip.npz", _npz_with(meta_json=np.array("{" * 100_000)), "meta_json"),
    "npz-deep-meta-json": ("clip.npz", _npz_with(meta_json=np.array('{"a": ' + "[" * 5000 + "]" * 5000 + "}")),
                           "nested too deeply"),
    "npz-meta-string-bomb": ("clip.npz", "<npz-string-bomb>", "too large"),
    "npz-many-joints": ("clip.npz", _npz_with(joint_names=np.array([f"j{i}" for i in range(5000)])), "at most 4096"),
    # ---- not a motion file at all
    "directory": ("clips.bvh", DIR, "is a directory|holds no motion files"),
    "missing": ("nothing.bvh", MISSING, "no such file"),
    "unknown-extension": ("clip.xyz", b"hello world\n", "unknown motion format"),
}


#: Only through a subprocess with a timeout: a regression would hang (reading a FIFO blocks).
SLOW_CASES: dict[str, tuple[str, object, str]] = {
    "fifo": ("clip.bvh", FIFO, "not a regular file"),
    "dev-zero": ("clip.npz", "<dev-zero>", "not a regular file"),  # a symlink to an endless device
}


def _make(case: str, tmp: Path) -> tuple[Path, Path]:
    """Create the case's input under ``tmp/in``; returns ``(input path, marker path)``."""
    name, content, _ = CASES.get(case) or SLOW_CASES[case]
    d = tmp / "in"
    d.mkdir()
    p = d / name
    marker = tmp / "PWNED"
    if content == DIR:
        p.mkdir()
    elif content == MISSING:
        pass
    elif content == FIFO:
        os.mkfifo(p)
    elif content == "<dev-zero>":
        p.symlink_to("/dev/zero")
    elif content == "<hml263-huge>":
        f = np.load(io.BytesIO(_F))
        f[2, 100] = 1e30  # a 6D-rotation channel: decoding ignores it, writing it back would overflow float32
        p.write_bytes(_npy(f))
    elif content == "<bvh-many-joints>":
        n = 5000
        txt = "HIERARCHY\nROOT r\n{\nOFFSET 0 0 0\nCHANNELS 3 Xrotation Yrotation Zrotation\n"
        txt += "End Site\n{\nOFFSET 0 1 0\n}\n" * n + "}\nMOTION\nFrames: 1\nFrame Time: 0.03\n0 0 0\n"
        p.write_text(txt)
    elif content == "<mdm-structured>":
        dt = _Dtype("V4", (3, "|", None, ("a",), {"a": (np.dtype("f4"), 0)}, 4, 1, 16))
        p.write_bytes(_obj(_results(extra=_Array((1, (1,), dt, False, b"\x00" * 4)))))
    elif content == "<mdm-no-state>":
        p.write_bytes(_obj(_results(extra=_Array(None))))
    elif content == "<mdm-short-data>":
        f4 = _Dtype("f4", (3, "<", None, None, None, -1, -1, 0))
        p.write_bytes(_obj(_results(extra=_Array((1, (2,), f4, False, b"abc")))))
    elif content == "<mdm-cycle>":
        loop: list = ["a"]
        loop.append(loop)
        p.write_bytes(_obj(_results(text=loop)))
    elif content == "<mdm-deep>":
        deep: list = []
        for _ in range(200):
            deep = [deep]
        p.write_bytes(_obj(_results(extra=deep)))
    elif content == "<npz-raw-entry>":
        e = _npz_entries()
        buf = io.BytesIO()
        with zipfile.ZipFile(buf, "w") as zf:
            for k, v in e.items():
                b = io.BytesIO()
                np.lib.format.write_array(b, v)
                zf.writestr(f"{k}.npy", b.getvalue() if k != "positions" else b"plain text, not an array")
        p.write_bytes(buf.getvalue())
    elif content == "<npz-bare-member>":  # np.load hands such a member out as bytes, not an array
        buf = io.BytesIO()
        with zipfile.ZipFile(buf, "w") as zf:
            for k, v in _npz_entries().items():
                b = io.BytesIO()
                np.lib.format.write_array(b, v)
                zf.writestr(f"{k}.npy" if k != "joint_names" else k, b.getvalue())
        p.write_bytes(buf.getvalue())
    elif content == "<npz-string-bomb>":
        # 1001 strings padded to the longest (100 000 characters, 4 bytes each): 400 MB from 100 kB.
        tag = {"__ndarray__": ["x" * 100_000] + [""] * 1000, "dtype": "str", "shape": [1001]}
        p.write_bytes(_npz_with(meta_json=np.array(json.dumps({"bomb": tag}))))
    elif content == "<npz-object>":
        p.write_bytes(_npz_with(positions=np.array([_Exec(os.system, _marker_cmd(tmp))], dtype=object)))
    elif isinstance(content, str) and content.startswith("<exec:"):
        what = content[6:-1]
        evil = {
            "os.system": _Exec(os.system, _marker_cmd(tmp)),
            "eval": _Exec(eval, f"open({str(marker)!r}, 'w')"),
            "subprocess": _Exec(subprocess.call, ["touch", str(marker)]),
            "bytearray": _Exec(bytearray, 10**12),  # a terabyte from a dozen bytes
            "text": None,
        }[what]
        res = _results(evil=evil) if what != "text" else _results(text=[_Exec(os.system, _marker_cmd(tmp)), "b"])
        p.write_bytes(_obj(res))
    else:
        p.write_bytes(content)  # type: ignore[arg-type]
    return p, marker


def _snapshot(root: Path) -> dict[str, tuple[int, int, bytes | None]]:
    """Every path under ``root`` (hidden ones included) with its mtime, size and bytes."""
    out = {}
    for q in sorted(root.rglob("*")):
        st = q.lstat()
        data = q.read_bytes() if q.is_file() and not q.is_symlink() else None
        out[str(q.relative_to(root))] = (st.st_mtime_ns, st.st_size, data)
    return out


def _check_one_line(rc: int, err: str, bad: Path, problem: str) -> None:
    assert rc == 2, err
    assert "Traceback" not in err
    lines = err.splitlines()
    assert len(lines) == 1, err
    line = lines[0]
    assert line.startswith("physproj: error: "), line
    assert str(bad) in line, line
    assert re.search(problem, line, re.IGNORECASE), line
    assert "internal error" not in line


def _commands(bad: Path, out: Path) -> list[list[str]]:
    return [["convert", str(bad), "-o", str(out / "converted.npz")], ["metrics", "--joints-only", str(bad)]]


# ----------------------------------------------------------------------------------- in-process
@pytest.mark.filterwarnings("error")
@pytest.mark.parametrize("case", list(CASES))
def test_bad_input_cli_in_process(case: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad, marker = _make(case, tmp_path)
    out = tmp_path / "out"
    out.mkdir()
    before = _snapshot(tmp_path)
    for argv in _commands(bad, out):
        rc = main(argv)
        cap = capsys.readouterr()
        _check_one_line(rc, cap.err, bad, CASES[case][2])
        assert cap.out == "", argv
        assert _snapshot(tmp_path) == before, f"{argv}: files changed"
        assert not marker.exists(), "a pickled payload ran"
    # The library says the same thing the CLI does.
    if CASES[case][1] not in (DIR,):
        with pytest.raises(InputError):
            load(bad)


# ----------------------------------------------------------------------------------- subprocess
#: One per format and the worst kinds: code execution, a FIFO (must not hang), a missing file.
SUBPROCESS_CASES = (
    "bvh-truncated-motion",
    "joints-nan",
    "mdm-exec-os-system",
    "dm-irregular-durations",
    "npz-huge-entry",
    "missing",
)
#: ... of which these also go through ``metrics`` (which starts slower: it imports MuJoCo).
SUBPROCESS_METRICS = ("mdm-exec-os-system", "missing")


def test_bad_input_real_cli_subprocess(tmp_path: Path) -> None:
    """The real ``python -m physproj``: one stderr line, exit 2, nothing written, nothing run."""
    env = {**os.environ, "PYTHONWARNINGS": "default"}
    env.pop("PHYSPROJ_DEBUG", None)
    jobs = []
    for case in (*SUBPROCESS_CASES, *SLOW_CASES):
        t = tmp_path / case
        t.mkdir()
        bad, marker = _make(case, t)
        out = t / "out"
        out.mkdir()
        before = _snapshot(t)
        cmds = _commands(bad, out) if case in SUBPROCESS_METRICS else _commands(bad, out)[:1]
        for argv in cmds:
            proc = subprocess.Popen([sys.executable, "-m", "physproj", *argv], cwd=t, env=env, text=True,
                                    stdout=subprocess.PIPE, stderr=subprocess.PIPE)
            jobs.append((case, t, bad, marker, before, argv, proc))
    try:
        for case, t, bad, marker, before, argv, proc in jobs:
            try:
                stdout, stderr = proc.communicate(timeout=60)
            except subprocess.TimeoutExpired:  # pragma: no cover - a hang is the failure
                proc.kill()
                pytest.fail(f"{case}: {argv[0]} hung")
            problem = (CASES.get(case) or SLOW_CASES[case])[2]
            _check_one_line(proc.returncode, stderr, bad, problem)
            assert stdout == ""
            assert _snapshot(t) == before, f"{case} {argv[0]}: files changed"
            assert not marker.exists()
    finally:
        for *_, proc in jobs:
            if proc.poll() is None:  # pragma: no cover
                proc.kill()


# ----------------------------------------------------------------------------------- output safety
@pytest.fixture()
def good_bvh(tmp_path: Path) -> Path:
    p = tmp_path / "a.bvh"
    p.write_bytes(S["bvh"][1])
    return p


def _run_out(argv: list[str], capsys) -> tuple[int, str]:
    rc = main(argv)
    return rc, capsys.readouterr().err


def test_output_into_missing_folder(tmp_path: Path, good_bvh: Path, capsys) -> None:
    before = _snapshot(tmp_path)
    out = tmp_path / "nope" / "x.npz"
    rc, err = _run_out(["convert", str(good_bvh), "-o", str(out)], capsys)
    _check_one_line(rc, err, out, "does not exist")
    assert _snapshot(tmp_path) == before


def test_output_under_a_regular_file(tmp_path: Path, good_bvh: Path, capsys) -> None:
    (tmp_path / "file.txt").write_text("not a folder\n")
    before = _snapshot(tmp_path)
    for out in (tmp_path / "file.txt" / "sub.npz", tmp_path / "file.txt" / "sub"):
        rc, err = _run_out(["convert", str(good_bvh), "-o", str(out)], capsys)
        _check_one_line(rc, err, out, "does not exist|not a folder")
        assert _snapshot(tmp_path) == before


@pytest.fixture()
def read_only_dir(tmp_path: Path):
    d = tmp_path / "ro"
    d.mkdir()
    if os.geteuid() == 0:
        # root writes into mode-0555 folders; the immutable attribute stops even root.
        if shutil.which("chattr") is None or subprocess.run(["chattr", "+i", str(d)], capture_output=True).returncode:
            pytest.skip("running as root and chattr +i is unavailable: no folder is read-only for root")
        try:
            yield d
        finally:
            subprocess.run(["chattr", "-i", str(d)], check=True)
    else:
        d.chmod(0o555)
        try:
            yield d
        finally:
            d.chmod(0o755)


def test_output_into_read_only_folder(tmp_path: Path, good_bvh: Path, read_only_dir: Path, capsys) -> None:
    before = _snapshot(tmp_path)
    for out in (read_only_dir / "x.npz", read_only_dir):
        rc, err = _run_out(["convert", str(good_bvh), "-o", str(out)], capsys)
        _check_one_line(rc, err, read_only_dir, "not writable")
        assert _snapshot(tmp_path) == before


def test_output_equal_to_input_is_refused(tmp_path: Path, good_bvh: Path, capsys) -> None:
    (tmp_path / "link.bvh").symlink_to(good_bvh)
    os.link(good_bvh, tmp_path / "hard.bvh")
    old = os.stat(good_bvh).st_mtime_ns - 10**9  # in the past, so a rewrite would show
    os.utime(good_bvh, ns=(old, old))
    before = _snapshot(tmp_path)
    spellings = [good_bvh, tmp_path / "." / "a.bvh", tmp_path / "sub" / ".." / "a.bvh", tmp_path / "link.bvh",
                 tmp_path / "hard.bvh"]
    (tmp_path / "sub").mkdir()
    before = _snapshot(tmp_path)
    for out in spellings:
        rc, err = _run_out(["convert", str(good_bvh), "-o", str(out)], capsys)
        _check_one_line(rc, err, out, "overwrite the input")
        assert _snapshot(tmp_path) == before
    # ... and the reverse: the input named through the link, the output the file itself.
    rc, err = _run_out(["convert", str(tmp_path / "link.bvh"), "-o", str(good_bvh)], capsys)
    _check_one_line(rc, err, good_bvh, "overwrite the input")
    assert _snapshot(tmp_path) == before


def test_output_equal_to_input_real_cli(tmp_path: Path, good_bvh: Path) -> None:
    before = _snapshot(tmp_path)
    proc = subprocess.run([sys.executable, "-m", "physproj", "convert", "a.bvh", "-o", "a.bvh"], cwd=tmp_path,
                          capture_output=True, text=True, timeout=60)
    _check_one_line(proc.returncode, proc.stderr, Path("a.bvh"), "overwrite the input")
    assert _snapshot(tmp_path) == before


def test_numbered_outputs_never_overwrite_the_input(tmp_path: Path, capsys) -> None:
    """Two MDM samples become ``x_000.npy`` and ``x_001.npy``: an input called ``x_000.npy`` is refused
    before anything is written (``x_001.npy`` is not written either)."""
    inp = tmp_path / "x_000.npy"
    inp.write_bytes(S["mdm"][1])
    before = _snapshot(tmp_path)
    rc, err = _run_out(["convert", str(inp), "-o", str(tmp_path / "x.npy"), "--to", "hml-joints"], capsys)
    _check_one_line(rc, err, inp, "overwrite the input")
    assert _snapshot(tmp_path) == before


def test_unwritable_format_leaves_nothing(tmp_path: Path, capsys) -> None:
    """Position-only joints cannot become BVH: exit 2 and no file (dump runs before any write)."""
    inp = tmp_path / "j.npy"
    inp.write_bytes(S["hml-joints"][1])
    before = _snapshot(tmp_path)
    rc, err = _run_out(["convert", str(inp), "-o", str(tmp_path / "j.bvh")], capsys)
    assert rc == 2 and len(err.splitlines()) == 1 and "position-only" in err
    assert _snapshot(tmp_path) == before


def test_overwrite_is_an_atomic_rename(tmp_path: Path, good_bvh: Path, capsys) -> None:
    """The new file appears by rename: a reader holding the old file keeps all of it (an in-place
    rewrite would truncate it under the reader), the inode changes, no ``.part`` file is left."""
    out = tmp_path / "out.npz"
    old = b"OLD CONTENT " * 1000
    out.write_bytes(old)
    out.chmod(0o600)  # kept: an overwrite is a new inode, but with the old file's permissions
    ino = out.stat().st_ino
    with open(out, "rb") as reader:
        assert main(["convert", str(good_bvh), "-o", str(out)]) == 0
        assert reader.read() == old
    capsys.readouterr()
    assert out.stat().st_ino != ino
    assert load(out)[0].num_frames == 3
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.bvh", "out.npz"]  # no .part left
    assert oct(out.stat().st_mode & 0o777) == oct(0o600)
    fresh = tmp_path / "fresh.npz"
    assert main(["convert", str(good_bvh), "-o", str(fresh)]) == 0
    capsys.readouterr()
    assert oct(fresh.stat().st_mode & 0o777) == oct(0o644)


def test_failed_write_removes_its_temporary(tmp_path: Path) -> None:
    """A write that fails half-way (here: a payload that is not bytes) leaves neither the target nor
    its ``.<name>.*.part`` temporary; files already complete stay complete."""
    a, b = tmp_path / "a.npz", tmp_path / "b.npz"
    with pytest.raises(TypeError):
        write_atomic({a: b"complete", b: "not bytes"})  # type: ignore[dict-item]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.npz"]
    assert a.read_bytes() == b"complete"


def test_crafted_array_states_cannot_corrupt_memory(tmp_path: Path) -> None:
    """numpy's own ``dtype.__setstate__`` trusts the flags in the state: a float32 dtype given the
    object flags (63) makes numpy treat the array's bytes as object pointers when it is freed (with
    ``np.load(allow_pickle=True)``: "Internal error ... get_clear_loop" or a crash). Here the flags are
    ignored and a plain float32 array with exactly those bytes comes back, in a real CLI process that
    exits cleanly with nothing on stderr."""
    data = np.arange(1, 5, dtype="<f4").tobytes()
    evil_f4 = _Dtype("f4", (3, "<", None, None, None, -1, -1, 63))
    p = tmp_path / "results.npy"
    p.write_bytes(_obj(_results(extra=_Array((1, (4,), evil_f4, False, data)),
                                big_endian=_Array((1, (2,), _Dtype("f8", (3, ">", None, None, None, -1, -1, 0)), False,
                                                   np.array([1.5, -2.0], ">f8").tobytes())))))
    m = load(p)[0]
    extra = m.meta["mdm"]["extra"]
    assert extra.dtype == np.float32 and not extra.dtype.hasobject and extra.tolist() == [1.0, 2.0, 3.0, 4.0]
    assert m.meta["mdm"]["big_endian"].tolist() == [1.5, -2.0]
    proc = subprocess.run([sys.executable, "-m", "physproj", "convert", str(p), "-o", str(tmp_path / "out.npz")],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0 and proc.stderr == "", proc.stderr
    assert (tmp_path / "out_000.npz").exists() and (tmp_path / "out_001.npz").exists()


@pytest.mark.parametrize("option", ["--skeleton", "--mean", "--std"])
def test_bad_option_files_are_named(tmp_path: Path, option: str, capsys) -> None:
    """A broken file given through an option (DeepMimic character, HumanML3D mean / std) is the one
    the error names; nothing is written."""
    fmt = "deepmimic" if option == "--skeleton" else "hml263"
    inp = tmp_path / S[fmt][0]
    inp.write_bytes(S[fmt][1])
    bad = tmp_path / ("character.txt" if option == "--skeleton" else "stats.npy")
    bad.write_bytes(b'{"Skeleton": {"Joints": [{"Name": "root", "Parent": 1e400}]}}' if option == "--skeleton"
                    else _npy(np.zeros(262)))
    good_stats = tmp_path / "ok.npy"
    good_stats.write_bytes(_npy(np.ones(263)))
    argv = ["convert", str(inp), "-o", str(tmp_path / "out.npz"), option, str(bad)]
    if option == "--mean":
        argv += ["--std", str(good_stats)]
    elif option == "--std":
        argv += ["--mean", str(good_stats)]
    before = _snapshot(tmp_path)
    rc, err = _run_out(argv, capsys)
    _check_one_line(rc, err, bad, "Parent is not an integer|shape")
    assert _snapshot(tmp_path) == before
