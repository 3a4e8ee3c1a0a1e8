"""The speed plan over the visible path: the forward-backward bound of a racing line follower.

Stations along the path ahead (distance s from the predicted pose, metres) each carry a speed cap
that holds from the station to the next: sqrt(lateral acceleration / curvature) where the camera saw a
curve, and at the far end of the view the speed for the tightest curve that may lie unseen beyond it.
The fastest profile under those caps is the classic pair of passes: backward from the far end (brake
at `decel` in time for every cap), forward from the speed now (accelerate at `accel`). The command is
the profile where it takes effect. Scalar loops over preallocated lists: nothing allocated per tick.

    plan.clear(); plan.add(0.0, k_near, a_lat); plan.add(0.40, k_far, a_lat); plan.limit(0.55, v_unseen)
    v_cmd = plan.speed_at(s_act, decel)
"""
from __future__ import annotations

import math

MAX_STATIONS = 8
MIN_CURVATURE = 1e-3            # 1/m: flatter than this is a straight (no cap)


class SpeedPlan:
    """Stations in increasing distance; `speed_at` runs the backward pass."""
    __slots__ = ("s", "cap2", "v2", "n", "top2")

    def __init__(self, top_m_s: float) -> None:
        self.s = [0.0] * MAX_STATIONS           # plain lists: scalars read one at a time
        self.cap2 = [0.0] * MAX_STATIONS        # squared speed caps
        self.v2 = [0.0] * MAX_STATIONS          # the backward pass at each station (squared)
        self.n = 0
        self.top2 = top_m_s * top_m_s

    def clear(self) -> None:
        self.n = 0

    def limit(self, s: float, v_m_s: float) -> None:
        """From distance `s` on, at most `v_m_s` (added in increasing s; a nearer one is moved up)."""
        n = self.n
        if n >= MAX_STATIONS:
            return
        if n and s < self.s[n - 1]:
            s = self.s[n - 1]
        cap2 = v_m_s * v_m_s
        self.s[n] = s
        self.cap2[n] = cap2 if cap2 < self.top2 else self.top2
        self.n = n + 1

    def add(self, s: float, kappa: float, lat_acc: float) -> None:
        """A curve of curvature `kappa` (1/m, either sign) from distance `s`, driven at `lat_acc`."""
        k = abs(kappa)
        self.limit(s, math.sqrt(lat_acc / k) if k > MIN_CURVATURE else math.inf)

    def speed_at(self, s_act: float, decel: float) -> float:
        """The backward pass's speed at distance `s_act` (the last station's cap holds beyond it)."""
        n = self.n
        if n == 0:
            return math.sqrt(self.top2)
        s, cap2, v2 = self.s, self.cap2, self.v2
        v2[n - 1] = cap2[n - 1]
        for j in range(n - 2, -1, -1):            # backward: brake in time for every later cap
            b = v2[j + 1] + 2.0 * decel * (s[j + 1] - s[j])
            v2[j] = cap2[j] if cap2[j] < b else b
        k = 0                                      # the station whose stretch holds s_act
        while k + 1 < n and s[k + 1] <= s_act:
            k += 1
        best = cap2[k] if s[k] <= s_act else v2[k] + 2.0 * decel * (s[k] - s_act)
        if k + 1 < n:
            b = v2[k + 1] + 2.0 * decel * (s[k + 1] - s_act)
            best = b if b < best else best
        if best > self.top2:
            best = self.top2
        return math.sqrt(best if best > 0.0 else 0.0)
