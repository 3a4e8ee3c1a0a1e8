"""VehiclePort over the vehicle program: reads the loop's published snapshot, acts through its commands.

The ground-station link calls this from its own thread. It never touches the loop's attributes: the
state comes from `loop.snapshots` (firmware/snapshot.py, a consistent copy of one tick) and every
request goes through `loop.commands` (firmware/commands.py: single stores the next tick consumes).
"""
from __future__ import annotations

import logging
from typing import Any, Mapping

from firmware import vehicle_state as VS
from firmware.commands import MODE_LABELS, OPERATOR_MODES
from firmware.config import Config
from firmware.snapshot import VehicleSnapshot

from .port import GcsView

log = logging.getLogger("firmware.gcs")

RATIO_MIN_FRAMES = 10                                     # line-found ratio over at least this many


class LoopPort:
    """Implements VehiclePort for a built vehicle (firmware/__main__.py build_vehicle); `bind()` it
    when the port is made before the vehicle (the link's settings are checked first)."""

    def __init__(self, vehicle: Any = None) -> None:
        self._snapshots = None
        self._commands = None
        self._mission = None
        self._snap = VehicleSnapshot()
        self._f0 = self._g0 = 0
        self._ratio = 0.0
        self.applied_changes: dict[str, Any] = {}   # every tuning change handed to the loop
        if vehicle is not None:
            self.bind(vehicle)

    def bind(self, vehicle: Any) -> None:
        """Read `vehicle.snapshots`, send through `vehicle.commands` (a firmware.loop.VehicleLoop)."""
        self._snapshots = vehicle.snapshots
        self._commands = vehicle.commands
        self._mission = vehicle.p.mission        # its step list, to name the current step
        self._snap = VehicleSnapshot(len(vehicle.snapshots.back().bands))

    def _read(self) -> VehicleSnapshot:
        if self._snapshots is not None:
            self._snapshots.read_into(self._snap)
        return self._snap

    def snapshot(self) -> GcsView:
        s = self._read()
        if s.frames - self._f0 >= RATIO_MIN_FRAMES:
            self._ratio = (s.found_frames - self._g0) / (s.frames - self._f0)
            self._f0, self._g0 = s.frames, s.found_frames
        causes = s.causes
        return GcsView(
            state=VS.STATE_NAMES[s.state], armed=bool(s.armed), mode=MODE_LABELS[s.mode],
            battery_mv=s.battery_mv, line_angle_deg=float(s.ctl_angle_deg),
            steering_deg=float(s.ctl_steering_deg), curvature=s.curv_per_km / 1000.0,
            speed_m_s=s.speed_mm_s / 1000.0, line_found_ratio=self._ratio,
            loop_jitter_us=s.jitter_p99_ns / 1000.0,
            camera_ok=not causes & VS.CAUSE_CAMERA, link_ok=not causes & VS.CAUSE_LINK,
            mcu_ok=not causes & (VS.CAUSE_MCU | VS.CAUSE_VERSION) and not s.mcu_faults,
            faults=VS.cause_names(causes),
            mcu_state=s.mcu_state, mcu_faults=s.mcu_faults, mcu_crc_errors=s.mcu_crc_errors,
            mcu_length_errors=s.mcu_length_errors, mcu_unknown_types=s.mcu_unknown_types,
            mcu_stale_seq=s.mcu_stale_seq, mcu_watchdog_trips=s.mcu_watchdog_trips,
            **_mission(s, self._mission))

    def _why_not(self, s: VehicleSnapshot) -> str:
        if s.state == VS.FAULT:
            return "FAULT: " + ", ".join(VS.cause_names(s.causes))
        return f"state {VS.STATE_NAMES[s.state]}, arming needs READY"

    def request_arm(self) -> tuple[bool, str]:
        s = self._read()
        if s.state not in VS.ARM_ACCEPTED:
            return False, self._why_not(s)
        if s.state == VS.READY:                      # already arming or armed: nothing to do
            self._commands.arm()
        return True, ""

    def request_disarm(self) -> tuple[bool, str]:
        self._commands.disarm()
        return True, ""

    def request_mode(self, mode: str) -> tuple[bool, str]:
        name = OPERATOR_MODES.get(mode)
        if name is None:
            return False, f"no {mode} mode in this vehicle program"
        self._commands.mode(name)
        return True, ""

    def manual_input(self, speed: float, steer: float, t_ns: int) -> None:
        self._commands.manual(speed, steer, t_ns)

    def apply_params(self, changes: Mapping[str, Any], cfg: Config) -> None:
        # already validated and saved for the next start; live from the loop's next link task
        self._commands.retune(cfg)
        self.applied_changes.update(changes)
        log.info("gcs: %s: live, and saved for the next start",
                 ", ".join(f"{k} = {v}" for k, v in changes.items()))

    def gcs_failsafe(self, action: str) -> None:
        if action == "stop":
            self._commands.disarm()
        else:
            self._commands.mode("hold")


def _mission(s: VehicleSnapshot, runner: Any) -> dict:
    """The mission fields of the GCS view, from the snapshot (and the runner's fixed step list)."""
    if not s.mission_loaded or runner is None:
        return {}
    from firmware.mission import WHAT_NAMES
    idx, n = s.mission_index, s.mission_steps
    if s.mission_fault:
        text = "mission %s (step %d/%d)" % (WHAT_NAMES[s.mission_fault], idx + 1, n)
    elif s.mission_done or not 0 <= idx < n:
        text = "mission finished: %d stations" % s.mission_stations
    else:
        text = "mission step %d/%d: %s" % (idx + 1, n, runner.steps[idx].describe())
    return {"mission_step": max(1, min(idx + 1, n)), "mission_stations": s.mission_stations,
            "mission_text": text}
