"""Safe reading of ``.npy`` files, including pickled object arrays (MDM ``results.npy``).

``np.load(path, allow_pickle=True)`` runs whatever the file's pickle asks for: a crafted
``results.npy`` can call ``os.system``. Here the ``.npy`` header is parsed with numpy's own
header readers, numeric payloads are decoded from raw bytes (never unpickled), and object
payloads go to :class:`RestrictedUnpickler`, which resolves only the few globals a pickled
numpy array needs (array reconstruction, ``ndarray``, ``dtype``, scalars, protocol-5 buffers)
plus harmless builtins. Any other global - ``os.system``, ``builtins.eval``, ``subprocess.Popen`` - is
refused *before* it can be called: :class:`InputError` ``"refusing to unpickle os.system"``.
"""

from __future__ import annotations

import io
import pickle
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from numpy.lib import format as npformat

from ..errors import InputError

__all__ = [
    "NpyHeader",
    "RestrictedUnpickler",
    "safe_loads",
    "parse_npy_header",
    "peek_npy_header",
    "load_npy",
    "npy_bytes",
]

try:  # numpy >= 2
    from numpy._core import multiarray as _multiarray
except ImportError:  # pragma: no cover - numpy 1.x
    from numpy.core import multiarray as _multiarray  # type: ignore[no-redef]

# A legitimate pickle creates every array as ``_reconstruct(ndarray, (0,), b"b")`` and then
# fills it with ``__setstate__`` (whose size numpy checks against the data actually present);
# anything bigger at construction time is an attempt to allocate memory out of nothing.
_MAX_RECONSTRUCT_ELEMENTS = 1


class _NdarrayToken:
    """Stands in for ``numpy.ndarray`` inside the pickle.

    Pickles only pass ``ndarray`` as the class argument of ``_reconstruct``; calling it directly
    (``ndarray(huge_shape)``) would allocate uninitialised memory, so the token refuses calls.
    """

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        raise pickle.UnpicklingError("refusing to call numpy.ndarray directly")


_NDARRAY_TOKEN = _NdarrayToken()


def _reconstruct(subtype: Any, shape: Any, dtype: Any) -> np.ndarray:
    if subtype is not _NDARRAY_TOKEN:
        raise pickle.UnpicklingError("array reconstruction of something other than numpy.ndarray")
    n = int(np.prod(np.asarray(shape, dtype=np.int64))) if np.ndim(shape) else int(shape)
    if n > _MAX_RECONSTRUCT_ELEMENTS or n < 0:
        raise pickle.UnpicklingError(f"array reconstruction with an initial shape of {n} elements")
    return _multiarray._reconstruct(np.ndarray, shape, dtype)


def _frombuffer(buf: Any, dtype: Any, shape: Any, order: str) -> np.ndarray:
    # Protocol-5 pickles of arrays: the data come from the pickle's own bytes.
    if not isinstance(buf, (bytes, bytearray, pickle.PickleBuffer)):
        raise pickle.UnpicklingError("array data that is not a byte buffer")
    return np.frombuffer(buf, dtype=np.dtype(dtype)).reshape(shape, order=order).copy()


# (module, name) -> object. Both numpy 1 (``numpy.core``) and numpy 2 (``numpy._core``) names,
# mapped to the objects directly (so numpy.core's deprecated shim is never imported).
_ALLOWED: dict[tuple[str, str], Any] = {
    ("numpy", "ndarray"): _NDARRAY_TOKEN,
    ("numpy", "dtype"): np.dtype,
    ("builtins", "set"): set,
    ("builtins", "frozenset"): frozenset,
    ("builtins", "complex"): complex,
    ("builtins", "bytearray"): bytearray,
    ("__builtin__", "set"): set,
    ("__builtin__", "frozenset"): frozenset,
    ("__builtin__", "complex"): complex,
    # Protocol-2 pickles (Python 2 era files) spell bytes as _codecs.encode(str, "latin1").
    ("_codecs", "encode"): __import__("codecs").encode,
}
for _mod in ("numpy.core.multiarray", "numpy._core.multiarray"):
    _ALLOWED[(_mod, "_reconstruct")] = _reconstruct
    _ALLOWED[(_mod, "scalar")] = _multiarray.scalar
for _mod in ("numpy.core.numeric", "numpy._core.numeric"):
    _ALLOWED[(_mod, "_frombuffer")] = _frombuffer


class RestrictedUnpickler(pickle.Unpickler):
    """An unpickler that resolves only numpy-array globals and harmless builtins."""

    def find_class(self, module: str, name: str) -> Any:
        try:
            return _ALLOWED[(module, name)]
        except KeyError:
            raise _Refused(f"{module}.{name}") from None

    def persistent_load(self, pid: Any) -> Any:
        raise _Refused("a persistent object id")


class _Refused(pickle.UnpicklingError):
    def __init__(self, what: str):
        super().__init__(what)
        self.what = what


def safe_loads(payload: bytes, path: str | Path | None) -> Any:
    """Unpickle ``payload`` with :class:`RestrictedUnpickler`; failures are :class:`InputError`."""
    try:
        return RestrictedUnpickler(io.BytesIO(payload)).load()
    except _Refused as e:
        raise InputError(
            path, f"refusing to unpickle {e.what}: only numpy arrays and plain Python values are allowed"
        ) from None
    except MemoryError:
        raise InputError(path, "pickled data asks for more memory than is available") from None
    except EOFError:
        raise InputError(path, "pickled data is truncated") from None
    except RecursionError:
        raise InputError(path, "pickled data is nested too deeply") from None
    except Exception as e:  # malformed opcodes, bad array states, ... are all bad input
        raise InputError(path, f"malformed pickled data ({type(e).__name__}: {e})") from None


class NpyHeader(NamedTuple):
    """What a ``.npy`` header declares.

    Attributes:
        version: format version, e.g. ``(1, 0)``.
        shape: array shape.
        fortran_order: whether the data are column-major.
        dtype: element type.
        data_offset: byte offset of the array data (or pickle) in the file.
    """

    version: tuple[int, int]
    shape: tuple[int, ...]
    fortran_order: bool
    dtype: np.dtype
    data_offset: int


def _read_header(fh: io.BytesIO) -> NpyHeader:
    version = npformat.read_magic(fh)
    if version == (1, 0):
        shape, fortran, dtype = npformat.read_array_header_1_0(fh)
    elif version == (2, 0):
        shape, fortran, dtype = npformat.read_array_header_2_0(fh)
    elif version == (3, 0) and hasattr(npformat, "_read_array_header"):
        # Version 3 differs from 2 only in a UTF-8 header; numpy has no public reader for it.
        shape, fortran, dtype = npformat._read_array_header(fh, version)
    else:
        raise ValueError(f"unsupported .npy format version {version[0]}.{version[1]}")
    return NpyHeader(tuple(version), tuple(int(s) for s in shape), bool(fortran), np.dtype(dtype), fh.tell())


def parse_npy_header(data: bytes, path: str | Path | None) -> NpyHeader:
    """The header of the ``.npy`` file whose bytes are ``data``; :class:`InputError` if it is not one."""
    if not data:
        raise InputError(path, "file is empty")
    if not data.startswith(b"\x93NUMPY"):
        raise InputError(path, "not a .npy file (no NUMPY magic string)")
    try:
        return _read_header(io.BytesIO(data))
    except Exception as e:
        raise InputError(path, f"malformed or truncated .npy header ({e})") from None


def peek_npy_header(head: bytes) -> NpyHeader | None:
    """Header from the first bytes of a file, or None if they are not a readable ``.npy`` header."""
    if not head.startswith(b"\x93NUMPY"):
        return None
    try:
        return _read_header(io.BytesIO(head))
    except Exception:
        return None


def load_npy(path: str | Path | None, data: bytes, allow_objects: bool = False) -> Any:
    """The array stored in ``data`` (the bytes of a ``.npy`` file), without trusting it.

    Numeric/string arrays are decoded from the raw bytes after checking that the file holds
    exactly as many bytes as the header declares (truncation is reported). Object arrays are
    unpickled with :class:`RestrictedUnpickler` when ``allow_objects``; otherwise refused unread.
    """
    hdr = parse_npy_header(data, path)
    payload = data[hdr.data_offset :]
    if hdr.dtype.hasobject:
        if not allow_objects:
            raise InputError(path, "holds pickled Python objects (dtype object) where a numeric array was expected")
        arr = safe_loads(payload, path)
        if not isinstance(arr, np.ndarray):
            raise InputError(path, f"object .npy payload is a {type(arr).__name__}, not an array")
        if arr.shape != hdr.shape:
            raise InputError(path, f"object array has shape {arr.shape} but the header says {hdr.shape}")
        return arr
    count = int(np.prod(hdr.shape, dtype=np.int64))
    need = count * hdr.dtype.itemsize
    if len(payload) < need:
        raise InputError(
            path,
            f"truncated .npy file: the header declares {need} data bytes ({hdr.dtype} {hdr.shape}), "
            f"the file has {len(payload)}",
        )
    try:
        flat = np.frombuffer(payload, dtype=hdr.dtype, count=count)
    except Exception as e:
        raise InputError(path, f"cannot decode .npy data ({e})") from None
    order = "F" if hdr.fortran_order else "C"
    arr = flat.reshape(hdr.shape, order=order)
    if arr.dtype.byteorder not in ("=", "|") and arr.dtype.isnative is False:
        arr = arr.astype(arr.dtype.newbyteorder("="))
    return np.array(arr, copy=True)


def npy_bytes(arr: np.ndarray) -> bytes:
    """``arr`` as the bytes of a ``.npy`` file, exactly as ``np.save`` writes it."""
    buf = io.BytesIO()
    a = np.asarray(arr)
    np.save(buf, a, allow_pickle=bool(a.dtype.hasobject))
    return buf.getvalue()
