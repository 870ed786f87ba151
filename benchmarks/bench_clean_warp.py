"""``physproj clean --backend warp`` on a folder: the clips of all files in one Warp run against one run per clip.

Writes ``--clips`` procedural clips (walks and stands of ``--duration`` s at several speeds and body
heights, one ``.npz`` file each) to a temporary folder, then times ``physproj.clean.clean`` over the
folder with ``batch = --clips`` (one run, one world per clip) and ``batch = 1`` (a run per clip, the
behaviour before session 8; over the first ``--single`` files only, when given: on a GPU one world
runs ~400x slower than 1024), same process, same device, in that order after a warm-up clean of one
clip (kernel compilation). Prints a markdown table (date, machine, device) and writes it to ``--out``.

    python benchmarks/bench_clean_warp.py --clips 8 --duration 2 --out /tmp/clean_warp.md       # Warp's CPU device
    python3 benchmarks/bench_clean_warp.py --clips 256 --duration 10 --single 4 --workers 14 --out $OUT/clean_warp.md   # GPU host
"""

from __future__ import annotations

import argparse
import datetime as _dt
import sys
import tempfile
import time
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clips", type=int, default=8)
    ap.add_argument("--duration", type=float, default=2.0)
    ap.add_argument("--workers", type=int, default=1, help="clean --workers: processes for the host work (default 1)")
    ap.add_argument("--single", type=int, default=None, help="files cleaned one run per clip (default: all)")
    ap.add_argument("--out", type=Path, default=None)
    a = ap.parse_args(argv)

    import warp as wp

    from physproj.clean import CleanOptions, clean
    from physproj.io import save
    from physproj.procedural import generate

    sys.path.insert(0, str(Path(__file__).parent))
    import os
    import platform

    from _machine import cpu_name

    wp.config.quiet = True
    rows = []
    with tempfile.TemporaryDirectory() as d:
        src = Path(d) / "in"
        src.mkdir()
        for i in range(a.clips):
            kind = ("walk", "stand")[i % 2]
            clip = generate(kind, duration=a.duration, speed=None if kind == "stand" else 0.9 + 0.1 * (i % 4), height=1.6 + 0.05 * (i % 5), seed=i)
            save([clip.motion], src / f"{kind}_{i:03d}.npz", "npz")
        warm = Path(d) / "warm"
        warm.mkdir()
        save([generate("walk", duration=0.2).motion], warm / "w.npz", "npz")
        clean([warm], Path(d) / "warm_out", CleanOptions(method="qp", backend="warp", batch=1))
        one = Path(d) / "one"
        one.mkdir()
        for f in sorted(src.glob("*.npz"))[: a.single or a.clips]:
            (one / f.name).write_bytes(f.read_bytes())
        for batch, folder in ((a.clips, src), (1, one)):
            t0 = time.perf_counter()
            s = clean([folder], Path(d) / f"out{batch}", CleanOptions(method="qp", backend="warp", batch=batch, workers=a.workers))
            wall = time.perf_counter() - t0
            ok = sum(bool(r.get("success")) for r in s.records)
            rows.append((batch, wall, ok, len(s.records)))
    dev = wp.get_device()
    lines = [
        f"- date: {_dt.datetime.now(_dt.timezone.utc):%Y-%m-%d %H:%M} UTC; {platform.system()} {platform.machine()}, {cpu_name()}, {os.cpu_count()} cores; Warp device {dev.alias} ({dev.name})",
        f"- `bench_clean_warp.py --clips {a.clips} --duration {a.duration}{f' --single {a.single}' if a.single else ''} --workers {a.workers}`: {a.clips} files of one procedural clip each "
        f"(walks and stands, {a.duration} s, several speeds and body heights), method qp",
        "",
        "| --batch | files | Warp runs | wall s | clip-s per wall s | tracked to the end |",
        "|---:|---:|---:|---:|---:|---:|",
    ]
    for batch, wall, ok, n in rows:
        lines.append(f"| {batch} | {n} | {-(-n // batch)} | {wall:.1f} | {n * a.duration / wall:.2f} | {ok}/{n} |")
    text = "\n".join(lines) + "\n"
    print(text)
    if a.out is not None:
        a.out.write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
