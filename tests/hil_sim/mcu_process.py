"""The lifecycle every MCU runner shares (host build, QEMU, a real board): start, wait for ready,
stop, kill.

A runner overrides the hooks and keeps the rules here:

    _command()        the argv to spawn, or None when there is no process (a board already running)
    _ready()          after the spawn: read the banner, connect the ports (raise McuError if not)
    _before_end()     stop()'s first step: threads, sockets that must go before the process ends
    _after_end()      stop()'s last step: ptys, symlinks, temporary directories

`start()` runs `_command`, spawns it (stderr into `workdir/mcu_stderr.log`, a finaliser that kills a
process a failing test left behind), then `_ready`; any failure stops what started and re-raises.
`stop()` is safe to call twice and returns the exit code (SIGTERM, 5 s, then SIGKILL); `kill()` ends
the process at once (a board that must vanish, as on an unplug); context manager = start/stop.
"""
from __future__ import annotations

import os
import selectors
import signal
import socket
import subprocess
import time
import weakref
from pathlib import Path
from typing import Callable, Self


class McuError(RuntimeError):
    """The MCU process did not start, or its plant port failed."""


def _kill(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.kill()
        proc.wait()


class McuProcess:
    """One MCU (process or board), its stderr log and its plant socket; see the module docstring."""

    def __init__(self, workdir: Path, start_timeout: float) -> None:
        self.workdir = Path(workdir)
        self.start_timeout = start_timeout
        self.proc: subprocess.Popen | None = None
        self._sock: socket.socket | None = None
        self._returncode: int | None = None
        self._stderr_path = self.workdir / "mcu_stderr.log"
        self._finalizer: weakref.finalize | None = None
        self._started = False

    # ---- hooks ------------------------------------------------------------------------------

    def _command(self) -> tuple[list[str], dict] | None:
        return None

    def _ready(self) -> None:
        pass

    def _before_end(self) -> None:
        pass

    def _after_end(self) -> None:
        pass

    # ---- the lifecycle ----------------------------------------------------------------------

    def start(self) -> Self:
        self.workdir.mkdir(parents=True, exist_ok=True)
        try:
            cmd = self._command()
            if cmd is not None:
                self._spawn(*cmd)
            self._started = True
            self._ready()
        except BaseException:
            self.stop()
            raise
        return self

    def stop(self) -> int:
        """End the MCU, wait, return its exit code (safe to call twice)."""
        self._before_end()
        if not self._started:
            return 0 if self._returncode is None else self._returncode
        self._started = False
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=5.0)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._returncode = self.proc.returncode if self.proc is not None else 0
        if self._sock is not None:
            self._sock.close()
            self._sock = None
        self._after_end()
        if self.proc is not None:
            if self.proc.stdout is not None:
                self.proc.stdout.close()
            if self._finalizer is not None:
                self._finalizer.detach()
            self.proc = None
        return self._returncode

    def kill(self) -> None:
        """End the process at once (no clean-up by the MCU); stop() still releases the rest."""
        if self.proc is not None:
            _kill(self.proc)

    def _spawn(self, args: list[str], popen: dict) -> None:
        stderr = open(self._stderr_path, "wb")
        try:
            self.proc = subprocess.Popen(args, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                         stderr=stderr, **popen)
        finally:
            stderr.close()
        self._finalizer = weakref.finalize(self, _kill, self.proc)

    def _read_banner(self, take_line: Callable[[str], bool], what: str) -> None:
        """Feed the process's stdout lines to `take_line` until it returns True (start_timeout)."""
        assert self.proc is not None and self.proc.stdout is not None
        deadline = time.monotonic() + self.start_timeout
        buf = b""
        fd = self.proc.stdout.fileno()
        with selectors.DefaultSelector() as sel:
            sel.register(fd, selectors.EVENT_READ)
            while True:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise McuError("no %s within %.1f s; stderr: %s" % (what, self.start_timeout,
                                                                         self.stderr_text()))
                if not sel.select(left):
                    continue
                chunk = os.read(fd, 4096)
                if not chunk:
                    raise McuError("MCU exited at start (code %s); stderr: %s"
                                   % (self.proc.wait(), self.stderr_text()))
                buf += chunk
                while b"\n" in buf:
                    line, buf = buf.split(b"\n", 1)
                    if take_line(line.decode(errors="replace").strip()):
                        return

    # ---- both -------------------------------------------------------------------------------

    def __enter__(self) -> Self:
        if not self._started:
            self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def running(self) -> bool:
        if self.proc is None:
            return self._started
        return self.proc.poll() is None

    def stderr_text(self) -> str:
        try:
            return self._stderr_path.read_text(errors="replace")
        except OSError:
            return ""
