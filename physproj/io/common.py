"""Shared pieces of the format modules: read options, the format protocol, file reading.

A format module defines::

    NAME: str                       # "bvh", "hml-joints", ...
    EXTENSIONS: tuple[str, ...]     # (".bvh",)
    def sniff(path: Path, head: bytes) -> bool        # True if the content looks like this format
    def read(path: Path, options: ReadOptions) -> list[Motion]
    def dump(motions: Sequence[Motion], path: Path, options: WriteOptions) -> dict[Path, bytes]

``dump`` never touches the disk: it returns every file to write with its bytes, so a failure
leaves nothing behind and :func:`physproj.io.save` can write them all atomically.
"""

from __future__ import annotations

import json
import os
import stat
from dataclasses import dataclass
from pathlib import Path

from ..errors import InputError

__all__ = ["ReadOptions", "WriteOptions", "read_bytes", "read_text", "numbered_paths", "MAX_INPUT_BYTES", "MAX_FPS", "MIN_FPS", "MAX_COORDINATE",
           "BODY_EXTENT_RANGE", "MAX_JOINT_SPEED",
           "MAX_JOINTS", "MAX_JSON_DEPTH",
           "one_line", "parse_json", "nested_deeper_than"]

#: Refuse inputs larger than this (a 10-minute 120 fps BVH is ~30 MB).
MAX_INPUT_BYTES = 2 * 1024**3
#: Highest frame rate a reader accepts (mocap runs at up to ~1 kHz; more is a corrupt frame time).
MAX_FPS = 100_000.0
#: Lowest frame rate a reader accepts: a clip with more than a second between frames is no motion
#: capture (a corrupt frame time such as 1e30 s would otherwise ask the simulator for 1e31 s).
MIN_FPS = 1.0
#: The span (m) of a body's joints, median over frames, that a clip may have: a human from a
#: small child to a giant. Outside it the data is in other units than its reader assumed (a
#: clip in millimetres read as metres spans ~1700 m; one in metres read as millimetres ~2 mm)
#: and no humanoid of that size can be built.
BODY_EXTENT_RANGE = (0.1, 10.0)
#: Fastest a joint may move between two frames (m/s). The fastest human segments reach ~40 m/s,
#: mocap glitches and spliced rest poses a few hundred; a clip whose root jumps 100 km in a frame
#: is corrupt, and projecting it "succeeded" by re-anchoring the reference at the jump.
MAX_JOINT_SPEED = 1000.0
#: Largest coordinate (metres, after unit conversion) a loaded clip may reach. Larger values are
#: corrupt data or wrong units, and would overflow to inf in squared distances downstream.
MAX_COORDINATE = 1e6
#: Most joints a skeleton may have (a full-body rig with fingers and face has a few hundred);
#: caps the work and the output size a small hostile file can ask for.
MAX_JOINTS = 4096


@dataclass(frozen=True)
class ReadOptions:
    """How to interpret an input file.

    Attributes:
        units: ``"auto"`` (detect from the skeleton's height) or a name in ``physproj.units.UNITS``.
        up: ``"auto"`` (the format's convention) or ``"y"`` / ``"z"``.
        skeleton: DeepMimic character file (``None``: the built-in humanoid3d).
        mean: ``(263,)`` .npy of HumanML3D means, for normalised 263 features.
        std: ``(263,)`` .npy of HumanML3D standard deviations.
    """

    units: str = "auto"
    up: str = "auto"
    skeleton: str | None = None
    mean: str | None = None
    std: str | None = None


@dataclass(frozen=True)
class WriteOptions:
    """How to write. ``template`` is the original file's Motion (its ``meta`` drives the layout)."""

    mean: str | None = None
    std: str | None = None


def read_bytes(path: Path) -> bytes:
    """Whole file, with the failure modes named: missing, directory, not a regular file,
    unreadable, too large, empty.

    The file is opened non-blocking and checked with ``fstat`` on the open descriptor, so a FIFO
    (which would block forever) or a device such as ``/dev/zero`` (which never ends) is refused
    without reading from it, and the read is bounded by :data:`MAX_INPUT_BYTES` even if the file
    grows meanwhile.
    """
    p = Path(path)
    try:
        fd = os.open(p, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_BINARY", 0))
    except FileNotFoundError:
        raise InputError(p, "no such file") from None
    except NotADirectoryError:
        raise InputError(p, "no such file (a folder on its path is a file)") from None
    except IsADirectoryError:
        raise InputError(p, "is a directory, not a motion file") from None
    except OSError as e:
        raise InputError(p, f"cannot read: {e.strerror or e}") from None
    except ValueError:  # a NUL byte in the name
        raise InputError(p, "invalid file name") from None
    try:
        st = os.fstat(fd)
        if stat.S_ISDIR(st.st_mode):
            raise InputError(p, "is a directory, not a motion file")
        if not stat.S_ISREG(st.st_mode):
            raise InputError(p, "not a regular file (a FIFO, device or socket); give a motion file")
        if st.st_size > MAX_INPUT_BYTES:
            raise InputError(p, f"file is too large ({st.st_size} bytes; at most {MAX_INPUT_BYTES})")
        with os.fdopen(fd, "rb", closefd=False) as fh:
            data = fh.read(MAX_INPUT_BYTES + 1)
    except OSError as e:
        raise InputError(p, f"cannot read: {e.strerror or e}") from None
    finally:
        os.close(fd)
    if len(data) > MAX_INPUT_BYTES:
        raise InputError(p, f"file is too large (more than {MAX_INPUT_BYTES} bytes)")
    if not data:
        raise InputError(p, "file is empty")
    return data


def one_line(text: object, limit: int = 200) -> str:
    """``text`` on one line (every whitespace run, newlines included, becomes one space), cut to
    ``limit`` characters: for library exception texts embedded in an :class:`InputError`."""
    t = " ".join(str(text).split())
    return t if len(t) <= limit else t[: limit - 3] + "..."


#: Deepest JSON nesting a reader accepts (DeepMimic files nest 3 levels, physproj's meta a few).
#: Deeper values would make later recursive code (JSON encoding, ``str``) hit Python's limit.
MAX_JSON_DEPTH = 32


def parse_json(path: Path | str | None, text: str, what: str = "JSON") -> object:
    """``json.loads(text)`` with every failure as :class:`InputError` naming ``path``: syntax errors
    (with line and column), integers beyond Python's digit limit, nesting deeper than
    :data:`MAX_JSON_DEPTH`."""
    try:
        data = json.loads(text)
    except json.JSONDecodeError as e:
        raise InputError(path, f"malformed {what}: {e.msg} at line {e.lineno} column {e.colno}") from None
    except RecursionError:
        raise InputError(path, f"malformed {what}: nested too deeply") from None
    except ValueError as e:  # e.g. an integer literal of more than 4300 digits
        raise InputError(path, f"malformed {what}: {one_line(e, 120)}") from None
    if nested_deeper_than(data, MAX_JSON_DEPTH):
        raise InputError(path, f"malformed {what}: nested too deeply (more than {MAX_JSON_DEPTH} levels)")
    return data


def nested_deeper_than(value: object, limit: int) -> bool:
    """Whether lists/dicts in ``value`` (decoded JSON) nest more than ``limit`` levels (iterative)."""
    stack = [(value, 0)]
    while stack:
        v, depth = stack.pop()
        if isinstance(v, (list, dict)):
            if depth >= limit:
                return True
            stack.extend((x, depth + 1) for x in (v.values() if isinstance(v, dict) else v))
    return False


def read_text(path: Path) -> str:
    data = read_bytes(path)
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError:
        try:
            text = data.decode("latin-1")
        except UnicodeDecodeError:  # pragma: no cover - latin-1 decodes everything
            raise InputError(path, "not a text file") from None
        if "\x00" in text:
            raise InputError(path, "binary data where text was expected")
        return text


def numbered_paths(path: Path, n: int) -> list[Path]:
    """``path`` for one clip; ``NAME_000.ext``, ``NAME_001.ext``, ... for several (one-clip formats)."""
    p = Path(path)
    if n == 1:
        return [p]
    return [p.with_name(f"{p.stem}_{i:03d}{p.suffix}") for i in range(n)]
