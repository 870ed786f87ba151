"""Benchmark physproj.plots: a 10 s, 30 fps clip diffed to PNG (filmstrip) and MP4 (and HTML, GIF).

    python benchmarks/bench_plots.py [--keep DIR] [--all]

Prints the date, the machine (CPU, cores, OpenGL renderer) and seconds per output. Target: PNG <= 10 s.
The clip: physproj.procedural's walk with skating, penetration and jitter as "before" and its clean
version as "after" (falls back to a built-in walking stick figure when procedural is absent).
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np

from physproj.motion import Motion, Skeleton
from physproj.plots import diff


def _clip(duration: float = 10.0, fps: float = 30.0) -> tuple[Motion, Motion, str]:
    try:
        from physproj.procedural import Artifacts, generate
    except ImportError:
        T = int(duration * fps)
        t = np.arange(T) / fps
        parents = np.array([-1, 0, 1, 0, 3, 4, 0, 6, 7])
        rest = np.array([[0, 0, 0.95], [0, 0, 0.3], [0, 0, 0.4], [0, 0.1, -0.05], [0, 0, -0.45],
                         [0, 0, -0.42], [0, -0.1, -0.05], [0, 0, -0.45], [0, 0, -0.42]])  # fmt: skip
        sk = Skeleton(("pelvis", "spine", "head", "l_hip", "l_knee", "l_ankle", "r_hip", "r_knee", "r_ankle"),
                      parents, rest)  # fmt: skip
        pos = np.repeat(sk.rest_positions()[None], T, axis=0)
        pos[..., 0] += 1.2 * t[:, None]
        for j, s in ((5, 1), (8, -1)):
            pos[:, j, 0] += 0.3 * s * np.sin(2 * np.pi * t)
            pos[:, j - 1, 0] += 0.15 * s * np.sin(2 * np.pi * t)
        clean = Motion.from_positions(sk, fps, pos)
        return clean.replace(positions=pos + [0, 0, -0.04]), clean, "built-in stick walker"
    clip = generate("walk", duration=duration, fps=fps, artifacts=Artifacts(skate=0.1, penetrate=0.04, jitter=0.01))
    return clip.motion, clip.clean, "physproj.procedural walk (skate 0.1 m/s, penetrate 4 cm, jitter 1 cm)"


def _cpu() -> str:
    from _machine import cpu_name

    return cpu_name()


def _gl_renderer() -> str:
    from physproj.plots.render import configure_headless

    configure_headless()
    import pyvista as pv

    pl = pv.Plotter(off_screen=True, window_size=(16, 16))
    try:
        pl.add_mesh(pv.Sphere())
        pl.screenshot(return_img=True)
        caps = pl.ren_win.ReportCapabilities()
        kind = pl.ren_win.GetClassName()
    finally:
        pl.close()
    renderer = next((ln.split(":", 1)[1].strip() for ln in caps.splitlines() if "OpenGL renderer" in ln), "?")
    return f"{renderer} via {kind}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--keep", type=Path, help="write the outputs here (default: a temporary folder, deleted)")
    ap.add_argument("--all", action="store_true", help="also time HTML and GIF")
    args = ap.parse_args()
    import mujoco
    import pyvista
    import vtk

    before, after, what = _clip()
    print(f"date: {datetime.datetime.now().astimezone().isoformat(timespec='seconds')}")
    print(f"machine: {platform.node()} {platform.system()} {platform.release()}, {_cpu()}, "
          f"{os.cpu_count()} cores (usable {len(os.sched_getaffinity(0))})")  # fmt: skip
    print(f"python {platform.python_version()}, vtk {vtk.vtkVersion.GetVTKVersion()}, pyvista {pyvista.__version__}, "
          f"mujoco {mujoco.__version__}")  # fmt: skip
    print(f"load average before: {' '.join(f'{x:.2f}' for x in os.getloadavg())} (the machine may be shared)")
    print(f"clip: {what}; {before.num_frames} frames at {before.fps:g} fps, {before.skeleton.num_joints} joints")
    exts = [".png", ".mp4"] + ([".html", ".gif"] if args.all else [])
    with tempfile.TemporaryDirectory() as tmp:
        folder = args.keep or Path(tmp)
        folder.mkdir(parents=True, exist_ok=True)
        for ext in exts:
            out = folder / f"bench{ext}"
            t0 = time.perf_counter()
            diff(before, after, out)
            dt = time.perf_counter() - t0
            note = "  (target <= 10 s)" if ext == ".png" else ""
            print(f"{ext[1:]:>4}: {dt:6.2f} s  {out.stat().st_size / 1e6:6.2f} MB{note}", flush=True)
    print(f"load average after: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    print(f"opengl: {_gl_renderer()}")  # after the timings, so the PNG's time includes the GL start-up


if __name__ == "__main__":
    main()
