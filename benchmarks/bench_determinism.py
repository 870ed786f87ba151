"""MuJoCo Warp's deterministic mode in the Warp backend: what it buys and what it costs.

``track_batch_warp(deterministic=True)`` (opt-in) sets MuJoCo Warp's ``opt.deterministic``
(order-invariant float atomics; in mujoco-warp 4.0.0 its contact sort and canonical constraint
rows are unimplemented, so runs with contacts still differ: docs/warp.md, Determinism).
Without it, a CUDA run accumulates in the order the GPU's atomics land, so worlds holding the
same clip drift apart and a rerun differs. For each mode this measures, on one device:

* ``--worlds`` copies of one procedural walk (``--duration`` s) tracked with ``--method``: the
  largest qpos difference between any world and world 0 (identical inputs), the same against a
  second run (run to run), worlds tracked to the end, the step loop's time;
* bare ``mujoco_warp.step`` world-steps / s at ``--bare-worlds`` worlds (same humanoid, CUDA graph
  replay as benchmarks/bench_warp.py).

GPU host (docs/warp.md for the staging)::

    python3 benchmarks/bench_determinism.py --out $OUT/determinism.md

Smoke test on Warp's CPU device (where both modes are reproducible)::

    python benchmarks/bench_determinism.py --device cpu --worlds 2 --duration 0.3 --bare-worlds 4 --bare-steps 20
"""

from __future__ import annotations

import argparse
import datetime as _dt
import platform
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--device", default=None, help="Warp device (default: cuda:0 if present, else cpu)")
    ap.add_argument("--method", default="pd", help="pd, pd+residual or qp")
    ap.add_argument("--worlds", type=int, default=64)
    ap.add_argument("--duration", type=float, default=2.0, help="walk length, s")
    ap.add_argument("--bare-worlds", type=int, default=1024)
    ap.add_argument("--bare-steps", type=int, default=500)
    ap.add_argument("--modes", default="off,on", help="opt.deterministic modes in order, e.g. on,off or on")
    ap.add_argument("--runs", type=int, default=2, help="runs per mode (2: run-to-run difference)")
    ap.add_argument("--out", type=Path, default=None)
    a = ap.parse_args(argv)

    import mujoco_warp as mjw
    import warp as wp

    from bench_warp import bare_step
    from physproj.humanoid import build_humanoid
    from physproj.procedural import generate
    from physproj.trackers import Reference
    from physproj.warp import track_batch_warp
    from physproj.warp.backend import resolve_device

    wp.config.log_level = wp.LOG_WARNING
    dev = resolve_device(a.device)
    graph = dev.is_cuda
    mo = generate("walk", duration=a.duration).motion
    hum = build_humanoid(mo.skeleton, reference=mo)
    ref = Reference.from_qpos(hum.model, hum.qpos_from_motion(mo), mo.fps, duration=mo.num_frames / mo.fps)
    B = a.worlds
    rows = []
    modes = [{"on": True, "off": False}[m.strip()] for m in a.modes.split(",")]
    for det in modes:
        runs = []
        for _ in range(max(1, a.runs)):
            res = track_batch_warp([hum.model] * B, [ref] * B, method=a.method, device=dev, graph=graph, deterministic=det)
            runs.append(res)
        n = min(r.num_steps for run in runs for r in run)
        q0 = runs[0][0].qpos[:n]
        spread = max(float(np.abs(r.qpos[:n] - q0).max()) for r in runs[0])
        first = max(float(np.abs(r.qpos[1] - q0[1]).max()) for r in runs[0])
        rerun = max(float(np.abs(b.qpos[:n] - x.qpos[:n]).max()) for x, b in zip(runs[0], runs[-1])) if len(runs) > 1 else float("nan")
        ok = sum(r.success for r in runs[-1])
        loop = runs[-1][0].info["loop_s"]
        print(f"deterministic={det}: step-1 spread {first:.2e}, spread {spread:.2e}, rerun {rerun:.2e}, ok {ok}/{B}, "
              f"loop {loop:.2f} s", file=sys.stderr)
        if a.bare_worlds <= 0:
            rows.append((det, first, spread, rerun, ok, loop, float("nan"), "not run"))
            continue
        try:  # mujoco-warp 4.0.0 on an H200: deterministic at 1024 worlds asked for an 11 GB workspace
            sps, _ = bare_step(wp, mjw, hum.model, ref, a.bare_worlds, a.bare_steps, dev, graph=graph, nconmax=None, njmax=None, deterministic=det)
            bare = f"{sps:,.0f}"
        except Exception as e:  # noqa: BLE001 -- a failed mode is a result of this benchmark
            sps, bare = float("nan"), f"failed: {type(e).__name__}: {str(e).splitlines()[0][:120]}"
        print(f"  bare step at {a.bare_worlds} worlds: {bare}", file=sys.stderr)
        rows.append((det, first, spread, rerun, ok, loop, sps, bare))
    name = dev.name if hasattr(dev, "name") else str(dev)
    lines = [
        "# MuJoCo Warp deterministic mode in the Warp backend", "",
        f"- date: {_dt.datetime.now(_dt.timezone.utc).strftime('%Y-%m-%d %H:%M UTC')}; device {dev}: {name} ({platform.machine()})",
        f"- warp-lang {wp.__version__}; `{a.method}` on {B} copies of a {a.duration:g} s procedural walk (2 ms steps), {a.runs} run(s) per mode; "
        + ("bare `mujoco_warp.step` not run" if a.bare_worlds <= 0 else f"bare `mujoco_warp.step` at {a.bare_worlds} worlds, {a.bare_steps} steps"),
        "", "| opt.deterministic | max qpos difference to world 0 after 1 step | ... over the clip | run to run | tracked to the end | step loop s | bare world-steps / s |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for det, first, spread, rerun, ok, loop, sps, bare in rows:
        lines.append(f"| {'on' if det else 'off'} | {first:.2e} | {spread:.2e} | {rerun:.2e} | {ok}/{B} | {loop:.2f} | {bare} |")
    by = {r[0]: r for r in rows}
    if True in by and False in by:
        bare_ratio = by[False][6] / by[True][6]
        lines += ["", f"Step-loop cost of the mode: {by[True][5] / by[False][5]:.2f}x"
                  + (f"; bare step: {bare_ratio:.2f}x." if np.isfinite(bare_ratio) else ".")]
    text = "\n".join(lines) + "\n"
    if a.out:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
