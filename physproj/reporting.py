"""``physproj metrics``: per-clip and pooled metrics of motion files, as JSON-ready dicts."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from .errors import InputError
from .io import ReadOptions, load
from .metrics import compute_metrics, foot_joints, pooled_joint_metrics
from .motion import Motion

__all__ = ["clip_metrics", "metrics_report", "pool_metrics", "physics_trajectory"]

_JOINT_KEYS = ("penetrate", "float", "skate", "phys_err", "skate_ratio")


def physics_trajectory(motion: Motion) -> tuple[Any, np.ndarray, float]:
    """``(humanoid-or-model, qpos, fps)`` on which geometry and feasibility metrics run.

    A simulated motion (``qpos`` and ``mjcf`` present) is scored on its own trajectory and model.
    Anything else is retargeted onto the humanoid built for its skeleton (rotation data directly,
    position-only data through IK): the score is then of the kinematic input as the humanoid
    would perform it.
    """
    if motion.qpos is not None and motion.mjcf:
        model = mujoco.MjModel.from_xml_string(motion.mjcf)
        return model, motion.qpos, float(motion.qpos_fps or motion.fps)
    from .projection import retarget_to_humanoid

    hum, _, qpos = retarget_to_humanoid(motion)
    return hum, qpos, motion.fps


def clip_metrics(motion: Motion, *, physics: bool = True, ref: Motion | None = None) -> dict[str, float]:
    if not physics:
        return compute_metrics(motion, ref=ref)
    hum, qpos, fps = physics_trajectory(motion)
    scored = motion.replace(qpos=qpos, qpos_fps=fps)
    return compute_metrics(scored, humanoid=hum, qpos=qpos, ref=ref)


def pool_metrics(motions: Sequence[Motion], per_clip: Sequence[dict[str, float]]) -> dict[str, float]:
    """CLoSD pooling for the joint metrics (frames pooled over clips); frame-weighted means for the rest."""
    pooled: dict[str, float] = {}
    by_skeleton: dict[tuple, list[Motion]] = {}
    for m in motions:
        by_skeleton.setdefault((m.skeleton.num_joints, m.fps), []).append(m)
    if len(by_skeleton) == 1:
        ms = next(iter(by_skeleton.values()))
        pooled.update(pooled_joint_metrics([m.positions for m in ms], ms[0].fps, foot_joints(ms[0].skeleton, ms[0].positions)))
    w = np.array([m.num_frames for m in motions], float)
    keys = [k for k in per_clip[0] if k not in pooled]
    for k in keys:
        vals = np.array([c.get(k, np.nan) for c in per_clip], float)
        ok = np.isfinite(vals)
        pooled[k] = float(np.sum(vals[ok] * w[ok]) / np.sum(w[ok])) if ok.any() else float("nan")
    return pooled


def metrics_report(
    files: Sequence[Path], options: ReadOptions, *, ref: list[Motion] | None = None, fmt: str | None = None, physics: bool = True
) -> dict[str, Any]:
    """``{"clips": [{"path", "index", "frames", "fps", "metrics"}], "pooled": {...}}`` in input order."""
    clips: list[dict[str, Any]] = []
    motions: list[Motion] = []
    per: list[dict[str, float]] = []
    loaded = [(Path(f), load(f, fmt, options)) for f in files]  # every file is validated before any work
    for path, ms in loaded:
        for i, m in enumerate(ms):
            r = None
            if ref is not None:
                r = ref[min(i, len(ref) - 1)]
            if r is not None and r.skeleton.num_joints != m.skeleton.num_joints:
                raise InputError(path, f"--ref has {r.skeleton.num_joints} joints but this clip {m.skeleton.num_joints}: deviation (MPJPE) needs the same skeleton")
            met = clip_metrics(m, physics=physics, ref=r)
            idx = int(m.meta.get("index", i)) if isinstance(m.meta.get("index", i), (int, np.integer)) else i
            clips.append({"path": str(path), "index": idx, "frames": m.num_frames, "fps": m.fps, "metrics": _clean(met)})
            motions.append(m)
            per.append(met)
    return {"clips": clips, "pooled": _clean(pool_metrics(motions, per))}


def _clean(d: dict[str, float]) -> dict[str, float | None]:
    return {k: (None if not np.isfinite(v) else round(float(v), 6)) for k, v in d.items()}


def format_report_table(report: dict[str, Any]) -> str:
    from .metrics import format_table

    rows = {f"{Path(c['path']).name}[{c['index']}]": {k: (np.nan if v is None else v) for k, v in c["metrics"].items()} for c in report["clips"]}
    if len(report["clips"]) > 1:
        rows["pooled"] = {k: (np.nan if v is None else v) for k, v in report["pooled"].items()}
    return format_table(rows)
