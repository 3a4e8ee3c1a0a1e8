"""HSV threshold bounds of a colour profile, shared by both pipelines."""
from __future__ import annotations

from firmware.config import ColorProfile

Bounds = tuple[tuple[int, int, int], tuple[int, int, int]]


def hsv_ranges(profile: ColorProfile) -> tuple[Bounds, ...]:
    """The inclusive (lower, upper) HSV bounds for cv2.inRange: two when the hue wraps round 0 (red)."""
    (h0, h1), (s0, s1), (v0, v1) = profile.h, profile.s, profile.v
    if profile.wraps:
        return ((h0, s0, v0), (179, s1, v1)), ((0, s0, v0), (h1, s1, v1))
    return (((h0, s0, v0), (h1, s1, v1)),)
