"""Animations of both motions in one scene: MP4 (H.264) or GIF, one video frame per clip frame.

Rates: the MP4 plays at the clip's own frame rate. A GIF stores each frame's delay in whole
centiseconds, and browsers play delays of 0 or 1 cs as 10 cs, so a GIF can show at most 50
frames per second. Up to 50 fps each frame is shown at its own time rounded to the nearest
centisecond (delays such as 3, 3, 4, 3, 3, 4 cs for 30 fps), which keeps the average rate and the
duration exact with at most 5 ms of jitter; faster clips use 2 cs per frame (50 fps) and play
slower than real time (use MP4 for those). Every clip frame is kept, so the frame count always
equals the clip's.

Files are written to a temporary name in the output folder, then renamed over the target.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from ..errors import OutputError
from .render import Renderer
from .scene import DiffScene

__all__ = ["gif_delays", "smooth", "camera_path", "write_video", "VIDEO_EXTENSIONS"]

VIDEO_EXTENSIONS = (".mp4", ".gif")


def gif_delays(num_frames: int, fps: float) -> np.ndarray:
    """``(num_frames,)`` int delays in centiseconds for a GIF of a clip at ``fps`` (see module doc)."""
    if fps > 50.0:
        return np.full(num_frames, 2, dtype=int)
    edges = np.rint(100.0 * np.arange(num_frames + 1) / fps).astype(int)
    return np.maximum(np.diff(edges), 2)


def smooth(x: np.ndarray, fps: float, window_s: float = 1.0) -> np.ndarray:
    """Moving average of ``x (T, ...)`` over about ``window_s`` seconds (edges held)."""
    x = np.asarray(x, float)
    n = max(1, int(round(window_s * fps)) | 1)  # odd window
    if n == 1 or len(x) < 2:
        return x
    flat = x.reshape(len(x), -1)
    pad = n // 2
    padded = np.pad(flat, ((pad, pad), (0, 0)), mode="edge")
    kernel = np.ones(n) / n
    out = np.stack([np.convolve(padded[:, k], kernel, mode="valid") for k in range(flat.shape[1])], axis=1)
    return out.reshape(x.shape)


def camera_path(scene: DiffScene, offset_xy: np.ndarray, window_s: float = 1.0) -> np.ndarray:
    """``(T, 2)``: the roots' midpoint, smoothed over ``window_s`` so the camera glides instead of bobbing."""
    mid = (scene.before.root[:, :2] + scene.after.root[:, :2] + offset_xy) / 2
    return smooth(mid, scene.fps, window_s)


def _frames(scene: DiffScene, size: tuple[int, int], layout: str) -> Iterator[np.ndarray]:
    with Renderer(scene, size, layout=layout, legend=True) as r:
        path = camera_path(scene, r.offset[:2])
        # zoom out ahead of a drift: smooth the running max of the distance both figures need
        need = r.fit_distances()
        n = max(1, int(round(scene.fps)))
        ahead = np.array([need[t : t + n].max() for t in range(len(need))])
        distance = np.maximum(smooth(ahead, scene.fps), need)
        for t in range(scene.num_frames):
            yield r.render(t, focus_xy=path[t], distance=float(distance[t]))


def _temp_in(out: Path) -> Path:
    folder = out.parent if str(out.parent) else Path(".")
    if not folder.is_dir():
        raise OutputError(f"{out}: output folder {folder} does not exist")
    if out.is_dir():
        raise OutputError(f"{out}: output path is a directory")
    fd, tmp = tempfile.mkstemp(prefix=f".{out.stem}.", suffix=f".part{out.suffix.lower()}", dir=folder)
    os.close(fd)
    return Path(tmp)


def write_video(scene: DiffScene, out: Path, size: tuple[int, int] = (640, 360), *, layout: str = "overlay") -> Path:
    """Render every frame of ``scene`` into ``out`` (``.mp4`` or ``.gif``) and return ``out``."""
    out = Path(out)
    w, h = (int(size[0]) // 2) * 2, (int(size[1]) // 2) * 2  # yuv420p needs even sizes
    tmp = _temp_in(out)
    try:
        if out.suffix.lower() == ".gif":
            # imageio's own GIF path quantises with median cut (about 25 ms a frame here); a fast
            # octree palette per frame, without dithering, is 5x quicker and keeps the flat colours exact
            from PIL import Image

            frames = [
                Image.fromarray(img).quantize(colors=128, method=Image.Quantize.FASTOCTREE, dither=Image.Dither.NONE)
                for img in _frames(scene, (w, h), layout)
            ]
            delays_ms = (10 * gif_delays(len(frames), scene.fps)).tolist()
            frames[0].save(
                tmp, format="GIF", save_all=True, append_images=frames[1:], duration=delays_ms, loop=0, optimize=False
            )
        else:
            import imageio_ffmpeg

            writer = imageio_ffmpeg.write_frames(
                str(tmp),
                (w, h),
                fps=scene.fps,
                codec="libx264",
                quality=None,
                macro_block_size=2,
                ffmpeg_log_level="error",
                output_params=["-crf", "20", "-preset", "veryfast", "-movflags", "+faststart"],
            )
            writer.send(None)
            try:
                for img in _frames(scene, (w, h), layout):
                    writer.send(np.ascontiguousarray(img))
            finally:
                writer.close()
        os.chmod(tmp, 0o644)
        os.replace(tmp, out)
    except BaseException:
        if tmp.exists():
            tmp.unlink()
        raise
    return out
