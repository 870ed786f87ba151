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

from dataclasses import dataclass
from pathlib import Path

from ..errors import InputError

__all__ = ["ReadOptions", "WriteOptions", "read_bytes", "read_text", "MAX_INPUT_BYTES"]

#: Refuse inputs larger than this (a 10-minute 120 fps BVH is ~30 MB).
MAX_INPUT_BYTES = 2 * 1024**3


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
    """Whole file, with the failure modes named: missing, directory, unreadable, empty."""
    p = Path(path)
    if not p.exists():
        raise InputError(p, "no such file")
    if p.is_dir():
        raise InputError(p, "is a directory, not a motion file")
    try:
        size = p.stat().st_size
        if size > MAX_INPUT_BYTES:
            raise InputError(p, f"file is too large ({size} bytes)")
        data = p.read_bytes()
    except OSError as e:
        raise InputError(p, f"cannot read: {e.strerror or e}") from None
    if not data:
        raise InputError(p, "file is empty")
    return data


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
