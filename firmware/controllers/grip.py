"""`grip`: drive at the grip limit — plan the speed over the path the camera sees, brake before curves.

Steering is `ains`'s (its `[control]` keys): the band centroids projected onto the floor through the
camera model, moved into the frame of the pose predicted `latency_s` ahead, pure pursuit at a
speed-dependent lookahead L. Pure pursuit is feed-forward plus feedback: on a path of offset e,
heading psi and curvature kappa, 2 y(L) / L^2 = kappa + 2 psi / L + 2 e / L^2.

What `grip` adds is the speed (`[control] grip_*`):
1. The path ahead: a least-squares fit y = e + psi x + kappa r^2 / 2 over the line's points (x forward,
   y left, r their distance; exact on an arc through the vehicle at any angle, linear in the unknowns)
   gives the curvature of the whole view; three-point (Menger) curvatures of the nearest and of the
   farthest points say where a curve ends and where one starts.
2. The plan: the forward-backward bound over the visible path (`speed_plan.SpeedPlan`) at `grip_frac`
   of the tyres' grip `grip_m_s2` (a property of the vehicle on its floor, set in config) and
   `grip_decel_frac` of `[drive] decel_m_s2`. Beyond the farthest point seen, the plan assumes the
   tightest curve the track may have (`grip_unseen_radius_m`) starts at once, so the vehicle can always
   brake for a curve that comes into view: this, not the MCU's clamp, sets the speed on straights
   when the view is short (docs/controllers.md has the figures).
   A curve coming into view is first seen by far points that straddle its start (too low a
   curvature, starting too far): its start is remembered and moved nearer by the travel; on the
   first frame it is taken as the tightest curve, then its curvature is extrapolated while it rises.
3. The command: the plan's speed where it takes effect, `grip_delay_s` of travel after the exposure
   (capture latency, processing, the wheels' lag), at the speed a model
   of the MCU's ramp gives.
"""
from __future__ import annotations

import math

from firmware.controllers.ains import AinsController
from firmware.controllers.speed_plan import SpeedPlan

CURVE_SPAN_M = 0.20             # the near / far three-point curvatures use points this far apart at most
MIN_SPAN_M = 0.08               # ... and at least this (closer points give too noisy a curvature)
CURVE_ONSET_1PM = 0.3           # a far curvature above this is a curve coming into view (noise: ~0.1)


def menger(xs, ys, i: int, j: int, k: int) -> float:
    """Signed curvature (1/m, + = left) of the circle through points i, j, k."""
    ax, ay = xs[j] - xs[i], ys[j] - ys[i]
    bx, by = xs[k] - xs[j], ys[k] - ys[j]
    cx, cy = xs[k] - xs[i], ys[k] - ys[i]
    den = math.sqrt((ax * ax + ay * ay) * (bx * bx + by * by) * (cx * cx + cy * cy))
    return 2.0 * (ax * by - ay * bx) / den if den > 1e-12 else 0.0


def fit_curvature(xs, ys, rs, m: int) -> float:
    """The curvature kappa of y = e + psi x + kappa r^2 / 2 fitted to m >= 3 points (least squares)."""
    s1 = sx = sq = sxx = sxq = sqq = sy = sxy = sqy = 0.0
    for i in range(m):
        x, y = xs[i], ys[i]
        q = 0.5 * rs[i] * rs[i]
        s1 += 1.0
        sx += x
        sq += q
        sxx += x * x
        sxq += x * q
        sqq += q * q
        sy += y
        sxy += x * y
        sqy += q * y
    # Cramer's rule on the normal equations [[s1 sx sq] [sx sxx sxq] [sq sxq sqq]] (e psi kappa) = (sy sxy sqy)
    det = s1 * (sxx * sqq - sxq * sxq) - sx * (sx * sqq - sxq * sq) + sq * (sx * sxq - sxx * sq)
    if abs(det) < 1e-18:
        return 0.0
    return (s1 * (sxx * sqy - sxy * sxq) - sx * (sx * sqy - sxy * sq) + sy * (sx * sxq - sxx * sq)) / det


class GripController(AinsController):
    __slots__ = ("plan", "_xs", "_ys", "_rs", "_top", "_lat", "_unseen", "_decel", "_acc", "_dec",
                 "_delay_s", "_fwd", "_v_est", "_t_prev", "_k_max", "_k_prev", "_c_s", "_c_k",
                 "fit_curvature", "near_curvature", "far_curvature", "view_m")
    name = "grip"

    def __init__(self, cfg) -> None:
        super().__init__(cfg)
        c, d = cfg.control, cfg.drive
        n = cfg.vision.bands
        # Plain lists: a handful of scalars, read and written one at a time (numpy's per-element
        # access would cost more than the arithmetic).
        self._xs, self._ys, self._rs = [0.0] * n, [0.0] * n, [0.0] * n
        self._top = min(cfg.loop.speed_m_s, d.max_speed_m_s)
        self.plan = SpeedPlan(self._top)
        self._lat = c.grip_frac * c.grip_m_s2
        self._unseen = math.sqrt(self._lat * c.grip_unseen_radius_m)
        self._k_max = 1.0 / c.grip_unseen_radius_m
        self._k_prev = self._c_k = 0.0
        self._c_s = -1.0
        self._decel = c.grip_decel_frac * d.decel_m_s2
        self._acc, self._dec = d.accel_m_s2, d.decel_m_s2
        self._delay_s = c.grip_delay_s
        self._fwd = c.grip_accel_frac * d.accel_m_s2 / cfg.camera.fps     # m/s per frame
        self._v_est = 0.0
        self._t_prev = -1
        self.fit_curvature = self.near_curvature = self.far_curvature = self.view_m = 0.0

    def reset(self) -> None:
        super().reset()
        self._v_est = 0.0
        self._t_prev = -1
        self._k_prev = self._c_k = 0.0
        self._c_s = -1.0
        self.fit_curvature = self.near_curvature = self.far_curvature = self.view_m = 0.0

    def _track_speed(self, t_ns: int) -> float:
        """The vehicle's speed now from the commands: the MCU ramps towards each at accel / decel."""
        if self._t_prev >= 0 and t_ns > self._t_prev:
            dt = (t_ns - self._t_prev) * 1e-9
            v, tgt = self._v_est, self.speed_m_s
            self._v_est = min(tgt, v + self._acc * dt) if tgt > v else max(tgt, v - self._dec * dt)
            if self._c_s >= 0.0:
                self._c_s -= v * dt                 # the remembered curve start comes nearer
        self._t_prev = t_ns
        return self._v_est

    def _points(self) -> int:
        """The line's floor points (exposure frame), nearest first, into _xs/_ys/_rs; their count."""
        pts, xs, ys, rs = self._pts, self._xs, self._ys, self._rs
        m = 0
        for i in range(pts.shape[0]):
            x, y = float(pts[i, 0]), float(pts[i, 1])
            if x != x:
                continue
            r = math.hypot(x, y)
            if m and r <= rs[m - 1]:           # not beyond the last point: a fold of the blob
                continue
            xs[m], ys[m], rs[m] = x, y, r
            m += 1
        return m

    def _span_curvature(self, m: int, far: bool) -> tuple[float, float]:
        """(curvature, distance where it starts) of the nearest or the farthest points spanning up to
        CURVE_SPAN_M; (0, -1) when they span less than MIN_SPAN_M."""
        rs = self._rs
        i, k = 0, m - 1
        while rs[k] - rs[i] > CURVE_SPAN_M:
            if far:
                i += 1
            else:
                k -= 1
        if k - i < 2 or rs[k] - rs[i] < MIN_SPAN_M:
            return 0.0, -1.0
        mid = 0.5 * (rs[i] + rs[k])
        j = i + 1
        for c in range(i + 2, k):
            if abs(rs[c] - mid) < abs(rs[j] - mid):
                j = c
        return menger(self._xs, self._ys, i, j, k), rs[i]

    def _coming_curve(self, k_far: float, s_far: float) -> None:
        """Remember where a curve coming into view starts and how tight it may be. While it comes in,
        its start lies inside the far span, whose three points see part straight and part arc (less
        than the arc's curvature), and the span's start stays at the same distance while the curve's
        comes nearer; so hold the nearest start seen, moved by the travel. On the frame it appears it
        may be any curve up to the tightest (the unseen bound, now inside the view); after that, while
        its curvature still rises from frame to frame, assume it rises once more (at most the tightest)."""
        k, prev = abs(k_far), self._k_prev
        self._k_prev = k
        if self._c_s < 0.0 and k < CURVE_ONSET_1PM:
            return
        if self._c_s < 0.0:
            k = self._k_max
        elif k > prev:
            k += k - prev
        self._c_k = k if k < self._k_max else self._k_max
        if self._c_s < 0.0 or s_far < self._c_s:
            self._c_s = s_far

    def update(self, det, frame_bgr, t_ns: int) -> None:
        if not det.found:
            return
        v = self._track_speed(t_ns)
        # ains predicts the pose and sizes its lookahead from `speed_m_s`; give it the speed the
        # wheels have, not the plan's command (which may be far above it while accelerating).
        self.speed_m_s = v
        super().update(det, frame_bgr, t_ns)           # steering (and ains's own speed, replaced here)
        m = self._points()
        if m == 0:
            return
        rs = self._rs
        kappa = fit_curvature(self._xs, self._ys, rs, m) if m >= 3 else self.curvature_1pm
        k_near, s_near = self._span_curvature(m, far=False) if m >= 3 else (kappa, 0.0)
        k_far, s_far = self._span_curvature(m, far=True) if m >= 3 else (0.0, -1.0)
        self.fit_curvature, self.near_curvature, self.far_curvature = kappa, k_near, k_far
        self.view_m = rs[m - 1]
        plan, lat = self.plan, self._lat
        plan.clear()
        # Here and now: the curve under the vehicle, or the steering's own curvature when it asks more
        # (catching up after a late turn-in): the lateral acceleration is what the wheels are told.
        k_here = abs(k_near if s_near >= 0.0 else kappa)
        k_steer = abs(self.curvature_1pm)
        k_here = k_steer if k_steer > k_here else k_here
        plan.add(0.0, k_here, lat)
        if s_far >= 0.0:
            self._coming_curve(k_far, s_far)
        # The remembered curve start (< 0: none ahead, or the vehicle is in it). Its station ends the
        # stretch the curve under the vehicle holds, so it asks at least that curve's speed.
        c_s, c_k = self._c_s, self._c_k if self._c_k > k_here else k_here
        if 0.0 <= c_s < rs[m // 2]:
            plan.add(c_s, c_k, lat)
        plan.add(rs[m // 2], kappa, lat)
        if c_s >= rs[m // 2]:
            plan.add(c_s, c_k, lat)
        if s_far >= 0.0:
            plan.add(s_far, k_far, lat)
        plan.limit(rs[m - 1], self._unseen)          # the tightest curve may start just beyond the view
        speed = plan.speed_at(v * self._delay_s, self._decel)
        # Forward pass: accelerate at grip_accel_frac of the MCU's limit. At the full limit both wheel
        # targets ramp as fast as the MCU lets them, and a steering correction (one wheel faster
        # still) is not obeyed until the speed stops rising: out of a hairpin that starts a weave.
        fwd = v + self._fwd
        speed = fwd if fwd < speed else speed
        self.speed_m_s = speed if speed < self._top else self._top


CONTROLLER = GripController
