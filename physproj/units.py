"""Units and up-axis conventions of input files, and their detection."""

from __future__ import annotations

import numpy as np

from .errors import UsageError
from .rotations import Y_UP_TO_Z_UP

__all__ = ["UNITS", "UP_AXES", "unit_scale", "detect_unit_scale", "to_z_up", "from_z_up"]

#: metres per file unit. ``cmu``: the CMU mocap skeleton's unit (about 0.0565 m; the CMU ASF
#: length unit is 0.45 inch with a 1/scale of 0.45 in the AMC files).
UNITS: dict[str, float] = {"m": 1.0, "cm": 0.01, "mm": 0.001, "inch": 0.0254, "cmu": 0.0565}
UP_AXES = ("y", "z")


def unit_scale(name: str) -> float:
    try:
        return UNITS[name]
    except KeyError:
        raise UsageError(f"unknown unit {name!r}; choose one of: auto, {', '.join(UNITS)}") from None


def detect_unit_scale(height: float) -> tuple[str, float]:
    """Guess the unit from a standing skeleton's height in file units.

    A person is 0.5 to 2.5 m tall; the same height in cm is 50-250, in mm 500-2500. CMU units
    put an adult at about 25-35 units (hips at 16-18). Returns ``(unit name, metres per unit)``.
    """
    h = float(height)
    if not np.isfinite(h) or h <= 0:
        return "m", 1.0
    if h < 3.0:
        return "m", 1.0
    if h < 45.0:
        return "cmu", UNITS["cmu"]
    if h < 300.0:
        return "cm", 0.01
    return "mm", 0.001


def _check_up(up: str) -> str:
    up = up.lower()
    if up not in UP_AXES:
        raise UsageError(f"unknown up axis {up!r}; choose one of: auto, {', '.join(UP_AXES)}")
    return up


def to_z_up(v: np.ndarray, up: str) -> np.ndarray:
    """Vectors ``(..., 3)`` from a file's up convention into physproj's Z-up."""
    v = np.asarray(v, dtype=float)
    return v @ Y_UP_TO_Z_UP.T if _check_up(up) == "y" else v.copy()


def from_z_up(v: np.ndarray, up: str) -> np.ndarray:
    """Inverse of :func:`to_z_up`."""
    v = np.asarray(v, dtype=float)
    return v @ Y_UP_TO_Z_UP if _check_up(up) == "y" else v.copy()
