"""The link proxy: the simulated UART between the vehicle computer and the MCU, with the link faults
inside it (as ArduPilot's SITL UART drops bytes on purpose)."""
from __future__ import annotations

import fcntl
import os
import select
import struct
import termios
import time
import tty
from pathlib import Path

import numpy as np

PROXY_WAIT_S = 3.0              # how long the proxy waits for bytes the computer said it wrote
SETTLE_WAIT_S = 1.0             # ...and for its own writes to become readable on the computer's side


def open_tty(path: str, baud: int | None = None) -> int:
    """A serial port (or pty) raw and non-blocking, at `baud` if given (a USB adapter's speed)."""
    fd = os.open(path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
    try:
        tty.setraw(fd, termios.TCSANOW)     # no flush: the MCU's boot bytes are counted
        if baud is not None:
            attrs = termios.tcgetattr(fd)
            attrs[4] = attrs[5] = getattr(termios, "B%d" % baud)
            termios.tcsetattr(fd, termios.TCSANOW, attrs)
    except BaseException:
        os.close(fd)
        raise
    return fd


class LinkProxy:
    """Sits between the computer's UART and the MCU's: forwards and counts bytes, delays the
    computer's bytes by its processing time, and injects the link faults (cut, loss, corruption).

    The computer opens `path` (a pty of ours); we hold the MCU's pty (`mcu_path`). Knowing how many
    bytes the computer wrote (its link counter), `pump_to_mcu` reads exactly that many before the
    MCU steps, and `to_mcu` is the MCU's `link_rx_total`. The other way the same: knowing how many
    bytes the MCU wrote (PLANT_OUT `uart_tx_total`), `pump_from_mcu` reads exactly those, and
    `settle()` waits until what it wrote to the computer is readable there (a pty hands bytes over
    asynchronously: a loaded machine could otherwise show the computer a telemetry frame a tick
    late). Both directions counted, a lockstep run is deterministic.
    """

    def __init__(self, mcu_path: str, workdir: Path, faults, seed: int, delay_us: int = 0,
                 baud: int | None = None) -> None:
        self.faults = faults
        self.rng = np.random.default_rng(seed + 23)
        self.delay_us = delay_us
        self.mcu_fd = self._open_mcu(mcu_path, baud)
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        os.set_blocking(self.master, False)
        self.path = workdir / "computer_uart"
        if self.path.is_symlink() or self.path.exists():
            self.path.unlink()
        self.path.symlink_to(os.ttyname(self.slave))
        self.from_computer = 0
        self.to_mcu = 0
        self.from_mcu = 0
        self._written = 0                # bytes written to the computer since read_done()
        self._unread = 0                 # bytes the computer had not read at read_done()
        self._inq = bytearray(4)
        self.dropped = 0
        self.corrupted = 0
        self.queue: list[tuple[int, bytes]] = []

    def _open_mcu(self, mcu_path: str, baud: int | None) -> int:
        """The MCU's side: a pty or serial port (a subclass may connect elsewhere)."""
        return open_tty(mcu_path, baud)

    def _filter(self, data: bytes, t_s: float) -> bytes:
        f = self.faults
        if f.link_cut_at(t_s):
            self.dropped += len(data)
            return b""
        if not (f.loss or f.corrupt):
            return data
        buf = np.frombuffer(data, np.uint8).copy()
        if f.corrupt:
            hit = self.rng.random(len(buf)) < f.corrupt
            if hit.any():
                bits = self.rng.integers(0, 8, int(hit.sum()))
                buf[hit] ^= (1 << bits).astype(np.uint8)
                self.corrupted += int(hit.sum())
        if f.loss:
            keep = self.rng.random(len(buf)) >= f.loss
            self.dropped += int((~keep).sum())
            buf = buf[keep]
        return buf.tobytes()

    def pump_to_mcu(self, t_us: int, expect_total: int, exact: bool = False) -> None:
        """Read what the computer wrote (at least `expect_total` bytes in all), release what is due.
        `exact`: expect_total is all it wrote (lockstep), so with that many read there is no read."""
        deadline = None
        while not (exact and self.from_computer >= expect_total):
            try:
                chunk = os.read(self.master, 65536)
            except BlockingIOError:
                chunk = b""
            except OSError:          # the computer closed its end (EIO): nothing to read
                chunk = b""
            if chunk:
                self.from_computer += len(chunk)
                self.queue.append((t_us + self.delay_us, chunk))
                continue
            if self.from_computer >= expect_total:
                break
            if deadline is None:
                deadline = time.monotonic() + PROXY_WAIT_S
            elif time.monotonic() > deadline:
                raise RuntimeError(f"link proxy: the computer reported {expect_total} bytes written, "
                                   f"only {self.from_computer} arrived within {PROXY_WAIT_S:g} s")
            select.select([self.master], [], [], 0.01)
        while self.queue and self.queue[0][0] <= t_us:
            _, chunk = self.queue.pop(0)
            out = self._filter(chunk, t_us * 1e-6)
            while out:
                try:
                    n = os.write(self.mcu_fd, out)
                except BlockingIOError:
                    time.sleep(0.0005)
                    continue
                self.to_mcu += n
                out = out[n:]

    def pump_from_mcu(self, t_us: int, mcu_tx_total: int | None = None) -> None:
        """MCU -> computer: telemetry and answers, cut with the link, otherwise passed through.
        With `mcu_tx_total` (the MCU's UART byte count, u32) read until that many arrived."""
        deadline = None
        while True:
            if mcu_tx_total is not None and not 0 < (mcu_tx_total - self.from_mcu) & 0xFFFFFFFF < 1 << 31:
                return                   # all there: no read needed to find out
            try:
                chunk = os.read(self.mcu_fd, 65536)
            except (BlockingIOError, OSError):
                chunk = b""
            if not chunk:
                if mcu_tx_total is None:
                    return
                if deadline is None:
                    deadline = time.monotonic() + PROXY_WAIT_S
                elif time.monotonic() > deadline:
                    raise RuntimeError(f"link proxy: the MCU reported {mcu_tx_total} bytes written, "
                                       f"only {self.from_mcu} arrived within {PROXY_WAIT_S:g} s")
                select.select([self.mcu_fd], [], [], 0.01)
                continue
            self.from_mcu += len(chunk)
            if self.faults.link_cut_at(t_us * 1e-6):
                continue
            try:
                self._written += os.write(self.master, chunk)
            except (BlockingIOError, OSError):
                pass                     # the computer is not reading: a real UART drops too

    def _readable(self) -> int:
        """Bytes waiting on the computer's side of its pty."""
        fcntl.ioctl(self.slave, termios.FIONREAD, self._inq)
        return struct.unpack("i", self._inq)[0]

    def read_done(self) -> None:
        """The computer had its look at the link (its tick ended): count what it left unread."""
        self._unread = self._readable()
        self._written = 0

    def settle(self) -> None:
        """Before the computer looks: wait until every byte written to it since is readable."""
        if not self._written:
            return
        want, deadline = self._unread + self._written, time.monotonic() + SETTLE_WAIT_S
        while self._readable() < want and time.monotonic() < deadline:
            time.sleep(0.00005)

    def close(self) -> None:
        for fd in (self.mcu_fd, self.master, self.slave):
            try:
                os.close(fd)
            except OSError:
                pass
        try:
            self.path.unlink()
        except OSError:
            pass


def link_keys(link: str, port) -> dict:
    """`[link]` keys for the computer's side: the UART, or CAN through python-can's slcan backend
    (the proxy forwards the slcan ASCII bytes between the computer's pty and the MCU's slcan pty)."""
    if link == "can":
        return {"kind": "can", "interface": "slcan", "channel": str(port)}
    return {"kind": "serial", "port": str(port)}
