"""Batch cleaning throughput: clips per second with 1 and 2 local workers and with Ray.

    python benchmarks/bench_batch.py --clips 8 --out benchmarks/results/batch.md

Clips are procedural 2 s walks with artifacts (no data download), all engines on the same folder;
the outputs of every engine are compared byte for byte.
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import tempfile
import time
from pathlib import Path


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--clips", type=int, default=8)
    ap.add_argument("--duration", type=float, default=2.0)
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    from physproj.clean import CleanOptions, clean
    from physproj.io import save
    from physproj.procedural import Artifacts, generate

    root = Path(tempfile.mkdtemp(prefix="physproj-batch-"))
    src = root / "in"
    src.mkdir()
    for i in range(a.clips):
        clip = generate("walk", duration=a.duration, fps=30, artifacts=Artifacts(skate=0.2, float=0.03), seed=i)
        save([clip.motion], src / f"walk_{i:03d}.npz", "npz")
    rows, outs = [], {}
    runs = [("local", 1), ("local", 2), ("ray", 2)]
    for engine, workers in runs:
        out = root / f"{engine}{workers}"
        t0 = time.perf_counter()
        if engine == "ray":
            import ray

            ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)
        try:
            s = clean([src], out, CleanOptions(engine=engine, workers=workers))
        finally:
            if engine == "ray":
                ray.shutdown()
        dt = time.perf_counter() - t0
        ok = sum(r.get("status") == "ok" for r in s.records)
        outs[(engine, workers)] = {p.name: p.read_bytes() for p in out.glob("*.npz")}
        rows.append(f"| {engine} | {workers} | {a.clips} | {ok} | {dt:.1f} | {a.clips / dt:.2f} | {a.clips * a.duration / dt:.2f} |")
        print(rows[-1], flush=True)
    same = all(v == outs[runs[0][:2]] for v in outs.values())
    text = (
        f"# Batch cleaning benchmark\n\nDate: {datetime.date.today()}  \nMachine: {platform.machine()}, {os.cpu_count()} cores, "
        f"Python {platform.python_version()}  \nClips: {a.clips} procedural walks of {a.duration:g} s; wall time includes worker start-up "
        "(spawned processes import MuJoCo; Ray starts a local cluster).\n\n"
        "| engine | workers | clips | ok | wall s | clips / s | clip-seconds / s |\n|---|---|---|---|---|---|---|\n"
        + "\n".join(rows)
        + f"\n\nOutputs byte-identical across engines and worker counts: {same}\n\n"
        "On a multi-node Ray cluster: start it (`ray start --head` on one node, `ray start --address HEAD:6379` on the others), "
        "put the inputs and the output folder on storage every node sees, and run `physproj clean DIR -o OUT --engine ray "
        "--address HEAD:6379`; each input file is one Ray task, results come back to the driver, which writes every output "
        "atomically and the manifest.\n"
    )
    if a.out:
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        Path(a.out).write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
