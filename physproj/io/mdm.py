"""``mdm``: the ``results.npy`` of the Human Motion Diffusion Model (MDM) and its forks.

The file is ``np.save`` of a 0-d object array holding a dict::

    motion           (N, 22, 3, T) float32 joint positions: HumanML3D joints, 20 fps, metres, Y-up,
                     padded to T frames
    text             N prompts
    lengths          (N,) valid frames of each sample
    num_samples, num_repetitions, ...   (kept verbatim)

It is read without ``allow_pickle``: :mod:`physproj.io.safe_pickle` unpickles only numpy arrays and
plain Python values, so a crafted file cannot run code. Reading gives N position-only motions, each
trimmed to its length; ``meta`` holds ``index``, ``text``, ``padded_frames`` (the file's T), the
frames past the length (``padding``, so a rewrite keeps them) and ``mdm``: the whole dict minus
``motion``. Writing rebuilds that dict with ``motion`` from the motions' frames (float32) and
``lengths`` / ``text`` from the motions, every other key unchanged.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError, UsageError
from ..motion import Motion
from ..skeletons import HML_FPS, HML_NUM_JOINTS, hml22_skeleton
from ..units import to_z_up
from .common import ReadOptions, WriteOptions, read_bytes
from .hml_joints import hml_positions_y_up
from .safe_pickle import load_npy, npy_bytes, peek_npy_header

__all__ = ["NAME", "EXTENSIONS", "sniff", "read", "dump", "parse_results", "build_results"]

NAME = "mdm"
EXTENSIONS = (".npy",)
#: Files of this format are always Y-up (HumanML3D's convention): ``ReadOptions.up`` may be auto or "y", nothing else.
FIXED_UP = "y"


def sniff(path: Path, head: bytes) -> bool:
    hdr = peek_npy_header(head)
    return hdr is not None and hdr.dtype.hasobject and hdr.shape == ()


def _lengths(path: Path, raw: Any, N: int, T: int) -> np.ndarray:
    try:
        arr = np.asarray(raw)
    except Exception:
        raise InputError(path, f"MDM 'lengths' is not an array of integers ({type(raw).__name__})") from None
    whole_floats = arr.dtype.kind == "f" and np.all(np.isfinite(arr)) and np.all(arr == np.round(arr))
    if arr.dtype.kind not in "iu" and not whole_floats:
        raise InputError(path, f"MDM 'lengths' must be integers, got {arr.dtype}")
    flat = arr.reshape(-1) if arr.ndim <= 1 else arr
    if flat.shape != (N,):
        raise InputError(path, f"MDM 'lengths' has shape {np.shape(raw)}, expected ({N},) for {N} samples")
    for i, L in enumerate(flat.tolist()):  # Python numbers: a uint64 above 2**63 stays positive
        if L < 1 or L > T:
            raise InputError(path, f"MDM 'lengths'[{i}] = {int(L)} is outside 1..{T} (the padded length of 'motion')")
    return flat.astype(np.int64)


def _texts(raw: Any, N: int) -> list[str | None]:
    if raw is None:
        return [None] * N
    if isinstance(raw, str):
        return [raw] * N
    try:
        items = list(raw)
    except TypeError:
        return [None] * N
    if len(items) == N:
        return [None if t is None else str(t) for t in items]
    if items and N % len(items) == 0:  # one prompt per sample, repeated over repetitions
        return [None if items[i % len(items)] is None else str(items[i % len(items)]) for i in range(N)]
    return [None] * N


def parse_results(path: Path, obj: Any) -> list[Motion]:
    """Motions from an unpickled MDM results object (the 0-d object array or its dict)."""
    if isinstance(obj, np.ndarray) and obj.dtype.hasobject and obj.shape == ():
        obj = obj.item()
    if not isinstance(obj, dict):
        raise InputError(path, f"object .npy holds a {type(obj).__name__}, not an MDM results dict")
    if "motion" not in obj:
        keys = ", ".join(map(repr, list(obj)[:8])) or "none"
        raise InputError(path, f"MDM results dict has no 'motion' key (keys: {keys})")
    motion = obj["motion"]
    if not isinstance(motion, np.ndarray):
        raise InputError(path, f"MDM 'motion' is a {type(motion).__name__}, not an array")
    if motion.dtype.kind not in "fiu":
        raise InputError(path, f"MDM 'motion' must be numbers, got dtype {motion.dtype}")
    if motion.ndim != 4 or motion.shape[1:3] != (HML_NUM_JOINTS, 3):
        raise InputError(
            path,
            f"MDM 'motion' must have shape (N, 22, 3, T) (HumanML3D joint positions), got {motion.shape}",
        )
    N, _, _, T = motion.shape
    if N < 1 or T < 1:
        raise InputError(path, f"MDM 'motion' is empty (shape {motion.shape})")
    m64 = motion.astype(np.float64)
    if not np.all(np.isfinite(m64)):
        i, j, _, t = np.argwhere(~np.isfinite(m64))[0]
        raise InputError(path, f"MDM 'motion' holds non-finite values (first at sample {i}, joint {j}, frame {t})")
    lengths = _lengths(path, obj["lengths"], N, T) if obj.get("lengths") is not None else np.full(N, T)
    texts = _texts(obj.get("text"), N)
    rest = {k: v for k, v in obj.items() if k != "motion"}
    out = []
    for i in range(N):
        L = int(lengths[i])
        pos_y = m64[i].transpose(2, 0, 1)  # (T, 22, 3)
        z_up = to_z_up(pos_y[:L], "y")
        meta = {
            "format": NAME,
            "index": i,
            "text": texts[i],
            "mdm": rest,
            "padded_frames": int(T),
            "dtype": str(motion.dtype),
            # Frames past the length, as stored (22, 3, T - L): a rewrite of an unchanged clip keeps them.
            "padding": np.array(motion[i, :, :, L:]),
        }
        out.append(Motion.from_positions(hml22_skeleton(z_up), HML_FPS, z_up, meta=meta))
    return out


def read(path: Path, options: ReadOptions) -> list[Motion]:
    data = read_bytes(path)
    hdr_obj = load_npy(path, data, allow_objects=True)
    if not hdr_obj.dtype.hasobject:
        raise InputError(
            path, f"not an MDM results file: a plain {hdr_obj.dtype} array of shape {hdr_obj.shape}, not a pickled dict"
        )
    if hdr_obj.shape != ():
        raise InputError(
            path, f"not an MDM results file: an object array of shape {hdr_obj.shape}, not a 0-d array holding a dict"
        )
    return parse_results(path, hdr_obj)


def build_results(motions: Sequence[Motion], path: Path | None = None) -> dict[str, Any]:
    """The results dict for ``motions`` (see the module docstring)."""
    if not motions:
        raise UsageError(f"{path}: no motions to write")
    clips = [hml_positions_y_up(m, path) for m in motions]  # (L_i, 22, 3) Y-up, 20 fps
    N = len(clips)
    metas = [m.meta if m.meta.get("format") == NAME else {} for m in motions]
    base: dict[str, Any] = dict(metas[0].get("mdm", {})) if metas[0] else {}
    padded = {mt.get("padded_frames") for mt in metas}
    T = max(len(c) for c in clips)
    if len(padded) == 1 and isinstance(next(iter(padded)), int):
        T = max(T, next(iter(padded)))
    dtype = np.dtype(metas[0].get("dtype", "float32")) if metas[0] else np.dtype(np.float32)
    if dtype.kind != "f":
        dtype = np.dtype(np.float32)
    motion = np.empty((N, HML_NUM_JOINTS, 3, T), dtype=dtype)
    for i, (c, mt) in enumerate(zip(clips, metas)):
        L = len(c)
        motion[i, :, :, :L] = c.transpose(1, 2, 0)
        pad = mt.get("padding")
        if T > L:
            if isinstance(pad, np.ndarray) and pad.shape == (HML_NUM_JOINTS, 3, T - L):
                motion[i, :, :, L:] = pad
            else:  # hold the last frame, as a padded clip at rest
                motion[i, :, :, L:] = c[-1][:, :, None]
    lengths_raw = base.get("lengths")
    keep_dtype = isinstance(lengths_raw, np.ndarray) and lengths_raw.dtype.kind in "iu"
    lengths_dtype = lengths_raw.dtype if keep_dtype else np.int64
    lengths: Any = np.array([len(c) for c in clips], dtype=lengths_dtype)
    if isinstance(lengths_raw, list):
        lengths = [int(x) for x in lengths]
    out: dict[str, Any] = {"motion": motion}
    for k, v in base.items():
        out[k] = v
    out["lengths"] = lengths
    old_text = base.get("text")
    texts = [mt.get("text") for mt in metas]
    if isinstance(old_text, (list, tuple)) and len(old_text) != N and not all("text" in mt for mt in metas):
        pass  # a per-sample prompt list that cannot be matched clip by clip: keep it as it was
    elif "text" in base or any(t is not None for t in texts):
        new = [("" if t is None else t) for t in texts]
        out["text"] = tuple(new) if isinstance(old_text, tuple) else new
    if not metas[0]:
        out.setdefault("num_samples", N)
        out.setdefault("num_repetitions", 1)
    total = _sample_count(base)
    if metas[0] and total is not None and total != N:
        # a subset of the file's samples (those a projection kept): the samples-by-repetitions
        # layout no longer holds, so every clip is its own sample; source_index says which
        # sample of the input each one is
        out["num_samples"], out["num_repetitions"] = N, 1
        src = [mt.get("index") for mt in metas]
        out["source_index"] = np.array([int(i) if isinstance(i, int) else -1 for i in src], dtype=np.int64)
    return out


def _sample_count(base: dict[str, Any]) -> int | None:
    """``num_samples x num_repetitions`` of an input results dict (None where absent or odd)."""
    try:
        return int(base["num_samples"]) * int(base["num_repetitions"])
    except (KeyError, TypeError, ValueError):
        return None


def dump(motions: Sequence[Motion], path: Path, options: WriteOptions) -> dict[Path, bytes]:
    results = build_results(motions, path)
    arr = np.empty((), dtype=object)
    arr[()] = results
    return {Path(path): npy_bytes(arr)}
