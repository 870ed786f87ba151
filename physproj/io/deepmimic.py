"""DeepMimic motion files (``humanoid3d_walk.txt``): JSON ``{"Loop": ..., "Frames": [[...], ...]}``.

Frame row layout (the character decides it; humanoid3d: 44 values)::

    [duration, root position (3), root quaternion wxyz (4), then per joint in character order:
     spherical -> quaternion wxyz (4), revolute -> angle (1, radians, about the joint's local z),
     fixed -> nothing]

Y-up, metres. Clips carry no skeleton: the character is the built-in humanoid3d
(:mod:`physproj.io.humanoid3d`) unless ``ReadOptions.skeleton`` names another character file.

``duration`` is the time from this frame to the next (DeepMimic's ``cMotion::PostProcessFrames``); the
last frame's is unused and often 0.

Reading:

* Y-up -> Z-up: positions by :func:`physproj.units.to_z_up`, rotations conjugated by
  :data:`~physproj.rotations.Y_UP_TO_Z_UP` (``R' = C R C^T``); no unit change (``units`` other than
  ``auto`` scales positions, ``up="z"`` skips the conversion).
* A revolute angle ``a`` becomes the local quaternion ``R(attach_theta) * (cos a/2, 0, 0, sin a/2)``
  (Y-up), then is conjugated to Z-up like every rotation. Fixed joints get ``R(attach_theta)``
  (identity for humanoid3d).
* Non-uniform durations (``humanoid3d_roll``) are resampled to ``fps = 1 / median(duration)``
  over ``[0, t_last]``: the root position and revolute angles linearly, root and spherical
  quaternions by slerp, i.e. DeepMimic's own ``cKinTree::LerpPoses`` between the bracketing frames.
  Uniform clips (all durations within 1e-6 relative of the median) keep their frames untouched.
* ``meta``: ``format="deepmimic"``, ``up``, ``unit_scale``, ``loop`` (the ``Loop`` value, ``None`` if
  absent), ``joint_types`` (per joint), ``character`` (``"humanoid3d"`` or the character file),
  ``extra`` (other top-level keys such as ``RightJoints``, written back unchanged),
  ``durations`` (the original per-frame durations, only when they were non-uniform and resampled),
  ``attach_theta`` (only when a joint has a rest rotation).

Writing (:func:`dump`): uniform durations ``1/fps`` on every row, Z-up -> Y-up, revolute angles
recovered as the twist about the joint's axis (``2 atan2(q_z, q_w)`` after removing the rest rotation,
in ``[-pi, pi]``), numbers with ``repr`` precision (a round trip is exact up to quaternion sign).
Needs a motion read from a DeepMimic file (or an npz of one): its ``meta`` gives the layout.
"""

from __future__ import annotations

import json
import math
import reprlib
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError, UsageError
from ..motion import Motion, Skeleton
from ..rotations import Y_UP_TO_Z_UP, matrix_to_quat, quat_canonical, quat_conj, quat_mul, quat_normalize, quat_rotate, quat_slerp
from ..units import from_z_up, to_z_up, unit_scale
from .common import MAX_FPS, ReadOptions, WriteOptions, numbered_paths, one_line, parse_json, read_bytes
from .humanoid3d import Character, humanoid3d, load_character

__all__ = ["NAME", "EXTENSIONS", "sniff", "read", "dump", "parse", "encode", "character_for", "slerp"]

NAME = "deepmimic"
EXTENSIONS = (".txt", ".json")

#: Relative spread of durations under which a clip counts as uniform (file values have ~7 digits).
UNIFORM_RTOL = 1e-6
#: Largest file :func:`sniff` scans beyond its head for a ``"Frames"`` key.
SNIFF_MAX_BYTES = 64 * 1024**2
#: Rate used for a one-frame clip whose only duration is 0.
SINGLE_FRAME_FPS = 30.0
#: Resampling a non-uniform clip may give at most this many times its rows (plus 1000): real clips
#: give ~1x; a few huge durations among tiny ones would otherwise ask for terabytes.
MAX_RESAMPLE_GROWTH = 100

# Y-up -> Z-up as a quaternion: 90 degrees about +x.
_QC = matrix_to_quat(Y_UP_TO_Z_UP)


# ---------------------------------------------------------------------------------------------- helpers
def _short(v: Any) -> str:
    """``repr(v)`` cut to one short line: ``v`` may be a huge nested list from a hostile file."""
    return reprlib.repr(v)



slerp = quat_slerp  # re-exported: the module's resampling uses it


def _to_z_up_quat(q: np.ndarray) -> np.ndarray:
    return quat_mul(quat_mul(_QC, q), quat_conj(_QC))


def _from_z_up_quat(q: np.ndarray) -> np.ndarray:
    return quat_mul(quat_mul(quat_conj(_QC), q), _QC)


def character_for(options: ReadOptions | None) -> Character:
    """The character clips are read with: ``options.skeleton`` or the built-in humanoid3d."""
    if options is not None and options.skeleton:
        return load_character(options.skeleton)
    return humanoid3d()


def _character_from_meta(meta: Mapping[str, Any]) -> Character:
    src = meta.get("character", "humanoid3d")
    if src in (None, "humanoid3d"):
        return humanoid3d()
    try:
        return load_character(src)
    except InputError as e:
        raise UsageError(f"deepmimic output needs the motion's character file, which cannot be read: {one_line(e)}") \
            from None


# ---------------------------------------------------------------------------------------------- read
def sniff(path: Path, head: bytes) -> bool:
    """JSON object with a ``"Frames"`` key."""
    text = head.lstrip(b"\xef\xbb\xbf \t\r\n")
    if not text.startswith(b"{"):
        return False
    if b'"Frames"' in head:
        return True
    if len(head) < 4096:
        return False  # the whole file was in head
    try:
        if Path(path).stat().st_size > SNIFF_MAX_BYTES:
            return False
        data = read_bytes(path)
    except (InputError, OSError):
        return False
    return b'"Frames"' in data


def _frames_array(path: Any, frames: Any, char: Character) -> np.ndarray:
    if not isinstance(frames, list):
        raise InputError(path, f"Frames is not a list (got {type(frames).__name__})")
    if not frames:
        raise InputError(path, "Frames is empty")
    n = char.frame_size
    layout = "duration, root position (3), root quaternion (4), " + ", ".join(
        f"{j.name} ({char.param_size(i)})" for i, j in enumerate(char.joints) if i > 0 and char.param_size(i)
    )
    out = np.empty((len(frames), n))
    for r, row in enumerate(frames):
        if not isinstance(row, list):
            raise InputError(path, f"Frames row {r} is not a list")
        if len(row) != n:
            raise InputError(
                path,
                f"Frames row {r} has {len(row)} values, expected {n} for the {char.source} character ({layout})",
            )
        for k, v in enumerate(row):
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise InputError(path, f"Frames row {r} value {k} is not a number ({_short(v)})")
            if isinstance(v, int) and not -1e300 < v < 1e300:  # float(10**400) overflows
                raise InputError(path, f"Frames row {r} value {k} is not finite (an integer of {len(str(v))} digits)")
        out[r] = row
    if not np.all(np.isfinite(out)):
        r, k = np.argwhere(~np.isfinite(out))[0]
        raise InputError(path, f"Frames row {r} value {k} is not finite ({float(out[r, k])})")
    return out


def parse(
    data: Mapping[str, Any], path: Any = None, character: Character | None = None, options: ReadOptions | None = None
) -> Motion:
    """Decode a DeepMimic motion dict into a Z-up :class:`Motion` (see the module docstring)."""
    char = character or humanoid3d()
    options = options or ReadOptions()
    if not isinstance(data, Mapping):
        raise InputError(path, "not a JSON object (a DeepMimic motion is {\"Loop\": ..., \"Frames\": [...]})")
    if "Frames" not in data:
        hint = " (this is a character file; pass it as the skeleton option)" if "Skeleton" in data else ""
        raise InputError(path, f"no Frames key: not a DeepMimic motion file{hint}")
    F = _frames_array(path, data["Frames"], char)
    N = F.shape[0]

    # ---- durations and time base
    dur = F[:, 0]
    if N > 1 and np.any(dur[:-1] <= 0):
        r = int(np.nonzero(dur[:-1] <= 0)[0][0])
        raise InputError(path, f"Frames row {r} has a non-positive duration {float(dur[r]):g}")
    if dur[-1] < 0:
        raise InputError(path, f"Frames row {N - 1} (the last) has a negative duration {float(dur[-1]):g}")
    with np.errstate(all="ignore"):  # 1 / 5e-324 is inf: refused just below
        if N > 1:
            med = float(np.median(dur[:-1]))
            uniform = bool(np.all(np.abs(dur[:-1] - med) <= UNIFORM_RTOL * med))
            fps = 1.0 / med
        else:
            uniform = True
            fps = 1.0 / dur[0] if dur[0] > 0 else SINGLE_FRAME_FPS
    if not (np.isfinite(fps) and fps <= MAX_FPS):
        typical = float(np.median(dur[:-1])) if N > 1 else float(dur[0])
        raise InputError(
            path, f"frame durations are too short ({float(typical):.3g} s: more than {MAX_FPS:.0f} frames per second)"
        )
    if not uniform:
        span = float(np.sum(dur[:-1]))
        frames = span * fps
        if not (np.isfinite(frames) and frames <= MAX_RESAMPLE_GROWTH * N + 1000):
            raise InputError(
                path,
                f"frame durations are too irregular: resampling {N} rows spanning {span:.6g} s at the median "
                f"rate {fps:.6g} fps would give {frames:.3g} frames",
            )

    # ---- per-joint parameter columns
    J = len(char.joints)
    offs, col = [], 8
    for j in range(1, J):
        offs.append(col)
        col += char.param_size(j)
    root_p = F[:, 1:4]
    quat_cols = {0: F[:, 4:8]}
    angle_cols: dict[int, np.ndarray] = {}
    for j, c in zip(range(1, J), offs):
        t = char.joints[j].type
        if t == "spherical":
            quat_cols[j] = F[:, c : c + 4]
        elif t == "revolute":
            angle_cols[j] = F[:, c]
    for j, q in quat_cols.items():
        # Norms without overflow: a component of 1e155 squares to inf, and q / inf is a zero quaternion.
        big = np.max(np.abs(q), axis=-1, keepdims=True)
        unit = q / np.where(big > 0, big, 1.0)
        bad = (big[:, 0] * np.linalg.norm(unit, axis=-1)) < 1e-8
        if np.any(bad):
            r = int(np.nonzero(bad)[0][0])
            raise InputError(path, f"Frames row {r}: joint {char.joints[j].name} has a zero quaternion")
        quat_cols[j] = quat_normalize(unit)

    # ---- resample non-uniform clips (DeepMimic's LerpPoses between bracketing frames)
    if not uniform:
        t = np.concatenate([[0.0], np.cumsum(dur[:-1])])
        T = int(math.floor(t[-1] * fps + 1e-6)) + 1
        tq = np.arange(T) / fps
        i0 = np.clip(np.searchsorted(t, tq, side="right") - 1, 0, N - 2)
        u = np.clip((tq - t[i0]) / (t[i0 + 1] - t[i0]), 0.0, 1.0)
        root_p = root_p[i0] * (1 - u)[:, None] + root_p[i0 + 1] * u[:, None]
        quat_cols = {j: slerp(q[i0], q[i0 + 1], u) for j, q in quat_cols.items()}
        angle_cols = {j: a[i0] * (1 - u) + a[i0 + 1] * u for j, a in angle_cols.items()}
    else:
        T = N

    # ---- local rotations, Y-up
    rest = char.attach_rotations()
    rot = np.empty((T, J, 4))
    for j in range(J):
        t = char.joints[j].type
        if j in quat_cols:
            q = quat_cols[j]
        elif t == "revolute":
            a = angle_cols[j]
            q = np.stack([np.cos(a / 2), np.zeros(T), np.zeros(T), np.sin(a / 2)], axis=-1)
        else:  # fixed
            q = np.broadcast_to(np.array([1.0, 0.0, 0.0, 0.0]), (T, 4))
        rot[:, j] = quat_mul(rest[j], q)
    if char.has_attach_rotations:
        # DeepMimic's root transform is A * T(pos) * R(q): the rest rotation also turns the position.
        root_p = quat_rotate(rest[0], root_p)

    # ---- conventions: up axis and units
    up = "y" if options.up == "auto" else options.up.lower()
    scale = 1.0 if options.units == "auto" else unit_scale(options.units)
    root_pos = to_z_up(root_p * scale, up)
    rot = _to_z_up_quat(rot) if up == "y" else rot
    skel = char.skeleton
    if up != "y" or scale != 1.0:
        offsets = to_z_up(np.array([jd.attach for jd in char.joints], float) * scale, up)
        offsets[0] = 0.0
        skel = Skeleton(skel.names, skel.parents, offsets, skel.end_site)

    meta: dict[str, Any] = {
        "format": NAME,
        "up": up,
        "unit_scale": scale,
        "loop": data.get("Loop"),
        "joint_types": list(char.types),
        "character": char.source,
        "extra": {k: v for k, v in data.items() if k not in ("Loop", "Frames")},
    }
    if not uniform:
        meta["durations"] = [float(d) for d in dur]
    if char.has_attach_rotations:
        meta["attach_theta"] = [list(j.attach_theta) for j in char.joints]
    return Motion.from_rotations(skel, fps, root_pos, quat_canonical(rot), meta=meta)


def read(path: Path, options: ReadOptions) -> list[Motion]:
    """One clip per file. Raises :class:`InputError` naming ``path`` for any bad input."""
    p = Path(path)
    raw = read_bytes(p)
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError:
        raise InputError(p, "not a UTF-8 text file (a DeepMimic motion is JSON)") from None
    data = parse_json(p, text)
    char = character_for(options)
    return [parse(data, p, char, options)]


# ---------------------------------------------------------------------------------------------- write
def _check_motion(m: Motion, i: int) -> Character:
    meta = m.meta
    J = m.skeleton.num_joints
    types = meta.get("joint_types")
    if meta.get("format") != NAME or not isinstance(types, (list, tuple)) or len(types) != J:
        raise UsageError(
            f"deepmimic output needs a DeepMimic-character motion (read from a DeepMimic file or an npz of one); "
            f"motion {i} has a {J}-joint skeleton from format {_short(meta.get('format', 'unknown'))}; "
            f"choose another output format (npz, bvh)"
        )
    if m.rotations is None:
        raise UsageError(f"deepmimic output needs joint rotations; motion {i} is position-only; use npz or hml-joints")
    char = _character_from_meta(meta)
    if char.names != m.skeleton.names or list(char.types) != list(types):
        raise UsageError(
            f"deepmimic output: motion {i}'s joints ({', '.join(m.skeleton.names)}) do not match its character "
            f"{char.source} ({', '.join(char.names)})"
        )
    return char


def encode(m: Motion, char: Character | None = None) -> str:
    """The DeepMimic JSON text of one motion (uniform durations ``1/fps``)."""
    char = char or _check_motion(m, 0)
    meta = m.meta
    up = meta.get("up", "y")
    scale = float(meta.get("unit_scale", 1.0))
    T, J = m.num_frames, m.skeleton.num_joints
    rot = quat_normalize(m.rotations)
    if up == "y":
        rot = _from_z_up_quat(rot)
    root_p = from_z_up(m.root_pos, up) / scale
    rest = char.attach_rotations()
    # joint parameter q = R(attach_theta)^-1 * local rotation
    q = quat_mul(quat_conj(rest)[None], rot)
    if char.has_attach_rotations:
        root_p = quat_rotate(quat_conj(rest[0]), root_p)

    cols = [np.full((T, 1), 1.0 / m.fps), root_p, quat_canonical(q[:, 0])]
    for j in range(1, J):
        t = char.joints[j].type
        if t == "spherical":
            cols.append(quat_canonical(q[:, j]))
        elif t == "revolute":
            qc = quat_canonical(q[:, j])
            cols.append((2.0 * np.arctan2(qc[:, 3], qc[:, 0]))[:, None])  # twist about local z
    F = np.concatenate(cols, axis=1)
    if not np.all(np.isfinite(F)):
        raise UsageError("deepmimic output: the motion holds non-finite values")

    header: dict[str, Any] = {"Loop": meta.get("loop") or "none"}
    extra = meta.get("extra") or {}
    if isinstance(extra, Mapping):
        header.update({k: v for k, v in extra.items() if k not in ("Loop", "Frames")})
    lines = ["{"]
    for k, v in header.items():
        lines.append(f"{json.dumps(k)}: {json.dumps(_plain(v))},")
    lines.append('"Frames":')
    lines.append("[")
    rows = ["[" + ", ".join(repr(float(x)) for x in row) + "]" for row in F]
    lines.append(",\n".join(rows))
    lines.append("]")
    lines.append("}")
    return "\n".join(lines) + "\n"


def _plain(v: Any) -> Any:
    """JSON-able copy of a meta value (numpy arrays and scalars as lists / Python numbers)."""
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, Mapping):
        return {str(k): _plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    return v


def dump(motions: Sequence[Motion], path: Path, options: WriteOptions | None = None) -> dict[Path, bytes]:
    """One DeepMimic file per motion (several: ``NAME_000.txt``, ...). No disk I/O."""
    motions = list(motions)
    if not motions:
        raise UsageError("deepmimic output: no motions to write")
    chars = [_check_motion(m, i) for i, m in enumerate(motions)]
    return {
        p: encode(m, c).encode("utf-8") for p, m, c in zip(numbered_paths(path, len(motions)), motions, chars)
    }
