"""The serial line to the bootloader (pyserial): opening with clear errors, exact reads against a
deadline, and the modem lines.

pyserial's own timeout is set once to a short poll: changing it per read would reconfigure the
port (a tcsetattr, and on USB adapters a control transfer) for every ACK. A read still returns as
soon as its bytes are there, so the poll only bounds how late a deadline is noticed.
"""
from __future__ import annotations

import errno
import os
import stat
import time

import serial

try:
    import termios
    _TERMIOS_ERROR: tuple = (termios.error,)
except ImportError:          # not POSIX: pyserial raises its own errors there
    _TERMIOS_ERROR = ()

from tools.stm32boot.errors import BootTimeout, PortError

POLL_S = 0.02
BUSY_RETRY_S = 1.0
PARITIES = ("auto", "even", "none")
PTY_MAJORS = range(136, 144)      # Linux: Unix98 pseudo-terminal slaves (/dev/pts/N)


def is_pty(name: str) -> bool:
    """True when `name` (or the symlink's target) is a pseudo-terminal, which carries no parity."""
    try:
        st = os.stat(name)
    except (OSError, ValueError):
        return False                 # a pyserial URL, or nothing there (open says which)
    return stat.S_ISCHR(st.st_mode) and os.major(st.st_rdev) in PTY_MAJORS


def resolve_parity(parity: str, name: str) -> str:
    """`auto`: the ROM's 8E1 on a serial port, 8N1 on a pty (the bootloader simulator)."""
    if parity != "auto":
        return parity
    return "none" if is_pty(name) else "even"


class Port:
    def __init__(self, name: str, baud: int, parity: str) -> None:
        self.name = name
        self.baud = baud
        self.parity = parity
        # Seconds one byte takes on the wire (start + 8 data + parity + stop).
        self.byte_time = (11 if parity == "even" else 10) / baud
        self._ser: serial.Serial | None = None

    def open(self, rts: bool | None = None, dtr: bool | None = None) -> None:
        """Open the port; `rts`/`dtr` are applied as it opens (no glitch on reset wiring).
        A port found busy is retried for a moment: programs such as ModemManager briefly probe
        newly plugged adapters."""
        deadline = time.monotonic() + BUSY_RETRY_S
        while True:
            try:
                self._open_once(rts, dtr)
                return
            except PortError as exc:
                if "is busy" not in str(exc) or time.monotonic() >= deadline:
                    raise
                time.sleep(0.1)

    def _open_once(self, rts: bool | None, dtr: bool | None) -> None:
        try:
            ser = serial.serial_for_url(
                self.name, do_not_open=True, baudrate=self.baud, bytesize=8, stopbits=1,
                parity=serial.PARITY_EVEN if self.parity == "even" else serial.PARITY_NONE,
                timeout=POLL_S, write_timeout=5, exclusive=True)
            if rts is not None:
                ser.rts = rts
            if dtr is not None:
                ser.dtr = dtr
            ser.open()
        except serial.SerialException as exc:
            raise PortError(_open_message(self.name, exc)) from exc
        except _TERMIOS_ERROR as exc:    # tcsetattr refused the settings (EINVAL)
            raise PortError(_settings_message(self.name, self.baud, self.parity, exc)) from exc
        except (ValueError, OSError) as exc:
            raise PortError("cannot open port %s: %s" % (self.name, exc)) from exc
        self._ser = ser
        self.flush_input()

    def close(self) -> None:
        if self._ser is not None:
            try:
                self._ser.close()
            finally:
                self._ser = None

    def __enter__(self) -> "Port":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def ser(self) -> serial.Serial:
        assert self._ser is not None, "port not open"
        return self._ser

    def write(self, data: bytes) -> None:
        try:
            self.ser.write(data)
        except serial.SerialTimeoutException as exc:
            raise BootTimeout("writing to %s timed out (flow control stuck?)" % self.name) from exc
        except (serial.SerialException, OSError, *_TERMIOS_ERROR) as exc:
            raise PortError("port %s failed while writing: %s" % (self.name, exc)) from exc

    def read(self, n: int, timeout: float) -> bytes:
        """Up to n bytes, returning early once all n are in; fewer only when `timeout` expired."""
        deadline = time.monotonic() + timeout + n * self.byte_time
        try:
            data = self.ser.read(n)
            while len(data) < n and time.monotonic() < deadline:
                data += self.ser.read(n - len(data))
        except (serial.SerialException, OSError, *_TERMIOS_ERROR) as exc:
            raise PortError("port %s failed while reading: %s" % (self.name, exc)) from exc
        return data

    def flush_input(self) -> None:
        try:
            self.ser.reset_input_buffer()
        except (serial.SerialException, OSError, *_TERMIOS_ERROR):
            pass  # some URL transports have no input queue to drop

    def set_lines(self, rts: bool | None = None, dtr: bool | None = None) -> None:
        """Assert (True) or release (False) RTS/DTR; the adapter's pins are low when asserted."""
        try:
            if rts is not None:
                self.ser.rts = rts
            if dtr is not None:
                self.ser.dtr = dtr
        except (OSError, serial.SerialException, *_TERMIOS_ERROR) as exc:
            raise PortError("cannot drive RTS/DTR on %s: %s (a pty or adapter without modem lines?"
                            " use --enter manual)" % (self.name, getattr(exc, "strerror", None) or exc)
                            ) from exc


def _open_message(name: str, exc: serial.SerialException) -> str:
    code = exc.errno
    if code is None and exc.args and isinstance(exc.args[0], int):
        code = exc.args[0]
    if code == errno.ENOENT:
        return "port %s does not exist (is the adapter plugged in? check the name)" % name
    if code in (errno.EAGAIN, errno.EBUSY) or "exclusively lock" in str(exc):
        return "port %s is busy: another program has it open" % name
    if code == errno.EACCES:
        return "permission denied opening %s (join the 'dialout' group, or run with access)" % name
    return "cannot open port %s: %s" % (name, exc)


def _settings_message(name: str, baud: int, parity: str, exc: Exception) -> str:
    why = exc.args[1] if len(exc.args) > 1 else exc
    frame = "8E1" if parity == "even" else "8N1"
    if parity == "even" and is_pty(name):
        return ("port %s refused %d baud %s: %s (a pseudo-terminal, such as the bootloader "
                "simulator, carries no parity: use --parity none or auto)" % (name, baud, frame, why))
    return "port %s refused %d baud %s: %s (check --baud and --parity)" % (name, baud, frame, why)
