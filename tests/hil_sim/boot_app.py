"""A stand-in for our application on the simulated chip, just enough of the MCU protocol
(docs/protocol.md) to be told to jump to the ROM bootloader: it stays DISARMED, sends TELEMETRY at
50 Hz as the real program does in every state (so a flasher must cope with chatter on the line),
answers HELLO_REQUEST, and returns on ENTER_BOOTLOADER with the right magic. Other frames are
ignored, as the real program ignores commands it refuses."""
from __future__ import annotations

import struct
import sys
import time

from firmware import protocol as p
from tests.hil_sim.boot_link import BootLink

TELEMETRY_HZ = 50


def run_app(link: BootLink, log: bool = True, telemetry_hz: float = TELEMETRY_HZ) -> None:
    """Serve frames until ENTER_BOOTLOADER arrives, then return (the jump to 0x1FFF0000)."""
    decoder = p.Decoder()
    hello = p.Hello()
    hello.protocol_version, hello.fw_minor, hello.board = p.PROTOCOL_VERSION, 1, 1  # stm32f405
    telem = p.Telemetry()
    telem.state, telem.battery_mv = p.STATE_DISARMED, 12000
    t0 = time.monotonic()
    next_telem = t0
    seq = 0
    if log:
        print("bootloader: application running (MCU protocol)", file=sys.stderr, flush=True)
    while True:
        now = time.monotonic()
        if telemetry_hz and now >= next_telem:
            telem.uptime_ms = int((now - t0) * 1000) & 0xFFFFFFFF
            link.write_lossy(p.frame_bytes(p.TELEMETRY, seq, telem.encode()))
            seq = (seq + 1) & 0xFFFF
            next_telem += 1.0 / telemetry_hz
        wait = max(0.0, next_telem - time.monotonic()) if telemetry_hz else None
        for frame in decoder.feed(link.read_some(wait)):
            telem.frames_ok += 1
            if frame.type == p.HELLO_REQUEST:
                link.write(p.frame_bytes(p.HELLO, seq, hello.encode()))
                seq = (seq + 1) & 0xFFFF
            elif frame.type == p.ENTER_BOOTLOADER:
                (magic,) = struct.unpack("<I", bytes(frame.payload))
                if magic == p.BOOTLOADER_MAGIC:
                    if log:
                        print("bootloader: ENTER_BOOTLOADER: jumping to the ROM", file=sys.stderr,
                              flush=True)
                    return
