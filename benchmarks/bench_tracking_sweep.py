"""A/B sweep of tracker settings on many short clips: how many track to the end.

    python benchmarks/bench_tracking_sweep.py --set a                      # defaults
    python benchmarks/bench_tracking_sweep.py --set a --gains anchor_swing=1.0
    python benchmarks/bench_tracking_sweep.py --set b --weights pose=0.3 --method qp
    python benchmarks/bench_tracking_sweep.py --set a --options ctrl_every=1 mu_scale=1.0
    python benchmarks/bench_tracking_sweep.py --set a --ground root --gains anchor_home=0   # the session-18 tracker

Single clips flip both ways under small changes (a tracker on the edge of balance), so a
tracker change is judged on the count over a set, and confirmed on the second, disjoint set:

* ``a`` (50 clips): Bandai walks (every 2nd, 16), runs (every 2nd, 10), walk-turns (every 2nd,
  8), dashes (every 3rd, 4); CMU 08_01, 131_01-03; both MDM results; DeepMimic walk, run, jog,
  jump, roll, kick, punch, stealthy walk, spin, dance_a.
* ``b`` (34 clips here): the Bandai clips between those of ``a`` (walks, runs, turns, dashes) and
  DeepMimic walk_to_ready_mirror.
* ``c`` (16 clips, held out of ``a`` and ``b``, session 15): the Bandai runs past the first 20 (12, among them
  the projection benchmark's dataset-2_run_normal_001-004) and the dashes between those of ``a`` and ``b`` (4).
* ``g`` (26 clips): generated motion, the first sample of every file of ``mdm/rhythmic_joints``
  (another diffusion model's dances: they hover 10-40 cm up for long stretches) and
  ``mdm/results``, tracked with :meth:`~physproj.trackers.QPGains.generated` (what the diffusion
  hook passes; ``--gains`` override its fields). Session 11: 2/26 tracked to the end of 4 s, mean
  tracked fraction 0.249, nearly every failure ``pose`` within 0.2-1.7 s.

``--feasibility`` projects nothing: it prints, per clip, the contact-feasibility check
(:func:`physproj.metrics.feasibility.contact_feasibility`) of the reference the tracker would follow (retargeted and
grounded, as ``project`` prepares it): the unexplained force mean / p95 and torque mean in body weights (body weight x
1 m), i.e. how far the clip is from anything floor contacts can produce (session 16: set g's generated dances
0.16-0.63 mean force and 0.14-0.30 torque; MDM running_in_circle 0.05 / 0.04).

Each clip is trimmed to ``--seconds`` (4) and projected with ``project(method=--method)`` (``qp``
by default: the QP with re-planning, no MPC hand-over), two worker processes. Prints one line
per clip and a summary: clips tracked to the end, mean tracked fraction, mean deviation (MPJPE to
the input) of the tracked clips.
"""

from __future__ import annotations

import argparse
import os
import time
from multiprocessing import Pool
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"


def clips(name: str) -> list[Path]:
    """The clip files of set ``name`` (``a``, ``b``, ``c`` or ``g``)."""
    bandai = DATA / "bvh" / "bandai"
    walks = sorted(bandai.glob("dataset-*_walk_*.bvh"))  # not the walk-turns (hyphen)
    runs = sorted(bandai.glob("dataset-*_run_*.bvh"))
    turns = sorted(bandai.glob("dataset-*walk-turn*.bvh"))
    dashes = sorted(bandai.glob("dataset-*_dash_*.bvh"))
    dm = DATA / "deepmimic"
    if name == "a":
        sel = walks[::2][:16] + runs[::2][:10] + turns[::2][:8] + dashes[::3][:4]
        sel += [DATA / "bvh" / "cmu" / f for f in ("08_01_trimmed.bvh", "131_01.bvh", "131_02.bvh", "131_03.bvh")]
        sel += sorted((DATA / "mdm" / "results").glob("*.npy"))
        sel += [dm / f"humanoid3d_{k}.txt" for k in ("walk", "run", "jog", "jump", "roll", "kick", "punch", "stealthy_walk", "spin", "dance_a")]
    elif name == "b":
        sel = walks[1::2][:16] + runs[1::2][:10] + turns[1::2][:8] + dashes[1::3][:4]
        sel += [dm / "humanoid3d_walk_to_ready_mirror.txt"]
    elif name == "c":
        sel = runs[20:] + dashes[2::3]
    elif name == "g":
        mdm = DATA / "mdm"
        sel = sorted((mdm / "rhythmic_joints").glob("beataware*.npy")) + sorted((mdm / "results").glob("*.npy"))
    else:
        raise SystemExit(f"unknown set {name!r}; choose one of: a, b, c, g")
    return [f for f in sel if f.is_file()]


_INT_OPTIONS = ("ctrl_every", "hull", "iters", "max_saturated", "max_resolves", "limit_rounds", "block_dim")


def _parse(items: list[str]) -> dict[str, float | str]:
    out: dict[str, float | str] = {}
    for it in items:
        k, _, v = it.partition("=")
        try:
            out[k] = float(v)
        except ValueError:  # a word, e.g. factor=tile
            out[k] = v
    return out


def _one(args: tuple[Path, dict[str, float], dict[str, float], dict[str, float], str, float, str, bool, bool | str]) -> tuple[str, bool, float, float, float, str]:
    f, gains, weights, extra, method, seconds, backend, generated, ground = args
    from physproj.io import load
    from physproj.projection import project
    from physproj.trackers.qp import QPGains, QPWeights

    m = load(f)[0]
    n = min(m.num_frames, int(seconds * m.fps))
    m = m.slice(0, n) if n < m.num_frames else m
    opts: dict[str, Any] = {k: (int(v) if k in _INT_OPTIONS and float(v).is_integer() else v) for k, v in extra.items()}
    if backend == "warp":
        import dataclasses

        from physproj.warp.qp import QPOptions

        base = QPOptions()
        fields = set(QPOptions.__dataclass_fields__) - {"gains", "weights"}
        qo = {k: (int(v) if k in _INT_OPTIONS else v) for k, v in opts.items() if k in fields}
        opts = {k: v for k, v in opts.items() if k not in qo}
        if method in ("qp", "auto"):
            g0 = QPGains.generated() if generated else base.gains
            opts["qp_options"] = dataclasses.replace(
                base, gains=dataclasses.replace(g0, **gains), weights=dataclasses.replace(base.weights, **weights), **qo
            )
        opts["device"] = "cpu"
    else:
        if generated and method in ("qp", "auto", "qp+mpc"):
            opts["gains"] = QPGains.generated(**gains)
        elif gains:
            opts["gains"] = QPGains(**gains)
        if weights:
            opts["weights"] = QPWeights(**weights)
    t0 = time.perf_counter()
    r = project(m, method=method, metrics=False, backend=backend, ground=ground, **opts)
    return f.name, bool(r.success), r.frames_tracked / r.frames, float(r.deviation_mm), time.perf_counter() - t0, r.fail_reason or ""


def _feasibility(args: tuple[Path, float]) -> tuple[str, float, float, float]:
    f, seconds = args
    from physproj.io import load
    from physproj.metrics.feasibility import contact_feasibility
    from physproj.projection import prepare_reference

    m = load(f)[0]
    n = min(m.num_frames, int(seconds * m.fps))
    m = m.slice(0, n) if n < m.num_frames else m
    hum, m, _, _, grounded = prepare_reference(m)
    r = contact_feasibility(hum.model, grounded.qpos, m.fps)
    return f.name, float(r.unexplained_force), float(r.unexplained_force_p95), float(r.unexplained_torque)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--set", default="a", choices=("a", "b", "c", "g"))
    ap.add_argument("--method", default="qp")
    ap.add_argument("--seconds", type=float, default=4.0)
    ap.add_argument("--gains", nargs="*", default=[], metavar="NAME=VALUE", help="QPGains fields")
    ap.add_argument("--weights", nargs="*", default=[], metavar="NAME=VALUE", help="QPWeights fields")
    ap.add_argument("--options", nargs="*", default=[], metavar="NAME=VALUE", help="other tracker keyword arguments (ctrl_every, mu_scale, contact_tol; on the warp backend any QPOptions field)")
    ap.add_argument("--only", default="", metavar="SUBSTRING", help="only the set's clips whose file name contains this (e.g. _run_)")
    ap.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    ap.add_argument("--ground", default="auto", choices=("auto", "legs", "root", "off"),
                    help="the reference's grounding: the leg-IK foot lock, the root foot lock of sessions 1-18, none, "
                    "or auto (default: as physproj clean, root for set g's generated clips, legs for the rest)")
    ap.add_argument("--feasibility", action="store_true", help="print the contact feasibility of each clip's grounded reference instead of tracking")
    ap.add_argument("--backend", default="mujoco", choices=("mujoco", "warp"), help="warp: MuJoCo Warp on Warp's CPU device, one clip per call (no re-planning)")
    a = ap.parse_args()
    if not DATA.is_dir():
        print(f"{DATA} not found: shared data absent; nothing to run")
        return 0
    from physproj.clean import resolve_foot_lock

    files = [f for f in clips(a.set) if a.only in f.name]
    gains, weights, extra = _parse(a.gains), _parse(a.weights), _parse(a.options)
    if a.feasibility:
        with Pool(a.workers) as pool:
            feas = pool.map(_feasibility, [(f, a.seconds) for f in files], chunksize=1)
        for name, fm, fp, tm in feas:
            print(f"{name[:45]:45s} unexplained force {fm:.3f} (p95 {fp:.3f}) torque {tm:.3f} body weights")
        n = max(len(feas), 1)
        print(f"set {a.set}: reference unexplained force mean {sum(r[1] for r in feas) / n:.3f}, torque mean {sum(r[3] for r in feas) / n:.3f} body weights")
        return 0
    with Pool(a.workers) as pool:
        lock = resolve_foot_lock(a.ground, "", "generated" if a.set == "g" else "auto")  # as physproj clean
        ground = False if lock == "off" else lock  # project's ground takes the lock names
        res = pool.map(_one, [(f, gains, weights, extra, a.method, a.seconds, a.backend, a.set == "g", ground) for f in files], chunksize=1)
    for name, ok, frac, dev, wall, why in res:
        print(f"{name[:45]:45s} {'ok' if ok else '--'} {frac:.2f} {dev:6.0f} mm {wall:5.1f} s  {'' if ok else why[:80]}")
    ok = [r for r in res if r[1]]
    dev = sum(r[3] for r in ok) / max(len(ok), 1)
    print(f"set {a.set}, ground {lock}, method {a.method}, backend {a.backend}, gains {('generated ' if a.set == 'g' else '') + str(gains or 'default')}, weights {weights or 'default'}, options {extra or 'default'}: "
          f"{len(ok)}/{len(res)} tracked to the end, mean tracked fraction {sum(r[2] for r in res) / len(res):.3f}, "
          f"mean deviation of the tracked {dev:.0f} mm")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
