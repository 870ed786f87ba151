"""Throughput of the Warp backend: batched tracking vs bare MuJoCo Warp stepping, with success counts.

For procedural clips of 10 s (``physproj.procedural.generate(kind, duration=10)``) and their
humanoids, for batches of 1, 32, 256 and 1024 copies of a clip (one world each), in this order:

* ``qp`` (the whole-body QP of physproj/warp/_qp_kernels.py, residual-free, the warp default) on
  the walk and the stand clip: the CPU default's formulation, one Warp thread per world;
* ``pd`` (residual-free) on the walk: PD alone does not balance; on the CPU tracker too the body
  drifts sideways and falls after ~1.5 s (the table shows the CPU tracker's failure next to the
  device's: same reason, same step);
* ``pd`` on the stand clip (10 s of standing with arm and weight shifts): tracked to the end, the
  residual-free throughput figure;
* ``pd+residual`` on the walk: the residual baseline, tracked to the end;
* on request (``--rows``): ``pd+balance`` (``pd`` with ``balance=1.0``, the stance-leg /
  swing-foot balance feedback of trackers/pd.py).

Per row: worlds tracked to the end (``success``); **tracked clip-s / s** counts only those worlds'
clip-seconds per wall second of the device loop (0 when none tracked), **simulated clip-s / s**
everything simulated (worlds stop at their failure, ``stop_on_failure`` as ``project``); end to
end (host setup, upload, capture, loop, download into TrackResults); world-steps / s; and bare
``mujoco_warp.step`` world-steps / s for the same humanoid, batch and timestep (reference start
pose, ctrl 0; a CUDA graph of one step replayed, as MuJoCo Warp's testspeed), measured in the same
run. ``--variants`` adds rows at the largest batch with model options that trade accuracy for speed
(solver iterations and tolerance, timestep), each with its own bare step.

Prints a markdown table (date, device, versions, settings) and writes it to ``--out``.

GPU host (see ../shared/tools/device-warp/README.md and docs/warp.md)::

    export PYTHONPATH=/tmp/site:$PWD
    python3 benchmarks/bench_warp.py --out $OUT/bench_warp.md

Local smoke test on Warp's CPU device::

    python benchmarks/bench_warp.py --device cpu --batches 1,2 --duration 0.3 --variants dt4ms --out /tmp/bw.md
"""

from __future__ import annotations

import argparse
import copy
import datetime as _dt
import platform
import sys
import time
from pathlib import Path

import numpy as np

#: name -> (description, {opt field: value}); applied to a copy of the humanoid
VARIANTS = {
    "iter10": ("solver iterations 100 -> 10", {"iterations": 10}),
    "tol1e-4": ("solver tolerance 1e-6 -> 1e-4", {"tolerance": 1e-4}),
    "dt4ms": ("timestep 2 ms -> 4 ms (half the steps)", {"timestep": 0.004}),
    "dt4ms+iter10": ("timestep 4 ms, iterations 10", {"timestep": 0.004, "iterations": 10}),
    "dt3ms": ("timestep 2 ms -> 3 ms", {"timestep": 0.003}),
    "euler": ("integrator implicitfast -> Euler", {"integrator": 0}),
    "ls10": ("line-search iterations 50 -> 10", {"ls_iterations": 10}),
    "cg": ("solver Newton -> CG", {"solver": 1}),
    "elliptic": ("friction cone pyramidal -> elliptic", {"cone": 1}),
    # not model options: backend capacities and the CUDA graph length
    "cap16x64": ("nconmax 32 -> 16, njmax 128 -> 64", {"nconmax": 16, "njmax": 64}),
    "chunk100": ("CUDA graph of 20 -> 100 steps", {"chunk": 100}),
    # QPOptions fields (qp rows only)
    "qpblock1": ("QP kernel 1 thread per block (QPOptions.block_dim; the default since session 7)", {"qp": {"block_dim": 1}}),
    "qpblock4": ("QP kernel 4 threads per block", {"qp": {"block_dim": 4}}),
    "qpblock8": ("QP kernel 8 threads per block", {"qp": {"block_dim": 8}}),
    "qpblock32": ("QP kernel 32 threads per block (one warp of worlds)", {"qp": {"block_dim": 32}}),
    "qpblock256": ("QP kernel 256 threads per block (Warp's default block)", {"qp": {"block_dim": 256}}),
    "qpctrl6": ("QP solved every 6 steps instead of 3 (QPOptions.ctrl_every)", {"qp": {"ctrl_every": 6}}),
    "qpsat4": ("at most 4 torque-limit rows instead of 12 (QPOptions.max_saturated)", {"qp": {"max_saturated": 4}}),
    "qprounds0": ("limit re-solves all in one thread per world (QPOptions.limit_rounds 0; CUDA default: all parallel)", {"qp": {"limit_rounds": 0}}),
    "qprounds2": ("2 parallel rounds of limit re-solves, the rest serial (QPOptions.limit_rounds)", {"qp": {"limit_rounds": 2}}),
    "qpres54": ("up to 54 limit re-solves (QPOptions.max_resolves; before session 8) instead of 4", {"qp": {"max_resolves": 54}}),
    "qpres8": ("up to 8 limit re-solves (QPOptions.max_resolves) instead of 4", {"qp": {"max_resolves": 8}}),
    "qpiters64": ("up to 64 active-set iterations per force solve (QPOptions.iters; before session 9)", {"qp": {"iters": 64}}),
    "qpiters12": ("up to 12 active-set iterations per force solve (QPOptions.iters)", {"qp": {"iters": 12}}),
    "qpiters16": ("up to 16 active-set iterations per force solve (QPOptions.iters)", {"qp": {"iters": 16}}),
    "qplaunchall": ("every QP phase kernel launched at every step, each returning off control steps (before session 9)", {"skip_idle": False}),
    "qptree": ("task Hessian factored on the kinematic tree, one thread per world (QPOptions.factor; CUDA default tile)", {"qp": {"factor": "tree"}}),
}

#: keys of VARIANTS that are track_batch_warp arguments rather than model options
_RUN_KEYS = ("nconmax", "njmax", "chunk", "qp", "skip_idle")

#: row labels -> (track_batch_warp method, extra options)
LABELS = {"qp": ("qp", {}), "pd": ("pd", {}), "pd+balance": ("pd", {"balance": 1.0}), "pd+residual": ("pd+residual", {})}

#: (method, clip kind) rows, in order
ROWS = (("qp", "walk"), ("qp", "stand"), ("pd", "walk"), ("pd", "stand"), ("pd+residual", "walk"))
#: rows that track to the end (the model-choice variants are measured on these)
TRACKING_ROWS = (("qp", "walk"), ("qp", "stand"), ("pd", "stand"), ("pd+residual", "walk"))


def cpu_track(label: str, model, ref):
    """The CPU tracker of a row label (C MuJoCo): trackers.track(method qp) or track_pd."""
    from physproj.trackers import track, track_pd

    if label == "qp":
        return track(model, ref, method="qp")
    return track_pd(model, ref, residual=(label == "pd+residual"), **LABELS[label][1])


def _device_label(wp, dev) -> str:
    name = dev.name
    try:
        import torch

        if dev.is_cuda and torch.cuda.is_available():
            name = torch.cuda.get_device_name(dev.ordinal)
    except Exception:  # torch absent or without CUDA: Warp's name is fine
        pass
    return f"{dev.alias}: {name}"


def bare_step(wp, mjw, model, ref, nworld: int, nsteps: int, dev, *, graph: bool, nconmax, njmax, deterministic: bool = False):
    """World-steps per second of ``mujoco_warp.step`` alone; ``(steps_per_s, contacts per world)``
    (``deterministic``: MuJoCo Warp's ``opt.deterministic``, off by default as in the tracker)."""
    from physproj.warp.backend import make_batch_data

    with wp.ScopedDevice(dev):
        m = mjw.put_model(model)
        m.opt.warn_overflow = 0
        m.opt.deterministic = bool(deterministic)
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
    from physproj.trackers import Reference

    short = Reference.from_qpos(model, ref.qpos_frames[:16], ref.fps)  # 0.5 s at 30 fps
    out = []
    for m in ("qp", "pd", "pd+residual"):
        meth, extra = LABELS[m]
        cpu = cpu_track(m, model, short)
        w = pw.track_batch_warp([model], [short], method=meth, device=dev, graph=graph, chunk=chunk, **extra)[0]
        n = min(cpu.num_steps, w.num_steps)
        e = np.linalg.norm(hum.body_positions(w.qpos[:n]) - hum.body_positions(cpu.qpos[:n]), axis=-1)
        out.append(
            f"{m}: body positions mean {1e3 * e.mean():.2f} mm, max {1e3 * e.max():.2f} mm over {n} steps; "
            f"success {w.success}/{cpu.success}, frames {w.frames_tracked}/{cpu.frames_tracked}"
        )
    return "; ".join(out)


def _variant(model, name: str):
    m = copy.deepcopy(model)
    for k, v in VARIANTS[name][1].items():
        if k not in _RUN_KEYS:
            setattr(m.opt, k, v)
    return m


def _run_opts(name, a) -> dict:
    """nconmax / njmax / chunk of a row: the command line's, overridden by the variant's."""
    o = {"nconmax": a.nconmax, "njmax": a.njmax, "chunk": a.chunk}
    if name:
        o.update({k: v for k, v in VARIANTS[name][1].items() if k in _RUN_KEYS})
    return o


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--device", default=None, help="Warp device (default: cuda:0 if present, else cpu)")
    ap.add_argument("--batches", default="1,32,256,1024", help="comma-separated batch sizes")
    ap.add_argument("--duration", type=float, default=10.0, help="clip length, s")
    ap.add_argument("--rows", default=",".join(f"{m}:{k}" for m, k in ROWS), help="method:clip pairs, comma-separated")
    ap.add_argument("--variants", default="", help=f"comma-separated, at the largest batch: {', '.join(VARIANTS)}")
    ap.add_argument("--variant-batches", default="", help="comma-separated batch sizes for the variants (default: the largest of --batches)")
    ap.add_argument("--bare-steps", type=int, default=500, help="steps of the bare-step measurement")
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

    import physproj.warp as pw
    import physproj.warp.batch as pwb
    from physproj.warp.qp import QPOptions

    wp.config.log_level = wp.LOG_WARNING  # no per-module load lines
    from physproj.humanoid import build_humanoid
    from physproj.procedural import generate
    from physproj.trackers import Reference
    from physproj.warp.backend import DEFAULT_NCONMAX, DEFAULT_NJMAX, resolve_device

    dev = resolve_device(a.device)
    batches = [int(b) for b in a.batches.split(",")]
    rows_wanted = [tuple(r.split(":")) for r in a.rows.split(",") if r]
    variants = [v for v in a.variants.split(",") if v]
    for v in variants:
        if v not in VARIANTS:
            raise SystemExit(f"unknown variant {v!r}; choose: {', '.join(VARIANTS)}")
    graph = dev.is_cuda and not a.no_graph

    clips = {}
    for kind in sorted({k for _, k in rows_wanted}):
        mo = generate(kind, duration=a.duration).motion
        hum = build_humanoid(mo.skeleton, reference=mo)
        q = hum.qpos_from_motion(mo)
        ref = Reference.from_qpos(hum.model, q, mo.fps, duration=mo.num_frames / mo.fps)
        clips[kind] = (mo, hum, q, ref)

    def ref_for(kind, model):
        mo, hum, q, ref = clips[kind]
        if model is hum.model:
            return ref
        return Reference.from_qpos(model, q, mo.fps, duration=mo.num_frames / mo.fps)

    # warm-up: load / compile every module (and the kernel cache) outside the measurements
    t0 = time.perf_counter()
    mo, hum, q, ref = clips[rows_wanted[0][1]]
    short = Reference.from_qpos(hum.model, ref.qpos_frames[:4], mo.fps)
    for lab in sorted({m for m, _ in rows_wanted}):
        meth, extra = LABELS[lab]
        pw.track_batch_warp([hum.model], [short], method=meth, device=dev, graph=graph, chunk=a.chunk, **extra)
    warm_s = time.perf_counter() - t0
    print(f"warm-up (compile/load) {warm_s:.1f} s on {_device_label(wp, dev)}", file=sys.stderr)
    agree = agreement(pw, hum, hum.model, ref, dev, graph=graph, chunk=a.chunk)
    print(f"agreement with the CPU trackers: {agree}", file=sys.stderr)

    cpu_rows = []  # (method, kind, loop, wall, steps, success, fail_reason)
    if not a.no_cpu_baseline:
        for m, kind in rows_wanted:
            _, h, _, r = clips[kind]
            tr = cpu_track(m, h.model, r)
            cpu_rows.append((m, kind, tr.info["loop_s"], tr.wall_s, tr.num_steps, tr.success, tr.fail_reason, r))

    bare_cache: dict[tuple, tuple[float, float]] = {}
    rows = []

    def measure(m, kind, B, variant=None):
        _, h, _, _ = clips[kind]
        model = h.model if variant is None else _variant(h.model, variant)
        r = ref_for(kind, model)
        ro = _run_opts(variant, a)
        meth, extra = LABELS[m]
        qp_fields = ro.pop("qp", None)
        pwb._SKIP_IDLE_QP = bool(ro.pop("skip_idle", True))  # variant qplaunchall: False for its row only
        if qp_fields is not None:
            extra = {**extra, "qp_options": QPOptions(**qp_fields)}
        t0 = time.perf_counter()
        res = pw.track_batch_warp([model] * B, [r] * B, method=meth, device=dev, graph=graph, **ro, **extra)
        wall = time.perf_counter() - t0
        inf = res[0].info
        loop = inf["loop_s"]
        steps = sum(x.num_steps for x in res)
        ok = [x for x in res if x.success]
        tracked_steps = sum(x.num_steps for x in ok)
        stops: dict[str, int] = {}
        for x in res:
            if not x.success:
                k = str(x.fail_reason).split(":")[0]
                stops[k] = stops.get(k, 0) + 1
        first_fail = next((x.fail_reason for x in res if not x.success), None)
        # the QP's own options leave the model and the bare step as they are
        key = (kind, B, None if variant and set(VARIANTS[variant][1]) <= {"qp", "skip_idle"} else variant)
        if key not in bare_cache:
            bare_cache[key] = bare_step(
                wp, mjw, model, r, B, a.bare_steps, dev, graph=graph, nconmax=ro["nconmax"], njmax=ro["njmax"]
            )
        sps, ncon = bare_cache[key]
        row = dict(
            method=m, kind=kind, B=B, variant=variant, loop=loop, wall=wall, dt=r.dt, nsteps=r.num_steps,
            tracked=tracked_steps * r.dt / loop, simulated=steps * r.dt / loop, e2e=tracked_steps * r.dt / wall,
            track_sps=steps / loop, bare_sps=sps, bare_ncon=ncon, ok=len(ok), stops=stops, first_fail=first_fail,
            frac=steps / (B * r.num_steps), capture=inf["compile_s"], down=inf["download_s"],
            worst=float(np.mean([x.worst_deviation for x in res])),
        )
        rows.append(row)
        print(
            f"{m:12s} {kind:6s} {variant or '':12s} B={B:5d} loop {loop:7.2f} s tracked {row['tracked']:9.1f} clip-s/s "
            f"simulated {row['simulated']:9.1f}  e2e {row['e2e']:8.1f}  track {row['track_sps']:11,.0f} st/s  "
            f"bare {sps:11,.0f} st/s  ok {len(ok)}/{B}  {first_fail or ''}",
            file=sys.stderr,
        )
        save(render(rows, cpu_rows))  # partial results survive a time limit

    def render(rows, cpu_rows) -> str:
        mo0, h0, _, r0 = clips[rows_wanted[0][1]]
        m0 = h0.model
        lines = [
            "# Warp backend throughput",
            "",
            f"- date: {_dt.datetime.now().astimezone().strftime('%Y-%m-%d %H:%M %Z')}",
            f"- device: {_device_label(wp, dev)} (host {platform.node()}, {platform.processor() or platform.machine()})",
            f"- warp-lang {wp.__version__}, mujoco-warp {getattr(mjw, '__version__', '?')}, mujoco {mujoco.__version__}, "
            f"python {platform.python_version()}",
            f"- clips: procedural {', '.join(clips)}, {a.duration:g} s ({r0.num_steps} steps of {r0.dt:g} s); humanoid nq {m0.nq}, "
            f"nv {m0.nv}, nu {m0.nu}, ngeom {m0.ngeom}; solver Newton, iterations {m0.opt.iterations}, "
            f"ls_iterations {m0.opt.ls_iterations}, pyramidal cone, implicitfast",
            f"- nconmax {a.nconmax or DEFAULT_NCONMAX} (per world, pooled), njmax {a.njmax or DEFAULT_NJMAX}; "
            f"CUDA graphs {'on, ' + str(a.chunk) + ' steps per graph (the QP rows: rounded up to a multiple of QPOptions.ctrl_every, ' + str(-(-a.chunk // QPOptions().ctrl_every) * QPOptions().ctrl_every) + ' by default)' if graph else 'off'}; warm-up (compile/load) {warm_s:.1f} s",
            f"- bare step: mujoco_warp.step only, reference start pose, ctrl = 0, {a.bare_steps} steps, same batch",
            f"- agreement with the CPU tracker on this device (first 0.5 s of the {rows_wanted[0][1]}, Warp / CPU): {agree}",
            "- tracked clip-s / s: clip-seconds of the worlds that tracked to the end per second of the device loop; "
            "simulated: all clip-seconds run (failed worlds stop at their failure); end to end: tracked clip-s per "
            "second of the whole track_batch_warp call",
            "",
            "| method | clip | variant | worlds | tracked to the end | tracked clip-s / s (loop) | simulated clip-s / s | "
            "end to end clip-s / s | tracking world-steps / s | bare step world-steps / s | bare contacts / world | "
            "tracking / bare | mean worst deviation m | loop s | capture s | download s | first failure |",
            "|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|",
        ]
        for r in rows:
            lines.append(
                f"| {r['method']} | {r['kind']} | {r['variant'] or '-'} | {r['B']} | {r['ok']}/{r['B']} | {r['tracked']:,.1f} | "
                f"{r['simulated']:,.1f} | {r['e2e']:,.1f} | {r['track_sps']:,.0f} | {r['bare_sps']:,.0f} | {r['bare_ncon']:.1f} | "
                f"{r['track_sps'] / r['bare_sps']:.2f} | {r['worst']:.3f} | {r['loop']:.2f} | {r['capture']:.2f} | "
                f"{r['down']:.2f} | {r['first_fail'] or '-'} |"
            )
        if variants:
            lines += ["", "Variants: " + "; ".join(f"`{v}`: {VARIANTS[v][0]}" for v in variants) + "."]
        if cpu_rows:
            lines += ["", "CPU tracker on the same clips (C MuJoCo: `track(method='qp')` for qp, `track_pd` otherwise; one core of this host):", ""]
            lines += ["| method | clip | clip-s / s (loop) | steps / s | tracked to the end | failure |"]
            lines += ["|---|---|---:|---:|---:|---|"]
            for m, kind, loop, wall, n, ok, why, r in cpu_rows:
                lines.append(f"| {m} | {kind} | {n * r.dt / loop:,.1f} | {n / loop:,.0f} | {int(ok)}/1 | {why or '-'} |")
        return "\n".join(lines) + "\n"

    def save(text: str) -> None:
        if a.out:
            a.out.parent.mkdir(parents=True, exist_ok=True)
            a.out.write_text(text)

    for m, kind in rows_wanted:
        for B in batches:
            measure(m, kind, B)
    vbatches = [int(b) for b in a.variant_batches.split(",") if b] or [max(batches)]
    for VB in vbatches:
        for v in variants:
            for m, kind in rows_wanted:
                if (m, kind) in TRACKING_ROWS and (m == "qp" or not {"qp", "skip_idle"} & set(VARIANTS[v][1])):
                    measure(m, kind, VB, v)

    text = render(rows, cpu_rows)
    print(text)
    save(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
