"""`regions`: the paper's three-region alternative — left / centre / right of the image, fixed angles.

The frame is split into a centre column (`[control] regions_centre_frac` of the width) and the two
sides. The line's centroid in the left region steers a fixed `regions_angle_deg` left, in the right
region the same angle right, in the centre straight ahead; constant speed. The paper notes why this
is weak: a fixed angle over- or under-steers most curves. Kept as a baseline.
"""
from __future__ import annotations

import math

from firmware.controllers import Controller


class RegionsController(Controller):
    __slots__ = ("_left_edge", "_right_edge", "_kappa", "_speed", "region")
    name = "regions"

    def __init__(self, cfg) -> None:
        super().__init__(cfg)
        w = float(cfg.camera.width)
        half = 0.5 * cfg.control.regions_centre_frac * w
        self._left_edge, self._right_edge = 0.5 * w - half, 0.5 * w + half
        # Bicycle model: a wheel angle delta drives a path of curvature tan(delta) / wheel base.
        self._kappa = math.tan(math.radians(cfg.control.regions_angle_deg)) / cfg.drive.wheel_base_m
        self._speed = cfg.loop.speed_m_s
        self.region = 0             # -1 left, 0 centre, +1 right

    def reset(self) -> None:
        super().reset()
        self.region = 0

    def update(self, det, frame_bgr, t_ns: int) -> None:
        if not det.found:
            return
        cx = det.cx
        if cx < self._left_edge:
            self.region, self.curvature_1pm = -1, self._kappa       # line on the left: turn left
        elif cx > self._right_edge:
            self.region, self.curvature_1pm = 1, -self._kappa
        else:
            self.region, self.curvature_1pm = 0, 0.0
        self.speed_m_s = self._speed


CONTROLLER = RegionsController
