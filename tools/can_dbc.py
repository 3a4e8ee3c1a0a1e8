#!/usr/bin/env python3
"""Write the CAN mapping (docs/protocol.md "CAN mapping", firmware/can_map.py) as a DBC file.

    python tools/can_dbc.py [--node N] [-o docs/ains.dbc]

docs/ains.dbc is this output for node 1 (the default `[link] node_id`); for another node id write
your own (`--node 2 -o ains_node2.dbc`): the ids are `node << 5 | msg`. tests/test_can_dbc.py checks
the shipped file against this generator and decodes live MCU traffic with it (cantools) against
our own decoder, so the signal table below cannot drift from the wire format.
"""
from __future__ import annotations

import argparse
import struct
import sys
from pathlib import Path

if __package__ in (None, ""):  # run as a script: make the repository importable
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from firmware import can_map as M  # noqa: E402
from firmware import protocol as P  # noqa: E402

COMPUTER, MCU = "COMPUTER", "MCU"
SEQ = ("seq", "H", "", "")        # the sender's sequence number (the request's, in an answer)
FAULT_BITS = ", ".join("0x%04X %s" % kv for kv in sorted(P.FAULT_NAMES.items()))

# Per CAN message: (msg number, name, sender, signals); a signal is (name, struct code, unit, comment)
# in payload order. The layouts are those of firmware/protocol/messages.py, split as can_map.py does.
MESSAGES = (
    (P.SETPOINT, "SETPOINT", COMPUTER, (SEQ, ("speed_mm_s", "h", "mm/s", "signed speed"),
                                        ("curvature_per_km", "h", "1/km", "path curvature, > 0 = left"))),
    (P.ARM, "ARM", COMPUTER, (SEQ,)),
    (P.DISARM, "DISARM", COMPUTER, (SEQ,)),
    (P.ESTOP, "ESTOP", COMPUTER, (SEQ,)),
    (P.CLEAR_FAULTS, "CLEAR_FAULTS", COMPUTER, (SEQ,)),
    (P.PARAM_SET, "PARAM_SET", COMPUTER, (SEQ, ("param_id", "B", "", ""), ("value", "f", "", ""))),
    (P.PARAM_GET, "PARAM_GET", COMPUTER, (SEQ, ("param_id", "B", "", ""))),
    (P.HELLO_REQUEST, "HELLO_REQUEST", COMPUTER, (SEQ,)),
    (P.ENTER_BOOTLOADER, "ENTER_BOOTLOADER", COMPUTER, (SEQ, ("magic", "I", "", "0x544F4F42 ('BOOT')"))),
    (M.HEARTBEAT, "HEARTBEAT", MCU, (("protocol_version", "B", "", ""), ("state", "B", "", "MCU state"),
                                     ("faults", "H", "", "latched fault bits: " + FAULT_BITS),
                                     ("tec", "B", "", "CAN transmit error counter"),
                                     ("rec", "B", "", "CAN receive error counter"),
                                     ("bus_off_count", "H", "", ""))),
    (M.HELLO, "HELLO", MCU, (SEQ, ("protocol_version", "B", "", ""), ("fw_major", "B", "", ""),
                             ("fw_minor", "B", "", ""), ("fw_patch", "B", "", ""),
                             ("board", "B", "", ""), ("drive_type", "B", "", "0 differential, 1 ackermann"))),
    (M.HELLO_BUILD, "HELLO_BUILD", MCU, (SEQ, ("build_id", "I", "", "completes the HELLO of the same seq"),)),
    (M.PARAM_ACK, "PARAM_ACK", MCU, (SEQ, ("param_id", "B", "", ""), ("status", "B", "", ""),
                                     ("value", "f", "", "the value after the request"))),
    (M.FAULT, "FAULT", MCU, (SEQ, ("fault", "H", "", "the bit raised: " + FAULT_BITS),
                             ("faults", "H", "", "all latched bits"),
                             ("state", "B", "", "MCU state"))),
    (M.TEL_STATE, "TEL_STATE", MCU, (SEQ, ("state", "B", "", "MCU state"), ("flags", "B", "", ""),
                                     ("faults", "H", "", "latched fault bits: " + FAULT_BITS),
                                     ("last_seq", "H", "", "seq of the last SETPOINT taken"))),
    (M.TEL_MOTION, "TEL_MOTION", MCU, (("wheel_left_mm_s", "h", "mm/s", ""), ("wheel_right_mm_s", "h", "mm/s", ""),
                                       ("out_a", "h", "", "left duty permille / servo us"),
                                       ("out_b", "h", "", "right duty permille / ESC us"))),
    (M.TEL_POWER, "TEL_POWER", MCU, (("battery_mv", "H", "mV", ""), ("uptime_ms", "I", "ms", ""))),
    (M.TEL_RX, "TEL_RX", MCU, (("frames_ok", "I", "", ""), ("crc_errors", "I", "", ""))),
    (M.TEL_ERRORS, "TEL_ERRORS", MCU, (("length_errors", "I", "", ""), ("unknown_types", "I", "", ""))),
    (M.TEL_SAFETY, "TEL_SAFETY", MCU, (("stale_seq", "I", "", ""), ("watchdog_trips", "I", "", ""))),
)

# value tables: signal name -> {value: name}
VALUES = {
    "state": P.MCU_STATE_NAMES,
    "board": P.BOARD_NAMES,
    "status": P.ACK_NAMES,
    "param_id": {pid: p.name for pid, p in P.PARAMS.items()},
}


def _signal(name: str, code: str, start: int, unit: str, receiver: str) -> str:
    bits = struct.calcsize("<" + code) * 8
    signed = code in "hif"
    if code == "f":
        lo, hi = "-3.4e+38", "3.4e+38"
    elif signed:
        lo, hi = str(-(1 << (bits - 1))), str((1 << (bits - 1)) - 1)
    else:
        lo, hi = "0", str((1 << bits) - 1)
    return (' SG_ %s : %d|%d@1%s (1,0) [%s|%s] "%s" %s'
            % (name, start, bits, "-" if signed else "+", lo, hi, unit, receiver))


def dbc_text(node: int = 1) -> str:
    """The DBC of one node's frames (little-endian signals at their byte offsets)."""
    if not M.NODE_MIN <= node <= M.NODE_MAX:
        raise ValueError("node id %d outside %d..%d" % (node, M.NODE_MIN, M.NODE_MAX))
    out = ['VERSION "ains-can-1"', "", "NS_ :", "    CM_", "    VAL_", "    SIG_VALTYPE_", "",
           "BS_:", "", "BU_: %s %s" % (COMPUTER, MCU), ""]
    comments, values, floats = [], [], []
    for msg, name, sender, signals in MESSAGES:
        fid = M.can_id(node, msg)
        dlc = sum(struct.calcsize("<" + code) for _, code, _, _ in signals)
        out.append("BO_ %d %s: %d %s" % (fid, name, dlc, sender))
        receiver = MCU if sender == COMPUTER else COMPUTER
        start = 0
        for sig, code, unit, comment in signals:
            out.append(_signal(sig, code, start, unit, receiver))
            if comment:
                comments.append('CM_ SG_ %d %s "%s";' % (fid, sig, comment))
            if sig in VALUES:
                values.append("VAL_ %d %s %s ;" % (fid, sig, " ".join(
                    '%d "%s"' % kv for kv in sorted(VALUES[sig].items(), reverse=True))))
            if code == "f":
                floats.append("SIG_VALTYPE_ %d %s : 1;" % (fid, sig))
            start += struct.calcsize("<" + code) * 8
        out.append("")
    out.append('CM_ "AINS vehicle <-> MCU over classic CAN, node %d: id = node << 5 | msg '
               '(docs/protocol.md, CAN mapping); seq = the sender\'s sequence number (the request\'s in an '
               'answer). Written by tools/can_dbc.py.";' % node)
    return "\n".join(out + comments + [""] + values + [""] + floats) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="can_dbc.py", description=__doc__.split("\n\n")[0])
    ap.add_argument("--node", type=int, default=1, help="the MCU's node id (default 1)")
    ap.add_argument("-o", "--output", help="file to write (default: stdout)")
    args = ap.parse_args(argv)
    try:
        text = dbc_text(args.node)
    except ValueError as exc:
        print("can_dbc.py: error: --node: %s" % exc, file=sys.stderr)
        return 2
    if args.output:
        Path(args.output).write_text(text)
    else:
        sys.stdout.write(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
