"""Trajectory-optimisation benchmark on ../shared/data: cost, feasibility, deviation, tracking.

    OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 python benchmarks/bench_trajopt.py --out benchmarks/results/trajopt.md

Per clip (DeepMimic clips including flips; CMU jump clips, cut around their jumps):

* ``physproj.project(method="trajopt")``: Ipopt iterations, Ipopt wall seconds per clip-second,
  CPU seconds per clip-second of the whole trajopt step (resampling, schedule, NLP build, all
  windows), the Ipopt status, the contact-feasibility check (:mod:`physproj.metrics.feasibility`,
  which differentiates the output qpos itself) of the output at its own rate: unexplained force
  mean and p95, unexplained torque mean (body weights; the input's values for comparison), and
  the deviation (MPJPE to the input, mm);
* ``method="trajopt+track"`` (since session 11 auto's trackers, QP with MPC hand-over, MPC, PD, on the optimised trajectory; before, the QP alone) against ``method="qp"``
  (the QP alone on the grounded input): success and frames tracked.

The optimisation runs once per clip: ``trajopt+track`` reuses ``trajopt``'s solution (the solve
is deterministic; the benchmark memoises :func:`physproj.projection._trajopt`).
"""

from __future__ import annotations

import argparse
import datetime
import hashlib
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"

#: (label, path under DATA, start s, end s or None)
CLIPS = [
    ("dm jump", "deepmimic/humanoid3d_jump.txt", 0.0, None),
    ("dm backflip", "deepmimic/humanoid3d_backflip.txt", 0.0, None),
    ("dm run", "deepmimic/humanoid3d_run.txt", 0.0, None),
    ("dm walk", "deepmimic/humanoid3d_walk.txt", 0.0, None),
    ("cmu 131_03 hop", "bvh/cmu/131_03.bvh", 5.8, 7.8),
    ("cmu 01_01 jumps", "bvh/cmu/01_01.bvh", 1.4, 4.4),
    ("dm kick", "deepmimic/humanoid3d_kick.txt", 0.0, None),
    ("dm spinkick", "deepmimic/humanoid3d_spin.txt", 0.0, 2.5),
    ("dm roll", "deepmimic/humanoid3d_roll.txt", 0.0, None),
    ("dm cartwheel", "deepmimic/humanoid3d_cartwheel.txt", 0.0, None),
]


def deepmimic_rest() -> list[tuple[str, str, float, float | None]]:
    """Every other DeepMimic clip of the shared data, whole (``--deepmimic-rest``): issue #4's target
    names all of them, the list above holds the jumps and flips."""
    listed = {rel for _, rel, _, _ in CLIPS}
    out = []
    for p in sorted((DATA / "deepmimic").glob("*humanoid3d_*.txt")):
        rel = f"deepmimic/{p.name}"
        if rel not in listed:
            out.append(("dm " + p.stem.replace("humanoid3d_", "").replace("sie_", "sie "), rel, 0.0, None))
    return out


def _cpu_name() -> str:
    from _machine import cpu_name

    return cpu_name()


def _commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout.strip()
    except OSError:
        return "?"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--clips", nargs="*", default=None, help="labels to run (default: all)")
    ap.add_argument("--no-track", action="store_true", help="skip trajopt+track and qp")
    ap.add_argument("--deepmimic-rest", action="store_true", help="the shared DeepMimic clips not in the default list instead")
    ap.add_argument("--out", default=None)
    ap.add_argument("--note", default="", help="timing-noise note for the table (other processes on the machine)")
    ap.add_argument("--spacetime", nargs="*", default=[], metavar="NAME=VALUE",
                    help="SpacetimeOptions fields for both trajopt methods, e.g. w_dforce=10")
    a = ap.parse_args()
    if not DATA.is_dir():
        print(f"{DATA} not found: shared data absent; nothing to benchmark")
        return 0
    import physproj.projection as P
    from physproj.io import load

    memo: dict[str, tuple] = {}
    orig = P._trajopt

    from physproj.solvers import SpacetimeOptions

    st = SpacetimeOptions(**{k: float(v) for k, v in (x.split("=", 1) for x in a.spacetime)})

    def cached(model, ref_qpos, fps, options=None):
        key = hashlib.sha1(np.ascontiguousarray(ref_qpos).tobytes() + repr(float(fps)).encode() + repr(options).encode()).hexdigest()
        if key not in memo:
            c0, t0 = time.process_time(), time.perf_counter()
            r = orig(model, ref_qpos, fps, options)
            memo[key] = (r, time.process_time() - c0, time.perf_counter() - t0)
        memo["last"] = memo[key]
        return memo[key][0]

    P._trajopt = cached
    rows = []
    for label, rel, t0, t1 in deepmimic_rest() if a.deepmimic_rest else CLIPS:
        if a.clips and label not in a.clips:
            continue
        m = load(DATA / rel)[0]
        i0 = int(round(t0 * m.fps))
        i1 = m.num_frames if t1 is None else min(m.num_frames, int(round(t1 * m.fps)))
        if i0 > 0 or i1 < m.num_frames:
            m = m.slice(i0, i1)
        dur = m.num_frames / m.fps
        w0 = time.perf_counter()
        r = P.project(m, method="trajopt", spacetime=st)
        traj, cpu, wall = memo["last"]
        row = {
            "clip": label,
            "dur": dur,
            "nv": int(mujoco_nv(r)),
            "iters": traj.iterations,
            "ipopt_per_s": traj.solve_s / dur,
            "cpu_per_s": cpu / dur,
            "status": traj.status + ("" if traj.status == "Solve_Succeeded" else f" ({'feasible' if traj.success else 'infeasible'}, {traj.info.get('constr_viol', float('nan')):.0e})"),
            "wins": len(traj.info.get("windows", [])),
            "F": r.after.get("unexplained_force", float("nan")),
            "F95": r.after.get("unexplained_force_p95", float("nan")),
            "T": r.after.get("unexplained_torque", float("nan")),
            "F_in": r.before.get("unexplained_force", float("nan")),
            "dev": r.deviation_mm,
            "Fcom": r.after.get("unexplained_force_com", float("nan")),
            "Fcom95": r.after.get("unexplained_force_com_p95", float("nan")),
            "Fcom_in": r.before.get("unexplained_force_com", float("nan")),
            "Tcom": r.after.get("unexplained_torque_com", float("nan")),
            "depth": _deepest(r),
            "objective": traj.objective,
            "refined": _refined(traj),
        }
        if not a.no_track:
            rt = P.project(m, method="trajopt+track", spacetime=st)
            rq = P.project(m, method="qp", metrics=False)
            row.update(tt=rt.success, tt_frames=rt.frames_tracked, tt_dev=rt.deviation_mm, qp=rq.success, qp_frames=rq.frames_tracked, frames=m.num_frames)
        row["wall"] = time.perf_counter() - w0
        rows.append(row)
        print(row, flush=True)
        if a.out:
            write(Path(a.out), rows, a.note)
    return 0


def _deepest(r) -> float:
    """Deepest point of any collision geom below the floor over the output qpos (mm, 0 if none)."""
    import mujoco

    from physproj.metrics.geometry import collision_geoms, kinematics, lowest_points

    model = mujoco.MjModel.from_xml_string(r.motion.mjcf)
    low = lowest_points(model, kinematics(model, r.qpos), list(collision_geoms(model)))[1][..., 2]
    return float(1000.0 * max(0.0, -float(np.min(low))))


def _refined(traj) -> str:
    """``"released / touched"`` schedule entries of the kept refinement rounds over the windows
    (``SpacetimeOptions.refine_rounds``), ``"-"`` when no round ran."""
    rounds = [x for w in traj.info.get("windows", []) for x in w.get("refine", [])]
    if not rounds:
        return "-"
    kept = [x for x in rounds if x["kept"]]
    return f"{sum(x['released'] for x in kept)} / {sum(x['touched'] for x in kept)} ({len(kept)} of {len(rounds)} rounds kept)"


def mujoco_nv(r) -> int:
    import mujoco

    return mujoco.MjModel.from_xml_string(r.motion.mjcf).nv


def write(path: Path, rows: list[dict], note: str = "") -> None:
    from physproj.projection import TRAJOPT_FPS

    lines = [
        "# Trajectory optimisation benchmark (`benchmarks/bench_trajopt.py`)",
        "",
        f"Date {datetime.date.today().isoformat()}, commit {_commit()} (+ working tree), {platform.system()} {platform.machine()}, "
        f"{_cpu_name()}, {os.cpu_count()} cores, Python {platform.python_version()}, "
        f"OMP/OPENBLAS threads {os.environ.get('OMP_NUM_THREADS', 'unset')}/{os.environ.get('OPENBLAS_NUM_THREADS', 'unset')}.",
        "",
        f"**Timing noise: {note}**" if note else "No other CPU-heavy process was noted during this run.",
        "",
        f"`physproj.project(method=\"trajopt\")` at {TRAJOPT_FPS:g} Hz (windows of `solvers.windows.optimise_clip`'s default length; "
        f"stage derivatives {'gcc-compiled ' + os.environ['PHYSPROJ_TRAJOPT_COMPILE'] if os.environ.get('PHYSPROJ_TRAJOPT_COMPILE') else 'in the CasADi SX virtual machine'}). "
        "Ipopt s/clip-s: seconds inside Ipopt per clip-second (wall); CPU s/clip-s: CPU of the whole trajopt step (resample, schedule, build, all windows). "
        "F com, F com p95, T com: the same fit on the centroidal wrench (`unexplained_force_com` / `_p95` / `unexplained_torque_com`: the CoM's acceleration and the change of the angular momentum about it, from positions alone, free of any velocity scheme; F com in: the input's); "
        "depth: the deepest point of any collision geom below the floor in the output (mm). "
        "F, F p95, T: the contact-feasibility check (`physproj.metrics.feasibility`, independent of the solver) of the output qpos at its own rate, "
        "unexplained force mean / 95th percentile / unexplained torque mean, in body weights (target <= 0.01 / 0.05 / 0.01); "
        "F in: the same of the input. Deviation: MPJPE to the input (mm). "
        "objective: Ipopt's final objective (summed over windows); refined: schedule entries (frames x contact columns) "
        "released / touched down by the kept rounds of `SpacetimeOptions.refine_rounds` (`solvers/schedule.py`; - when off or nothing changed). "
        "t+t: `trajopt+track` (auto's trackers on the optimised trajectory, the first to track it to the end; the QP alone before session 11) success (frames tracked / frames); qp: the QP tracker alone on the grounded input.",
        "",
        "| clip | s | nv | windows | Ipopt iters | Ipopt s/clip-s | CPU s/clip-s | status | F | F p95 | T | F in | F com | F com p95 | F com in | T com | depth mm | deviation mm | objective | refined | t+t | t+t dev mm | qp alone |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        tt = qp = ttd = "-"
        if "tt" in r:
            ttd = f"{r['tt_dev']:.0f}"
            tt = f"{'yes' if r['tt'] else 'NO'} ({r['tt_frames']}/{r['frames']})"
            qp = f"{'yes' if r['qp'] else 'NO'} ({r['qp_frames']}/{r['frames']})"
        lines.append(
            f"| {r['clip']} | {r['dur']:.2f} | {r['nv']} | {r['wins']} | {r['iters']} | {r['ipopt_per_s']:.1f} | {r['cpu_per_s']:.1f} | {r['status']} | "
            f"{r['F']:.4f} | {r['F95']:.4f} | {r['T']:.4f} | {r['F_in']:.3f} | {r['Fcom']:.3f} | {r['Fcom95']:.3f} | {r['Fcom_in']:.3f} | {r['Tcom']:.3f} | {r['depth']:.0f} | {r['dev']:.0f} | {r['objective']:.4f} | {r['refined']} | {tt} | {ttd} | {qp} |"
        )
    if rows:
        ok = [r for r in rows if "tt" in r]
        lines += [
            "",
            f"Mean over clips: F {np.mean([r['F'] for r in rows]):.4f}, F p95 {np.mean([r['F95'] for r in rows]):.4f}, "
            f"T {np.mean([r['T'] for r in rows]):.4f}, F com {np.mean([r['Fcom'] for r in rows]):.3f}, T com {np.mean([r['Tcom'] for r in rows]):.3f}, F com p95 {np.mean([r['Fcom95'] for r in rows]):.3f}, CPU s/clip-s {np.mean([r['cpu_per_s'] for r in rows]):.1f}."
            + (f" trajopt+track succeeded on {sum(r['tt'] for r in ok)}/{len(ok)}, the QP tracker alone on {sum(r['qp'] for r in ok)}/{len(ok)}." if ok else ""),
        ]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    sys.exit(main())
