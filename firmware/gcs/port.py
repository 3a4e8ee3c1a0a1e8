"""The interface between the ground-station link and the vehicle loop, and the numbers on the wire.

The loop implements `VehiclePort`; `GcsLink` calls it from its own thread only. Every method must be
thread-safe and return at once (the link never waits on the control tick, and the tick never waits on
the link). The numbers below are what a ground station sees; docs/gcs.md is their reference.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping, Protocol

from firmware.config import Config


@dataclass(frozen=True, slots=True)
class GcsView:
    """What the ground station is told: a consistent copy taken by the loop, read by the link."""
    state: str = "BOOT"            # vehicle state name (STATE_NUMBERS); sent as HEARTBEAT.custom_mode
    armed: bool = False
    mode: str = "HOLD"             # the commanded mode: HOLD | FOLLOW_LINE | MANUAL
    battery_mv: int = 0            # from MCU telemetry; 0 = unknown
    line_angle_deg: float = 0.0    # angle of the line centroid (positive = right)
    steering_deg: float = 0.0      # steering command after the transform range
    curvature: float = 0.0         # curvature setpoint sent to the MCU, 1/m (positive = left)
    speed_m_s: float = 0.0         # speed setpoint sent to the MCU
    line_found_ratio: float = 0.0  # share of recent frames with the line found, 0..1
    loop_jitter_us: float = 0.0    # recent tick jitter (e.g. p99 over the last second), µs
    camera_ok: bool = False        # frames arriving on time
    link_ok: bool = False          # MCU link up (telemetry fresh)
    mcu_ok: bool = False           # MCU reports no latched fault
    faults: tuple[str, ...] = ()   # active vehicle faults by name; each new one becomes a STATUSTEXT
    mcu_state: int = 0             # MCU state number (docs/protocol.md)
    mcu_faults: int = 0            # MCU latched fault bits
    mcu_crc_errors: int = 0        # MCU error counters from TELEMETRY (docs/protocol.md)
    mcu_length_errors: int = 0
    mcu_unknown_types: int = 0
    mcu_stale_seq: int = 0
    mcu_watchdog_trips: int = 0
    mission_step: int = 0          # current mission step, 1-based (0 = no mission); NAMED_VALUE MIS_STEP
    mission_stations: int = 0      # stations reached; NAMED_VALUE MIS_STN
    mission_text: str = ""         # "step 3/7: fork: take blue", "finished", "FAULT: ..."; a STATUSTEXT on change


class VehiclePort(Protocol):
    """Implemented by the loop. Called from the link thread; thread-safe and non-blocking."""

    def snapshot(self) -> GcsView:
        """The latest published state (called up to ~50 times a second)."""

    def request_arm(self) -> tuple[bool, str]:
        """Arm if allowed: (accepted, reason when refused)."""

    def request_disarm(self) -> tuple[bool, str]:
        """Disarm (zero speed first): (accepted, reason)."""

    def request_mode(self, mode: str) -> tuple[bool, str]:
        """Change to HOLD, FOLLOW_LINE or MANUAL: (accepted, reason). Also clears a GCS failsafe."""

    def manual_input(self, speed: float, steer: float, t_ns: int) -> None:
        """MANUAL_CONTROL, normalised −1..1 (steer positive = right); t_ns = time.monotonic_ns() when
        received. (0, 0) is sent when MANUAL_CONTROL stops for [gcs] manual_timeout_s."""

    def apply_params(self, changes: Mapping[str, Any], cfg: Config) -> None:
        """Validated tuning changes: dotted config key → new value (tuples for ranges), plus the
        whole new configuration, to take over between ticks."""

    def gcs_failsafe(self, action: str) -> None:
        """The ground station went silent ([gcs] required): 'hold' or 'stop'. Latches until an
        explicit request_mode or request_arm."""


# ---- numbers on the wire -------------------------------------------------------------------------

# Commandable modes (MAV_CMD_DO_SET_MODE param2, SET_MODE.custom_mode). The numbers are ArduPilot
# Rover's for the nearest mode, so MAVProxy and MAVExplorer name them (`mode HOLD`, `mode MANUAL`,
# `mode AUTO` = FOLLOW_LINE) without a custom mode table.
MODE_NUMBERS: dict[str, int] = {"MANUAL": 0, "HOLD": 4, "FOLLOW_LINE": 10}
MODE_BY_NUMBER: dict[int, str] = {n: name for name, n in MODE_NUMBERS.items()}   # custom mode -> name

# Vehicle states (HEARTBEAT.custom_mode): the names of firmware/vehicle_state.py. A state that is
# what a mode does shares the mode's number, so MAVProxy's prompt reads HOLD / AUTO / MANUAL.
STATE_NUMBERS: dict[str, int] = {
    **MODE_NUMBERS,
    "FOLLOWING": 10,     # = FOLLOW_LINE (Rover AUTO): armed, line seen, driving
    "STOPPED": 4,        # = HOLD: armed, zero speed (hold mode, or the line lost too long)
    "BOOT": 16,          # Rover's INITIALISING: waiting for the MCU
    "READY": 20,         # healthy, disarmed
    "ARMING": 21,        # ARM sent, waiting for the MCU to report ARMED
    "LINE_LOST": 22,     # following, line not seen: last curvature at reduced speed, then STOPPED
    "FAULT": 24,         # camera, link or MCU fault: zero speed, disarmed
}
STATE_UNKNOWN = 255      # a state name not in the table (the STATUSTEXT still names it)

# MAV_STATE for HEARTBEAT.system_status
MAV_STATE_BOOT, MAV_STATE_STANDBY, MAV_STATE_ACTIVE, MAV_STATE_CRITICAL, MAV_STATE_EMERGENCY = 1, 3, 4, 5, 6
SYSTEM_STATUS: dict[str, int] = {"BOOT": MAV_STATE_BOOT, "FAULT": MAV_STATE_CRITICAL,
                                 "ESTOP": MAV_STATE_EMERGENCY, "LINE_LOST": MAV_STATE_CRITICAL}

# SYS_STATUS sensor bits (MAV_SYS_STATUS_SENSOR): present/enabled always, health from the snapshot.
SENSOR_CAMERA = 128          # MAV_SYS_STATUS_SENSOR_VISION_POSITION: camera + line detector
SENSOR_LINK = 32768          # MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS: the SBC→MCU setpoint link
SENSOR_MCU = 1 << 30         # MAV_SYS_STATUS_SENSOR_PROPULSION: the motor controller (no fault)
SENSOR_BATTERY = 1 << 25     # MAV_SYS_STATUS_SENSOR_BATTERY: health = voltage known
SENSORS_ALL = SENSOR_CAMERA | SENSOR_LINK | SENSOR_MCU | SENSOR_BATTERY


def state_number(state: str) -> int:
    return STATE_NUMBERS.get(state, STATE_UNKNOWN)


def sensor_health(s: GcsView) -> int:
    return ((SENSOR_CAMERA if s.camera_ok else 0) | (SENSOR_LINK if s.link_ok else 0)
            | (SENSOR_MCU if s.mcu_ok else 0) | (SENSOR_BATTERY if s.battery_mv > 0 else 0))
