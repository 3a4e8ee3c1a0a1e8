"""What the link tells the ground station unasked: HEARTBEAT, SYS_STATUS, NAMED_VALUE_*, STATUSTEXT.

Functions of a snapshot (and the link's counters) that write through `out`, a pymavlink `MAVLink`
object (`conn.mav`): the numbers are docs/gcs.md's, the tables of firmware/gcs/port.py.
"""
from __future__ import annotations

from typing import Any, Mapping

from .port import (MAV_STATE_ACTIVE, MAV_STATE_STANDBY, SENSORS_ALL, SYSTEM_STATUS, GcsView,
                   sensor_health, state_number)
from .pymav import mavlink as mav

SEV_EMERGENCY, SEV_CRITICAL, SEV_WARNING, SEV_NOTICE, SEV_INFO = 0, 2, 4, 5, 6
STATE_SEVERITY = {"FAULT": SEV_CRITICAL, "ESTOP": SEV_EMERGENCY, "LINE_LOST": SEV_WARNING}
STATUSTEXT_LEN = 50


def send_slow(out: Any, s: GcsView, counters: Mapping[str, int], t_ms: int) -> None:
    """The 1 Hz set: HEARTBEAT, SYS_STATUS and the counters as NAMED_VALUE_INT."""
    base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mav.MAV_MODE_FLAG_SAFETY_ARMED if s.armed else 0)
    status = SYSTEM_STATUS.get(s.state, MAV_STATE_ACTIVE if s.armed else MAV_STATE_STANDBY)
    out.heartbeat_send(mav.MAV_TYPE_GROUND_ROVER, mav.MAV_AUTOPILOT_GENERIC, base,
                       state_number(s.state), status)
    rx_errors = counters["rx_bad_data"] + counters["rx_truncated"]
    out.sys_status_send(SENSORS_ALL, SENSORS_ALL, sensor_health(s), 0,
                        _u16(s.battery_mv) if s.battery_mv > 0 else 65535, -1, -1, 0,
                        _u16(rx_errors), _u16(s.mcu_crc_errors), _u16(s.mcu_length_errors),
                        _u16(s.mcu_unknown_types), _u16(s.mcu_watchdog_trips))
    for name, value in (("MCU_STATE", s.mcu_state), ("MCU_FAULTS", s.mcu_faults),
                        ("MCU_CRC", s.mcu_crc_errors), ("MCU_LEN", s.mcu_length_errors),
                        ("MCU_UNK", s.mcu_unknown_types), ("MCU_STALE", s.mcu_stale_seq),
                        ("MCU_WDOG", s.mcu_watchdog_trips), ("GCS_RXERR", rx_errors),
                        ("SIG_NOSIG", counters["unsigned_refused"]),
                        ("SIG_BAD", counters["badsig_refused"]),
                        ("SIG_REPLAY", counters["replay_refused"])):
        out.named_value_int_send(t_ms, name.encode(), _i32(value))


def send_fast(out: Any, s: GcsView, t_ms: int) -> None:
    """The `[gcs] telemetry_hz` set: NAMED_VALUE_FLOAT (and the mission's, when one is loaded)."""
    for name, value in (("LINE_ANG", s.line_angle_deg), ("STEER", s.steering_deg),
                        ("CURV", s.curvature), ("SPEED", s.speed_m_s),
                        ("LINE_FOUND", s.line_found_ratio), ("JITTER_US", s.loop_jitter_us)):
        out.named_value_float_send(t_ms, name.encode(), float(value))
    if s.mission_step:                       # a mission is loaded (docs/missions.md)
        out.named_value_float_send(t_ms, b"MIS_STEP", float(s.mission_step))
        out.named_value_float_send(t_ms, b"MIS_STN", float(s.mission_stations))


def send_autopilot_version(out: Any) -> None:
    """AUTOPILOT_VERSION, asked for by MAVProxy and QGC on connect: MAVLink 2, C-cast param encoding."""
    caps = mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mav.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
    out.autopilot_version_send(caps, 0, 0, 0, 0, bytes(8), bytes(8), bytes(8), 0, 0, 0)


def status_changes(old: GcsView | None, s: GcsView) -> list[tuple[int, str]]:
    """The STATUSTEXTs (severity, text) for what changed from `old` to `s` (`old` None: the first)."""
    texts: list[tuple[int, str]] = []
    if old is None:
        texts.append((SEV_INFO, f"AINS state {s.state}, {'armed' if s.armed else 'disarmed'}"))
        old = GcsView(state=s.state, armed=s.armed)
    if s.state != old.state:
        texts.append((STATE_SEVERITY.get(s.state, SEV_INFO), f"state {old.state} -> {s.state}"))
    if s.armed != old.armed:
        texts.append((SEV_NOTICE, "armed" if s.armed else "disarmed"))
    if s.faults != old.faults:
        texts.extend((SEV_CRITICAL, f"fault: {f}") for f in s.faults if f not in old.faults)
        texts.extend((SEV_INFO, f"fault cleared: {f}") for f in old.faults if f not in s.faults)
    if s.mission_text != old.mission_text and s.mission_text:
        texts.append((SEV_CRITICAL if "FAULT" in s.mission_text else SEV_INFO, s.mission_text))
    if s.mcu_faults != old.mcu_faults and s.mcu_faults & ~old.mcu_faults:
        texts.append((SEV_CRITICAL, f"MCU fault bits 0x{s.mcu_faults:04x}"))
    return texts


class StatusText:
    """STATUSTEXT sender; texts over 50 bytes go as MAVLink 2 chunks (same id, rising chunk_seq)."""

    __slots__ = ("_id",)

    def __init__(self) -> None:
        self._id = 0                  # the last chunked text's id (1..65535; 0 = not chunked)

    def send(self, out: Any, severity: int, text: str) -> None:
        data = text.encode("utf-8", "replace")
        if len(data) <= STATUSTEXT_LEN:
            out.statustext_send(severity, data, 0, 0)
            return
        self._id = self._id % 65535 + 1
        chunks = [data[i:i + STATUSTEXT_LEN] for i in range(0, len(data), STATUSTEXT_LEN)]
        if len(chunks[-1]) == STATUSTEXT_LEN:
            chunks.append(b"")        # the reader needs a short (NUL-terminated) last chunk
        for seq, chunk in enumerate(chunks):
            out.statustext_send(severity, chunk, self._id, seq)


def _u16(v: int) -> int:
    return max(0, min(65535, int(v)))


def _i32(v: int) -> int:
    return max(-2**31, min(2**31 - 1, int(v)))
