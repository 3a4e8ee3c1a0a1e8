"""Frames: header, CRC-16/CCITT-FALSE, the allocation-free frame builders and the streaming Decoder.

Mirror of mcu/protocol.c. A frame is COBS(version:u8 type:u8 seq:u16 payload crc16:u16) 0x00.
Hot paths write into caller-owned `bytearray`s (`encode_frame`, `encode_setpoint`) and the
`Decoder` reuses its buffers and `Frame` records, so a steady stream allocates nothing that
outlives a call.
"""
from __future__ import annotations

import binascii
import struct
from typing import Callable, Iterator

from firmware.protocol.cobs import cobs_stuff_in_place, cobs_unstuff_into
from firmware.protocol.errors import ProtocolError
from firmware.protocol.messages import SETPOINT, SIZE_BY_TYPE

__all__ = ["PROTOCOL_VERSION", "HEADER_SIZE", "CRC_SIZE", "MAX_PAYLOAD", "MIN_CONTENT",
           "MAX_CONTENT", "MAX_ENCODED", "MAX_WIRE", "DELIMITER", "SETPOINT_WIRE_SIZE", "crc16",
           "encode_frame", "encode_setpoint", "frame_bytes", "OK", "V_CRC", "V_LENGTH", "V_COBS",
           "V_VERSION", "V_UNKNOWN", "VERDICTS", "Frame", "Decoder"]

PROTOCOL_VERSION = 1
HEADER_SIZE = 4                    # version:u8 type:u8 seq:u16
CRC_SIZE = 2
MAX_PAYLOAD = 64
MIN_CONTENT = HEADER_SIZE + CRC_SIZE                 # 6
MAX_CONTENT = HEADER_SIZE + MAX_PAYLOAD + CRC_SIZE   # 70
MAX_ENCODED = MAX_CONTENT + 2      # buffer for one encoded frame: COBS needs 71 (70 + 1), one spare
MAX_WIRE = 73                      # encoded frame (<= 72) + the 0x00 delimiter
DELIMITER = 0
SETPOINT_WIRE_SIZE = 12

_HDR = struct.Struct("<BBH")
_U16 = struct.Struct("<H")
_SETPOINT_BODY = struct.Struct("<BBHhh")   # version, type, seq, speed, curvature
_crc = binascii.crc_hqx


def crc16(data) -> int:
    """CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF); check('123456789') = 0x29B1."""
    return binascii.crc_hqx(data, 0xFFFF)


# ---- encoding ------------------------------------------------------------------------------------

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
    return cobs_stuff_in_place(buf, plen + 6)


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
    return cobs_stuff_in_place(buf, 10)


def frame_bytes(msg_type: int, seq: int, payload=b"") -> bytes:
    """A wire frame as new bytes (tests, tools; not for hot paths)."""
    buf = bytearray(MAX_WIRE)
    n = encode_frame(buf, msg_type, seq, payload)
    return bytes(buf[:n])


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
        """Frames counted per verdict."""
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
        """Collect encoded bytes of the frame in progress (an overlong frame only sets a flag)."""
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
        out = fr._buf
        outmv = fr._mv
        o = cobs_unstuff_into(outmv, self._rawmv, n)   # no 0x00 inside: it ended the frame
        if o == -1:
            self.cobs += 1
            return self._reject(V_COBS, None)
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
        want = SIZE_BY_TYPE[t]
        if want < 0:
            self.unknown += 1
            return self._reject(V_UNKNOWN, fr)
        if want != plen:
            self.length += 1
            return self._reject(V_LENGTH, None)
        self.ok += 1
        return True
