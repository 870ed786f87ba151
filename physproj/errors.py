"""One exception root for physproj.

Every error a user can cause derives from :class:`PhysProjError`. The CLI prints
``str(err)`` on one line and exits with ``err.exit_code``.
"""

from __future__ import annotations

from os import PathLike

__all__ = [
    "PhysProjError",
    "InputError",
    "FormatError",
    "UsageError",
    "OutputError",
    "SimulationError",
    "with_path",
]


class PhysProjError(Exception):
    """Root of all physproj errors. ``exit_code`` is what the CLI returns."""

    exit_code: int = 1


class UsageError(PhysProjError):
    """Bad options or arguments (unknown method, unknown format, ...)."""

    exit_code = 2


class InputError(PhysProjError):
    """An input file is unreadable, malformed, truncated, non-finite or of the wrong shape.

    The message always names the file: ``"<path>: <problem>"``.
    """

    exit_code = 2

    def __init__(self, path: str | PathLike[str] | None, problem: str):
        self.path = None if path is None else str(path)
        self.problem = problem
        super().__init__(problem if path is None else f"{self.path}: {problem}")

    def __reduce__(self):  # picklable across worker processes (local pool, Ray)
        return (type(self), (self.path, self.problem))


class FormatError(InputError):
    """The file's format is unknown or does not match its declared format."""


class OutputError(PhysProjError):
    """An output path is invalid: missing folder, equal to an input, not writable."""

    exit_code = 2


class SimulationError(PhysProjError):
    """A simulation diverged (NaN, exploding velocities) and could not be recovered."""

    exit_code = 1


class _PathError(PhysProjError):
    """A :class:`PhysProjError` raised without a file name, re-raised naming the file it came from
    (same message after ``"<path>: "``, same exit code)."""

    def __init__(self, message: str, exit_code: int):
        super().__init__(message)
        self.exit_code = exit_code

    def __reduce__(self):  # picklable across worker processes (local pool, Ray)
        return (type(self), (str(self), self.exit_code))


def with_path(err: PhysProjError, path: str | PathLike[str]) -> PhysProjError:
    """``err`` if its message names ``path`` already, else an error of the same exit code whose
    message starts with ``"<path>: "`` (the CLI's line for a file must say which file)."""
    if str(err).startswith(str(path)) or (isinstance(err, InputError) and err.path is not None):
        return err
    if type(err) in (InputError, FormatError):
        return type(err)(path, err.problem)
    return _PathError(f"{path}: {err}", err.exit_code)
