"""Simulator figures: lockstep speed of the full HIL run, and every controller's tracking error.

- sim_speedup: virtual seconds per wall second of the full HIL run (vehicle program in its own
  process, MCU host build in lockstep) of ains at 2.0 m/s on the default 100 m course; also that
  run's RMS error, mean speed, line-lost events and time sliding (ains_hil_*).
- sim_speedup_direct: the same for the in-process `direct` mode (Python MCU model), same course
  and speed (the ains 2.0 m/s direct run of the error figures).
- <controller>_rms_cte_mm_1ms / _max_cte_mm_1ms / _completed_1ms / _distance_m_1ms (and _2ms):
  direct mode (tests/hil_sim/direct.py, the Python MCU model), default course, 1.0 (2.0) m/s.
  Errors are over the distance covered: a run that left the course has completed = 0.
- sim_top_speed_m_s: the highest of TOP_SPEEDS at which ains completes the default course with no
  line-lost event; <controller>_rms_cte_mm_top / _completed_top at that speed (direct mode).
Machine noise changes sim_speedup, not the error figures (virtual time, fixed seeds).
"""
from __future__ import annotations

import time

from firmware.config import load_config
from tests.hil_sim.rig import run_once
from tests.hil_sim.course import load_course
from tests.hil_sim.direct import CONTROLLERS
from tests.hil_sim.faults import parse_faults

TOP_SPEEDS = (2.5, 2.0, 1.5)


def _run(course, cfg, controller: str, speed: float, vehicle: str) -> dict:
    return run_once(course, cfg, controller, speed, parse_faults(""), vehicle=vehicle)[0]


def measure() -> dict[str, float | int | str]:
    course, cfg = load_course(), load_config()
    out: dict[str, float | int | str] = {}
    t0 = time.monotonic()
    hil = _run(course, cfg, "ains", 2.0, "process")
    wall = time.monotonic() - t0
    out["sim_speedup"] = round(hil["sim_time_s"] / wall, 3)
    out["ains_hil_completed"] = int(hil["completed"])
    out["ains_hil_rms_cte_mm"] = round(hil["rms_cte_m"] * 1000, 3)
    out["ains_hil_max_cte_mm"] = round(hil["max_cte_m"] * 1000, 3)
    out["ains_hil_mean_speed_m_s"] = round(hil["mean_speed_m_s"], 3)
    out["ains_hil_top_speed_m_s"] = round(hil["top_speed_m_s"], 3)
    out["ains_hil_line_lost_events"] = hil["line_lost_events"]
    out["ains_hil_slide_s"] = hil["slide_s"]
    for suffix, speed in (("1ms", 1.0), ("2ms", 2.0)):
        for name in CONTROLLERS:
            t0 = time.monotonic()
            rep = _run(course, cfg, name, speed, "direct")
            if (name, speed) == ("ains", 2.0):
                out["sim_speedup_direct"] = round(rep["sim_time_s"] / (time.monotonic() - t0), 3)
            _figures(out, name, suffix, rep)
    top = None
    for speed in TOP_SPEEDS:
        rep = _run(course, cfg, "ains", speed, "direct")
        if rep["completed"] and rep["line_lost_events"] == 0:
            top = (speed, rep)
            break
    out["sim_top_speed_m_s"] = top[0] if top else 0.0
    if top is None:
        return out
    speed, rep = top
    out["ains_mean_speed_m_s_top"] = round(rep["mean_speed_m_s"], 3)
    out["ains_slide_s_top"] = rep["slide_s"]
    for name in CONTROLLERS:
        _figures(out, name, "top", rep if name == "ains" else _run(course, cfg, name, speed, "direct"))
    return out


def _figures(out: dict, name: str, suffix: str, rep: dict) -> None:
    out[f"{name}_rms_cte_mm_{suffix}"] = round(rep["rms_cte_m"] * 1000, 3)
    out[f"{name}_max_cte_mm_{suffix}"] = round(rep["max_cte_m"] * 1000, 3)
    out[f"{name}_completed_{suffix}"] = int(rep["completed"])
    out[f"{name}_distance_m_{suffix}"] = round(rep["distance_m"], 2)
