"""Colours shared by the 3D renders and the matplotlib plots, so a colour means the same thing everywhere."""

from __future__ import annotations

__all__ = ["BEFORE", "AFTER", "CONTACT", "PENETRATION", "FLOOR", "GRID", "BACKGROUND", "hex_color", "LABELS"]

#: RGB 0-255. Orange-red and blue are far apart in hue (about 20 vs 215 degrees) and stay apart for
#: the common colour-vision deficiencies; green marks contact, magenta marks parts below the floor.
BEFORE = (230, 85, 13)
AFTER = (31, 99, 214)
CONTACT = (44, 160, 44)
PENETRATION = (220, 20, 200)
FLOOR = (214, 214, 214)
GRID = (150, 150, 150)
BACKGROUND = (255, 255, 255)

LABELS = {"before": "before (input)", "after": "after (projected)"}


def hex_color(rgb: tuple[int, int, int]) -> str:
    return "#{:02x}{:02x}{:02x}".format(*rgb)
