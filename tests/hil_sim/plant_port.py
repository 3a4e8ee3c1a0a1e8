"""The framed plant port of the STM32 boards (QEMU's USART2, a real board's USART2 in the `hil`
build): COBS(record | CRC-16) 0x00 records, PLANT_IN to the MCU, PLANT_OUT from it (docs/qemu.md).

`FramedPlantMcu` is the runner side every such MCU shares, over one byte stream: a thread reads
PLANT_OUT continuously (QEMU stalls the guest when its serial output is not read; a board's USART
would overrun the adapter), and PLANT_IN keeps only the newest values: a record is written only when
the previous one has left (the stream's send queue is empty: TIOCOUTQ on a socket or a tty) and a
newer one replaces a record still waiting (`plant_in_coalesced`); the latest is repeated every
`keepalive_s` (the firmware latches PLANT_LOST after 500 ms of silence). A runner provides the
stream: `_plant_fd` (for the queue), `_plant_recv(timeout_s)` (bytes, b"" on timeout, None when
closed) and `_plant_send(frame)`.
"""
from __future__ import annotations

import array
import binascii
import fcntl
import struct
import termios
import threading
import time
from pathlib import Path

from tests.hil_sim.mcu_process import McuError, McuProcess
from tests.hil_sim.mcu_runner import PLANT_IN, PLANT_OUT, PLANT_OUTPUTS, PLANT_STEP, PlantOut

_CRC = struct.Struct("<H")
# PLANT_IN with the STM32 boards' use of the last reserved word: hold_ms (offset 28, 0 = run free)
PLANT_IN_QEMU = struct.Struct("<B3xiiH2xQII")
assert PLANT_IN_QEMU.size == PLANT_IN.size


def plant_frame(record: bytes) -> bytes:
    """A plant-port record on the wire: COBS(record | CRC-16/CCITT-FALSE LE) 0x00."""
    from firmware.protocol import cobs_encode
    return cobs_encode(record + _CRC.pack(binascii.crc_hqx(record, 0xFFFF))) + b"\x00"


def plant_unframe(encoded: bytes, size: int) -> bytes | None:
    """The record inside one COBS frame (delimiter removed), or None if length or CRC is wrong."""
    from firmware.protocol import ProtocolError, cobs_decode
    try:
        raw = cobs_decode(encoded)
    except ProtocolError:
        return None
    if len(raw) != size + 2 or binascii.crc_hqx(raw[:size], 0xFFFF) != _CRC.unpack_from(raw, size)[0]:
        return None
    return raw[:size]


class FramedPlantMcu(McuProcess):
    """An MCU in realtime behind the framed plant port (see the module docstring)."""

    def __init__(self, workdir: Path, start_timeout: float, keepalive_s: float) -> None:
        super().__init__(workdir, start_timeout)
        self.keepalive_s = keepalive_s
        self.plant_out_count = 0          # PLANT_OUT records received
        self.plant_bad_frames = 0         # frames with a wrong length or CRC
        self.plant_in_sent = 0            # PLANT_IN records written (keepalives included)
        self.plant_in_coalesced = 0       # PLANT_IN replaced by a newer one before it was written
        self._pending_in: bytes | None = None
        self._last_in: bytes | None = None
        self._send_lock = threading.Lock()
        self._lock = threading.Lock()
        self._latest: PlantOut | None = None
        self._latest_at = 0.0
        self._fresh = False
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # ---- the stream (a runner's hooks) -------------------------------------------------------

    def _plant_fd(self) -> int | None:
        raise NotImplementedError

    def _plant_recv(self, timeout_s: float) -> bytes | None:
        raise NotImplementedError

    def _plant_send(self, frame: bytes) -> None:
        raise NotImplementedError

    # ---- the reader thread ----------------------------------------------------------------------

    def _start_plant(self) -> None:
        self._thread = threading.Thread(target=self._plant_loop, name="mcu-plant", daemon=True)
        self._thread.start()

    def _stop_plant_thread(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)
            self._thread = None

    def _plant_loop(self) -> None:
        """Read PLANT_OUT records as they come; repeat the last PLANT_IN every keepalive_s."""
        pending = b""
        next_keepalive = time.monotonic() + self.keepalive_s
        while not self._stop.is_set():
            try:
                chunk = self._plant_recv(0.002)
            except OSError:
                return
            if chunk is None:
                return                         # the MCU went away
            pending += chunk
            if b"\x00" in pending:
                *frames, pending = pending.split(b"\x00")
                self._take_frames(frames)
            now = time.monotonic()
            keepalive = now >= next_keepalive
            if keepalive:
                next_keepalive = now + self.keepalive_s
            with self._send_lock:
                try:
                    self._flush_in(keepalive)
                except (McuError, OSError):
                    return

    def _take_frames(self, frames: list[bytes]) -> None:
        newest = None
        for enc in frames:
            rec = plant_unframe(enc, PLANT_OUT.size) if enc else None
            if rec is None or rec[0] != PLANT_OUTPUTS:
                self.plant_bad_frames += enc != b""
                continue
            newest = rec
            self.plant_out_count += 1
        if newest is not None:
            kind, state, faults, out_a, out_b, _flags, t = PLANT_OUT.unpack(newest)
            with self._lock:
                self._latest = PlantOut(state=state, faults=faults, out_a=out_a, out_b=out_b, time_us=t)
                self._latest_at = time.monotonic()
                self._fresh = True

    # ---- the plant port ----------------------------------------------------------------------

    def step(self, time_us: int, enc_a: int, enc_b: int, battery_mv: int = 12000,
             link_rx_total: int = 0) -> PlantOut:
        raise McuError("this MCU runs in realtime only: use send_plant()/latest(), not step()")

    def send_plant(self, enc_a: int, enc_b: int, battery_mv: int = 12000, time_us: int | None = None,
                   hold_ms: int = 0) -> None:
        """Update the encoder counts and battery voltage the MCU reads (repeated as a keepalive).

        `time_us` is when the counts were true, on any clock that runs at the MCU's rate (the firmware
        estimates the offset): the simulator's time in the MCU's clock, or by default the wall clock
        (right for a plant integrated in wall time). `hold_ms` != 0 lets the MCU's clock run up to
        that millisecond and stop there until a later record moves it on (docs/qemu.md)."""
        if self._plant_fd() is None:
            raise McuError("MCU not started")
        t_us = time.monotonic_ns() // 1000 if time_us is None else time_us
        frame = plant_frame(PLANT_IN_QEMU.pack(PLANT_STEP, enc_a, enc_b, battery_mv, t_us, 0, hold_ms))
        with self._send_lock:
            self._last_in = frame
            if self._pending_in is not None:
                self.plant_in_coalesced += 1
            self._pending_in = frame
            self._flush_in()

    def stop_plant(self) -> None:
        """Stop sending PLANT_IN (the keepalive too): a simulator that went silent."""
        with self._send_lock:
            self._last_in = None
            self._pending_in = None

    def _queued(self) -> int:
        """Bytes written to the plant stream that the MCU side has not taken yet."""
        buf = array.array("i", [0])
        fcntl.ioctl(self._plant_fd(), termios.TIOCOUTQ, buf)
        return buf[0]

    def _flush_in(self, keepalive: bool = False) -> None:
        """Write the pending PLANT_IN (or, for a keepalive, the last one) if the MCU took the previous."""
        frame = self._pending_in or (self._last_in if keepalive else None)
        if frame is None or self._queued() > 0:
            return
        self._pending_in = None
        self.plant_in_sent += 1
        self._plant_send(frame)

    def latest(self) -> PlantOut | None:
        """The newest PLANT_OUT received since the last call, or None if none arrived."""
        with self._lock:
            if not self._fresh:
                return None
            self._fresh = False
            return self._latest

    def last_tick_us(self) -> int | None:
        """The MCU clock of the newest PLANT_OUT (its last control tick), or None before the first."""
        with self._lock:
            return None if self._latest is None else self._latest.time_us
