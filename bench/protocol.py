"""Wire-format figures: SETPOINT size on the wire, Python decoder throughput, setpoint encode time."""
from __future__ import annotations

import statistics
import time

from firmware import protocol as P


def _telemetry_stream(frames: int) -> bytes:
    t = P.Telemetry()
    out = bytearray()
    for i in range(frames):
        t.state, t.last_seq, t.uptime_ms = 1, i & 0xFFFF, 20 * i
        t.wheel_left_mm_s, t.wheel_right_mm_s, t.out_a, t.out_b = 498, 502, 310, -305
        t.battery_mv, t.frames_ok = 11900, i
        out += P.frame_bytes(P.TELEMETRY, i & 0xFFFF, t.encode())
    return bytes(out)


def decoder_mb_s(stream: bytes, chunk: int = 4096, repeats: int = 5) -> float:
    """Best of `repeats`: MB/s through Decoder.feed in `chunk`-byte reads, typed-decoding each frame."""
    best = float("inf")
    rec = P.Telemetry()
    for _ in range(repeats):
        dec = P.Decoder()
        t0 = time.perf_counter()
        for i in range(0, len(stream), chunk):
            for fr in dec.feed(stream[i:i + chunk]):
                rec.decode(fr.payload)
        best = min(best, time.perf_counter() - t0)
    return len(stream) / best / 1e6


def encode_setpoint_us(n: int = 20000, batches: int = 15) -> float:
    """Median over batches of the mean time of one encode_setpoint, microseconds."""
    buf = bytearray(P.MAX_WIRE)
    enc = P.encode_setpoint
    per = []
    for _ in range(batches):
        t0 = time.perf_counter()
        for i in range(n):
            enc(buf, i & 0xFFFF, 500, -120)
        per.append((time.perf_counter() - t0) / n * 1e6)
    return statistics.median(per)


def measure() -> dict[str, float | int]:
    buf = bytearray(P.MAX_WIRE)
    frames = 20000
    stream = _telemetry_stream(frames)
    mb_s = decoder_mb_s(stream)
    return {
        "setpoint_wire_bytes": P.encode_setpoint(buf, 0, 500, 0),
        "telemetry_wire_bytes": len(P.frame_bytes(P.TELEMETRY, 1, P.Telemetry().encode())),
        "py_decoder_mb_s": round(mb_s, 3),
        "py_decoder_frames_per_s": round(mb_s * 1e6 / (len(stream) / frames)),
        "py_encode_setpoint_us": round(encode_setpoint_us(), 3),
    }


if __name__ == "__main__":
    for k, v in measure().items():
        print(k, v)
