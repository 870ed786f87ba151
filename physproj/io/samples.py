"""Tiny valid files of every format, built in memory: seeds for fuzzing and bad-input tests.

Every sample is synthetic (made here, no third-party data) and a few hundred bytes to a few
kilobytes, so a fuzzer can mutate it quickly. ``sample_files()[fmt]`` is ``(file name, bytes)``;
:func:`physproj.io.load` reads each back as format ``fmt``.
"""

from __future__ import annotations

import io
import json
from functools import lru_cache

import numpy as np

from ..motion import Motion, Skeleton
from ..rotations import quat_from_euler
from ..skeletons import HML_NUM_JOINTS, hml22_skeleton
from ..units import from_z_up
from .humanoid3d import humanoid3d

__all__ = ["SAMPLE_BVH", "sample_files", "hml_joints_y_up"]

#: Three joints (6-channel root, 3-channel child, an End Site), centimetres, Y-up, 3 frames.
SAMPLE_BVH = """HIERARCHY
ROOT hips
{
  OFFSET 0 90 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Yrotation Xrotation
  JOINT spine
  {
    OFFSET 0 20 0
    CHANNELS 3 Zrotation Xrotation Yrotation
    JOINT head
    {
      OFFSET 0 30 0
      CHANNELS 3 Zrotation Xrotation Yrotation
      End Site
      {
        OFFSET 0 10 0
      }
    }
  }
}
MOTION
Frames: 3
Frame Time: 0.0333333
0 0 0 0 0 0 0 0 0 0 0 0
1 0.5 2 5 -3 10 4 2 -1 0 1 2
2 1 4 10 -6 20 8 4 -2 0 2 4
"""


def hml_joints_y_up(T: int = 6) -> np.ndarray:
    """``(T, 22, 3)`` float32 HumanML3D joints (Y-up, metres): the rest pose walking along +Z."""
    rest = hml22_skeleton().rest_positions()  # Z-up, ankles on the floor
    pos = np.repeat(rest[None], T, axis=0)
    pos[:, :, 1] -= 0.05 * np.arange(T)[:, None]  # Z-up -y is Y-up +z: HumanML3D's forward
    return from_z_up(pos, "y").astype(np.float32)


def _npy(arr: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, arr, allow_pickle=bool(np.asarray(arr).dtype.hasobject))
    return buf.getvalue()


def _deepmimic_text(T: int = 3) -> str:
    char = humanoid3d()
    rows = []
    for t in range(T):
        row = [1.0 / 30.0, 0.02 * t, 0.9, 0.0, 1.0, 0.0, 0.0, 0.0]
        for j in char.joints[1:]:
            row += {"spherical": [1.0, 0.0, 0.0, 0.0], "revolute": [-0.1 * t], "fixed": []}[j.type]
        rows.append(row)
    return json.dumps({"Loop": "wrap", "Frames": rows})


def _npz_bytes() -> bytes:
    from .npz import encode

    skel = Skeleton(("hips", "spine", "head"), [-1, 0, 1], [[0, 0, 0.9], [0, 0, 0.2], [0, 0, 0.3]])
    T = 3
    ang = np.zeros((T, 3, 3))
    ang[:, 1, 0] = np.linspace(0, 20, T)
    q = quat_from_euler("ZYX", ang)
    root = np.stack([np.linspace(0, 0.1, T), np.zeros(T), np.full(T, 0.9)], axis=1)
    m = Motion.from_rotations(skel, 30.0, root, q, meta={"format": "npz-sample"})
    return encode(m)


@lru_cache(maxsize=1)
def _build() -> tuple[tuple[str, str, bytes], ...]:
    from .hml263 import encode_263

    joints = hml_joints_y_up()
    results = np.empty((), dtype=object)
    motion = np.stack([joints, joints[::-1]]).transpose(0, 2, 3, 1)  # (2, 22, 3, T)
    results[()] = {
        "motion": np.ascontiguousarray(motion),
        "text": ["a person walks forward", "a person walks backward"],
        "lengths": np.array([joints.shape[0], joints.shape[0] - 2]),
        "num_samples": 2,
        "num_repetitions": 1,
    }
    assert joints.shape[1] == HML_NUM_JOINTS
    return (
        ("bvh", "sample.bvh", SAMPLE_BVH.encode()),
        ("hml-joints", "sample_joints.npy", _npy(joints)),
        ("hml263", "sample_263.npy", _npy(encode_263(joints).astype(np.float32))),
        ("mdm", "results.npy", _npy(results)),
        ("deepmimic", "sample_walk.txt", _deepmimic_text().encode()),
        ("npz", "sample.npz", _npz_bytes()),
    )


def sample_files() -> dict[str, tuple[str, bytes]]:
    """``{format: (file name, bytes)}``: one small valid file per format."""
    return {fmt: (name, data) for fmt, name, data in _build()}
