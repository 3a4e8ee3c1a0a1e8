"""Write the seed corpus for fuzz_frames (mcu/fuzz/corpus/): short programs in the target's input
format that arm, drive, time out, set parameters and feed the shared vectors. Run from the repo root."""
import struct
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
from firmware import protocol as P  # noqa: E402

OUT = Path(__file__).with_name("corpus")


def frame(t, seq, payload=b""):
    return bytes([1, t]) + struct.pack("<H", seq) + bytes([len(payload)]) + payload


def ticks(n):
    return bytes([2, n - 1])


def plant(da, db, mv=12000):
    return bytes([3]) + struct.pack("<hhH", da, db, mv)


def raw(data):
    out = b""
    for i in range(0, len(data), 255):
        chunk = data[i:i + 255]
        out += bytes([0, len(chunk)]) + chunk
    return out


seeds = {
    "arm_drive_timeout": b"\x00" + frame(P.ARM, 1) + b"".join(
        frame(P.SETPOINT, 2 + k, P.setpoint_payload(800, 500)) + ticks(10) + plant(30, 34)
        for k in range(20)) + ticks(255) + ticks(255),
    "estop_clear_arm": b"\x00" + frame(P.ARM, 1) + frame(P.SETPOINT, 2, P.setpoint_payload(300, 0))
        + ticks(50) + frame(P.ESTOP, 3) + ticks(5) + frame(P.CLEAR_FAULTS, 4) + frame(P.ARM, 5),
    "params": b"\x00" + b"".join(frame(P.PARAM_SET, k, P.param_set_payload(k % 20, v))
                                 for k, v in enumerate([250, 1e9, -1, float("nan"), 0.5, 3000, 2, 1]))
        + frame(P.PARAM_GET, 99, P.param_get_payload(7)),
    "ackermann": b"\x01" + frame(P.ARM, 1) + b"".join(
        frame(P.SETPOINT, 2 + k, P.setpoint_payload(1200, -3000)) + ticks(10) for k in range(10)),
    "undervoltage": b"\x00" + frame(P.PARAM_SET, 1, P.param_set_payload(18, 11000))
        + plant(0, 0, 9000) + ticks(100) + frame(P.CLEAR_FAULTS, 2) + plant(0, 0, 12000) + ticks(2)
        + frame(P.CLEAR_FAULTS, 3),
    "iwdg_boot_bootloader": b"\x02" + frame(P.ARM, 1) + frame(P.CLEAR_FAULTS, 2)
        + frame(P.ENTER_BOOTLOADER, 3, P.bootloader_payload()),
    "vectors": b"\x00" + raw(b"".join(bytes.fromhex(l.split()[-1]) for l in
                                      (Path(__file__).resolve().parents[2] / "tests/vectors/frames.txt")
                                      .read_text().splitlines() if l and not l.startswith("#"))),
}

OUT.mkdir(exist_ok=True)
for name, data in seeds.items():
    (OUT / name).write_bytes(data)
print("wrote %d seeds to %s" % (len(seeds), OUT))
