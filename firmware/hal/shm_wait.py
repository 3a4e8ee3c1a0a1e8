"""Sleep until a word in shared memory changes, and wake the sleepers: the sim bridge's handshake.

On Linux this is the futex system call on the word's low 32 bits (a shared file mapping: the
kernel keys the wait by the file and offset, so it works across processes). The waker pays one
system call per store; the sleeper wakes within microseconds of the store instead of a polling
period. Elsewhere (or if the call is refused) `wait` sleeps one polling period and the caller
re-checks, as before. A spurious or early return is always allowed: callers loop on their condition.
"""
from __future__ import annotations

import ctypes
import platform
import time

_SYS_FUTEX = {"x86_64": 202, "aarch64": 98, "armv7l": 240, "armv6l": 240, "i686": 240}
_FUTEX_WAIT = 0
_FUTEX_WAKE = 1
_WAKE_ALL = 0x7FFFFFFF
POLL_S = 0.0002                  # the fallback's sleep


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


def _libc_syscall():
    nr = _SYS_FUTEX.get(platform.machine())
    if nr is None or platform.system() != "Linux":
        return None, None
    try:
        fn = ctypes.CDLL(None, use_errno=True).syscall
    except (OSError, AttributeError):
        return None, None
    fn.restype = ctypes.c_long
    return fn, nr


_syscall, _NR = _libc_syscall()


class WordWaiter:
    """wait(addr, expected, timeout_s) / wake(addr) on 32-bit words at raw addresses in a mapping."""

    __slots__ = ("_ts", "_ts_ref", "enabled")

    def __init__(self) -> None:
        self._ts = _Timespec()
        self._ts_ref = ctypes.byref(self._ts)
        self.enabled = _syscall is not None

    def wait(self, addr: int, expected: int, timeout_s: float) -> None:
        """Sleep while the u32 at addr equals `expected` (low 32 bits), at most timeout_s."""
        if not self.enabled:
            time.sleep(POLL_S)
            return
        timeout_s = max(0.0, timeout_s)
        ts = self._ts
        ts.tv_sec = int(timeout_s)
        ts.tv_nsec = int((timeout_s - ts.tv_sec) * 1e9)
        if _syscall(_NR, ctypes.c_void_p(addr), _FUTEX_WAIT, ctypes.c_uint32(expected & 0xFFFFFFFF),
                    self._ts_ref, None, 0) < 0:
            err = ctypes.get_errno()
            if err not in (11, 4, 110):          # EAGAIN (changed), EINTR, ETIMEDOUT: fine
                self.enabled = False             # refused (seccomp, ENOSYS): poll from now on
                time.sleep(POLL_S)

    def wake(self, addr: int) -> None:
        """Wake every sleeper on the word at addr (after storing it)."""
        if self.enabled:
            _syscall(_NR, ctypes.c_void_p(addr), _FUTEX_WAKE, _WAKE_ALL, None, None, 0)


def available() -> bool:
    """Whether waits sleep in the kernel (False: they poll every POLL_S)."""
    return _syscall is not None
