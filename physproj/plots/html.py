"""Self-contained HTML: every figure is an inline ``data:image/png;base64`` image, the style sheet is
inline, and nothing refers to another file or to the network, so a report can be mailed or
attached to an issue as one file."""

from __future__ import annotations

import base64
import html
import math
from collections.abc import Sequence

from .. import __version__
from . import style
from .scene import CONTACT_HEIGHT_MARGIN, CONTACT_SPEED, DiffScene
from .summary import DiffSummary

__all__ = ["data_uri", "report_html", "index_html"]

_CSS = """
body { font-family: system-ui, -apple-system, "Segoe UI", Helvetica, Arial, sans-serif; margin: 1.5em;
       color: #222; max-width: 1300px; }
h1 { font-size: 1.4em; } h2 { font-size: 1.1em; margin-top: 1.6em; }
table { border-collapse: collapse; font-size: 0.9em; }
th, td { border: 1px solid #ccc; padding: 0.25em 0.6em; text-align: right; }
th:first-child, td:first-child { text-align: left; }
img { max-width: 100%; height: auto; border: 1px solid #eee; }
.b { color: BEFORE; font-weight: 600; } .a { color: AFTER; font-weight: 600; }
.note { color: #666; font-size: 0.85em; }
"""


def data_uri(png: bytes) -> str:
    return "data:image/png;base64," + base64.b64encode(png).decode("ascii")


def _css() -> str:
    return _CSS.replace("BEFORE", style.hex_color(style.BEFORE)).replace("AFTER", style.hex_color(style.AFTER))


def _num(x: float, scale: float = 1.0, fmt: str = "{:.1f}") -> str:
    return "&ndash;" if x is None or (isinstance(x, float) and math.isnan(x)) else fmt.format(x * scale)


def _pct(x: float) -> str:
    return _num(x, 100.0, "{:.0f} %")


def _page(title: str, body: str) -> str:
    return (
        "<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n"
        f"<title>{html.escape(title)}</title>\n<style>{_css()}</style>\n</head>\n<body>\n{body}\n"
        f"<p class=\"note\">Made by physproj {html.escape(__version__)}.</p>\n</body>\n</html>\n"
    )


def _points_note(scene: DiffScene) -> str:
    def one(tr) -> str:
        return "humanoid geom surfaces" if tr.qpos is not None else "joint centres"

    b, a = one(scene.before), one(scene.after)
    return f"{b} for both" if a == b else f"{b} for before, {a} for after"


def report_html(scene: DiffScene, summary: DiffSummary, filmstrip_png: bytes, plots_png: bytes) -> str:
    """One clip's report: summary table, filmstrip, per-frame plots."""
    s, b, a = summary, summary.before, summary.after
    rows = [
        ("frames", f"{s.frames_before}", f"{s.frames_after}"),
        ("frame rate (fps)", f"{s.fps_before:g}", f"{s.fps_after:g}"),
        ("duration (s)", f"{s.frames_before / s.fps_before:.2f}", f"{s.frames_after / s.fps_after:.2f}"),
        ("deepest point below the floor (cm)", _num(b.max_penetration, 100), _num(a.max_penetration, 100)),
        ("frames penetrating the floor", _pct(b.penetrating), _pct(a.penetrating)),
        ("frames with the body off the floor", _pct(b.airborne), _pct(a.airborne)),
        ("foot speed during contact, skating (m/s)", _num(b.foot_skate, 1, "{:.2f}"), _num(a.foot_skate, 1, "{:.2f}")),
        ("foot contact (share of frames x feet)", _pct(b.contact), _pct(a.contact)),
    ]
    table = "\n".join(f"<tr><td>{html.escape(k)}</td><td>{x}</td><td>{y}</td></tr>" for k, x, y in rows)
    dev = (
        f"<p>Deviation of after from before (on before's timeline): mean per-joint position error "
        f"<b>{_num(s.mpjpe, 100)} cm</b>, largest <b>{_num(s.max_deviation, 100)} cm</b>"
        f"{' at ' + html.escape(s.worst_joint) if s.worst_joint else ''}; root moved "
        f"<b>{_num(s.root_deviation, 100)} cm</b> on average.</p>"
    )
    body = f"""<h1>{html.escape(scene.title)}</h1>
<p><span class="b">{html.escape(style.LABELS['before'])}</span> vs
<span class="a">{html.escape(style.LABELS['after'])}</span>.
Feet are green while in contact; anything below the floor (z = 0) is magenta.</p>
<h2>Summary</h2>
<table>
<tr><th></th><th class="b">before</th><th class="a">after</th></tr>
{table}
</table>
{dev}
<h2>Keyframes</h2>
<img alt="filmstrip of keyframes, before and after" src="{data_uri(filmstrip_png)}">
<h2>Per-frame plots</h2>
<img alt="per-frame plots" src="{data_uri(plots_png)}">
<p class="note">Body points: {_points_note(scene)}. Times are before's; after is resampled onto them (linear for positions, nearest frame for
contacts and poses; held at its last frame past its end). Contacts not given are detected: a foot joint
within {CONTACT_HEIGHT_MARGIN * 100:g} cm of its standing height, moving slower than {CONTACT_SPEED:g} m/s
horizontally.</p>"""
    return _page(f"{scene.title} - physproj diff", body)


def index_html(entries: Sequence[tuple[str, str, DiffSummary]], title: str = "physproj diffs") -> str:
    """Index of a batch: ``entries`` are ``(name, relative href, summary)``."""
    rows = []
    for name, href, s in entries:
        rows.append(
            f"<tr><td><a href=\"{html.escape(href, quote=True)}\">{html.escape(name)}</a></td>"
            f"<td>{s.frames_before}</td><td>{s.fps_before:g}</td>"
            f"<td>{_num(s.mpjpe, 100)}</td><td>{_num(s.max_deviation, 100)}</td>"
            f"<td>{_num(s.before.max_penetration, 100)}</td><td>{_num(s.after.max_penetration, 100)}</td>"
            f"<td>{_num(s.before.foot_skate, 1, '{:.2f}')}</td><td>{_num(s.after.foot_skate, 1, '{:.2f}')}</td></tr>"
        )
    body = f"""<h1>{html.escape(title)}</h1>
<p>{len(entries)} clip{'s' if len(entries) != 1 else ''}. Each name opens its report.</p>
<table>
<tr><th>clip</th><th>frames</th><th>fps</th><th>MPJPE (cm)</th><th>max deviation (cm)</th>
<th class="b">max below floor (cm)</th><th class="a">max below floor (cm)</th>
<th class="b">skating (m/s)</th><th class="a">skating (m/s)</th></tr>
{chr(10).join(rows)}
</table>
<p class="note">Orange columns: before (input); blue: after (projected).</p>"""
    return _page(title, body)
