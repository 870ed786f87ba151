"""``physproj clean``: plan outputs, project every clip, write atomically, report, and resume.

The unit of work is one input file (an MDM file's samples are projected in the same job and
written back as one results file). Jobs run in this process, in a local process pool
(``workers > 1``), or on a Ray cluster (``engine="ray"``); each clip's projection depends only on
the clip, the options and the seed, so results are identical whatever the engine and worker count.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .errors import InputError, PhysProjError, UsageError, with_path
from .io import ReadOptions, detect_format, dump, load, output_format
from .io.atomic import check_not_input, write_atomic
from .paths import OutputTarget, collect_inputs, resolve_output

__all__ = ["CleanOptions", "FileJob", "FileOutcome", "output_path", "plan_jobs", "run_job", "clean", "CleanSummary", "ENGINES", "InternalJobError"]

ENGINES = ("local", "ray")
_EXT = {"bvh": ".bvh", "npz": ".npz", "hml-joints": ".npy", "hml263": ".npy", "mdm": ".npy"}


@dataclass(frozen=True)
class CleanOptions:
    """Options of a clean run (``physproj clean`` flags)."""

    method: str = "auto"
    to: str | None = None
    seed: int = 0
    keep_failed: bool = False
    read: ReadOptions = field(default_factory=ReadOptions)
    backend: str = "mujoco"
    workers: int = 1
    engine: str = "local"
    address: str | None = None
    force: bool = False
    plot: str | None = None
    progress: bool = False
    window_s: float | None = None
    smooth_hz: float = 0.0
    gains: str = "auto"
    batch: int = 256
    max_resets: int = 0
    #: the grounding's foot lock (``--foot-lock``): ``legs`` (leg IK onto one footprint per stance),
    #: ``root`` (the whole body moved by the planted feet's slide), ``off`` (no grounding) or ``auto``
    #: (the default: ``root`` for generated motion, :func:`resolve_foot_lock`, else ``legs``)
    foot_lock: str = "auto"
    #: ``--deterministic``: MuJoCo Warp's ``opt.deterministic`` (``--backend warp`` only; on CUDA it
    #: does not make runs reproducible with mujoco-warp 4.0.0, see track_batch_warp; the C MuJoCo
    #: backend and Warp's CPU device reproduce their results without it)
    deterministic: bool = False
    #: the input format (``--from``); None: detected per file
    from_format: str | None = None


@dataclass(frozen=True)
class FileJob:
    """One input file and where its output goes."""

    input: Path
    rel: Path
    in_format: str
    output: Path
    out_format: str


@dataclass(frozen=True)
class FileOutcome:
    """What a job produced: per-clip report records and the files to write (path -> bytes)."""

    job: FileJob
    records: list[dict[str, Any]]
    files: dict[Path, bytes]
    plots: dict[Path, bytes] = field(default_factory=dict)


@dataclass(frozen=True)
class CleanSummary:
    records: list[dict[str, Any]]
    written: list[Path]
    exit_code: int


def output_path(inp: Path, rel: Path, folder: Path, fmt: str) -> Path:
    """An output in a folder keeps its input's relative name; the extension follows the format."""
    ext = _EXT.get(fmt) or (inp.suffix if inp.suffix.lower() in (".txt", ".json") else ".txt")
    return folder / rel.with_suffix(ext)


def plan_jobs(inputs: Sequence[str | Path], output: str | Path, options: CleanOptions, *, strict: bool = True) -> tuple[list[FileJob], OutputTarget, list[dict[str, Any]]]:
    """Jobs for ``inputs``; output path rules of the foundation issue.

    With ``strict`` (one input file) an undetectable input raises; otherwise it becomes a failed
    record and the batch goes on.
    """
    items = collect_inputs(inputs)
    target = resolve_output(output, create=False)
    failed: list[dict[str, Any]] = []
    jobs: list[FileJob] = []
    if target.is_file and len(items) != 1:
        raise UsageError(f"{target.path}: {len(items)} inputs need an output folder, not a file name")
    for f, rel in items:
        try:
            in_fmt = options.from_format or detect_format(f)
        except InputError as e:
            if strict:
                raise
            failed.append({"input": str(f), "index": 0, "output": None, "status": "failed", "error": str(e), "success": False})
            continue
        if target.is_file:
            fmt = options.to or output_format(target.path, in_fmt)
            jobs.append(FileJob(f, rel, in_fmt, target.path, fmt))
        else:
            fmt = options.to or in_fmt
            jobs.append(FileJob(f, rel, in_fmt, output_path(f, rel, target.path, fmt), fmt))
    first: dict[Path, Path] = {}
    for j in jobs:
        prev = first.setdefault(j.output, j.input)
        if prev is not j.input:
            same = Path(prev).resolve() == Path(j.input).resolve()
            raise UsageError(
                f"{j.input}: given twice" if same else
                f"{j.input}: would write the same output file {j.output} as {prev}; rename one or use separate output folders"
            )
    outs = [j.output for j in jobs]
    check_not_input(outs, [j.input for j in jobs])
    return jobs, target, failed


#: ``--gains`` presets of the QP tracker: ``mocap`` (the defaults, tuned on mocap),
#: ``generated`` (:meth:`~physproj.trackers.QPGains.generated`, for diffusion output) or ``auto``
#: (the default: ``generated`` for the formats in :data:`GENERATED_FORMATS`, else ``mocap``)
GAIN_PRESETS = ("auto", "mocap", "generated")
#: ``--foot-lock`` choices: ``auto`` (:func:`resolve_foot_lock`), the grounding's foot locks
#: (:data:`~physproj.preprocess.SKATE_LOCKS`) and ``off``
FOOT_LOCKS = ("auto", "legs", "root", "off")
#: input formats that hold generated motion by definition (an MDM ``results.npy`` is a sampler's
#: output). Session 11, the 4 clips of the shared MDM results (method ``auto``): 3 tracked to the
#: end with the generated gains, 0 with the mocap ones. ``hml-joints`` / ``hml263`` hold real
#: HumanML3D data as often as generated, so they keep ``mocap`` unless asked.
GENERATED_FORMATS = ("mdm",)


def check_gains(preset: str, method: str, backend: str) -> None:
    """UsageError unless ``--gains preset`` applies to ``method`` on ``backend``."""
    from .projection import GAIN_METHODS

    if preset not in GAIN_PRESETS:
        raise UsageError(f"unknown --gains {preset!r}; choose one of: {', '.join(GAIN_PRESETS)}")
    if preset == "generated":
        ok = GAIN_METHODS["warp" if backend == "warp" else "mujoco"]
        if method not in ok:
            raise UsageError(f"--gains {preset} tunes the QP tracker: methods {', '.join(ok)} on the {backend} backend, not {method!r}")


def resolve_gains(preset: str, in_format: str, method: str, backend: str = "mujoco") -> str:
    """``mocap`` or ``generated``: what ``--gains preset`` means for an input of ``in_format``
    tracked with ``method`` (``auto`` picks ``generated`` for :data:`GENERATED_FORMATS` where
    ``method`` has a QP tracker to tune, else ``mocap``)."""
    if preset != "auto":
        return preset
    from .projection import GAIN_METHODS

    tuned = method in GAIN_METHODS["warp" if backend == "warp" else "mujoco"]
    return "generated" if (in_format in GENERATED_FORMATS and tuned) else "mocap"


def resolve_foot_lock(lock: str, in_format: str, gains: str = "auto") -> str:
    """``legs``, ``root`` or ``off``: what ``--foot-lock lock`` means for an input of ``in_format``.
    ``auto`` is :data:`physproj.projection.GENERATED_GROUND` (``root``) for generated motion (the
    formats of :data:`GENERATED_FORMATS`, or any input with ``--gains generated``), else ``legs``."""
    if lock != "auto":
        return lock
    if in_format in GENERATED_FORMATS or gains == "generated":
        from .projection import GENERATED_GROUND

        return GENERATED_GROUND
    return "legs"


def _gain_options(options: CleanOptions, in_format: str) -> dict[str, Any]:
    """The tracker options of ``options.gains`` for an input of ``in_format`` (none for
    ``mocap``, the defaults)."""
    if resolve_gains(options.gains, in_format, options.method, options.backend) == "mocap":
        return {}
    from .projection import generated_gain_options

    return generated_gain_options(options.backend)


def projection_options(options: CleanOptions, in_format: str) -> dict[str, Any]:
    """The keyword arguments ``project`` / ``project_batch`` get for an input of ``in_format``
    beyond method, seed and backend (window, smoothing, resets, determinism, grounding, gains)."""
    extra: dict[str, Any] = {} if options.window_s is None else {"window_s": options.window_s}
    if options.smooth_hz:
        extra["smooth_hz"] = options.smooth_hz
    if options.max_resets:
        extra["max_resets"] = options.max_resets
    if options.deterministic:
        extra["deterministic"] = True
    lock = resolve_foot_lock(options.foot_lock, in_format, options.gains)
    if lock != "legs":  # the leg lock is project's own default
        extra["ground"] = False if lock == "off" else lock
    extra.update(_gain_options(options, in_format))
    return extra


def _project_clip(motion: Any, options: CleanOptions, in_format: str) -> Any:
    from .projection import project

    return project(motion, method=options.method, seed=options.seed, backend=options.backend, **projection_options(options, in_format))


def run_job(job: FileJob, options: CleanOptions) -> FileOutcome:
    """Load, project every clip, and encode the outputs (no disk writes); an error names the input."""
    try:
        motions = load(job.input, job.in_format, options.read)
        return _outcome(job, motions, [_project_clip(m, options, job.in_format) for m in motions], options)
    except PhysProjError as e:
        raise with_path(e, job.input) from None


def _outcome(job: FileJob, motions: list, results: list, options: CleanOptions) -> FileOutcome:
    """Report records and encoded outputs of one file's projected clips (no disk writes)."""
    records: list[dict[str, Any]] = []
    for i, (m, res) in enumerate(zip(motions, results)):
        rec = {"input": str(job.input), "output": None, "index": int(m.meta.get("index", i)) if isinstance(m.meta.get("index", i), int) else i}
        rec.update(res.report())
        rec["status"] = "ok" if res.success else "failed"
        rec["error"] = None if res.success else (res.fail_reason or "projection failed")
        records.append(rec)
    kept = [i for i, r in enumerate(results) if r.success or options.keep_failed]
    files: dict[Path, bytes] = {}
    outputs: dict[int, Path] = {}  # clip -> its output file
    if kept and len(kept) < len(results) and job.out_format != "mdm":
        # some clips left out of a one-clip-per-file format: the kept ones keep the names they
        # have when all are written (sample 2's file stays NAME_002 when sample 1 failed)
        every = dump([r.motion for r in results], job.output, job.out_format, _write_options(options))
        if len(every) == len(results):
            names = list(every)
            outputs = {i: names[i] for i in kept}
            files = {p: every[p] for p in outputs.values()}
    if kept and not files:
        files = dump([results[i].motion for i in kept], job.output, job.out_format, _write_options(options))
        names = sorted(files)
        outputs = {i: names[min(k, len(names) - 1)] for k, i in enumerate(kept)}
    for i, p in outputs.items():
        records[i]["output"] = str(p)
    plots: dict[Path, bytes] = {}
    if options.plot:
        plots = _plots(job, motions, results, options)
    return FileOutcome(job, records, files, plots)


def _write_options(options: CleanOptions) -> Any:
    """Write options of a clean run: normalised 263 features are written with the ``--mean`` /
    ``--std`` they were read with (as ``physproj convert`` does)."""
    from .io import WriteOptions

    return WriteOptions(mean=options.read.mean, std=options.read.std)


def _plots(job: FileJob, motions: list, results: list, options: CleanOptions) -> dict[Path, bytes]:
    try:
        from .plots import diff
    except ImportError:  # pragma: no cover - plots are part of the package
        return {}
    import tempfile

    out: dict[Path, bytes] = {}
    plot = Path(options.plot)
    ext = plot.suffix.lower() or ".html"
    for i, (m, r) in enumerate(zip(motions, results)):
        name = plot if (plot.suffix and len(motions) == 1 and not plot.is_dir()) else None
        with tempfile.TemporaryDirectory() as d:
            tmp = Path(d) / f"plot{ext}"
            diff(m, r.motion, tmp)
            data = tmp.read_bytes()
        if name is None:
            folder = plot if not plot.suffix else plot.parent
            stem = job.rel.with_suffix("")
            name = folder / (f"{stem}_{i:03d}{ext}" if len(motions) > 1 else f"{stem}{ext}")
        out[name] = data
    return out


# --------------------------------------------------------------------------- manifest / resume
def _manifest_path(target: OutputTarget) -> Path | None:
    return None if target.is_file else target.path / "manifest.jsonl"


def _read_manifest(path: Path | None) -> dict[tuple[str, int], dict[str, Any]]:
    if path is None or not path.exists():
        return {}
    out = {}
    for line in path.read_text().splitlines():
        try:
            rec = json.loads(line)
            out[(rec["input"], int(rec.get("index", 0)))] = rec
        except (ValueError, KeyError, TypeError):
            continue  # a damaged line just means that clip is redone
    return out


def _settings(options: CleanOptions) -> dict[str, Any]:
    """The options that decide a clip's output, kept in the manifest: on resume a clip cleaned
    with other settings (another ``--method``, ``--seed``, ``--smooth``, ``--gains``...) is redone, not skipped."""
    return {
        "method": options.method, "seed": options.seed, "backend": options.backend, "to": options.to,
        "window_s": options.window_s, "smooth_hz": options.smooth_hz, "keep_failed": options.keep_failed,
        "gains": options.gains, "max_resets": options.max_resets, "foot_lock": options.foot_lock, "deterministic": options.deterministic,
        # how the input was read decides the output as much (--units mm vs auto moves it by metres)
        "from": options.from_format, "units": options.read.units, "up": options.read.up,
        "skeleton": options.read.skeleton, "mean": options.read.mean, "std": options.read.std,
    }


def _up_to_date(job: FileJob, old: dict[tuple[str, int], dict[str, Any]], settings: dict[str, Any]) -> list[dict[str, Any]] | None:
    recs = [r for (inp, _), r in sorted(old.items()) if inp == str(job.input)]
    if not recs or any(r.get("status") not in ("ok", "skipped") for r in recs):
        return None
    if any(r.get("settings") != settings for r in recs):
        return None
    outs = {r.get("output") for r in recs}
    try:
        t_in = job.input.stat().st_mtime
        for o in outs:
            if not o or not Path(o).exists() or Path(o).stat().st_mtime < t_in:
                return None
    except OSError:
        return None
    return [dict(r, status="skipped") for r in recs]


def _manifest_line(rec: dict[str, Any], settings: dict[str, Any]) -> dict[str, Any]:
    return {
        "settings": settings,
        "input": rec.get("input"),
        "index": rec.get("index", 0),
        "output": rec.get("output"),
        "status": rec.get("status"),
        "error": rec.get("error"),
        "metrics": rec.get("after", rec.get("metrics", {})),
        "wall_s": rec.get("wall_s"),
    }


# --------------------------------------------------------------------------- engines
def clip_line(r: dict[str, Any]) -> str:
    """One clip's record in one line, how physical the result is included: frames tracked,
    deviation from the input, the root residual and the unexplained force after (body weights)."""
    state = "ok" if r.get("success") else f"FAILED ({r.get('error')})"
    parts = [state, f"method={r.get('method')}"]
    if r.get("frames"):
        parts.append(f"frames {r.get('frames_tracked')}/{r.get('frames')}")
    if r.get("deviation_mm") is not None:
        parts.append(f"deviation {r['deviation_mm']:.0f} mm")
    if r.get("residual_force_max") is not None:
        parts.append(f"root residual {r['residual_force_max']:.3g} N")
    after = r.get("after") or {}
    if "unexplained_force" in after:
        parts.append(f"unexplained force {after['unexplained_force']:.4f} BW (p95 {after.get('unexplained_force_p95', float('nan')):.4f})")
    if r.get("wall_s") is not None:
        parts.append(f"wall {r['wall_s']:.1f} s")
    return ", ".join(parts)


def _run_local(jobs: list[FileJob], options: CleanOptions, on_done: Callable[[FileJob, FileOutcome | BaseException], None]) -> None:
    if options.workers <= 1 or len(jobs) <= 1:
        for j in jobs:
            try:
                res: FileOutcome | BaseException = run_job(j, options)
            except PhysProjError as e:
                res = e
            except Exception as e:  # a bug on one clip: the batch goes on, the run exits 1
                if len(jobs) <= 1 or os.environ.get("PHYSPROJ_DEBUG"):
                    raise  # one input: the CLI's own internal-error line (and traceback on request)
                res = InternalJobError(j.input, e)
            on_done(j, res)
        return
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    ctx = mp.get_context("spawn")  # MuJoCo and BLAS threads do not survive fork reliably
    with ProcessPoolExecutor(max_workers=options.workers, mp_context=ctx) as pool:
        futs = [(j, pool.submit(_job_or_error, j, options)) for j in jobs]
        for j, f in futs:  # in submission order: deterministic outputs and manifest
            on_done(j, f.result())


def _run_warp(
    jobs: list[FileJob], options: CleanOptions, on_done: Callable[[FileJob, FileOutcome | BaseException], None],
    log: Callable[[str], None] | None = None,
) -> None:
    """``--backend warp``: the clips of consecutive files tracked together, up to
    ``options.batch`` clips per Warp run (:func:`physproj.projection.project_batch`, one world per
    clip; ``--workers``: processes for its host work); each file's outcome as :func:`run_job` gives it."""
    from .projection import project_batch

    pending: list[tuple[FileJob, list]] = []
    count = 0

    def preset(j: FileJob) -> str:
        return resolve_gains(options.gains, j.in_format, options.method, "warp")

    def flush() -> None:
        nonlocal pending, count
        if not pending:
            return
        batch, pending, count = pending, [], 0
        fmt = batch[0][0].in_format  # one gain preset per run (a change of preset flushes)
        motions = [m for _, ms in batch for m in ms]
        if log:
            n, k = len(motions), len(batch)
            log(f"warp: tracking {n} clip{'s' * (n != 1)} of {k} file{'s' * (k != 1)} in one run")
        try:
            results = project_batch(
                motions, method=options.method, seed=options.seed, backend="warp", workers=options.workers, **projection_options(options, fmt)
            )
        except PhysProjError as e:
            if len(batch) == 1:
                on_done(batch[0][0], with_path(e, batch[0][0].input))
                return
            for item in batch:  # one file's clips spoilt the run: each file alone, so only that one fails
                pending, count = [item], len(item[1])
                flush()
            return
        k = 0
        for j, ms in batch:
            on_done(j, _outcome(j, ms, results[k : k + len(ms)], options))
            k += len(ms)

    for j in jobs:
        try:
            ms = load(j.input, j.in_format, options.read)
        except PhysProjError as e:
            on_done(j, e)
            continue
        if pending and preset(pending[0][0]) != preset(j):
            flush()
        pending.append((j, ms))
        count += len(ms)
        if count >= options.batch:
            flush()
    flush()


class InternalJobError(PhysProjError):
    """An unexpected exception (a bug) while cleaning one input of a batch: recorded as that
    input's failure so the other inputs are still written; the run then exits 1."""

    exit_code = 1

    def __init__(self, path: Path | str, err: BaseException | str):
        text = err if isinstance(err, str) else f"{type(err).__name__}: {err}"
        super().__init__(f"{path}: internal error: {text} (set PHYSPROJ_DEBUG=1 and run this input alone for a traceback)")
        self.path, self.text = str(path), text

    def __reduce__(self):  # picklable across worker processes (local pool, Ray)
        return (type(self), (self.path, self.text))


def _job_or_error(job: FileJob, options: CleanOptions) -> FileOutcome | PhysProjError:
    try:
        return run_job(job, options)
    except PhysProjError as e:
        return e
    except Exception as e:
        if os.environ.get("PHYSPROJ_DEBUG"):
            raise
        return InternalJobError(job.input, e)


def _run_ray(jobs: list[FileJob], options: CleanOptions, on_done: Callable[[FileJob, FileOutcome | BaseException], None]) -> None:
    try:
        import ray
    except ImportError:
        raise UsageError("--engine ray needs Ray: pip install 'physproj[ray]'") from None
    started = False
    if not ray.is_initialized():
        kw: dict[str, Any] = {"address": options.address} if options.address else {"num_cpus": max(1, options.workers)}
        ray.init(ignore_reinit_error=True, log_to_driver=False, include_dashboard=False, **kw)
        started = True
    try:
        remote = ray.remote(_job_or_error)
        refs = [(j, remote.remote(j, options)) for j in jobs]
        for j, r in refs:
            on_done(j, ray.get(r))
    finally:
        if started:
            ray.shutdown()


def clean(
    inputs: Sequence[str | Path], output: str | Path, options: CleanOptions, *, log: Callable[[str], None] | None = None,
    check: Callable[[list[FileJob], OutputTarget], None] | None = None,
) -> CleanSummary:
    """Project every clip of ``inputs`` into ``output``; see the module docstring. ``check`` is
    called with the planned jobs and output target before anything is read or written (the CLI
    refuses side outputs, ``--report`` / ``--plot``, that would overwrite them)."""
    if options.engine not in ENGINES:
        raise UsageError(f"unknown engine {options.engine!r}; choose one of: {', '.join(ENGINES)}")
    items = collect_inputs(inputs)
    single = len(items) == 1 and Path(inputs[0]).is_file() if len(inputs) == 1 else False
    jobs, target, failed = plan_jobs(inputs, output, options, strict=single)
    if check is not None:
        check(jobs, target)
    # Validate single-input runs fully before creating anything (bad input: exit 2, nothing written).
    if single:
        load(jobs[0].input, jobs[0].in_format, options.read)
    if not target.is_file:
        target = resolve_output(target.path)
    manifest = _manifest_path(target)
    old = {} if options.force else _read_manifest(manifest)
    settings = _settings(options)
    todo: list[FileJob] = []
    records: list[dict[str, Any]] = list(failed)
    for j in jobs:
        prev = _up_to_date(j, old, settings)
        if prev is not None:
            records.extend(prev)
        else:
            todo.append(j)
    written: list[Path] = []
    order = {j.input: k for k, j in enumerate(jobs)}

    owner: dict[Path, Path] = {}  # output file -> the input that wrote it in this run

    internal: list[Path] = []

    def on_done(job: FileJob, res: FileOutcome | BaseException) -> None:
        if isinstance(res, BaseException):
            if single:
                raise res
            if isinstance(res, InternalJobError):
                internal.append(job.input)
            records.append({"input": str(job.input), "index": 0, "output": None, "status": "failed", "error": str(res), "success": False})
            return
        clash = [(p, owner[p.resolve()]) for p in list(res.files) + list(res.plots) if owner.get(p.resolve(), job.input) != job.input]
        if clash:  # numbered outputs of one input landing on another's (m.npy's sample 1 and m_001.npz)
            p, other = clash[0]
            why = f"{p}: also an output of {other} in this run; rename one of the inputs or use --to / separate folders"
            records.extend(dict(r, output=None, status="failed", error=why) for r in res.records)
            return
        for p in list(res.files) + list(res.plots):
            owner[p.resolve()] = job.input
            p.parent.mkdir(parents=True, exist_ok=True)
        if res.files:
            written.extend(write_atomic(res.files, inputs=[j.input for j in jobs]))
        if res.plots:
            written.extend(write_atomic(res.plots, inputs=[j.input for j in jobs]))
        records.extend(res.records)
        if log:
            for r in res.records:
                log(f"{job.input}[{r.get('index', 0)}]: {clip_line(r)}")

    if options.engine == "ray":
        _run_ray(todo, options, on_done)
    elif options.backend == "warp" and options.batch > 1:
        _run_warp(todo, options, on_done, log)
    else:
        _run_local(todo, options, on_done)
    records.sort(key=lambda r: (order.get(Path(r["input"]), -1), str(r["input"]), int(r.get("index", 0))))
    if manifest is not None:
        lines = "".join(json.dumps(_manifest_line(r, settings), sort_keys=False) + "\n" for r in records)
        write_atomic({manifest: lines.encode()})
    bad = [r for r in records if r.get("status") == "failed"]
    return CleanSummary(records, written, 1 if internal else 3 if bad else 0)
