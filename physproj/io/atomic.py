"""Atomic, input-safe writes: every file goes to a temporary name in its folder, then is renamed."""

from __future__ import annotations

import os
import stat
import tempfile
from collections.abc import Iterable, Mapping
from pathlib import Path

from ..errors import OutputError

__all__ = ["write_atomic", "check_not_input"]


def _same(a: Path, b: Path) -> bool:
    try:
        if a.exists() and b.exists():
            return os.path.samefile(a, b)
    except OSError:
        pass
    return a.resolve() == b.resolve()


def check_not_input(outputs: Iterable[Path], inputs: Iterable[Path]) -> None:
    ins = [Path(i) for i in inputs]
    for o in outputs:
        for i in ins:
            if _same(Path(o), i):
                raise OutputError(f"{o}: output would overwrite the input {i}; choose another output path")


def write_atomic(files: Mapping[Path, bytes], inputs: Iterable[Path] = ()) -> list[Path]:
    """Write all ``files`` (path -> bytes). Either each file is complete or it is absent.

    Refuses (before writing anything) a path equal to one of ``inputs``, a missing folder,
    or a folder that is not writable.
    """
    paths = [Path(p) for p in files]
    check_not_input(paths, inputs)
    for p in paths:
        parent = p.parent if str(p.parent) else Path(".")
        if not parent.is_dir():
            raise OutputError(f"{p}: output folder {parent} does not exist")
        if p.is_dir():
            raise OutputError(f"{p}: output path is a directory")
        if not os.access(parent, os.W_OK):
            raise OutputError(f"{p}: output folder {parent} is not writable")
    written: list[Path] = []
    try:
        for p, data in files.items():
            p = Path(p)
            # mkstemp: O_EXCL with a random name, so nothing else's file (or symlink) is written through.
            fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".part", dir=p.parent or ".")
            try:
                with os.fdopen(fd, "wb") as fh:
                    fh.write(data)
                    fh.flush()
                    os.fsync(fh.fileno())
                os.chmod(tmp, _mode_for(p))
                # rename(2) is atomic: readers see the old file or the new one, never a part. A
                # symlink at p is replaced, not followed.
                os.replace(tmp, p)
            except BaseException:
                if os.path.exists(tmp):
                    os.unlink(tmp)
                raise
            written.append(p)
    except OSError as e:
        raise OutputError(f"{p}: cannot write: {e.strerror or e}") from None
    return written


def _mode_for(p: Path) -> int:
    """An overwritten file keeps its permissions; a new one is rw-r--r--."""
    try:
        st = os.lstat(p)
    except OSError:
        return 0o644
    return stat.S_IMODE(st.st_mode) if stat.S_ISREG(st.st_mode) else 0o644

