"""A real STM32F405 board running the `hil` build (`make -C mcu hil`), on two serial ports: the link
(USART1) at `port`, the plant port (USART2) at `plant_port` (docs/hil.md "With your board").

    with BoardMcu(tmp_path, "/dev/ttyUSB0", "/dev/ttyUSB1") as mcu:   # waits for its PLANT_OUT
        mcu.send_plant(0, 0, hold_ms=1)                                # as QemuMcu (plant_port.py)

There is no process to start: `start()` opens the plant port raw at PLANT_BAUD and waits for the
board's PLANT_OUT (one per 1 kHz control tick, whether armed or not), so an unflashed, unpowered or
miswired board is one line at start; the link port is opened by the link proxy like any MCU's.
QEMU with both USARTs on ptys (`-serial pty -serial pty`) is the same board to this runner.
"""
from __future__ import annotations

import os
import select
import time
from pathlib import Path

from tests.hil_sim.link_proxy import open_tty
from tests.hil_sim.mcu_process import McuError
from tests.hil_sim.plant_port import FramedPlantMcu

PLANT_BAUD = 921600          # mcu/board/netduinoplus2.c, the hil build's USART2
LINK_WRITE_S = 1.0           # a PLANT_IN that cannot be written within this: the port is stuck


class BoardMcu(FramedPlantMcu):
    """The hil build on a board (see the module docstring)."""

    def __init__(self, workdir: Path, port: str, plant_port: str, *, plant_baud: int = PLANT_BAUD,
                 start_timeout: float = 5.0, keepalive_s: float = 0.02) -> None:
        super().__init__(workdir, start_timeout, keepalive_s)
        self.link_path = port
        self.can_path: str | None = None
        self.plant_port = plant_port
        self.plant_baud = plant_baud
        self._fd: int | None = None

    def _ready(self) -> None:
        try:
            self._fd = open_tty(self.plant_port, self.plant_baud)
        except OSError as exc:
            raise McuError("--plant-port %s: %s" % (self.plant_port, exc.strerror or exc)) from None
        self._start_plant()
        deadline = time.monotonic() + self.start_timeout
        while self.last_tick_us() is None:
            if time.monotonic() > deadline or not self.running():
                raise McuError("no PLANT_OUT on %s within %g s: is the board flashed with the hil build "
                               "(make -C mcu hil), powered, and its USART2 (PA2/PA3) on this port?"
                               % (self.plant_port, self.start_timeout))
            time.sleep(0.005)

    def _before_end(self) -> None:
        self._stop_plant_thread()

    def _after_end(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None

    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    # ---- the plant stream: a serial port (plant_port.FramedPlantMcu) -------------------------

    def _plant_fd(self) -> int | None:
        return self._fd

    def _plant_recv(self, timeout_s: float) -> bytes | None:
        if not select.select([self._fd], [], [], timeout_s)[0]:
            return b""
        try:
            return os.read(self._fd, 65536) or None
        except BlockingIOError:
            return b""

    def _plant_send(self, frame: bytes) -> None:
        deadline = time.monotonic() + LINK_WRITE_S
        while frame:
            try:
                frame = frame[os.write(self._fd, frame):]
            except BlockingIOError:
                if time.monotonic() > deadline:
                    raise McuError("--plant-port %s does not take input" % self.plant_port) from None
                select.select([], [self._fd], [], 0.01)
            except OSError as exc:
                raise McuError("--plant-port %s: %s" % (self.plant_port, exc.strerror)) from exc
