"""``hml-joints``: HumanML3D joint positions, a ``(T, 22, 3)`` float ``.npy``.

The file convention is HumanML3D's: 22 SMPL joints in SMPL order, 20 fps, metres, Y-up.
Reading gives one position-only :class:`Motion` (Z-up) on :func:`physproj.skeletons.hml22_skeleton`
with bone lengths measured from the clip. Writing converts back to Y-up and stores the dtype the
file was read with (float32 unless the original was float64), so read -> dump is bit-exact.

Also home of the helpers the other HumanML3D-family writers share (:func:`hml_positions_y_up`,
:func:`clip_paths`).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..errors import InputError, UsageError
from ..motion import Motion
from ..skeletons import HML_FPS, HML_JOINT_NAMES, HML_NUM_JOINTS, hml22_skeleton
from ..units import from_z_up, to_z_up
from .common import ReadOptions, WriteOptions, read_bytes
from .safe_pickle import load_npy, npy_bytes, peek_npy_header

__all__ = [
    "NAME",
    "EXTENSIONS",
    "sniff",
    "read",
    "dump",
    "check_joint_array",
    "hml_positions_y_up",
    "clip_paths",
    "resample_positions",
]

NAME = "hml-joints"
EXTENSIONS = (".npy",)


def sniff(path: Path, head: bytes) -> bool:
    hdr = peek_npy_header(head)
    return (
        hdr is not None
        and not hdr.dtype.hasobject
        and len(hdr.shape) == 3
        and hdr.shape[1:] == (HML_NUM_JOINTS, 3)
    )


def check_joint_array(path: Path | str | None, arr: np.ndarray, what: str = "joint positions") -> np.ndarray:
    """Validate a ``(T, 22, 3)`` numeric finite array; returns it as float64."""
    a = np.asarray(arr)
    if a.dtype.kind not in "fiu":
        raise InputError(path, f"{what} must be numbers, got dtype {a.dtype}")
    if a.ndim != 3 or a.shape[1:] != (HML_NUM_JOINTS, 3):
        hint = " (HumanML3D 263-dim features? read them as format hml263)" if a.ndim == 2 and a.shape[-1] == 263 else ""
        raise InputError(path, f"{what} must have shape (T, 22, 3), got {a.shape}{hint}")
    if a.shape[0] < 1:
        raise InputError(path, f"{what} have no frames")
    out = a.astype(np.float64)
    if not np.all(np.isfinite(out)):
        t, j, _ = np.argwhere(~np.isfinite(out))[0]
        raise InputError(path, f"{what} hold non-finite values (first at frame {t}, joint {j})")
    return out


def read(path: Path, options: ReadOptions) -> list[Motion]:
    data = read_bytes(path)
    arr = load_npy(path, data, allow_objects=False)
    raw_dtype = str(arr.dtype)
    pos = check_joint_array(path, arr)
    up = "y" if options.up == "auto" else options.up
    z_up = to_z_up(pos, up)
    meta = {"format": NAME, "dtype": raw_dtype, "up": up}
    return [Motion.from_positions(hml22_skeleton(z_up), HML_FPS, z_up, meta=meta)]


def resample_positions(positions: np.ndarray, fps: float, new_fps: float) -> np.ndarray:
    """Linear resampling of ``positions (T, ...)`` from ``fps`` to ``new_fps`` over the same span."""
    T = positions.shape[0]
    if T == 1 or abs(fps - new_fps) < 1e-9:
        return np.array(positions, dtype=float)
    n = int(np.floor((T - 1) * new_fps / fps + 1e-9)) + 1
    t = np.arange(n) * (fps / new_fps)
    i0 = np.minimum(np.floor(t).astype(int), T - 2)
    w = (t - i0).reshape(-1, *([1] * (positions.ndim - 1)))
    return (1.0 - w) * positions[i0] + w * positions[i0 + 1]


def hml_positions_y_up(motion: Motion, path: Path | str | None = None, up: str = "y") -> np.ndarray:
    """``(T, 22, 3)`` positions of ``motion`` at 20 fps (linearly resampled if needed), in the
    file convention ``up`` (HumanML3D's Y-up unless a file was read with ``up="z"``).

    Raises :class:`UsageError` unless the motion is on the HumanML3D 22-joint skeleton.
    """
    names = motion.skeleton.names
    if names != HML_JOINT_NAMES:
        raise UsageError(
            f"{path}: HumanML3D formats store the 22 SMPL joints ({', '.join(HML_JOINT_NAMES[:3])}, ...); "
            f"this motion has {len(names)} joints ({', '.join(names[:3])}, ...). "
            "Write it as bvh or npz, or retarget it to the HumanML3D skeleton first"
        )
    pos = resample_positions(motion.positions, motion.fps, HML_FPS)
    return from_z_up(pos, up)


def clip_paths(path: Path, n: int) -> list[Path]:
    """Where ``n`` single-clip files go: ``path`` itself for one clip, else ``stem_000.npy`` ..."""
    path = Path(path)
    if n == 1:
        return [path]
    width = max(3, len(str(n - 1)))
    return [path.with_name(f"{path.stem}_{i:0{width}d}{path.suffix or '.npy'}") for i in range(n)]


def _out_dtype(motion: Motion) -> np.dtype:
    # Keep float64 files float64 (bit-exact round trip); everything else becomes HumanML3D's float32.
    return np.dtype(np.float64) if motion.meta.get("dtype") == "float64" else np.dtype(np.float32)


def dump(motions: Sequence[Motion], path: Path, options: WriteOptions) -> dict[Path, bytes]:
    if not motions:
        raise UsageError(f"{path}: no motions to write")
    files: dict[Path, bytes] = {}
    for m, p in zip(motions, clip_paths(path, len(motions))):
        up = str(m.meta.get("up", "y")) if m.meta.get("format") == NAME else "y"
        files[p] = npy_bytes(hml_positions_y_up(m, p, up).astype(_out_dtype(m)))
    return files
