"""A small stand-in for the parts of Picamera2 and libcamera the `picamera2` backend calls.

It keeps what the backend asked for (the configuration, the controls) and serves `lores` frames
the way Picamera2 does for YUV420: one uint8 array of h·3/2 rows at the stream's stride (rows
padded to `stride`, chroma rows at half stride), made from a BGR scene in full-range BT.601 as
the ISP's sYCC output is. Frames carry a counter in their first luma byte so a test can see which
one it got. The real library cannot run on the build machine (no libcamera, no camera).
"""
from __future__ import annotations

import threading
import time
import types

import numpy as np

from tests.synth_frames import i420_planes


def i420_padded(bgr: np.ndarray, size: tuple[int, int], stride: int) -> np.ndarray:
    """`bgr` scaled to size (w, h) as YUV420 full range, rows padded to `stride` bytes."""
    w, h = size
    y, u, v = i420_planes(bgr, size)
    out = np.full((h * 3 // 2, stride), 77, np.uint8)                   # padding: junk
    out[:h, :w] = y
    chroma = out[h:].reshape(-1, stride // 2)
    chroma[:h // 2, :w // 2] = u
    chroma[h // 2:h, :w // 2] = v
    return out


class Request:
    def __init__(self, cam, lores: np.ndarray, metadata: dict) -> None:
        self._cam, self._lores, self._md = cam, lores, metadata
        self.released = False

    def make_array(self, name: str) -> np.ndarray:
        assert name == "lores" and not self.released
        return self._lores

    def get_metadata(self) -> dict:
        return dict(self._md)

    def release(self) -> None:
        self.released = True
        self._cam.outstanding -= 1


class Picamera2:
    """Picamera2(index): create_video_configuration, configure, start, capture_request, ..."""

    instances: list["Picamera2"] = []
    scene: np.ndarray = np.zeros((480, 640, 3), np.uint8)
    stride_pad = 64             # bytes of padding per luma row, as libcamera aligns rows
    frame_period_s = 0.01
    give_size: tuple | None = None   # the ISP's lores size, if not the one asked for

    def __init__(self, index: int = 0) -> None:
        self.index = index
        self.config: dict = {}
        self.controls: list[dict] = []
        self.started = self.closed = False
        self.frames = 0
        self.outstanding = 0
        self._lock = threading.Lock()
        Picamera2.instances.append(self)

    def create_video_configuration(self, main=None, lores=None, colour_space=None,
                                   buffer_count=6, queue=True, controls=None, **kw) -> dict:
        return {"main": dict(main or {}), "lores": dict(lores or {}), "colour_space": colour_space,
                "buffer_count": buffer_count, "queue": queue, "controls": dict(controls or {})}

    def configure(self, config: dict) -> None:
        self.config = config
        if Picamera2.give_size:
            self.config["lores"]["size"] = Picamera2.give_size

    def camera_configuration(self) -> dict:
        return self.config

    def start(self) -> None:
        self.started = True

    def capture_request(self) -> Request:
        assert self.started and not self.closed
        time.sleep(self.frame_period_s)          # blocks until the next frame, as the camera does
        with self._lock:
            self.frames += 1
            self.outstanding += 1
            n = self.frames
        w, h = self.config["lores"]["size"]
        lores = i420_padded(self.scene, (w, h), w + self.stride_pad)
        lores[0, 0] = n % 256
        ae = not any(c.get("AeEnable") is False for c in self.controls)
        md = {"ExposureTime": 9000 + n if ae else 1, "AnalogueGain": 2.0, "ColourGains": (1.6, 1.9),
              "SensorTimestamp": n}
        return Request(self, lores, md)

    def set_controls(self, controls: dict) -> None:
        self.controls.append(dict(controls))

    def stop(self) -> None:
        self.started = False

    def close(self) -> None:
        self.closed = True


class ColorSpace:
    def __init__(self, name: str) -> None:
        self.name = name

    @staticmethod
    def Sycc() -> "ColorSpace":       # noqa: N802 (libcamera's spelling)
        return ColorSpace("sYCC")


picamera2 = types.SimpleNamespace(Picamera2=Picamera2)
libcamera = types.SimpleNamespace(ColorSpace=ColorSpace)
