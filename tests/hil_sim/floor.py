"""The course's physical floor: the shortest time any vehicle that stays on the centre line can take.

Along the centre line the speed is bounded by the top speed (the MCU clamp, `[drive] max_speed_m_s`),
by the tyres' grip in curves (v <= sqrt(grip * R)) and by the acceleration and deceleration limits
(`[drive] accel_m_s2` / `decel_m_s2`, which the MCU ramps with). The fastest profile under those
bounds is the classic forward-backward pass: from rest at the start, accelerate as hard as allowed,
brake just in time for every curve, and cross the end at whatever speed is left (no stop). Each
limit acts alone (no friction circle), as in the simulator's vehicle (tests/hil_sim/vehicle.py).
A mission's station stops are part of the task: there the floor comes to rest and waits the
station's dwell. A report's `time_over_floor` = its `time_s` / `floor_s` (docs/hil.md).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

STEP_M = 0.002                   # integration step along the centre line


@dataclass(frozen=True)
class Limits:
    """What bounds the speed: m/s and m/s^2."""
    top_m_s: float
    grip_m_s2: float
    accel_m_s2: float
    decel_m_s2: float

    @classmethod
    def of(cls, drive, grip_m_s2: float) -> "Limits":
        """The MCU's limits from `[drive]` and the simulated tyres' grip (PlantParams.grip_m_s2)."""
        return cls(drive.max_speed_m_s, grip_m_s2, drive.accel_m_s2, drive.decel_m_s2)


def curvature_steps(segments, step_m: float = STEP_M) -> tuple[np.ndarray, np.ndarray]:
    """(ds, |curvature|) of each step along a course's segments; every segment end is a step end."""
    ds, kappa = [], []
    for kind, a, b in segments:
        length, k = (a, 0.0) if kind == "straight" else (a * math.radians(abs(b)), 1.0 / a)
        n = max(1, int(math.ceil(length / step_m)))
        ds.append(np.full(n, length / n))
        kappa.append(np.full(n, k))
    if not ds:
        return np.zeros(0), np.zeros(0)
    return np.concatenate(ds), np.concatenate(kappa)


def speed_profile(ds: np.ndarray, kappa: np.ndarray, lim: Limits, rest_at_m=()) -> np.ndarray:
    """The fastest speed at each step end (len(ds) + 1 points, the first 0: from rest), at rest
    at the points nearest the distances `rest_at_m`."""
    with np.errstate(divide="ignore"):
        step_cap = np.minimum(lim.top_m_s, np.sqrt(lim.grip_m_s2 / kappa))   # inf on a straight
    cap = np.empty(len(ds) + 1)
    cap[0], cap[-1] = step_cap[0], step_cap[-1]
    cap[1:-1] = np.minimum(step_cap[:-1], step_cap[1:])      # a point belongs to both its steps
    if len(rest_at_m):
        s = np.concatenate([[0.0], np.cumsum(ds)])
        cap[np.clip(np.searchsorted(s, rest_at_m), 1, len(ds))] = 0.0
    v = np.empty_like(cap)
    v[0] = 0.0
    for i in range(len(ds)):                                   # forward: accelerate from rest
        v[i + 1] = min(cap[i + 1], math.sqrt(v[i] * v[i] + 2.0 * lim.accel_m_s2 * ds[i]))
    for i in range(len(ds) - 1, -1, -1):                       # backward: brake in time
        v[i] = min(v[i], math.sqrt(v[i + 1] * v[i + 1] + 2.0 * lim.decel_m_s2 * ds[i]))
    return v


def floor_time_s(segments, lim: Limits, step_m: float = STEP_M, stops=()) -> float:
    """Seconds along the centre line under the limits (constant acceleration within each step);
    `stops`: (distance along, dwell s) of each stop on the way (a mission's stations)."""
    ds, kappa = curvature_steps(segments, step_m)
    if not len(ds):
        return 0.0
    v = speed_profile(ds, kappa, lim, [at for at, _ in stops])
    return float(np.sum(2.0 * ds / (v[:-1] + v[1:])) + sum(dwell for _, dwell in stops))


def floor_fields(course, drive, grip_m_s2: float, rep: dict, stops=()) -> dict:
    """The report's `floor_s`, `time_over_floor` (None unless completed) and the limits used."""
    lim = Limits.of(drive, grip_m_s2)
    floor = floor_time_s(course.segments, lim, stops=stops)
    ratio = rep["time_s"] / floor if rep.get("completed") and floor > 0 else None
    return {"floor_s": round(floor, 3),
            "time_over_floor": round(ratio, 4) if ratio is not None else None,
            "floor_limits": {"top_m_s": lim.top_m_s, "grip_m_s2": lim.grip_m_s2,
                             "accel_m_s2": lim.accel_m_s2, "decel_m_s2": lim.decel_m_s2,
                             "step_m": STEP_M, "stops": len(stops)}}


def floor_text(rep: dict) -> str:
    """The summary's floor line."""
    lim = rep["floor_limits"]
    ratio = rep.get("time_over_floor")
    stops = f", {lim['stops']} station stops and their dwell" if lim.get("stops") else ""
    return (f"  floor {rep['floor_s']:.2f} s (top {lim['top_m_s']:g} m/s, grip {lim['grip_m_s2']:g}, "
            f"accel {lim['accel_m_s2']:g}, decel {lim['decel_m_s2']:g} m/s^2{stops}): time over floor "
            + (f"{ratio:.3f}" if ratio is not None else "n/a (not completed)"))
