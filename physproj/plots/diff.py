"""``diff``: show what the projection changed, as a filmstrip, an animation or an HTML report."""

from __future__ import annotations

import re
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from ..errors import OutputError, UsageError
from ..io.atomic import write_atomic
from ..motion import Motion
from .figures import figure_png, frame_plots
from .filmstrip import filmstrip
from .html import index_html, report_html
from .render import LAYOUTS
from .scene import DiffScene, prepare
from .summary import DiffSummary, summarize
from .video import write_video

__all__ = ["diff", "diff_batch", "EXTENSIONS"]

#: output kinds, by file extension
EXTENSIONS = (".png", ".mp4", ".gif", ".html")


def _check_out(out: Path) -> str:
    ext = out.suffix.lower()
    if ext not in EXTENSIONS:
        raise UsageError(
            f"{out}: unknown output type {ext or '(no extension)'!r}; choose one of: {', '.join(EXTENSIONS)}"
        )
    return ext


def _png_bytes(img) -> bytes:
    import imageio.v3 as iio

    return iio.imwrite("<bytes>", img, extension=".png")


def _report(scene: DiffScene, keyframes, panel_size, layout) -> tuple[str, DiffSummary]:
    strip = _png_bytes(filmstrip(scene, keyframes, panel_size, layout=layout))
    fig = frame_plots(scene)
    plots = figure_png(fig)
    summary = summarize(scene)
    return report_html(scene, summary, strip, plots), summary


def diff(
    before: Motion,
    after: Motion,
    out: str | Path,
    *,
    humanoid: Any = None,
    before_qpos: Any = None,
    after_qpos: Any = None,
    contacts_before: Any = None,
    contacts_after: Any = None,
    root_force_before: Any = None,
    root_force_after: Any = None,
    keyframes: int | Sequence[int] | None = None,
    layout: str = "overlay",
    panel_size: tuple[int, int] = (240, 320),
    video_size: tuple[int, int] = (640, 360),
    title: str | None = None,
) -> list[Path]:
    """Draw ``before`` and ``after`` together into ``out``; returns the written paths.

    The kind follows ``out``'s extension:

    * ``.png``: filmstrip of keyframes, both motions in each panel, the camera on the roots.
    * ``.mp4`` / ``.gif``: every frame, at the clip's rate (GIF: see :mod:`physproj.plots.video`).
    * ``.html``: one self-contained page with a summary table, the filmstrip and per-frame plots.

    Args:
        before, after: the input motion and its projection. They may differ in length and rate:
            ``after`` is resampled onto ``before``'s frames.
        humanoid: an object with ``.model`` (a ``mujoco.MjModel``) or the model itself; with a
            motion's qpos, that motion is drawn as the humanoid's geoms instead of a skeleton.
        before_qpos, after_qpos: ``(T', nq)`` humanoid poses (default: the motion's own ``qpos``
            when it fits the humanoid). Their rate: ``qpos_fps`` if it is the motion's own
            ``qpos``; else the motion's rate when ``T'`` equals its frame count; else the
            motion's ``qpos_fps``; else spread over the clip's duration.
        contacts_before, contacts_after: foot contacts, ``(T, feet)`` bool in the order of
            :func:`physproj.plots.foot_groups`, ``(T, joints)`` bool, or a mapping from foot or
            joint name to ``(T,)`` bool; ``T`` is the motion's own frame count (or before's).
            Default: detected from height and speed.
        root_force_before, root_force_after: ``(T,)`` N on before's timeline: the root force
            each motion would need (plotted in the HTML report when given).
        keyframes: number of filmstrip panels, or their frame indices (default 4-8).
        layout: ``"overlay"`` (both where they are) or ``"side"`` (after moved aside).
        panel_size: filmstrip panel ``(width, height)`` pixels.
        video_size: animation ``(width, height)`` pixels.
        title: heading of the report / filmstrip (default: ``before.meta["name"]``).

    Raises:
        UsageError: unknown extension (the message lists the valid ones) or bad option.
        OutputError: the output folder is missing or not writable.
    """
    out = Path(out)
    ext = _check_out(out)
    if layout not in LAYOUTS:
        raise UsageError(f"unknown layout {layout!r}; choose one of: {', '.join(LAYOUTS)}")
    scene = prepare(
        before,
        after,
        humanoid=humanoid,
        before_qpos=before_qpos,
        after_qpos=after_qpos,
        contacts_before=contacts_before,
        contacts_after=contacts_after,
        root_force_before=root_force_before,
        root_force_after=root_force_after,
        title=title,
    )
    if ext == ".png":
        return write_atomic({out: _png_bytes(filmstrip(scene, keyframes, panel_size, layout=layout))})
    if ext in (".mp4", ".gif"):
        return [write_video(scene, out, video_size, layout=layout)]
    page, _ = _report(scene, keyframes, panel_size, layout)
    return write_atomic({out: page.encode("utf-8")})


_PairItem = tuple[Any, ...]


def _items(pairs: Iterable[_PairItem] | Mapping[str, _PairItem]) -> list[tuple[str | None, Motion, Motion, dict]]:
    raw = [(k, *v) for k, v in pairs.items()] if isinstance(pairs, Mapping) else [tuple(p) for p in pairs]
    items = []
    for i, p in enumerate(raw):
        if len(p) == 2:
            items.append((None, p[0], p[1], {}))
        elif len(p) == 3 and isinstance(p[2], Motion):
            items.append((str(p[0]), p[1], p[2], {}))
        elif len(p) == 3 and isinstance(p[2], Mapping):
            items.append((None, p[0], p[1], dict(p[2])))
        elif len(p) == 4:
            items.append((str(p[0]), p[1], p[2], dict(p[3])))
        else:
            raise UsageError(
                f"diff_batch item {i}: expected (before, after), (name, before, after), "
                f"(before, after, options) or (name, before, after, options)"
            )
    return items


_BATCH_OPTIONS = {
    "humanoid", "before_qpos", "after_qpos", "contacts_before", "contacts_after", "root_force_before",
    "root_force_after", "keyframes", "layout", "panel_size", "video_size", "title",
}


def _safe_name(name: str) -> str:
    s = re.sub(r"[^A-Za-z0-9._-]+", "_", name).strip("._") or "clip"
    return s[:100]


def diff_batch(
    pairs: Iterable[_PairItem] | Mapping[str, _PairItem],
    out_dir: str | Path,
    *,
    title: str = "physproj diffs",
    **options: Any,
) -> list[Path]:
    """One HTML report per pair in ``out_dir`` plus ``index.html`` linking them (returned last).

    ``pairs``: items ``(before, after)``, ``(name, before, after)``, ``(before, after, options)``
    or ``(name, before, after, options)`` (options: :func:`diff`'s keywords for that clip, e.g.
    its qpos or contacts), or a mapping ``name -> (before, after[, options])``. Unnamed clips
    take ``before.meta["name"]`` or ``clip_000``, ``clip_001``, ... ``options`` here apply to
    every clip. ``out_dir`` is created if missing.
    """
    out_dir = Path(out_dir)
    items = _items(pairs)
    for i, (_, _, _, opts) in enumerate(items):  # check every option before writing anything
        unknown = set({**options, **opts}) - _BATCH_OPTIONS
        if unknown:
            raise UsageError(
                f"diff_batch item {i}: unknown option(s) {', '.join(sorted(unknown))}; "
                f"choose from: {', '.join(sorted(_BATCH_OPTIONS))}"
            )
    if out_dir.exists() and not out_dir.is_dir():
        raise OutputError(f"{out_dir}: output folder is a file")
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise OutputError(f"{out_dir}: cannot create the output folder: {e.strerror or e}") from None
    used: set[str] = {"index"}
    written: list[Path] = []
    entries: list[tuple[str, str, DiffSummary]] = []
    for i, (name, before, after, opts) in enumerate(items):
        if name is None:
            meta_name = before.meta.get("name") if isinstance(before, Motion) else None
            name = str(meta_name) if meta_name else f"clip_{i:03d}"
        stem = base = _safe_name(name)
        k = 1
        while stem.lower() in used:
            stem = f"{base}_{k}"
            k += 1
        used.add(stem.lower())
        kw = {**options, **opts}
        kw.setdefault("title", name)
        keyframes = kw.pop("keyframes", None)
        layout = kw.pop("layout", "overlay")
        panel_size = kw.pop("panel_size", (240, 320))
        kw.pop("video_size", None)
        if layout not in LAYOUTS:
            raise UsageError(f"unknown layout {layout!r}; choose one of: {', '.join(LAYOUTS)}")
        scene = prepare(before, after, **kw)
        page, summary = _report(scene, keyframes, panel_size, layout)
        path = out_dir / f"{stem}.html"
        written += write_atomic({path: page.encode("utf-8")})
        entries.append((name, path.name, summary))
    written += write_atomic({out_dir / "index.html": index_html(entries, title).encode("utf-8")})
    return written
