"""Codecs between a motion diffusion sampler's tensors and physproj :class:`~physproj.motion.Motion` lists.

A physics projection works on motions; a sampler works on batched tensors. A codec turns one into
the other and back:

* :class:`HumanML3DCodec` -- normalised HumanML3D 263-dim features, MDM's ``(B, 263, 1, T)``
  (``layout="mdm"``) or ``(B, T, 263)`` (``layout="frames"``), ``x = (features - mean) / std``.
* :class:`JointPositionCodec` -- joint positions ``(B, T, 22, 3)`` (``layout="frames"``) or MDM's
  ``(B, 22, 3, T)`` (``layout="mdm"``), metres, Y-up.

``decode(x, lengths) -> list[Motion]`` gives position-only motions on the HumanML3D 22-joint
skeleton (:func:`physproj.skeletons.hml22_skeleton`, bone lengths measured per sample), 20 fps,
physproj's Z-up, each trimmed to its sample's length. ``encode(motions, like=x, lengths) -> x'``
writes (projected) motions back into a tensor shaped, placed and typed like ``x``; frames at and
beyond a sample's length are copied from ``like`` untouched.

**Re-encoding 263 features.** Decoding (HumanML3D's ``recover_from_ric``) reads only channels
``[0:67]`` (heading change, root velocity, root height, heading-relative joints); a model's
rotations, velocities and contacts need not agree with them, nor its heading channel with the
facing HumanML3D's feature extraction would measure from the hips and shoulders (on the rhythmic
MDM outputs of the test data the two disagree by up to ~1000 normalised units in ``[0]``). A full
re-extraction (:func:`physproj.io.hml263.encode_263`, what ``encode`` does without ``like``) would
therefore rewrite every channel even where the projection moved nothing. With ``like`` the codec
keeps the sample's own representation and changes it only by what the projection changed:

    x' = x + (E(p') - E(p)) / std        rows 0 .. L-1 of each sample

with ``p = decode(x)`` and ``p'`` the projected positions (Y-up), and ``E`` an encoder of positions
*in the sample's own heading* (the cumulative sum of its channel ``[0]``, as the decoder uses it):
the root velocity ``[1:3]``, root height ``[3]``, heading-relative joints ``[4:67]`` and joint
velocities ``[193:259]`` exactly as HumanML3D defines them but measured in that heading, and the
rotations ``[67:193]`` and contacts ``[259:263]`` as HumanML3D's extraction computes them from
positions (they do not depend on the heading). Channel ``[0]`` is kept. Consequences:

* a projector that returns the positions it got gives back ``x`` bit for bit;
* the decoder inverts ``E`` in the same heading, so ``decode(x') = p'`` to float rounding, up to a
  horizontal shift: the decoder always starts the root at XZ = (0, 0), so the result is ``p'``
  moved by ``-p'[0, pelvis, XZ]`` (``decode(x)`` starts there too, so a projection that keeps the
  start point changes nothing);
* the change is smooth in the projection's change (no jump from a re-estimated heading).

:class:`MotionTensorProjector` turns a projector of motion lists into the ``projector(x0, t) -> x0``
that :class:`~physproj.diffusion.PhysicsGuidedScheduler`, :func:`~physproj.diffusion.ddim_sample`
and :class:`~physproj.diffusion.ProjectingDenoisedFn` call: one call of the motion projector per
scheduled step with all ``B`` motions of the batch.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..errors import UsageError
from ..io.hml263 import NUM_FEATURES, decode_263, encode_263, load_normalisation
from ..io.hml_joints import resample_positions
from ..motion import Motion
from ..skeletons import HML_FPS, HML_NUM_JOINTS, hml22_skeleton
from ..units import from_z_up, to_z_up

__all__ = [
    "LAYOUTS",
    "MotionProjector",
    "resolve_lengths",
    "HumanML3DCodec",
    "JointPositionCodec",
    "MotionTensorProjector",
    "project_each",
]

#: Tensor layouts: ``"mdm"`` puts frames last (MDM: features ``(B, 263, 1, T)``, joints
#: ``(B, 22, 3, T)``); ``"frames"`` puts frames second (``(B, T, 263)``, ``(B, T, 22, 3)``).
LAYOUTS = ("mdm", "frames")

#: ``motion_projector(motions) -> motions``: same count, order, frames and joints.
MotionProjector = Callable[[list[Motion]], list[Motion]]

# Channels of the 263 features (see physproj.io.hml263).
_ROT_VEL = 0
_FREE = np.r_[67:193, 259:263]  # IK rotations and contacts: independent of the heading


def _check_layout(layout: str) -> str:
    if layout not in LAYOUTS:
        raise UsageError(f"unknown tensor layout {layout!r}; choose one of: {', '.join(LAYOUTS)}")
    return layout


def resolve_lengths(lengths: Any, batch: int, frames: int) -> np.ndarray:
    """``(B,)`` int valid-frame counts from ``None`` (all ``T``), a sequence / tensor of ``B`` ints,
    or a boolean mask of valid frames: ``(B, T)`` or MDM's ``(B, 1, 1, T)`` (frames on the last axis,
    a prefix of each sample)."""
    if lengths is None:
        return np.full(batch, frames, dtype=np.int64)
    a = lengths.detach().cpu().numpy() if isinstance(lengths, torch.Tensor) else np.asarray(lengths)
    if a.dtype == bool:
        m = a.reshape(a.shape[0], -1) if a.ndim > 1 else a[None]
        if m.shape != (batch, frames):
            raise UsageError(f"length mask has shape {a.shape}; expected (B, T) = ({batch}, {frames}) or (B, 1, 1, T)")
        out = m.sum(axis=1).astype(np.int64)
        prefix = np.arange(frames)[None] < out[:, None]
        if not np.array_equal(m, prefix):
            raise UsageError("length mask must mark a prefix of each sample's frames (valid frames first)")
    else:
        if a.dtype.kind not in "iuf" or a.shape != (batch,) or not np.all(a == np.round(a)):
            raise UsageError(f"lengths must be {batch} integers (one per sample), got {a.dtype} {a.shape}")
        out = a.astype(np.int64)
    if np.any(out < 1) or np.any(out > frames):
        raise UsageError(f"lengths must lie in 1..{frames} (the tensor's frames), got {out.tolist()}")
    return out


def _np_dtype_name(dtype: torch.dtype) -> str:
    return "float64" if dtype == torch.float64 else "float32"


def _positions_y_up(motion: Motion, length: int, index: int, trim: bool = False) -> np.ndarray:
    """``(length, 22, 3)`` Y-up positions of a projected motion at 20 fps, checked (``trim``: the
    motion may be longer; its first ``length`` frames)."""
    if motion.skeleton.num_joints != HML_NUM_JOINTS:
        raise ValueError(
            f"projected motion {index} has {motion.skeleton.num_joints} joints, expected the {HML_NUM_JOINTS} HumanML3D joints"
        )
    pos = motion.positions
    if abs(motion.fps - HML_FPS) > 1e-6:  # a projector that answers at another rate
        pos = resample_positions(pos, motion.fps, HML_FPS)
    if trim:
        pos = pos[:length]
    if pos.shape[0] != length:
        raise ValueError(
            f"projected motion {index} has {pos.shape[0]} frames at {HML_FPS:g} fps, expected {length} (the sample's length)"
        )
    if not np.all(np.isfinite(pos)):
        raise ValueError(f"projected motion {index} holds non-finite positions")
    return from_z_up(pos, "y")


def _frames_at_20(m: Motion) -> int:
    """Frames of ``m`` once resampled to 20 fps (as :func:`~physproj.io.hml_joints.resample_positions`)."""
    if m.num_frames == 1 or abs(m.fps - HML_FPS) < 1e-9:
        return m.num_frames
    return int(np.floor((m.num_frames - 1) * HML_FPS / m.fps + 1e-9)) + 1


class _Codec:
    """Shared tensor plumbing: layout permutes, lengths, device/dtype."""

    layout: str
    #: per-frame shape of one sample in the ``"frames"`` layout
    frame_shape: tuple[int, ...]

    def _to_frames(self, x: torch.Tensor) -> np.ndarray:
        """``x`` as a float64 numpy array ``(B, T, *frame_shape)``."""
        t = x.detach()
        if self.layout == "mdm":
            t = t.reshape(t.shape[0], -1, t.shape[-1]).movedim(-1, 1)  # (B, T, F)
        a = t.to("cpu", torch.float64).numpy()
        return a.reshape(a.shape[0], a.shape[1], *self.frame_shape)

    def _from_frames(self, a: np.ndarray, like: torch.Tensor | None, dtype: torch.dtype, device: Any) -> torch.Tensor:
        B, T = a.shape[:2]
        t = torch.from_numpy(np.ascontiguousarray(a.reshape(B, T, -1)))
        if self.layout == "mdm":
            shape = tuple(like.shape) if like is not None else (B, *self._mdm_frame_shape(), T)
            t = t.movedim(1, -1).reshape(shape)
        else:
            t = t.reshape(B, T, *self.frame_shape)
        return t.to(device=device, dtype=dtype)

    def _mdm_frame_shape(self) -> tuple[int, ...]:
        raise NotImplementedError

    def _check_tensor(self, x: torch.Tensor) -> None:
        if not isinstance(x, torch.Tensor):
            raise UsageError(f"{type(self).__name__} works on torch tensors, got {type(x).__name__}")
        if not x.is_floating_point():
            raise UsageError(f"{type(self).__name__} needs a floating-point tensor, got {x.dtype}")
        per = self._mdm_frame_shape() if self.layout == "mdm" else self.frame_shape
        got = tuple(x.shape[1:-1]) if self.layout == "mdm" else tuple(x.shape[2:])
        if x.ndim != 2 + len(per) or got != per:
            dims = ", ".join(map(str, per))
            want = f"(B, {dims}, T)" if self.layout == "mdm" else f"(B, T, {dims})"
            raise UsageError(
                f"{type(self).__name__}(layout={self.layout!r}) needs tensors shaped {want}, got {tuple(x.shape)}"
            )

    def shape_of(self, x: torch.Tensor) -> tuple[int, int]:
        """``(B, T)`` of a tensor in this codec's layout."""
        self._check_tensor(x)
        return int(x.shape[0]), int(x.shape[-1] if self.layout == "mdm" else x.shape[1])

    def _out_frames(
        self, motions: Sequence[Motion], like: torch.Tensor | None, lengths: Any, num_frames: int | None
    ) -> tuple[int, int, np.ndarray]:
        B = len(motions)
        if like is not None:
            Bl, T = self.shape_of(like)
            if Bl != B:
                raise ValueError(f"{B} motions for a batch of {Bl} samples")
        else:
            n20 = [_frames_at_20(m) for m in motions]
            T = int(num_frames) if num_frames is not None else max(n20)
            if lengths is None:
                lengths = [min(T, n) for n in n20]
        return B, T, resolve_lengths(lengths, B, T)


class HumanML3DCodec(_Codec):
    """Normalised HumanML3D 263 features <-> position-only motions (module docstring).

    Args:
        mean, std: ``(263,)`` normalisation statistics (arrays, tensors or ``.npy`` paths);
            ``x = (features - mean) / std``. Both ``None``: the tensors hold raw features.
        layout: ``"mdm"`` for ``(B, 263, 1, T)``, ``"frames"`` for ``(B, T, 263)``.
    """

    frame_shape = (NUM_FEATURES,)

    def __init__(self, mean: Any = None, std: Any = None, layout: str = "mdm"):
        self.layout = _check_layout(layout)
        if isinstance(mean, (str, Path)) or isinstance(std, (str, Path)):
            norm = load_normalisation(mean, std)
            assert norm is not None
            mean, std = norm
        if (mean is None) != (std is None):
            raise UsageError("normalised HumanML3D features need both mean and std (or neither)")
        if mean is None:
            self.mean, self.std = np.zeros(NUM_FEATURES), np.ones(NUM_FEATURES)
        else:
            self.mean = _stat(mean, "mean")
            self.std = _stat(std, "std")
            if np.any(self.std <= 0):
                raise UsageError(f"std must be positive, found {self.std.min():g} at index {int(np.argmin(self.std))}")

    def _mdm_frame_shape(self) -> tuple[int, ...]:
        return (NUM_FEATURES, 1)

    def features(self, x: torch.Tensor) -> np.ndarray:
        """De-normalised features ``(B, T, 263)`` float64 of the tensor ``x``."""
        self._check_tensor(x)
        return self._to_frames(x) * self.std + self.mean

    def decode(self, x: torch.Tensor, lengths: Any = None) -> list[Motion]:
        """``B`` motions (Z-up, 20 fps), sample ``b`` trimmed to ``lengths[b]`` frames.

        ``meta`` carries ``format="hml263"``, the sample's de-normalised ``features (L, 263)``
        (so physproj's hml263 writer stores them unchanged while the positions are unchanged),
        ``batch_index``, ``length`` and ``padded_frames``.
        """
        B, T = self.shape_of(x)
        L = resolve_lengths(lengths, B, T)
        f = self.features(x)
        out = []
        for b in range(B):
            fb = f[b, : L[b]]
            z = to_z_up(decode_263(fb), "y")
            if not np.all(np.isfinite(z)):
                raise ValueError(f"sample {b} decodes to non-finite joint positions")
            meta = {
                "format": "hml263",
                "normalised": False,
                "dtype": _np_dtype_name(x.dtype),
                "features": fb,
                "batch_index": b,
                "length": int(L[b]),
                "padded_frames": T,
            }
            out.append(Motion.from_positions(hml22_skeleton(z), HML_FPS, z, meta=meta))
        return out

    def encode(
        self,
        motions: Sequence[Motion],
        like: torch.Tensor | None = None,
        lengths: Any = None,
        *,
        num_frames: int | None = None,
        dtype: torch.dtype = torch.float32,
        device: Any = "cpu",
    ) -> torch.Tensor:
        """Normalised features of ``motions``, a tensor in this codec's layout.

        With ``like`` (the tensor the motions were decoded from): ``like`` updated by what changed
        in each motion's positions (module docstring), on ``like``'s device and dtype; frames at
        and past ``lengths[b]`` are ``like``'s. Without: HumanML3D's full feature extraction
        (:func:`~physproj.io.hml263.encode_263`) of each motion (resampled to 20 fps), padded with
        zeros (the normalised mean) to ``num_frames`` (default: the longest), ``dtype``/``device``.
        """
        motions = list(motions)
        if not motions:
            raise UsageError("no motions to encode")
        B, T, L = self._out_frames(motions, like, lengths, num_frames)
        if like is None:
            out = np.zeros((B, T, NUM_FEATURES))
            for b, m in enumerate(motions):
                p = _positions_y_up(m, int(L[b]), b, trim=True)
                out[b, : L[b]] = (encode_263(p) - self.mean) / self.std
            return self._from_frames(out, None, dtype, device)
        x = self._to_frames(like)  # normalised, float64
        feats = x * self.std + self.mean
        delta = np.zeros_like(x)
        for b, m in enumerate(motions):
            n = int(L[b])
            new = _positions_y_up(m, n, b)
            fb = feats[b, :n]
            old = decode_263(fb)
            if np.array_equal(new, old):  # nothing moved: keep the sample bit for bit
                continue
            half = np.concatenate([[0.0], np.cumsum(fb[:-1, _ROT_VEL])])  # the decoder's heading
            d = _headed_channels(new, half) - _headed_channels(old, half)
            d[:, _FREE] = encode_263(new)[:, _FREE] - encode_263(old)[:, _FREE]
            delta[b, :n] = d / self.std
        if not np.any(delta):
            return like.clone()
        # Add the change in float64 and round once, so untouched channels stay exactly as they were.
        return self._from_frames(x + delta, like, like.dtype, like.device)


def _headed_channels(p: np.ndarray, half: np.ndarray) -> np.ndarray:
    """``(T, 263)`` with channels ``[1:67]`` and ``[193:259]`` of positions ``p (T, 22, 3)`` (Y-up)
    measured in the heading given by the decoder's half-angles ``half (T,)``; other channels 0.

    HumanML3D's definitions (see :mod:`physproj.io.hml263`): ``[1:3]`` the root's XZ step
    ``t -> t+1`` in the heading frame of ``t+1``, ``[3]`` root height, ``[4:67]`` joints 1..21
    relative to the root's XZ in the heading frame of ``t``, ``[193:259]`` all joints' steps
    ``t -> t+1`` in the heading frame of ``t``; the step after the last frame is extrapolated at
    constant velocity (the decoder never reads it).
    """
    T = p.shape[0]
    nxt = 2.0 * p[-1] - p[-2] if T >= 2 else p[-1]
    ext = np.concatenate([p, nxt[None]], axis=0)
    fwd = 2.0 * half  # world -> heading frame (the decoder rotates by -2 * half)
    fwd_next = np.concatenate([fwd[1:], fwd[-1:]])
    out = np.zeros((T, NUM_FEATURES))
    step = ext[1:, 0] - ext[:-1, 0]
    out[:, 1:3] = _yaw_rotate(step[:, None], fwd_next)[:, 0][:, [0, 2]]
    out[:, 3] = p[:, 0, 1]
    local = p[:, 1:].copy()
    local[..., 0] -= p[:, :1, 0]
    local[..., 2] -= p[:, :1, 2]
    out[:, 4:67] = _yaw_rotate(local, fwd).reshape(T, -1)
    out[:, 193:259] = _yaw_rotate(ext[1:] - ext[:-1], fwd).reshape(T, -1)
    return out


def _yaw_rotate(v: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Y-up vectors ``v (T, ..., 3)`` rotated about +Y by ``angle (T,)`` (the decoder's convention:
    ``x' = c x + s z``, ``z' = -s x + c z``)."""
    c = np.cos(angle).reshape(-1, *([1] * (v.ndim - 2)))
    s = np.sin(angle).reshape(-1, *([1] * (v.ndim - 2)))
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    return np.stack([c * x + s * z, y, -s * x + c * z], axis=-1)


def _stat(a: Any, name: str) -> np.ndarray:
    v = a.detach().cpu().numpy() if isinstance(a, torch.Tensor) else np.asarray(a)
    v = v.astype(np.float64).reshape(-1)
    if v.shape != (NUM_FEATURES,):
        raise UsageError(f"{name} must have {NUM_FEATURES} values, got {v.shape[0]}")
    if not np.all(np.isfinite(v)):
        raise UsageError(f"{name} holds non-finite values")
    return v


class JointPositionCodec(_Codec):
    """HumanML3D joint positions (metres, Y-up, 22 joints) <-> position-only motions.

    Args:
        layout: ``"frames"`` for ``(B, T, 22, 3)``, ``"mdm"`` for MDM's ``(B, 22, 3, T)``.
    """

    frame_shape = (HML_NUM_JOINTS, 3)

    def __init__(self, layout: str = "frames"):
        self.layout = _check_layout(layout)

    def _mdm_frame_shape(self) -> tuple[int, ...]:
        return (HML_NUM_JOINTS, 3)

    def decode(self, x: torch.Tensor, lengths: Any = None) -> list[Motion]:
        """``B`` motions (Z-up, 20 fps), sample ``b`` trimmed to ``lengths[b]`` frames."""
        B, T = self.shape_of(x)
        L = resolve_lengths(lengths, B, T)
        a = self._to_frames(x)
        if not np.all(np.isfinite(a)):
            raise ValueError("joint positions hold non-finite values")
        out = []
        for b in range(B):
            z = to_z_up(a[b, : L[b]], "y")
            meta = {
                "format": "hml-joints",
                "up": "y",
                "dtype": _np_dtype_name(x.dtype),
                "batch_index": b,
                "length": int(L[b]),
                "padded_frames": T,
            }
            out.append(Motion.from_positions(hml22_skeleton(z), HML_FPS, z, meta=meta))
        return out

    def encode(
        self,
        motions: Sequence[Motion],
        like: torch.Tensor | None = None,
        lengths: Any = None,
        *,
        num_frames: int | None = None,
        dtype: torch.dtype = torch.float32,
        device: Any = "cpu",
    ) -> torch.Tensor:
        """Y-up positions of ``motions`` (resampled to 20 fps) in this codec's layout.

        With ``like``: its shape, device and dtype, frames at and past ``lengths[b]`` copied from
        it. Without: zero-padded to ``num_frames`` (default: the longest), ``dtype``/``device``.
        """
        motions = list(motions)
        if not motions:
            raise UsageError("no motions to encode")
        B, T, L = self._out_frames(motions, like, lengths, num_frames)
        out = self._to_frames(like) if like is not None else np.zeros((B, T, HML_NUM_JOINTS, 3))
        for b, m in enumerate(motions):
            out[b, : L[b]] = _positions_y_up(m, int(L[b]), b, trim=like is None)
        if like is not None:
            return self._from_frames(out, like, like.dtype, like.device)
        return self._from_frames(out, None, dtype, device)


class MotionTensorProjector:
    """``projector(x0, t) -> x0`` for the samplers, from a projector of motion lists.

    Each call decodes the whole batch with ``codec``, calls ``motion_projector`` once with all
    ``B`` motions, and encodes the result back (``codec.encode(projected, like=x0)``: frames past a
    sample's length are untouched).

    Args:
        codec: a :class:`HumanML3DCodec` or :class:`JointPositionCodec` (or anything with
            ``decode(x, lengths)`` / ``encode(motions, like=, lengths=)``).
        motion_projector: ``motions -> motions`` (same count and order; each with the same frames
            at 20 fps and 22 joints), e.g. :func:`project_each`.
        lengths: per-sample valid frames (see :func:`resolve_lengths`); ``None``: all frames.

    Attributes:
        calls: the ``t`` of every call, in order (a timestep value, or the step index when called
            by :class:`~physproj.diffusion.ProjectingDenoisedFn`).
        deviation_mm: per call, the mean over the batch of the MPJPE (mm) between the decoded and
            the projected positions.
    """

    def __init__(self, codec: Any, motion_projector: MotionProjector, lengths: Any = None):
        self.codec = codec
        self.motion_projector = motion_projector
        self.lengths = lengths
        self.calls: list[int] = []
        self.deviation_mm: list[float] = []

    def reset(self) -> None:
        self.calls = []
        self.deviation_mm = []

    def __call__(self, x0: torch.Tensor, t: Any) -> torch.Tensor:
        with torch.no_grad():
            motions = self.codec.decode(x0, self.lengths)
            projected = list(self.motion_projector(list(motions)))
            if len(projected) != len(motions):
                raise ValueError(f"motion projector returned {len(projected)} motions for {len(motions)}")
            out = self.codec.encode(projected, like=x0, lengths=self.lengths)
        self.calls.append(int(t.item() if hasattr(t, "item") else t))
        self.deviation_mm.append(_mean_mpjpe_mm(motions, projected))
        return out


def _mean_mpjpe_mm(a: Sequence[Motion], b: Sequence[Motion]) -> float:
    errs = []
    for m, p in zip(a, b):
        q = p.positions if abs(p.fps - m.fps) < 1e-6 else resample_positions(p.positions, p.fps, m.fps)
        n = min(len(q), m.num_frames)
        errs.append(float(np.linalg.norm(q[:n] - m.positions[:n], axis=-1).mean()) * 1000.0)
    return float(np.mean(errs)) if errs else 0.0


def project_each(**project_kwargs: Any) -> MotionProjector:
    """A motion projector that runs :func:`physproj.project` on each motion (``project_kwargs``:
    ``method=``, ``seed=``, ...) and returns the projected motions (``ProjectionResult.motion``).

    Made for a sampler's generated motion: for the QP methods (``auto``, ``qp``, ``qp+mpc``; on
    ``backend="warp"`` ``auto``, ``qp``) without ``gains=`` / ``qp_options=`` it passes
    :meth:`physproj.trackers.QPGains.generated` (27 of 64 diffusion samples tracked against 9 with
    the mocap defaults, ``examples/diffusion_physdiff.py``).

    Its grounding is :data:`physproj.projection.GENERATED_GROUND` (the root foot lock) unless
    ``ground=`` is given: 25 of those 64 samples tracked with it, 8 with the leg lock.

    A projection that fails returns the frames tracked before the failure (the sampler's tensor
    keeps its own frames past them). ``max_resets=N`` is a reset-on-fall fail-safe instead: the humanoid
    is put back on the clip and goes on, so every frame is projected, physical only between the
    resets (:func:`physproj.project`)."""
    from ..projection import GENERATED_GROUND, generated_gain_options

    kwargs = dict(project_kwargs)
    kwargs.setdefault("ground", GENERATED_GROUND)
    backend = kwargs.get("backend", "mujoco")
    qp_methods = ("auto", "qp") if backend == "warp" else ("auto", "qp", "qp+mpc")
    if kwargs.get("method", "auto") in qp_methods and "gains" not in kwargs and "qp_options" not in kwargs:
        kwargs.update(generated_gain_options(backend))

    def projector(motions: list[Motion]) -> list[Motion]:
        import physproj

        project = getattr(physproj, "project", None)
        if project is None:
            raise UsageError("physproj.project is not available in this installation")
        return [project(m, **kwargs).motion for m in motions]

    return projector
