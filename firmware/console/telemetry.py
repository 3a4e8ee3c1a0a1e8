"""What the page is told each telemetry period: one snapshot turned into a JSON-ready dict."""
from __future__ import annotations

from firmware import vehicle_state as VS
from firmware.commands import MODE_LABELS
from firmware.snapshot import VehicleSnapshot


def _f(x: float, nd: int = 3) -> float | None:
    return None if x != x else round(float(x), nd)


RATE_WINDOW_NS = 1_000_000_000     # the loop rate is ticks over at least this long


class TelemetryView:
    """Turns snapshots into messages; keeps a tick count a second old to give the loop rate."""

    def __init__(self) -> None:
        self._prev = (0, 0)          # (t_ns, ticks) at the start of the rate window
        self._rate: float | None = None

    def message(self, s: VehicleSnapshot, now_ns: int) -> dict:
        t0, k0 = self._prev
        if not t0:
            self._prev = (s.t_ns, s.ticks)
        elif s.t_ns - t0 >= RATE_WINDOW_NS:
            self._rate = (s.ticks - k0) * 1e9 / (s.t_ns - t0)
            self._prev = (s.t_ns, s.ticks)
        rate = self._rate
        state = VS.STATE_NAMES[s.state]
        why = list(VS.cause_names(s.causes))
        if s.state == VS.LINE_LOST:
            why.append("line lost")
        age = (now_ns - s.telemetry_ns) / 1e6 if s.telemetry_ns else None
        return {
            "type": "telemetry", "t": round(now_ns / 1e9, 3), "t_snap": round(s.t_ns / 1e9, 4),
            "seq": s.seq,
            "state": state, "why": why, "armed": bool(s.armed), "mode": MODE_LABELS.get(s.mode, "?"),
            "found": bool(s.found), "angle_deg": _f(s.angle_deg, 1),
            "speed_set": round(s.speed_mm_s / 1000.0, 3),
            "speed": round((s.wheel_left_mm_s + s.wheel_right_mm_s) / 2000.0, 3),
            "steering_deg": _f(s.ctl_steering_deg, 1), "curvature": round(s.curv_per_km / 1000.0, 3),
            "battery_v": round(s.battery_mv / 1000.0, 2),
            "link": {"connected": bool(s.link_connected), "booted": bool(s.booted),
                     "version_ok": bool(s.version_ok), "mcu_version": s.mcu_version,
                     "tx_frames": s.tx_frames, "rx_frames": s.rx_frames, "rx_errors": s.rx_errors,
                     "reconnects": s.reconnects, "crc_errors": s.mcu_crc_errors,
                     "watchdog_trips": s.mcu_watchdog_trips, "mcu_faults": s.mcu_faults,
                     "telemetry_age_ms": None if age is None else round(age, 1)},
            "loop": {"rate_hz": None if rate is None else round(rate, 1),
                     "jitter_p99_us": round(s.jitter_p99_ns / 1000.0, 1),
                     "tick_cpu_us": round(s.tick_cpu_ns / 1000.0, 1), "missed": s.missed,
                     "overruns": s.control_overruns},
            "mission": ({"step": s.mission_index + 1, "steps": s.mission_steps,
                         "stations": s.mission_stations, "fault": s.mission_fault,
                         "done": bool(s.mission_done)} if s.mission_loaded else None),
        }
