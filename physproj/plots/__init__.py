"""Visual diffs of a motion before and after projection: filmstrips, animations, HTML reports.

>>> from physproj.plots import diff
>>> diff(before, after, "walk.html")        # doctest: +SKIP

Rendering is off-screen (pyvista / VTK, EGL or a GPU; no display needed); plots use matplotlib's
Agg canvas. Colours: before = orange-red, after = blue, feet in contact = green, anything below
the floor = magenta.
"""

from .diff import EXTENSIONS, diff, diff_batch
from .figures import frame_plots
from .filmstrip import filmstrip, keyframe_indices
from .render import Renderer
from .scene import DiffScene, FootGroup, detect_contacts, foot_groups, prepare
from .summary import DiffSummary, summarize
from .video import gif_delays, write_video

__all__ = [
    "diff",
    "diff_batch",
    "EXTENSIONS",
    "prepare",
    "DiffScene",
    "FootGroup",
    "foot_groups",
    "detect_contacts",
    "filmstrip",
    "keyframe_indices",
    "frame_plots",
    "Renderer",
    "write_video",
    "gif_delays",
    "summarize",
    "DiffSummary",
]
