"""Generate tests/vectors/frames.txt: the shared wire-format vectors for the C and Python suites.

Run `.venv/bin/python tests/vectors/make_vectors.py` (writes the file) or with `--check` (exit 1 when
the checked-in file differs). The frames are built and judged here by a deliberately naive reference
implementation of docs/protocol.md (lists of ints, no buffers), independent of firmware/protocol/,
so the vectors test that module instead of echoing it.

Line format: `<verdict> <type> <seq> <payload_hex> <wire_hex>`; `-` for type/seq/payload when the
verdict is crc, length, cobs or version; wire_hex ends with the 00 delimiter.
"""
from __future__ import annotations

import binascii
import struct
import sys
from pathlib import Path

OUT = Path(__file__).with_name("frames.txt")

VERSION = 1
SIZES = {0x01: 4, 0x02: 0, 0x03: 0, 0x04: 0, 0x05: 0, 0x06: 5, 0x07: 1, 0x08: 0, 0x09: 4,
         0x81: 10, 0x82: 44, 0x83: 6, 0x84: 5}


def crc(data: bytes) -> int:
    return binascii.crc_hqx(bytes(data), 0xFFFF)


def cobs(data: bytes) -> list[int]:
    """Textbook COBS (Wikipedia's examples): runs of at most 254, no code after a final full block."""
    out: list[int] = []
    segs = (bytes(data) + b"\x00").split(b"\x00")[:-1]
    for i, seg in enumerate(segs):
        while len(seg) >= 254:
            out += [255] + list(seg[:254])
            seg = seg[254:]
            if not seg and i == len(segs) - 1:
                return out
        out += [len(seg) + 1] + list(seg)
    return out


def content(msg_type: int, seq: int, payload: bytes, version: int = VERSION) -> bytes:
    body = bytes([version, msg_type]) + struct.pack("<H", seq) + payload
    return body + struct.pack("<H", crc(body))


def wire(msg_type: int, seq: int, payload: bytes = b"", version: int = VERSION) -> bytes:
    return bytes(cobs(content(msg_type, seq, payload, version)) + [0])


def judge(raw: bytes):
    """Reference receiver for one frame (no delimiter): (verdict, type, seq, payload)."""
    if len(raw) > 72:
        return ("length", None, None, None)
    dec: list[int] = []
    i = 0
    while i < len(raw):
        code = raw[i]
        if code == 0 or i + code > len(raw) or 0 in raw[i + 1:i + code]:
            return ("cobs", None, None, None)
        dec += list(raw[i + 1:i + code])
        i += code
        if code != 255 and i < len(raw):
            dec.append(0)
    if len(dec) < 6 or len(dec) > 70:
        return ("length", None, None, None)
    if crc(bytes(dec[:-2])) != dec[-2] | dec[-1] << 8:
        return ("crc", None, None, None)
    if dec[0] != VERSION:
        return ("version", None, None, None)
    t, seq, payload = dec[1], dec[2] | dec[3] << 8, bytes(dec[4:-2])
    if t not in SIZES:
        return ("unknown", t, seq, payload)
    if SIZES[t] != len(payload):
        return ("length", None, None, None)
    return ("ok", t, seq, payload)


def judge_wire(w: bytes):
    """The one verdict of a vector's wire bytes (leading empty frames are ignored)."""
    assert w.endswith(b"\x00") and w.count(0) >= 1
    frames = [f for f in w[:-1].split(b"\x00") if f]
    assert len(frames) == 1, "a vector must hold exactly one non-empty frame"
    return judge(frames[0])


def flip(w: bytes, index: int, bit: int) -> bytes:
    b = bytearray(w)
    b[index] ^= 1 << bit
    return bytes(b)


def telemetry(**f) -> bytes:
    order = ["state", "flags", "faults", "last_seq", "wl", "wr", "out_a", "out_b", "battery_mv",
             "uptime_ms", "frames_ok", "crc_errors", "length_errors", "unknown_types",
             "stale_seq", "watchdog_trips"]
    return struct.pack("<BBHHhhhhHIIIIIII", *(f.get(k, 0) for k in order))


def vectors():
    """(comment, expected verdict, wire) in file order."""
    v: list[tuple[str, str, bytes]] = []

    def ok(comment, t, seq, payload=b""):
        v.append((comment, "ok", wire(t, seq, payload)))

    # ---- computer -> MCU
    ok("SETPOINT seq 0, all-zero payload", 0x01, 0, struct.pack("<hh", 0, 0))
    ok("SETPOINT 500 mm/s straight", 0x01, 1, struct.pack("<hh", 500, 0))
    ok("SETPOINT seq 256 (0x00 in seq), reverse, right turn", 0x01, 256, struct.pack("<hh", -500, -1000))
    ok("SETPOINT seq 65535, int16 extremes", 0x01, 65535, struct.pack("<hh", 32767, -32768))
    ok("SETPOINT seq 4660, left turn", 0x01, 0x1234, struct.pack("<hh", 250, 2000))
    ok("ARM", 0x02, 2)
    ok("ARM seq 65535", 0x02, 65535)
    ok("DISARM", 0x03, 3)
    ok("ESTOP seq 0", 0x04, 0)
    ok("CLEAR_FAULTS", 0x05, 5)
    ok("PARAM_SET cmd_timeout_ms 250", 0x06, 6, struct.pack("<Bf", 1, 250.0))
    ok("PARAM_SET wheel_kp 0.8", 0x06, 7, struct.pack("<Bf", 5, 0.8))
    ok("PARAM_SET servo_trim_us -20", 0x06, 65535, struct.pack("<Bf", 13, -20.0))
    ok("PARAM_GET accel", 0x07, 8, struct.pack("<B", 2))
    ok("HELLO_REQUEST", 0x08, 9)
    ok("HELLO_REQUEST seq 0", 0x08, 0)
    ok("ENTER_BOOTLOADER with the magic", 0x09, 10, struct.pack("<I", 0x544F4F42))
    ok("ENTER_BOOTLOADER wrong magic (valid frame; the MCU refuses it)", 0x09, 11, struct.pack("<I", 0))
    # ---- MCU -> computer
    ok("HELLO host board, fw 1.0.0", 0x81, 0, struct.pack("<BBBBIBB", 1, 1, 0, 0, 0xDEADBEEF, 0, 0))
    ok("HELLO stm32f405 ackermann", 0x81, 65535, struct.pack("<BBBBIBB", 1, 0, 3, 12, 0x00010203, 1, 1))
    ok("TELEMETRY all zero", 0x82, 0, telemetry())
    ok("TELEMETRY armed, driving", 0x82, 1234, telemetry(
        state=1, flags=1, faults=0, last_seq=4321, wl=498, wr=502, out_a=312, out_b=-315,
        battery_mv=12000, uptime_ms=123456, frames_ok=6000, crc_errors=2, length_errors=1,
        unknown_types=3, stale_seq=4, watchdog_trips=0))
    ok("TELEMETRY fault, all fields large", 0x82, 65535, telemetry(
        state=3, flags=3, faults=0x0021, last_seq=65535, wl=-32768, wr=32767, out_a=-1000,
        out_b=1000, battery_mv=65535, uptime_ms=0xFFFFFFFF, frames_ok=0x01020304,
        crc_errors=0xFFFFFFFF, length_errors=0x80000000, unknown_types=0x7FFFFFFF,
        stale_seq=0x00FF00FF, watchdog_trips=7))
    ok("PARAM_ACK ok", 0x83, 6, struct.pack("<BBf", 1, 0, 250.0))
    ok("PARAM_ACK out of range", 0x83, 7, struct.pack("<BBf", 2, 2, 3000.0))
    ok("FAULT command timeout", 0x84, 77, struct.pack("<HHB", 0x0001, 0x0001, 3))
    ok("FAULT estop", 0x84, 0, struct.pack("<HHB", 0x0002, 0x0003, 4))
    v.append(("leading 0x00 flushes nothing, then a SETPOINT", "ok",
              b"\x00" + wire(0x01, 42, struct.pack("<hh", 100, -100))))
    v.append(("two leading 0x00 (empty frames are ignored), then ARM", "ok", b"\x00\x00" + wire(0x02, 43)))
    # ---- unknown types (valid frames)
    v.append(("unknown type 0x00", "unknown", wire(0x00, 1)))
    v.append(("unknown type 0x7f with a payload", "unknown", wire(0x7F, 2, b"\x01\x00\x02")))
    v.append(("unknown type 0x85", "unknown", wire(0x85, 3, b"\x00")))
    v.append(("unknown type 0xff, max-size payload (64 bytes with zeros)", "unknown",
              wire(0xFF, 65535, bytes((i * 7) & 0xFF for i in range(64)))))
    v.append(("unknown type 0x40, max-size payload, no zeros (70-byte COBS run)", "unknown",
              wire(0x40, 0x0101, bytes(range(1, 65)))))
    # ---- crc
    sp = wire(0x01, 100, struct.pack("<hh", 500, 0))
    v.append(("SETPOINT, one payload bit flipped", "crc", flip(sp, 5, 0)))
    v.append(("SETPOINT, one crc bit flipped", "crc", flip(sp, len(sp) - 2, 7)))
    body = bytes([1, 0x01]) + struct.pack("<H", 101) + struct.pack("<hh", 500, 0)
    v.append(("SETPOINT, crc stored big-endian", "crc", bytes(cobs(body + struct.pack(">H", crc(body))) + [0])))
    tm = wire(0x82, 5, telemetry(state=1, uptime_ms=1000, frames_ok=10, battery_mv=12000))
    v.append(("TELEMETRY, one bit flipped in uptime", "crc", flip(tm, 20, 3)))
    # ---- length
    v.append(("truncated: content of 4 bytes (< 6)", "length", bytes(cobs(content(0x01, 1, b"")[:4]) + [0])))
    v.append(("truncated: content of 5 bytes", "length", bytes(cobs(bytes([1, 2, 3, 0, 5])) + [0])))
    v.append(("truncated: a single byte frame", "length", bytes([0x01, 0x00])))
    v.append(("oversized: 100 non-zero bytes before the delimiter", "length", bytes([0x55] * 100 + [0])))
    v.append(("oversized: 65-byte payload (content 71)", "length", wire(0x7E, 9, bytes(range(1, 66)))))
    v.append(("SETPOINT with a 3-byte payload", "length", wire(0x01, 12, b"\x10\x00\x00")))
    v.append(("SETPOINT with a 5-byte payload", "length", wire(0x01, 13, b"\x10\x00\x00\x00\x01")))
    v.append(("ARM with a 1-byte payload", "length", wire(0x02, 14, b"\x00")))
    v.append(("TELEMETRY with 43 bytes", "length", wire(0x82, 15, telemetry()[:43])))
    v.append(("HELLO with 11 bytes", "length", wire(0x81, 16, bytes(11))))
    v.append(("PARAM_SET with 4 bytes", "length", wire(0x06, 17, b"\x01\x00\x00\x80")))
    # ---- cobs
    v.append(("code byte points past the end", "cobs", bytes([0x05, 0x01, 0x02, 0x00])))
    v.append(("SETPOINT cut short before its delimiter", "cobs", sp[:5] + b"\x00"))
    v.append(("a 70-byte block (fills the content buffer), then a code byte past the end", "cobs",
              bytes([0x47] + [0x11] * 70 + [0x05, 0x00])))
    v.append(("last code byte points past the end", "cobs",
              bytes([0x03, 0x01, 0x02, 0x09, 0xAA, 0x00])))
    # ---- version
    v.append(("version 2, valid crc", "version", wire(0x01, 19, struct.pack("<hh", 1, 1), version=2)))
    v.append(("version 0, valid crc", "version", wire(0x08, 20, b"", version=0)))
    v.append(("version 255 TELEMETRY", "version", wire(0x82, 21, telemetry(), version=255)))
    return v


def render() -> str:
    lines = [
        "# AINS wire-format test vectors (generated by tests/vectors/make_vectors.py; do not edit).",
        "# <verdict> <type> <seq> <payload_hex> <wire_hex>",
        "# verdict: ok crc length cobs version unknown; type 0xNN; seq decimal; '-' = empty / n.a.",
        "# wire_hex: the bytes fed to a fresh decoder, ending with the 00 delimiter.",
    ]
    for comment, want, w in vectors():
        verdict, t, seq, payload = judge_wire(w)
        if verdict != want:
            raise SystemExit("vector %r: reference says %s, meant %s" % (comment, verdict, want))
        lines.append("# " + comment)
        if verdict in ("ok", "unknown"):
            fields = ["0x%02x" % t, str(seq), payload.hex() or "-"]
        else:
            fields = ["-", "-", "-"]
        lines.append(" ".join([verdict] + fields + [w.hex()]))
    return "\n".join(lines) + "\n"


def main(argv: list[str]) -> int:
    text = render()
    if "--check" in argv:
        if OUT.read_text() != text:
            print("%s: out of date; run %s" % (OUT, Path(__file__).name), file=sys.stderr)
            return 1
        return 0
    OUT.write_text(text)
    print("wrote %s (%d vectors)" % (OUT, sum(1 for ln in text.splitlines() if not ln.startswith("#"))))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
