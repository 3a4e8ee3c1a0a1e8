"""UART backend of the MCU link: COBS frames over any pyserial port or URL.

`[link] port` is a device path (/dev/ttyAMA0, /dev/ttyUSB0, a pty symlink from the simulator) or a
pyserial URL (socket://host:port, spy://..., loop://). Reads and writes never block the loop: the
port is opened with timeout=0, reads take what is waiting, and writes to a plain device go straight
to its non-blocking file descriptor (pyserial's own write, which honours `write_timeout`, is only
used for URLs and for the rest of a frame the kernel could not take at once).
"""
from __future__ import annotations

import errno
import os
import select
import time

import serial

from firmware import protocol as P
from firmware.hal.link import Link, LinkError

# A frame the kernel cannot take within this long means the far end stopped reading: the link is
# treated as lost (and reopened) rather than stalling the loop's tick.
WRITE_TIMEOUT_S = 0.05
READ_CHUNK = 4096
MAX_READS_PER_POLL = 8
_HANGUP = select.POLLHUP | select.POLLERR | select.POLLNVAL

# Why a port would not open, by errno. tools/stm32boot/port.py words its own open errors (its tests
# and its busy-retry match them, and tools/ may import only firmware.protocol), so it keeps them.
_REASONS = {
    errno.ENOENT: "no such port (device not present or unplugged)",
    errno.ENODEV: "no such device",
    errno.ENXIO: "no such device (nothing behind the port)",
    errno.EACCES: "permission denied (is the user in the dialout group?)",
    errno.EPERM: "permission denied",
    errno.EBUSY: "busy: another program has the port open",
    errno.EAGAIN: "busy: another program has the port open (locked)",
    errno.ENOTTY: "not a serial port",
    errno.EISDIR: "is a directory, not a serial port",
}


# Modem lines while the port is the link. The flashing adapter of docs/flash.md drives RTS -> BOOT0
# and DTR -> NRST, its pins active-low (asserted = low). pyserial asserts both by default, which
# holds such an MCU in reset; the link keeps DTR released (NRST high: running) and RTS asserted
# (BOOT0 low: the application boots on the next reset), as tools/stm32boot does when it finishes.
LINK_DTR = False
LINK_RTS = True


def serial_port(url: str, baud: int, **kwargs) -> serial.SerialBase:
    """An unopened pyserial port (device or URL) with the link's DTR/RTS levels, applied by open()."""
    ser = serial.serial_for_url(url, baudrate=baud, do_not_open=True, **kwargs)
    ser.dtr = LINK_DTR
    ser.rts = LINK_RTS
    return ser


def open_serial(url: str, baud: int, **kwargs) -> serial.SerialBase:
    """serial_port(), opened: the lines take their levels as the port opens (no reset pulse)."""
    ser = serial_port(url, baud, **kwargs)
    ser.open()
    return ser


def _errno_of(exc: BaseException | None) -> int | None:
    """The errno behind an exception, looking through pyserial's wrapping (termios.error too)."""
    seen = 0
    while exc is not None and seen < 4:
        code = getattr(exc, "errno", None)
        if code is None and exc.args and isinstance(exc.args[0], int):
            code = exc.args[0]
        if code is not None:
            return code
        exc = exc.__cause__ or exc.__context__
        seen += 1
    return None


def _reason(exc: BaseException) -> str:
    code = _errno_of(exc)
    if code in _REASONS:
        return _REASONS[code]
    text = str(exc)
    if code is not None and code > 0 and not isinstance(exc, ValueError):
        return os.strerror(code).lower()
    if "exclusively lock" in text:
        return _REASONS[errno.EAGAIN]
    if isinstance(exc, ValueError):
        return text                                   # bad URL scheme or baud rate: pyserial's words
    cause = getattr(exc, "strerror", None)
    return cause or text or type(exc).__name__


class SerialLink(Link):
    """The MCU link over a UART (pyserial)."""

    kind = "serial"
    IO_ERRORS = (OSError,)          # serial.SerialException is an OSError

    def __init__(self, cfg, clock_ns=time.monotonic_ns) -> None:
        super().__init__(cfg, clock_ns)
        self.port = cfg.port
        self.baud = cfg.baud
        self._ser: serial.SerialBase | None = None
        self._fd = -1                   # the posix fd when the port is a plain device
        self._poller: select.poll | None = None
        self._txbuf = bytearray(P.MAX_WIRE)
        self._txmv = memoryview(self._txbuf)
        self._sp_views = [self._txmv[:n] for n in range(P.MAX_WIRE + 1)]
        self.decoder = P.Decoder()
        self._dec_errors = 0

    # ---- hooks ---------------------------------------------------------------------------------

    def _open(self) -> None:
        try:
            ser = open_serial(self.port, self.baud, timeout=0, write_timeout=WRITE_TIMEOUT_S,
                              exclusive=True)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise LinkError("%s: %s" % (self.port, _reason(exc))) from exc
        self._ser = ser
        self._fd = ser.fd if type(ser) is serial.Serial and getattr(ser, "fd", None) is not None else -1
        if self._fd >= 0:
            self._poller = select.poll()
            self._poller.register(self._fd, select.POLLIN | select.POLLHUP | select.POLLERR)
        self.decoder.reset()
        # lead with a delimiter: ends whatever partial frame the MCU may hold (protocol.md)
        self._txbuf[0] = 0
        try:
            self._write(1)
        except OSError as exc:
            self._close()
            raise LinkError("%s: %s" % (self.port, _reason(exc))) from exc
        self.counters.tx_bytes += 1

    def _close(self) -> None:
        ser, self._ser, self._fd, self._poller = self._ser, None, -1, None
        if ser is not None:
            try:
                ser.close()
            except Exception:
                pass

    def _send(self, msg_type: int, seq: int, payload) -> int:
        # one encoding for every type: the payload arrives packed (SETPOINT included)
        n = P.encode_frame(self._txbuf, msg_type, seq, payload)
        self._write(n)
        return n

    def _write(self, n: int) -> None:
        fd = self._fd
        if fd >= 0:
            try:
                done = os.write(fd, self._sp_views[n])
            except BlockingIOError:
                done = 0
            if done == n:
                return
            self._ser.write(self._txmv[done:n])      # the rest, bounded by write_timeout
        else:
            self._ser.write(self._sp_views[n])

    def _receive(self, handler) -> None:
        fd = self._fd
        for _ in range(MAX_READS_PER_POLL):
            if fd >= 0:
                try:
                    data = os.read(fd, READ_CHUNK)
                except BlockingIOError:
                    break
                if not data:
                    # pyserial sets VMIN=0, so an empty read is "nothing waiting" -- unless the
                    # descriptor reports a hang-up: then the far end is gone (pty master closed,
                    # USB adapter unplugged)
                    for _fd, events in self._poller.poll(0):
                        if events & _HANGUP:
                            raise OSError(errno.EIO, "port closed by the other end (hang-up)")
                    break
            else:
                ser = self._ser
                waiting = ser.in_waiting
                if not waiting:
                    break
                data = ser.read(min(waiting, READ_CHUNK))
            for fr in self.decoder.feed(data):
                handler(fr.type, fr.seq, fr.payload)
            errors = self.decoder.errors
            if errors != self._dec_errors:
                self._rx_error(errors - self._dec_errors)
                self._dec_errors = errors
            if len(data) < READ_CHUNK:
                break
