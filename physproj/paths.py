"""Output path rules shared by every command.

* ``-o`` with a file extension (``.bvh .npy .npz .txt .json``) names a file; its folder must exist.
* Otherwise ``-o`` names a folder, created if missing (its parent must exist).
* An output equal to an input is refused; inputs are never modified.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from .errors import InputError, OutputError, UsageError

__all__ = ["FILE_EXTENSIONS", "OutputTarget", "resolve_output", "collect_inputs", "MOTION_EXTENSIONS"]

FILE_EXTENSIONS = (".bvh", ".npy", ".npz", ".txt", ".json")
MOTION_EXTENSIONS = (".bvh", ".npy", ".npz", ".txt", ".json")


@dataclass(frozen=True)
class OutputTarget:
    """Where outputs go. ``is_file``: ``path`` is the one output file; else ``path`` is a folder."""

    path: Path
    is_file: bool


def resolve_output(out: str | Path, *, allow_file: bool = True, create: bool = True) -> OutputTarget:
    if not str(out).strip():
        raise UsageError("the output path is empty; name an output file or folder")
    p = Path(out)
    if p.suffix.lower() in FILE_EXTENSIONS and not p.is_dir():
        if not allow_file:
            raise UsageError(f"{p}: several outputs need a folder, not a file name")
        parent = p.parent if str(p.parent) else Path(".")
        if not parent.is_dir():
            raise OutputError(f"{p}: output folder {parent} {'is not a folder' if parent.exists() else 'does not exist'}")
        return OutputTarget(p, True)
    if p.exists() and not p.is_dir():
        raise OutputError(f"{p}: exists and is not a folder")
    parent = p.parent if str(p.parent) else Path(".")
    if not p.exists():
        if not parent.is_dir():
            raise OutputError(f"{p}: parent folder {parent} does not exist")
        if create:
            try:
                p.mkdir()
            except OSError as e:
                raise OutputError(f"{p}: cannot create folder: {e.strerror or e}") from None
    return OutputTarget(p, False)


def collect_inputs(inputs: Sequence[str | Path]) -> list[tuple[Path, Path]]:
    """Expand files and folders into ``(file, path relative to its input root)`` pairs, sorted.

    Folders are searched recursively for motion files (hidden files skipped). Two inputs that would
    land on the same relative output name are refused.
    """
    out: list[tuple[Path, Path]] = []
    for raw in inputs:
        if not str(raw).strip():
            raise UsageError("an input path is empty; name a motion file or folder")
        p = Path(raw)
        if not p.exists():
            raise InputError(p, "no such file or folder")
        if not (p.is_dir() or p.is_file()):
            raise InputError(p, "not a regular file or folder (a device, socket or pipe)")
        if p.is_dir():
            found = sorted(
                f
                for f in p.rglob("*")
                if f.is_file() and f.suffix.lower() in MOTION_EXTENSIONS and not any(s.startswith(".") for s in f.relative_to(p).parts)
            )
            if not found:
                raise InputError(p, f"folder holds no motion files ({' '.join(MOTION_EXTENSIONS)})")
            out.extend((f, f.relative_to(p)) for f in found)
        else:
            out.append((p, Path(p.name)))
    seen: dict[Path, Path] = {}
    for f, rel in out:
        if rel in seen and seen[rel].resolve() != f.resolve():
            raise UsageError(f"{f}: two inputs share the output name {rel} (also {seen[rel]}); rename one")
        seen[rel] = f
    return out
