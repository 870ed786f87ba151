"""Property-based fuzzing of the readers: whatever the bytes, :func:`physproj.io.load` either returns
clips that are finite and of human scale, or raises :class:`InputError` with a one-line message
naming the file. Never another exception, never a warning, never a hang.

Inputs: random bytes under every extension, byte-level mutations of a small valid file of each
format (:mod:`physproj.io.samples`), and structure-aware mutations: BVH tokens, DeepMimic JSON
trees, ``.npy`` headers (shape, dtype, order, version, length), npz entries and ``meta_json``,
and MDM result dicts built from arbitrary plain values. Whatever loads must also survive being
written to every format (a :class:`PhysProjError` such as "position-only motions cannot be BVH"
is fine; a crash of a writer on hostile metadata is not).

Deterministic (``derandomize``); each example has a 10 s alarm, far above the milliseconds one takes.
"""

from __future__ import annotations

import io
import json
import os
import pickle
import re
import signal
import warnings
import zipfile
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import physproj.io as pio
from physproj.errors import InputError, PhysProjError
from physproj.io import ReadOptions
from physproj.io.safe_pickle import safe_loads
from physproj.io.samples import SAMPLE_BVH, sample_files
from physproj.units import UNITS

# hypothesis mistakes st.lists(c, ...) for "not using c" in st.recursive (a false alarm here).
pytestmark = pytest.mark.filterwarnings("ignore:.*can't actually recurse")

S = sample_files()
EXTS = (".bvh", ".npy", ".npz", ".txt", ".json", ".dat")
#: Examples per property: 60 keeps the file well under a minute; PHYSPROJ_FUZZ_EXAMPLES=5000 for a long hunt.
EXAMPLES = int(os.environ.get("PHYSPROJ_FUZZ_EXAMPLES", "60"))
FUZZ = settings(
    max_examples=EXAMPLES,
    deadline=None,  # a shared 2-core machine makes timings noisy; the alarm below catches hangs
    derandomize=not os.environ.get("PHYSPROJ_FUZZ_RANDOM"),  # set it for a hunt with fresh seeds
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.function_scoped_fixture],
)
HANG_SECONDS = 10


class Hang(Exception):
    pass


@contextmanager
def _alarm(seconds: float):
    def on_alarm(signum, frame):
        raise Hang(f"took more than {seconds} s")

    old = signal.signal(signal.SIGALRM, on_alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


_COUNTER = [0]


def _write(tmp: Path, name: str, data: bytes) -> Path:
    _COUNTER[0] += 1
    d = tmp / f"f{_COUNTER[0]}"
    d.mkdir()
    p = d / name
    p.write_bytes(data)
    return p


def check_load(tmp: Path, name: str, data: bytes, *, dump: bool = True, options: ReadOptions | None = None,
               others: tuple[Path, ...] = ()) -> list | None:
    """The property: ``load`` returns sane clips or raises a one-line InputError naming the file
    (or one of ``others``, the files the options name)."""
    p = _write(tmp, name, data)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with _alarm(HANG_SECONDS):
            try:
                motions = pio.load(p, options=options)
            except InputError as e:
                msg = str(e)
                assert any(str(q) in msg for q in (p, *others)), repr(msg)
                assert "\n" not in msg and "\r" not in msg, repr(msg)
                assert len(msg) < 2000, msg[:300]
                return None
            for m in motions:
                pio.check_motion(p, m)  # load promises this
            if dump:
                _check_dump(p, motions)
    return motions


_OUT_EXT = {"bvh": ".bvh", "npz": ".npz", "deepmimic": ".txt"}


def _check_dump(p: Path, motions: list) -> None:
    for fmt in pio.FORMATS:
        try:
            files = pio.dump(motions, p.with_name("out" + _OUT_EXT.get(fmt, ".npy")), fmt)
        except PhysProjError as e:
            assert "\n" not in str(e)
            continue
        assert files and all(isinstance(b, bytes) and b for b in files.values())


# ----------------------------------------------------------------------------------- byte level
@FUZZ
@given(data=st.binary(max_size=3000), ext=st.sampled_from(EXTS))
def test_random_bytes(tmp_path: Path, data: bytes, ext: str) -> None:
    check_load(tmp_path, "x" + ext, data)


@st.composite
def _mutated(draw, fmt: str) -> bytes:
    """A valid sample with a few byte-level edits: flips, overwrites, inserts, deletes, truncation."""
    b = bytearray(S[fmt][1])
    for _ in range(draw(st.integers(1, 4))):
        op = draw(st.sampled_from(["flip", "set", "insert", "delete", "truncate", "dup"]))
        if not b:
            break
        i = draw(st.integers(0, len(b) - 1))
        if op == "flip":
            b[i] ^= 1 << draw(st.integers(0, 7))
        elif op == "set":
            b[i] = draw(st.sampled_from([0, 0xFF, 0x7F, 0x80, ord("9"), ord("-"), ord("e"), ord("\n"), ord("[")]))
        elif op == "insert":
            b[i:i] = draw(st.binary(min_size=1, max_size=16))
        elif op == "delete":
            del b[i : i + draw(st.integers(1, 64))]
        elif op == "truncate":
            del b[i:]
        else:
            j = draw(st.integers(i, min(len(b), i + 200)))
            b[j:j] = b[i:j]
    return bytes(b)


_options = st.builds(ReadOptions, units=st.sampled_from(["auto", *UNITS]), up=st.sampled_from(["auto", "y", "z"]))


@pytest.mark.parametrize("fmt", list(S))
def test_mutated_valid_files(tmp_path: Path, fmt: str) -> None:
    name = S[fmt][0]

    @FUZZ
    @given(data=_mutated(fmt), options=_options)
    def run(data: bytes, options: ReadOptions) -> None:
        check_load(tmp_path, name, data, options=options)

    run()


@FUZZ
@given(mean=st.one_of(_mutated("hml263"), st.sampled_from([b"", b"x"])), which=st.sampled_from(["mean", "std"]),
       scale=st.sampled_from([1.0, 0.0, -1.0, 1e300, 1e-300, float("nan")]))
def test_hml263_normalisation_files(tmp_path: Path, mean: bytes, which: str, scale: float) -> None:
    """``--mean`` / ``--std``: broken files, wrong shapes, zero or negative or huge deviations."""
    good = io.BytesIO()
    np.save(good, np.full(263, scale))
    files = {"mean": _write(tmp_path, "mean.npy", good.getvalue()), "std": _write(tmp_path, "std.npy", good.getvalue())}
    files[which] = _write(tmp_path, f"{which}.npy", mean)
    opts = ReadOptions(mean=str(files["mean"]), std=str(files["std"]))
    check_load(tmp_path, S["hml263"][0], S["hml263"][1], options=opts, others=tuple(files.values()))


def test_samples_load_and_dump(tmp_path: Path) -> None:
    """The seeds themselves are valid (else every mutation test would be vacuous)."""
    for fmt, (name, data) in S.items():
        ms = check_load(tmp_path, name, data)
        assert ms, fmt
        assert pio.detect_format(_write(tmp_path, name, data)) == fmt


# ----------------------------------------------------------------------------------- BVH tokens
_BVH_TOKENS = [
    "HIERARCHY", "ROOT", "JOINT", "End", "Site", "OFFSET", "CHANNELS", "MOTION", "Frames:", "Frame", "Time:", "{", "}",
    "0", "1", "3", "6", "7", "-1", "1e308", "-1e308", "1e-320", "nan", "inf", "-inf", "0x10", "1,5", "", "\n",
    "Xposition", "Zrotation", "Wrotation", "99999999999999999999", "3.", ".5", "+2", "1e", "\ufeff", "\t",
]


@FUZZ
@given(edits=st.lists(st.tuples(st.integers(0, 10**6), st.sampled_from(["replace", "insert", "delete"]),
                                st.sampled_from(_BVH_TOKENS)), min_size=1, max_size=6),
       line_ops=st.lists(st.tuples(st.integers(0, 10**6), st.sampled_from(["drop", "dup", "swap"])), max_size=3),
       options=_options)
def test_bvh_token_mutations(tmp_path: Path, edits, line_ops, options: ReadOptions) -> None:
    lines = SAMPLE_BVH.splitlines()
    for k, op in line_ops:
        i = k % len(lines)
        if op == "drop" and len(lines) > 1:
            del lines[i]
        elif op == "dup":
            lines.insert(i, lines[i])
        elif op == "swap" and i + 1 < len(lines):
            lines[i], lines[i + 1] = lines[i + 1], lines[i]
    toks = re.split(r"([ \t\n]+)", "\n".join(lines))
    for k, op, tok in edits:
        i = k % len(toks)
        if op == "replace":
            toks[i] = tok
        elif op == "insert":
            toks.insert(i, " " + tok + " ")
        elif len(toks) > 1:
            del toks[i]
    check_load(tmp_path, "m.bvh", "".join(toks).encode("utf-8", "surrogatepass"), options=options)


# ----------------------------------------------------------------------------------- JSON trees
_json_leaf = st.one_of(
    st.none(), st.booleans(), st.integers(-(10**30), 10**30),
    st.floats(allow_nan=True, allow_infinity=True), st.sampled_from([0.0, -0.0, 5e-324, 1e308, 1e-9, 1e9]),
    st.text(max_size=8),
)
_json_value = st.recursive(_json_leaf, lambda c: st.lists(c, max_size=6) | st.dictionaries(st.text(max_size=6), c,
                                                                                           max_size=4), max_leaves=30)


def _paths(v, prefix=()):
    yield prefix
    if isinstance(v, list):
        for i, x in enumerate(v):
            yield from _paths(x, (*prefix, i))
    elif isinstance(v, dict):
        for k, x in v.items():
            yield from _paths(x, (*prefix, k))


def _set(root, path, value):
    if not path:
        return value
    node = root
    for k in path[:-1]:
        node = node[k]
    node[path[-1]] = value
    return root


@FUZZ
@given(picks=st.lists(st.tuples(st.integers(0, 10**6), _json_value), min_size=1, max_size=4),
       ext=st.sampled_from([".txt", ".json"]))
def test_deepmimic_json_mutations(tmp_path: Path, picks, ext: str) -> None:
    """Replace random nodes of the DeepMimic sample's JSON tree (a row, a value, Frames, the root)."""
    d = json.loads(S["deepmimic"][1])
    for k, value in picks:
        paths = list(_paths(d))
        d = _set(d, paths[k % len(paths)], value)
    check_load(tmp_path, "walk" + ext, json.dumps(d, allow_nan=True).encode())


@FUZZ
@given(durs=st.lists(st.one_of(st.floats(-1, 1e6), st.sampled_from([0.0, 5e-324, 1e-300, 1e300, 1.0 / 30])),
                     min_size=1, max_size=12))
def test_deepmimic_durations(tmp_path: Path, durs) -> None:
    """Durations drive the resampling (allocation size): any list of them must be safe."""
    d = json.loads(S["deepmimic"][1])
    row = d["Frames"][0]
    d["Frames"] = [[t, *row[1:]] for t in durs]
    check_load(tmp_path, "walk.txt", json.dumps(d).encode())


# ----------------------------------------------------------------------------------- npy headers
_DESCRS = ["<f4", ">f8", "<f2", "<i8", "|u1", "|b1", "<c16", "<U3", "|S2", "|O", "|V8", "<M8[s]",
           [("a", "<f4")], [("x", "<f8", (3,))], ("<f8", (3,))]
_shape_dim = st.one_of(st.integers(0, 30), st.sampled_from([22, 3, 263, 2**31, 2**40, 2**63 - 1, -1]))


@FUZZ
@given(shape=st.lists(_shape_dim, max_size=4), descr=st.sampled_from(_DESCRS), fortran=st.booleans(),
       base=st.sampled_from(["hml-joints", "hml263", "mdm"]), cut=st.integers(-200, 200),
       raw_header=st.none() | st.sampled_from(["{'descr': '<f4', 'fortran_order': False, 'shape': (6, 22, 3), }",
                                               "{}", "{'descr': '<f4'}", "[1, 2]", "__import__('os')",
                                               "{'descr': '<f4', 'fortran_order': 7, 'shape': 'abc', }",
                                               "{'descr': '<f4', 'fortran_order': False, 'shape': (1e3,), }"]),
       version=st.sampled_from([b"\x01\x00", b"\x02\x00", b"\x03\x00", b"\x00\x00", b"\xff\xff"]))
def test_npy_header_mutations(tmp_path: Path, shape, descr, fortran, base, cut, raw_header, version) -> None:
    """A valid payload under a rewritten header: any shape (huge ones too), dtype, order, version."""
    src = S[base][1]
    hlen = int.from_bytes(src[8:10], "little")
    payload = src[10 + hlen :]
    if raw_header is None:
        d = {"descr": descr, "fortran_order": fortran, "shape": tuple(shape)}
        raw_header = repr(d)
    hdr = raw_header.encode("latin1") + b" " * (63 - (len(raw_header) + 10) % 64) + b"\n"
    if version == b"\x01\x00":
        head = b"\x93NUMPY" + version + len(hdr).to_bytes(2, "little")
    else:
        head = b"\x93NUMPY" + version + len(hdr).to_bytes(4, "little")
    body = payload[:cut] if cut < 0 else payload + b"\x00" * cut
    check_load(tmp_path, S[base][0], head + hdr + body)


# ----------------------------------------------------------------------------------- npz entries
def _entries() -> dict[str, np.ndarray]:
    with np.load(io.BytesIO(S["npz"][1])) as z:
        return {k: z[k] for k in z.files}


_arrays = st.one_of(
    st.sampled_from([np.zeros((3, 3, 3)), np.zeros((0, 3, 3)), np.full((3, 3, 3), np.nan), np.array(1e300),
                     np.array(-1.0), np.array(0.0), np.array(["a", "b", "a"]), np.array([-1, 0, 0]),
                     np.array([-1, 5, 0]), np.array([255, 0, 1], np.uint8), np.zeros((3, 3)), np.zeros((3, 3, 4)),
                     np.array("x"), np.zeros(3, bool),
                     np.array([[1 + 2j]]), np.zeros((3, 2, 3), np.float16), np.array([2**62, 1, 2], np.int64)]),
    st.builds(lambda s, v: np.full(s, v), st.lists(st.integers(0, 4), max_size=3).map(tuple),
              st.floats(allow_nan=True, allow_infinity=True)),
)
_meta_texts = st.one_of(
    _json_value.map(lambda v: json.dumps(v, allow_nan=True)),
    st.sampled_from([
        '{"format": "bvh", "up": "y", "unit_scale": 0.01, "joint_names": ["hips", "spine", "head"], '
        '"channels": [["Foo"], [], ["Xrotation"]]}',
        '{"format": "bvh", "up": "y", "unit_scale": 0.01, "joint_names": ["hips", "spine", "head"], '
        '"channels": [7, null, "Xrotation"], "euler_ref": [[1, 2], "x", null], "euler_mode": ["a", 1, null], '
        '"root_offset": [1, 2], "frame_time_text": "zero"}',
        '{"format": "bvh", "up": "q", "unit_scale": -1, "joint_names": ["hips", "spine", "head"], '
        '"channels": [[], [], []]}',
        '{"format": "deepmimic", "joint_types": ["none", "spherical", "revolute"], "character": "/nonexistent"}',
        '{"format": "deepmimic", "joint_types": ["none", "spherical", "revolute"], "up": "z", "unit_scale": 0}',
        '{"format": "hml263", "features": {"__ndarray__": ["a"], "dtype": "str", "shape": [1]}}',
        '{"format": "mdm", "mdm": {"lengths": "x", "text": 5}, "padded_frames": "9", "padding": 3, "dtype": "U3"}',
        '{"format": "mdm", "mdm": {"lengths": [1, 2, 3]}, "padded_frames": 100000000000, "dtype": "<c16"}',
        '{"format": "hml-joints", "dtype": "bogus", "up": "x"}',
        '{"a": {"__ndarray__": [1], "dtype": "<f8", "shape": [10000000000]}}',
        '{"a": {"__ndarray__": [1], "dtype": "O", "shape": [1]}}',
        '{"a": {"__ndarray__": [[1]], "dtype": "<c16", "shape": [1]}}',
    ]),
)


@FUZZ
@given(changes=st.dictionaries(st.sampled_from(["npz_version", "joint_names", "parents", "offsets", "end_site", "fps",
                                                "positions", "root_pos", "rotations", "translations", "qpos",
                                                "qpos_fps", "mjcf"]),
                               st.none() | _arrays, max_size=3),
       meta=st.none() | _meta_texts)
def test_npz_entry_mutations(tmp_path: Path, changes, meta) -> None:
    """Entries dropped or replaced by arrays of other shapes, dtypes and values; hostile meta_json."""
    e = _entries()
    for k, v in changes.items():
        if v is None:
            e.pop(k, None)
        else:
            e[k] = v
    if meta is not None:
        e["meta_json"] = np.array(meta)
    buf = io.BytesIO()
    np.savez(buf, **e)
    check_load(tmp_path, "clip.npz", buf.getvalue())


@FUZZ
@given(method=st.sampled_from([zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED, zipfile.ZIP_BZIP2, zipfile.ZIP_LZMA]),
       flips=st.lists(st.integers(0, 10**6), max_size=3), extra=st.sampled_from(["", "notes.txt", "dir/", "x.npy"]))
def test_npz_archive_mutations(tmp_path: Path, method: int, flips, extra: str) -> None:
    """Compressed archives with flipped bits (CRC and stream errors), extra members, junk entries."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=method) as zf:
        for k, v in _entries().items():
            b = io.BytesIO()
            np.lib.format.write_array(b, v)
            zf.writestr(f"{k}.npy", b.getvalue())
        if extra:
            zf.writestr(extra, b"" if extra.endswith("/") else b"junk")
    data = bytearray(buf.getvalue())
    for f in flips:
        data[f % len(data)] ^= 0x10
    check_load(tmp_path, "clip.npz", bytes(data))


# ----------------------------------------------------------------------------------- MDM pickles
_plain = st.recursive(
    st.one_of(st.none(), st.booleans(), st.integers(-(2**70), 2**70), st.floats(), st.text(max_size=6),
              st.binary(max_size=6), st.complex_numbers(max_magnitude=1e6)),
    lambda c: st.lists(c, max_size=4) | st.tuples(c, c) | st.dictionaries(st.text(max_size=4), c, max_size=3)
    | st.frozensets(st.integers(0, 9), max_size=3),
    max_leaves=12,
)
_mdm_arrays = st.sampled_from([
    np.zeros((1, 22, 3, 4), np.float32), np.zeros((2, 22, 3, 1), np.float64), np.zeros((0, 22, 3, 4)),
    np.zeros((1, 22, 3, 0)), np.full((1, 22, 3, 2), np.inf), np.zeros((1, 22, 3, 2), np.int16), np.zeros((22, 3, 4)),
    np.array([4]), np.array([0]), np.array([5, 5]), np.array([2.0]), np.array([2.5]), np.array(["a"]),
    np.array([None], dtype=object), np.zeros((1, 22, 3, 4), np.float32) + 1e30,
])


@FUZZ
@given(values=st.dictionaries(st.sampled_from(["motion", "lengths", "text", "num_samples", "num_repetitions", "x"]),
                              st.one_of(_plain, _mdm_arrays), max_size=5),
       protocol=st.integers(2, 5), wrap=st.sampled_from(["dict", "list", "bare"]))
def test_mdm_results_of_any_plain_values(tmp_path: Path, values, protocol: int, wrap: str) -> None:
    """MDM results dicts (or not-dicts) made of arbitrary plain values and arrays, any pickle protocol."""
    obj = values if wrap == "dict" else list(values.values()) if wrap == "list" else values.get("motion", 0)
    arr = np.empty((), dtype=object)
    arr[()] = obj
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": "|O", "fortran_order": False, "shape": ()})
    buf.write(pickle.dumps(arr, protocol=protocol))
    check_load(tmp_path, "results.npy", b"\x93NUMPY\x01\x00" + buf.getvalue()[8:])


@FUZZ
@given(flips=st.lists(st.tuples(st.integers(0, 10**6), st.integers(0, 255)), min_size=1, max_size=3))
def test_mdm_pickle_opcode_mutations(tmp_path: Path, flips) -> None:
    """Bytes of the pickle payload overwritten (opcodes, lengths, memo indices, global names)."""
    src = bytearray(S["mdm"][1])
    hlen = int.from_bytes(src[8:10], "little")
    start = 10 + hlen
    for pos, val in flips:
        src[start + pos % (len(src) - start)] = val
    check_load(tmp_path, "results.npy", bytes(src))


# ----------------------------------------------------------------------------------- the CLI
@settings(FUZZ, max_examples=max(10, EXAMPLES // 3))
@given(fmt=st.sampled_from(list(S)), data=st.data(), out_ext=st.sampled_from([".npz", ".bvh", ".npy", ".txt"]))
def test_cli_on_mutated_files(tmp_path: Path, capsys, fmt: str, data, out_ext: str) -> None:
    """``physproj convert`` (to any format) and ``physproj metrics --joints-only`` on mutated files:
    exit 0, or exit 2 with one stderr line; never an internal error (exit 1), never a warning."""
    from physproj.cli import main

    p = _write(tmp_path, S[fmt][0], data.draw(_mutated(fmt)))
    out = p.parent / ("converted" + out_ext)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with _alarm(HANG_SECONDS):
            for argv in (["convert", str(p), "-o", str(out)], ["metrics", "--joints-only", str(p)]):
                rc = main(argv)
                err = capsys.readouterr().err
                assert rc in (0, 2), err
                assert rc == 0 or len(err.splitlines()) == 1, err


_np_arrays = st.builds(
    lambda dt, shape, fortran, seed: _rand_array(dt, shape, fortran, seed),
    st.sampled_from(["<f4", ">f8", "<f2", "<i8", ">i4", "|u1", "|b1", "<c16", "<U3", "|S2", "O"]),
    st.lists(st.integers(0, 4), max_size=3).map(tuple), st.booleans(), st.integers(0, 2**32 - 1),
)


def _rand_array(dt: str, shape: tuple, fortran: bool, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    n = int(np.prod(shape))
    if dt == "O":
        flat = np.empty(n, dtype=object)
        for i in range(n):
            flat[i] = [None, "s", 1.5, np.arange(i % 3, dtype=np.int16), (i, "t")][i % 5]
        a = flat.reshape(shape)
    else:
        a = np.frombuffer(rng.integers(0, 256, n * np.dtype(dt).itemsize, dtype=np.uint8).tobytes(), dtype=dt)
        a = a.reshape(shape)
    return np.asfortranarray(a) if fortran else a


def _same(a, b) -> bool:
    if isinstance(a, np.ndarray):
        return (isinstance(b, np.ndarray) and a.dtype == b.dtype and a.shape == b.shape
                and a.flags.f_contiguous == b.flags.f_contiguous and a.flags.c_contiguous == b.flags.c_contiguous
                and all(_same(x, y) for x, y in zip(a.ravel(order="K").tolist() if a.dtype.hasobject else [a.tobytes()],
                                                    b.ravel(order="K").tolist() if b.dtype.hasobject else [b.tobytes()])))
    if isinstance(a, (list, tuple)):
        return type(a) is type(b) and len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, dict):
        return type(b) is dict and list(a) == list(b) and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, float) and a != a:
        return isinstance(b, float) and b != b
    return type(a) is type(b) and a == b


@FUZZ
@given(value=st.recursive(st.one_of(_plain, _np_arrays), lambda c: st.lists(c, max_size=3)
                          | st.dictionaries(st.text(max_size=3), c, max_size=3), max_leaves=8),
       protocol=st.integers(2, 5))
def test_safe_unpickler_agrees_with_pickle(value, protocol: int) -> None:
    """On legitimate data the restricted unpickler (which rebuilds arrays and dtypes itself instead of
    letting numpy trust the pickle's states) gives exactly what ``pickle.loads`` gives: same values,
    dtypes (byte order included), shapes and memory order."""
    data = pickle.dumps(value, protocol=protocol)
    assert _same(pickle.loads(data), safe_loads(data, "mem"))


# ----------------------------------------------------------------------------------- found by fuzzing
def test_regression_huge_quaternion_component(tmp_path: Path) -> None:
    """A DeepMimic quaternion with a component of 1.34e154: its squared norm overflowed to inf, the
    normalised quaternion became zero and scipy raised ValueError. Now it is normalised without
    overflow (a rotation does not care about scale)."""
    d = json.loads(S["deepmimic"][1])
    d["Frames"][0][8] = 1.3407807929942597e154  # chest w
    ms = check_load(tmp_path, "walk.txt", json.dumps(d).encode())
    assert ms and np.allclose(np.linalg.norm(ms[0].rotations, axis=-1), 1.0)


def test_regression_long_and_multiline_messages(tmp_path: Path) -> None:
    """An ``npz_version`` holding an array printed its repr (many lines); a corrupt compressed member
    put 3 kB of raw bytes in the message. Both are one short line now."""
    e = _entries()
    e["npz_version"] = np.zeros((3, 3, 3))
    buf = io.BytesIO()
    np.savez(buf, **e)
    p = _write(tmp_path, "clip.npz", buf.getvalue())
    with pytest.raises(InputError, match="npz_version must be an integer scalar") as ei:
        pio.load(p)
    assert "\n" not in str(ei.value)
    raw = bytearray(S["npz"][1])
    raw[30:42] = b"x" * 12  # the first member's name in its local header no longer matches the directory
    p = _write(tmp_path, "clip.npz", bytes(raw))
    with pytest.raises(InputError) as ei:
        pio.load(p)
    assert len(str(ei.value)) <= len(str(p)) + 2 + pio.MAX_PROBLEM_CHARS and "\n" not in str(ei.value)


def test_regression_hostile_bvh_layout_in_meta(tmp_path: Path) -> None:
    """An npz whose meta claims a BVH layout with unknown channels made the BVH writer raise KeyError.
    The writer now checks the layout and falls back to its default one; joint names that would
    break the file (braces, newlines) are rewritten. The written file reads back."""
    e = _entries()
    e["joint_names"] = np.array(["hips {", "spine\nMOTION", "}"])
    e["meta_json"] = np.array(json.dumps({"format": "bvh", "up": "y", "unit_scale": 0.01,
                                          "joint_names": ["hips {", "spine\nMOTION", "}"],
                                          "channels": [["Foo"], [], ["Xrotation"]], "euler_ref": "abc"}))
    buf = io.BytesIO()
    np.savez(buf, **e)
    p = _write(tmp_path, "clip.npz", buf.getvalue())
    m = pio.load(p)[0]
    files = pio.dump([m], p.with_name("out.bvh"), "bvh")
    out = p.with_name("out.bvh")
    out.write_bytes(files[out])
    back = pio.load(out)[0]
    assert back.skeleton.num_joints == 3
    np.testing.assert_allclose(back.positions, m.positions, atol=1e-5)
