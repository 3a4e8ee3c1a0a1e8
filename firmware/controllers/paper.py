"""`paper`: the AINS paper's steering law, literally.

The line angle (reference vector bottom-centre → up, to the centroid; + = right) is mapped by the
transform range [a, b] → [c, d] (`[steering] input_range_deg` → `output_range_deg`) onto a steering
angle δ; the path curvature of a bicycle model with wheel base L is κ = tan(δ) / L, negated because
δ > 0 steers right and our curvature is positive to the left. Speed is constant, `[loop] speed_m_s`.
"""
from __future__ import annotations

import math

from firmware.controllers import Controller
from firmware.steering_map import transform_range


class PaperController(Controller):
    __slots__ = ("steer_deg", "_a", "_b", "_c", "_d", "_inv_wb", "_speed")
    name = "paper"

    def __init__(self, cfg) -> None:
        super().__init__(cfg)
        self._a, self._b = cfg.steering.input_range_deg
        self._c, self._d = cfg.steering.output_range_deg
        self._inv_wb = 1.0 / cfg.drive.wheel_base_m
        self._speed = cfg.loop.speed_m_s
        self.steer_deg = 0.0

    def reset(self) -> None:
        super().reset()
        self.steer_deg = 0.0

    def update(self, det, frame_bgr, t_ns: int) -> None:
        if not det.found:
            return                      # hold: the state machine decides what line-lost means
        steer = transform_range(det.angle_deg, self._a, self._b, self._c, self._d)
        self.steer_deg = steer
        self.curvature_1pm = -math.tan(math.radians(steer)) * self._inv_wb
        self.speed_m_s = self._speed


CONTROLLER = PaperController
