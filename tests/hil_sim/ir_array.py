"""The `ir` baseline: a 5-sensor IR reflectance array under the chassis with a PID, as the paper's
sensor-based follower. It has no camera, so it runs inside the simulator: every 5 ms it reads the
sensors from the world and produces a speed and a curvature like any controller.

Each sensor sees a round spot of the floor (radius SPOT_M); its reading is the fraction of the spot
covered by tape (0 floor .. 1 tape) plus a little noise. The line's lateral position is the reading-
weighted mean of the sensor positions; a PID on it gives the curvature. When no sensor sees tape the
follower turns hard towards the side it last saw the line for `[loop] line_lost_timeout_s`, then stops.
"""
from __future__ import annotations

import math

import numpy as np

from firmware.config import Config

N_SENSORS = 5
SPACING_M = 0.018              # between sensor centres: the array spans 72 mm over a 50 mm tape
FORWARD_M = 0.07               # array ahead of the reference point (axle centre)
SPOT_M = 0.006                 # radius of one sensor's field of view on the floor
NOISE = 0.03                   # reading noise (fraction of full scale)
THRESHOLD = 0.15               # a reading above this counts as "sees tape"
KP = 200.0                     # curvature (1/m) per metre of line offset (tuned: docs/hil.md)
KD = 5.0                       # curvature per (m/s) of offset change
KI = 0.0
SEARCH_CURVATURE = 6.0         # 1/m while searching for a lost line


class IrFollower:
    """Sensor-array line follower; `sense(world)` updates `speed_m_s` / `curvature_1pm`."""

    def __init__(self, cfg: Config, seed: int = 11) -> None:
        self.cfg = cfg
        self.offsets = (np.arange(N_SENSORS) - (N_SENSORS - 1) / 2) * SPACING_M   # + = left
        self.readings = np.zeros(N_SENSORS)
        self.rng = np.random.default_rng(seed)
        self.speed_m_s = 0.0
        self.curvature_1pm = 0.0
        self.found = True
        self._prev = 0.0
        self._integ = 0.0
        self._t_last = -1.0
        self._lost_since = -1.0
        self._last_side = 0.0

    def reset(self) -> None:
        self.speed_m_s = self.curvature_1pm = 0.0
        self._prev = self._integ = 0.0
        self._t_last = self._lost_since = -1.0

    def read(self, world) -> np.ndarray:
        """The five readings for the vehicle's current pose."""
        v, c = world.vehicle, world.course
        tr = world.recorder.tracker
        ch, sh = math.cos(v.heading), math.sin(v.heading)
        lo = max(0, tr.i - 200)
        hi = min(len(c.s), tr.i + 400)
        pts = c.xy[lo:hi]
        half = c.line_width_m / 2.0
        for k, off in enumerate(self.offsets):
            sx = v.x + ch * FORWARD_M - sh * off
            sy = v.y + sh * FORWARD_M + ch * off
            d2 = (pts[:, 0] - sx) ** 2 + (pts[:, 1] - sy) ** 2
            j = int(np.argmin(d2))
            covered = 0.0
            if world.tape_on[lo + j]:
                d = math.sqrt(float(d2[j]))
                covered = min(1.0, max(0.0, (half + SPOT_M - d) / (2 * SPOT_M)))
            self.readings[k] = covered + NOISE * self.rng.standard_normal()
        return self.readings

    def sense(self, world) -> None:
        t = world.t_s
        r = self.read(world)
        on = r > THRESHOLD
        cruise = self.cfg.loop.speed_m_s
        if on.any():
            w = np.clip(r, 0.0, 1.0)
            pos = float((w * self.offsets).sum() / w.sum())        # + = line to the left
            self._last_side = math.copysign(1.0, pos) if abs(pos) > 0.005 else self._last_side
            dt = t - self._t_last if self._t_last >= 0 else 0.0
            d = (pos - self._prev) / dt if dt > 0 else 0.0
            self._integ += pos * dt
            self._prev, self._t_last = pos, t
            self._lost_since = -1.0
            self.curvature_1pm = KP * pos + KD * d + KI * self._integ
            self.speed_m_s = cruise
            self.found = True
            return
        self.found = False
        if self._lost_since < 0:
            self._lost_since = t
        if t - self._lost_since < self.cfg.loop.line_lost_timeout_s:
            self.curvature_1pm = SEARCH_CURVATURE * self._last_side
            self.speed_m_s = cruise * self.cfg.loop.line_lost_speed_factor
        else:
            self.curvature_1pm = 0.0
            self.speed_m_s = 0.0
