"""The CAN mapping of the MCU wire protocol (docs/protocol.md, "CAN mapping"); mirror of mcu/can_map.c.

11-bit identifiers `node_id << 5 | msg`, little-endian payloads of at most 8 bytes. Every
computer->MCU frame carries `seq:u16` first and then the UART payload; MCU->computer messages that
do not fit one frame (HELLO: 2 frames, TELEMETRY: 6) are reassembled here into the UART payload, so
the link base class sees the same (type, seq, payload) messages as from the serial backend.
"""
from __future__ import annotations

import struct
from typing import Callable

from firmware import protocol as P

MSG_BITS = 5
MSG_MASK = 0x1F
NODE_MASK = 0x7E0                 # acceptance mask over the 11-bit id: the node bits
NODE_MIN, NODE_MAX = 1, 15
CAN_ERR_BUSOFF = 0x40             # SocketCAN error class bit in an error frame's id

HEARTBEAT = 0x10
HELLO = 0x11
HELLO_BUILD = 0x12
PARAM_ACK = 0x13
FAULT = 0x14
TEL_STATE = 0x15
TEL_MOTION = 0x16
TEL_POWER = 0x17
TEL_RX = 0x18
TEL_ERRORS = 0x19
TEL_SAFETY = 0x1A
HEARTBEAT_MS = 100

# computer -> MCU: msg number = UART type, DLC = 2 (seq) + the UART payload size
CMD_DLC = {t: 2 + P.SIZE_BY_TYPE[t] for t in (
    P.SETPOINT, P.ARM, P.DISARM, P.ESTOP, P.CLEAR_FAULTS, P.PARAM_SET, P.PARAM_GET,
    P.HELLO_REQUEST, P.ENTER_BOOTLOADER)}

# TELEMETRY parts in order: (msg, offset in the 44-byte payload, size); the first also carries seq
TEL_PARTS = ((TEL_STATE, 0, 6), (TEL_MOTION, 6, 8), (TEL_POWER, 14, 6), (TEL_RX, 20, 8),
             (TEL_ERRORS, 28, 8), (TEL_SAFETY, 36, 8))
RX_DLC = {HEARTBEAT: 8, HELLO: 8, HELLO_BUILD: 6, PARAM_ACK: 8, FAULT: 7, TEL_STATE: 8,
          TEL_MOTION: 8, TEL_POWER: 6, TEL_RX: 8, TEL_ERRORS: 8, TEL_SAFETY: 8}

_U16 = struct.Struct("<H")
_HEARTBEAT = struct.Struct("<BBHBBH")


def can_id(node: int, msg: int) -> int:
    return (node << MSG_BITS) | msg


def acceptance_filter(node: int) -> dict:
    """The python-can filter for one node's frames (hardware / kernel filter where supported)."""
    return {"can_id": node << MSG_BITS, "can_mask": NODE_MASK, "extended": False}


def encode_cmd_into(buf: bytearray, msg_type: int, seq: int, payload) -> int:
    """Computer -> MCU: fill buf with the frame's data (seq + payload); return its DLC."""
    dlc = CMD_DLC.get(msg_type)
    if dlc is None or len(payload) != dlc - 2:
        raise ValueError("message type 0x%02X with %d payload bytes has no CAN form" % (msg_type, len(payload)))
    _U16.pack_into(buf, 0, seq)
    buf[2:dlc] = payload
    return dlc


def encode_cmd(node: int, msg_type: int, seq: int, payload=b"") -> tuple[int, bytes]:
    """(arbitration id, data) of one computer -> MCU message (tests, tools)."""
    buf = bytearray(8)
    n = encode_cmd_into(buf, msg_type, seq, payload)
    return can_id(node, msg_type), bytes(buf[:n])


def encode_mcu(node: int, msg_type: int, seq: int, payload) -> list[tuple[int, bytes]]:
    """MCU -> computer frames of one message (what mcu/can_map.c sends; tests and fakes)."""
    p = bytes(payload)
    s = _U16.pack(seq)
    if len(p) != P.SIZE_BY_TYPE[msg_type]:
        raise ValueError("payload length %d wrong for type 0x%02X" % (len(p), msg_type))
    if msg_type == P.HELLO:
        return [(can_id(node, HELLO), s + p[0:4] + p[8:10]), (can_id(node, HELLO_BUILD), s + p[4:8])]
    if msg_type == P.PARAM_ACK:
        return [(can_id(node, PARAM_ACK), s + p)]
    if msg_type == P.FAULT:
        return [(can_id(node, FAULT), s + p)]
    if msg_type == P.TELEMETRY:
        out = []
        for msg, off, size in TEL_PARTS:
            out.append((can_id(node, msg), (s if msg == TEL_STATE else b"") + p[off:off + size]))
        return out
    raise ValueError("type 0x%02X is not sent by the MCU" % msg_type)


def heartbeat_data(state: int, faults: int, tec: int = 0, rec: int = 0, bus_offs: int = 0,
                   version: int = P.PROTOCOL_VERSION) -> bytes:
    return _HEARTBEAT.pack(version, state, faults, tec, rec, bus_offs)


class Heartbeat:
    """The MCU's HEARTBEAT (every 100 ms): node alive, state, faults and CAN error counters."""
    __slots__ = ("protocol_version", "state", "faults", "tec", "rec", "bus_off_count")

    def __init__(self) -> None:
        self.protocol_version = self.state = self.faults = 0
        self.tec = self.rec = self.bus_off_count = 0

    def decode(self, data) -> "Heartbeat":
        (self.protocol_version, self.state, self.faults, self.tec, self.rec,
         self.bus_off_count) = _HEARTBEAT.unpack_from(data)
        return self

    def __repr__(self) -> str:
        return "Heartbeat(v%d %s faults=0x%04X tec=%d rec=%d bus_off=%d)" % (
            self.protocol_version, P.MCU_STATE_NAMES.get(self.state, self.state), self.faults,
            self.tec, self.rec, self.bus_off_count)


# Assembler verdicts of one frame
OK = 0            # consumed (a message may have been delivered)
IGNORED = 1       # extended / remote / another node / a computer->MCU frame: not counted
UNKNOWN = 2       # unknown message number: counted
LENGTH = 3        # DLC wrong: counted, dropped
INCOMPLETE = 4    # a multi-frame message lost a part: counted once, dropped

_WAIT, _COLLECT, _DONE = 0, 1, 2
_TEL_INDEX = {msg: i for i, (msg, _off, _size) in enumerate(TEL_PARTS)}


class Assembler:
    """Computer side: judge MCU frames of one node and rebuild UART-form messages (allocation-free).

    `feed()` calls handler(msg_type, seq, payload memoryview) for each complete message and returns
    the frame's verdict; `errors` counts frames dropped (UNKNOWN, LENGTH, INCOMPLETE).
    """
    __slots__ = ("node", "errors", "ignored", "heartbeat", "heartbeats", "_tel", "_tel_mv",
                 "_tel_state", "_tel_next", "_tel_seq", "_hello", "_hello_mv", "_hello_seq",
                 "_pl", "_pl_mv", "_ack_mv", "_fault_mv")

    def __init__(self, node: int) -> None:
        self.node = node
        self.errors = 0
        self.ignored = 0
        self.heartbeat = Heartbeat()
        self.heartbeats = 0
        self._tel = bytearray(P.SIZE_BY_TYPE[P.TELEMETRY])
        self._tel_mv = memoryview(self._tel)
        self._hello = bytearray(P.SIZE_BY_TYPE[P.HELLO])
        self._hello_mv = memoryview(self._hello)
        self._pl = bytearray(8)
        self._pl_mv = memoryview(self._pl)
        self._ack_mv = self._pl_mv[:P.SIZE_BY_TYPE[P.PARAM_ACK]]
        self._fault_mv = self._pl_mv[:P.SIZE_BY_TYPE[P.FAULT]]
        self.reset()

    def reset(self) -> None:
        """Forget partial messages (on open): joining mid-group is not an error."""
        self._tel_state = _WAIT
        self._tel_next = 0
        self._tel_seq = 0
        self._hello_seq = -1

    def feed(self, arb_id: int, extended: bool, remote: bool, data,
             handler: Callable[[int, int, memoryview], None]) -> int:
        if extended or remote or (arb_id >> MSG_BITS) != self.node or arb_id > 0x7FF:
            self.ignored += 1
            return IGNORED
        msg = arb_id & MSG_MASK
        want = RX_DLC.get(msg)
        if want is None:
            if msg in CMD_DLC:              # another tool commanding our node: not our business
                self.ignored += 1
                return IGNORED
            self.errors += 1
            return UNKNOWN
        if len(data) != want:
            self.errors += 1
            if msg in _TEL_INDEX:
                self._tel_state = _WAIT
            return LENGTH
        i = _TEL_INDEX.get(msg)
        if i is not None:
            return self._tel_part(i, data, handler)
        if msg == HEARTBEAT:
            self.heartbeat.decode(data)
            self.heartbeats += 1
        elif msg == HELLO:
            self._hello_seq = _U16.unpack_from(data)[0]
            self._hello[0:4] = data[2:6]
            self._hello[8:10] = data[6:8]
        elif msg == HELLO_BUILD:
            seq = _U16.unpack_from(data)[0]
            if self._hello_seq < 0:
                return OK                   # its HELLO came before we listened
            if seq != self._hello_seq:
                self._hello_seq = -1
                self.errors += 1
                return INCOMPLETE
            self._hello[4:8] = data[2:6]
            self._hello_seq = -1
            handler(P.HELLO, seq, self._hello_mv)
        elif msg == PARAM_ACK:
            self._pl[0:6] = data[2:8]
            handler(P.PARAM_ACK, _U16.unpack_from(data)[0], self._ack_mv)
        elif msg == FAULT:
            self._pl[0:5] = data[2:7]
            handler(P.FAULT, _U16.unpack_from(data)[0], self._fault_mv)
        return OK

    def _tel_part(self, i: int, data, handler) -> int:
        if i == 0:
            broken = self._tel_state == _COLLECT
            self._tel_seq = _U16.unpack_from(data)[0]
            self._tel[0:6] = data[2:8]
            self._tel_state = _COLLECT
            self._tel_next = 1
            if broken:                      # the previous group lost its tail
                self.errors += 1
                return INCOMPLETE
            return OK
        state = self._tel_state
        if state == _WAIT:
            return OK                       # joined mid-group, or after a counted loss
        if state == _DONE or i != self._tel_next:
            self._tel_state = _WAIT         # a part lost (or repeated): count the group once
            self.errors += 1
            return INCOMPLETE
        _msg, off, size = TEL_PARTS[i]
        self._tel[off:off + size] = data
        self._tel_next = i + 1
        if i == len(TEL_PARTS) - 1:
            self._tel_state = _DONE
            handler(P.TELEMETRY, self._tel_seq, self._tel_mv)
        return OK
