"""How far the grounded reference (what the tracker follows) is from its input, per foot lock.

    python benchmarks/bench_grounding.py [--sets a b c g] [--seconds 4]

For every clip of the tracking-sweep sets (``bench_tracking_sweep.clips``), trimmed to
``--seconds``: ``project``'s own preparation (``prepare_reference``) with each foot lock of
``physproj.preprocess.SKATE_LOCKS``, then per clip group (Bandai, CMU, DeepMimic, generated) the
mean and max MPJPE of the grounded reference to the input (mm; the floor shift included) and the
mean ``geo_skate`` (mm per frame) of the input and of each grounded reference, and the largest
leg-IK residual (mm). Session 19's table (tracking_sweep.md) came from this. No tracking.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_tracking_sweep import DATA, clips  # noqa: E402


def group(name: str) -> str:
    if name.endswith(".npy"):
        return "generated"
    if name.startswith("humanoid3d"):
        return "deepmimic"
    return "cmu" if name[0].isdigit() else "bandai"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sets", nargs="*", default=["a", "b", "c", "g"])
    ap.add_argument("--seconds", type=float, default=4.0)
    a = ap.parse_args()
    if not DATA.is_dir():
        print(f"{DATA} not found: shared data absent; nothing to run")
        return 0
    from physproj.io import load
    from physproj.metrics import compute_metrics, mpjpe
    from physproj.preprocess import SKATE_LOCKS
    from physproj.projection import prepare_reference

    rows: dict[str, dict[str, tuple[float, float, float]]] = {}
    for f in [f for s in a.sets for f in clips(s)]:
        m = load(f)[0]
        n = min(m.num_frames, int(a.seconds * m.fps))
        m = m.slice(0, n) if n < m.num_frames else m
        r = rows.setdefault(f.name, {})
        for lock in SKATE_LOCKS:
            hum, mm, ref_qpos, _, g = prepare_reference(m, ground=lock)
            out = hum.motion_from_qpos(g.qpos, mm.fps, mm)
            skate = compute_metrics(out, humanoid=hum, qpos=g.qpos)["geo_skate"]
            r[lock] = (float(mpjpe(out.positions, mm.positions)), skate, 1e3 * float(g.lock_residual.max()))
            if "input" not in r:
                raw = compute_metrics(hum.motion_from_qpos(ref_qpos, mm.fps, mm), humanoid=hum, qpos=ref_qpos)["geo_skate"]
                r["input"] = (0.0, raw, 0.0)
    print("| clips | input geo_skate | " + " | ".join(f"{k} lock: deviation mean / max, geo_skate, IK residual max" for k in SKATE_LOCKS) + " |")
    print("|---|---:|" + "---|" * len(SKATE_LOCKS))
    for grp in ("bandai", "cmu", "deepmimic", "generated"):
        names = [k for k in rows if group(k) == grp]
        if not names:
            continue
        cells = []
        for lock in SKATE_LOCKS:
            v = np.array([rows[k][lock] for k in names])
            cells.append(f"{v[:, 0].mean():.1f} / {v[:, 0].max():.1f}, {v[:, 1].mean():.2f}, {v[:, 2].max():.1f}")
        inp = np.mean([rows[k]["input"][1] for k in names])
        print(f"| {grp} ({len(names)}) | {inp:.2f} | " + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
