"""A filmstrip: keyframes of both motions rendered side by side in one PNG-ready image."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ..errors import UsageError
from . import style
from .render import Renderer
from .scene import DiffScene

__all__ = ["keyframe_indices", "filmstrip", "legend_strip", "HEADER_HEIGHT"]

#: pixels of the legend strip above the panels
HEADER_HEIGHT = 34
_GAP = 4


def keyframe_indices(num_frames: int, fps: float, keyframes: int | Sequence[int] | None = None) -> np.ndarray:
    """Frames to show: ``keyframes`` evenly spaced ones including the first and last (default: about
    one per 1.5 s, 4 to 8), or the given frame indices."""
    if keyframes is None:
        k = int(np.clip(round(num_frames / fps / 1.5) + 1, 4, 8))
    elif isinstance(keyframes, (int, np.integer)):
        k = int(keyframes)
        if k < 1:
            raise UsageError(f"keyframes must be at least 1, got {k}")
    else:
        idx = np.asarray(list(keyframes), dtype=int)
        if idx.size == 0 or idx.min() < 0 or idx.max() >= num_frames:
            raise UsageError(f"keyframe indices must lie in 0..{num_frames - 1}, got {idx.tolist()}")
        return idx
    k = min(k, num_frames)
    return np.unique(np.rint(np.linspace(0, num_frames - 1, k)).astype(int))


def legend_strip(width: int, height: int = HEADER_HEIGHT, title: str = "") -> np.ndarray:
    """``(height, width, 3) uint8`` legend: the four colours and their meaning, plus a title."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.patches import Patch

    fig = Figure(figsize=(width / 100, height / 100), dpi=100)
    FigureCanvasAgg(fig)
    handles = [
        Patch(color=style.hex_color(style.BEFORE), label=style.LABELS["before"]),
        Patch(color=style.hex_color(style.AFTER), label=style.LABELS["after"]),
        Patch(color=style.hex_color(style.CONTACT), label="foot contact"),
        Patch(color=style.hex_color(style.PENETRATION), label="below floor"),
    ]
    if title and width >= 700:
        fig.text(0.005, 0.5, title, va="center", ha="left", fontsize=9, fontweight="bold")
        anchor, loc = (1.0, 0.5), "center right"
    else:
        anchor, loc = (0.5, 0.5), "center"
    fig.legend(
        handles=handles, loc=loc, bbox_to_anchor=anchor, ncol=4, frameon=False, fontsize=8,
        handlelength=1.2, columnspacing=1.0, handletextpad=0.4,
    )
    fig.canvas.draw()
    return np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()


def filmstrip(
    scene: DiffScene,
    keyframes: int | Sequence[int] | None = None,
    panel_size: tuple[int, int] = (240, 320),
    *,
    layout: str = "overlay",
    max_columns: int = 6,
) -> np.ndarray:
    """``(H, W, 3) uint8``: a legend strip over a grid of keyframe panels (at most ``max_columns``
    per row), each a render with the camera on the roots at that frame."""
    idx = keyframe_indices(scene.num_frames, scene.fps, keyframes)
    rows = int(np.ceil(len(idx) / max_columns))
    cols = int(np.ceil(len(idx) / rows))
    w, h = int(panel_size[0]), int(panel_size[1])
    W = cols * w + (cols - 1) * _GAP
    H = HEADER_HEIGHT + rows * h + (rows - 1) * _GAP
    out = np.full((H, W, 3), 255, np.uint8)
    out[:HEADER_HEIGHT] = legend_strip(W, HEADER_HEIGHT, scene.title)
    with Renderer(scene, (w, h), layout=layout) as r:
        distance = float(r.fit_distances()[idx].max())  # one zoom for all panels: sizes compare
        for k, t in enumerate(idx):
            y0 = HEADER_HEIGHT + (k // cols) * (h + _GAP)
            x0 = (k % cols) * (w + _GAP)
            label = f"t = {scene.times[t]:.2f} s  #{t + 1}"
            out[y0 : y0 + h, x0 : x0 + w] = r.render(int(t), label=label, distance=distance)
    return out
