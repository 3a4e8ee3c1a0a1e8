"""VehiclePort over the real loop (firmware/loop.py `VehicleLoop`), for the link thread.

The tick is the single writer of everything read here; each attribute read is atomic under the GIL,
so a snapshot is built in the link thread without a lock and without the tick doing anything extra
(no per-tick snapshot object). Fields read a few microseconds apart may belong to neighbouring
ticks; for telemetry at 10 Hz that is harmless. Requests go through the state machine's own
thread-safe request methods (single attribute stores consumed by the next tick).
"""
from __future__ import annotations

import logging
from typing import Any, Mapping

from firmware import vehicle_state as VS
from firmware.config import Config

from .port import VehicleSnapshot

log = logging.getLogger("firmware.gcs")

LOOP_MODES = {"FOLLOW_LINE": "follow", "HOLD": "hold", "MANUAL": "manual"}
MODE_NAMES = {VS.MODES[loop]: mav for mav, loop in LOOP_MODES.items()}   # state machine mode -> name
RATIO_MIN_FRAMES = 10                                     # line-found ratio over at least this many


class LoopPort:
    """Implements VehiclePort for a started VehicleLoop."""

    def __init__(self, loop: Any) -> None:
        self.loop = loop
        self._f0 = self._g0 = 0
        self._ratio = 0.0
        self.applied_changes: dict[str, Any] = {}   # every tuning change handed to the loop

    def snapshot(self) -> VehicleSnapshot:
        lp = self.loop
        sm = lp.sm
        link = lp.link
        tel = link.telemetry if link is not None else None
        frames, found = lp.frames, lp.found_frames
        if frames - self._f0 >= RATIO_MIN_FRAMES:
            self._ratio = (found - self._g0) / (frames - self._f0)
            self._f0, self._g0 = frames, found
        causes = sm.causes
        sched = lp.scheduler
        ctl = lp.controller
        return VehicleSnapshot(
            state=VS.STATE_NAMES[sm.state], armed=sm.state in VS.ARMED_STATES,
            mode=MODE_NAMES[sm.mode],
            battery_mv=tel.battery_mv if tel is not None else 0,
            line_angle_deg=float(getattr(ctl, "angle_deg", 0.0)),
            steering_deg=float(getattr(ctl, "steering_deg", 0.0)),
            curvature=lp.curv_per_km / 1000.0, speed_m_s=lp.speed_mm_s / 1000.0,
            line_found_ratio=self._ratio,
            loop_jitter_us=sched.jitter.percentile_ns(99) / 1000.0 if sched is not None else 0.0,
            camera_ok=not causes & VS.CAUSE_CAMERA, link_ok=not causes & VS.CAUSE_LINK,
            mcu_ok=not causes & (VS.CAUSE_MCU | VS.CAUSE_VERSION) and not (tel and tel.faults),
            faults=tuple(name for bit, name in VS.CAUSE_NAMES.items() if causes & bit),
            mcu_state=tel.state if tel is not None else 0, mcu_faults=tel.faults if tel is not None else 0,
            mcu_crc_errors=tel.crc_errors if tel is not None else 0,
            mcu_length_errors=tel.length_errors if tel is not None else 0,
            mcu_unknown_types=tel.unknown_types if tel is not None else 0,
            mcu_stale_seq=tel.stale_seq if tel is not None else 0,
            mcu_watchdog_trips=tel.watchdog_trips if tel is not None else 0,
            **_mission(getattr(lp, "mission", None)))

    def _why_not(self) -> str:
        sm = self.loop.sm
        name = VS.STATE_NAMES[sm.state]
        if sm.state == VS.FAULT:
            return "FAULT: " + ", ".join(n for b, n in VS.CAUSE_NAMES.items() if sm.causes & b)
        return f"state {name}, arming needs READY"

    def request_arm(self) -> tuple[bool, str]:
        state = self.loop.sm.state
        if state == VS.READY:
            self.loop.request_arm()
            return True, ""
        if state == VS.ARMING or state in VS.ARMED_STATES:
            return True, ""                          # already arming or armed: nothing to do
        return False, self._why_not()

    def request_disarm(self) -> tuple[bool, str]:
        self.loop.request_disarm()
        return True, ""

    def request_mode(self, mode: str) -> tuple[bool, str]:
        name = LOOP_MODES.get(mode)
        if name is None:
            return False, f"no {mode} mode in this vehicle program"
        self.loop.request_mode(name)
        return True, ""

    def manual_input(self, speed: float, steer: float, t_ns: int) -> None:
        self.loop.set_manual(speed, steer, t_ns)

    def apply_params(self, changes: Mapping[str, Any], cfg: Config) -> None:
        # already validated and saved for the next start; live from the loop's next link task
        self.loop.retune(cfg)
        self.applied_changes.update(changes)
        log.info("gcs: %s: live, and saved for the next start",
                 ", ".join(f"{k} = {v}" for k, v in changes.items()))

    def gcs_failsafe(self, action: str) -> None:
        if action == "stop":
            self.loop.request_disarm()
        else:
            self.loop.request_mode("hold")


def _mission(m: Any) -> dict:
    """The mission fields of the snapshot (firmware/mission.py MissionRunner, or None)."""
    if m is None:
        return {}
    from firmware.mission import WHAT_NAMES
    idx, n = m.index, m.n_steps                  # read once: the tick moves them meanwhile
    if m.fault:
        text = "mission %s (step %d/%d)" % (WHAT_NAMES[m.fault], idx + 1, n)
    elif m.done or not 0 <= idx < n:
        text = "mission finished: %d stations" % m.stations
    else:
        text = "mission step %d/%d: %s" % (idx + 1, n, m.steps[idx].describe())
    return {"mission_step": max(1, min(idx + 1, n)), "mission_stations": m.stations,
            "mission_text": text}
