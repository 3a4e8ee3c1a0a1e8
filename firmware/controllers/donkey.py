"""`donkey`: the Donkeycar line follower — HSV on one horizontal band, the strongest column, PID.

Only the rows `[control] donkey_band` (fractions of the frame height) are thresholded in HSV with
the tracked colour profile; the column with the most line pixels is the line's position. Its offset
from the image centre (-1 left edge .. +1 right edge) drives a PID on path curvature; constant speed.
It looks at pixels itself (it ignores the detection apart from its `found` flag staying true here
only when its own band sees the line).
"""
from __future__ import annotations

import cv2
import numpy as np

from firmware.controllers import Controller
from firmware.vision.colors import hsv_ranges

MIN_COLUMN_PX = 3               # a column needs this many line pixels in the band to count
TIE_FRACTION = 0.95             # columns this close to the strongest count as equally strong


class DonkeyController(Controller):
    __slots__ = ("_r0", "_r1", "_ranges", "_hsv", "_mask", "_mask2", "_cols", "_ties", "_index", "_half", "_kp", "_ki",
                 "_kd", "_speed", "_integ", "_prev_err", "_t_last", "seen", "error")
    name = "donkey"
    uses_frame = True

    def __init__(self, cfg) -> None:
        super().__init__(cfg)
        h, w = cfg.camera.height, cfg.camera.width
        lo, hi = cfg.control.donkey_band
        self._r0 = int(lo * h)
        self._r1 = max(self._r0 + 1, int(hi * h))
        rows = self._r1 - self._r0
        self._ranges = tuple((np.array(a, np.uint8), np.array(b, np.uint8))
                             for a, b in hsv_ranges(cfg.vision.colors[cfg.vision.track]))
        self._hsv = np.zeros((rows, w, 3), np.uint8)
        self._mask = np.zeros((rows, w), np.uint8)
        self._mask2 = np.zeros((rows, w), np.uint8)
        self._cols = np.zeros((1, w), np.float32)
        self._ties = np.zeros((1, w), np.float32)
        self._index = np.arange(w, dtype=np.float32)
        self._half = 0.5 * w
        c = cfg.control
        self._kp, self._ki, self._kd = c.donkey_kp, c.donkey_ki, c.donkey_kd
        self._speed = cfg.loop.speed_m_s
        self._integ = 0.0
        self._prev_err = 0.0
        self._t_last = -1
        self.seen = False
        self.error = 0.0

    def reset(self) -> None:
        super().reset()
        self._integ = 0.0
        self._prev_err = 0.0
        self._t_last = -1

    def update(self, det, frame_bgr, t_ns: int) -> None:
        band = frame_bgr[self._r0:self._r1]
        cv2.cvtColor(band, cv2.COLOR_BGR2HSV, dst=self._hsv)
        lo, hi = self._ranges[0]
        cv2.inRange(self._hsv, lo, hi, dst=self._mask)
        if len(self._ranges) > 1:
            lo, hi = self._ranges[1]
            cv2.inRange(self._hsv, lo, hi, dst=self._mask2)
            cv2.bitwise_or(self._mask, self._mask2, dst=self._mask)
        cv2.reduce(self._mask, 0, cv2.REDUCE_SUM, dst=self._cols, dtype=cv2.CV_32F)
        _, top, _, _ = cv2.minMaxLoc(self._cols)
        self.seen = top >= 255.0 * MIN_COLUMN_PX
        if not self.seen:
            return
        # A tape wider than one column fills many columns equally: take the middle of the strongest
        # ones (argmax alone would pick the tape's left edge, a constant half-tape-width bias).
        cv2.threshold(self._cols, TIE_FRACTION * top, 1.0, cv2.THRESH_BINARY, dst=self._ties)
        col = float(np.dot(self._ties[0], self._index)) / float(self._ties.sum())
        err = (col - self._half) / self._half          # + = line to the right
        dt = (t_ns - self._t_last) * 1e-9 if self._t_last >= 0 else 0.0
        self._t_last = t_ns
        deriv = (err - self._prev_err) / dt if dt > 0.0 else 0.0
        self._integ += err * dt
        self._prev_err = err
        self.error = err
        # Line to the right (err > 0) needs a right turn: negative curvature.
        self.curvature_1pm = -(self._kp * err + self._ki * self._integ + self._kd * deriv)
        self.speed_m_s = self._speed


CONTROLLER = DonkeyController
