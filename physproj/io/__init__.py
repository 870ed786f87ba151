"""Reading and writing motion files.

Formats (``FORMAT`` names): ``bvh``, ``hml-joints``, ``hml263``, ``mdm``, ``deepmimic``, ``npz``.
Detected by extension and content; ``format=`` forces one.
"""

from __future__ import annotations

import importlib
from collections.abc import Sequence
from pathlib import Path
from types import ModuleType

from ..errors import FormatError, InputError, UsageError
from ..motion import Motion
from .atomic import write_atomic
from .common import ReadOptions, WriteOptions, read_bytes

__all__ = ["FORMATS", "load", "save", "dump", "detect_format", "ReadOptions", "WriteOptions", "format_module"]

#: format name -> module (under physproj.io) implementing it.
_MODULES = {
    "bvh": "bvh",
    "hml-joints": "hml_joints",
    "hml263": "hml263",
    "mdm": "mdm",
    "deepmimic": "deepmimic",
    "npz": "npz",
}
FORMATS: tuple[str, ...] = tuple(_MODULES)


def format_module(name: str) -> ModuleType:
    if name not in _MODULES:
        raise UsageError(f"unknown format {name!r}; choose one of: {', '.join(FORMATS)}")
    return importlib.import_module(f"{__name__}.{_MODULES[name]}")


def detect_format(path: str | Path) -> str:
    """Format of an existing file, from its extension and its first bytes."""
    p = Path(path)
    data = read_bytes(p)
    head = data[:4096]
    ext = p.suffix.lower()
    by_ext = [n for n in FORMATS if ext in format_module(n).EXTENSIONS]
    for name in by_ext:
        if format_module(name).sniff(p, head):
            return name
    for name in FORMATS:
        if name not in by_ext and format_module(name).sniff(p, head):
            return name
    if by_ext:
        # The extension says what it should be; let that reader explain what is wrong.
        return by_ext[0]
    raise FormatError(p, f"unknown motion format (extension {ext or 'none'!r}); known formats: {', '.join(FORMATS)}")


def load(path: str | Path, format: str | None = None, options: ReadOptions | None = None) -> list[Motion]:
    """Read every clip in ``path`` (an MDM file holds several). Raises :class:`InputError`."""
    p = Path(path)
    options = options or ReadOptions()
    name = format or detect_format(p)
    mod = format_module(name)
    motions = mod.read(p, options)
    if not motions:
        raise InputError(p, "file holds no clips")
    return motions


def dump(motions: Sequence[Motion], path: str | Path, format: str, options: WriteOptions | None = None) -> dict[Path, bytes]:
    """Encode ``motions`` as ``format`` into the files they would occupy at ``path`` (no disk I/O)."""
    return format_module(format).dump(list(motions), Path(path), options or WriteOptions())


def save(
    motions: Sequence[Motion],
    path: str | Path,
    format: str | None = None,
    options: WriteOptions | None = None,
    inputs: Sequence[str | Path] = (),
) -> list[Path]:
    """Write ``motions`` atomically; returns the files written. Never overwrites one of ``inputs``."""
    p = Path(path)
    name = format or format_for_extension(p)
    files = dump(motions, p, name, options)
    return write_atomic(files, [Path(i) for i in inputs])


def format_for_extension(path: str | Path, default: str | None = None) -> str:
    ext = Path(path).suffix.lower()
    for name, fallback in ((".bvh", "bvh"), (".npz", "npz"), (".json", "deepmimic"), (".txt", "deepmimic")):
        if ext == name:
            return fallback
    if ext == ".npy":
        if default is not None:
            return default
        return "hml-joints"
    if default is not None:
        return default
    raise UsageError(f"cannot tell the output format from {str(path)!r}; use one of the extensions .bvh .npy .npz .txt .json or --to FORMAT ({', '.join(FORMATS)})")
