"""systemd's service notification protocol (sd_notify) in the standard library.

Under `Type=notify` systemd passes `$NOTIFY_SOCKET` (a filesystem path, or `@name` for the abstract
namespace) and, with `WatchdogSec=`, `$WATCHDOG_USEC` and `$WATCHDOG_PID`. Each message is one
datagram of `KEY=VALUE` lines. Without `$NOTIFY_SOCKET` (a shell, a test, the simulator) every call
is a no-op, so the loop calls the notifier unconditionally.
"""
from __future__ import annotations

import os
import socket
import time
from typing import Mapping

_READY = b"READY=1"
_STOPPING = b"STOPPING=1"
_WATCHDOG = b"WATCHDOG=1"


def _address(name: str) -> str | bytes:
    """The socket address for a `$NOTIFY_SOCKET` value; `@` means Linux's abstract namespace."""
    if name.startswith("@"):
        return b"\0" + name[1:].encode()
    return name


def _watchdog_interval_ns(env: Mapping[str, str]) -> int:
    """`$WATCHDOG_USEC` in ns when it is meant for this process (`$WATCHDOG_PID` unset or ours), else 0."""
    usec = env.get("WATCHDOG_USEC", "")
    pid = env.get("WATCHDOG_PID", "")
    try:
        interval = int(usec)
        if pid and int(pid) != os.getpid():
            return 0
    except ValueError:
        return 0
    return interval * 1000 if interval > 0 else 0


class Notifier:
    """Tell systemd when the program is ready, how it is doing, and that its loop is still alive.

    The socket is opened and connected once here; `watchdog()` sends a pre-encoded message on it, so
    the tick pays one `send` and allocates no bytes. Send errors (systemd gone, socket full) are
    counted in `errors`, never raised: the vehicle must not stop because its supervisor is away.
    """

    __slots__ = ("enabled", "watchdog_interval_ns", "errors", "_sock", "_min_gap_ns", "_last_ns")

    def __init__(self, env: Mapping[str, str] | None = None) -> None:
        env = os.environ if env is None else env
        name = env.get("NOTIFY_SOCKET", "")
        self.watchdog_interval_ns: int = _watchdog_interval_ns(env)
        self.errors: int = 0
        self._sock: socket.socket | None = None
        # Pinging every tick at 30-1000 Hz would flood PID 1; four pings per interval is ample.
        self._min_gap_ns = self.watchdog_interval_ns // 4
        self._last_ns = -self._min_gap_ns   # the first ping always goes out
        if name and (name.startswith("@") or name.startswith("/")):
            sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
            try:
                sock.connect(_address(name))
            except OSError:
                sock.close()
                self.errors += 1
            else:
                # A full socket must cost the tick nothing: drop the message and count it.
                sock.setblocking(False)
                self._sock = sock
        self.enabled: bool = self._sock is not None

    def _send(self, message: bytes) -> None:
        sock = self._sock
        if sock is None:
            return
        try:
            sock.send(message)
        except OSError:
            self.errors += 1

    def ready(self) -> None:
        """READY=1: the camera, the link and the MCU's HELLO are up."""
        self._send(_READY)

    def status(self, text: str) -> None:
        """STATUS=<text>: one line shown by `systemctl status` (state, rate)."""
        if self._sock is not None:
            self._send(b"STATUS=" + text.replace("\n", " ").encode())

    def watchdog(self) -> None:
        """WATCHDOG=1 from the tick; at most four per watchdog interval, none when it is off."""
        if self._sock is None or not self.watchdog_interval_ns:
            return
        now = time.monotonic_ns()
        if now - self._last_ns < self._min_gap_ns:
            return
        self._last_ns = now
        self._send(_WATCHDOG)

    def stopping(self) -> None:
        """STOPPING=1: shutting down on purpose (systemd then waits instead of killing)."""
        self._send(_STOPPING)

    def close(self) -> None:
        """Close the socket; safe to call twice."""
        if self._sock is not None:
            self._sock.close()
            self._sock = None
            self.enabled = False

    def __enter__(self) -> "Notifier":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
