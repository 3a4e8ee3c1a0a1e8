"""The AINS paper's method, literally: blur → HSV → inRange → external contours → largest → moments.

This is the baseline the fast pipeline is held to. Its image buffers are preallocated, but
`cv2.findContours` builds Python lists per frame; that is the method, so it stays.
"""
from __future__ import annotations

import cv2
import numpy as np

from firmware.config import Config
from firmware.vision.colors import hsv_ranges
from firmware.vision.record import Detection
from firmware.vision.roi import band_edges


class PaperPipeline:
    """Fills a Detection's centroid, area, bands and per-profile results the way the paper does."""

    def __init__(self, cfg: Config, track: str, names: tuple[str, ...],
                 roi: tuple[int, int, int, int]) -> None:
        v = cfg.vision
        self._roi = roi
        x, y, w, h = roi
        self._ksize = (v.blur_ksize, v.blur_ksize)
        self._sigma = v.blur_sigma
        self._min_area = v.min_area_px
        self._track = track
        self._names = names
        self._ranges = {name: hsv_ranges(v.colors[name]) for name in names}
        self._blur = np.empty((h, w, 3), np.uint8)
        self._hsv = np.empty((h, w, 3), np.uint8)
        self._mask = np.empty((h, w), np.uint8)
        self._mask2 = np.empty((h, w), np.uint8)
        self._blob = np.empty((h, w), np.uint8)
        self._edges = band_edges(h, v.bands)
        self._contour: np.ndarray | None = None

    def run(self, frame: np.ndarray, det: Detection) -> None:
        """Detect every profile in `frame` (BGR) and fill `det` (not its angle or steering)."""
        x, y, w, h = self._roi
        view = frame[y:y + h, x:x + w]
        cv2.GaussianBlur(view, self._ksize, self._sigma, dst=self._blur)
        cv2.cvtColor(self._blur, cv2.COLOR_BGR2HSV, dst=self._hsv)
        for name in self._names:
            contour, area = self._largest(name)
            res = det.profiles[name]
            moments = cv2.moments(contour) if contour is not None else None
            if moments is None or area < self._min_area or moments["m00"] == 0:
                res.clear()
                if name == self._track:
                    self._contour = None
                    det.found, det.cx, det.cy, det.area_px = False, np.nan, np.nan, 0.0
                    det.bands.fill(np.nan)
                continue
            res.found = True
            res.cx = moments["m10"] / moments["m00"] + x
            res.cy = moments["m01"] / moments["m00"] + y
            res.area_px = float(area)
            if name == self._track:
                self._contour = contour
                det.found, det.cx, det.cy, det.area_px = True, res.cx, res.cy, res.area_px
                self._fill_bands(contour, det.bands)

    def _largest(self, name: str) -> tuple[np.ndarray | None, float]:
        """The largest external contour of one profile's mask, and its area (Green's formula)."""
        ranges = self._ranges[name]
        cv2.inRange(self._hsv, ranges[0][0], ranges[0][1], dst=self._mask)
        if len(ranges) == 2:   # red: the hue wraps round 0, two ranges OR-ed
            cv2.inRange(self._hsv, ranges[1][0], ranges[1][1], dst=self._mask2)
            cv2.bitwise_or(self._mask, self._mask2, dst=self._mask)
        contours, _ = cv2.findContours(self._mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        best, best_area = None, -1.0
        for c in contours:
            area = cv2.contourArea(c)
            if area > best_area:
                best, best_area = c, area
        return best, best_area

    def _fill_bands(self, contour: np.ndarray, bands: np.ndarray) -> None:
        """Band centroids of the filled contour, with plain numpy (this is the slow baseline)."""
        x, y, w, _ = self._roi
        self._blob.fill(0)
        cv2.drawContours(self._blob, [contour], -1, 1, cv2.FILLED)
        per_row = self._blob.astype(np.float32) @ np.stack([np.arange(w, dtype=np.float32),
                                                            np.ones(w, np.float32)], axis=1)
        n = len(bands)
        for i in range(n):   # band 0 = bottom
            top, bottom = self._edges[n - 1 - i], self._edges[n - i]
            rows = per_row[top:bottom]
            count = rows[:, 1].sum()
            if count:
                bands[i, 0] = rows[:, 0].sum() / count + x
                bands[i, 1] = (rows[:, 1] @ np.arange(top, bottom, dtype=np.float32)) / count + y
            else:
                bands[i] = np.nan

    def outline(self) -> list[np.ndarray]:
        """The tracked blob's contour in full-frame pixels (empty when not found)."""
        if self._contour is None:
            return []
        return [self._contour + np.array(self._roi[:2], np.int32)]
