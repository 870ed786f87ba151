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
