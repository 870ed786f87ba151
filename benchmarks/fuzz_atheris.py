"""Coverage-guided fuzzing of physproj's readers with atheris (libFuzzer for Python).

Setup (atheris is not a dependency of physproj)::

    pip install atheris

Run::

    python benchmarks/fuzz_atheris.py                      # every format, until stopped
    python benchmarks/fuzz_atheris.py --format mdm -- -max_total_time=600 -rss_limit_mb=4096
    python benchmarks/fuzz_atheris.py --dump -- -runs=100000  # also write what loads to every format
    python benchmarks/fuzz_atheris.py --replay crash-1a2b...  # re-run saved inputs (no atheris needed)
    python benchmarks/fuzz_atheris.py --selftest            # seeds through the harness once (no atheris)

Arguments after ``--`` go to libFuzzer. With ``--format all`` (the default) the first input byte
picks the format (and so the file extension) and the rest is the file; the seed corpus (written to
``--corpus``, default ``fuzz-corpus/<format>``) holds the small valid file of every format from
:mod:`physproj.io.samples`, so the fuzzer starts from real structure.

The property is the one ``tests/test_fuzz.py`` checks with hypothesis, here coverage-guided and
unbounded: :func:`physproj.io.load` either returns clips that pass
:func:`physproj.io.check_motion` or raises :class:`~physproj.errors.InputError` with a one-line
message naming the file; numpy warnings are errors; with ``--dump`` every loaded clip must also
encode to every format or raise a :class:`~physproj.errors.PhysProjError`. Anything else is a
crash: libFuzzer saves the input as ``crash-<sha1>`` and prints the traceback. Use
``-rss_limit_mb`` and ``-timeout`` to catch memory bombs and hangs.
"""

from __future__ import annotations

import argparse
import atexit
import os
import shutil
import sys
import tempfile
import warnings
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:  # run from a checkout without installing
    sys.path.insert(0, str(REPO))

try:
    import atheris
except ImportError:  # pragma: no cover - depends on the environment
    atheris = None

#: Format -> file extension of the fuzzed file (detection uses it, as the CLI does).
EXTENSIONS = {"bvh": ".bvh", "hml-joints": ".npy", "hml263": ".npy", "mdm": ".npy", "deepmimic": ".txt", "npz": ".npz"}


def _imports():
    import numpy as np

    import physproj.io as pio
    from physproj.errors import InputError, PhysProjError
    from physproj.io.samples import sample_files

    return np, pio, InputError, PhysProjError, sample_files


class Harness:
    """``one_input(data)``: the property on one input (raises on a violation)."""

    def __init__(self, fmt: str, dump: bool):
        self.np, self.pio, self.InputError, self.PhysProjError, self.sample_files = _imports()
        self.formats = list(EXTENSIONS) if fmt == "all" else [fmt]
        self.dump = dump
        shm = Path("/dev/shm")  # a RAM disk when there is one: millions of tiny writes
        self.dir = Path(tempfile.mkdtemp(prefix="physproj-fuzz-", dir=shm if shm.is_dir() else None))
        atexit.register(shutil.rmtree, self.dir, ignore_errors=True)

    def split(self, data: bytes) -> tuple[str, bytes]:
        if len(self.formats) == 1:
            return self.formats[0], data
        if not data:
            return self.formats[0], data
        return self.formats[data[0] % len(self.formats)], data[1:]

    def seeds(self) -> list[bytes]:
        files = self.sample_files()
        if len(self.formats) == 1:
            return [files[self.formats[0]][1]]
        return [bytes([i]) + files[f][1] for i, f in enumerate(self.formats)]

    def one_input(self, data: bytes) -> None:
        fmt, body = self.split(data)
        p = self.dir / ("input" + EXTENSIONS[fmt])
        p.write_bytes(body)
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            try:
                motions = self.pio.load(p)
            except self.InputError as e:
                msg = str(e)
                if str(p) not in msg or "\n" in msg or "\r" in msg:
                    raise AssertionError(f"InputError message must be one line naming the file: {msg!r}") from None
                return
            for m in motions:
                self.pio.check_motion(p, m)
            if self.dump:
                for out_fmt in self.pio.FORMATS:
                    try:
                        files = self.pio.dump(motions, self.dir / ("out" + EXTENSIONS[out_fmt]), out_fmt)
                    except self.PhysProjError:
                        continue
                    if not files or not all(isinstance(b, bytes) for b in files.values()):
                        raise AssertionError(f"dump to {out_fmt} returned {files!r}")


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if "--" in argv:
        i = argv.index("--")
        ours, fuzzer_args = argv[:i], argv[i + 1 :]
    else:
        ours, fuzzer_args = argv, []
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--format", default="all", choices=["all", *EXTENSIONS], help="reader to fuzz (default: all)")
    ap.add_argument("--dump", action="store_true", help="also encode every loaded clip to every format")
    ap.add_argument("--corpus", type=Path, help="seed corpus folder (default: fuzz-corpus/<format>)")
    ap.add_argument("--replay", nargs="+", type=Path, metavar="FILE", help="run saved inputs once, without atheris")
    ap.add_argument("--selftest", action="store_true", help="run the seeds once, without atheris")
    a = ap.parse_args(ours)

    if a.replay or a.selftest:
        h = Harness(a.format, a.dump)
        inputs = [f.read_bytes() for f in a.replay] if a.replay else h.seeds()
        for k, data in enumerate(inputs):
            h.one_input(data)
            print(f"input {k}: ok ({len(data)} bytes)")
        return 0

    if atheris is None:
        print(
            "atheris is not installed, so there is nothing to fuzz with.\n"
            "  pip install atheris       (needs a clang/libFuzzer-capable platform; Linux x86-64 wheels exist)\n"
            "then run this script again. Without atheris, 'tests/test_fuzz.py' (hypothesis) covers the same\n"
            "property, and '--selftest' / '--replay FILE' run inputs through this harness.",
            file=sys.stderr,
        )
        return 0

    with atheris.instrument_imports(include=["physproj"]):
        h = Harness(a.format, a.dump)
    corpus = a.corpus or Path("fuzz-corpus") / a.format
    corpus.mkdir(parents=True, exist_ok=True)
    for k, seed in enumerate(h.seeds()):
        (corpus / f"seed-{k}").write_bytes(seed)
    atheris.Setup([sys.argv[0], *fuzzer_args, str(corpus)], h.one_input)
    atheris.Fuzz()
    return 0


if __name__ == "__main__":
    os.environ.setdefault("PYTHONHASHSEED", "0")
    sys.exit(main())
