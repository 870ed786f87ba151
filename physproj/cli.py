"""The ``physproj`` command line: a thin layer over the library.

Exit codes: 0 success; 2 bad input or usage (nothing written); 3 a run over several clips finished
but some clips failed (the report says which); 1 internal failure.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Sequence
from pathlib import Path

from . import __version__
from .errors import PhysProjError, UsageError
from .io import FORMATS, ReadOptions, WriteOptions, load, output_format, save
from .paths import FILE_EXTENSIONS, collect_inputs, resolve_output

EXIT_OK, EXIT_INTERNAL, EXIT_USAGE, EXIT_PARTIAL = 0, 1, 2, 3


def _printable(text: str) -> str:
    """One line: control characters (a newline in a file name) are escaped."""
    return "".join(c if c.isprintable() else ascii(c)[1:-1] for c in text)


class _Parser(argparse.ArgumentParser):
    """argparse that reports usage errors in one line with exit code 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(EXIT_USAGE, f"physproj: error: {message} (see '{self.prog} --help')\n")


def _add_read_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("input interpretation")
    g.add_argument("--from", dest="from_format", choices=FORMATS, help="input format (default: detected)")
    g.add_argument("--units", default="auto", help="input length unit: auto, m, cm, mm, inch, cmu (default: auto)")
    g.add_argument("--up", default="auto", choices=("auto", "y", "z"), help="input up axis (default: format's)")
    g.add_argument("--skeleton", help="DeepMimic character file (default: built-in humanoid3d)")
    g.add_argument("--mean", help="HumanML3D mean .npy for normalised 263 features")
    g.add_argument("--std", help="HumanML3D std .npy for normalised 263 features")


def seed_type(text: str) -> int:
    """argparse type of ``--seed``: a non-negative integer (numpy's generators refuse others)."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer, got {text!r}") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer, got {v}")
    return v


def _read_options(a: argparse.Namespace) -> ReadOptions:
    if (a.mean is None) != (a.std is None):
        raise UsageError("--mean and --std come together")
    from .units import UNITS

    if a.units != "auto" and a.units not in UNITS:
        raise UsageError(f"unknown --units {a.units!r}; choose one of: auto, {', '.join(UNITS)}")
    return ReadOptions(units=a.units, up=a.up, skeleton=a.skeleton, mean=a.mean, std=a.std)


def _write_options(a: argparse.Namespace) -> WriteOptions:
    return WriteOptions(mean=getattr(a, "mean", None), std=getattr(a, "std", None))


# ----------------------------------------------------------------------------------- commands
def cmd_convert(a: argparse.Namespace) -> int:
    inp = Path(a.input)
    opts = _read_options(a)
    from .clean import output_path
    from .io import detect_format

    in_fmt = a.from_format or detect_format(inp)
    motions = load(inp, in_fmt, opts)
    target = resolve_output(a.output, create=False)
    if target.is_file:
        fmt = a.to or output_format(target.path, in_fmt)
        out = target.path
    else:
        fmt = a.to or in_fmt
        target = resolve_output(a.output)
        out = output_path(inp, Path(inp.name), target.path, fmt)
    written = save(motions, out, fmt, _write_options(a), inputs=[inp])
    for w in written:
        print(w)
    return EXIT_OK


def cmd_humanoid(a: argparse.Namespace) -> int:
    inp = Path(a.input)
    motions = load(inp, a.from_format, _read_options(a))
    m = motions[0]
    out = Path(a.output)
    if out.suffix.lower() in (".xml", ".mjcf"):
        parent = out.parent if str(out.parent) else Path(".")
        if not parent.is_dir():
            raise UsageError(f"{out}: output folder {parent} does not exist")
    elif out.is_file() or (out.suffix.lower() in FILE_EXTENSIONS and not out.is_dir()):
        raise UsageError(f"{out}: the humanoid is written as MJCF; give a .xml (or .mjcf) file name or a folder")
    else:
        out = resolve_output(a.output).path / (inp.stem + ".xml")
    from .io.atomic import write_atomic
    from .projection import retarget_to_humanoid

    hum = retarget_to_humanoid(m)[0]

    write_atomic({out: hum.mjcf.encode()}, inputs=[inp])
    print(out)
    return EXIT_OK


def _resolve_out_file(path: str) -> Path:
    p = Path(path)
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.is_dir():
        raise UsageError(f"{p}: output folder {parent} does not exist")
    return p


def cmd_metrics(a: argparse.Namespace) -> int:
    from .reporting import format_report_table, metrics_report

    opts = _read_options(a)
    items = collect_inputs(a.files)
    ref = load(Path(a.ref), None, opts) if a.ref else None
    report = metrics_report([f for f, _ in items], opts, ref=ref, fmt=a.from_format, physics=not a.joints_only)
    if a.json:
        print(json.dumps(report, indent=2, sort_keys=False))
    else:
        print(format_report_table(report))
    return EXIT_OK


def cmd_demo(a: argparse.Namespace) -> int:
    from .demo import run_demo

    return run_demo(Path(a.output), seed=a.seed, kind=a.kind)


# ----------------------------------------------------------------------------------- parser
def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="physproj", description="Project kinematic human motion onto physically plausible motion.")
    p.add_argument("--version", action="version", version=f"physproj {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True

    c = sub.add_parser("convert", help="convert a motion file between formats", description="Convert between motion formats: " + ", ".join(FORMATS) + ".")
    c.add_argument("input", help="input motion file")
    c.add_argument("-o", "--output", required=True, help="output file (.bvh .npy .npz .txt .json) or folder")
    c.add_argument("--to", choices=FORMATS, help="output format (default: from the extension, else the input's)")
    _add_read_options(c)
    c.set_defaults(func=cmd_convert)

    h = sub.add_parser("humanoid", help="export the simulated humanoid built for a clip's skeleton (MJCF)")
    h.add_argument("input", help="motion file whose skeleton (and first frame's feet) size the humanoid")
    h.add_argument("-o", "--output", required=True, help="output .xml file or folder")
    _add_read_options(h)
    h.set_defaults(func=cmd_humanoid)

    m = sub.add_parser("metrics", help="physical plausibility metrics of motion files")
    m.add_argument("files", nargs="+", help="motion files or folders")
    m.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    m.add_argument("--ref", help="reference motion for deviation_mm (MPJPE)")
    m.add_argument("--joints-only", action="store_true", help="only the joint-based metrics (no humanoid, no dynamics)")
    _add_read_options(m)
    m.set_defaults(func=cmd_metrics)

    d = sub.add_parser("demo", help="run the main job on an embedded procedural clip")
    d.add_argument("-o", "--output", default="physproj-demo", help="output folder (default: physproj-demo)")
    d.add_argument("--kind", default="walk", help="procedural clip: walk, run, jump, stand (default: walk)")
    d.add_argument("--seed", type=seed_type, default=0, help="random seed, a non-negative integer (default 0)")
    d.set_defaults(func=cmd_demo)

    _register_optional(sub)
    return p


def _register_optional(sub: argparse._SubParsersAction) -> None:
    """Commands whose implementation lives in other modules register themselves here."""
    try:
        from .clean_cli import add_clean_parser
    except ImportError:
        return
    add_clean_parser(sub)


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except PhysProjError as e:
        print(f"physproj: error: {_printable(str(e))}", file=sys.stderr)
        return e.exit_code
    except BrokenPipeError:  # output piped into head & co.
        return EXIT_OK
    except KeyboardInterrupt:
        print("physproj: interrupted", file=sys.stderr)
        return 130
    except Exception as e:  # an internal failure: one line, details on request
        if os.environ.get("PHYSPROJ_DEBUG"):
            raise
        print(f"physproj: internal error: {type(e).__name__}: {_printable(str(e))} (set PHYSPROJ_DEBUG=1 for a traceback)", file=sys.stderr)
        return EXIT_INTERNAL


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
