"""The ``physproj clean`` and ``physproj diff`` commands (thin layers over :mod:`physproj.clean`)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from .errors import UsageError
from .io import FORMATS

__all__ = ["add_clean_parser"]


def add_clean_parser(sub: argparse._SubParsersAction) -> None:
    from .cli import _add_read_options, seed_type
    from .clean import FOOT_LOCKS, GAIN_PRESETS
    from .projection import METHODS

    c = sub.add_parser(
        "clean",
        help="project clips onto physically plausible motion",
        description=(
            "Project each clip onto what a simulated humanoid can do (forward MuJoCo simulation, joint torques only). "
            "With one input and an output file name the output is that file; otherwise OUTPUT is a folder and each output "
            "keeps its input's name and format. A clip that still fails is left out unless --keep-failed (exit code 3)."
        ),
    )
    c.add_argument("inputs", nargs="+", metavar="INPUT", help="motion files or folders")
    c.add_argument("-o", "--output", required=True, help="output file (one input) or folder")
    c.add_argument("--method", default="auto", choices=METHODS, help="tracking method (default: auto = first residual-free method that succeeds)")
    c.add_argument("--to", choices=FORMATS, help="output format (default: the input's, or the output file's extension)")
    c.add_argument("--backend", default="mujoco", choices=("mujoco", "warp"), help="simulator: C MuJoCo (default) or MuJoCo Warp (methods qp, the default there, pd, pd+residual)")
    c.add_argument("--report", help="write the per-clip JSON report here")
    c.add_argument("--seed", type=seed_type, default=0, help="random seed, a non-negative integer (default 0)")
    c.add_argument("--keep-failed", action="store_true", help="write clips that failed too (marked failed in the report)")
    c.add_argument("--plot", help="write a visual diff per clip: .png, .gif, .mp4, .html file or a folder")
    c.add_argument("--workers", type=int, default=1, help="parallel worker processes (default 1)")
    c.add_argument(
        "--batch", type=int, default=256, metavar="N",
        help="--backend warp: clips tracked together in one Warp run, one world each (default 256; 1: clip by clip)",
    )
    c.add_argument("--engine", default="local", choices=("local", "ray"), help="local process pool or a Ray cluster")
    c.add_argument("--address", help="Ray cluster address (default: start a local one)")
    c.add_argument("--force", action="store_true", help="redo clips whose outputs are up to date")
    c.add_argument(
        "--window", type=float, default=None, metavar="SECONDS",
        help="track long clips in windows of this length, one continuous simulation in bounded memory "
        "(default: 20 s windows for clips over 60 s; 0 disables)",
    )
    c.add_argument(
        "--smooth", type=float, default=0.0, metavar="HZ",
        help="low-pass the input at this cut-off before tracking, for jittery clips (default 0: off; "
        "it measured worse on real mocap)",
    )
    c.add_argument(
        "--gains", default="auto", choices=GAIN_PRESETS,
        help="QP tracker gains: mocap, generated (for diffusion output: no reference-acceleration feed-forward, "
        "faster swing feet; 27 of 64 generated samples tracked against 9) or auto (default: generated for MDM "
        "results.npy inputs, mocap for the rest)",
    )
    c.add_argument(
        "--max-resets", type=int, default=0, metavar="N",
        help="where the humanoid falls, put it back on the clip 0.2 s before the fall and go on, up to N times "
        "(default 0: off). Such a clip covers every frame but is physical only between the resets: it counts as "
        "failed (exit code 3), is written only with --keep-failed, and its report lists the reset frames",
    )
    c.add_argument(
        "--foot-lock", default="auto", choices=FOOT_LOCKS,
        help="how the reference's planted feet are stopped from sliding before tracking: legs (leg IK puts each stance "
        "foot on one footprint, root and upper body untouched), root (moves the whole body by the planted feet's slide: "
        "drifts long mocap clips, but removes a generated clip's glide), off (no grounding: floor offset and skating "
        "tracked as they are), auto (default: root for MDM results.npy or --gains generated, legs otherwise)",
    )
    c.add_argument(
        "--deterministic", action="store_true",
        help="--backend warp: MuJoCo Warp's opt.deterministic (order-invariant float sums). It does not make a GPU run "
        "reproducible: mujoco-warp 4.0.0 still orders contacts and constraint rows as the GPU's atomics land (256 identical "
        "2 s walks ended 0.49 apart in qpos with it, 0.57 without, on an H200) and the step loop took 5.4x as long. "
        "The C MuJoCo backend (the default) and Warp's CPU device are reproducible bit for bit without it",
    )
    _add_read_options(c)
    c.set_defaults(func=cmd_clean)

    d = sub.add_parser("diff", help="visual diff of two motions (before/after)")
    d.add_argument("before", help="motion before projection")
    d.add_argument("after", help="motion after projection")
    d.add_argument("-o", "--output", required=True, help="output .png (filmstrip), .gif/.mp4 (animation) or .html (report)")
    _add_read_options(d)
    d.set_defaults(func=cmd_diff)


def _warp_warnings_only() -> None:
    """Warp's start-up banner and its line per module loaded (dozens per run) would bury the CLI's
    own output: keep Warp's warnings and errors only (unless its log level is set higher already)."""
    try:
        import warp as wp
    except ImportError:  # the backend says so itself, with the install hint
        return
    wp.config.log_level = max(int(wp.config.log_level), int(wp.LOG_WARNING))


def cmd_clean(a: argparse.Namespace) -> int:
    from .clean import CleanOptions, clean
    from .cli import _read_options

    if a.workers < 1:
        raise UsageError(f"--workers must be >= 1, got {a.workers}")
    if a.window is not None:
        from .windowed import _window_option

        try:  # a bad --window is refused before any clip is read
            _window_option(a.window)
        except UsageError as e:
            raise UsageError(str(e).replace("window_s", "--window", 1)) from None
    from .projection import smooth_option

    smooth_option(a.smooth)  # likewise --smooth
    from .clean import check_gains

    check_gains(a.gains, a.method, a.backend)  # and --gains
    if a.batch < 1:
        raise UsageError(f"--batch must be at least 1, got {a.batch}")
    if a.max_resets < 0:
        raise UsageError(f"--max-resets must be >= 0, got {a.max_resets}")
    if a.max_resets and a.method == "trajopt":
        raise UsageError("--max-resets works with the tracking methods, not --method trajopt (an optimum does not fall)")
    if a.deterministic and a.backend != "warp":
        raise UsageError("--deterministic is for --backend warp (the mujoco backend is deterministic already)")
    if a.backend == "warp":
        _warp_warnings_only()
    report = Path(a.report) if a.report else None
    if report is not None and not (report.parent if str(report.parent) else Path(".")).is_dir():
        raise UsageError(f"{report}: report folder {report.parent} does not exist")
    opts = CleanOptions(
        method=a.method,
        backend=a.backend,
        to=a.to,
        seed=a.seed,
        keep_failed=a.keep_failed,
        read=_read_options(a),
        workers=a.workers,
        engine=a.engine,
        address=a.address,
        force=a.force,
        plot=a.plot,
        progress=sys.stderr.isatty(),
        window_s=a.window,
        smooth_hz=a.smooth,
        gains=a.gains,
        batch=a.batch,
        max_resets=a.max_resets,
        foot_lock=a.foot_lock,
        deterministic=a.deterministic,
        from_format=a.from_format,
    )
    summary = clean(
        a.inputs, a.output, opts, log=lambda s: print(s, file=sys.stderr) if sys.stderr.isatty() else None,
        check=lambda jobs, target: _check_side_outputs(a.plot, report, jobs, target),  # before any clip is tracked
    )
    if report is not None:
        from .io.atomic import write_atomic

        clips = [{k: r.get(k) for k in ("input", "output", "index", "success", "frames", "frames_tracked", "method", "wall_s", "residual_force_max", "residual_torque_max", "deviation_mm", "resets", "before", "after", "status", "error", "attempts") if k in r} for r in summary.records]
        write_atomic({report: (json.dumps({"clips": clips}, indent=2) + "\n").encode()}, inputs=[Path(i) for i in a.inputs])
    for p in summary.written:
        print(p)
    bad = [r for r in summary.records if r.get("status") == "failed"]
    for r in bad:  # one line per failed clip: which input, which sample, why
        where = r.get("input") if len(summary.records) == 1 or not r.get("index") else f"{r.get('input')} [clip {r.get('index')}]"
        why = str(r.get("error") or "failed")
        print(f"physproj: {why if why.startswith(str(r.get('input'))) else f'{where}: {why}'}", file=sys.stderr)
    if len(bad) > 1 or (bad and len(summary.records) > 1):
        print(f"physproj: {len(bad)} of {len(summary.records)} clips failed" + (f" (report: {report})" if report else ""), file=sys.stderr)
    return summary.exit_code


def _check_side_outputs(plot_arg: str | None, report: Path | None, jobs: list[Any], target: Any) -> None:
    """UsageError/OutputError for a ``--report`` or ``--plot`` path that would overwrite an input,
    a clip's output (of the planned ``jobs``), the resume manifest or each other, or that is no
    file it can be (checked before any work, so a bad one leaves nothing written)."""
    from .clean import _manifest_path
    from .io.atomic import check_not_input

    taken = {j.output.resolve(): f"the output of {j.input}" for j in jobs}
    manifest = _manifest_path(target)
    if manifest is not None:
        taken[manifest.resolve()] = "the resume manifest"
    inputs = [j.input for j in jobs]
    if report is not None:
        if report.is_dir():
            raise UsageError(f"{report}: --report names a folder; give a .json file name")
        check_not_input([report], inputs)
        if report.resolve() in taken:
            raise UsageError(f"{report}: --report would overwrite {taken[report.resolve()]}; choose another name")
        taken[report.resolve()] = "the report"
    if plot_arg:
        plot = Path(plot_arg)
        if plot.suffix and not plot.is_dir():
            from .plots.diff import EXTENSIONS

            if plot.suffix.lower() not in EXTENSIONS:
                raise UsageError(f"{plot}: unknown --plot type {plot.suffix!r}; choose one of: {', '.join(EXTENSIONS)}, or a folder")
            if len(jobs) > 1:
                raise UsageError(f"{plot}: --plot FILE takes one input; give a folder for {len(jobs)} inputs (one diff per clip)")
            parent = plot.parent if str(plot.parent) else Path(".")
            if not parent.is_dir():
                raise UsageError(f"{plot}: plot folder {parent} does not exist")
            check_not_input([plot], inputs)
            if plot.resolve() in taken:
                raise UsageError(f"{plot}: --plot would overwrite {taken[plot.resolve()]}; choose another name")


def cmd_diff(a: argparse.Namespace) -> int:
    from .cli import _read_options
    from .io import load
    from .io.atomic import check_not_input
    from .plots import diff

    opts = _read_options(a)
    out = Path(a.output)
    check_not_input([out], [Path(a.before), Path(a.after)])
    if not (out.parent if str(out.parent) else Path(".")).is_dir():
        raise UsageError(f"{out}: output folder {out.parent} does not exist")
    before = load(a.before, a.from_format, opts)
    after = load(a.after, a.from_format, opts)
    if len(before) != len(after):
        raise UsageError(f"{a.before} holds {len(before)} clips but {a.after} holds {len(after)}")
    written = []
    for i, (b, f) in enumerate(zip(before, after)):
        target = out if len(before) == 1 else out.with_name(f"{out.stem}_{i:03d}{out.suffix}")
        written.extend(diff(b, f, target))
    for w in written:
        print(w)
    return 0
