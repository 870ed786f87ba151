"""Safe reading of ``.npy`` files, including pickled object arrays (MDM ``results.npy``).

``np.load(path, allow_pickle=True)`` runs whatever the file's pickle asks for: a crafted
``results.npy`` can call ``os.system``. Here the ``.npy`` header is parsed with numpy's own
header readers, numeric payloads are decoded from raw bytes (never unpickled), and object
payloads go to :class:`RestrictedUnpickler`, which resolves only the few globals a pickled
numpy array needs (array reconstruction, ``ndarray``, ``dtype``, scalars, protocol-5 buffers)
plus harmless builtins. Any other global - ``os.system``, ``builtins.eval``, ``subprocess.Popen`` - is
refused *before* it can be called: :class:`InputError` ``"refusing to unpickle os.system"``.

Refusing globals is not enough: numpy's own ``ndarray.__setstate__`` and ``dtype.__setstate__``
trust their arguments. A pickle can hand a float32 dtype the flags of an object dtype (numpy then
treats raw bytes as object pointers when the array is freed), or give an array a buffer it does
not own. So numpy never sees the pickle's states: ``_reconstruct`` and ``dtype`` return
placeholders (:class:`_PendingArray`, :class:`_PendingDtype`) whose ``__setstate__`` validates
the state and builds a fresh array or dtype from it (plain numeric, bool, string and object
dtypes only; no structured, sub-array or datetime dtypes, no flags), and the placeholders are
swapped for what they built once the pickle is read. That pass also refuses reference cycles,
nesting deeper than :data:`MAX_PICKLE_DEPTH` and values with more than :data:`MAX_PICKLE_NODES`
elements (a DAG of shared lists would expand exponentially in ``str`` or JSON encoding).
"""

from __future__ import annotations

import codecs
import io
import math
import pickle
import pickletools
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from numpy.lib import format as npformat

from ..errors import InputError
from .common import one_line

__all__ = [
    "NpyHeader",
    "RestrictedUnpickler",
    "safe_loads",
    "parse_npy_header",
    "peek_npy_header",
    "load_npy",
    "npy_bytes",
    "MAX_PICKLE_DEPTH",
    "MAX_PICKLE_NODES",
]

#: Limits on an unpickled value (see the module docstring). MDM results are a flat dict of a few
#: arrays, strings and numbers.
MAX_PICKLE_DEPTH = 32
MAX_PICKLE_NODES = 1_000_000
#: dtype kinds a pickled array may have: bool, integers, floats, complex, str, bytes, object.
_DTYPE_KINDS = "biufcUSO"


class _Bad(pickle.UnpicklingError):
    """A pickle whose content (not its opcodes) is unacceptable; the message reads after "pickled data"."""


class _Frozen:
    """An allowed global: a callable that the pickle's BUILD opcode cannot modify (no ``__dict__``,
    attribute assignment refused), so one file cannot change how the next is read."""

    __slots__ = ("_f", "_name")

    def __init__(self, f: Any, name: str):
        object.__setattr__(self, "_f", f)
        object.__setattr__(self, "_name", name)

    def __setattr__(self, key: str, value: Any) -> None:
        raise pickle.UnpicklingError(f"refusing to modify {self._name}")

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        if kwargs:
            raise pickle.UnpicklingError(f"{self._name} called with keyword arguments")
        return self._f(*args)

    def __reduce__(self) -> Any:  # pragma: no cover - never pickled
        raise TypeError("not picklable")


def _refuse_ndarray_call(*args: Any) -> Any:
    # Pickles only pass ndarray as the class argument of _reconstruct; calling it directly
    # (ndarray(huge_shape)) would allocate uninitialised memory.
    raise pickle.UnpicklingError("refusing to call numpy.ndarray directly")


_NDARRAY_TOKEN = _Frozen(_refuse_ndarray_call, "numpy.ndarray")


def _as_dtype(d: Any) -> np.dtype:
    if isinstance(d, _PendingDtype):
        return d.result()
    raise pickle.UnpicklingError(f"expected a numpy dtype, got {type(d).__name__}")


def _as_shape(shape: Any) -> tuple[int, ...]:
    if isinstance(shape, int) and not isinstance(shape, bool):
        shape = (shape,)
    if not isinstance(shape, tuple) or len(shape) > 32:
        raise pickle.UnpicklingError("array shape is not a tuple of at most 32 integers")
    if not all(isinstance(n, int) and not isinstance(n, bool) and 0 <= n < 2**62 for n in shape):
        raise pickle.UnpicklingError(f"array shape {one_line(shape, 80)} is not made of non-negative integers")
    return shape


def _array_from(shape: tuple[int, ...], dt: np.dtype, fortran: bool, data: Any) -> np.ndarray:
    """A fresh array ``shape`` of ``dt`` from the pickle's data: bytes (exactly as many as the
    shape needs) or, for object arrays, a list of exactly that many values."""
    count = math.prod(shape)
    order = "F" if fortran else "C"
    if dt.hasobject:
        if not isinstance(data, list) or len(data) != count:
            raise pickle.UnpicklingError(f"object array state holds {type(data).__name__}, not {count} values")
        arr = np.empty(count, dtype=object)
        for i, v in enumerate(data):
            arr[i] = v
        # numpy lists object elements in C order whatever the flag says (its _getlist_pkl iterates so)
        arr = arr.reshape(shape)
        return np.asfortranarray(arr) if fortran else arr
    if isinstance(data, str):  # protocol 0/1 spell bytes as latin-1 text
        data = data.encode("latin-1")
    if not isinstance(data, (bytes, bytearray, pickle.PickleBuffer)):
        raise pickle.UnpicklingError(f"array data is a {type(data).__name__}, not bytes")
    raw = bytes(data)
    if len(raw) != count * dt.itemsize:
        raise pickle.UnpicklingError(
            f"array data has {len(raw)} bytes, its shape {shape} of {dt} needs {count * dt.itemsize}"
        )
    return np.frombuffer(raw, dtype=dt, count=count).reshape(shape, order=order).copy(order="K")


class _PendingDtype:
    """What ``numpy.dtype(obj, align, copy)`` gives inside the pickle; BUILD's state may set the
    byte order and must agree with the rest. Unhashable, like the arrays it stands next to."""

    __slots__ = ("_dtype", "_built")
    __hash__ = None  # type: ignore[assignment]

    def __init__(self, obj: Any = None, align: Any = False, copy: Any = True):
        if not isinstance(obj, str) or len(obj) > 32:
            raise pickle.UnpicklingError("dtype built from something other than a short type code")
        try:
            dt = np.dtype(obj)
        except Exception:
            raise pickle.UnpicklingError(f"unknown dtype {obj!r}") from None
        if dt.kind not in _DTYPE_KINDS or dt.fields is not None or dt.subdtype is not None:
            raise pickle.UnpicklingError(f"dtype {obj!r} is not a plain numeric, string or object type")
        self._dtype = dt
        self._built = False

    def __setstate__(self, state: Any) -> None:
        if self._built:
            raise pickle.UnpicklingError("dtype state set twice")
        self._built = True
        if not isinstance(state, tuple) or len(state) not in (8, 9) or state[0] not in (3, 4):
            raise pickle.UnpicklingError("unsupported dtype state")
        _, byteorder, subarray, names, fields, elsize, _alignment, _flags = state[:8]  # flags: ignored
        if subarray is not None or names is not None or fields is not None:
            raise pickle.UnpicklingError("structured and sub-array dtypes are not supported")
        if byteorder not in ("<", ">", "|", "="):
            raise pickle.UnpicklingError(f"dtype byte order {one_line(repr(byteorder), 20)}")
        if not (isinstance(elsize, int) and elsize in (-1, self._dtype.itemsize)):
            raise pickle.UnpicklingError("dtype item size disagrees with its type code")
        if byteorder in "<>" and self._dtype.itemsize > 1 and self._dtype.kind != "O":
            self._dtype = self._dtype.newbyteorder(byteorder)

    def result(self) -> np.dtype:
        return self._dtype


class _PendingArray:
    """What ``_reconstruct(ndarray, shape, typecode)`` gives inside the pickle; BUILD's state
    ``(version, shape, dtype, fortran, data)`` becomes a fresh array (:func:`_array_from`)."""

    __slots__ = ("_array",)
    __hash__ = None  # type: ignore[assignment]

    def __init__(self) -> None:
        self._array: np.ndarray | None = None

    def __setstate__(self, state: Any) -> None:
        if self._array is not None:
            raise pickle.UnpicklingError("array state set twice")
        if not isinstance(state, tuple) or len(state) not in (4, 5):
            raise pickle.UnpicklingError("unsupported array state")
        if len(state) == 5:
            if state[0] != 1:
                raise pickle.UnpicklingError("unsupported array state version")
            state = state[1:]
        shape, dt, fortran, data = state
        if not isinstance(fortran, bool):
            raise pickle.UnpicklingError("array order flag is not a bool")
        arr = _array_from(_as_shape(shape), _as_dtype(dt), fortran, data)
        if not arr.dtype.isnative:  # as numpy's own __setstate__ does: the array comes back native-endian
            arr = arr.astype(arr.dtype.newbyteorder("="), order="K")
        self._array = arr

    def result(self) -> np.ndarray:
        if self._array is None:
            raise _Bad("holds an array whose data never came (truncated or malformed array state)")
        return self._array


def _reconstruct(subtype: Any, shape: Any, typecode: Any) -> _PendingArray:
    if subtype is not _NDARRAY_TOKEN:
        raise pickle.UnpicklingError("array reconstruction of something other than numpy.ndarray")
    if math.prod(_as_shape(shape)) > 1:  # legitimate pickles start from shape (0,)
        raise pickle.UnpicklingError("array reconstruction with a non-empty initial shape")
    return _PendingArray()


def _frombuffer(buf: Any, dtype: Any, shape: Any, order: Any) -> np.ndarray:
    # Protocol-5 pickles of arrays: the data come from the pickle's own bytes.
    if order not in ("C", "F"):
        raise pickle.UnpicklingError("array order is not 'C' or 'F'")
    dt = _as_dtype(dtype)
    if dt.hasobject:
        raise pickle.UnpicklingError("object array from a raw buffer")
    return _array_from(_as_shape(shape), dt, order == "F", buf)


def _scalar(dtype: Any, data: Any = None) -> Any:
    dt = _as_dtype(dtype)
    if dt.hasobject:
        return data  # numpy.scalar(dtype("O"), obj) is obj itself
    if not isinstance(data, (bytes, bytearray)) or len(data) != dt.itemsize:
        raise pickle.UnpicklingError(f"scalar data is not {dt.itemsize} bytes")
    return np.frombuffer(bytes(data), dtype=dt, count=1)[0]


def _bytearray(*args: Any) -> bytearray:
    # Pickles build a bytearray from its bytes (protocols 2-4); bytearray(10**12) would allocate a
    # terabyte from a dozen pickle bytes.
    if len(args) == 1 and isinstance(args[0], (bytes, bytearray)):
        return bytearray(args[0])
    if len(args) == 2 and isinstance(args[0], str) and args[1] in ("latin-1", "latin1"):
        return bytearray(args[0], "latin-1")
    if not args:
        return bytearray()
    raise pickle.UnpicklingError("bytearray built from something other than its bytes")


def _codecs_encode(obj: Any, encoding: Any = "utf-8", errors: Any = "strict") -> bytes:
    # Protocol-2 pickles spell bytes as _codecs.encode(str, "latin1"). Other codecs (hex, base64,
    # zlib, ...) are refused: applied in a chain they would grow data exponentially.
    if not isinstance(obj, str) or encoding not in ("latin1", "latin-1"):
        raise pickle.UnpicklingError("_codecs.encode of something other than a latin-1 str")
    return codecs.encode(obj, "latin-1")


def _complex(*args: Any) -> complex:
    # Pickles spell a complex as complex(real, imag); complex("...") would parse text.
    if len(args) > 2 or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in args):
        raise pickle.UnpicklingError("complex built from something other than two numbers")
    return complex(*(float(x) for x in args))


def _plain(f: Any, kinds: tuple[type, ...]) -> Any:
    """``f`` (a builtin type) called on at most one positional argument of one of ``kinds``."""

    def call(*args: Any) -> Any:
        if len(args) > 1 or (args and not isinstance(args[0], kinds)):
            raise pickle.UnpicklingError(f"{f.__name__} built from {type(args[0]).__name__ if args else '?'}")
        return f(*args)

    return call


_ITERABLES = (list, tuple, set, frozenset, str, bytes)
_BYTES = (bytes, bytearray)
# (module, name) -> object. Both numpy 1 (``numpy.core``) and numpy 2 (``numpy._core``) names.
_ALLOWED: dict[tuple[str, str], Any] = {
    ("numpy", "ndarray"): _NDARRAY_TOKEN,
    ("numpy", "dtype"): _Frozen(_PendingDtype, "numpy.dtype"),
}
for _b in ("builtins", "__builtin__"):
    _ALLOWED[(_b, "set")] = _Frozen(_plain(set, _ITERABLES), "set")
    _ALLOWED[(_b, "frozenset")] = _Frozen(_plain(frozenset, _ITERABLES), "frozenset")
    _ALLOWED[(_b, "complex")] = _Frozen(_complex, "complex")
    _ALLOWED[(_b, "bytearray")] = _Frozen(_bytearray, "bytearray")
    _ALLOWED[(_b, "bytes")] = _Frozen(_plain(bytes, _BYTES), "bytes")  # protocol 2 spells b"" as bytes()
# Protocol-2 pickles (Python 2 era files) spell bytes as _codecs.encode(str, "latin1").
_ALLOWED[("_codecs", "encode")] = _Frozen(_codecs_encode, "_codecs.encode")
for _mod in ("numpy.core.multiarray", "numpy._core.multiarray"):
    _ALLOWED[(_mod, "_reconstruct")] = _Frozen(_reconstruct, "numpy array reconstruction")
    _ALLOWED[(_mod, "scalar")] = _Frozen(_scalar, "numpy scalar")
for _mod in ("numpy.core.numeric", "numpy._core.numeric"):
    _ALLOWED[(_mod, "_frombuffer")] = _Frozen(_frombuffer, "numpy array from buffer")


class RestrictedUnpickler(pickle.Unpickler):
    """An unpickler that resolves only numpy-array globals and harmless builtins.

    :meth:`load` returns the value with every array and dtype rebuilt from validated state, and
    raises :class:`pickle.UnpicklingError` for cycles, deep nesting or too many elements.
    """

    def find_class(self, module: str, name: str) -> Any:
        try:
            return _ALLOWED[(module, name)]
        except KeyError:
            raise _Refused(f"{module}.{name}") from None

    def persistent_load(self, pid: Any) -> Any:
        raise _Refused("a persistent object id")

    def load(self) -> Any:
        return _finish(super().load())


class _Refused(pickle.UnpicklingError):
    def __init__(self, what: str):
        super().__init__(what)
        self.what = what


_CONTAINERS = (list, tuple, dict, set, frozenset)


def _finish(value: Any) -> Any:
    """``value`` with placeholders replaced by what they built; refuses cycles, depth > MAX_PICKLE_DEPTH
    and more than MAX_PICKLE_NODES elements counted as a tree (shared parts counted each time)."""
    done: dict[int, tuple[Any, int]] = {}
    active: set[int] = set()
    keep: list[Any] = []  # ids stay unique while their objects live

    def walk(o: Any, depth: int) -> tuple[Any, int]:
        if isinstance(o, _PendingDtype):
            return o.result(), 1
        if isinstance(o, _PendingArray):
            o = o.result()
        if isinstance(o, _Frozen):
            raise _Bad(f"holds the function {o._name} itself, not a value")
        is_obj_array = isinstance(o, np.ndarray) and o.dtype.hasobject
        if not (is_obj_array or isinstance(o, _CONTAINERS)):
            return o, 1
        key = id(o)
        if key in done:
            return done[key]
        if key in active:
            raise _Bad("refers to itself (a reference cycle)")
        if depth >= MAX_PICKLE_DEPTH:
            raise _Bad(f"is nested more than {MAX_PICKLE_DEPTH} levels deep")
        active.add(key)
        keep.append(o)
        size = 1
        out: Any = o
        if isinstance(o, list):
            for i, x in enumerate(o):
                o[i], n = walk(x, depth + 1)
                size += n
        elif isinstance(o, dict):
            for k in list(o):
                o[k], n = walk(o[k], depth + 1)
                size += n + 1
        elif isinstance(o, tuple):
            items = []
            for x in o:
                y, n = walk(x, depth + 1)
                items.append(y)
                size += n
            out = tuple(items)
        elif isinstance(o, (set, frozenset)):
            size += len(o)  # elements are hashable: no placeholders, no lists inside
        else:  # an object array (built by _array_from): assign through indices, whatever its order
            for idx in np.ndindex(o.shape):
                o[idx], n = walk(o[idx], depth + 1)
                size += n
        active.discard(key)
        if size > MAX_PICKLE_NODES:
            raise _Bad(f"holds more than {MAX_PICKLE_NODES} values")
        done[key] = (out, size)
        return out, size

    return walk(value, 0)[0]


#: Opcodes no pickle of plain values and in-band arrays uses: out-of-band buffers (and views of
#: in-band ones), persistent ids, the copyreg extension registry.
_FORBIDDEN_OPCODES = frozenset({"NEXT_BUFFER", "READONLY_BUFFER", "PERSID", "BINPERSID", "EXT1", "EXT2", "EXT4"})
#: Most opcodes a pickle may have (a results dict with thousands of prompts has tens of thousands).
MAX_PICKLE_OPCODES = 2_000_000


def _prescan(payload: bytes) -> None:
    """Walk the opcodes before anything is built: every length prefix must fit in the data (the C
    unpickler sizes a BYTEARRAY8 from its prefix before reading it, and mishandles the failure),
    and no forbidden opcode may appear."""
    try:
        for n, (op, _arg, _pos) in enumerate(pickletools.genops(payload)):
            if op.name in _FORBIDDEN_OPCODES:
                raise _Refused(f"the {op.name} opcode")
            if n >= MAX_PICKLE_OPCODES:
                raise _Bad(f"has more than {MAX_PICKLE_OPCODES} opcodes")
    except (ValueError, EOFError) as e:  # genops: truncated data, bad length or text, unknown opcode
        raise pickle.UnpicklingError(str(e)) from None


def safe_loads(payload: bytes, path: str | Path | None) -> Any:
    """Unpickle ``payload`` with :class:`RestrictedUnpickler`; failures are :class:`InputError`."""
    try:
        _prescan(payload)
        return RestrictedUnpickler(io.BytesIO(payload)).load()
    except _Refused as e:
        raise InputError(
            path, f"refusing to unpickle {e.what}: only numpy arrays and plain Python values are allowed"
        ) from None
    except _Bad as e:
        raise InputError(path, f"pickled data {e}") from None
    except MemoryError:
        raise InputError(path, "pickled data asks for more memory than is available") from None
    except EOFError:
        raise InputError(path, "pickled data is truncated") from None
    except RecursionError:
        raise InputError(path, "pickled data is nested too deeply") from None
    except Exception as e:  # malformed opcodes, bad array states, ... are all bad input
        raise InputError(path, f"malformed pickled data ({type(e).__name__}: {one_line(e)})") from None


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
        raise InputError(path, f"malformed or truncated .npy header ({one_line(e)})") from None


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
    count = math.prod(hdr.shape)  # Python ints: a huge declared shape cannot wrap around
    need = count * hdr.dtype.itemsize
    if len(payload) < need:
        raise InputError(
            path,
            f"truncated .npy file: the header declares {need} data bytes ({hdr.dtype} {hdr.shape}), "
            f"the file has {len(payload)}",
        )
    try:
        flat = np.frombuffer(payload, dtype=hdr.dtype, count=count)
        order = "F" if hdr.fortran_order else "C"
        arr = flat.reshape(hdr.shape, order=order)
        if arr.dtype.byteorder not in ("=", "|") and arr.dtype.isnative is False:
            arr = arr.astype(arr.dtype.newbyteorder("="))
        return np.array(arr, copy=True)
    except Exception as e:  # zero-size or sub-array dtypes and other shapes numpy will not build
        raise InputError(path, f"cannot decode .npy data ({hdr.dtype} {hdr.shape}: {one_line(e)})") from None


def npy_bytes(arr: np.ndarray) -> bytes:
    """``arr`` as the bytes of a ``.npy`` file, exactly as ``np.save`` writes it."""
    buf = io.BytesIO()
    a = np.asarray(arr)
    np.save(buf, a, allow_pickle=bool(a.dtype.hasobject))
    return buf.getvalue()
