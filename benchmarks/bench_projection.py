"""Projection benchmark on ../shared/data: success, deviation, metrics before/after, speed.

    python benchmarks/bench_projection.py --per-set 3 --out benchmarks/results/projection.md

Per set of clips: success rate (no fall, tracked to the end), mean deviation (MPJPE to the input),
joint- and geometry-based metrics and the unexplained force before -> after, wall time per
clip-second, and the ratio to a bare MuJoCo simulation of the same humanoid for the same
simulated time (zero controls, measured in the same run).
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import sys
import time
from pathlib import Path

import mujoco
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"

SETS = {
    "bandai-walk": "bvh/bandai/dataset-*_walk_*normal*.bvh",
    "bandai-run": "bvh/bandai/dataset-*_run_*normal*.bvh",
    "bandai-dash": "bvh/bandai/dataset-*_dash_*normal*.bvh",
    "bandai-turn": "bvh/bandai/dataset-*walk-turn*normal*.bvh",
    "bandai-kick": "bvh/bandai/dataset-*_kick_*.bvh",
    "bandai-dance": "bvh/bandai/dataset-*dance*.bvh",
    "cmu": "bvh/cmu/*.bvh",
    "deepmimic-locomotion": "deepmimic/humanoid3d_[wjr]*.txt",
    "deepmimic-acrobatics": "deepmimic/humanoid3d_[bcgrs]*.txt",
    "mdm": "mdm/results/*.npy",
    "mdm-rhythmic": "mdm/rhythmic_joints/beataware*.npy",
}


def bare_sim_seconds(model: mujoco.MjModel, qpos0: np.ndarray, steps: int) -> float:
    d = mujoco.MjData(model)
    d.qpos[:] = qpos0
    t0 = time.perf_counter()
    for _ in range(steps):
        mujoco.mj_step(model, d)
    return time.perf_counter() - t0


def clean_presets(path: Path, method: str) -> dict:
    """The project() options `physproj clean` adds for this file's format (its --gains / --foot-lock auto)."""
    from physproj.clean import CleanOptions, projection_options
    from physproj.io import detect_format

    return projection_options(CleanOptions(method=method), detect_format(path))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--per-set", type=int, default=3, help="clips per set (first N, sorted)")
    ap.add_argument("--max-seconds", type=float, default=10.0, help="trim clips to this length")
    ap.add_argument("--sets", nargs="*", default=list(SETS))
    ap.add_argument("--method", default="auto")
    ap.add_argument("--out", default=None)
    ap.add_argument("--gains", nargs="*", default=[], metavar="NAME=VALUE", help="QPGains fields for the QP tracker (e.g. a same-run baseline of a gain)")
    ap.add_argument("--as-clean", action="store_true",
                    help="each file with the presets `physproj clean` picks for its format (--gains auto, --foot-lock auto: "
                    "generated gains and the root foot lock for MDM results.npy) instead of project()'s defaults")
    a = ap.parse_args()
    if not DATA.is_dir():
        print(f"{DATA} not found: shared data absent; nothing to benchmark")
        return 0
    from physproj.io import load
    from physproj.metrics import contact_feasibility
    from physproj.projection import project
    from physproj.trackers.qp import QPGains

    if a.gains and a.as_clean:
        ap.error("--gains and --as-clean both set the QP gains; give one")
    gains = {k: float(v) for k, v in (g.split("=", 1) for g in a.gains)}
    opts = {"gains": QPGains(**gains)} if gains else {}

    rows = []
    detail = []
    for name in a.sets:
        files = sorted(DATA.glob(SETS[name]))[: a.per_set]
        recs = []
        for f in files:
            for m in load(f)[:1]:
                n = min(m.num_frames, int(a.max_seconds * m.fps))
                m = m.slice(0, n) if n < m.num_frames else m
                r = project(m, method=a.method, **opts, **(clean_presets(f, a.method) if a.as_clean else {}))
                model = mujoco.MjModel.from_xml_string(r.motion.mjcf)
                steps = r.qpos.shape[0]
                bare = bare_sim_seconds(model, r.qpos[0], steps)
                sim_wall = sum(x.wall_s for x in r.attempts)
                # the check as before session 11 (central velocities at the simulator's step too)
                central = contact_feasibility(model, r.qpos, r.qpos_fps, velocity="central") if steps >= 3 else None
                recs.append((f.name, m.duration, r, bare, sim_wall, central))
                detail.append(
                    f"| {name} | {f.name} | {m.duration:.1f} | {r.method} | {'yes' if r.success else 'no: ' + str(r.fail_reason)} | "
                    f"{r.frames_tracked}/{r.frames} | {r.deviation_mm:.0f} | {r.before.get('unexplained_force', np.nan):.3f} -> {r.after.get('unexplained_force', np.nan):.4f} | "
                    f"{r.wall_s / m.duration:.2f} |"
                )
                print(detail[-1], flush=True)
        if not recs:
            continue
        succ = np.mean([x[2].success for x in recs])
        dur = sum(x[1] for x in recs)

        def mean(key: str, when: str) -> float:
            return float(np.nanmean([getattr(x[2], when).get(key, np.nan) for x in recs]))

        wall = sum(x[2].wall_s for x in recs)
        tracked_sim = sum(x[2].qpos.shape[0] for x in recs)
        bare = sum(x[3] for x in recs)
        track_wall = sum(x[4] for x in recs)
        cen = [x[5] for x in recs if x[5] is not None]
        cen_mean = float(np.mean([c.unexplained_force for c in cen])) if cen else float("nan")
        cen_p95 = float(np.mean([c.unexplained_force_p95 for c in cen])) if cen else float("nan")
        rows.append(
            f"| {name} | {len(recs)} | {succ * 100:.0f}% | {np.mean([x[2].deviation_mm for x in recs]):.0f} | "
            f"{mean('penetrate', 'before'):.2f} -> {mean('penetrate', 'after'):.2f} | {mean('skate', 'before'):.2f} -> {mean('skate', 'after'):.2f} | "
            f"{mean('skate_ratio', 'before'):.3f} -> {mean('skate_ratio', 'after'):.3f} | {mean('geo_penetrate', 'before'):.2f} -> {mean('geo_penetrate', 'after'):.2f} | "
            f"{mean('unexplained_force', 'before'):.3f} -> {mean('unexplained_force', 'after'):.4f} | {mean('unexplained_force_p95', 'after'):.4f} | "
            f"{cen_mean:.4f} / {cen_p95:.4f} | "
            f"{mean('unexplained_force_com', 'before'):.3f} -> {mean('unexplained_force_com', 'after'):.4f} | "
            f"{wall / dur:.2f} | {track_wall / max(bare, 1e-9):.1f}x ({tracked_sim} steps) |"
        )
        print(rows[-1], flush=True)
    head = (
        f"# Projection benchmark\n\nDate: {datetime.date.today()}  \nMachine: {platform.processor() or platform.machine()}, "
        f"{os.cpu_count()} cores, Python {platform.python_version()}, mujoco {mujoco.__version__}  \n"
        f"Method: `{a.method}`{f', QPGains {gains}' if gains else ''}{', presets as `physproj clean` (--as-clean)' if a.as_clean else ''}; first {a.per_set} clips per set, trimmed to {a.max_seconds:g} s; one process, one core.\n\n"
        "Columns: success = tracked to the end without a fall; deviation = MPJPE to the input (mm); joint metrics (mm) "
        "and unexplained force (fraction of body weight) before -> after; wall s per clip-second (whole projection: "
        "humanoid, IK, tracking attempts; metrics excluded); tracking time over a bare `mj_step` simulation of the same "
        "humanoid for the same number of steps, measured in the same run; after, central: the after unexplained force "
        "(mean / p95) with central-difference velocities at the simulator's step, the check's scheme before session 11 "
        "(physproj.metrics.feasibility, 'Simulator output at its own step'); F com: the centre of mass's own force balance "
        "(`unexplained_force_com`, free of any velocity scheme, session 17) before -> after.\n\n"
        "| set | clips | success | deviation mm | penetrate | skate | skate_ratio | geo_penetrate | unexplained force | p95 after | after, central | F com | wall s / clip-s | vs bare sim |\n"
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n"
    )
    text = head + "\n".join(rows) + "\n\n## Per clip\n\n| set | clip | s | method | success | frames | dev mm | unexplained force | wall s/clip-s |\n|---|---|---|---|---|---|---|---|---|\n" + "\n".join(detail) + "\n"
    if a.out:
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        Path(a.out).write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
