"""Formatting metric dictionaries: a fixed key order, units, a text table and JSON."""

from __future__ import annotations

import json
import math
import numbers
from collections.abc import Mapping

__all__ = ["METRIC_KEYS", "METRIC_UNITS", "format_table", "to_json"]

#: Every key :func:`physproj.metrics.compute_metrics` can return, in report order, with its unit.
METRIC_UNITS: dict[str, str] = {
    "penetrate": "mm",
    "float": "mm",
    "skate": "mm",
    "phys_err": "mm",
    "skate_ratio": "fraction",
    "geo_penetrate": "mm",
    "geo_float": "mm",
    "geo_skate": "mm",
    "jerk": "m/s^3",
    "joint_limit": "fraction",
    "unexplained_force": "m g",
    "unexplained_force_p95": "m g",
    "unexplained_torque": "m g 1 m",
    "unexplained_force_com": "m g",
    "unexplained_force_com_p95": "m g",
    "unexplained_torque_com": "m g 1 m",
    "deviation_mm": "mm",
}
METRIC_KEYS: tuple[str, ...] = tuple(METRIC_UNITS)


def _columns(rows: Mapping[str, Mapping[str, float]]) -> list[str]:
    present = {k for r in rows.values() for k in r}
    return [k for k in METRIC_KEYS if k in present] + sorted(present - set(METRIC_KEYS))


def format_table(rows: Mapping[str, Mapping[str, float]], digits: int = 3) -> str:
    """A plain-text table: one row per clip/method name, one column per metric present (units in the header)."""
    cols = _columns(rows)
    header = ["name"] + [f"{k} [{METRIC_UNITS[k]}]" if k in METRIC_UNITS else k for k in cols]
    body = [[name] + [("-" if k not in r else f"{float(r[k]):.{digits}f}") for k in cols] for name, r in rows.items()]
    widths = [max(len(line[i]) for line in [header, *body]) for i in range(len(header))]

    def fmt(line: list[str]) -> str:
        return "  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(line, widths)))

    return "\n".join([fmt(header), fmt(["-" * w for w in widths]), *(fmt(b) for b in body)])


def to_json(metrics: Mapping[str, object], indent: int = 2) -> str:
    """JSON text of a (possibly nested) metrics mapping; NaN and infinities become ``null``."""

    def clean(v: object) -> object:
        if isinstance(v, Mapping):
            return {str(k): clean(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [clean(x) for x in v]
        if isinstance(v, bool) or not isinstance(v, numbers.Real):
            return v if isinstance(v, (str, bool, type(None))) else str(v)
        f = float(v)
        return f if math.isfinite(f) else None

    return json.dumps(clean(metrics), indent=indent, allow_nan=False)
