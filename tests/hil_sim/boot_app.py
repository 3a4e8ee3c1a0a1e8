"""A stand-in for our application on the simulated chip, just enough of the MCU protocol
(docs/protocol.md) to be told to jump to the ROM bootloader: DISARMED, answers HELLO_REQUEST,
and returns on ENTER_BOOTLOADER with the right magic (other frames are ignored, as the real
program ignores commands it refuses)."""
from __future__ import annotations

import struct
import sys

from firmware import protocol as p
from tests.hil_sim.boot_link import BootLink

_HELLO = struct.Struct("<BBBBIBB")


def run_app(link: BootLink, log: bool = True) -> None:
    """Serve frames until ENTER_BOOTLOADER arrives, then return (the jump to 0x1FFF0000)."""
    decoder = p.Decoder()
    seq = 0
    if log:
        print("bootloader: application running (MCU protocol)", file=sys.stderr, flush=True)
    while True:
        for frame in decoder.feed(link.read_some()):
            if frame.type == p.HELLO_REQUEST:
                payload = _HELLO.pack(p.PROTOCOL_VERSION, 0, 1, 0, 0x5350_4F4F, 1,  # board 1 = stm32f405
                                      p.DRIVE_DIFFERENTIAL)
                link.write(b"\x00" + p.frame_bytes(p.HELLO, seq, payload))
                seq = (seq + 1) & 0xFFFF
            elif frame.type == p.ENTER_BOOTLOADER:
                (magic,) = struct.unpack("<I", bytes(frame.payload))
                if magic == p.BOOTLOADER_MAGIC:
                    if log:
                        print("bootloader: ENTER_BOOTLOADER: jumping to the ROM", file=sys.stderr,
                              flush=True)
                    return
