"""Where identical Warp worlds first part: the state (physics) or the torques (controller).

Tracks ``--worlds`` copies of one procedural walk twice per mode (``opt.deterministic`` on, off)
and prints, for each recorded field (qpos, qvel, torques, contact_forces), the first step at which
it differs between worlds of one run and between the two runs, with the difference there and the
largest over the clip. Session 21 (docs/warp.md, Determinism) found, on an H200 with the mode on,
contact forces parting one step before the state, at the first change of the contact set.

GPU host (docs/warp.md for the staging)::

    python3 benchmarks/probe_determinism.py --methods qp,pd --duration 0.4

Smoke run on Warp's CPU device (every field agrees there: no step printed)::

    python benchmarks/probe_determinism.py --device cpu --methods pd --worlds 2 --duration 0.1
"""

from __future__ import annotations

import argparse

import numpy as np

FIELDS = ("qpos", "qvel", "torques", "contact_forces")


def first_difference(pairs, field: str) -> tuple[int | None, float, float]:
    """``(first step that differs or None, difference there, largest difference)`` over ``pairs``
    of TrackResults, compared on their common steps."""
    n = min(min(a.num_steps, b.num_steps) for a, b in pairs)
    d = np.max([np.abs(getattr(b, field)[:n] - getattr(a, field)[:n]).reshape(n, -1).max(axis=1) for a, b in pairs], axis=0)
    nz = np.nonzero(d)[0]
    return (int(nz[0]), float(d[nz[0]]), float(d.max())) if nz.size else (None, 0.0, 0.0)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--device", default="cuda:0")
    ap.add_argument("--methods", default="qp,pd")
    ap.add_argument("--worlds", type=int, default=8)
    ap.add_argument("--duration", type=float, default=0.4, help="walk length, s")
    a = ap.parse_args(argv)

    from physproj.humanoid import build_humanoid
    from physproj.procedural import generate
    from physproj.trackers import Reference
    from physproj.warp import track_batch_warp

    mo = generate("walk", duration=a.duration).motion
    hum = build_humanoid(mo.skeleton, reference=mo)
    ref = Reference.from_qpos(hum.model, hum.qpos_from_motion(mo), mo.fps, duration=mo.num_frames / mo.fps)
    B = a.worlds
    graph = str(a.device).startswith("cuda")
    for method in a.methods.split(","):
        for det in (True, False):
            runs = [track_batch_warp([hum.model] * B, [ref] * B, method=method, device=a.device, graph=graph, deterministic=det)
                    for _ in range(2)]
            for label, pairs in (("between worlds", [(runs[0][0], r) for r in runs[0][1:]]),
                                 ("run to run", list(zip(runs[0], runs[1])))):
                parts = []
                for f in FIELDS:
                    k, at, worst = first_difference(pairs, f)
                    parts.append(f"{f} " + ("equal" if k is None else f"from step {k} ({at:.2e}; max {worst:.3g})"))
                print(f"{method} deterministic={det} {label}: " + ", ".join(parts), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
