"""LineDetector: one frame in, the tracked line's centroid, angle and steering value out."""
from __future__ import annotations

import math

import cv2
import numpy as np

from firmware.config import Config
from firmware.steering_map import transform_range
from firmware.vision.fast import FastPipeline
from firmware.vision.paper import PaperPipeline
from firmware.vision.decode import ENCODINGS, to_bgr
from firmware.vision.record import Detection
from firmware.vision.roi import roi_for
from firmware.vision.sampler import input_size, reduced_scale

MODES = {"fast": FastPipeline, "paper": PaperPipeline}
_JPEG_FLAGS = {1: cv2.IMREAD_COLOR, 2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4,
               8: cv2.IMREAD_REDUCED_COLOR_8}


class VisionError(ValueError):
    """A detector was asked for something the configuration does not offer (mode, colour, frame)."""


class LineDetector:
    """Built once from the config; owns every buffer. `detect()` fills and returns one Detection.

    mode   "fast" (default from `[vision] mode`) or "paper" (the AINS method literally)
    color  the profile to track (default `[vision] track`); every `[vision] detect` profile is also
           reported in `Detection.profiles`
    The buffers are sized for the first frame; a frame of another size rebuilds them once (the ROI
    is scaled from the camera size), so the steady state allocates nothing image-sized.
    """

    __slots__ = ("config", "mode", "color", "names", "_det", "_pipe", "_shape", "_ref_x", "_ref_y",
                 "_a", "_b", "_c", "_d", "jpeg_scale", "_full", "_bgr")

    def __init__(self, config: Config, mode: str | None = None, color: str | None = None) -> None:
        v = config.vision
        self.config = config
        self.mode = mode or v.mode
        if self.mode not in MODES:
            raise VisionError(f"unknown vision mode {self.mode!r} (have {', '.join(MODES)})")
        self.color = color or v.track
        if self.color not in v.colors:
            raise VisionError(f"no colour profile named {self.color!r} "
                              f"(have {', '.join(sorted(v.colors))})")
        self.names = (self.color,) + tuple(n for n in dict.fromkeys(v.detect) if n != self.color)
        self._det = Detection(self.color, self.names, v.bands)
        self._a, self._b = config.steering.input_range_deg
        self._c, self._d = config.steering.output_range_deg
        self._pipe = None
        self._shape = (0, 0)
        self._full = (config.camera.height, config.camera.width)
        self._build(*self._full)
        # fast mode decodes a JPEG at the scale that still gives one pixel per sample
        self.jpeg_scale = reduced_scale(v.fast_step) if self.mode == "fast" else 1
        self._bgr = None           # paper mode's full-size BGR frame for camera buffers

    def _build(self, height: int, width: int) -> None:
        roi = roi_for(self.config, width, height)
        self._pipe = MODES[self.mode](self.config, self.color, self.names, roi)
        self._shape = (height, width)
        self._ref_x, self._ref_y = width / 2.0, float(height)   # reference: bottom-centre, up

    def detect(self, frame_bgr: np.ndarray) -> Detection:
        """Find the tracked line in a BGR uint8 frame; returns the same Detection object every call."""
        if frame_bgr.ndim != 3 or frame_bgr.shape[2] != 3 or frame_bgr.dtype != np.uint8:
            raise VisionError(f"expected an HxWx3 uint8 BGR frame, got {frame_bgr.shape} "
                              f"{frame_bgr.dtype}")
        if frame_bgr.shape[:2] != self._shape:
            self._build(frame_bgr.shape[0], frame_bgr.shape[1])
        self._pipe.run(frame_bgr, self._det)
        return self._finish()

    def detect_encoded(self, data: np.ndarray, encoding: str) -> Detection:
        """Find the line in a camera's own buffer: MJPG (JPEG bytes; bytes after its end are
        ignored), YUYV (H×2W) or YU12 (I420, H·3/2×W, possibly at 1/2, 1/4 … of the camera
        size). Coordinates are the camera frame's (`[camera] width × height`). Fast mode samples
        the buffer itself (a JPEG decoded at `jpeg_scale`); paper mode converts it to a full BGR
        frame first, as the method asks. A JPEG that does not decode is a frame with no line."""
        if self._shape != self._full:
            self._build(*self._full)
        if encoding not in ENCODINGS:
            raise VisionError(f"unknown camera encoding {encoding!r} (have {', '.join(ENCODINGS)})")
        if self.mode != "fast":
            if self._bgr is None:
                self._bgr = np.empty(self._full + (3,), np.uint8)
            if not to_bgr(data, encoding, self._bgr):
                return self._nothing()
            self._pipe.run(self._bgr, self._det)
            return self._finish()
        if encoding == "MJPG":
            img = cv2.imdecode(data, _JPEG_FLAGS[self.jpeg_scale])
            if img is None:
                return self._nothing()
            layout, scale = "BGR3", self._full[1] // img.shape[1]
        else:
            img, layout = data, encoding
            scale = self._full[1] // input_size(encoding, data.shape)[0]
        self._pipe.run(img, self._det, layout, scale)
        return self._finish()

    def _nothing(self) -> Detection:
        det = self._det
        det.found, det.cx, det.cy, det.area_px = False, math.nan, math.nan, 0.0
        det.bands.fill(np.nan)
        for res in det.profiles.values():
            res.clear()
        return self._finish()

    def _finish(self) -> Detection:
        """The angle and steering value of the detection the pipeline filled."""
        det = self._det
        if det.found:
            det.angle_deg = math.degrees(math.atan2(det.cx - self._ref_x, self._ref_y - det.cy))
            det.steering = transform_range(det.angle_deg, self._a, self._b, self._c, self._d)
        else:
            det.angle_deg = math.nan
            det.steering = math.nan
        return det

    @property
    def detection(self) -> Detection:
        """The Detection object `detect()` fills (the last result)."""
        return self._det

    @property
    def reference(self) -> tuple[float, float]:
        """The reference vector's origin (bottom-centre of the frame), full-frame pixels."""
        return self._ref_x, self._ref_y

    def outline(self) -> list[np.ndarray]:
        """Contours (full-frame pixels) of the last tracked blob; allocates, for overlays only."""
        return self._pipe.outline()
