"""`v4l2` camera backend: a real camera through OpenCV's V4L2 capture.

Requests `[camera] pixel_format` (FOURCC, e.g. MJPG), width, height and fps, and a driver queue of
one buffer (`CAP_PROP_BUFFERSIZE` = 1) so the newest frame wins instead of a stale queue. For MJPG
and YUYV it turns OpenCV's conversion off (`CAP_PROP_CONVERT_RGB` = 0) and hands the loop the
camera's own bytes (`encoding` MJPG / YUYV, stored by `camera_bytes.RawFrames`): the detector
decodes a JPEG at the reduced scale it needs or samples YUYV directly, instead of OpenCV decoding
every pixel to BGR first (docs/vision.md). A driver that ignores the request and still converts
(frames come back H×W×3) is a CameraError saying so. Any other FOURCC (e.g. BGR3) is converted to
BGR by OpenCV as before. The capture thread and the newest-frame hand-over are
`camera_thread.ThreadedCamera`'s; OpenCV releases the GIL while it waits for the driver.
"""
from __future__ import annotations

import os

import cv2
import numpy as np

from firmware.hal.camera import CameraError
from firmware.hal.camera_bytes import RAW_ENCODINGS, RawFrameError, RawFrames
from firmware.hal.camera_thread import ThreadedCamera


class V4l2Camera(ThreadedCamera):
    backend = "v4l2"

    def __init__(self, cfg, now_ns) -> None:
        super().__init__(cfg, now_ns)
        self._cap = None
        fmt = cfg.pixel_format.upper()
        self._raw = RawFrames(fmt, self.width, self.height) if fmt in RAW_ENCODINGS else None
        self.encoding = fmt if self._raw is not None else "BGR3"

    def frame_buffer(self) -> np.ndarray:
        return self._raw.buffer() if self._raw is not None else super().frame_buffer()

    def _start_device(self) -> None:
        self._cap = cap = self._open_capture()
        got = (int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)))
        if got != (self.width, self.height):
            raise CameraError(f"{self.label}: the driver offers {got[0]}x{got[1]}, "
                              f"[camera] asks for {self.width}x{self.height}")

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

    def _read_into(self, back: np.ndarray) -> int:
        ok, img = self._cap.read() if self._raw is not None else self._cap.read(back)
        if not ok or img is None:
            return 0
        return self._store(back, img)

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

    def _stop_device(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None
