"""The messages of the wire format: type ids, payload sizes and layouts, payload builders, the
SETPOINT unit conversion, and typed records for the MCU's messages (updated in place, no allocation).

Mirror of the MSG_* / LEN_* macros of mcu/protocol.h and the payload code of mcu/motor_ctrl.c.
"""
from __future__ import annotations

import struct

from firmware.protocol.errors import ProtocolError
from firmware.protocol.params import ACK_NAMES, param_name
from firmware.protocol.status import BOARD_NAMES, MCU_STATE_NAMES, fault_names

__all__ = ["SETPOINT", "ARM", "DISARM", "ESTOP", "CLEAR_FAULTS", "PARAM_SET", "PARAM_GET",
           "HELLO_REQUEST", "ENTER_BOOTLOADER", "HELLO", "TELEMETRY", "PARAM_ACK", "FAULT",
           "MSG_NAMES", "PAYLOAD_SIZE", "SIZE_BY_TYPE", "BOOTLOADER_MAGIC",
           "SETPOINT_STRUCT", "PARAM_SET_STRUCT", "PARAM_GET_STRUCT", "BOOTLOADER_STRUCT",
           "SETPOINT_LIMIT", "setpoint_units", "setpoint_payload", "param_set_payload",
           "param_get_payload", "bootloader_payload", "Hello", "Telemetry", "ParamAck", "FaultEvent"]

# computer -> MCU
SETPOINT = 0x01
ARM = 0x02
DISARM = 0x03
ESTOP = 0x04
CLEAR_FAULTS = 0x05
PARAM_SET = 0x06
PARAM_GET = 0x07
HELLO_REQUEST = 0x08
ENTER_BOOTLOADER = 0x09
# MCU -> computer
HELLO = 0x81
TELEMETRY = 0x82
PARAM_ACK = 0x83
FAULT = 0x84

MSG_NAMES: dict[int, str] = {
    SETPOINT: "SETPOINT", ARM: "ARM", DISARM: "DISARM", ESTOP: "ESTOP",
    CLEAR_FAULTS: "CLEAR_FAULTS", PARAM_SET: "PARAM_SET", PARAM_GET: "PARAM_GET",
    HELLO_REQUEST: "HELLO_REQUEST", ENTER_BOOTLOADER: "ENTER_BOOTLOADER",
    HELLO: "HELLO", TELEMETRY: "TELEMETRY", PARAM_ACK: "PARAM_ACK", FAULT: "FAULT",
}

# exact payload size of every known type; another size is a `length` error
PAYLOAD_SIZE: dict[int, int] = {
    SETPOINT: 4, ARM: 0, DISARM: 0, ESTOP: 0, CLEAR_FAULTS: 0, PARAM_SET: 5, PARAM_GET: 1,
    HELLO_REQUEST: 0, ENTER_BOOTLOADER: 4,
    HELLO: 10, TELEMETRY: 44, PARAM_ACK: 6, FAULT: 5,
}
# the same as a 256-entry list indexed by type (-1 = unknown type), for the receive hot paths
SIZE_BY_TYPE: list[int] = [PAYLOAD_SIZE.get(t, -1) for t in range(256)]

BOOTLOADER_MAGIC = 0x544F4F42      # "BOOT" little-endian

# ---- computer -> MCU payloads --------------------------------------------------------------------

# layouts, for callers that pack into their own preallocated buffers (firmware/hal/link.py)
SETPOINT_STRUCT = struct.Struct("<hh")       # speed_mm_s, curvature_per_km
PARAM_SET_STRUCT = struct.Struct("<Bf")      # id, value
PARAM_GET_STRUCT = struct.Struct("<B")       # id
BOOTLOADER_STRUCT = struct.Struct("<I")      # magic

SETPOINT_LIMIT = 32767              # |speed_mm_s|, |curvature_per_km| on the wire (symmetric int16)


def _wire_int(x: float, scale: float) -> int:
    """x * scale to the nearest int (halves away from zero), clamped to +-SETPOINT_LIMIT; NaN -> 0."""
    if x != x:                          # NaN: never on the wire
        return 0
    y = x * scale
    if y >= SETPOINT_LIMIT:
        return SETPOINT_LIMIT
    if y <= -SETPOINT_LIMIT:
        return -SETPOINT_LIMIT
    return int(y + 0.5) if y >= 0.0 else -int(0.5 - y)


def setpoint_units(speed_m_s: float, curvature_1pm: float) -> tuple[int, int]:
    """SI speed (m/s) and curvature (1/m, > 0 = left) -> SETPOINT wire units (mm/s, 1/km).

    Rounded to the nearest integer (halves away from zero), clamped to +-32767 (so reversing the
    sign never overflows); NaN gives 0 (callers that count bad commands test `x != x` first).
    The one conversion the loop, the simulator and tools share.
    """
    return _wire_int(speed_m_s, 1000.0), _wire_int(curvature_1pm, 1000.0)


def setpoint_payload(speed_mm_s: int, curvature_per_km: int) -> bytes:
    """A SETPOINT payload as new bytes (tools, tests)."""
    return SETPOINT_STRUCT.pack(speed_mm_s, curvature_per_km)


def param_set_payload(pid: int, value: float) -> bytes:
    """A PARAM_SET payload as new bytes (tools, tests)."""
    return PARAM_SET_STRUCT.pack(pid, value)


def param_get_payload(pid: int) -> bytes:
    """A PARAM_GET payload as new bytes (tools, tests)."""
    return PARAM_GET_STRUCT.pack(pid)


def bootloader_payload(magic: int = BOOTLOADER_MAGIC) -> bytes:
    """An ENTER_BOOTLOADER payload as new bytes (tools/stm32boot, tests)."""
    return BOOTLOADER_STRUCT.pack(magic)


# ---- MCU -> computer records, updated in place ----------------------------------------------------

_HELLO = struct.Struct("<BBBBIBB")
_TELEMETRY = struct.Struct("<BBHHhhhhHIIIIIII")
_PARAM_ACK = struct.Struct("<BBf")
_FAULT = struct.Struct("<HHB")
assert (_HELLO.size, _TELEMETRY.size, _PARAM_ACK.size, _FAULT.size) == (
    PAYLOAD_SIZE[HELLO], PAYLOAD_SIZE[TELEMETRY], PAYLOAD_SIZE[PARAM_ACK], PAYLOAD_SIZE[FAULT])


def _check(payload, st: struct.Struct, name: str) -> None:
    """ProtocolError unless the payload has the layout's exact size."""
    if len(payload) != st.size:
        raise ProtocolError("%s payload must be %d bytes, got %d" % (name, st.size, len(payload)))


class Hello:
    """HELLO: protocol and firmware versions, build id, board and drive type."""
    __slots__ = ("protocol_version", "fw_major", "fw_minor", "fw_patch", "build_id", "board",
                 "drive_type")

    def __init__(self) -> None:
        self.protocol_version = self.fw_major = self.fw_minor = self.fw_patch = 0
        self.build_id = self.board = self.drive_type = 0

    def decode(self, payload) -> "Hello":
        _check(payload, _HELLO, "HELLO")
        (self.protocol_version, self.fw_major, self.fw_minor, self.fw_patch, self.build_id,
         self.board, self.drive_type) = _HELLO.unpack_from(payload)
        return self

    def encode(self) -> bytes:
        return _HELLO.pack(self.protocol_version, self.fw_major, self.fw_minor, self.fw_patch,
                           self.build_id, self.board, self.drive_type)

    @property
    def fw_version(self) -> str:
        return "%d.%d.%d" % (self.fw_major, self.fw_minor, self.fw_patch)

    def __repr__(self) -> str:
        return ("Hello(protocol=%d, fw=%s, build_id=0x%08x, board=%s, drive_type=%d)"
                % (self.protocol_version, self.fw_version, self.build_id,
                   BOARD_NAMES.get(self.board, str(self.board)), self.drive_type))


class Telemetry:
    """TELEMETRY: every field of the 44-byte layout, in layout order."""
    FIELDS = ("state", "flags", "faults", "last_seq", "wheel_left_mm_s", "wheel_right_mm_s",
              "out_a", "out_b", "battery_mv", "uptime_ms", "frames_ok", "crc_errors",
              "length_errors", "unknown_types", "stale_seq", "watchdog_trips")
    __slots__ = FIELDS

    def __init__(self) -> None:
        for name in self.FIELDS:
            setattr(self, name, 0)

    def decode(self, payload) -> "Telemetry":
        _check(payload, _TELEMETRY, "TELEMETRY")
        (self.state, self.flags, self.faults, self.last_seq, self.wheel_left_mm_s,
         self.wheel_right_mm_s, self.out_a, self.out_b, self.battery_mv, self.uptime_ms,
         self.frames_ok, self.crc_errors, self.length_errors, self.unknown_types, self.stale_seq,
         self.watchdog_trips) = _TELEMETRY.unpack_from(payload)
        return self

    def encode(self) -> bytes:
        return _TELEMETRY.pack(*(getattr(self, name) for name in self.FIELDS))

    def as_dict(self) -> dict[str, int]:
        return {name: getattr(self, name) for name in self.FIELDS}

    def __repr__(self) -> str:
        return "Telemetry(%s)" % ", ".join("%s=%r" % kv for kv in self.as_dict().items())


class ParamAck:
    """PARAM_ACK: parameter id, status, the value after the request; `seq` = the request's seq."""
    __slots__ = ("id", "status", "value", "seq")

    def __init__(self) -> None:
        self.id = self.status = self.seq = 0
        self.value = 0.0

    def decode(self, payload, seq: int = 0) -> "ParamAck":
        _check(payload, _PARAM_ACK, "PARAM_ACK")
        self.id, self.status, self.value = _PARAM_ACK.unpack_from(payload)
        self.seq = seq
        return self

    def encode(self) -> bytes:
        return _PARAM_ACK.pack(self.id, self.status, self.value)

    def __repr__(self) -> str:
        return "ParamAck(%s, %s, %r, seq=%d)" % (param_name(self.id),
                                                 ACK_NAMES.get(self.status, self.status),
                                                 self.value, self.seq)


class FaultEvent:
    """FAULT: the bit that was raised, all latched bits, the state."""
    __slots__ = ("fault", "faults", "state")

    def __init__(self) -> None:
        self.fault = self.faults = self.state = 0

    def decode(self, payload) -> "FaultEvent":
        _check(payload, _FAULT, "FAULT")
        self.fault, self.faults, self.state = _FAULT.unpack_from(payload)
        return self

    def encode(self) -> bytes:
        return _FAULT.pack(self.fault, self.faults, self.state)

    def __repr__(self) -> str:
        return "FaultEvent(fault=%s, faults=0x%04x, state=%s)" % (
            fault_names(self.fault), self.faults, MCU_STATE_NAMES.get(self.state, self.state))
