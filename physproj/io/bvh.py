"""BVH (Biovision Hierarchy) motion files: read into a :class:`Motion`, write one back.

Reading
    * Any channel order; a joint has 0, 3 or 6 channels: up to three position channels and up
      to three rotation channels on distinct axes. Rotation channels are intrinsic Euler angles
      in degrees, composed in the listed order (``Zrotation Yrotation Xrotation`` gives
      ``R = Rz @ Ry @ Rx``). Position channels are applied before the rotation (outermost).
    * Root: ``Motion.root_pos`` = root ``OFFSET`` + root position channels (world position of
      the root joint). A non-root joint's position channels *replace* its ``OFFSET`` and go to
      ``Motion.translations`` (``(T, J, 3)``; joints without position channels hold their
      offset there). ``translations`` is None when no non-root joint has position channels.
    * ``End Site`` blocks become skeleton joints with ``end_site=True``, named
      ``<parent>_End``, identity rotation, offset = the end-site offset.
    * Axes: Y-up unless ``options.up == "z"``; converted to physproj's Z-up. Units:
      ``options.units == "auto"`` guesses from the skeleton's height in file units (the larger
      of the rest-pose and first-frame vertical extents; see
      :func:`physproj.units.detect_unit_scale`), otherwise ``unit_scale(options.units)``.
    * ``fps = 1 / Frame Time``, snapped to the nearest integer when within 0.01 % (files print
      1/120 s as ``.0083333``).
    * Every malformed file raises :class:`InputError` naming the file and the problem; nothing
      partial is returned.

Writing
    * A Motion read from BVH (``meta["format"] == "bvh"`` and the same joints) is written with
      its original hierarchy, channel lists (names and order), root offset, axes, units and
      frame time (when ``fps`` still matches it).
    * Any other Motion with rotations gets the default layout (:data:`DEFAULT_ROOT_CHANNELS`,
      :data:`DEFAULT_JOINT_CHANNELS`, Y-up, centimetres, root ``OFFSET 0 0 0``, joints in
      depth-first order, leaf ``end_site`` joints as ``End Site``).
    * In either layout a joint whose translation is animated but that has no position channels
      gains ``Xposition Yposition Zposition``, and one that rotates but has no rotation
      channels gains ``Zrotation Yrotation Xrotation``, so no motion is dropped.
    * Euler angles are chosen continuous in time (no 180 degree flips or 360 degree wraps
      between frames) and, for a Motion read from BVH, on the branch of the source file's
      first frame, so read -> write -> read reproduces the raw channel values.
    * Numbers are written with 6 decimals (trailing zeros trimmed).
    * Position-only motions (``rotations is None``) raise :class:`UsageError`.
    * Several motions are written to ``<stem>_00.bvh``, ``<stem>_01.bvh``, ... (a BVH file
      holds one clip).
"""

from __future__ import annotations

import io
import re
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError, UsageError
from ..motion import Motion, Skeleton, forward_kinematics
from ..rotations import Y_UP_TO_Z_UP, quat_from_euler, quat_identity, quat_to_euler
from ..units import UNITS, detect_unit_scale, from_z_up, to_z_up, unit_scale
from .common import MAX_FPS, MAX_JOINTS, ReadOptions, WriteOptions, read_text

__all__ = [
    "NAME",
    "EXTENSIONS",
    "DEFAULT_ROOT_CHANNELS",
    "DEFAULT_JOINT_CHANNELS",
    "DEFAULT_UNIT",
    "sniff",
    "read",
    "parse",
    "to_motion",
    "dump",
    "encode",
    "euler_to_quat",
    "BvhData",
    "BvhJoint",
    "channel_table",
]

NAME = "bvh"
EXTENSIONS = (".bvh",)

#: Channels of the root / other joints in the default layout (Motions not read from BVH).
DEFAULT_ROOT_CHANNELS = ("Xposition", "Yposition", "Zposition", "Zrotation", "Yrotation", "Xrotation")
DEFAULT_JOINT_CHANNELS = ("Zrotation", "Yrotation", "Xrotation")
#: File unit of the default layout (what Blender's and most tools' BVH importers expect).
DEFAULT_UNIT = "cm"

_POS = {"xposition": 0, "yposition": 1, "zposition": 2}
_ROT = {"xrotation": "X", "yrotation": "Y", "zrotation": "Z"}
_BOM = b"\xef\xbb\xbf"
_KEYWORDS = {"ROOT", "JOINT", "END", "OFFSET", "CHANNELS", "{", "}", "MOTION"}


# --------------------------------------------------------------------------- parsed file


@dataclass(frozen=True)
class BvhJoint:
    """One node of the file's hierarchy, in file (depth-first) order.

    Attributes:
        name: joint name (``<parent>_End`` for an End Site).
        parent: index of the parent node, -1 for the root.
        offset: ``(3,)`` OFFSET in file units and axes.
        channels: channel names as spelled in the file (empty for End Sites).
        end_site: True for an ``End Site`` block.
    """

    name: str
    parent: int
    offset: np.ndarray
    channels: tuple[str, ...]
    end_site: bool


@dataclass(frozen=True)
class BvhData:
    """A BVH file as written, before any unit or axis conversion.

    Attributes:
        joints: hierarchy nodes in file order (End Sites included).
        frame_time: seconds per frame.
        frame_time_text: the ``Frame Time:`` value as written.
        values: ``(T, C)`` channel values, columns in file order.
    """

    joints: tuple[BvhJoint, ...]
    frame_time: float
    frame_time_text: str
    values: np.ndarray

    @property
    def columns(self) -> list[tuple[int, str]]:
        """``(joint index, channel name)`` of every column of ``values``."""
        return [(j, c) for j, b in enumerate(self.joints) for c in b.channels]


def channel_table(path: str | Path) -> tuple[list[tuple[str, str]], np.ndarray]:
    """The raw channels of a BVH file: ``[(joint name, channel name)]`` and ``(T, C)`` values."""
    data = parse(Path(path), read_text(Path(path)))
    return [(data.joints[j].name, c) for j, c in data.columns], data.values


# --------------------------------------------------------------------------- sniff


def sniff(path: Path, head: bytes) -> bool:
    """True if the content starts with ``HIERARCHY`` (after an optional BOM and whitespace)."""
    h = head[len(_BOM):] if head.startswith(_BOM) else head
    return h.lstrip().upper().startswith(b"HIERARCHY")


# --------------------------------------------------------------------------- parsing


def _short(tok: str) -> str:
    """A token quoted for a one-line, ASCII message."""
    return ascii(tok if len(tok) <= 40 else tok[:37] + "...")


class _Tokens:
    """Whitespace-separated header tokens with their line numbers (for error messages)."""

    def __init__(self, path: Path, text: str, first_line: int):
        self.path = path
        self.toks: list[str] = []
        self.lines: list[int] = []
        for n, line in enumerate(text.splitlines(), start=first_line):
            for t in line.split():
                self.toks.append(t)
                self.lines.append(n)
        self.i = 0

    def error(self, problem: str, at: int | None = None) -> InputError:
        k = self.i if at is None else at
        if k < len(self.lines):
            return InputError(self.path, f"line {self.lines[k]}: {problem}")
        return InputError(self.path, f"HIERARCHY is truncated before MOTION: {problem}")

    def next(self, what: str) -> str:
        if self.i >= len(self.toks):
            raise self.error(f"expected {what}")
        t = self.toks[self.i]
        self.i += 1
        return t

    def peek(self) -> str | None:
        return self.toks[self.i] if self.i < len(self.toks) else None

    def number(self, what: str) -> float:
        t = self.next(what)
        try:
            v = float(t)
        except ValueError:
            raise self.error(f"{what} is not a number: {_short(t)}", self.i - 1) from None
        if not np.isfinite(v):
            raise self.error(f"{what} is not finite: {_short(t)}", self.i - 1)
        return v


def _parse_hierarchy(tk: _Tokens) -> list[BvhJoint]:
    first = tk.next("HIERARCHY")
    if first.upper() != "HIERARCHY":
        raise InputError(tk.path, f"not a BVH file: starts with {_short(first)}, expected HIERARCHY")
    joints: list[dict] = []
    stack: list[int] = []  # open blocks (indices into joints)
    pending: dict | None = None  # ROOT/JOINT/End Site waiting for its '{'
    while tk.peek() is not None:
        start = tk.i
        t = tk.next("a keyword")
        key = t.upper()
        if key in ("ROOT", "JOINT"):
            if pending is not None:
                raise tk.error(f"{t} before the '{{' of {pending['name']!r}", start)
            if key == "ROOT" and (stack or joints):
                raise tk.error("a second ROOT; files with several hierarchies are not supported", start)
            if key == "JOINT" and not stack:
                raise tk.error("JOINT outside any ROOT block", start)
            if stack and joints[stack[-1]]["end_site"]:
                raise tk.error("JOINT inside an End Site block", start)
            parts = []
            while tk.peek() is not None and tk.peek() != "{" and tk.lines[tk.i] == tk.lines[start]:
                parts.append(tk.next("a name"))
            if not parts:
                raise tk.error(f"{t} without a name", start)
            pending = {"name": " ".join(parts), "end_site": False, "line": tk.lines[start], "kw": key}
        elif key == "END":
            s = tk.next("'Site' after 'End'")
            if s.upper() != "SITE":
                raise tk.error(f"expected 'End Site', got 'End {s}'", start)
            if pending is not None or not stack:
                raise tk.error("End Site outside a joint block", start)
            if joints[stack[-1]]["end_site"]:
                raise tk.error("End Site inside an End Site block", start)
            pending = {"name": joints[stack[-1]]["name"] + "_End", "end_site": True, "line": tk.lines[start]}
        elif t == "{":
            if pending is None:
                raise tk.error("unexpected '{'", start)
            pending["parent"] = stack[-1] if stack else -1
            pending["offset"] = None
            pending["channels"] = None
            if len(joints) >= MAX_JOINTS:
                raise tk.error(f"more than {MAX_JOINTS} joints in HIERARCHY", start)
            joints.append(pending)
            stack.append(len(joints) - 1)
            pending = None
        elif t == "}":
            if pending is not None:
                raise tk.error(f"'}}' before the '{{' of {pending['name']!r}", start)
            if not stack:
                raise tk.error("unbalanced '}'", start)
            b = joints[stack.pop()]
            if b["offset"] is None:
                raise tk.error(f"joint {b['name']!r} (line {b['line']}) has no OFFSET", start)
            if b["channels"] is None and not b["end_site"]:
                raise tk.error(f"joint {b['name']!r} (line {b['line']}) has no CHANNELS", start)
            if not stack:
                # The root block is closed: only MOTION may follow (checked by the caller).
                if tk.peek() is not None:
                    raise tk.error(f"unexpected {_short(tk.peek())} after the ROOT block", tk.i)
        elif key == "OFFSET":
            if not stack or pending is not None:
                raise tk.error("OFFSET outside a joint block", start)
            b = joints[stack[-1]]
            if b["offset"] is not None:
                raise tk.error(f"second OFFSET in joint {b['name']!r}", start)
            b["offset"] = np.array([tk.number("OFFSET x"), tk.number("OFFSET y"), tk.number("OFFSET z")])
        elif key == "CHANNELS":
            if not stack or pending is not None:
                raise tk.error("CHANNELS outside a joint block", start)
            b = joints[stack[-1]]
            if b["end_site"]:
                raise tk.error("CHANNELS in an End Site block", start)
            if b["channels"] is not None:
                raise tk.error(f"second CHANNELS in joint {b['name']!r}", start)
            nt = tk.next("the channel count")
            try:
                n = int(nt)
            except ValueError:
                raise tk.error(f"channel count is not an integer: {_short(nt)}", start + 1) from None
            if not 0 <= n <= 6:
                raise tk.error(f"joint {b['name']!r} declares {n} channels (0 to 6 allowed)", start + 1)
            chans = []
            for k in range(n):
                c = tk.next(f"{n} channel names")
                if c.upper() in _KEYWORDS:
                    raise tk.error(f"joint {b['name']!r} declares CHANNELS {n} but lists {k}", start)
                if c.lower() not in _POS and c.lower() not in _ROT:
                    raise tk.error(
                        f"unknown channel {_short(c)} in joint {b['name']!r} "
                        "(known: Xposition Yposition Zposition Xrotation Yrotation Zrotation)",
                        tk.i - 1,
                    )
                chans.append(c)
            low = [c.lower() for c in chans]
            if len(set(low)) != len(low):
                raise tk.error(f"joint {b['name']!r} lists a channel twice: {' '.join(chans)}", start)
            nrot = sum(c in _ROT for c in low)
            npos = sum(c in _POS for c in low)
            if nrot not in (0, 3) or npos not in (0, 3):
                raise tk.error(
                    f"joint {b['name']!r} has {npos} position and {nrot} rotation channels; "
                    "supported are 0 or 3 of each",
                    start,
                )
            b["channels"] = tuple(chans)
        else:
            raise tk.error(f"unexpected {_short(t)} in HIERARCHY")
    if pending is not None:
        raise tk.error(f"{pending['name']!r} has no '{{' block (header truncated?)")
    if stack:
        b = joints[stack[-1]]
        raise InputError(
            tk.path,
            f"HIERARCHY is truncated: the block of {b['name']!r} (line {b['line']}) is never closed (missing '}}')",
        )
    if not joints:
        raise InputError(tk.path, "HIERARCHY holds no ROOT joint")
    return [
        BvhJoint(b["name"], b["parent"], b["offset"], tuple(b["channels"] or ()), b["end_site"]) for b in joints
    ]


_MOTION_RE = re.compile(r"^[ \t]*MOTION[ \t]*\r?$", re.MULTILINE | re.IGNORECASE)
_FRAMES_RE = re.compile(r"[ \t]*Frames[ \t]*:[ \t]*(\S*)[ \t]*\r?(?:\n|\Z)", re.IGNORECASE)
_FTIME_RE = re.compile(r"[ \t]*Frame[ \t]*Time[ \t]*:[ \t]*(\S*)[ \t]*\r?(?:\n|\Z)", re.IGNORECASE)
_BLANK_RE = re.compile(r"(?:[ \t]*\r?\n)*")


def _unique_names(joints: list[BvhJoint], path: Path) -> list[BvhJoint]:
    """Reject duplicate joint names; give End Sites unique ``<parent>_End[N]`` names."""
    seen: set[str] = set()
    for b in joints:
        if not b.end_site:
            if b.name in seen:
                raise InputError(path, f"joint name {b.name!r} appears twice in HIERARCHY")
            seen.add(b.name)
    out = []
    next_k: dict[str, int] = {}  # per base name: the suffix to try next (linear even for 1e5 End Sites)
    for b in joints:
        if b.end_site:
            name, k = b.name, next_k.get(b.name, 2)
            while name in seen:
                name, k = f"{b.name}{k}", k + 1
            next_k[b.name] = k
            seen.add(name)
            b = BvhJoint(name, b.parent, b.offset, b.channels, b.end_site)
        out.append(b)
    return out


def _locate_bad_row(path: Path, data: str, first_line: int, ncols: int, nframes: int) -> InputError:
    """Slow pass over the motion rows to name the first malformed one (only on failure)."""
    lines = data.splitlines()
    last = max((i for i, l in enumerate(lines) if l.strip()), default=-1)
    frame = 0
    for i, line in enumerate(lines):
        toks = line.split()
        if not toks:
            continue
        where = f"line {first_line + i} (frame {frame + 1})"
        for t in toks:
            try:
                float(t)
            except ValueError:
                return InputError(path, f"{where}: non-numeric value {_short(t)}")
        if len(toks) != ncols:
            if i == last and len(toks) < ncols:
                return InputError(
                    path, f"motion data is truncated: the last row, {where}, has {len(toks)} of {ncols} values"
                )
            return InputError(path, f"{where} has {len(toks)} values, expected {ncols} (the channel count)")
        frame += 1
    return InputError(path, f"motion data cannot be parsed (Frames: {nframes}, {ncols} channels)")


def parse(path: Path, text: str) -> BvhData:
    """Parse BVH ``text`` (from ``path``, used in messages). Raises :class:`InputError`."""
    if text.startswith("\ufeff"):
        text = text[1:]
    if "\r" in text:  # CRLF and old-Mac CR-only line ends read as LF (line numbers stay right)
        text = text.replace("\r\n", "\n").replace("\r", "\n")
    if not text.strip():
        raise InputError(path, "file is empty")
    if "\x00" in text:
        raise InputError(path, "binary data where BVH text was expected")
    if not text.lstrip()[:9].upper() == "HIERARCHY":
        first = text.split(None, 1)[0] if text.split() else ""
        raise InputError(path, f"not a BVH file: starts with {_short(first)}, expected HIERARCHY")
    m = _MOTION_RE.search(text)
    header = text if m is None else text[: m.start()]
    tk = _Tokens(path, header, 1)
    try:
        joints = _unique_names(_parse_hierarchy(tk), path)
    except InputError as e:
        if m is None:  # most likely cut off inside the header: say so
            raise InputError(path, f"{e.problem}; no MOTION section (file truncated?)") from None
        raise
    if m is None:
        raise InputError(path, "no MOTION section (file truncated after HIERARCHY?)")

    motion_line = text.count("\n", 0, m.start()) + 1
    pos = m.end()
    pos = pos + 1 if text.startswith("\n", pos) else pos
    pos = _BLANK_RE.match(text, pos).end()
    fm = _FRAMES_RE.match(text, pos)
    if fm is None:
        raise InputError(path, f"line {motion_line + 1}: expected 'Frames: N' after MOTION")
    try:
        nframes = int(fm.group(1))
    except ValueError:
        raise InputError(path, f"'Frames:' is not an integer: {_short(fm.group(1))}") from None
    if nframes < 1:
        raise InputError(path, f"'Frames:' declares {nframes} frames; a clip needs at least one")
    pos = _BLANK_RE.match(text, fm.end()).end()
    tm = _FTIME_RE.match(text, pos)
    if tm is None:
        raise InputError(path, "expected 'Frame Time: seconds' after 'Frames:'")
    ft_text = tm.group(1)
    try:
        frame_time = float(ft_text)
    except ValueError:
        raise InputError(path, f"'Frame Time:' is not a number: {_short(ft_text)}") from None
    if not (np.isfinite(frame_time) and frame_time > 0):
        raise InputError(path, f"'Frame Time:' must be a positive number of seconds, got {_short(ft_text)}")
    if not frame_time * MAX_FPS >= 1.0:  # 1 / 1e-320 is inf; anything past MAX_FPS is corrupt
        raise InputError(
            path, f"'Frame Time:' {_short(ft_text)} s is too short (more than {MAX_FPS:.0f} frames per second)"
        )

    data = text[tm.end():]
    data_line = text.count("\n", 0, tm.end()) + 1
    ncols = sum(len(b.channels) for b in joints)
    if not data.strip():
        raise InputError(path, f"motion data is truncated: 'Frames:' declares {nframes} frames but no rows follow")
    if ncols == 0:
        raise InputError(path, "HIERARCHY declares no channels, yet MOTION holds data")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            # numpy's C parser: one row per line, blank lines skipped. ~1 s for 7 M values.
            values = np.loadtxt(io.StringIO(data), dtype=float, comments=None, ndmin=2)
    except ValueError:
        raise _locate_bad_row(path, data, data_line, ncols, nframes) from None
    if values.shape[1] != ncols:
        raise InputError(path, f"motion rows have {values.shape[1]} values, expected {ncols} (the channel count)")
    rows = values.shape[0]
    if rows > nframes:
        raise InputError(
            path, f"motion data has {rows} rows but 'Frames:' declares {nframes} (more rows than declared)"
        )
    if rows < nframes:
        raise InputError(
            path, f"motion data is truncated: 'Frames:' declares {nframes} frames but only {rows} rows follow"
        )
    if not np.all(np.isfinite(values)):
        t, c = (int(i) for i in np.argwhere(~np.isfinite(values))[0])
        cols = [(j, ch) for j, b in enumerate(joints) for ch in b.channels]
        j, ch = cols[c]
        raise InputError(
            path, f"non-finite value {float(values[t, c])!r} in frame {t + 1}, joint {joints[j].name!r} channel {ch}"
        )
    return BvhData(tuple(joints), frame_time, ft_text, values)


# --------------------------------------------------------------------------- conversion


def _rot_order(channels: Sequence[str]) -> str:
    return "".join(_ROT[c.lower()] for c in channels if c.lower() in _ROT)


def _pos_columns(channels: Sequence[str]) -> list[tuple[int, int]]:
    """``(channel index, axis)`` of the position channels."""
    return [(k, _POS[c.lower()]) for k, c in enumerate(channels) if c.lower() in _POS]


def _file_pose(bvh: BvhData) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Root position ``(T, 3)``, local quaternions ``(T, J, 4)`` and local translations
    ``(T, J, 3)`` or None, all in file units and axes."""
    T = bvh.values.shape[0]
    J = len(bvh.joints)
    quats = quat_identity((T, J))
    trans = None
    root_pos = np.broadcast_to(bvh.joints[0].offset, (T, 3)).copy()
    col = 0
    by_order: dict[str, list[tuple[int, list[int]]]] = {}
    for j, b in enumerate(bvh.joints):
        cols = np.arange(col, col + len(b.channels))
        col += len(b.channels)
        pc = _pos_columns(b.channels)
        if pc:
            p = np.broadcast_to(b.offset, (T, 3)).copy() if j == 0 else np.zeros((T, 3))
            for k, axis in pc:
                p[:, axis] += bvh.values[:, cols[k]]
            if j == 0:
                root_pos = p
            else:
                if trans is None:
                    trans = np.broadcast_to(np.stack([bb.offset for bb in bvh.joints]), (T, J, 3)).copy()
                trans[:, j] = p
        order = _rot_order(b.channels)
        if order:
            rc = [int(cols[k]) for k, c in enumerate(b.channels) if c.lower() in _ROT]
            by_order.setdefault(order, []).append((j, rc))
    for order, items in by_order.items():
        idx = [j for j, _ in items]
        ang = np.stack([bvh.values[:, rc] for _, rc in items], axis=1)  # (T, n, 3)
        quats[:, idx] = euler_to_quat(order, ang)
    if trans is not None:
        trans[:, 0] = root_pos
    return root_pos, quats, trans


def euler_to_quat(order: str, angles_deg: np.ndarray) -> np.ndarray:
    """Same as :func:`physproj.rotations.quat_from_euler` (intrinsic, degrees, wxyz), in closed
    form: ``q = q_i(a) q_j(b) q_k(c)`` for distinct axes ``i j k``. ~5x faster than scipy's
    ``from_euler`` here, which dominated reading long files (tests check the two agree).

    ``angles_deg (..., 3)`` -> ``(..., 4)``.
    """
    ax = ["XYZ".index(a) for a in order.upper()]
    if len(ax) != 3 or len(set(ax)) != 3:
        return quat_from_euler(order, angles_deg)
    h = np.deg2rad(np.asarray(angles_deg, float)) * 0.5
    c, s = np.cos(h), np.sin(h)
    c1, c2, c3 = c[..., 0], c[..., 1], c[..., 2]
    s1, s2, s3 = s[..., 0], s[..., 1], s[..., 2]
    # e_i e_j = eps e_k, with eps = +1 for the cyclic orders XYZ, YZX, ZXY.
    eps = 1.0 if (ax[1] - ax[0]) % 3 == 1 else -1.0
    q = np.empty((*h.shape[:-1], 4))
    q[..., 0] = c1 * c2 * c3 - eps * s1 * s2 * s3
    q[..., 1 + ax[0]] = s1 * c2 * c3 + eps * c1 * s2 * s3
    q[..., 1 + ax[1]] = c1 * s2 * c3 - eps * s1 * c2 * s3
    q[..., 1 + ax[2]] = c1 * c2 * s3 + eps * s1 * s2 * c3
    return q


def _y_up_to_z_up_quat(q: np.ndarray, inverse: bool = False) -> np.ndarray:
    """Conjugate rotations by :data:`Y_UP_TO_Z_UP` (``C R C^T``; ``C^T R C`` if ``inverse``).

    Conjugating a rotation by C rotates its axis by C and keeps its angle: ``(w, C v)``.
    """
    out = np.empty_like(q)
    out[..., 0] = q[..., 0]
    out[..., 1:] = q[..., 1:] @ (Y_UP_TO_Z_UP if inverse else Y_UP_TO_Z_UP.T)
    return out


def _vertical_extent(skel: Skeleton, root_pos, quats, trans, axis: int) -> float:
    rest = skel.rest_positions()[:, axis]
    first = forward_kinematics(skel, root_pos[:1], quats[:1], None if trans is None else trans[:1])[0][0, :, axis]
    return float(max(np.ptp(rest), np.ptp(first)))


def _check_options(options: ReadOptions) -> tuple[str, str]:
    up = (options.up or "auto").lower()
    if up not in ("auto", "y", "z"):
        raise UsageError(f"unknown up axis {options.up!r}; choose one of: auto, y, z")
    units = options.units or "auto"
    if units != "auto":
        unit_scale(units)  # raises UsageError listing the choices
    return ("y" if up == "auto" else up), units


def _snap_fps(frame_time: float) -> float:
    fps = 1.0 / frame_time
    r = round(fps)
    return float(r) if r > 0 and abs(fps - r) <= 1e-4 * fps else fps


def to_motion(bvh: BvhData, options: ReadOptions, path: Path | None = None) -> Motion:
    """Convert parsed file content to a Motion (Z-up, metres) with the layout in ``meta``."""
    up, units = _check_options(options)
    root_f, quat_f, trans_f = _file_pose(bvh)
    parents = np.array([b.parent for b in bvh.joints])
    offsets_f = np.stack([b.offset for b in bvh.joints])
    end = np.array([b.end_site for b in bvh.joints])
    names = tuple(b.name for b in bvh.joints)
    skel_f = Skeleton(names, parents, offsets_f, end)
    if units == "auto":
        height = _vertical_extent(skel_f, root_f, quat_f, trans_f, 1 if up == "y" else 2)
        unit, s = detect_unit_scale(height)
    else:
        unit, s = units, unit_scale(units)

    skel = Skeleton(names, parents, to_z_up(offsets_f * s, up), end)
    root_pos = to_z_up(root_f * s, up)
    trans = None if trans_f is None else to_z_up(trans_f * s, up)
    quats = quat_f if up == "z" else _y_up_to_z_up_quat(quat_f)
    meta = {
        "format": NAME,
        "up": up,
        "unit": unit,
        "unit_scale": float(s),
        "joint_names": list(names),
        "end_sites": [bool(e) for e in end],
        "channels": [list(b.channels) for b in bvh.joints],
        "frame_time": float(bvh.frame_time),
        "frame_time_text": bvh.frame_time_text,
        "root_offset": [float(v) for v in bvh.joints[0].offset],
        # How the file spells its angles, per joint: the writer picks the same Euler triple
        # (a rotation has two, plus 360 degree shifts), so read -> write -> read is exact.
        **_euler_style(bvh),
    }
    if path is not None:
        meta["source"] = str(path)
    return Motion.from_rotations(skel, _snap_fps(bvh.frame_time), root_pos, quats, trans, meta)


def _euler_style(bvh: BvhData) -> dict[str, list]:
    """``euler_mode``: per joint ``"principal"`` (every frame's triple in the principal range,
    first and third angles in [-180, 180], middle in [-90, 90]: what most exporters write, with
    jumps at +-180) or ``"continuous"`` (angles unwrapped over time, e.g. CMU roots), None
    without rotation channels. ``euler_ref``: first frame's angles (file degrees) or None."""
    modes: list[str | None] = []
    refs: list[list[float] | None] = []
    col = 0
    for b in bvh.joints:
        rc = [col + k for k, c in enumerate(b.channels) if c.lower() in _ROT]
        col += len(b.channels)
        if not rc:
            modes.append(None)
            refs.append(None)
            continue
        e = bvh.values[:, rc]
        principal = np.all(np.abs(e[:, [0, 2]]) <= 180.0) and np.all(np.abs(e[:, 1]) <= 90.0)
        modes.append("principal" if principal else "continuous")
        refs.append([float(v) for v in e[0]])
    return {"euler_mode": modes, "euler_ref": refs}


def read(path: Path, options: ReadOptions) -> list[Motion]:
    """Read the one clip of a BVH file. Raises :class:`InputError` / :class:`UsageError`."""
    p = Path(path)
    _check_options(options)
    text = read_text(p)
    return [to_motion(parse(p, text), options, p)]


# --------------------------------------------------------------------------- writing


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + 180.0) % 360.0 - 180.0


def _euler(order: str, q: np.ndarray, mode: str, ref: np.ndarray | None) -> np.ndarray:
    """Euler angles ``(T, 3)`` in ``mode`` ``"principal"`` or ``"continuous"``."""
    if mode == "principal":
        return quat_to_euler(order, q)
    return _continuous_euler(order, q, ref)


def _continuous_euler(order: str, q: np.ndarray, ref: np.ndarray | None) -> np.ndarray:
    """Euler angles ``(T, 3)`` degrees of quaternions ``q (T, 4)``, continuous in time.

    Every rotation has two Tait-Bryan triples, ``(a, b, c)`` and ``(a + 180, 180 - b, c + 180)``
    (mod 360). Switching between them maps frame-to-frame distances onto themselves, so whether
    frame ``t`` flips relative to frame ``t - 1`` can be decided from the principal triples
    alone; the cumulative parity then picks the branch of every frame (vectorized). Frame 0
    takes the branch (and 360 degree shift) nearest ``ref``; later frames are unwrapped.
    """
    p = quat_to_euler(order, q)
    a = _wrap(p * np.array([1.0, -1.0, 1.0]) + np.array([180.0, 180.0, 180.0]))
    if len(p) > 1:
        d_same = np.abs(_wrap(p[1:] - p[:-1])).sum(axis=1)
        d_flip = np.abs(_wrap(a[1:] - p[:-1])).sum(axis=1)
        flip = np.concatenate([[False], d_flip < d_same - 1e-9])
    else:
        flip = np.zeros(1, bool)
    state = np.cumsum(flip) % 2 == 1
    if ref is not None:
        if np.abs(_wrap(a[0] - ref)).sum() < np.abs(_wrap(p[0] - ref)).sum() - 1e-9:
            state = ~state
    e = np.where(state[:, None], a, p)
    if ref is not None:
        e[0] = ref + _wrap(e[0] - ref)
    return np.unwrap(e, period=360.0, axis=0)


@dataclass(frozen=True)
class _Layout:
    order: list[int]  # skeleton joints in write (depth-first) order
    channels: dict[int, tuple[str, ...]]  # joint -> channels (End Sites absent)
    end_site: set[int]  # joints written as End Site blocks
    names: dict[int, str]
    up: str
    scale: float
    root_offset: np.ndarray  # file units and axes
    frame_time_text: str
    euler_ref: dict[int, np.ndarray]
    euler_mode: dict[int, str]


def _dfs(skel: Skeleton) -> list[int]:
    kids: list[list[int]] = [[] for _ in range(skel.num_joints)]
    for j in range(1, skel.num_joints):
        kids[int(skel.parents[j])].append(j)
    out, stack = [], [0]
    while stack:
        j = stack.pop()
        out.append(j)
        stack.extend(reversed(kids[j]))
    return out


def _bvh_meta_fits(m: Motion) -> bool:
    meta = m.meta
    if meta.get("format") != NAME:
        return False
    # meta may come from an npz file, i.e. from anyone: check every piece the layout uses, and fall
    # back to the default layout rather than fail (or write a file the reader would refuse).
    try:
        return (
            list(meta["joint_names"]) == list(m.skeleton.names)
            and len(meta["channels"]) == m.skeleton.num_joints
            and all(_valid_channels(c) for c in meta["channels"])
            and meta["up"] in ("y", "z")
            and bool(np.isfinite(float(meta["unit_scale"])))
            and float(meta["unit_scale"]) > 0
        )
    except (KeyError, TypeError, ValueError):
        return False


def _file_names(skel: Skeleton, keep_spaces: bool) -> dict[int, str]:
    """Joint names as the writer spells them: one line each, no ``{``/``}`` token, unique.

    ``keep_spaces``: keep inner spaces (the reader joins a multi-token name with spaces, so a name
    read from BVH comes back unchanged); else join tokens with ``_`` (most tools expect one token).
    """
    out: dict[int, str] = {}
    used: set[str] = set()
    for j, raw in enumerate(skel.names):
        toks = ["_" if t in ("{", "}") else t for t in raw.split()]
        name = (" " if keep_spaces else "_").join(toks) or f"joint{j}"
        base, k = name, 2
        while name in used:
            name, k = f"{base}_{k}", k + 1
        used.add(name)
        out[j] = name
    return out


def _valid_channels(chans: object) -> bool:
    """What the reader accepts: known names, none twice, 0 or 3 position and 0 or 3 rotation channels."""
    if not isinstance(chans, (list, tuple)) or not all(isinstance(c, str) for c in chans):
        return False
    low = [c.lower() for c in chans]
    npos, nrot = sum(c in _POS for c in low), sum(c in _ROT for c in low)
    return npos + nrot == len(low) == len(set(low)) and npos in (0, 3) and nrot in (0, 3)


def _vector3(v: object) -> np.ndarray | None:
    """``v`` as a finite ``(3,)`` float array, or None if it is not one."""
    try:
        a = np.asarray(v, dtype=float)
    except (TypeError, ValueError):
        return None
    return a if a.shape == (3,) and bool(np.all(np.isfinite(a))) else None


def _frame_time_text(m: Motion, meta_text: str | None) -> str:
    if isinstance(meta_text, str) and meta_text and len(meta_text.split()) == 1:
        try:
            ft = float(meta_text)
            if ft > 0 and abs(1.0 / ft - m.fps) <= 1e-4 * m.fps:
                return meta_text
        except (ValueError, ZeroDivisionError, OverflowError):
            pass
    return f"{1.0 / m.fps:.9g}"


def _layout(m: Motion) -> _Layout:
    skel = m.skeleton
    J = skel.num_joints
    has_kids = np.zeros(J, bool)
    has_kids[skel.parents[1:]] = True
    animated_t = np.zeros(J, bool)
    if m.translations is not None:
        animated_t[1:] = np.abs(m.translations[:, 1:] - skel.offsets[1:]).max(axis=(0, 2)) > 1e-9
    animated_t[0] = np.abs(m.root_pos - skel.offsets[0]).max() > 1e-9
    rotating = np.abs(np.abs(m.rotations[..., 0]) - 1.0).max(axis=0) > 1e-12
    if _bvh_meta_fits(m):
        meta = m.meta
        up, scale = str(meta["up"]), float(meta["unit_scale"])
        chans = {j: tuple(str(c) for c in meta["channels"][j]) for j in range(J)}
        end = {j for j in range(J) if skel.end_site[j] and not chans[j]}
        root_offset = _vector3(meta.get("root_offset"))
        if root_offset is None:
            root_offset = from_z_up(skel.offsets[0], up) / scale
        ft = meta.get("frame_time_text")
        refs = meta.get("euler_ref")
        refs = list(refs)[:J] if isinstance(refs, (list, tuple)) else []
        euler_ref = {j: v for j, v in enumerate(map(_vector3, refs)) if v is not None}
        modes = meta.get("euler_mode")
        modes = list(modes)[:J] if isinstance(modes, (list, tuple)) else []
        euler_mode = {j: md for j, md in enumerate(modes) if isinstance(md, str) and md in ("principal", "continuous")}
        names = _file_names(skel, keep_spaces=True)
    else:
        up, scale = "y", UNITS[DEFAULT_UNIT]
        end = {j for j in range(1, J) if skel.end_site[j]}
        chans = {j: (DEFAULT_ROOT_CHANNELS if j == 0 else () if j in end else DEFAULT_JOINT_CHANNELS) for j in range(J)}
        root_offset = np.zeros(3)
        ft = None
        euler_ref = {}
        euler_mode = {}
        names = _file_names(skel, keep_spaces=False)
    # A BVH End Site is a childless leaf with a fixed offset (its rotation moves nothing);
    # anything else must be a JOINT.
    for j in sorted(end):
        if has_kids[j] or animated_t[j]:
            end.discard(j)
            chans[j] = ()
    for j in range(J):
        if j in end:
            chans.pop(j, None)
            continue
        c = list(chans[j])
        low = [x.lower() for x in c]
        if animated_t[j] and not any(x in _POS for x in low):
            c = ["Xposition", "Yposition", "Zposition", *c]
        if rotating[j] and not any(x in _ROT for x in low):
            c = [*c, *DEFAULT_JOINT_CHANNELS]
        chans[j] = tuple(c)
    return _Layout(
        _dfs(skel), chans, end, names, up, scale, root_offset, _frame_time_text(m, ft), euler_ref, euler_mode
    )


def _trim_zeros(text: str) -> str:
    """Drop trailing fractional zeros of ``%.6f`` numbers that are each followed by a space.

    Every number has exactly 6 decimals, so a run of 6 zeros before a space is a whole
    fraction; after those are gone the longest run is 5, and so on: removing runs of length
    6, 5, ..., 1 in turn only ever eats fractional zeros (str.replace: ~10x faster than a regex).
    """
    for k in range(6, 0, -1):
        text = text.replace("0" * k + " ", " ")
    return text.replace(". ", " ")


def _fmt_table(values: np.ndarray) -> str:
    """Rows of numbers with 6 decimals, trailing zeros trimmed."""
    T, C = values.shape
    if C == 0:
        return "\n" * T
    v = np.round(values, 6) + 0.0
    v[v == 0] = 0.0  # no "-0" from tiny negatives
    row = "%.6f " * C + "\n"
    out = []
    step = max(1, 200_000 // C)  # bounded format strings
    for s in range(0, T, step):
        chunk = v[s : s + step]
        out.append(_trim_zeros((row * len(chunk)) % tuple(chunk.ravel().tolist())).replace(" \n", "\n"))
    return "".join(out)


def _fmt_vec(v: np.ndarray) -> str:
    return _fmt_table(np.asarray(v, float).reshape(1, -1)).strip()


def encode(m: Motion) -> str:
    """BVH text of one Motion (see the module docstring for the layout rules)."""
    if m.rotations is None:
        raise UsageError(
            "cannot write a position-only motion as BVH: BVH stores joint rotations; "
            "solve for rotations first (e.g. retarget / simulate) or write npz or hml-joints"
        )
    L = _layout(m)
    skel = m.skeleton
    s, up = L.scale, L.up
    T = m.num_frames
    q_file = m.rotations if up == "z" else _y_up_to_z_up_quat(m.rotations, inverse=True)
    off_file = from_z_up(skel.offsets, up) / s
    off_file[0] = L.root_offset
    root_file = from_z_up(m.root_pos, up) / s
    trans_file = None if m.translations is None else from_z_up(m.translations, up) / s

    # Hierarchy text.
    lines = ["HIERARCHY"]
    depth: dict[int, int] = {}
    open_blocks: list[int] = []
    for j in L.order:
        p = int(skel.parents[j])
        while open_blocks and open_blocks[-1] != p:
            k = open_blocks.pop()
            lines.append("\t" * depth[k] + "}")
        d = 0 if p < 0 else depth[p] + 1
        depth[j] = d
        ind = "\t" * d
        if j in L.end_site:
            lines += [ind + "End Site", ind + "{", ind + f"\tOFFSET {_fmt_vec(off_file[j])}"]
        else:
            lines += [ind + ("ROOT " if p < 0 else "JOINT ") + L.names[j], ind + "{"]
            lines.append(ind + f"\tOFFSET {_fmt_vec(off_file[j])}")
            ch = L.channels[j]
            lines.append(ind + f"\tCHANNELS {len(ch)}" + "".join(" " + c for c in ch))
        open_blocks.append(j)
    while open_blocks:
        k = open_blocks.pop()
        lines.append("\t" * depth[k] + "}")

    # Channel values, columns in write order.
    cols: list[np.ndarray] = []
    euler_cache: dict[int, np.ndarray] = {}
    for j in L.order:
        if j in L.end_site:
            continue
        ch = L.channels[j]
        order = _rot_order(ch)
        if order:
            euler_cache[j] = _euler(order, q_file[:, j], L.euler_mode.get(j, "continuous"), L.euler_ref.get(j))
        k_rot = 0
        for c in ch:
            lc = c.lower()
            if lc in _POS:
                axis = _POS[lc]
                if j == 0:
                    cols.append(root_file[:, axis] - L.root_offset[axis])
                elif trans_file is not None:
                    cols.append(trans_file[:, j, axis])
                else:
                    cols.append(np.full(T, off_file[j, axis]))
            else:
                cols.append(euler_cache[j][:, k_rot])
                k_rot += 1
    values = np.stack(cols, axis=1) if cols else np.zeros((T, 0))
    if not np.all(np.isfinite(values)):
        raise UsageError("cannot write BVH: the motion holds non-finite root positions, rotations or translations")
    head = "\n".join(lines) + f"\nMOTION\nFrames: {T}\nFrame Time: {L.frame_time_text}\n"
    return head + _fmt_table(values)


def dump(motions: Sequence[Motion], path: Path, options: WriteOptions) -> dict[Path, bytes]:
    """Encode each motion as a BVH file (no disk I/O). Several motions -> ``<stem>_NN.bvh``."""
    motions = list(motions)
    if not motions:
        raise UsageError("nothing to write: no motions")
    p = Path(path)
    if len(motions) == 1:
        return {p: encode(motions[0]).encode("utf-8")}
    suffix = p.suffix or ".bvh"
    return {p.with_name(f"{p.stem}_{i:02d}{suffix}"): encode(m).encode("utf-8") for i, m in enumerate(motions)}
