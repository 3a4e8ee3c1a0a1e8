"""The result records `LineDetector.detect` fills in place (one object each, reused every call)."""
from __future__ import annotations

import math

import numpy as np

NAN = math.nan


class ProfileResult:
    """The largest blob of one colour profile in the last frame (full-frame pixels, origin top-left)."""

    __slots__ = ("name", "found", "cx", "cy", "area_px")

    def __init__(self, name: str) -> None:
        self.name = name
        self.found = False
        self.cx = NAN
        self.cy = NAN
        self.area_px = 0.0

    def clear(self) -> None:
        """Mark as not found."""
        self.found = False
        self.cx = NAN
        self.cy = NAN
        self.area_px = 0.0

    def __repr__(self) -> str:
        return (f"ProfileResult({self.name!r}, found={self.found}, cx={self.cx:.2f}, "
                f"cy={self.cy:.2f}, area_px={self.area_px:.0f})")


class Detection:
    """The tracked line in the last frame. `LineDetector.detect` returns this SAME object every call.

    found      a blob of the tracked colour at least `min_area_px` large was seen
    cx, cy     its centroid, full-frame pixels, origin top-left (NaN when not found)
    area_px    its area in full-frame pixels (0 when not found)
    angle_deg  angle from the reference vector (bottom-centre, pointing up) to the centroid; + = right
    steering   angle_deg through the paper's transform range onto the steering limits (NaN if not found)
    color      name of the tracked profile
    bands      float32 (N, 2): (x, y) centroid of the blob's pixels in N ROI bands, bottom band first;
               NaN where the blob has no pixel in that band
    profiles   name → ProfileResult for every profile in `[vision] detect` (the tracked one included)
    """

    __slots__ = ("found", "cx", "cy", "area_px", "angle_deg", "steering", "color", "bands",
                 "profiles")

    def __init__(self, color: str, names: tuple[str, ...], n_bands: int) -> None:
        self.color = color
        self.bands = np.full((n_bands, 2), np.nan, np.float32)
        self.profiles = {name: ProfileResult(name) for name in names}
        self.found = False
        self.cx = NAN
        self.cy = NAN
        self.area_px = 0.0
        self.angle_deg = NAN
        self.steering = NAN

    def as_dict(self) -> dict:
        """A JSON-ready summary (NaN → None); allocates, so not for the control tick."""
        def num(v: float) -> float | None:
            return None if v != v else round(float(v), 3)
        return {"found": bool(self.found), "cx": num(self.cx), "cy": num(self.cy),
                "angle_deg": num(self.angle_deg), "steering": num(self.steering),
                "area_px": num(self.area_px), "color": self.color}

    def __repr__(self) -> str:
        return (f"Detection(found={self.found}, color={self.color!r}, cx={self.cx:.2f}, "
                f"cy={self.cy:.2f}, area_px={self.area_px:.0f}, angle_deg={self.angle_deg:.2f}, "
                f"steering={self.steering:.2f})")
