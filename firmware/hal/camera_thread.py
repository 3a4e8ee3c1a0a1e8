"""Cameras whose driver blocks until the next frame: a capture thread and a newest-frame hand-over.

    class MyCamera(ThreadedCamera):
        def _start_device(self): ...        # open and configure the device (CameraError on failure)
        def _read_into(self, back) -> int:  # block for the next frame, copy it into `back`; its
                                            # byte count, 0 for a failed read (five in a row = gone)
        def _stop_device(self): ...

The thread reads into three preallocated buffers (triple buffering: it always has a free one, the
loop always copies the newest complete one), so `grab_into` never blocks and never allocates, and
a frame the loop did not take is overwritten, never queued. Timestamps are taken on the monotonic
clock when the read returns. Used by the `v4l2` and `picamera2` backends.
"""
from __future__ import annotations

import threading
import time

import numpy as np

from firmware.hal.camera import Camera, CameraError
from firmware.hal.camera_bytes import RawFrameError

_MAX_READ_FAILURES = 5          # consecutive failed reads before the device is declared gone


class ThreadedCamera(Camera):
    def __init__(self, cfg, now_ns) -> None:
        super().__init__(cfg, now_ns)
        self._bufs: list[np.ndarray] = []
        self._sizes = [0, 0, 0]     # bytes of the frame in each buffer (MJPG frames vary)
        self._lock = threading.Lock()
        self._back, self._ready_slot, self._front = 0, 1, 2
        self._fresh = False
        self._ts = 0
        self._failed = ""
        self._stop = False
        self._thread: threading.Thread | None = None

    def _open(self) -> None:
        self._start_device()
        self._bufs = [self.frame_buffer() for _ in range(3)]
        self._back, self._ready_slot, self._front = 0, 1, 2
        self._fresh = False
        self._failed = ""
        self._stop = False
        self._thread = threading.Thread(target=self._capture, name=f"camera-{self.backend}",
                                        daemon=True)
        self._thread.start()
        deadline = time.monotonic() + self.cfg.open_timeout_s
        while not self._fresh:
            if self._failed or time.monotonic() > deadline:
                raise CameraError(f"{self.label}: no frame within {self.cfg.open_timeout_s:g} s "
                                  f"({self._failed or 'timeout'})")
            time.sleep(0.005)

    def _capture(self) -> None:
        """Capture thread: read into the back buffer, then swap it with the ready one."""
        failures = 0
        while not self._stop:
            try:
                size = self._read_into(self._bufs[self._back])
            except (RawFrameError, CameraError, OSError, RuntimeError) as exc:
                self._failed = str(exc)
                return
            if not size:
                failures += 1
                if failures >= _MAX_READ_FAILURES:
                    self._failed = "read failed %d times in a row" % failures
                    return
                time.sleep(0.01)
                continue
            failures = 0
            ts = time.monotonic_ns()
            with self._lock:
                self._sizes[self._back] = size
                self._back, self._ready_slot = self._ready_slot, self._back
                self._ts = ts
                self._fresh = True

    def _grab(self, frame: np.ndarray) -> int:
        if self._failed:
            raise CameraError(f"{self.label}: stopped delivering frames: {self._failed}")
        if not self._fresh:
            return 0
        with self._lock:
            self._front, self._ready_slot = self._ready_slot, self._front
            self._fresh = False
            ts = self._ts
        front = self._bufs[self._front]             # the capture thread never writes the front
        if self.encoding == "MJPG":
            n = self._sizes[self._front]
            np.copyto(frame[:n], front[:n])         # the JPEG only, not the whole buffer
        else:
            np.copyto(frame, front)
        return ts

    def _ready(self) -> bool:
        if self._failed:
            return True                               # let grab_into raise
        return self._fresh

    def _close(self) -> None:
        self._stop = True
        if self._thread is not None:
            self._thread.join(timeout=1.0)
            self._thread = None
        self._stop_device()

    # ---- hooks -------------------------------------------------------------------------------

    def _start_device(self) -> None:
        raise NotImplementedError

    def _read_into(self, back: np.ndarray) -> int:
        raise NotImplementedError

    def _stop_device(self) -> None:
        pass
