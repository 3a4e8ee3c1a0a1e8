"""LineDetector: one frame in, the tracked line's centroid, angle and steering value out."""
from __future__ import annotations

import math

import numpy as np

from firmware.config import Config
from firmware.steering_map import transform_range
from firmware.vision.fast import FastPipeline
from firmware.vision.paper import PaperPipeline
from firmware.vision.record import Detection
from firmware.vision.roi import roi_for

MODES = {"fast": FastPipeline, "paper": PaperPipeline}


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
                 "_a", "_b", "_c", "_d")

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
        self._build(config.camera.height, config.camera.width)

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
        det = self._det
        self._pipe.run(frame_bgr, det)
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
