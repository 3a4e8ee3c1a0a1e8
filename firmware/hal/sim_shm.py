"""The HIL simulator ↔ loop bridge: one shared-memory block holding a camera frame and the lockstep
handshake. Both sides live here; the simulator (tests/hil_sim) imports it, the loop's `sim` camera
backend and `sim` clock read it.

The block is an mmap'd file (normally under /dev/shm; its path is `[camera] device`):

    header: 16 little-endian u64 words (128 bytes), see the W_* indices below
    frame:  height × width × 3 uint8 BGR, right after the header

Lockstep, one control tick per published tick (the simulator owns time):

    simulator                                   loop
    publish(frame, capture_ns, now_ns)  ──▶     wait for tick_seq to change; clock = virtual_ns;
      (or advance(now_ns): a tick, no frame)     grab the frame if frame_seq changed; run the tick;
    wait_tick_done(seq) ◀── tx_bytes_total ──   post_tick_done(seq, link.counters.tx_bytes)
    step the MCU with link_rx_total = tx_bytes_total

While the loop is in a blocking exchange with the MCU (BOOT: HELLO and PARAM_SET/ACK), it sets
`loop_blocked`; the simulator must keep stepping the MCU (link_rx_total = 0, i.e. do not wait)
without publishing, or the exchange cannot finish. `loop_state` mirrors the vehicle state code.

The frame is written under a seqlock (W_WSEQ odd while writing) so a reader in realtime mode never
takes a torn frame. Stores are plain numpy stores: fine on x86 (TSO), where HIL runs. A waiting side
sleeps on the word it waits for (W_TICK_SEQ, W_TICK_DONE) and the other side wakes it after its store
(firmware/hal/shm_wait.py: a futex on Linux), so a tick's hand-over costs microseconds, not a polling
period. Either side dying is noticed by pid checks and timeouts and raised as `SimBridgeError`.
"""
from __future__ import annotations

import mmap
import os
import time
from pathlib import Path

import numpy as np

from firmware.hal.pacer import PacerError
from firmware.hal.shm_wait import WordWaiter

MAGIC = 0x314D4853_534E4941      # "AINSSHM1" little-endian
HEADER_WORDS = 16
HEADER_BYTES = HEADER_WORDS * 8

W_MAGIC = 0
W_WIDTH = 1
W_HEIGHT = 2
W_CHANNELS = 3
W_WSEQ = 4          # seqlock over the frame: odd while the simulator writes it
W_FRAME_SEQ = 5     # frames published (1 = the first)
W_CAPTURE_NS = 6    # capture time of the current frame (virtual ns)
W_VIRTUAL_NS = 7    # the simulator's virtual time (the loop's `sim` clock)
W_TICK_SEQ = 8      # ticks published (a frame or a time-only tick); the loop runs one tick per step
W_TICK_DONE = 9     # the last tick the loop finished (its setpoint written)
W_TX_BYTES = 10     # the loop's link tx_bytes total when it finished that tick
W_SIM_PID = 11
W_LOOP_PID = 12
W_LOOP_STATE = 13   # the loop's vehicle state code (firmware.vehicle_state)
W_FLAGS = 14        # F_* bits
W_RESERVED = 15

F_SIM_CLOSED = 1    # the simulator closed the bridge: no more ticks
F_LOOP_BLOCKED = 2  # the loop is in a blocking MCU exchange: keep stepping the MCU
F_LOOP_CLOSED = 4   # the loop detached

_SPIN = 20          # checks before a wait goes to sleep on the word
_SLICE_S = 0.05     # a sleeping wait wakes this often to check the peer and its deadline


class SimBridgeError(PacerError):
    """The bridge is missing, malformed, or the peer died / timed out; the message names the path."""


def _alive(pid: int) -> bool:
    if pid <= 0:
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


class SimBridge:
    """One mapped block. Use `create()` on the simulator side, `attach()` on the loop side."""

    __slots__ = ("path", "width", "height", "_mm", "_fd", "_h", "_frame", "_owner", "_last_tick",
                 "_last_frame", "_closed", "_waiter", "_addr")

    def __init__(self, path: str, fd: int, mm: mmap.mmap, owner: bool) -> None:
        self.path = path
        self._fd = fd
        self._mm = mm
        self._owner = owner
        self._h = np.frombuffer(mm, dtype="<u8", count=HEADER_WORDS)
        self.width = int(self._h[W_WIDTH])
        self.height = int(self._h[W_HEIGHT])
        self._frame = np.frombuffer(mm, dtype=np.uint8, count=self.width * self.height * 3,
                                    offset=HEADER_BYTES).reshape(self.height, self.width, 3)
        self._last_tick = 0
        self._last_frame = 0
        self._closed = False
        self._waiter = WordWaiter()
        self._addr = self._h.ctypes.data          # word i is at _addr + 8 * i (its low half first)

    # ---- simulator side ----------------------------------------------------------------------

    @classmethod
    def create(cls, path: str | os.PathLike, width: int = 640, height: int = 480) -> "SimBridge":
        """Create (or replace) the block at `path` for frames of width × height × 3."""
        path = str(path)
        size = HEADER_BYTES + width * height * 3
        try:
            fd = os.open(path + ".tmp", os.O_RDWR | os.O_CREAT | os.O_TRUNC, 0o600)
            os.ftruncate(fd, size)
            mm = mmap.mmap(fd, size)
        except OSError as exc:
            raise SimBridgeError(f"sim bridge {path}: cannot create: {exc.strerror}") from exc
        h = np.frombuffer(mm, dtype="<u8", count=HEADER_WORDS)
        h[:] = 0
        h[W_WIDTH], h[W_HEIGHT], h[W_CHANNELS] = width, height, 3
        h[W_SIM_PID] = os.getpid()
        h[W_MAGIC] = MAGIC                       # last: a reader that sees the magic sees the rest
        del h
        os.replace(path + ".tmp", path)          # atomic: attach() never sees a half-made block
        return cls(path, fd, mm, owner=True)

    def publish(self, frame: np.ndarray, capture_ns: int, now_ns: int) -> int:
        """Hand the loop a new frame and a tick at virtual time now_ns; returns the tick seq."""
        h = self._h
        w = int(h[W_WSEQ])
        h[W_WSEQ] = w + 1
        np.copyto(self._frame, frame)
        h[W_CAPTURE_NS] = capture_ns
        h[W_FRAME_SEQ] += 1
        h[W_WSEQ] = w + 2
        return self.advance(now_ns)

    def advance(self, now_ns: int) -> int:
        """A tick without a new frame (camera latency or drop-out modelled); returns the tick seq."""
        h = self._h
        h[W_VIRTUAL_NS] = now_ns
        seq = int(h[W_TICK_SEQ]) + 1
        h[W_TICK_SEQ] = seq
        self._wake(W_TICK_SEQ)
        return seq

    def wait_tick_done(self, seq: int, timeout_s: float = 5.0) -> int:
        """Wait until the loop finished tick `seq`; returns its link tx_bytes total."""
        deadline = time.monotonic() + timeout_s
        while self.wait_done_or_blocked(seq, deadline - time.monotonic(), blocked_ends=False) is None:
            if time.monotonic() > deadline:
                raise SimBridgeError(f"sim bridge {self.path}: the loop did not finish tick "
                                     f"{seq} within {timeout_s:g} s (last done "
                                     f"{int(self._h[W_TICK_DONE])})")
        return int(self._h[W_TX_BYTES])

    def wait_done_or_blocked(self, seq: int, timeout_s: float, blocked_ends: bool = True) -> bool | None:
        """Sleep until the loop finished tick `seq` (True), is in a blocking MCU exchange (False,
        when `blocked_ends`), or timeout_s passed (None). Raises SimBridgeError if the loop died."""
        h = self._h
        deadline = time.monotonic() + timeout_s
        n = 0
        while True:
            done = int(h[W_TICK_DONE])
            if done >= seq:
                return True
            if blocked_ends and int(h[W_FLAGS]) & F_LOOP_BLOCKED:
                return False
            n += 1
            if n <= _SPIN:
                continue
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            self._waiter.wait(self._addr + 8 * W_TICK_DONE, done, min(left, _SLICE_S))
            self._check_peer(W_LOOP_PID, "loop")        # one kill(pid, 0): cheap next to the sleep

    def wait_loop_attached(self, timeout_s: float = 10.0) -> int:
        """Wait for a loop process to attach; returns its pid."""
        deadline = time.monotonic() + timeout_s
        while int(self._h[W_LOOP_PID]) == 0:
            if time.monotonic() > deadline:
                raise SimBridgeError(f"sim bridge {self.path}: no loop attached within {timeout_s:g} s")
            time.sleep(0.005)
        return int(self._h[W_LOOP_PID])

    @property
    def loop_blocked(self) -> bool:
        """The loop is in a blocking MCU exchange: keep stepping the MCU, do not publish."""
        return bool(int(self._h[W_FLAGS]) & F_LOOP_BLOCKED)

    @property
    def loop_state(self) -> int:
        return int(self._h[W_LOOP_STATE])

    @property
    def tx_bytes_total(self) -> int:
        return int(self._h[W_TX_BYTES])

    @property
    def tick_done_seq(self) -> int:
        """The last tick the loop finished (a non-blocking look, for a simulator that polls)."""
        return int(self._h[W_TICK_DONE])

    # ---- loop side ---------------------------------------------------------------------------

    @classmethod
    def attach(cls, path: str | os.PathLike, timeout_s: float = 2.0) -> "SimBridge":
        """Map the simulator's block at `path`, waiting up to timeout_s for it to appear."""
        path = str(path)
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                fd = os.open(path, os.O_RDWR)
                break
            except FileNotFoundError:
                if time.monotonic() > deadline:
                    raise SimBridgeError(f"sim bridge {path}: no such file (is the simulator "
                                         f"running?)") from None
                time.sleep(0.01)
            except OSError as exc:
                raise SimBridgeError(f"sim bridge {path}: cannot open: {exc.strerror}") from exc
        size = os.fstat(fd).st_size
        if size < HEADER_BYTES:
            os.close(fd)
            raise SimBridgeError(f"sim bridge {path}: {size} bytes is too small for the header")
        mm = mmap.mmap(fd, size)
        h = np.frombuffer(mm, dtype="<u8", count=HEADER_WORDS)
        magic, w, hh, ch = int(h[W_MAGIC]), int(h[W_WIDTH]), int(h[W_HEIGHT]), int(h[W_CHANNELS])
        del h
        if magic != MAGIC or ch != 3 or size < HEADER_BYTES + w * hh * 3:
            mm.close()
            os.close(fd)
            raise SimBridgeError(f"sim bridge {path}: not an AINS sim bridge (bad magic or size)")
        bridge = cls(path, fd, mm, owner=False)
        bridge._h[W_LOOP_PID] = os.getpid()
        bridge._last_tick = int(bridge._h[W_TICK_SEQ])
        return bridge

    def tick_seq(self) -> int:
        return int(self._h[W_TICK_SEQ])

    def frame_seq(self) -> int:
        return int(self._h[W_FRAME_SEQ])

    def virtual_ns(self) -> int:
        """The simulator's virtual time, ns."""
        return int(self._h[W_VIRTUAL_NS])

    def read_frame_into(self, dst: np.ndarray) -> int:
        """Copy the newest frame into dst if it is new; returns its capture time (ns) or 0."""
        h = self._h
        seq = int(h[W_FRAME_SEQ])
        if seq == self._last_frame:
            return 0
        for _ in range(100):
            w1 = int(h[W_WSEQ])
            if w1 & 1:
                continue
            np.copyto(dst, self._frame)
            capture = int(h[W_CAPTURE_NS])
            seq = int(h[W_FRAME_SEQ])
            if int(h[W_WSEQ]) == w1:
                self._last_frame = seq
                return capture or 1
        return 0                                 # the writer kept us out: try again next tick

    def wait_tick(self, timeout_s: float) -> int:
        """Wait for a tick newer than the last one taken; returns its seq, or 0 on timeout.

        Raises SimBridgeError when the simulator closed the bridge or its process died.
        """
        h = self._h
        last = self._last_tick
        deadline = time.monotonic() + timeout_s
        n = 0
        while True:
            seq = int(h[W_TICK_SEQ])
            if seq != last:
                self._last_tick = seq
                return seq
            n += 1
            if n <= _SPIN:
                continue
            if int(h[W_FLAGS]) & F_SIM_CLOSED:
                raise SimBridgeError(f"sim bridge {self.path}: the simulator closed it")
            left = deadline - time.monotonic()
            if left <= 0:
                return 0
            self._waiter.wait(self._addr + 8 * W_TICK_SEQ, last, min(left, _SLICE_S))
            self._check_peer(W_SIM_PID, "simulator")        # one kill(pid, 0): cheap next to the sleep

    def post_tick_done(self, seq: int, tx_bytes_total: int) -> None:
        """Tell the simulator tick `seq` is done and how many bytes the loop has written to the MCU."""
        h = self._h
        h[W_TX_BYTES] = tx_bytes_total
        h[W_TICK_DONE] = seq
        self._wake(W_TICK_DONE)

    def set_loop_state(self, state: int) -> None:
        self._h[W_LOOP_STATE] = state

    def set_blocked(self, blocked: bool, tx_bytes_total: int = 0) -> None:
        h = self._h
        h[W_TX_BYTES] = tx_bytes_total
        flags = int(h[W_FLAGS])
        h[W_FLAGS] = (flags | F_LOOP_BLOCKED) if blocked else (flags & ~F_LOOP_BLOCKED)
        self._wake(W_TICK_DONE)                  # a simulator waiting for the tick must step the MCU

    # ---- both --------------------------------------------------------------------------------

    def _wake(self, word: int) -> None:
        self._waiter.wake(self._addr + 8 * word)

    def _check_peer(self, word: int, name: str) -> None:
        pid = int(self._h[word])
        if not _alive(pid):
            raise SimBridgeError(f"sim bridge {self.path}: the {name} (pid {pid}) died")

    def close(self) -> None:
        """Unmap (simulator side: mark closed and remove the file). Safe to call twice."""
        if self._closed:
            return
        self._closed = True
        try:
            flags = int(self._h[W_FLAGS])
            self._h[W_FLAGS] = flags | (F_SIM_CLOSED if self._owner else F_LOOP_CLOSED)
            self._wake(W_TICK_SEQ if self._owner else W_TICK_DONE)   # the peer must not sleep on
        except (ValueError, TypeError):
            pass
        self._h = None
        self._frame = None
        try:
            self._mm.close()
        except BufferError:
            pass                                 # a caller still holds a view; the OS unmaps at exit
        os.close(self._fd)
        if self._owner:
            try:
                Path(self.path).unlink()
            except FileNotFoundError:
                pass

    def __enter__(self) -> "SimBridge":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
