"""physproj's own lossless clip format: one clip per ``.npz`` (a zip of ``.npy`` arrays).

Loadable with ``np.load(path, allow_pickle=False)``: every entry is a plain numeric or unicode
array, never an object array. Entries, in this fixed order (all Z-up, metres, wxyz)::

    npz_version   ()        int64, 1
    joint_names   (J,)      unicode
    parents       (J,)      int64, -1 for the root
    offsets       (J, 3)    float64
    end_site      (J,)      bool
    fps           ()        float64
    positions     (T, J, 3) float64, global joint positions
    root_pos      (T, 3)    float64  } only for motions with rotations
    rotations     (T, J, 4) float64  } (position-only motions have neither)
    translations  (T, J, 3) float64, only if the motion animates translations
    qpos          (T', nq)  float64, only with a simulated trajectory
    qpos_fps      ()        float64, only if set
    mjcf          ()        unicode, the humanoid's MJCF, only if set
    meta_json     ()        unicode, ``Motion.meta`` as JSON

``meta_json`` keeps everything a writer of the source format needs (BVH channel layout, MDM text,
DeepMimic loop / joint types, ...), so a clip read from BVH/MDM/DeepMimic, saved to npz and read
back can still be written to its own format. JSON cannot hold every Python value, so:
numpy arrays are stored as ``{"__ndarray__": nested list, "dtype": ..., "shape": [...]}`` and come
back as arrays of the same dtype and shape; numpy scalars become Python numbers; tuples become lists;
mapping keys become strings; ``Path`` and any other non-JSON value is stored as ``str(value)``.
Non-finite floats use JSON's common ``NaN`` / ``Infinity`` extension.

Bytes are deterministic: the zip is written here with fixed entry order, fixed timestamps
(1980-01-01), fixed permissions and no compression, each entry the ``np.lib.format`` ``.npy`` bytes
of a little-endian C-contiguous array. Equal motions give byte-identical files.

Several motions: ``dump([m0, m1], "out/NAME.npz")`` -> ``out/NAME_000.npz``, ``out/NAME_001.npz``.
"""

from __future__ import annotations

import io
import json
import re
import zipfile
from collections.abc import Mapping, Sequence
from pathlib import Path, PurePath
from typing import Any

import numpy as np

from ..errors import InputError, UsageError
from ..motion import Motion, Skeleton
from .common import (
    MAX_INPUT_BYTES,
    MAX_JOINTS,
    MAX_JSON_DEPTH,
    ReadOptions,
    WriteOptions,
    nested_deeper_than,
    numbered_paths,
    one_line,
    read_bytes,
)
from .safe_pickle import load_npy

__all__ = [
    "NAME", "EXTENSIONS", "VERSION", "sniff", "read", "dump", "encode", "decode", "meta_to_json", "meta_from_json",
    "numbered_paths",
]

NAME = "npz"
EXTENSIONS = (".npz",)
#: Files of this format are always Z-up (physproj's own convention): ``ReadOptions.up`` may be auto or "z", nothing else.
FIXED_UP = "z"
VERSION = 1

_ZIP_DATE = (1980, 1, 1, 0, 0, 0)
_REQUIRED = ("joint_names", "parents", "offsets", "fps", "positions")
_KNOWN = (
    "npz_version",
    "joint_names",
    "parents",
    "offsets",
    "end_site",
    "fps",
    "positions",
    "root_pos",
    "rotations",
    "translations",
    "qpos",
    "qpos_fps",
    "mjcf",
    "meta_json",
)


# ---------------------------------------------------------------------------------------------- meta <-> JSON
def _to_jsonable(v: Any) -> Any:
    if isinstance(v, np.ndarray):
        if v.dtype.kind not in "biufcUS":
            return {"__ndarray__": [str(x) for x in v.ravel().tolist()], "dtype": "str", "shape": list(v.shape)}
        if v.dtype.kind == "c":
            return {"__ndarray__": [[z.real, z.imag] for z in v.ravel().tolist()], "dtype": v.dtype.str,
                    "shape": list(v.shape)}
        data = v.astype(str).tolist() if v.dtype.kind == "S" else v.tolist()
        return {"__ndarray__": data, "dtype": "str" if v.dtype.kind in "US" else v.dtype.str, "shape": list(v.shape)}
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, Mapping):
        return {str(k): _to_jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_to_jsonable(x) for x in v]
    if v is None or isinstance(v, (bool, int, float, str)):
        return v
    if isinstance(v, PurePath):
        return str(v)
    return str(v)


#: Largest array a tagged meta_json value may decode to. A string array takes its longest
#: string's width for every element: one long string among many empty ones is a memory bomb.
_MAX_META_ARRAY_BYTES = 256 * 1024**2


def _array_from_jsonable(v: Mapping[str, Any]) -> np.ndarray:
    shape = tuple(int(s) for s in v["shape"])
    if v["dtype"] == "str":
        obj = np.array(v["__ndarray__"], dtype=object)
        longest = max((len(x) if isinstance(x, str) else len(str(x)) for x in obj.ravel().tolist()), default=0)
        if 4 * longest * obj.size > _MAX_META_ARRAY_BYTES:
            raise ValueError(f"a string array of {obj.size} x {longest} characters is too large")
        return obj.astype(str).reshape(shape)
    dt = np.dtype(v["dtype"])
    if dt.kind not in "biufc" or dt.itemsize > 32:  # what _to_jsonable writes; no wide or object types
        raise ValueError(f"unsupported array dtype {dt.str!r}")
    if dt.kind == "c":
        flat = np.array([complex(a, b) for a, b in v["__ndarray__"]], dtype=dt)
        return flat.reshape(shape)
    return np.array(v["__ndarray__"], dtype=dt).reshape(shape)


def _from_jsonable(v: Any) -> Any:
    if isinstance(v, dict):
        if set(v) == {"__ndarray__", "dtype", "shape"}:
            return _array_from_jsonable(v)
        return {k: _from_jsonable(x) for k, x in v.items()}
    if isinstance(v, list):
        return [_from_jsonable(x) for x in v]
    return v


def meta_to_json(meta: Mapping[str, Any]) -> str:
    """``meta`` as JSON text, numpy arrays tagged to come back as arrays.

    Keys keep their insertion order (writers may rely on it, e.g. a channel layout keyed by joint),
    so the text is deterministic for a given meta.
    """
    return json.dumps(_to_jsonable(dict(meta)), separators=(",", ":"), allow_nan=True)


def meta_from_json(text: str) -> dict[str, Any]:
    """Inverse of :func:`meta_to_json`."""
    data = json.loads(text)
    if nested_deeper_than(data, 2 * MAX_JSON_DEPTH):  # a DeepMimic file's extra keys sit 2 levels down
        raise ValueError("nested too deeply")
    if not isinstance(data, dict):
        raise ValueError("meta_json is not a JSON object")
    return _from_jsonable(data)


# ---------------------------------------------------------------------------------------------- write
def _npy_bytes(arr: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array(buf, arr, allow_pickle=False)
    return buf.getvalue()


def _le(arr: Any, dtype: str) -> np.ndarray:
    return np.ascontiguousarray(np.asarray(arr), dtype=np.dtype(dtype).newbyteorder("<"))


def _entries(m: Motion) -> list[tuple[str, np.ndarray]]:
    sk = m.skeleton
    e: list[tuple[str, np.ndarray]] = [
        ("npz_version", np.array(VERSION, dtype="<i8")),
        ("joint_names", np.array(sk.names, dtype=str)),
        ("parents", _le(sk.parents, "i8")),
        ("offsets", _le(sk.offsets, "f8")),
        ("end_site", _le(sk.end_site, "?")),
        ("fps", np.array(m.fps, dtype="<f8")),
        ("positions", _le(m.positions, "f8")),
    ]
    if m.rotations is not None:
        e.append(("root_pos", _le(m.root_pos, "f8")))
        e.append(("rotations", _le(m.rotations, "f8")))
    if m.translations is not None:
        e.append(("translations", _le(m.translations, "f8")))
    if m.qpos is not None:
        e.append(("qpos", _le(m.qpos, "f8")))
    if m.qpos_fps is not None:
        e.append(("qpos_fps", np.array(float(m.qpos_fps), dtype="<f8")))
    if m.mjcf is not None:
        e.append(("mjcf", np.array(str(m.mjcf), dtype=str)))
    e.append(("meta_json", np.array(meta_to_json(m.meta), dtype=str)))
    return e


def encode(m: Motion) -> bytes:
    """The npz bytes of one motion (deterministic)."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_STORED, allowZip64=True) as zf:
        for key, arr in _entries(m):
            info = zipfile.ZipInfo(f"{key}.npy", date_time=_ZIP_DATE)
            info.compress_type = zipfile.ZIP_STORED
            info.create_system = 3  # unix, whatever machine writes it
            info.external_attr = 0o644 << 16
            zf.writestr(info, _npy_bytes(arr))
    return buf.getvalue()


def dump(motions: Sequence[Motion], path: Path, options: WriteOptions | None = None) -> dict[Path, bytes]:
    """One npz per motion (several: ``NAME_000.npz``, ...). No disk I/O."""
    motions = list(motions)
    if not motions:
        raise UsageError("npz output: no motions to write")
    return {p: encode(m) for p, m in zip(numbered_paths(path, len(motions)), motions)}


# ---------------------------------------------------------------------------------------------- read
def sniff(path: Path, head: bytes) -> bool:
    """A zip whose first entry is an ``.npy`` array (what ``np.savez`` and :func:`dump` write)."""
    if not head.startswith(b"PK\x03\x04") or len(head) < 30:
        return False
    n = int.from_bytes(head[26:28], "little")
    return head[30 : 30 + n].endswith(b".npy")


def _finite(path: Any, key: str, a: np.ndarray) -> None:
    if not np.all(np.isfinite(a)):
        idx = tuple(int(i) for i in np.argwhere(~np.isfinite(a))[0])
        raise InputError(path, f"{key} holds non-finite values (first at index {idx})")


def _float(path: Any, key: str, a: np.ndarray, shape: tuple[int | None, ...]) -> np.ndarray:
    if a.dtype.kind not in "fiu":
        raise InputError(path, f"{key} is not a float array (dtype {a.dtype})")
    if a.ndim != len(shape) or any(s is not None and s != d for s, d in zip(shape, a.shape)):
        want = "(" + ", ".join("?" if s is None else str(s) for s in shape) + ("," if len(shape) == 1 else "") + ")"
        raise InputError(path, f"{key} has shape {a.shape}, expected {want}")
    a = a.astype(np.float64)
    _finite(path, key, a)
    return a


def _text(path: Any, key: str, a: np.ndarray) -> str:
    if a.dtype.kind != "U" or a.shape != ():
        raise InputError(path, f"{key} is not a unicode string (dtype {a.dtype}, shape {a.shape})")
    return str(a[()])


def decode(arrays: Mapping[str, np.ndarray], path: Any = None) -> Motion:
    """Build a :class:`Motion` from the npz entries (``key -> array``), validating everything."""
    missing = [k for k in _REQUIRED if k not in arrays]
    if missing:
        has = ", ".join(arrays) or "nothing"
        raise InputError(path, f"not a physproj npz: missing {', '.join(missing)} (has {has})")
    if "npz_version" in arrays:
        v = arrays["npz_version"]
        if v.shape != () or v.dtype.kind not in "iu":
            raise InputError(path, f"npz_version must be an integer scalar, got dtype {v.dtype} shape {v.shape}")
        if int(v) > VERSION:
            raise InputError(path, f"npz_version {int(v)} is newer than this physproj reads ({VERSION})")
    names = arrays["joint_names"]
    if names.dtype.kind != "U" or names.ndim != 1 or names.size == 0:
        raise InputError(
            path, f"joint_names must be a non-empty 1-D unicode array (dtype {names.dtype}, shape {names.shape})"
        )
    J = names.shape[0]
    if J > MAX_JOINTS:
        raise InputError(path, f"{J} joints; at most {MAX_JOINTS} are supported")
    parents = arrays["parents"]
    if parents.dtype.kind not in "iu" or parents.shape != (J,):
        raise InputError(path, f"parents must be ({J},) integers, got dtype {parents.dtype} shape {parents.shape}")
    offsets = _float(path, "offsets", arrays["offsets"], (J, 3))
    end_site = arrays.get("end_site")
    if end_site is not None and (end_site.dtype.kind != "b" or end_site.shape != (J,)):
        raise InputError(path, f"end_site must be ({J},) bool, got dtype {end_site.dtype} shape {end_site.shape}")
    fps = _float(path, "fps", arrays["fps"], ())
    if not fps > 0:
        raise InputError(path, f"fps must be positive, got {float(fps)}")
    try:
        skel = Skeleton(tuple(str(n) for n in names), parents.astype(np.int64), offsets, end_site)
    except ValueError as e:
        raise InputError(path, f"bad skeleton: {one_line(e)}") from None

    positions = _float(path, "positions", arrays["positions"], (None, J, 3))
    T = positions.shape[0]
    if T == 0:
        raise InputError(path, "positions has no frames")
    has_rp, has_rot = "root_pos" in arrays, "rotations" in arrays
    if has_rp != has_rot:
        raise InputError(path, "root_pos and rotations must both be present or both absent")
    root_pos = rotations = translations = None
    if has_rot:
        root_pos = _float(path, "root_pos", arrays["root_pos"], (T, 3))
        rotations = _float(path, "rotations", arrays["rotations"], (T, J, 4))
        norms = np.linalg.norm(rotations, axis=-1)
        if np.any(norms < 1e-8):
            idx = tuple(int(i) for i in np.argwhere(norms < 1e-8)[0])
            raise InputError(path, f"rotations holds a zero quaternion (frame, joint) {idx}")
    if "translations" in arrays:
        translations = _float(path, "translations", arrays["translations"], (T, J, 3))
    qpos = qpos_fps = mjcf = None
    if "qpos" in arrays:
        qpos = _float(path, "qpos", arrays["qpos"], (None, None))
    if "qpos_fps" in arrays:
        qpos_fps = float(_float(path, "qpos_fps", arrays["qpos_fps"], ()))
        if not qpos_fps > 0:
            raise InputError(path, f"qpos_fps must be positive, got {qpos_fps}")
    if "mjcf" in arrays:
        mjcf = _text(path, "mjcf", arrays["mjcf"])
        _check_mjcf(path, mjcf, None if qpos is None else qpos.shape[1])
    meta: dict[str, Any] = {}
    if "meta_json" in arrays:
        try:
            meta = meta_from_json(_text(path, "meta_json", arrays["meta_json"]))
        except (ValueError, TypeError, KeyError, OverflowError) as e:
            raise InputError(path, f"meta_json is not valid: {one_line(e)}") from None
        except RecursionError:
            raise InputError(path, "meta_json is not valid: nested too deeply") from None
    try:
        return Motion(skel, float(fps), positions, root_pos, rotations, translations, meta, qpos, qpos_fps, mjcf)
    except ValueError as e:
        raise InputError(path, f"inconsistent arrays: {one_line(e)}") from None


def _read_entries(p: Path, data: bytes) -> dict[str, np.ndarray]:
    """The ``.npy`` entries of the zip ``data`` (``key -> array``), none trusted.

    Not ``np.load``: that allocates what an entry's header declares before reading it (a 100-byte
    entry can ask for terabytes). Here the zip's declared sizes are summed and capped first, each
    entry is decompressed (never past its declared size, CRC checked) and decoded by
    :func:`~physproj.io.safe_pickle.load_npy`, which checks the header against the bytes present
    and refuses object arrays. Other members (not ``.npy``) are ignored, as ``np.savez`` writes none.
    """
    try:
        zf = zipfile.ZipFile(io.BytesIO(data))
    except Exception as e:  # BadZipFile, LargeZipFile, struct/EOF/value errors of a mangled directory
        raise InputError(p, f"corrupt or truncated npz archive: {one_line(e)}") from None
    arrays: dict[str, np.ndarray] = {}
    total = 0
    with zf:
        for info in zf.infolist():
            if info.is_dir() or not info.filename.endswith(".npy"):
                continue
            key = info.filename[: -len(".npy")]
            total += max(info.file_size, 0)
            if total > MAX_INPUT_BYTES:
                raise InputError(p, f"npz entries expand to more than {MAX_INPUT_BYTES} bytes")
            try:
                raw = zf.read(info)
            except Exception as e:  # bad CRC, corrupt deflate stream, encryption, unknown compression
                raise InputError(
                    p, f"corrupt or truncated npz archive: entry {key!r}: {type(e).__name__}: {one_line(e)}"
                ) from None
            try:
                arrays[key] = load_npy(None, raw, allow_objects=False)
            except InputError as e:
                if "pickled Python objects" in e.problem:
                    raise InputError(p, f"entry {key!r} is an object array (pickled data is refused)") from None
                raise InputError(p, f"entry {key!r} is not a valid .npy array: {e.problem}") from None
    return arrays


def read(path: Path, options: ReadOptions | None = None) -> list[Motion]:
    """One clip. Raises :class:`InputError` naming ``path`` for any bad input."""
    p = Path(path)
    data = read_bytes(p)
    if not data.startswith(b"PK"):
        kind = "a single .npy array" if data.startswith(b"\x93NUMPY") else "not a zip archive"
        raise InputError(p, f"not an npz file ({kind})")
    return [decode(_read_entries(p, data), p)]


#: MJCF elements and attributes that make MuJoCo open other files: a model stored in a clip must
#: be self-contained (physproj's humanoids are: primitive geoms only), so a stored one that asks
#: for files (``<include file="/etc/passwd"/>``, meshes, textures) is refused before it is parsed
_MJCF_FILE_REFS = re.compile(r"<\s*include\b|\bfile\s*=|\bmeshdir\s*=|\btexturedir\s*=|\bassetdir\s*=", re.IGNORECASE)


def _check_mjcf(path: Path, xml: str, nq: int | None) -> None:
    """InputError unless ``xml`` is a self-contained MJCF that compiles (with ``nq`` position
    coordinates where the file holds ``qpos``)."""
    if _MJCF_FILE_REFS.search(xml):
        raise InputError(path, "mjcf refers to other files (include, file=, asset folders); a stored model must be self-contained")
    import mujoco

    try:
        model = mujoco.MjModel.from_xml_string(xml)
    except ValueError as e:
        raise InputError(path, f"mjcf does not compile: {one_line(e)}") from None
    if nq is not None and model.nq != nq:
        raise InputError(path, f"qpos has {nq} columns but the stored mjcf's model has nq = {model.nq}")
