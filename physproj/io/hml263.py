"""``hml263``: HumanML3D's 263-dim motion features, a ``(T, 263)`` float ``.npy``.

Layout of one row (frame ``t``), Y-up, metres, 20 fps:

======== =====================================================================
``[0]``      root yaw velocity: half of the heading change from ``t`` to ``t+1`` (rad)
``[1:3]``    root XZ velocity ``t -> t+1``, in the heading frame of ``t+1``
``[3]``      root height
``[4:67]``   joints 1..21 relative to the root's XZ, heading removed (21 x 3)
``[67:193]`` joints 1..21 local rotations from HumanML3D's IK, continuous 6D (21 x 6)
``[193:259]`` all 22 joints' velocities ``t -> t+1`` in the heading frame of ``t`` (22 x 3)
``[259:263]`` foot contacts: left ankle, left toe, right ankle, right toe
======== =====================================================================

Model outputs are normalised; ``ReadOptions.mean`` / ``std`` (``(263,)`` .npy files) undo it
(``x * std + mean``) and ``WriteOptions.mean`` / ``std`` apply it on writing.

**Decoding** (:func:`decode_263`) is HumanML3D's ``recover_from_ric``: the heading is the
cumulative sum of ``[0]`` (starting at 0), the root XZ the cumulative sum of ``[1:3]`` rotated
out of the heading frame (starting at the origin), the height ``[3]``, and joints 1..21 are
``[4:67]`` rotated out of the heading frame and shifted by the root's XZ. Rotations, velocities
and contacts are not used: positions decode from ``[0:67]`` alone.

**Encoding** (:func:`encode_263`) is HumanML3D's feature extraction (``process_file``): heading
from the hips and shoulders (smoothed with a Gaussian of sigma 20 frames, the first frame's
heading fixed to identity as HumanML3D's IK does), IK rotations against HumanML3D's raw bone
directions, velocities, and contacts where a foot joint moves less than
``sqrt(0.002)`` m per frame. Unlike ``process_file`` it keeps the clip as it is: no retargeting
to HumanML3D's skeleton, no floor shift, no move to the origin, no rotation to face +Z. So
``decode_263(encode_263(p))`` gives back ``p`` (to float rounding), except that the decoder always
starts the root at XZ = (0, 0): the result is ``p`` shifted horizontally by ``-p[0, 0, XZ]``.
On a clip that starts facing +Z at the origin (every HumanML3D / MDM clip), frames 1.. give
HumanML3D's own features. On a clip that faces elsewhere, frames 1.. are identical to the
features of the clip turned to face +Z (the heading-relative channels are invariant to a turn;
the 6D rotations, which HumanML3D's IK measures in world axes, are taken from the turned copy,
as process_file does); only frame 0, whose heading the decoder fixes to identity, carries the
initial facing in its ``[0]``, ``[4:67]`` and ``[193:259]`` channels.

**Frame count.** HumanML3D's extraction produces ``T - 1`` rows from ``T`` frames (every row
needs frame ``t+1``). Here a frame ``p[T] = 2 p[T-1] - p[T-2]`` (constant velocity; a repeat of
the only frame when ``T = 1``) is appended before extracting, so ``encode_263`` returns ``T``
rows and decoding them gives all ``T`` frames back. The last row's velocity channels describe
the extrapolated step, which decoding never uses.

**Heading wrap.** HumanML3D encodes ``[0]`` as ``arcsin`` of the relative quaternion's y, which
goes wrong when the half-angle heading crosses +-90 degrees between two frames. Here the
heading change is wrapped explicitly, so turning through 180 degrees round-trips.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..rotations import quat_mul
from scipy.ndimage import gaussian_filter1d

from ..errors import InputError, UsageError
from ..motion import Motion
from ..skeletons import (
    HML_CONTACT_JOINTS,
    HML_FPS,
    HML_KINEMATIC_CHAINS,
    HML_NUM_JOINTS,
    HML_RAW_OFFSETS_Y_UP,
    hml22_skeleton,
)
from ..units import to_z_up
from .common import MAX_COORDINATE, ReadOptions, WriteOptions, read_bytes
from .hml_joints import check_joint_array, clip_paths, hml_positions_y_up
from .safe_pickle import load_npy, npy_bytes, peek_npy_header

__all__ = [
    "NAME",
    "EXTENSIONS",
    "NUM_FEATURES",
    "FOOT_CONTACT_THRESHOLD",
    "HEADING_SMOOTHING_SIGMA",
    "sniff",
    "read",
    "dump",
    "decode_263",
    "encode_263",
    "load_normalisation",
]

NAME = "hml263"
EXTENSIONS = (".npy",)
#: Files of this format are always Y-up (HumanML3D's convention): ``ReadOptions.up`` may be auto or "y", nothing else.
FIXED_UP = "y"
NUM_FEATURES = 263
#: A foot joint is in contact when its squared displacement per frame is below this (m^2),
#: i.e. it moves less than ~4.5 cm per frame (0.9 m/s at 20 fps): HumanML3D's ``feet_thre``.
FOOT_CONTACT_THRESHOLD = 0.002
#: Gaussian sigma (frames) HumanML3D smooths the facing direction with before taking the heading.
HEADING_SMOOTHING_SIGMA = 20.0

# Feature slices.
_ROT_VEL = 0
_LIN_VEL = slice(1, 3)
_ROOT_Y = 3
_RIC = slice(4, 4 + 21 * 3)
_ROT6D = slice(67, 67 + 21 * 6)
_LOCAL_VEL = slice(193, 193 + 22 * 3)
_CONTACT = slice(259, 263)


# ---------------------------------------------------------------------------- yaw helpers
def _yaw_rotate(v: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rotate Y-up vectors ``v (T, ..., 3)`` about +Y by ``angle (T,)`` radians (right-handed)."""
    c = np.cos(angle).reshape(-1, *([1] * (v.ndim - 2)))
    s = np.sin(angle).reshape(-1, *([1] * (v.ndim - 2)))
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    return np.stack([c * x + s * z, y, -s * x + c * z], axis=-1)


def _wrap_half(a: np.ndarray) -> np.ndarray:
    """Wrap half-angles to [-pi/2, pi/2): q and -q are one rotation, so half-angles live mod pi."""
    return (a + 0.5 * np.pi) % np.pi - 0.5 * np.pi


# ---------------------------------------------------------------------------- decoding
def decode_263(features: np.ndarray) -> np.ndarray:
    """HumanML3D ``recover_from_ric``: ``features (T, 263)`` (de-normalised) -> ``(T, 22, 3)`` Y-up.

    ``features[t, 0]`` is a half-angle: the heading quaternion of frame ``t`` is
    ``(cos a_t, 0, sin a_t, 0)`` with ``a_0 = 0``, ``a_t = sum(features[:t, 0])``; it rotates world
    vectors into the heading frame by ``2 a_t`` about +Y, so decoding rotates by ``-2 a_t``.
    """
    f = np.asarray(features, dtype=np.float64)
    if f.ndim != 2 or f.shape[1] != NUM_FEATURES:
        raise ValueError(f"features must be (T, {NUM_FEATURES}), got {f.shape}")
    T = f.shape[0]
    half = np.zeros(T)
    half[1:] = np.cumsum(f[:-1, _ROT_VEL])
    back = -2.0 * half  # heading frame -> world
    step = np.zeros((T, 3))
    step[1:, 0] = f[:-1, 1]
    step[1:, 2] = f[:-1, 2]
    root = np.cumsum(_yaw_rotate(step, back), axis=0)
    root[:, 1] = f[:, _ROOT_Y]
    ric = f[:, _RIC].reshape(T, 21, 3)
    joints = _yaw_rotate(ric, back)
    joints[..., 0] += root[:, None, 0]
    joints[..., 2] += root[:, None, 2]
    return np.concatenate([root[:, None], joints], axis=1)


# ---------------------------------------------------------------------------- encoding
def _normalize(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    ok = n[..., 0] > 1e-12
    return v / np.where(n > 1e-12, n, 1.0), ok


def _qbetween(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Shortest-arc quaternions wxyz taking unit vectors ``u`` to unit vectors ``v`` (``(..., 3)``).

    ``w = 1 + u.v, xyz = u x v``, normalised. For opposite vectors (where this vanishes) a half
    turn about an axis perpendicular to ``u``.
    """
    u, v = np.broadcast_arrays(u, v)
    q = np.concatenate([1.0 + np.sum(u * v, axis=-1, keepdims=True), np.cross(u, v)], axis=-1)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    bad = n[..., 0] < 1e-9
    if np.any(bad):
        ub = u[bad]
        # Any axis perpendicular to u: cross with the coordinate axis least aligned with u.
        e = np.eye(3)[np.argmin(np.abs(ub), axis=-1)]
        axis, _ = _normalize(np.cross(ub, e))
        q[bad] = np.concatenate([np.zeros((len(ub), 1)), axis], axis=-1)
        n[bad] = 1.0
    return q / n


_qmul = quat_mul


def _quat_to_cont6d(q: np.ndarray) -> np.ndarray:
    """``(..., 4)`` wxyz -> ``(..., 6)``: the rotation matrix's first two columns, concatenated."""
    w, x, y, z = np.moveaxis(q, -1, 0)
    col0 = np.stack([1 - 2 * (y * y + z * z), 2 * (x * y + w * z), 2 * (x * z - w * y)], axis=-1)
    col1 = np.stack([2 * (x * y - w * z), 1 - 2 * (x * x + z * z), 2 * (y * z + w * x)], axis=-1)
    return np.concatenate([col0, col1], axis=-1)


def _heading_half_angles(p: np.ndarray) -> np.ndarray:
    """Half-angles ``(T,)`` of HumanML3D's heading quaternions, frame 0 fixed to 0.

    HumanML3D's IK unpacks its face joints ``[2, 1, 17, 16]`` as (l_hip, r_hip, sdr_r, sdr_l),
    so its "across" vector is ``(left_hip - right_hip) + (right_shoulder - left_shoulder)``: the
    hip term enters with the opposite sign to the shoulders'. The features the models are trained
    on were made that way, so it is reproduced here. The facing ``forward = up x across`` is
    smoothed over time, and the heading quaternion turns it onto +Z.
    """
    across = (p[:, 1] - p[:, 2]) + (p[:, 17] - p[:, 16])
    across, _ = _normalize(across)
    forward = np.stack([across[:, 2], np.zeros(len(p)), -across[:, 0]], axis=-1)  # (0,1,0) x across
    forward = gaussian_filter1d(forward, HEADING_SMOOTHING_SIGMA, axis=0, mode="nearest")
    # Heading angle of forward measured from +Z towards +X; the quaternion turning it onto +Z is a
    # rotation by -theta about +Y, i.e. half-angle -theta/2. A vanishing forward (lying flat with
    # the across vector vertical) has no heading: keep the previous frame's.
    fx, fz = forward[:, 0], forward[:, 2]
    valid = np.hypot(fx, fz) > 1e-9
    theta = np.arctan2(fx, fz)
    if not np.all(valid):
        idx = np.where(valid, np.arange(len(p)), 0)
        np.maximum.accumulate(idx, out=idx)
        theta = np.where(valid[idx], theta[idx], 0.0)
    half = -0.5 * theta
    half[0] = 0.0
    return half


def _initial_facing_turn(p0: np.ndarray) -> float:
    """Yaw (rad, about +Y) that turns the pose ``p0 (22, 3)`` to face +Z, as process_file does.

    process_file itself (unlike the IK) pairs right minus left for both hips and shoulders.
    """
    across = (p0[2] - p0[1]) + (p0[17] - p0[16])
    fx, fz = across[2], -across[0]  # (0, 1, 0) x across
    if np.hypot(fx, fz) < 1e-12:
        return 0.0
    return -float(np.arctan2(fx, fz))


def _ik_cont6d(p: np.ndarray, root_quat: np.ndarray) -> np.ndarray:
    """HumanML3D's IK: ``(T, 22, 6)`` local rotations of ``p (T, 22, 3)`` given heading ``root_quat``.

    Along each kinematic chain, the rotation stored at joint ``c`` is the one turning the raw
    rest direction of ``c`` onto the bone parent->c, expressed relative to the chain's previous
    (global) bone rotation; every chain starts from the heading (the arm chains too, not from the
    spine's rotation). Joint 0 carries the heading.
    """
    T = p.shape[0]
    quats = np.zeros((T, HML_NUM_JOINTS, 4))
    quats[:, 0] = root_quat
    for chain in HML_KINEMATIC_CHAINS:
        R = root_quat
        for a, c in zip(chain[:-1], chain[1:]):
            u = np.broadcast_to(HML_RAW_OFFSETS_Y_UP[c], (T, 3))
            v, ok = _normalize(p[:, c] - p[:, a])
            v = np.where(ok[:, None], v, u)  # a zero-length bone has no direction: leave it at rest
            rot = _qbetween(u, v)
            R_inv = R * np.array([1.0, -1.0, -1.0, -1.0])
            quats[:, c] = _qmul(R_inv, rot)
            R = rot
    return _quat_to_cont6d(quats)


def encode_263(positions: np.ndarray) -> np.ndarray:
    """HumanML3D feature extraction without retargeting or normalisation: ``(T, 22, 3)`` Y-up -> ``(T, 263)``.

    See the module docstring for what differs from ``process_file`` and how the length is kept.
    """
    p = np.asarray(positions, dtype=np.float64)
    if p.ndim != 3 or p.shape[1:] != (HML_NUM_JOINTS, 3) or p.shape[0] < 1:
        raise ValueError(f"positions must be (T, {HML_NUM_JOINTS}, 3) with T >= 1, got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError("positions hold non-finite values")
    T = p.shape[0]
    nxt = 2.0 * p[-1] - p[-2] if T >= 2 else p[-1]
    ext = np.concatenate([p, nxt[None]], axis=0)  # (T+1, 22, 3)

    target = _heading_half_angles(ext)  # (T+1,)
    # Store the wrapped heading changes, then rebuild the headings exactly as the decoder will
    # (cumulative sums), and use those for every heading-relative channel.
    rot_vel = _wrap_half(np.diff(target))  # (T,)
    half = np.concatenate([[0.0], np.cumsum(rot_vel)])  # (T+1,)
    fwd = 2.0 * half  # world -> heading frame, about +Y

    root = ext[:, 0]
    lin_vel = _yaw_rotate((root[1:] - root[:-1])[:, None], fwd[1:])[:, 0]  # (T, 3) in frame t+1
    local = ext[:T].copy()
    local[..., 0] -= local[:, :1, 0]
    local[..., 2] -= local[:, :1, 2]
    ric = _yaw_rotate(local[:, 1:], fwd[:T])  # (T, 21, 3)

    # HumanML3D's IK measures each bone against a fixed rest direction in world axes, so its
    # rotations change when the whole clip turns. process_file turns every clip to face +Z at
    # frame 0 first; the rotations are taken of that turned copy (they do not enter decoding),
    # so they are HumanML3D's whatever way the clip faces.
    canon = _yaw_rotate(ext, np.full(T + 1, _initial_facing_turn(ext[0])))
    half_c = _heading_half_angles(canon)[:T]
    root_quat = np.stack([np.cos(half_c), np.zeros(T), np.sin(half_c), np.zeros(T)], axis=-1)
    cont6d = _ik_cont6d(canon[:T], root_quat)  # (T, 22, 6)

    local_vel = _yaw_rotate(ext[1:] - ext[:-1], fwd[:T])  # (T, 22, 3) in frame t
    disp2 = np.sum((ext[1:] - ext[:-1]) ** 2, axis=-1)  # (T, 22)
    contacts = (disp2[:, list(HML_CONTACT_JOINTS)] < FOOT_CONTACT_THRESHOLD).astype(np.float64)

    out = np.empty((T, NUM_FEATURES))
    out[:, _ROT_VEL] = rot_vel
    out[:, _LIN_VEL] = lin_vel[:, [0, 2]]
    out[:, _ROOT_Y] = ext[:T, 0, 1]
    out[:, _RIC] = ric.reshape(T, -1)
    out[:, _ROT6D] = cont6d[:, 1:].reshape(T, -1)
    out[:, _LOCAL_VEL] = local_vel.reshape(T, -1)
    out[:, _CONTACT] = contacts
    return out


# ---------------------------------------------------------------------------- file format
def sniff(path: Path, head: bytes) -> bool:
    hdr = peek_npy_header(head)
    return hdr is not None and not hdr.dtype.hasobject and len(hdr.shape) == 2 and hdr.shape[1] == NUM_FEATURES


def load_normalisation(mean: str | Path | None, std: str | Path | None) -> tuple[np.ndarray, np.ndarray] | None:
    """``(mean, std)`` ``(263,)`` arrays from the two .npy paths, or None when neither is given."""
    if mean is None and std is None:
        return None
    if mean is None or std is None:
        raise UsageError("normalised HumanML3D features need both --mean and --std (.npy files of shape (263,))")
    out = []
    for name, p in (("mean", mean), ("std", std)):
        a = load_npy(p, read_bytes(Path(p)))
        if a.dtype.kind not in "fiu" or a.shape != (NUM_FEATURES,):
            raise InputError(p, f"{name} must be a numeric array of shape ({NUM_FEATURES},), got {a.dtype} {a.shape}")
        a = a.astype(np.float64)
        if not np.all(np.isfinite(a)):
            raise InputError(p, f"{name} holds non-finite values")
        if name == "std" and np.any(a <= 0):
            raise InputError(p, f"std must be positive, found {a.min():g} at index {int(np.argmin(a))}")
        out.append(a)
    return out[0], out[1]


def _check_features(path: Path, arr: np.ndarray) -> np.ndarray:
    if arr.dtype.kind not in "fiu":
        raise InputError(path, f"HumanML3D features must be numbers, got dtype {arr.dtype}")
    if arr.ndim != 2 or arr.shape[1] != NUM_FEATURES:
        hint = " (joint positions? read them as format hml-joints)" if arr.shape[1:] == (HML_NUM_JOINTS, 3) else ""
        raise InputError(path, f"HumanML3D features must have shape (T, {NUM_FEATURES}), got {arr.shape}{hint}")
    if arr.shape[0] < 1:
        raise InputError(path, "HumanML3D features have no frames")
    f = arr.astype(np.float64)
    if not np.all(np.isfinite(f)):
        t, k = np.argwhere(~np.isfinite(f))[0]
        raise InputError(path, f"HumanML3D features hold non-finite values (first at frame {t}, channel {k})")
    return f


def read(path: Path, options: ReadOptions) -> list[Motion]:
    arr = load_npy(path, read_bytes(path))
    raw_dtype = str(arr.dtype)
    feats = _check_features(path, arr)
    norm = load_normalisation(options.mean, options.std)
    if norm is not None:
        with np.errstate(all="ignore"):
            feats = feats * norm[1] + norm[0]
    with np.errstate(all="ignore"):
        big = np.abs(feats) > MAX_COORDINATE  # inf too (an overflowing de-normalisation)
    if np.any(big):
        t, k = np.argwhere(big)[0]
        raise InputError(
            path, f"HumanML3D features reach {float(feats[t, k]):.3g} (frame {t}, channel {k}): corrupt values"
        )
    with np.errstate(all="ignore"):
        pos_y = decode_263(feats)
    if not np.all(np.isfinite(pos_y)):
        raise InputError(path, "HumanML3D features decode to non-finite positions")
    check_joint_array(path, pos_y)
    z_up = to_z_up(pos_y, "y")
    meta = {
        "format": NAME,
        "dtype": raw_dtype,
        "normalised": norm is not None,
        # The de-normalised features as read: written back unchanged while the positions are
        # (model outputs are not self-consistent, so re-encoding them would change channels
        # that decoding ignores).
        "features": feats,
    }
    return [Motion.from_positions(hml22_skeleton(z_up), HML_FPS, z_up, meta=meta)]


def _features_for(motion: Motion, path: Path) -> np.ndarray:
    pos = hml_positions_y_up(motion, path)
    feats = motion.meta.get("features") if motion.meta.get("format") == NAME else None
    if feats is not None:
        feats = np.asarray(feats, dtype=np.float64)
        if feats.shape == (pos.shape[0], NUM_FEATURES) and motion.fps == HML_FPS:
            if np.allclose(decode_263(feats), pos, rtol=0.0, atol=1e-9):
                return feats
    return encode_263(pos)


def dump(motions: Sequence[Motion], path: Path, options: WriteOptions) -> dict[Path, bytes]:
    if not motions:
        raise UsageError(f"{path}: no motions to write")
    norm = load_normalisation(options.mean, options.std)
    files: dict[Path, bytes] = {}
    for m, p in zip(motions, clip_paths(path, len(motions))):
        feats = _features_for(m, p)
        if norm is not None:
            feats = (feats - norm[0]) / norm[1]
        dtype = np.float64 if m.meta.get("format") == NAME and m.meta.get("dtype") == "float64" else np.float32
        files[p] = npy_bytes(feats.astype(dtype))
    return files
