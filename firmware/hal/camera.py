"""Camera HAL: the base class owns the shared rules, a backend overrides `_open/_grab/_close`.

    cam = open_camera(cfg.camera)           # backend by name, imported only when used; opened
    ts = cam.grab_into(frame)               # newest frame copied into the caller's buffer, or 0
    cam.wait_frame(timeout_ns)              # camera pacing: block until a new frame is ready
    cam.close()                             # safe twice

Backends: `v4l2` (a real camera through OpenCV), `replay` (a video file or a folder of images),
`sim` (frames from the HIL simulator through shared memory). Every failure is a `CameraError` whose
message names the backend and the device, raised `from` the backend's own error.
"""
from __future__ import annotations

import importlib
import time
from typing import Callable

import numpy as np

from firmware.config import CameraConfig

BACKENDS = {
    "v4l2": ("firmware.hal.camera_v4l2", "V4l2Camera"),
    "replay": ("firmware.hal.camera_replay", "ReplayCamera"),
    "sim": ("firmware.hal.camera_sim", "SimCamera"),
}

_WAIT_POLL_S = 0.0002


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

    def __init__(self, cfg: CameraConfig, now_ns: Callable[[], int] = time.monotonic_ns) -> None:
        self.cfg = cfg
        self.device = cfg.device
        self.width = cfg.width
        self.height = cfg.height
        self.now_ns = now_ns
        self.is_open = False
        self.frames = 0            # frames delivered
        self.opens = 0             # successful opens (reopens after a loss count too)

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

    def grab_into(self, frame: np.ndarray) -> int:
        """Copy the newest frame into `frame` (H×W×3 uint8); capture time ns, or 0 if none is new."""
        if not self.is_open:
            return 0
        ts = self._grab(frame)
        if ts:
            self.frames += 1
        return ts

    def wait_frame(self, timeout_ns: int) -> bool:
        """Block until a new frame is ready or timeout_ns passed (camera pacing); True if ready."""
        if not self.is_open:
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
