"""`v4l2` camera backend: a real camera through OpenCV's V4L2 capture.

Requests `[camera] pixel_format` (FOURCC, e.g. MJPG), width, height and fps, and a driver queue of
one buffer (`CAP_PROP_BUFFERSIZE` = 1) so the newest frame wins instead of a stale queue. For MJPG
and YUYV it turns OpenCV's conversion off (`CAP_PROP_CONVERT_RGB` = 0) and hands the loop the
camera's own bytes (`encoding` MJPG / YUYV, stored by `camera_bytes.RawFrames`): the detector
decodes a JPEG at the reduced scale it needs or samples YUYV directly, instead of OpenCV decoding
every pixel to BGR first (docs/vision.md). A driver that ignores the request and still converts
(frames come back H×W×3) is a CameraError saying so. Any other FOURCC (e.g. BGR3) is converted to
BGR by OpenCV as before. A capture
thread calls `cap.read(buf)` into three preallocated buffers (triple buffering: the thread always
has a free buffer, the loop always copies the newest complete one), so `grab_into` never blocks and
never allocates; OpenCV releases the GIL while it waits for the driver. Timestamps are taken on the
monotonic clock when `read` returns.
"""
from __future__ import annotations

import os
import threading
import time

import cv2
import numpy as np

from firmware.hal.camera import Camera, CameraError
from firmware.hal.camera_bytes import RAW_ENCODINGS, RawFrameError, RawFrames

_MAX_READ_FAILURES = 5          # consecutive failed reads before the device is declared gone


class V4l2Camera(Camera):
    backend = "v4l2"

    def __init__(self, cfg, now_ns) -> None:
        super().__init__(cfg, now_ns)
        self._cap = None
        self._bufs: list[np.ndarray] = []
        self._lock = threading.Lock()
        self._back = 0
        self._ready_slot = 1
        self._front = 2
        self._fresh = False
        self._ts = 0
        self._failed = ""
        self._stop = False
        self._thread: threading.Thread | None = None
        fmt = cfg.pixel_format.upper()
        self._raw = RawFrames(fmt, self.width, self.height) if fmt in RAW_ENCODINGS else None
        self.encoding = fmt if self._raw is not None else "BGR3"
        self._sizes = [0, 0, 0]     # bytes of the frame in each buffer (raw encodings)

    def frame_buffer(self) -> np.ndarray:
        return self._raw.buffer() if self._raw is not None else super().frame_buffer()

    def _open(self) -> None:
        self._cap = cap = self._open_capture()
        got = (int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)))
        if got != (self.width, self.height):
            raise CameraError(f"{self.label}: the driver offers {got[0]}x{got[1]}, "
                              f"[camera] asks for {self.width}x{self.height}")
        self._bufs = [self.frame_buffer() for _ in range(3)]
        self._back, self._ready_slot, self._front = 0, 1, 2
        self._fresh = False
        self._failed = ""
        self._stop = False
        self._thread = threading.Thread(target=self._capture, name="camera-v4l2", daemon=True)
        self._thread.start()
        deadline = time.monotonic() + self.cfg.open_timeout_s
        while not self._fresh:
            if self._failed or time.monotonic() > deadline:
                raise CameraError(f"{self.label}: no frame within {self.cfg.open_timeout_s:g} s "
                                  f"({self._failed or 'timeout'})")
            time.sleep(0.005)

    def _open_capture(self) -> cv2.VideoCapture:
        """The V4L2 device with the requested format, size, rate and a one-buffer queue."""
        dev = self.device
        target = int(dev) if dev.isdigit() else dev
        if isinstance(target, str) and not os.path.exists(target):
            raise CameraError(f"{self.label}: no such device")
        # OpenCV logs its own multi-line warnings on failure; the CameraError below says it once.
        level = cv2.utils.logging.getLogLevel()
        cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
        try:
            cap = cv2.VideoCapture(target, cv2.CAP_V4L2)
        finally:
            cv2.utils.logging.setLogLevel(level)
        if not cap.isOpened():
            cap.release()
            raise CameraError(f"{self.label}: cannot open (not a capture device, no permission, "
                              f"or busy)")
        self._cap = cap                          # released by _close if a check below fails
        cap.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter_fourcc(*self.cfg.pixel_format))
        cap.set(cv2.CAP_PROP_FRAME_WIDTH, self.width)
        cap.set(cv2.CAP_PROP_FRAME_HEIGHT, self.height)
        cap.set(cv2.CAP_PROP_FPS, self.cfg.fps)
        cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)
        if self._raw is not None:
            cap.set(cv2.CAP_PROP_CONVERT_RGB, 0)     # the camera's own bytes (CAP_PROP_FORMAT -1)
        return cap

    def _capture(self) -> None:
        """Capture thread: read into the back buffer, then swap it with the ready one."""
        failures = 0
        cap = self._cap
        while not self._stop:
            back = self._bufs[self._back]
            ok, img = cap.read() if self._raw is not None else cap.read(back)
            if not ok or img is None:
                failures += 1
                if failures >= _MAX_READ_FAILURES:
                    self._failed = "read failed %d times in a row" % failures
                    return
                time.sleep(0.01)
                continue
            failures = 0
            try:
                size = self._store(back, img)
            except RawFrameError as exc:
                self._failed = str(exc)
                return
            ts = time.monotonic_ns()
            with self._lock:
                self._sizes[self._back] = size
                self._back, self._ready_slot = self._ready_slot, self._back
                self._ts = ts
                self._fresh = True

    def _store(self, back: np.ndarray, img: np.ndarray) -> int:
        """Put the driver's frame into the back buffer; its byte count (RawFrameError if wrong)."""
        if self._raw is not None:
            if img.ndim == 3 and img.shape[2] == 3:
                raise RawFrameError("the driver converted to BGR although CAP_PROP_CONVERT_RGB "
                                    "= 0 was asked: set [camera] pixel_format to another FOURCC")
            return self._raw.store(back, img)
        if img is not back:     # the driver changed format: keep our buffer
            if img.shape != back.shape:
                raise RawFrameError("frame size changed to %dx%d" % (img.shape[1], img.shape[0]))
            np.copyto(back, img)
        return back.nbytes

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
        if self._cap is not None:
            self._cap.release()
            self._cap = None
