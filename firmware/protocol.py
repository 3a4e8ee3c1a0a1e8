"""The computer <-> MCU wire format (docs/protocol.md): constants, COBS, frames and typed messages.

Mirror of `mcu/protocol.[ch]`; the shared vectors in `tests/vectors/frames.txt` hold both to the
spec. Hot paths write into caller-owned `bytearray`s (`encode_frame`, `encode_setpoint`) and the
streaming `Decoder` reuses its buffers and `Frame` records, so a steady stream allocates nothing
that outlives a call.
"""
from __future__ import annotations

import binascii
import math
import struct
from typing import Callable, Iterator

# ---- limits and framing --------------------------------------------------------------------------

PROTOCOL_VERSION = 1
HEADER_SIZE = 4                    # version:u8 type:u8 seq:u16
CRC_SIZE = 2
MAX_PAYLOAD = 64
MIN_CONTENT = HEADER_SIZE + CRC_SIZE                 # 6
MAX_CONTENT = HEADER_SIZE + MAX_PAYLOAD + CRC_SIZE   # 70
MAX_ENCODED = MAX_CONTENT + 2      # COBS worst case for <= 254 bytes: one code byte more (72 -> 71+1)
MAX_WIRE = 73                      # encoded frame (<= 72) + the 0x00 delimiter
DELIMITER = 0

# ---- message types -------------------------------------------------------------------------------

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
# the same as a 256-entry table (-1 = unknown type) for the decoder's hot path
_SIZE_BY_TYPE = [-1] * 256
for _t, _n in PAYLOAD_SIZE.items():
    _SIZE_BY_TYPE[_t] = _n

BOOTLOADER_MAGIC = 0x544F4F42      # "BOOT" little-endian

# ---- MCU states, fault bits, boards --------------------------------------------------------------

STATE_DISARMED = 0
STATE_ARMED = 1
STATE_STOPPING = 2
STATE_FAULT = 3
STATE_ESTOP = 4
STATE_NAMES = {0: "DISARMED", 1: "ARMED", 2: "STOPPING", 3: "FAULT", 4: "ESTOP"}

FAULT_COMMAND_TIMEOUT = 0x0001
FAULT_ESTOP = 0x0002
FAULT_UNDERVOLTAGE = 0x0004
FAULT_IWDG_RESET = 0x0008
FAULT_CAN_BUS_OFF = 0x0010
FAULT_PLANT_LOST = 0x0020
FAULT_NAMES = {
    FAULT_COMMAND_TIMEOUT: "COMMAND_TIMEOUT", FAULT_ESTOP: "ESTOP",
    FAULT_UNDERVOLTAGE: "UNDERVOLTAGE", FAULT_IWDG_RESET: "IWDG_RESET",
    FAULT_CAN_BUS_OFF: "CAN_BUS_OFF", FAULT_PLANT_LOST: "PLANT_LOST",
}

TELEM_FLAG_WATCHDOG_FED = 0x01
TELEM_FLAG_IWDG_BOOT = 0x02

BOARD_HOST = 0
BOARD_STM32F405 = 1
BOARD_NETDUINOPLUS2 = 2
BOARD_NAMES = {0: "host", 1: "stm32f405", 2: "netduinoplus2"}
DRIVE_DIFFERENTIAL = 0
DRIVE_ACKERMANN = 1

# ---- PARAM_ACK status ----------------------------------------------------------------------------

ACK_OK = 0
ACK_UNKNOWN_ID = 1
ACK_OUT_OF_RANGE = 2
ACK_ARMED = 3
ACK_BAD_VALUE = 4
ACK_NAMES = {0: "OK", 1: "UNKNOWN_ID", 2: "OUT_OF_RANGE", 3: "ARMED", 4: "BAD_VALUE"}

# ---- parameters ----------------------------------------------------------------------------------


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


# ---- errors --------------------------------------------------------------------------------------


class ProtocolError(ValueError):
    """A frame or payload that cannot be built or parsed."""


class CobsError(ProtocolError):
    """Malformed COBS data (a code byte pointing past the end, or a 0x00 inside)."""


# ---- CRC and COBS --------------------------------------------------------------------------------


def crc16(data) -> int:
    """CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF); check('123456789') = 0x29B1."""
    return binascii.crc_hqx(data, 0xFFFF)


def cobs_max_encoded(n: int) -> int:
    """Worst-case COBS size of n bytes (without the delimiter)."""
    return n + 1 + n // 254


def cobs_encode_into(dst: bytearray, src) -> int:
    """COBS-encode `src` (any length) into `dst` at offset 0; returns the length (no delimiter)."""
    n = len(src)
    if len(dst) < cobs_max_encoded(n):
        raise ProtocolError("COBS output buffer too small: %d < %d" % (len(dst), cobs_max_encoded(n)))
    code_pos = 0
    out = 1
    code = 1
    full = False                  # the last block was a full 254-byte one (code 0xFF)
    for b in src:
        if b == 0:
            dst[code_pos] = code
            code_pos = out
            out += 1
            code = 1
            full = False
        else:
            dst[out] = b
            out += 1
            code += 1
            full = False
            if code == 0xFF:
                dst[code_pos] = code
                code_pos = out
                out += 1
                code = 1
                full = True
    if full:                      # data ended right after a full block: no trailing code byte
        return out - 1
    dst[code_pos] = code
    return out


def cobs_decode_into(dst: bytearray, src) -> int:
    """COBS-decode `src` (no delimiter) into `dst` at offset 0; returns the length; CobsError if bad."""
    n = len(src)
    i = 0
    o = 0
    while i < n:
        code = src[i]
        if code == 0:
            raise CobsError("0x00 inside COBS data at offset %d" % i)
        j = i + code
        if j > n:
            raise CobsError("COBS code byte at offset %d points past the end" % i)
        k = code - 1
        if o + k > len(dst):
            raise ProtocolError("COBS output buffer too small")
        for m in range(i + 1, j):
            b = src[m]
            if b == 0:
                raise CobsError("0x00 inside COBS data at offset %d" % m)
            dst[o] = b
            o += 1
        i = j
        if code != 0xFF and i < n:
            if o >= len(dst):
                raise ProtocolError("COBS output buffer too small")
            dst[o] = 0
            o += 1
    return o


def cobs_encode(data) -> bytes:
    """COBS-encode to a new bytes object (no delimiter). Convenience, not for hot paths."""
    buf = bytearray(cobs_max_encoded(len(data)))
    n = cobs_encode_into(buf, data)
    return bytes(buf[:n])


def cobs_decode(data) -> bytes:
    """COBS-decode to a new bytes object (no delimiter). CobsError if malformed."""
    buf = bytearray(len(data))
    n = cobs_decode_into(buf, data)
    return bytes(buf[:n])


# ---- encoding ------------------------------------------------------------------------------------

_HDR = struct.Struct("<BBH")
_U16 = struct.Struct("<H")
_SETPOINT_BODY = struct.Struct("<BBHhh")   # version, type, seq, speed, curvature
_crc = binascii.crc_hqx


def _stuff_in_place(buf: bytearray, n: int) -> int:
    """COBS in place: content at buf[1:1+n] (n <= 253) -> code bytes; writes delimiter; returns length."""
    last = 0
    end = n + 1
    i = buf.find(0, 1, end)
    while i >= 0:
        buf[last] = i - last
        last = i
        i = buf.find(0, i + 1, end)
    buf[last] = end - last
    buf[end] = 0
    return n + 2


def encode_frame(buf: bytearray, msg_type: int, seq: int, payload=b"") -> int:
    """Write the complete wire frame (COBS + 0x00) of one message into `buf`; returns its length."""
    plen = len(payload)
    if plen > MAX_PAYLOAD:
        raise ProtocolError("payload of %d bytes exceeds MAX_PAYLOAD %d" % (plen, MAX_PAYLOAD))
    if len(buf) < plen + 8:
        raise ProtocolError("frame buffer too small: %d < %d" % (len(buf), plen + 8))
    try:
        _HDR.pack_into(buf, 1, PROTOCOL_VERSION, msg_type, seq & 0xFFFF)
    except struct.error as exc:
        raise ProtocolError("bad message type %r" % (msg_type,)) from exc
    if plen:
        buf[5:5 + plen] = payload
    with memoryview(buf) as mv:
        _U16.pack_into(buf, 5 + plen, _crc(mv[1:5 + plen], 0xFFFF))
    return _stuff_in_place(buf, plen + 6)


SETPOINT_WIRE_SIZE = 12


def encode_setpoint(buf: bytearray, seq: int, speed_mm_s: int, curvature_per_km: int) -> int:
    """Write a SETPOINT wire frame into `buf` (>= 12 bytes); returns 12. The loop's hot path."""
    try:
        _SETPOINT_BODY.pack_into(buf, 1, PROTOCOL_VERSION, SETPOINT, seq & 0xFFFF,
                                 speed_mm_s, curvature_per_km)
    except struct.error as exc:
        raise ProtocolError("setpoint out of int16 range: speed %r, curvature %r"
                            % (speed_mm_s, curvature_per_km)) from exc
    with memoryview(buf) as mv:
        _U16.pack_into(buf, 9, _crc(mv[1:9], 0xFFFF))
    return _stuff_in_place(buf, 10)


def frame_bytes(msg_type: int, seq: int, payload=b"") -> bytes:
    """A wire frame as new bytes (tests, tools; not for hot paths)."""
    buf = bytearray(MAX_WIRE)
    n = encode_frame(buf, msg_type, seq, payload)
    return bytes(buf[:n])


# payload builders (tools and tests; the link keeps its own preallocated buffers)
_SETPOINT = struct.Struct("<hh")
_PARAM_SET = struct.Struct("<Bf")
_PARAM_GET = struct.Struct("<B")
_MAGIC = struct.Struct("<I")


SETPOINT_LIMIT = 32767              # |speed_mm_s|, |curvature_per_km| on the wire (symmetric int16)


def _wire_int(x: float, scale: float) -> int:
    if x != x:                          # NaN: never on the wire
        return 0
    y = x * scale
    if y >= SETPOINT_LIMIT:
        return SETPOINT_LIMIT
    if y <= -SETPOINT_LIMIT:
        return -SETPOINT_LIMIT
    return int(y + 0.5) if y >= 0.0 else -int(0.5 - y)     # nearest, halves away from zero


def setpoint_units(speed_m_s: float, curvature_1pm: float) -> tuple[int, int]:
    """SI speed (m/s) and curvature (1/m, > 0 = left) -> SETPOINT wire units (mm/s, 1/km).

    Rounded to the nearest integer (halves away from zero), clamped to +-32767 (so reversing the
    sign never overflows); NaN gives 0 (callers that count bad commands test `x != x` first).
    The one conversion the loop, the simulator and tools share.
    """
    return _wire_int(speed_m_s, 1000.0), _wire_int(curvature_1pm, 1000.0)


def setpoint_payload(speed_mm_s: int, curvature_per_km: int) -> bytes:
    return _SETPOINT.pack(speed_mm_s, curvature_per_km)


def param_set_payload(pid: int, value: float) -> bytes:
    return _PARAM_SET.pack(pid, value)


def param_get_payload(pid: int) -> bytes:
    return _PARAM_GET.pack(pid)


def bootloader_payload(magic: int = BOOTLOADER_MAGIC) -> bytes:
    return _MAGIC.pack(magic)


# ---- decoding ------------------------------------------------------------------------------------

OK = "ok"
V_CRC = "crc"
V_LENGTH = "length"
V_COBS = "cobs"
V_VERSION = "version"
V_UNKNOWN = "unknown"
VERDICTS = (OK, V_CRC, V_LENGTH, V_COBS, V_VERSION, V_UNKNOWN)


class Frame:
    """One decoded frame. `payload` is a memoryview into the decoder's buffer: valid until the
    next `feed()` call (copy it with bytes() to keep it)."""
    __slots__ = ("type", "seq", "version", "payload", "_buf", "_mv", "_views")

    def __init__(self) -> None:
        self.type = 0
        self.seq = 0
        self.version = 0
        self._buf = bytearray(MAX_ENCODED)
        self._mv = memoryview(self._buf)
        # payload views by length, made once: no memoryview per frame in steady state
        self._views = [self._mv[HEADER_SIZE:HEADER_SIZE + n] for n in range(MAX_PAYLOAD + 1)]
        self.payload = self._views[0]

    def __repr__(self) -> str:
        return "Frame(type=0x%02x, seq=%d, payload=%s)" % (self.type, self.seq, bytes(self.payload).hex())


class Decoder:
    """Streaming frame decoder: feed it byte chunks of any size, iterate the frames.

    Check order per frame (at its 0x00): encoded length > 72 -> length; malformed COBS -> cobs;
    content < 6 or > 70 bytes -> length; CRC -> crc; version -> version; unknown type -> unknown;
    payload size wrong for the type -> length. Any error drops the frame (counted) and decoding
    resumes after the delimiter. Empty frames are ignored. `on_reject(verdict, frame_or_None)` is
    called for every dropped frame (the frame is filled in for `unknown`).

    Frames of one feed() use distinct records from a pool (reused across feeds), so
    `list(dec.feed(data))` is safe; the pool is capped at POOL frames per feed, after which records
    are reused in turn. Iterate each feed() to its end: bytes after an abandoned iteration are not
    consumed.
    """
    POOL = 256

    __slots__ = ("ok", "crc", "length", "cobs", "version", "unknown", "on_reject",
                 "_raw", "_rawmv", "_n", "_overflow", "_pool")

    def __init__(self, on_reject: Callable[[str, Frame | None], None] | None = None) -> None:
        self.ok = self.crc = self.length = self.cobs = self.version = self.unknown = 0
        self.on_reject = on_reject
        self._raw = bytearray(MAX_ENCODED)
        self._rawmv = memoryview(self._raw)
        self._n = 0
        self._overflow = False
        self._pool: list[Frame] = [Frame()]

    @property
    def errors(self) -> int:
        """Frames dropped for any reason (every verdict but ok)."""
        return self.crc + self.length + self.cobs + self.version + self.unknown

    def reset(self) -> None:
        """Forget a partial frame (e.g. after reopening the port); counters are kept."""
        self._n = 0
        self._overflow = False

    def counters(self) -> dict[str, int]:
        return {v: getattr(self, v) for v in VERDICTS}

    def feed(self, data) -> Iterator[Frame]:
        """Consume `data` (bytes, bytearray or memoryview) and yield each complete valid frame."""
        if isinstance(data, memoryview):
            data = data.obj if (data.contiguous and data.nbytes == len(data.obj)
                                and isinstance(data.obj, (bytes, bytearray))) else data.tobytes()
        end = len(data)
        pos = 0
        slot = 0
        pool = self._pool
        with memoryview(data) as dmv:
            while pos < end:
                z = data.find(0, pos)
                if z < 0:
                    self._append(dmv, pos, end)
                    return
                if z > pos:
                    self._append(dmv, pos, z)
                pos = z + 1
                if self._n == 0 and not self._overflow:
                    continue                    # empty frame: ignored
                if slot == len(pool):
                    if slot < self.POOL:
                        pool.append(Frame())
                    else:
                        slot = 0
                fr = pool[slot]
                if self._finish(fr):
                    slot += 1
                    yield fr

    def _append(self, dmv: memoryview, start: int, stop: int) -> None:
        if self._overflow:
            return
        n = self._n
        k = stop - start
        if n + k > MAX_ENCODED:
            self._overflow = True
            return
        self._rawmv[n:n + k] = dmv[start:stop]
        self._n = n + k

    def _reject(self, verdict: str, fr: Frame | None) -> bool:
        if self.on_reject is not None:
            self.on_reject(verdict, fr)
        return False

    def _finish(self, fr: Frame) -> bool:
        """Decode the collected frame into `fr`; count its verdict; True when it is ok."""
        n = self._n
        self._n = 0
        if self._overflow:
            self._overflow = False
            self.length += 1
            return self._reject(V_LENGTH, None)
        raw = self._raw
        rawmv = self._rawmv
        out = fr._buf
        outmv = fr._mv
        i = 0
        o = 0
        while i < n:                           # COBS decode (no 0x00 can be inside: it ended us)
            code = raw[i]
            j = i + code
            if j > n:
                self.cobs += 1
                return self._reject(V_COBS, None)
            k = code - 1
            if k:
                outmv[o:o + k] = rawmv[i + 1:j]
                o += k
            i = j
            if code != 0xFF and i < n:
                out[o] = 0
                o += 1
        if o < MIN_CONTENT or o > MAX_CONTENT:
            self.length += 1
            return self._reject(V_LENGTH, None)
        if _crc(outmv[:o - 2], 0xFFFF) != out[o - 2] | (out[o - 1] << 8):
            self.crc += 1
            return self._reject(V_CRC, None)
        if out[0] != PROTOCOL_VERSION:
            self.version += 1
            return self._reject(V_VERSION, None)
        t = out[1]
        plen = o - MIN_CONTENT
        fr.version = out[0]
        fr.type = t
        fr.seq = out[2] | (out[3] << 8)
        fr.payload = fr._views[plen]
        want = _SIZE_BY_TYPE[t]
        if want < 0:
            self.unknown += 1
            return self._reject(V_UNKNOWN, fr)
        if want != plen:
            self.length += 1
            return self._reject(V_LENGTH, None)
        self.ok += 1
        return True


# ---- typed messages (MCU -> computer), reusable records updated in place -------------------------

_HELLO = struct.Struct("<BBBBIBB")
_TELEMETRY = struct.Struct("<BBHHhhhhHIIIIIII")
_PARAM_ACK = struct.Struct("<BBf")
_FAULT = struct.Struct("<HHB")
assert _HELLO.size == 10 and _TELEMETRY.size == 44 and _PARAM_ACK.size == 6 and _FAULT.size == 5


def _check(payload, st: struct.Struct, name: str) -> None:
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
            fault_names(self.fault), self.faults, STATE_NAMES.get(self.state, self.state))


def fault_names(bits: int) -> str:
    """'COMMAND_TIMEOUT|ESTOP' for a fault bit set ('-' when none)."""
    names = [name for bit, name in FAULT_NAMES.items() if bits & bit]
    rest = bits & ~sum(FAULT_NAMES)
    if rest:
        names.append("0x%04x" % rest)
    return "|".join(names) or "-"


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
