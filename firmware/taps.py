"""Taps: every camera frame and every tick's snapshot, for readers that must not miss one.

The published snapshot (firmware/snapshot.py) gives a reader the newest tick; a reader that needs
each tick (the recorder) or the camera frames (the recorder, the browser console's live view) reads
a tap instead. A tap is a ring of preallocated slots the loop's control tick copies into (no
allocation, never waiting); a reader copies slot `i` out into its own buffer and learns whether the
loop overwrote it meanwhile (then it was dropped: the reader fell more than `size - 1` behind).

    tap = FrameTap(8, 480, 640)          # built by the composition root when a reader wants frames
    tap.offer(frame, capture_ns, tick)   # the tick, on each new frame (a copy), or in place:
    buf = tap.slot(); ...; tap.commit(capture_ns, tick)   # capture into the slot, then publish it
    i = tap.head - 1                     # any thread: the newest index
    ok = tap.read(i, mine)               # False: slot i was overwritten (or not written yet)
"""
from __future__ import annotations

from array import array

import numpy as np

from firmware.snapshot import VehicleSnapshot


class _Ring:
    """The index rule shared by the taps: the writer fills slot head % size, then bumps head."""

    __slots__ = ("size", "head", "times", "ticks")

    def __init__(self, size: int) -> None:
        if size < 2:
            raise ValueError("a tap needs at least 2 slots")
        self.size = size
        self.head = 0                           # items written so far; the next goes to head % size
        self.times = array("q", bytes(8 * size))
        self.ticks = array("q", bytes(8 * size))

    def _valid(self, i: int) -> bool:
        """Item i is (still) whole in its slot: written, and the writer has not begun item i + size."""
        return 0 <= i < self.head and self.head - i < self.size

    def time_of(self, i: int) -> int:
        return self.times[i % self.size]

    def tick_of(self, i: int) -> int:
        return self.ticks[i % self.size]


class FrameTap(_Ring):
    """Camera frames with their capture time and the tick that used them. Readers always get
    H×W×3 BGR; a camera that delivers its own bytes (MJPG, YUYV, YU12) is stored as those bytes
    (`carry`), and the reader's thread decodes them, so the tick never pays a full decode."""

    __slots__ = ("frames", "encoding", "_shape")

    def __init__(self, size: int, height: int, width: int) -> None:
        super().__init__(size)
        self.frames = np.zeros((size, height, width, 3), np.uint8)
        self.encoding = "BGR3"
        self._shape = (height, width, 3)

    def carry(self, encoding: str, template: np.ndarray) -> None:
        """Store frames of `encoding` shaped like `template` (the camera's buffer); before use."""
        if encoding != self.encoding:
            self.encoding = encoding
            self.frames = np.zeros((self.size,) + template.shape, np.uint8)

    def offer(self, frame: np.ndarray, capture_ns: int, tick: int) -> None:
        """The loop's thread: copy a new frame in (allocation-free)."""
        np.copyto(self.slot(), frame)
        self.commit(capture_ns, tick)

    def slot(self) -> np.ndarray:
        """The loop's thread: the slot the next frame goes to, to capture into in place (no copy);
        no reader sees it before `commit` (its previous item is already out of the ring)."""
        return self.frames[self.head % self.size]

    def commit(self, capture_ns: int, tick: int) -> None:
        """The loop's thread: the frame in `slot()` is whole; readers may take it."""
        k = self.head % self.size
        self.times[k] = capture_ns
        self.ticks[k] = tick
        self.head += 1

    def read(self, i: int, dst: np.ndarray) -> bool:
        """Copy frame i into dst (H×W×3 BGR); False when it is not there (not yet written, or
        overwritten, or camera bytes that do not decode)."""
        if not self._valid(i):
            return False
        if self.encoding == "BGR3":
            np.copyto(dst, self.frames[i % self.size])
            return self._valid(i)
        from firmware.vision.decode import to_bgr     # readers only: the tick never decodes
        raw = self.frames[i % self.size].copy()       # the reader's thread may allocate
        return self._valid(i) and to_bgr(raw, self.encoding, dst)


class SnapshotTap(_Ring):
    """Every tick's VehicleSnapshot (the recorder reads each one)."""

    __slots__ = ("records",)

    def __init__(self, size: int, n_bands: int) -> None:
        super().__init__(size)
        self.records = tuple(VehicleSnapshot(n_bands) for _ in range(size))

    def push(self, snap: VehicleSnapshot) -> None:
        """The loop's thread: copy the tick's snapshot in (allocation-free)."""
        k = self.head % self.size
        self.records[k].copy_from(snap)
        self.times[k] = snap.t_ns
        self.ticks[k] = snap.seq
        self.head += 1

    def read(self, i: int, dst: VehicleSnapshot) -> bool:
        """Copy snapshot i into dst; False when it is not there (not yet written, or overwritten)."""
        if not self._valid(i):
            return False
        dst.copy_from(self.records[i % self.size])
        return self._valid(i)
