"""Per-frame plots of a diff (matplotlib, Agg canvas: no display and no global pyplot state).

Panels, all on ``before``'s timeline (seconds):

* per foot: height and horizontal speed, before vs after, contact phases shaded
  (full-height blue band = after in contact; bottom strips: orange = before, blue = after);
* lowest body point vs the floor, below-floor parts filled magenta;
* deviation over time: mean and max distance between matching joints;
* root path seen from above;
* deviation per body part: each joint's mean (bar) and max (tick) distance before vs after;
* the root force each motion needs, when given as ``(T,)`` arrays.
"""

from __future__ import annotations

import io

import numpy as np

from . import style
from .scene import DiffScene

__all__ = ["frame_plots", "figure_png", "contact_runs"]

_B, _A = style.hex_color(style.BEFORE), style.hex_color(style.AFTER)
_P = style.hex_color(style.PENETRATION)


def contact_runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """``[(start, stop), ...]`` frame ranges (stop exclusive) where ``mask (T,)`` is True."""
    m = np.concatenate([[False], np.asarray(mask, bool), [False]])
    d = np.diff(m.astype(int))
    return list(zip(np.nonzero(d == 1)[0].tolist(), np.nonzero(d == -1)[0].tolist(), strict=True))


def _shade(ax, times: np.ndarray, fps: float, before: np.ndarray | None, after: np.ndarray | None) -> None:
    half = 0.5 / fps
    if after is not None:
        for a, b in contact_runs(after):
            ax.axvspan(times[a] - half, times[b - 1] + half, color=_A, alpha=0.08, lw=0)
            ax.axvspan(times[a] - half, times[b - 1] + half, ymin=0.045, ymax=0.09, color=_A, alpha=0.7, lw=0)
    if before is not None:
        for a, b in contact_runs(before):
            ax.axvspan(times[a] - half, times[b - 1] + half, ymin=0.0, ymax=0.045, color=_B, alpha=0.7, lw=0)


def _hspeed(p: np.ndarray, fps: float) -> np.ndarray:
    if len(p) < 2:
        return np.zeros(len(p))
    return np.linalg.norm(np.gradient(p[:, :2], axis=0) * fps, axis=1)


def frame_plots(scene: DiffScene, *, max_feet: int = 4):
    """A matplotlib ``Figure`` with the panels above (about 1200 px wide at 100 dpi)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    s = scene
    t = s.times
    feet_b = s.before.feet[:max_feet]
    after_by_name = {g.name: (i, g) for i, g in enumerate(s.after.feet)}
    names, dev = s.deviation()
    has_force = s.root_force_before is not None or s.root_force_after is not None
    n_rows = len(feet_b) + 2 + (1 if has_force else 0)
    fig = Figure(figsize=(12, 2.6 * n_rows + 0.4), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    gs = fig.add_gridspec(n_rows, 2)
    t_end = t[-1] if len(t) > 1 else t[0] + 1 / s.fps
    fig.suptitle(f"{s.title}: {style.LABELS['before']} vs {style.LABELS['after']}", fontsize=11)

    row = 0
    for gi, g in enumerate(feet_b):
        match = after_by_name.get(g.name)
        hb = s.before.positions[:, list(g.joints), 2].min(axis=1)
        vb = _hspeed(s.before.positions[:, list(g.joints)].mean(axis=1), s.fps)
        ax_h, ax_v = fig.add_subplot(gs[row, 0]), fig.add_subplot(gs[row, 1])
        ax_h.plot(t, hb, color=_B, lw=1.3, label=style.LABELS["before"])
        ax_v.plot(t, vb, color=_B, lw=1.3, label=style.LABELS["before"])
        ca = None
        if match is not None:
            ai, ga = match
            ha = s.after.positions[:, list(ga.joints), 2].min(axis=1)
            va = _hspeed(s.after.positions[:, list(ga.joints)].mean(axis=1), s.fps)
            ax_h.plot(t, ha, color=_A, lw=1.3, label=style.LABELS["after"])
            ax_v.plot(t, va, color=_A, lw=1.3, label=style.LABELS["after"])
            ca = s.after.contacts[:, ai]
        for ax in (ax_h, ax_v):
            _shade(ax, t, s.fps, s.before.contacts[:, gi], ca)
            ax.set_xlim(t[0], t_end)
            ax.grid(alpha=0.3)
        ax_h.axhline(0.0, color="k", lw=0.8)
        ax_h.set_xlabel("time (s)")
        ax_v.set_xlabel("time (s)")
        ax_h.set_ylabel("height (m)")
        ax_h.set_title(f"{g.name} foot: lowest joint height (shaded: contact)", fontsize=9)
        ax_v.set_ylabel("speed (m/s)")
        ax_v.set_title(f"{g.name} foot: horizontal speed (skating if > 0 in contact)", fontsize=9)
        if gi == 0:
            ax_h.legend(fontsize=7, loc="upper right")
        row += 1

    ax = fig.add_subplot(gs[row, 0])
    lb, la = s.before.lowest, s.after.lowest
    ax.plot(t, lb, color=_B, lw=1.3, label=style.LABELS["before"])
    ax.plot(t, la, color=_A, lw=1.3, label=style.LABELS["after"])
    for low in (lb, la):
        ax.fill_between(t, np.minimum(low, 0.0), 0.0, where=low < 0, color=_P, alpha=0.35, lw=0)
    ax.axhline(0.0, color="k", lw=0.8)
    ax.set_xlabel("time (s)")
    ax.set_xlim(t[0], t_end)
    ax.set_ylabel("z (m)")
    ax.set_title("lowest body point vs floor (magenta: below the floor)", fontsize=9)
    ax.legend(fontsize=7, loc="upper right")
    ax.grid(alpha=0.3)

    ax = fig.add_subplot(gs[row, 1])
    if dev.shape[1]:
        ax.plot(t, 100 * dev.mean(axis=1), color="k", lw=1.3, label="mean over joints")
        ax.plot(t, 100 * dev.max(axis=1), color="0.45", lw=1.0, ls="--", label="max over joints")
        ax.set_ylim(0.0, max(0.1, 110 * float(dev.max())))  # distances: from 0, no offset notation
        ax.legend(fontsize=7, loc="upper right")
    else:
        ax.text(0.5, 0.5, "no joints in common", ha="center", va="center", transform=ax.transAxes)
    ax.set_xlabel("time (s)")
    ax.set_xlim(t[0], t_end)
    ax.set_ylabel("distance (cm)")
    ax.set_title("deviation after vs before over time", fontsize=9)
    ax.grid(alpha=0.3)
    row += 1

    ax = fig.add_subplot(gs[row, 0])
    for tr, c in ((s.before, _B), (s.after, _A)):
        r = tr.root
        ax.plot(r[:, 0], r[:, 1], color=c, lw=1.3, label=style.LABELS[tr.label])
        ax.plot(r[0, 0], r[0, 1], "o", color=c, ms=5)
        ax.plot(r[-1, 0], r[-1, 1], ">", color=c, ms=6)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title("root path from above (o start, > end)", fontsize=9)
    ax.grid(alpha=0.3)

    ax = fig.add_subplot(gs[row, 1])
    if dev.shape[1]:
        x = np.arange(len(names))
        ax.bar(x, 100 * dev.mean(axis=0), color="0.35", label="mean (MPJPE)")
        ax.plot(x, 100 * dev.max(axis=0), "_", color=_P, ms=9, mew=2, label="max")
        ax.set_xticks(x, names, rotation=70, fontsize=6 if len(names) > 25 else 7)
        ax.legend(fontsize=7, loc="upper right")
    ax.set_ylabel("distance (cm)")
    ax.set_title("deviation per body part", fontsize=9)
    ax.grid(alpha=0.3, axis="y")
    row += 1

    if has_force:
        ax = fig.add_subplot(gs[row, :])
        for f, c, lab in ((s.root_force_before, _B, "before"), (s.root_force_after, _A, "after")):
            if f is not None:
                ax.plot(t, f, color=c, lw=1.3, label=f"{style.LABELS[lab]}: |root force| needed")
        ax.axhline(0.0, color="k", lw=0.8)
        ax.set_xlabel("time (s)")
        ax.set_xlim(t[0], t_end)
        ax.set_ylabel("force (N)")
        ax.set_title("non-physical root force each motion would need", fontsize=9)
        ax.legend(fontsize=7, loc="upper right")
        ax.grid(alpha=0.3)
    for ax in fig.axes:  # a constant curve must not turn into "1e-12 + 4" tick labels
        ax.ticklabel_format(axis="y", useOffset=False, style="plain")
    return fig


def figure_png(fig, dpi: int = 100) -> bytes:
    """PNG bytes of a matplotlib figure."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, facecolor="white")
    return buf.getvalue()
