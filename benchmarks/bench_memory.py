"""Peak memory of ``physproj clean`` on long clips, windowed vs one-shot (issue #9 item 4).

Each configuration runs ``physproj clean INPUT -o OUTPUT --report R --keep-failed`` in a fresh
Python process; that process reports its own peak resident set size (``VmHWM`` of
``/proc/self/status``, the kernel's high-water mark of the process: interpreter, MuJoCo, NumPy and
every array; not ``ru_maxrss``, which on Linux can carry the parent's RSS at fork) and its wall time. The one-shot baseline is the same
command with ``PHYSPROJ_WINDOW_S=0`` (windowing off), run in the same benchmark run.

Clips: procedural walks and quiet standing (``physproj.procedural``) of 1, 2, 5 and 10 minutes
at 30 fps, written as BVH, and the longest shared BVH (the 63 s Bandai dance) when present.
Default method (``auto``).

Usage: ``python benchmarks/bench_memory.py [--minutes 1 2 5 10] [--baseline-max 2] [--out benchmarks/results/memory.md]``
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
HWM = r"""
def hwm():
    # VmHWM: this process's own peak RSS (a fresh address space at exec; ru_maxrss can carry the
    # parent's RSS at fork)
    for line in open("/proc/self/status"):
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
"""
RUNNER = HWM + r"""
import json, sys, time
t = time.perf_counter()
from physproj.cli import main
rc = main(sys.argv[1:])
wall = time.perf_counter() - t
print("BENCH " + json.dumps({"rc": rc, "wall_s": wall, "maxrss_mb": hwm()}))
"""
IDLE = HWM + r"""
import json
import physproj.projection, physproj.windowed, physproj.clean, physproj.io, mujoco, scipy.optimize
from physproj.procedural import generate
from physproj.projection import retarget_to_humanoid
retarget_to_humanoid(generate("walk", duration=1.0).motion)
print("BENCH " + json.dumps({"maxrss_mb": hwm()}))
"""


def _run(code: str, args: list[str], env: dict[str, str]) -> dict:
    p = subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, env=env, cwd=ROOT)
    for line in p.stdout.splitlines():
        if line.startswith("BENCH "):
            return json.loads(line[6:])
    return {"rc": p.returncode, "error": (p.stderr or p.stdout).strip().splitlines()[-1:] }


def _write_clip(kind: str, minutes: float, path: Path) -> None:
    from physproj.io import dump
    from physproj.procedural import generate

    m = generate(kind, duration=60.0 * minutes, fps=30.0).motion
    for p, data in dump([m], path, "bvh").items():
        Path(p).write_bytes(data)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, nargs="+", default=[1, 2, 5, 10])
    ap.add_argument("--kinds", nargs="+", default=["walk", "stand"])
    ap.add_argument("--baseline-max", type=float, default=2, help="one-shot baseline for clips up to this many minutes")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "memory.md"))
    a = ap.parse_args()
    env0 = dict(os.environ)
    env0.pop("PHYSPROJ_WINDOW_S", None)
    rows = []
    idle = _run(IDLE, [], env0)
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        clips = []
        for kind in a.kinds:
            for mins in a.minutes:
                p = d / f"{kind}_{mins:g}min.bvh"
                subprocess.run([sys.executable, "-c", f"import sys; sys.path.insert(0, {str(ROOT / 'benchmarks')!r}); import bench_memory as b; from pathlib import Path; b._write_clip({kind!r}, {mins!r}, Path({str(p)!r}))"], check=True, cwd=ROOT)
                clips.append((f"procedural {kind}", mins, p))
        dance = DATA / "bvh" / "bandai" / "dataset-1_dance-short_normal_001.bvh"
        if dance.exists():
            clips.append(("bandai dance (shared BVH)", 1901 / 30 / 60, dance))
        for name, mins, p in clips:
            modes = [("windowed", "20")] + ([("one-shot", "0")] if mins <= a.baseline_max + 1e-9 else [])
            for mode, w in modes:
                env = dict(env0)
                if w is not None:
                    env["PHYSPROJ_WINDOW_S"] = w
                out, rep = d / f"out_{p.stem}_{mode}.bvh", d / f"rep_{p.stem}_{mode}.json"
                r = _run(RUNNER, ["clean", str(p), "-o", str(out), "--report", str(rep), "--keep-failed", "--force"], env)
                clip = {}
                if rep.exists():
                    clip = json.loads(rep.read_text())["clips"][0]
                rows.append({"clip": name, "minutes": mins, "mode": mode, **r, "success": clip.get("success"), "method": clip.get("method"),
                             "frames": clip.get("frames"), "frames_tracked": clip.get("frames_tracked"), "error": clip.get("error", r.get("error")),
                             "out_exists": out.exists()})
                print(json.dumps(rows[-1]), flush=True)
                _table(rows, idle, a.out)
    print(a.out)
    return 0


def _table(rows: list[dict], idle: dict, out: str) -> None:
    lines = [
        "# Peak memory of `physproj clean` on long clips",
        "",
        f"Date: {time.strftime('%Y-%m-%d')}  ",
        f"Machine: {platform.machine()}, {os.cpu_count()} cores (shared with 2-3 other processes: wall times are noisy), Python {platform.python_version()}",
        "",
        "Each row is one fresh process running `physproj clean CLIP -o OUT --report R --keep-failed --force` (default method `auto`).",
        "Peak RSS = `VmHWM` of `/proc/self/status` of that process (whole-process high-water mark of resident memory).",
        "`one-shot` = the same command with `PHYSPROJ_WINDOW_S=0` (windowing off); `windowed` = `PHYSPROJ_WINDOW_S=20` (20 s windows; the default for clips > 60 s).",
        f"A process that only imports physproj and builds a humanoid peaks at {idle.get('maxrss_mb', float('nan')):.0f} MB.",
        "",
        "| clip | minutes | sim steps | mode | peak RSS MB | wall s | success | frames tracked | method | note |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        steps = int(round(r["minutes"] * 60 * 500))
        note = "" if r.get("success") else (r.get("error") or "")
        lines.append(
            f"| {r['clip']} | {r['minutes']:.2f} | {steps} | {r['mode']} | {r.get('maxrss_mb', float('nan')):.0f} | {r.get('wall_s', float('nan')):.0f} | "
            f"{'yes' if r.get('success') else 'no'} | {r.get('frames_tracked')}/{r.get('frames')} | {r.get('method')} | {note} |"
        )
    Path(out).write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    raise SystemExit(main())
