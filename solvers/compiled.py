"""Compiled stage derivatives, cached on disk so the C compiler runs once per humanoid.

CasADi evaluates an SX function in its virtual machine; the same function as C code compiled by
gcc runs 2-4x faster (the DeepMimic humanoid's stage Hessian, 0.52 M instructions: 3.8 ms in
the VM, 1.6 ms at ``-O0``, 0.85 ms at ``-O1``). The compile is slow (that Hessian: 26 s at
``-O0``, 123 s at ``-O1``, 2-3 GB of compiler memory) and the code bakes in the model's
constants (masses, offsets, contact points, frame rate), so :func:`compiled` keys the shared
library on the SHA-256 of the generated source and the flags: a second build of the same
problem (another window length, another clip of the same humanoid, another process) loads it
in milliseconds. Generating the source itself costs ~1.5 s for that Hessian.

The cache directory is ``$PHYSPROJ_CACHE`` or ``~/.cache/physproj``, subfolder ``spacetime``;
libraries are written to a temporary name and renamed, so concurrent builds never load a
half-written file.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import casadi as ca

from physproj.errors import UsageError

__all__ = ["cache_dir", "compiled"]


def cache_dir() -> Path:
    """Where compiled stage functions live (created on first use)."""
    root = os.environ.get("PHYSPROJ_CACHE") or os.path.join(os.path.expanduser("~"), ".cache", "physproj")
    return Path(root) / "spacetime"


def compiled(f: ca.Function, flags: str, directory: Path | None = None) -> ca.Function:
    """``f`` as a gcc-compiled external with the same inputs and outputs (cached, see module doc).

    Args:
        f: an SX function (its name must be a C identifier).
        flags: compiler optimisation flags, e.g. ``"-O1"``.
        directory: cache directory (default :func:`cache_dir`).
    """
    cc = shutil.which(os.environ.get("CC", "gcc"))
    if cc is None:
        raise UsageError("compiled stage derivatives need a C compiler (gcc or $CC); set compile_flags=None")
    directory = Path(directory) if directory is not None else cache_dir()
    directory.mkdir(parents=True, exist_ok=True)
    name = f.name()
    with tempfile.TemporaryDirectory(dir=directory) as tmp:
        cwd = os.getcwd()
        os.chdir(tmp)  # CasADi writes the source into the working directory
        try:
            f.generate(f"{name}.c")
        finally:
            os.chdir(cwd)
        src = Path(tmp) / f"{name}.c"
        key = hashlib.sha256(src.read_bytes() + flags.encode() + cc.encode()).hexdigest()[:20]
        lib = directory / f"{name}_{key}.so"
        if not lib.exists():
            part = Path(tmp) / f"{name}.so"
            subprocess.run([cc, "-fPIC", "-shared", *flags.split(), str(src), "-o", str(part)], check=True, capture_output=True)
            os.replace(part, lib)
    return ca.external(name, str(lib))
