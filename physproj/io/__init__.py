"""Reading and writing motion files.

Formats (``FORMAT`` names): ``bvh``, ``hml-joints``, ``hml263``, ``mdm``, ``deepmimic``, ``npz``.
Detected by extension and content; ``format=`` forces one.
"""

from __future__ import annotations

import importlib
from collections.abc import Sequence
from pathlib import Path
from types import ModuleType

import numpy as np

from ..errors import FormatError, InputError, UsageError
from ..motion import Motion
from .atomic import write_atomic
from .common import BODY_EXTENT_RANGE, MAX_COORDINATE, MAX_FPS, MAX_JOINT_SPEED, MAX_JOINTS, MIN_FPS, ReadOptions, WriteOptions, one_line, read_bytes

__all__ = [
    "FORMATS",
    "load",
    "save",
    "dump",
    "detect_format",
    "check_motion",
    "output_format",
    "NPY_FORMATS",
    "ReadOptions",
    "WriteOptions",
    "format_module",
]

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
    """Read every clip in ``path`` (an MDM file holds several). Raises :class:`InputError`.

    Whatever the format, every clip that comes back is finite, within :data:`MAX_COORDINATE`
    metres of the origin and at most :data:`MAX_FPS` frames per second: hostile or corrupt
    values are refused here rather than overflowing somewhere downstream. Floating-point
    warnings while decoding are silenced (the result is checked instead), so a bad file gives
    one error line, not a warning and then an error.
    """
    p = Path(path)
    options = options or ReadOptions()
    try:
        name = format or detect_format(p)
        mod = format_module(name)
        _check_up(p, name, mod, options.up)
        with np.errstate(all="ignore"):
            motions = mod.read(p, options)
        if not motions:
            raise InputError(p, "file holds no clips")
        for i, m in enumerate(motions):
            check_motion(p, m, f"clip {i}: " if len(motions) > 1 else "")
    except InputError as e:
        raise _one_line_error(e) from None
    return motions


def _check_up(path: Path, name: str, mod: ModuleType, up: str) -> None:
    """InputError where ``up`` contradicts a format whose up axis is fixed (an MDM file is Y-up
    whatever the user says: silently ignoring ``--up z`` would read it sideways in their mind)."""
    fixed = getattr(mod, "FIXED_UP", None)
    want = str(up or "auto").lower()
    if fixed is None or want in ("auto", fixed):
        return
    free = [n for n in FORMATS if getattr(format_module(n), "FIXED_UP", None) is None]
    raise InputError(path, f"up axis {want!r} does not apply: {name} files are always {fixed.upper()}-up; the up axis can be chosen for {', '.join(free)} (or leave it auto)")


#: How far from 1 a stored rotation quaternion's norm may be (float32 storage is ~1e-7 off).
ROTATION_NORM_TOL = 1e-3

#: Longest problem text an InputError from :func:`load` carries.
MAX_PROBLEM_CHARS = 500


def _one_line_error(e: InputError) -> InputError:
    """``e`` with its problem on one line and at most :data:`MAX_PROBLEM_CHARS` long (the CLI prints
    exactly one line per error, whatever text a parser or library exception put in it)."""
    problem = one_line(e.problem, MAX_PROBLEM_CHARS)
    if problem == e.problem:
        return e
    return type(e)(e.path, problem)


def check_motion(path: str | Path | None, m: Motion, where: str = "") -> None:
    """Raise :class:`InputError` unless ``m``'s arrays are finite and of human scale (see :func:`load`)."""
    if not (np.isfinite(m.fps) and MIN_FPS <= m.fps <= MAX_FPS):
        raise InputError(path, f"{where}frame rate {m.fps:.6g} fps is outside [{MIN_FPS:.0f}, {MAX_FPS:.0f}] (frame time {_frame_time(m.fps)})")
    if m.skeleton.num_joints > MAX_JOINTS:
        raise InputError(path, f"{where}{m.skeleton.num_joints} joints; at most {MAX_JOINTS} are supported")
    if m.qpos_fps is not None and not (np.isfinite(m.qpos_fps) and MIN_FPS <= m.qpos_fps <= MAX_FPS):
        raise InputError(path, f"{where}qpos rate {m.qpos_fps:.6g} fps is outside [{MIN_FPS:.0f}, {MAX_FPS:.0f}]")
    arrays = (
        ("skeleton offsets", m.skeleton.offsets, True),
        ("joint positions", m.positions, True),
        ("root positions", m.root_pos, True),
        ("joint translations", m.translations, True),
        ("rotations", m.rotations, False),
        ("qpos", m.qpos, True),
    )
    for what, a, bounded in arrays:
        if a is None or a.size == 0:
            continue
        with np.errstate(all="ignore"):
            finite = bool(np.all(np.isfinite(a)))
            big = float(np.max(np.abs(a))) if finite and bounded else 0.0
        if not finite:
            raise InputError(path, f"{where}{what} hold non-finite values (NaN or infinity)")
        if what == "rotations":
            with np.errstate(all="ignore"):
                norm = np.linalg.norm(a, axis=-1)
                off = ~(np.abs(norm - 1.0) <= ROTATION_NORM_TOL)
            if np.any(off):
                t, j = (int(i) for i in np.argwhere(off)[0])
                raise InputError(path, f"{where}rotations are not unit quaternions (frame {t}, joint {j}: norm "
                                       f"{float(norm[t, j]):.6g})")
        if big > MAX_COORDINATE:
            raise InputError(
                path, f"{where}{what} reach {big:.3g} m from the origin (more than {MAX_COORDINATE:.0e} m): "
                "corrupt values or wrong units"
            )
    if m.skeleton.num_joints < 2:
        raise InputError(path, f"{where}the skeleton has {m.skeleton.num_joints} joint: a body needs at least a pelvis and legs")
    lo, hi = BODY_EXTENT_RANGE
    span = body_extent(m)
    if not lo <= span <= hi:
        raise InputError(
            path, f"{where}the body's joints span {span:.3g} m, not a human between {lo:g} and {hi:g} m: "
            "wrong units? (--units sets them for BVH; HumanML3D/MDM data is in metres)"
        )
    P = m.positions
    if P.shape[0] > 1:
        step = np.linalg.norm(np.diff(P, axis=0), axis=-1)  # (T-1, J) metres per frame
        t, j = np.unravel_index(int(np.argmax(step)), step.shape)
        if step[t, j] * m.fps > MAX_JOINT_SPEED:
            raise InputError(
                path, f"{where}joint {m.skeleton.names[j]!r} moves {step[t, j]:.3g} m between frames {t} and {t + 1} "
                f"(faster than {MAX_JOINT_SPEED:.0f} m/s): corrupt frames"
            )


def _frame_time(fps: float) -> str:
    with np.errstate(all="ignore"):
        return f"{1.0 / fps:.6g} s" if np.isfinite(fps) and fps > 0 else "not positive"


def body_extent(m: Motion, frames: int = 64) -> float:
    """Median over (up to ``frames`` evenly spaced) frames of the diagonal of the box the joints span, m."""
    P = m.positions
    if P.shape[0] == 0 or P.shape[1] < 2:
        return 0.0
    idx = np.unique(np.linspace(0, P.shape[0] - 1, min(frames, P.shape[0])).astype(int))
    box = P[idx].max(axis=1) - P[idx].min(axis=1)
    return float(np.median(np.linalg.norm(box, axis=-1)))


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


#: formats stored as ``.npy`` files: a ``.npy`` output of one of them keeps it
NPY_FORMATS = ("hml-joints", "hml263", "mdm")


def output_format(path: str | Path, in_format: str) -> str:
    """The format of an output file named ``path`` for an input of ``in_format``: from the
    extension; a ``.npy`` output keeps the input's ``.npy`` format (HumanML3D features stay
    features, an MDM results file stays one) and holds HumanML3D joint positions otherwise."""
    if Path(path).suffix.lower() == ".npy":
        return in_format if in_format in NPY_FORMATS else "hml-joints"
    return format_for_extension(path)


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
