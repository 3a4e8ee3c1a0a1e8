"""Where the vehicle will be: the pose after moving `dt` seconds on the commands already sent.

Shared by the controllers that compensate the camera's latency (ains, grip): the line points seen at
the exposure are moved into the frame of this predicted pose, so the law steers from where the
vehicle will be when its command acts.
"""
from __future__ import annotations

import math


def arc_pose(v: float, kappa: float, dt: float) -> tuple[float, float, float, float]:
    """(x, y, cos heading, sin heading) after `dt` s at speed `v` on a path of curvature `kappa`
    (an arc; a straight below 1e-6 rad of turn), in the frame of the start pose."""
    dist = v * dt
    dth = kappa * dist
    if abs(dth) < 1e-6:
        px, py = dist, 0.0
    else:
        px, py = math.sin(dth) / kappa, (1.0 - math.cos(dth)) / kappa
    return px, py, math.cos(dth), math.sin(dth)
