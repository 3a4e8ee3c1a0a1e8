"""`picamera2` camera backend: a Raspberry Pi camera module through libcamera's Picamera2.

The ISP scales for free, so the backend asks it for a small `lores` stream in YUV420 (I420) at
`[camera] width × height / lores_scale` (default half: 320×240 from a 640×480 view) beside a
`main` stream it never reads, and hands the loop those bytes (`encoding` "YU12"): the detector
samples them in place (firmware/vision/sampler.py) with positions in the camera frame, so the
steering law sees the same coordinates as with a USB camera. Colour is asked as sYCC (full-range
BT.601), the matrix the sampler uses. `queue=False` and a two-buffer configuration keep no stale
frames: every `capture_request` returns a frame exposed after the previous one was taken.

Auto exposure and auto white balance run for `[camera] lock_after_s` after start (0: forever);
then the exposure time, analogue gain and colour gains they settled on are fixed, so the line's
colour does not drift as the floor under the camera changes brightness.

Picamera2 is imported only when this backend is configured (it exists only on Raspberry Pi OS:
`sudo apt install python3-picamera2`, docs/deploy.md).
"""
from __future__ import annotations

import importlib
import time

import numpy as np

from firmware.hal.camera import CameraError
from firmware.hal.camera_thread import ThreadedCamera

LOCK_KEYS = ("ExposureTime", "AnalogueGain", "ColourGains")


def _import(name: str):
    try:
        return importlib.import_module(name)
    except ImportError as exc:
        raise CameraError(f"camera picamera2: cannot import {name} ({exc}); on Raspberry Pi OS: "
                          f"sudo apt install python3-picamera2 (docs/deploy.md)") from exc


class Picamera2Camera(ThreadedCamera):
    backend = "picamera2"
    encoding = "YU12"

    def __init__(self, cfg, now_ns, picamera2_module=None, libcamera_module=None) -> None:
        super().__init__(cfg, now_ns)
        self._modules = (picamera2_module, libcamera_module)   # a stand-in in tests
        s = cfg.lores_scale
        self.lores_size = (cfg.width // s, cfg.height // s)
        self._cam = None
        self._lock_at = 0.0          # monotonic s when AE/AWB are locked; 0 = not (any more) due
        self.locked: dict = {}       # the controls fixed at the lock

    @property
    def label(self) -> str:
        return f"camera {self.backend} {self.device or '0'}"

    def frame_buffer(self) -> np.ndarray:
        w, h = self.lores_size
        return np.zeros((h * 3 // 2, w), np.uint8)          # I420: Y, then U, then V

    def _start_device(self) -> None:
        pc2 = self._modules[0] or _import("picamera2")
        lc = self._modules[1] or _import("libcamera")
        index = int(self.device) if self.device.isdigit() else 0
        try:
            self._cam = cam = pc2.Picamera2(index)
            config = cam.create_video_configuration(
                main={"size": (self.width, self.height)},
                lores={"size": self.lores_size, "format": "YUV420"},
                colour_space=lc.ColorSpace.Sycc(), buffer_count=2, queue=False,
                controls={"FrameRate": float(self.cfg.fps), "AeEnable": True, "AwbEnable": True})
            cam.configure(config)
            cam.start()
        except (IndexError, RuntimeError, ValueError) as exc:
            raise CameraError(f"{self.label}: cannot start: {exc}") from exc
        got = tuple(cam.camera_configuration()["lores"]["size"])
        if got != self.lores_size:
            raise CameraError(f"{self.label}: the ISP gives lores {got[0]}x{got[1]}, "
                              f"[camera] lores_scale asks for {self.lores_size[0]}x"
                              f"{self.lores_size[1]}")
        self.locked = {}
        self._lock_at = time.monotonic() + self.cfg.lock_after_s if self.cfg.lock_after_s else 0.0

    def _read_into(self, back: np.ndarray) -> int:
        req = self._cam.capture_request()
        try:
            arr = req.make_array("lores")
            self._repack(arr, back)
            if self._lock_at and time.monotonic() >= self._lock_at:
                self._lock_controls(req.get_metadata())
        finally:
            req.release()                   # the buffer goes back to the camera at once
        return back.nbytes

    def _repack(self, arr: np.ndarray, back: np.ndarray) -> None:
        """libcamera's YUV420 rows may be padded (stride ≥ width; chroma rows stride / 2): copy
        the three planes into the unpadded I420 layout the detector reads."""
        w, h = self.lores_size
        if arr.shape[0] != h * 3 // 2 or arr.shape[1] < w:
            raise CameraError(f"{self.label}: lores frame {arr.shape[1]}x{arr.shape[0]} is not "
                              f"YUV420 {w}x{h}")
        stride = arr.shape[1]
        np.copyto(back[:h], arr[:h, :w])
        chroma = arr[h:].reshape(-1, stride // 2)       # the chroma rows at half stride
        cw, ch = w // 2, h // 2
        out = back[h:].reshape(-1, cw)
        np.copyto(out[:ch], chroma[:ch, :cw])           # U
        np.copyto(out[ch:], chroma[ch:2 * ch, :cw])     # V

    def _lock_controls(self, metadata: dict) -> None:
        """Fix exposure, gain and colour gains at what auto exposure / white balance settled on."""
        self._lock_at = 0.0
        controls = {k: metadata[k] for k in LOCK_KEYS if k in metadata}
        self._cam.set_controls({"AeEnable": False, "AwbEnable": False, **controls})
        self.locked = controls

    def _stop_device(self) -> None:
        if self._cam is not None:
            cam, self._cam = self._cam, None
            try:
                cam.stop()
            finally:
                cam.close()
