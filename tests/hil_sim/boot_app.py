"""A stand-in for our application on the simulated chip, just enough of the MCU protocol
(docs/protocol.md) to be told to jump to the ROM bootloader: it sends TELEMETRY at 50 Hz as the
real program does in every state (so a flasher must cope with chatter on the line), answers
HELLO_REQUEST, and returns on ENTER_BOOTLOADER with the right magic while DISARMED. Started
`armed`, it first needs a DISARM, then spends STOP_S ramping down (STOPPING) before it is DISARMED.
Other frames are ignored, as the real program ignores commands it refuses."""
from __future__ import annotations

import struct
import sys
import time

from firmware import protocol as p
from tests.hil_sim.boot_link import BootLink

TELEMETRY_HZ = 50
STOP_S = 0.5
# 30.975 V: every telemetry frame then carries 0x79 and 0x1F, the ROM's ACK and NACK, verbatim
# (COBS only rewrites 0x00), so a flasher that takes chatter for an answer is caught.
BATTERY_MV = 0x791F


def run_app(link: BootLink, log: bool = True, telemetry_hz: float = TELEMETRY_HZ,
            armed: bool = False) -> None:
    """Serve frames until ENTER_BOOTLOADER arrives, then return (the jump to 0x1FFF0000)."""
    decoder = p.Decoder()
    hello = p.Hello()
    hello.protocol_version, hello.fw_minor, hello.board = p.PROTOCOL_VERSION, 1, 1  # stm32f405
    telem = p.Telemetry()
    telem.state = p.STATE_ARMED if armed else p.STATE_DISARMED
    telem.battery_mv = BATTERY_MV
    stopped_at = 0.0
    t0 = time.monotonic()
    next_telem = t0
    seq = 0
    if log:
        print("bootloader: application running (MCU protocol)", file=sys.stderr, flush=True)
    while True:
        now = time.monotonic()
        if telem.state == p.STATE_STOPPING and now >= stopped_at:
            telem.state = p.STATE_DISARMED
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
            elif frame.type == p.DISARM and telem.state == p.STATE_ARMED:
                telem.state, stopped_at = p.STATE_STOPPING, time.monotonic() + STOP_S
            elif frame.type == p.ENTER_BOOTLOADER:
                (magic,) = struct.unpack("<I", bytes(frame.payload))
                if telem.state != p.STATE_DISARMED:
                    if log:
                        print("bootloader: ENTER_BOOTLOADER refused in state %s"
                              % p.MCU_STATE_NAMES[telem.state], file=sys.stderr, flush=True)
                elif magic == p.BOOTLOADER_MAGIC:
                    if log:
                        print("bootloader: ENTER_BOOTLOADER: jumping to the ROM", file=sys.stderr,
                              flush=True)
                    return
