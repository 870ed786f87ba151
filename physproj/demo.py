"""``physproj demo``: the main job on the embedded procedural clip (no downloaded data).

Generates a walk with known ground truth and artifacts of the kind diffusion models produce (foot
skating, floating, jitter), writes it, projects it with the default method, and writes the
projected clip, the report and a visual diff into one folder.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from .errors import OutputError, UsageError

__all__ = ["run_demo", "DEMO_SMOOTH_HZ"]

#: Low-pass cut-off (Hz) the demo applies to its jittery input (``project(smooth_hz=...)``).
DEMO_SMOOTH_HZ = 6.0


def run_demo(folder: Path, *, seed: int = 0, kind: str = "walk", duration: float = 4.0) -> int:
    from .io import save
    from .io.atomic import write_atomic
    from .metrics import compute_metrics
    from .paths import resolve_output
    from .procedural import Artifacts, generate
    from .projection import project

    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise UsageError(f"the seed must be a non-negative integer, got {seed!r}")
    art = Artifacts(skate=0.3, float=0.04, jitter=0.004)
    clip = generate(kind, duration=duration, fps=30.0, artifacts=art, seed=seed)  # refuses an unknown kind
    target = resolve_output(folder)  # created only after the clip exists
    if target.is_file:
        raise OutputError(f"{folder}: the demo writes a folder; give a folder name")
    out = target.path
    written = save([clip.motion], out / "input.npz", "npz")
    written += save([clip.clean], out / "ground_truth.npz", "npz")
    # the input carries 4 mm of per-frame jitter (``art``), so it is low-passed before tracking,
    # as a user would with ``physproj clean --smooth 6`` (a 4 s procedural walk with the demo's
    # artifacts tracked to the end for seeds 0-3 with it, seed 0 fell at 3 s without)
    res = project(clip.motion, seed=seed, smooth_hz=DEMO_SMOOTH_HZ)
    written += save([res.motion], out / "output.npz", "npz")
    try:
        written += save([res.motion.replace(qpos=None, qpos_fps=None, mjcf=None)], out / "output.bvh", "bvh")
    except Exception:  # a position-only clip has no BVH form; the npz holds everything
        pass
    gt = compute_metrics(clip.clean, ref=None)
    rec = {"input": str(out / "input.npz"), "output": str(out / "output.npz"), "index": 0}
    rec.update(res.report())
    rec["ground_truth_joint_metrics"] = gt
    from .metrics import mpjpe

    n = res.motion.num_frames
    rec["deviation_from_ground_truth_mm"] = float(mpjpe(res.motion.positions, clip.clean.positions[:n]))
    rec["input_deviation_from_ground_truth_mm"] = float(mpjpe(clip.motion.positions[:n], clip.clean.positions[:n]))
    written += write_atomic({out / "report.json": (json.dumps({"clips": [rec]}, indent=2) + "\n").encode()})
    try:
        from .plots import diff

        written += diff(clip.motion, res.motion, out / "diff.png")
        written += diff(clip.motion, res.motion, out / "diff.html")
    except ImportError:  # pragma: no cover
        pass
    b, a = res.before, res.after
    lines = [
        f"physproj demo: procedural {kind} ({clip.motion.num_frames} frames at {clip.motion.fps:g} fps) with artifacts skate={art.skate} m/s float={art.float} m jitter={art.jitter} m",
        f"  input low-passed at {DEMO_SMOOTH_HZ:g} Hz before tracking (its jitter; physproj clean --smooth {DEMO_SMOOTH_HZ:g})",
        f"  method: {res.method}  success: {res.success}  frames tracked: {res.frames_tracked}/{res.frames}  wall: {res.wall_s:.2f} s",
        f"  residual root force (max): {res.residual_force_max:.3g} N   deviation from input: {res.deviation_mm:.1f} mm",
        f"  from the clean walk the artifacts were added to: input {rec['input_deviation_from_ground_truth_mm']:.1f} mm, "
        f"output {rec['deviation_from_ground_truth_mm']:.1f} mm (MPJPE; the skate artifact moves the whole path "
        f"{art.skate:g} m/s, which the feet's footprints then follow)",
        "  metric                 before      after",
    ]
    for k in ("penetrate", "float", "skate", "phys_err", "skate_ratio", "geo_penetrate", "geo_float", "geo_skate", "unexplained_force", "unexplained_force_p95"):
        if k in b or k in a:
            lines.append(f"  {k:<20} {b.get(k, float('nan')):>9.4f} {a.get(k, float('nan')):>10.4f}")
    lines.append(f"  outputs in {out}/")
    print("\n".join(lines))
    for w in written:
        print(f"  wrote {w}", file=sys.stderr)
    return 0 if res.success else 3
