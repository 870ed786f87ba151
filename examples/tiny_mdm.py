"""A small motion diffusion model and a motion encoder for the PhysDiff example (CPU-sized).

* :func:`load_clips` -- the shared data as HumanML3D joint positions (20 fps, Y-up, facing +Z at
  frame 0, root at the origin, floor at y = 0): the rhythmic MDM outputs decoded, BVH clips mapped
  onto the 22 joints (:mod:`hml22_mapping`) and resampled; clips every 5th of each source held out.
* :class:`Denoiser` -- a transformer over (T, 263) normalised features, 4 frames per token, with a
  timestep token (MDM's design, smaller); predicts x0 ("sample" prediction, as MDM).
* :class:`MotionEncoder` -- a 1-D conv autoencoder's encoder; its embedding gives the FID and the
  diversity.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from hml22_mapping import to_hml22

import physproj.io as pio
from physproj.io.hml263 import NUM_FEATURES, decode_263, encode_263
from physproj.io.hml_joints import resample_positions
from physproj.skeletons import HML_FPS, HML_JOINT_NAMES
from physproj.units import from_z_up

__all__ = [
    "Clip",
    "load_clips",
    "mirror",
    "canonicalise",
    "feature_stats",
    "Denoiser",
    "MotionEncoder",
    "MotionAutoencoder",
]

#: HumanML3D's feature groups (one std per group, as HumanML3D's statistics pool them).
GROUPS = (slice(0, 1), slice(1, 3), slice(3, 4), slice(4, 67), slice(67, 193), slice(193, 259), slice(259, 263))
_MIRROR = [HML_JOINT_NAMES.index(n.replace("left_", "right_") if n.startswith("left_") else n.replace("right_", "left_")) for n in HML_JOINT_NAMES]


@dataclass(frozen=True)
class Clip:
    name: str
    source: str
    positions: np.ndarray  # (T, 22, 3) Y-up metres, 20 fps
    held_out: bool


def canonicalise(p: np.ndarray) -> np.ndarray:
    """HumanML3D's process_file placement: floor (lowest joint of the clip) at y = 0, root XZ at the
    origin at frame 0, turned about +Y so frame 0 faces +Z (HumanML3D x is the body's left)."""
    p = np.array(p, dtype=float)
    p[..., 1] -= p[..., 1].min()
    p[..., [0, 2]] -= p[0, 0, [0, 2]]
    across = (p[0, 2] - p[0, 1]) + (p[0, 17] - p[0, 16])  # right minus left: -x when facing +Z
    fx, fz = across[2], -across[0]  # (0, 1, 0) x across
    a = -math.atan2(fx, fz)
    c, s = math.cos(a), math.sin(a)
    x, z = p[..., 0].copy(), p[..., 2].copy()
    p[..., 0], p[..., 2] = c * x + s * z, -s * x + c * z
    return p


def mirror(p: np.ndarray) -> np.ndarray:
    """Left-right mirror image (HumanML3D's augmentation): swap sides, negate x."""
    q = np.array(p[:, _MIRROR], dtype=float)
    q[..., 0] *= -1.0
    return q


def load_clips(data: Path, min_frames: int, *, sources: tuple[str, ...]) -> tuple[list[Clip], dict[str, str]]:
    """Every usable clip of the shared data's ``sources`` (at least ``min_frames`` frames at 20 fps;
    names as ``diffusion_physdiff.SOURCES``).

    Returns the clips and, per source, a note of what was used or skipped (or left out).
    """
    clips: list[Clip] = []
    notes: dict[str, str] = {}

    def add(source: str, files: list[Path], to_pos) -> None:
        if source not in sources:
            notes[source] = "not used (--sources)"
            return
        used = skipped = 0
        for i, f in enumerate(sorted(files)):
            p = to_pos(f)
            if p is None or len(p) < min_frames:
                skipped += 1
                continue
            clips.append(Clip(f.stem, source, canonicalise(p), held_out=(i % 5 == 4)))
            used += 1
        notes[source] = f"{used} clips used, {skipped} skipped (unmapped skeleton or < {min_frames} frames)"

    def rhythmic(f: Path):
        return decode_263(np.load(f).astype(np.float64))

    def bvh(f: Path):
        m = pio.load(f)[0]
        z = to_hml22(m)
        return None if z is None else from_z_up(resample_positions(z, m.fps, HML_FPS), "y")

    add("mdm-rhythmic", list((data / "mdm" / "rhythmic").glob("*.npy")), rhythmic)
    add("bvh-bandai", list((data / "bvh" / "bandai").glob("*.bvh")), bvh)
    add("bvh-cmu", list((data / "bvh" / "cmu").glob("*.bvh")), bvh)
    notes["deepmimic"] = "not used: the humanoid3d skeleton has no toe or collar joints to map onto the 22 joints"
    return clips, notes


def clip_features(clips: list[Clip]) -> list[np.ndarray]:
    """HumanML3D features of every clip and of its mirror image: ``2 * len(clips)`` (T, 263) arrays."""
    out = []
    for c in clips:
        out.append(encode_263(c.positions))
        out.append(encode_263(canonicalise(mirror(c.positions))))
    return out


def window_features(clips: list[Clip], window: int, stride: int) -> np.ndarray:
    """``(N, window, 263)``: features extracted from each window's own positions (clip and mirror)."""
    out = []
    for c in clips:
        for p in (c.positions, mirror(c.positions)):
            for s in range(0, len(p) - window + 1, stride):
                out.append(encode_263(canonicalise(p[s : s + window])))
    return np.stack(out)


def window_positions(clips: list[Clip], window: int, stride: int) -> list[np.ndarray]:
    return [c.positions[s : s + window] for c in clips for s in range(0, len(c.positions) - window + 1, stride)]


def feature_stats(feats: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Per-channel mean and per-group std (HumanML3D's pooling), floored at 1e-3 of the group."""
    allf = np.concatenate(feats, axis=0)
    mean = allf.mean(axis=0)
    std = np.empty(NUM_FEATURES)
    for g in GROUPS:
        std[g] = max(float(allf[:, g].std(axis=0).mean()), 1e-3)
    return mean, std


# --------------------------------------------------------------------------------------- models
def timestep_embedding(t: torch.Tensor, dim: int) -> torch.Tensor:
    half = dim // 2
    freqs = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float32, device=t.device) / half)
    a = t.float()[:, None] * freqs[None]
    return torch.cat([torch.cos(a), torch.sin(a)], dim=-1)


class Denoiser(nn.Module):
    """x0 prediction from ``(x_t (B, T, 263), t)``; ``T`` a multiple of ``patch``, at most ``window``."""

    def __init__(self, window: int = 64, patch: int = 4, d: int = 192, layers: int = 4, heads: int = 4, ff: int = 768, dropout: float = 0.1):
        super().__init__()
        self.patch, self.d = patch, d
        self.inp = nn.Linear(NUM_FEATURES * patch, d)
        self.pos = nn.Parameter(torch.zeros(1, window // patch + 1, d))
        nn.init.normal_(self.pos, std=0.02)
        self.temb = nn.Sequential(nn.Linear(d, d), nn.SiLU(), nn.Linear(d, d))
        layer = nn.TransformerEncoderLayer(d, heads, ff, dropout, batch_first=True, norm_first=True, activation="gelu")
        self.body = nn.TransformerEncoder(layer, layers, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(d)
        self.out = nn.Linear(d, NUM_FEATURES * patch)
        # a per-channel temporal filter over the unpatched output: smooths the patch seams
        self.smooth = nn.Conv1d(NUM_FEATURES, NUM_FEATURES, 5, padding=2, groups=NUM_FEATURES)
        nn.init.zeros_(self.smooth.weight)
        nn.init.zeros_(self.smooth.bias)

    def forward(self, x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        B, T, C = x.shape
        n = T // self.patch
        tok = self.inp(x.reshape(B, n, C * self.patch))
        tt = t.reshape(-1).to(x.device)
        if tt.numel() == 1:
            tt = tt.expand(B)
        temb = self.temb(timestep_embedding(tt, self.d))[:, None]
        h = torch.cat([temb, tok], dim=1) + self.pos[:, : n + 1]
        h = self.norm(self.body(h))[:, 1:]
        y = self.out(h).reshape(B, T, C)
        return y + self.smooth(y.transpose(1, 2)).transpose(1, 2)


class MotionEncoder(nn.Module):
    """``(B, T, 263)`` normalised features -> ``(B, dim)`` embedding."""

    def __init__(self, dim: int = 32, width: int = 128):
        super().__init__()
        self.net = nn.Sequential(
            nn.Conv1d(NUM_FEATURES, width, 5, stride=2, padding=2), nn.GELU(),
            nn.Conv1d(width, width, 5, stride=2, padding=2), nn.GELU(),
            nn.Conv1d(width, width, 5, stride=2, padding=2), nn.GELU(),
        )
        self.head = nn.Linear(2 * width, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.net(x.transpose(1, 2))  # (B, width, T/8)
        return self.head(torch.cat([h.mean(-1), h.amax(-1)], dim=-1))


class MotionAutoencoder(nn.Module):
    """The encoder trained by reconstructing the window from its embedding."""

    def __init__(self, window: int = 64, dim: int = 32, width: int = 128):
        super().__init__()
        self.window, self.width = window, width
        self.encoder = MotionEncoder(dim, width)
        self.expand = nn.Linear(dim, width * (window // 8))
        self.dec = nn.Sequential(
            nn.ConvTranspose1d(width, width, 4, stride=2, padding=1), nn.GELU(),
            nn.ConvTranspose1d(width, width, 4, stride=2, padding=1), nn.GELU(),
            nn.ConvTranspose1d(width, NUM_FEATURES, 4, stride=2, padding=1),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        z = self.encoder(x)
        h = self.expand(z).reshape(-1, self.width, self.window // 8)
        return self.dec(h).transpose(1, 2)

    def loss(self, x: torch.Tensor) -> torch.Tensor:
        return F.mse_loss(self(x), x)
