"""Throughput of the Warp backend: batched PD tracking vs bare MuJoCo Warp stepping.

For a procedural walk (``physproj.procedural.generate("walk", duration=10)``) and its humanoid,
for batches of 1, 32, 256 and 1024 copies of the clip (one world each):

* tracking (:func:`physproj.warp.track_batch_warp`): clip-seconds simulated per wall second of
  the device loop (step loop incl. control, monitor and recording kernels), and end to end (host
  setup of the distinct clip, upload, graph capture, loop, download into TrackResults);
* bare ``mujoco_warp.step`` of the same humanoid and batch (reference start pose, zero ctrl,
  ``--bare-steps`` steps; a CUDA graph of one step replayed, as MuJoCo Warp's testspeed does):
  world-steps per second;
* for scale, the CPU tracker (C MuJoCo, one core) on the same clip.

Methods: ``pd+residual`` tracks this clip to the end; ``pd`` (no root residual) loses it after
~1.5 s, so it runs with ``stop_on_failure=False`` to simulate the rest (the fallen body has
more contacts: a heavier workload) unless a world diverges or overflows (then it is parked).

Prints a markdown table (date, device, versions, settings) and writes it to ``--out``.

GPU host (see ../shared/tools/device-warp/README.md)::

    export PYTHONPATH=/tmp/site:$PWD
    python3 benchmarks/bench_warp.py --out /tmp/out/bench_warp.md

Local smoke test::

    python benchmarks/bench_warp.py --device cpu --quick --out /tmp/bench_warp_cpu.md
"""

from __future__ import annotations

import argparse
import datetime as _dt
import platform
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def _import_backend():
    """physproj.warp, also when physproj comes from an install that predates the subpackage
    (``pip install --target /tmp/site .`` with a packages list without physproj.warp): then the
    checkout's physproj folder is added to the package's search path."""
    import physproj

    try:
        import physproj.warp  # noqa: F401
    except ModuleNotFoundError:
        physproj.__path__.append(str(REPO / "physproj"))
        import physproj.warp  # noqa: F401
    return physproj.warp


def _device_label(wp, dev) -> str:
    name = dev.name
    try:
        import torch

        if dev.is_cuda and torch.cuda.is_available():
            name = torch.cuda.get_device_name(dev.ordinal)
    except Exception:  # torch absent or without CUDA: Warp's name is fine
        pass
    return f"{dev.alias}: {name}"


def bare_step(wp, mjw, model, ref, nworld: int, nsteps: int, dev, *, graph: bool, nconmax, njmax):
    """World-steps per second of ``mujoco_warp.step`` alone; ``(steps_per_s, contacts per world)``."""
    from physproj.warp.backend import make_batch_data

    with wp.ScopedDevice(dev):
        m = mjw.put_model(model)
        m.opt.warn_overflow = 0
        d = make_batch_data(model, nworld, nconmax=nconmax, njmax=njmax)
        q0 = np.tile(ref.qpos[0].astype(np.float32), (nworld, 1))
        v0 = np.tile(ref.qvel[0].astype(np.float32), (nworld, 1))
        d.qpos.assign(q0)
        d.qvel.assign(v0)
        mjw.step(m, d)  # compile / load outside the timing (and the capture)
        wp.synchronize_device()
        d.qpos.assign(q0)
        d.qvel.assign(v0)
        d.qacc_warmstart.zero_()
        g = None
        if graph:
            with wp.ScopedCapture(force_module_load=False) as cap:
                mjw.step(m, d)
            g = cap.graph
        wp.synchronize_device()
        t0 = time.perf_counter()
        for _ in range(nsteps):
            if g is not None:
                wp.capture_launch(g)
            else:
                mjw.step(m, d)
        wp.synchronize_device()
        dt = time.perf_counter() - t0
        ncon = int(d.nacon.numpy()[0]) / nworld
    return nworld * nsteps / dt, ncon


def agreement(pw, hum, model, ref, dev, *, graph: bool, chunk: int) -> str:
    """One line: the Warp tracker on this device against the CPU tracker (C MuJoCo) on the first
    0.5 s of the clip (body-position distance between the two outputs; docs/warp.md)."""
    from physproj.trackers import Reference, track_pd

    short = Reference.from_qpos(model, ref.qpos_frames[:16], ref.fps)  # 0.5 s at 30 fps
    out = []
    for m in ("pd", "pd+residual"):
        cpu = track_pd(model, short, residual=(m == "pd+residual"))
        w = pw.track_batch_warp([model], [short], method=m, device=dev, graph=graph, chunk=chunk)[0]
        n = min(cpu.num_steps, w.num_steps)
        e = np.linalg.norm(hum.body_positions(w.qpos[:n]) - hum.body_positions(cpu.qpos[:n]), axis=-1)
        out.append(
            f"{m}: body positions mean {1e3 * e.mean():.2f} mm, max {1e3 * e.max():.2f} mm over {n} steps; "
            f"success {w.success}/{cpu.success}, frames {w.frames_tracked}/{cpu.frames_tracked}"
        )
    return "; ".join(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--device", default=None, help="Warp device (default: cuda:0 if present, else cpu)")
    ap.add_argument("--quick", action="store_true", help="smoke test: batches 1,2 of a 0.2 s clip")
    ap.add_argument("--batches", default=None, help="comma-separated batch sizes (default 1,32,256,1024)")
    ap.add_argument("--duration", type=float, default=None, help="clip length, s (default 10)")
    ap.add_argument("--methods", default="pd+residual,pd", help="comma-separated: pd+residual, pd")
    ap.add_argument("--bare-steps", type=int, default=None, help="steps of the bare-step measurement (default 500)")
    ap.add_argument("--nconmax", type=int, default=None)
    ap.add_argument("--njmax", type=int, default=None)
    ap.add_argument("--chunk", type=int, default=20, help="steps per captured CUDA graph")
    ap.add_argument("--no-graph", action="store_true", help="launch kernel by kernel (no CUDA graphs)")
    ap.add_argument("--no-cpu-baseline", action="store_true")
    ap.add_argument("--out", type=Path, default=None, help="write the markdown table here")
    a = ap.parse_args(argv)

    import mujoco
    import mujoco_warp as mjw
    import warp as wp

    wp.config.log_level = wp.LOG_WARNING  # no per-module load lines
    pw = _import_backend()
    from physproj.humanoid import build_humanoid
    from physproj.procedural import generate
    from physproj.trackers import Reference, track_pd
    from physproj.warp.backend import DEFAULT_NCONMAX, DEFAULT_NJMAX, resolve_device

    dev = resolve_device(a.device)
    batches = [int(b) for b in (a.batches or ("1,2" if a.quick else "1,32,256,1024")).split(",")]
    duration = a.duration or (0.2 if a.quick else 10.0)
    bare_n = a.bare_steps or (20 if a.quick else 500)
    methods = [m.strip() for m in a.methods.split(",") if m.strip()]
    graph = dev.is_cuda and not a.no_graph

    clip = generate("walk", duration=duration).motion
    hum = build_humanoid(clip.skeleton, reference=clip)
    model = hum.model
    ref = Reference.from_qpos(model, hum.qpos_from_motion(clip), clip.fps, duration=clip.num_frames / clip.fps)
    clip_s = ref.duration + ref.dt  # N steps of dt each

    # warm-up: load / compile every module (and the kernel cache) outside the measurements
    t0 = time.perf_counter()
    short = Reference.from_qpos(model, ref.qpos_frames[:4], clip.fps)
    for m in methods:
        pw.track_batch_warp([model], [short], method=m, device=dev, graph=graph, chunk=a.chunk, stop_on_failure=False)
    warm_s = time.perf_counter() - t0
    print(f"warm-up (compile/load) {warm_s:.1f} s on {_device_label(wp, dev)}", file=sys.stderr)

    agree = agreement(pw, hum, model, ref, dev, graph=graph, chunk=a.chunk)
    print(f"agreement with track_pd: {agree}", file=sys.stderr)

    def render(rows, cpu) -> str:
        lines = [
            "# Warp backend throughput",
            "",
            f"- date: {_dt.datetime.now().astimezone().strftime('%Y-%m-%d %H:%M %Z')}",
            f"- device: {_device_label(wp, dev)} (host {platform.node()}, {platform.processor() or platform.machine()})",
            f"- warp-lang {wp.__version__}, mujoco-warp {getattr(mjw, '__version__', '?')}, mujoco {mujoco.__version__}, "
            f"python {platform.python_version()}",
            f"- clip: procedural walk, {clip_s:g} s ({ref.num_steps} steps of {ref.dt:g} s); humanoid nq {model.nq}, nv {model.nv}, "
            f"nu {model.nu}, ngeom {model.ngeom}",
            f"- nconmax {a.nconmax or DEFAULT_NCONMAX} (per world, pooled), njmax {a.njmax or DEFAULT_NJMAX}; "
            f"CUDA graphs {'on, ' + str(a.chunk) + ' steps per graph' if graph else 'off'}; warm-up (compile/load) {warm_s:.1f} s",
            f"- bare step: mujoco_warp.step only, reference start pose, ctrl = 0, {bare_n} steps",
            f"- agreement with the CPU tracker on this device (first 0.5 s, Warp / CPU): {agree}",
            "- `pd` runs with stop_on_failure=False (PD alone loses this clip after ~1.5 s; the rest is simulated unless "
            "the world diverges or overflows). clip-s: seconds of clip simulated (world-steps x dt); 'simulated': "
            "share of the batch's clip-steps run, with the reasons worlds stopped early",
            "",
            "| method | worlds | tracking clip-s / s (loop) | end to end clip-s / s | tracking world-steps / s | "
            "bare step world-steps / s | bare contacts / world | tracking / bare | success | simulated (stopped) | loop s | "
            "capture s | download s |",
            "|---|---:|---:|---:|---:|---:|---:|---:|---:|---|---:|---:|---:|",
        ]
        for r in rows:
            lines.append(
                f"| {r['method']} | {r['B']} | {r['clip_loop']:,.1f} | {r['clip_e2e']:,.1f} | {r['track_sps']:,.0f} | "
                f"{r['bare_sps']:,.0f} | {r['bare_ncon']:.1f} | {r['track_sps'] / r['bare_sps']:.2f} | {r['ok']}/{r['B']} | "
                f"{100 * r['frac']:.0f} %{' (' + ', '.join(f'{k} {v}' for k, v in r['stops'].items()) + ')' if r['stops'] else ''} | "
                f"{r['loop']:.2f} | {r['capture']:.2f} | {r['down']:.2f} |"
            )
        if cpu:
            lines += ["", "CPU tracker for scale (C MuJoCo `track_pd`, one core of this host):", ""]
            lines += ["| method | clip-s / s (loop) | end to end clip-s / s | steps / s | success |"]
            lines += ["|---|---:|---:|---:|---:|"]
            for m, loop, wall, n, ok in cpu:
                lines.append(f"| {m} | {n * ref.dt / loop:,.1f} | {n * ref.dt / wall:,.1f} | {n / loop:,.0f} | {ok} |")
        return "\n".join(lines) + "\n"

    def save(text: str) -> None:
        if a.out:
            a.out.parent.mkdir(parents=True, exist_ok=True)
            a.out.write_text(text)

    rows = []
    for m in methods:
        for B in batches:
            t0 = time.perf_counter()
            res = pw.track_batch_warp(
                [model] * B, [ref] * B, method=m, device=dev, graph=graph, chunk=a.chunk,
                stop_on_failure=(m != "pd"), nconmax=a.nconmax, njmax=a.njmax,
            )
            wall = time.perf_counter() - t0
            inf = res[0].info
            loop = inf["loop_s"]
            steps = sum(r.num_steps for r in res)
            ok = sum(r.success for r in res)
            # worlds stopped before the end of the clip (stop_on_failure, divergence, overflow)
            stops: dict[str, int] = {}
            for r in res:
                why = r.info.get("stop_reason")
                if why:
                    stops[why.split(":")[0]] = stops.get(why.split(":")[0], 0) + 1
            first = next((r.info["stop_reason"] for r in res if r.info.get("stop_reason")), None)
            if first:
                print(f"  first stop: {first}", file=sys.stderr)
            sps, ncon = bare_step(wp, mjw, model, ref, B, bare_n, dev, graph=graph, nconmax=a.nconmax, njmax=a.njmax)
            rows.append(
                dict(
                    method=m, B=B, loop=loop, wall=wall, clip_loop=steps * ref.dt / loop,
                    clip_e2e=steps * ref.dt / wall, track_sps=steps / loop, bare_sps=sps, bare_ncon=ncon, ok=ok,
                    stops=stops, frac=steps / (B * ref.num_steps),
                    capture=inf["compile_s"], setup=inf["batch_setup_s"], down=inf["download_s"],
                )
            )
            r = rows[-1]
            print(
                f"{m:12s} B={B:5d} loop {loop:8.2f} s  {r['clip_loop']:10.1f} clip-s/s  e2e {r['clip_e2e']:10.1f}  "
                f"track {r['track_sps']:12,.0f} st/s  bare {sps:12,.0f} st/s  ok {ok}/{B}",
                file=sys.stderr,
            )
            save(render(rows, None))  # partial results survive a time limit
    cpu = None
    if not a.no_cpu_baseline:
        for m in methods:
            tr = track_pd(model, ref, residual=(m == "pd+residual"), stop_on_failure=(m != "pd"))
            cpu_row = (m, tr.info["loop_s"], tr.wall_s, tr.num_steps, tr.success)
            cpu = (cpu or []) + [cpu_row]

    text = render(rows, cpu)
    print(text)
    save(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
