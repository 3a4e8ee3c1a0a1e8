"""`ains`: our default steering law — the detected line on the floor, pure pursuit, curve speed.

1. Ground projection: the centroid of the tape in each horizontal band of the image (the detection's
   `bands`, bottom first) is projected through the camera model onto the floor, giving points of the
   line in the vehicle frame (metres, x forward, y left) instead of an angle in pixels.
2. Latency compensation: by the time a command acts, the vehicle has moved on for `latency_s`
   (exposure, capture, processing, link, motor). The points are moved into the frame of the pose
   predicted from the commands already sent, so the law steers from where the vehicle will be.
3. Pure pursuit: the goal is the point of the line at the lookahead distance (growing with speed);
   the curvature of the arc through it, tangent to the heading, is 2 y / d^2. On a circle of any
   radius this has no steady-state offset, unlike an angle-to-steering map. A lookahead nearer than
   the camera sees is reached by extrapolating the curvature towards the near points.
4. Curve speed: the sharpest arc towards any of the line's points (the farthest preview the curve
   coming) caps the speed at sqrt(lat_acc / curvature), below the tyres' grip; the cap is released
   slowly (`speed_rise_m_s2`) so the vehicle does not surge between bends.
"""
from __future__ import annotations

import math

import numpy as np

from firmware.camera_model import PIXEL_CENTRE, CameraModel
from firmware.controllers import Controller

MIN_CURVATURE = 1e-3            # 1/m: below this the curve speed cap is "no cap"
FIT_RANGE_M = 0.40              # line points this near are used to extrapolate to a short lookahead


class AinsController(Controller):
    __slots__ = ("model", "_pts", "_cruise", "_l0", "_lv", "_lq", "_lat", "_lat_s", "_rise", "_vcap", "_t_last",
                 "goal_x", "goal_y", "path_curvature")
    name = "ains"

    def __init__(self, cfg) -> None:
        super().__init__(cfg)
        c = cfg.control
        self.model = CameraModel(cfg.camera)
        self._pts = np.full((cfg.vision.bands, 2), np.nan)
        self._cruise = cfg.loop.speed_m_s
        self._l0, self._lv, self._lq = c.lookahead_m, c.lookahead_per_m_s, c.lookahead_per_m2_s2
        self._lat, self._lat_s, self._rise = c.lat_acc_m_s2, c.latency_s, c.speed_rise_m_s2
        self._vcap = self._cruise
        self._t_last = -1
        self.goal_x = self.goal_y = math.nan
        self.path_curvature = 0.0

    def reset(self) -> None:
        super().reset()
        self._vcap = self._cruise
        self._t_last = -1
        self.path_curvature = 0.0

    def update(self, det, frame_bgr, t_ns: int) -> None:
        if not det.found:
            return
        pts = self._pts
        n = self.model.pixels_to_ground_into(det.bands, pts)
        if n == 0:
            x, y = self.model.pixel_to_ground(det.cx + PIXEL_CENTRE, det.cy + PIXEL_CENTRE)
            if x != x:
                return
            pts[0, 0], pts[0, 1] = x, y
            for i in range(1, pts.shape[0]):
                pts[i, 0] = math.nan
        # Predicted motion over the latency under the commands already given (an arc).
        v_now = self.speed_m_s
        k_now = self.curvature_1pm
        dist = v_now * self._lat_s
        dth = k_now * dist
        if abs(dth) < 1e-6:
            px, py = dist, 0.0
        else:
            px, py = math.sin(dth) / k_now, (1.0 - math.cos(dth)) / k_now
        cth, sth = math.cos(dth), math.sin(dth)
        look = self._l0 + (self._lv + self._lq * v_now) * v_now
        prev_x = prev_y = prev_r = math.nan
        gx = gy = math.nan
        far_r = -1.0
        far_x = far_y = math.nan
        k_max = 0.0
        near_r = math.inf
        # Least-squares sums for kappa_i = alpha + beta r_i over the near points (extrapolation).
        n_k = sr = sr2 = sk = srk = 0.0
        for i in range(pts.shape[0]):
            x = pts[i, 0]
            if x != x:
                continue
            dx, dy = x - px, pts[i, 1] - py
            x = cth * dx + sth * dy           # into the predicted vehicle frame
            y = -sth * dx + cth * dy
            r = math.hypot(x, y)
            if r < 0.02:
                continue
            if r < near_r:
                near_r = r
            k_i = 2.0 * y / (r * r)
            if r <= FIT_RANGE_M:
                n_k += 1.0
                sr += r
                sr2 += r * r
                sk += k_i
                srk += r * k_i
            if abs(k_i) > k_max:
                k_max = abs(k_i)
            if gx != gx and r >= look:
                if prev_r == prev_r and prev_r < look:
                    f = (look - prev_r) / (r - prev_r)
                    gx, gy = prev_x + f * (x - prev_x), prev_y + f * (y - prev_y)
                else:
                    gx, gy = x, y
            if r > far_r:
                far_r, far_x, far_y = r, x, y
            prev_x, prev_y, prev_r = x, y, r
        if far_r < 0.0:
            return
        kappa = math.nan
        if look < near_r and n_k >= 2.0:
            # The lookahead is nearer than the camera sees: take pure pursuit's curvature towards
            # each near point as a straight line in the distance, at the lookahead (exact on an arc,
            # where they are all the same; a fitted parabola would bend away from the arc).
            den = n_k * sr2 - sr * sr
            if abs(den) > 1e-12:
                beta = (n_k * srk - sr * sk) / den
                kappa = (sk - beta * sr) / n_k + beta * look
                gy = 0.5 * kappa * look * look
                gx = math.sqrt(max(look * look - gy * gy, 0.0))
        if gx != gx:                          # the line ends before the lookahead: aim at its far end
            gx, gy = far_x, far_y
        if kappa != kappa:
            kappa = 2.0 * gy / (gx * gx + gy * gy)
        self.goal_x, self.goal_y = gx, gy
        self.path_curvature = k_max
        # Curve speed cap: drop at once, release at speed_rise_m_s2.
        k_cap = k_max if k_max > abs(kappa) else abs(kappa)
        cap = self._cruise if k_cap < MIN_CURVATURE else math.sqrt(self._lat / k_cap)
        if cap > self._cruise:
            cap = self._cruise
        if self._t_last >= 0 and cap > self._vcap:
            dt = (t_ns - self._t_last) * 1e-9
            rise = self._vcap + self._rise * (dt if dt > 0.0 else 0.0)
            cap = rise if rise < cap else cap
        self._t_last = t_ns
        self._vcap = cap
        self.curvature_1pm = kappa
        self.speed_m_s = cap


CONTROLLER = AinsController
