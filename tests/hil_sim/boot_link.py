"""The simulated chip's end of the serial line: a pty master with optional wire timing and faults.

Timing (`byte_time` seconds per byte): a byte from the host counts as received only once it could
have crossed the wire, and a reply reaches the host only after its bytes could have been sent, so a
transfer takes as long as on a real UART at that baud. Faults model a flaky line or a hung chip:
bytes dropped at given indices of the received stream, or total silence after N received bytes.
"""
from __future__ import annotations

import os
import select
import time
from collections import deque


class LinkClosed(Exception):
    """The simulator is shutting down."""


class BootLink:
    def __init__(self, fd: int, byte_time: float = 0.0, drop_at: set[int] | None = None,
                 stall_after: int | None = None) -> None:
        self._fd = fd
        # Non-blocking: the application's telemetry must be droppable when nobody reads the pty
        # (a UART nobody listens to), while ROM replies wait for room.
        os.set_blocking(fd, False)
        self._byte_time = byte_time
        self._drop_at = set(drop_at or ())
        self._stall_after = stall_after
        self._chunks: deque[list] = deque()  # [bytes, arrival_time] in order received
        self._buffered = 0
        self._rx_clock = 0.0  # when the last received byte finished arriving
        self._tx_clock = 0.0  # when the last sent byte finished leaving
        self._consumed_at = 0.0  # arrival time of the last byte handed to the protocol
        self.rx_count = 0     # bytes seen on the wire from the host (dropped ones included)
        self.tx_count = 0
        self.stalled = False

    # -- receiving -------------------------------------------------------------------------
    def _fill(self, timeout: float | None = None) -> bool:
        """Wait until at least one more byte (after faults) is buffered; False on timeout."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            wait = None if deadline is None else max(0.0, deadline - time.monotonic())
            if not select.select([self._fd], [], [], wait)[0]:
                return False
            try:
                data = os.read(self._fd, 4096)
            except BlockingIOError:
                continue
            if not data:
                continue
            kept = self._apply_faults(data)
            if not kept:
                continue
            now = time.monotonic()
            self._rx_clock = max(self._rx_clock, now) + len(data) * self._byte_time
            self._chunks.append([kept, self._rx_clock])
            self._buffered += len(kept)
            return True

    def _apply_faults(self, data: bytes) -> bytes:
        start = self.rx_count
        self.rx_count += len(data)
        if self.stalled:
            return b""
        if self._stall_after is not None and self.rx_count > self._stall_after:
            data = data[:max(0, self._stall_after - start)]
            self.stalled = True  # a hung chip: everything after this is swallowed, nothing answers
        if self._drop_at:
            data = bytes(b for i, b in enumerate(data, start) if i not in self._drop_at)
        return data

    def read(self, n: int) -> bytes:
        """Exactly n bytes from the host, returned once the last of them has crossed the wire."""
        while self._buffered < n or self.stalled:
            self._fill()
        out = bytearray()
        arrival = 0.0
        while len(out) < n:
            chunk = self._chunks[0]
            take = n - len(out)
            out += chunk[0][:take]
            arrival = chunk[1]
            if take >= len(chunk[0]):
                self._chunks.popleft()
            else:
                chunk[0] = chunk[0][take:]
        self._buffered -= n
        self._wait_until(arrival)
        self._consumed_at = arrival
        return bytes(out)

    def read_byte(self) -> int:
        return self.read(1)[0]

    def read_some(self, timeout: float | None = None) -> bytes:
        """Whatever the host has sent (at least one byte), or b"" after `timeout` seconds."""
        if not self._buffered or self.stalled:
            if not self._fill(timeout) or self.stalled:
                return b""
        return self.read(self._buffered)

    # -- sending ---------------------------------------------------------------------------
    def write(self, data: bytes) -> None:
        if self.stalled:
            return
        # A reply starts when the request's last byte arrived (the ROM answers at once), not when
        # this process woke up: the sleep's overshoot is not added to every round trip.
        start = max(self._tx_clock, self._consumed_at) if self._byte_time else 0.0
        self._tx_clock = start + len(data) * self._byte_time
        self._wait_until(self._tx_clock)
        view = memoryview(data)
        while view:
            try:
                n = os.write(self._fd, view)
            except BlockingIOError:
                select.select([], [self._fd], [])
                continue
            view = view[n:]
        self.tx_count += len(data)

    def write_lossy(self, data: bytes) -> None:
        """Send what fits now and drop the rest (unsolicited traffic nobody may be reading)."""
        if self.stalled:
            return
        try:
            self.tx_count += os.write(self._fd, data)
        except BlockingIOError:
            pass

    def _wait_until(self, when: float) -> None:
        if self._byte_time:
            delay = when - time.monotonic()
            if delay > 0:
                time.sleep(delay)
