"""The MCU parameter table and its rules (PARAM_SET / PARAM_GET / PARAM_ACK), mirror of mcu/params.c.

`PARAMS` is compared row by row with the C table by a ctypes test; `check_param` and `param_value`
predict the MCU's answer so tools and tests can check a configuration before sending it.
"""
from __future__ import annotations

import math
import struct

__all__ = ["ACK_OK", "ACK_UNKNOWN_ID", "ACK_OUT_OF_RANGE", "ACK_ARMED", "ACK_BAD_VALUE", "ACK_NAMES",
           "Param", "PARAMS", "PARAM_IDS", "DRIVE_DIFFERENTIAL", "DRIVE_ACKERMANN", "param_name",
           "params_from_drive", "param_value", "check_param",
           "P_CMD_TIMEOUT_MS", "P_ACCEL", "P_DECEL", "P_FAILSAFE_DECEL", "P_WHEEL_KP", "P_WHEEL_KI",
           "P_WHEEL_BASE_MM", "P_TRACK_MM", "P_TICKS_PER_M", "P_DEADBAND_PERMILLE", "P_SERVO_MIN_US",
           "P_SERVO_MAX_US", "P_SERVO_TRIM_US", "P_DRIVE_TYPE", "P_TELEMETRY_HZ", "P_MAX_SPEED_MM_S",
           "P_MAX_STEER_DEG", "P_UNDERVOLTAGE_MV"]

# PARAM_ACK status
ACK_OK = 0
ACK_UNKNOWN_ID = 1
ACK_OUT_OF_RANGE = 2
ACK_ARMED = 3
ACK_BAD_VALUE = 4
ACK_NAMES = {0: "OK", 1: "UNKNOWN_ID", 2: "OUT_OF_RANGE", 3: "ARMED", 4: "BAD_VALUE"}

# values of drive_type (also HELLO's drive_type)
DRIVE_DIFFERENTIAL = 0
DRIVE_ACKERMANN = 1


class Param:
    """One row of the parameter table: id, name, unit, default, range, settable while armed
    (ARMED/STOPPING), rounded to an integer. Mirror of mcu/params.c (a ctypes test compares)."""
    __slots__ = ("id", "name", "unit", "default", "lo", "hi", "while_armed", "integer")

    def __init__(self, pid: int, name: str, unit: str, default: float, lo: float, hi: float,
                 while_armed: bool, integer: bool) -> None:
        self.id, self.name, self.unit, self.default = pid, name, unit, default
        self.lo, self.hi, self.while_armed, self.integer = lo, hi, while_armed, integer

    def __repr__(self) -> str:
        return "Param(%d, %r, %r)" % (self.id, self.name, self.unit)


PARAMS: dict[int, Param] = {p.id: p for p in (
    Param(1, "cmd_timeout_ms", "ms", 250, 50, 1000, True, True),
    Param(2, "accel", "mm/s^2", 3000, 100, 20000, True, False),
    Param(3, "decel", "mm/s^2", 5000, 100, 20000, True, False),
    Param(4, "failsafe_decel", "mm/s^2", 6000, 100, 20000, True, False),
    Param(5, "wheel_kp", "permille duty per mm/s", 0.8, 0, 100, True, False),
    Param(6, "wheel_ki", "permille duty per mm/s*s", 8.0, 0, 1000, True, False),
    Param(7, "wheel_base_mm", "mm", 160, 20, 2000, False, False),
    Param(8, "track_mm", "mm", 140, 20, 2000, False, False),
    Param(9, "ticks_per_m", "ticks/m", 4000, 10, 1000000, False, False),
    Param(10, "deadband_permille", "permille duty", 60, 0, 500, True, True),
    Param(11, "servo_min_us", "us", 1000, 500, 2500, False, True),
    Param(12, "servo_max_us", "us", 2000, 500, 2500, False, True),
    Param(13, "servo_trim_us", "us", 0, -500, 500, True, True),
    Param(14, "drive_type", "0/1", 0, 0, 1, False, True),
    Param(15, "telemetry_hz", "Hz", 50, 1, 200, True, True),
    Param(16, "max_speed_mm_s", "mm/s", 2500, 50, 10000, True, True),
    Param(17, "max_steer_deg", "deg", 30, 1, 60, False, False),
    Param(18, "undervoltage_mv", "mV", 0, 0, 60000, True, True),
)}
PARAM_IDS: dict[str, int] = {p.name: p.id for p in PARAMS.values()}

P_CMD_TIMEOUT_MS = 1
P_ACCEL = 2
P_DECEL = 3
P_FAILSAFE_DECEL = 4
P_WHEEL_KP = 5
P_WHEEL_KI = 6
P_WHEEL_BASE_MM = 7
P_TRACK_MM = 8
P_TICKS_PER_M = 9
P_DEADBAND_PERMILLE = 10
P_SERVO_MIN_US = 11
P_SERVO_MAX_US = 12
P_SERVO_TRIM_US = 13
P_DRIVE_TYPE = 14
P_TELEMETRY_HZ = 15
P_MAX_SPEED_MM_S = 16
P_MAX_STEER_DEG = 17
P_UNDERVOLTAGE_MV = 18


def param_name(pid: int) -> str:
    """The table name of a parameter id ('param N' for an unknown one)."""
    p = PARAMS.get(pid)
    return p.name if p is not None else "param %d" % pid


def params_from_drive(drive) -> list[tuple[int, float]]:
    """The `[drive]` SI values in the wire units of the parameter table, in id order.

    `undervoltage_mv` has no `[drive]` key and is left at the MCU's default.
    """
    def mm(x: float) -> float:           # m -> mm without binary noise (0.14 * 1000 = 140.00000000000003)
        return float(round(x * 1000.0, 6))

    return [
        (P_CMD_TIMEOUT_MS, float(drive.command_timeout_ms)),
        (P_ACCEL, mm(drive.accel_m_s2)),
        (P_DECEL, mm(drive.decel_m_s2)),
        (P_FAILSAFE_DECEL, mm(drive.failsafe_decel_m_s2)),
        (P_WHEEL_KP, float(drive.wheel_kp)),      # duty/(m/s) == permille/(mm/s)
        (P_WHEEL_KI, float(drive.wheel_ki)),
        (P_WHEEL_BASE_MM, mm(drive.wheel_base_m)),
        (P_TRACK_MM, mm(drive.track_m)),
        (P_TICKS_PER_M, float(drive.ticks_per_m)),
        (P_DEADBAND_PERMILLE, mm(drive.deadband)),  # fraction -> permille
        (P_SERVO_MIN_US, float(drive.servo_min_us)),
        (P_SERVO_MAX_US, float(drive.servo_max_us)),
        (P_SERVO_TRIM_US, float(drive.servo_trim_us)),
        (P_DRIVE_TYPE, float(DRIVE_ACKERMANN if drive.type == "ackermann" else DRIVE_DIFFERENTIAL)),
        (P_TELEMETRY_HZ, float(drive.telemetry_hz)),
        (P_MAX_SPEED_MM_S, mm(drive.max_speed_m_s)),
        (P_MAX_STEER_DEG, float(drive.max_steer_deg)),
    ]


_F32 = struct.Struct("<f")


def _f32(x: float) -> float:
    """x rounded to float32, as the wire and the MCU hold it."""
    return _F32.unpack(_F32.pack(x))[0]


def param_value(pid: int, value: float) -> float:
    """The value the MCU stores for PARAM_SET(pid, value) if accepted: float32, integer parameters
    rounded half up in float32 (mcu/params.c: floorf(value + 0.5f))."""
    v = _f32(value)
    p = PARAMS.get(pid)
    if p is not None and p.integer and math.isfinite(v):
        v = float(math.floor(_f32(v + 0.5)))
    return v


def check_param(pid: int, value: float, values: dict[int, float] | None = None,
                armed: bool = False) -> int:
    """The PARAM_ACK status the MCU would give to PARAM_SET(pid, value), as mcu/params.c decides it.

    `values`: the MCU's current values by id (missing ids: the defaults), for the unchanged-value
    rule and the servo ordering; `armed`: the MCU is ARMED or STOPPING.
    """
    p = PARAMS.get(pid)
    if p is None:
        return ACK_UNKNOWN_ID
    try:
        if not math.isfinite(_f32(value)):
            return ACK_BAD_VALUE
    except OverflowError:
        return ACK_BAD_VALUE                 # beyond float32: the wire would carry infinity

    def cur(i: int) -> float:
        return float(values[i]) if values is not None and i in values else float(PARAMS[i].default)

    v = param_value(pid, value)
    if v == _f32(cur(pid)):
        return ACK_OK
    if armed and not p.while_armed:
        return ACK_ARMED
    if v < p.lo or v > p.hi:
        return ACK_OUT_OF_RANGE
    if ((pid == P_SERVO_MIN_US and v >= cur(P_SERVO_MAX_US))
            or (pid == P_SERVO_MAX_US and v <= cur(P_SERVO_MIN_US))):
        return ACK_OUT_OF_RANGE
    return ACK_OK
