"""Camera HAL: the base class owns the shared rules, a backend overrides `_open/_grab/_close`.

    cam = open_camera(cfg.camera)           # backend by name, imported only when used; opened
    frame = cam.frame_buffer()              # a buffer for what this backend delivers (`encoding`)
    ts = cam.grab_into(frame)               # newest frame copied into the caller's buffer, or 0
    ts = cam.read(frame, now)               # the same, under the loop's rules: a failure or
                                            # frame_timeout_ms without a frame closes it, and it
                                            # is reopened with backoff (events into cam.events)
    cam.wait_frame(timeout_ns)              # camera pacing: block until a new frame is ready
    cam.close()                             # safe twice

Backends: `v4l2` (a USB camera through OpenCV), `picamera2` (a Raspberry Pi camera module's ISP
`lores` stream), `replay` (a video file or a folder of images), `sim` (frames from the HIL simulator
through shared memory). A backend delivers BGR frames (`encoding` "BGR3") or the camera's own bytes
("MJPG", "YUYV", "YU12"), which the detector reads without a full-frame conversion
(`LineDetector.detect_encoded`, docs/vision.md). Every failure is a `CameraError` whose
message names the backend and the device, raised `from` the backend's own error.
"""
from __future__ import annotations

import importlib
import time
from typing import Callable

import numpy as np

from firmware.config import CameraConfig
from firmware.events import (EV_CAMERA_ERROR, EV_CAMERA_LOST, EV_CAMERA_REOPENED, EV_CAMERA_RETRY,
                             EventRing)

BACKENDS = {
    "v4l2": ("firmware.hal.camera_v4l2", "V4l2Camera"),
    "picamera2": ("firmware.hal.camera_picamera2", "Picamera2Camera"),
    "replay": ("firmware.hal.camera_replay", "ReplayCamera"),
    "sim": ("firmware.hal.camera_sim", "SimCamera"),
}

_WAIT_POLL_S = 0.0002
RETRY_MIN_NS = 100_000_000          # first reopen 100 ms after a loss, doubling up to 2 s
RETRY_MAX_NS = 2_000_000_000


class CameraError(Exception):
    """The camera cannot be opened or stopped delivering; the message names backend and device."""


class Camera:
    """Base camera. Public methods enforce the shared rules; backends implement the hooks:

    _open()              acquire the device; raise CameraError (or OSError/ValueError) on failure
    _grab(frame) -> int  copy the newest frame into `frame` if there is one; its capture time (ns,
                         on the loop clock) or 0 when nothing new; allocation-free
    _ready() -> bool     a new frame is waiting (for wait_frame's default polling)
    _close()             release the device
    """

    backend = "base"
    encoding = "BGR3"      # what _grab writes: BGR3 (H×W×3), MJPG, YUYV (H×2W) or YU12 (I420)

    def __init__(self, cfg: CameraConfig, now_ns: Callable[[], int] = time.monotonic_ns) -> None:
        self.cfg = cfg
        self.device = cfg.device
        self.width = cfg.width
        self.height = cfg.height
        self.now_ns = now_ns
        self.is_open = False
        self.frames = 0            # frames delivered
        self.opens = 0             # successful opens (reopens after a loss count too)
        self.events = EventRing(16)            # the loop hands in its own ring
        self.timeout_ns = cfg.frame_timeout_ms * 1_000_000
        self.last_frame_ns = 0     # frame_timeout_ms counts from here (see restart_timeout)
        self._retry_ns = 0
        self._delay_ns = RETRY_MIN_NS

    @property
    def label(self) -> str:
        return f"camera {self.backend} {self.device}"

    def open(self) -> None:
        """Open the device (no-op when open); CameraError naming the device on failure."""
        if self.is_open:
            return
        try:
            self._open()
        except CameraError:
            self._safe_close()
            raise
        except (OSError, ValueError, RuntimeError) as exc:
            self._safe_close()
            raise CameraError(f"{self.label}: cannot open: {exc}") from exc
        self.is_open = True
        self.opens += 1

    def frame_buffer(self) -> np.ndarray:
        """A zeroed buffer `grab_into` fills: H×W×3 BGR here, a backend's own layout otherwise."""
        return np.zeros((self.height, self.width, 3), np.uint8)

    def grab_into(self, frame: np.ndarray) -> int:
        """Copy the newest frame into `frame` (from `frame_buffer`); capture time ns, or 0."""
        if not self.is_open:
            return 0
        ts = self._grab(frame)
        if ts:
            self.frames += 1
        return ts

    def read(self, frame: np.ndarray, now: int) -> int:
        """`grab_into` under the loop's rules (call every tick): an error or no frame for
        frame_timeout_ms closes the camera (CAMERA_ERROR / CAMERA_LOST event), a closed camera is
        reopened with backoff (CAMERA_RETRY / CAMERA_REOPENED); `is_open` says it delivers."""
        if not self.is_open:
            if now >= self._retry_ns:
                self._reopen(now)
            return 0
        try:
            ts = self.grab_into(frame)
        except CameraError as exc:
            self.events.push(EV_CAMERA_ERROR, 0, now, text=str(exc))
            self._down(now)
            return 0
        if ts:
            self.last_frame_ns = now
        elif now - self.last_frame_ns > self.timeout_ns:
            self.events.push(EV_CAMERA_LOST, (now - self.last_frame_ns) // 1_000_000, now)
            self._down(now)
        return ts

    def restart_timeout(self, now: int) -> None:
        """Count frame_timeout_ms from `now` (after a wait that was the loop's, not the camera's)."""
        self.last_frame_ns = now

    def _down(self, now: int) -> None:
        self.close()
        self._delay_ns = RETRY_MIN_NS
        self._retry_ns = now + self._delay_ns

    def _reopen(self, now: int) -> None:
        try:
            self.open()
        except CameraError as exc:
            self._delay_ns = min(self._delay_ns * 2, RETRY_MAX_NS)
            self._retry_ns = now + self._delay_ns
            self.events.push(EV_CAMERA_RETRY, self._delay_ns // 1_000_000, now, text=str(exc))
            return
        self.last_frame_ns = self.now_ns()
        self.events.push(EV_CAMERA_REOPENED, self.opens, now)

    def wait_frame(self, timeout_ns: int) -> bool:
        """Block until a new frame is ready or timeout_ns passed (camera pacing); True if ready.
        A closed camera (down, waiting to be reopened) waits the whole timeout: returning at once
        made camera pacing spin, thousands of ticks and SETPOINTs a second (found by the soak)."""
        if not self.is_open:
            time.sleep(timeout_ns * 1e-9)
            return False
        deadline = time.monotonic_ns() + timeout_ns
        while not self._ready():
            if time.monotonic_ns() >= deadline:
                return False
            time.sleep(_WAIT_POLL_S)
        return True

    def close(self) -> None:
        """Release the device. Safe to call twice."""
        if self.is_open:
            self.is_open = False
            self._safe_close()

    def _safe_close(self) -> None:
        try:
            self._close()
        except Exception:          # closing a dead device must never mask the error that killed it
            pass

    def __enter__(self) -> "Camera":
        self.open()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ---- hooks -------------------------------------------------------------------------------

    def _open(self) -> None:
        raise NotImplementedError

    def _grab(self, frame: np.ndarray) -> int:
        raise NotImplementedError

    def _ready(self) -> bool:
        return True

    def _close(self) -> None:
        pass


def camera_class(backend: str) -> type[Camera]:
    """The backend class named by `[camera] backend`, imported on demand."""
    try:
        module_name, cls_name = BACKENDS[backend]
    except KeyError:
        raise CameraError(f"[camera] backend: unknown camera backend {backend!r} "
                          f"(have {', '.join(BACKENDS)})") from None
    return getattr(importlib.import_module(module_name), cls_name)


def open_camera(cfg: CameraConfig, now_ns: Callable[[], int] = time.monotonic_ns,
                **kwargs) -> Camera:
    """Build the configured backend and open it (CameraError naming the device on failure)."""
    cam = camera_class(cfg.backend)(cfg, now_ns, **kwargs)
    cam.open()
    return cam
