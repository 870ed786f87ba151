"""Where the GPU time of a batched tracking step goes: device time per kernel (Warp's activity timing).

Tracks ``--worlds`` copies of a procedural clip with ``track_batch_warp`` once to compile, then
again without CUDA graphs under ``wp.timing_begin(cuda_filter=wp.TIMING_KERNEL)`` (each launch
timed by the device; launches are issued one by one from Python, so the wall time of this run is
not a throughput figure: ``bench_warp.py`` is). Prints, per kernel, the device milliseconds per
simulated step (summed over launches; the QP's phases run only every ``ctrl_every`` steps, so
their per-step figure is their cost amortised), the launches and the share of all kernel time;
MuJoCo Warp's step kernels and physproj's are told apart by name.

GPU host (docs/warp.md)::

    python3 benchmarks/profile_warp.py --worlds 1024 --out $OUT/profile.md

Warp's CPU device records no kernel activity: the script says so and exits 1.
"""

from __future__ import annotations

import argparse
import collections
import datetime as _dt
import re
import sys
import time
from pathlib import Path

import numpy as np

#: physproj's own kernels (the rest is MuJoCo Warp's step)
_OURS = ("_qp_", "_touching", "_record_state", "_monitor", "_post", "_contact_check", "_pd_control")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--method", default="qp", choices=("qp", "pd", "pd+residual"))
    ap.add_argument("--kind", default="walk", help="procedural clip kind (default walk)")
    ap.add_argument("--duration", type=float, default=0.6, help="clip seconds profiled (default 0.6)")
    ap.add_argument("--worlds", type=int, default=1024)
    ap.add_argument("--device", default="cuda:0")
    ap.add_argument("--top", type=int, default=25, help="kernels listed (default 25)")
    ap.add_argument("--out", type=Path, default=None)
    a = ap.parse_args(argv)

    import warp as wp

    from physproj.humanoid import build_humanoid
    from physproj.procedural import generate
    from physproj.trackers import Reference
    from physproj.warp import track_batch_warp

    wp.config.quiet = True
    mo = generate(a.kind, duration=a.duration).motion
    hum = build_humanoid(mo.skeleton, reference=mo)
    ref = Reference.from_qpos(hum.model, hum.qpos_from_motion(mo), mo.fps, duration=mo.num_frames / mo.fps)
    models, refs = [hum.model] * a.worlds, [ref] * a.worlds
    t0 = time.perf_counter()
    track_batch_warp(models, refs, method=a.method, device=a.device, graph=False)  # compile / load
    warm = time.perf_counter() - t0
    wp.timing_begin(cuda_filter=wp.TIMING_KERNEL)
    t1 = time.perf_counter()
    res = track_batch_warp(models, refs, method=a.method, device=a.device, graph=False)
    wall = time.perf_counter() - t1
    results = wp.timing_end()
    if not results:
        print(f"no kernel activity recorded on {a.device} (Warp records CUDA devices only)", file=sys.stderr)
        return 1
    ms = collections.defaultdict(float)
    n = collections.Counter()
    for r in results:
        name = re.sub(r"_[0-9a-f]{6,}$", "", r.name.removeprefix("forward kernel ")).split("__locals__")[0]
        ms[name] += r.elapsed
        n[name] += 1
    steps = ref.num_steps
    total = sum(ms.values())
    ours = sum(v for k, v in ms.items() if k.startswith(_OURS))
    dev = wp.get_device(a.device)
    tracked = sum(bool(r.success) for r in res)
    lines = [
        f"- date: {_dt.datetime.now(_dt.timezone.utc):%Y-%m-%d %H:%M} UTC; device {dev.alias}: {dev.name}; warp-lang {wp.__version__}",
        f"- `{' '.join(['profile_warp.py'] + (argv if argv is not None else sys.argv[1:]))}`: method {a.method}, "
        f"procedural {a.kind} of {a.duration} s ({steps} steps), {a.worlds} worlds, no CUDA graph; "
        f"{tracked}/{a.worlds} tracked to the end; warm-up {warm:.1f} s, profiled run {wall:.1f} s wall",
        f"- all kernels: {total / steps:.3f} device ms per step ({a.worlds / (total / steps) * 1e3:,.0f} world-steps "
        f"per device second); physproj's kernels {ours / total:.1%}, MuJoCo Warp's {1 - ours / total:.1%}",
        "",
        "| kernel | device ms per step | launches | share |",
        "|---|---:|---:|---:|",
    ]
    for k, v in sorted(ms.items(), key=lambda kv: -kv[1])[: a.top]:
        lines.append(f"| `{k}` | {v / steps:.4f} | {n[k]} | {v / total:.1%} |")
    text = "\n".join(lines) + "\n"
    print(text)
    if a.out is not None:
        a.out.write_text(text)
    return 0


if __name__ == "__main__":
    np.seterr(all="ignore")
    sys.exit(main())
