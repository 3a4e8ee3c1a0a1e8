"""The fast pipeline: the paper's outputs from a sampled image, with no image-sized allocation.

What it does differently, and why (figures in docs/vision.md):
- Samples every `fast_step`-th pixel of the ROI (nearest neighbour, centred) instead of blurring the
  full frame: the centroid of a blob tens of pixels wide is unchanged to well under a pixel, and the
  work drops by step². The paper's Gaussian blur only smooths the mask edge; it is skipped.
- HSV conversion and `inRange` on the sampled image, into preallocated buffers.
- Connected components with stats (8-connected, like the contour follower) instead of contours: the
  largest component is the paper's largest external contour without its holes, and its centroid
  comes out of the same pass.
- Band centroids from two small matrix products over the chosen component's mask.
Every output array is preallocated; OpenCV writes into it via `dst=`. The only per-call objects are
the component stats table OpenCV returns (one row per blob) and Python floats.
"""
from __future__ import annotations

import cv2
import numpy as np

from firmware.config import Config
from firmware.vision.colors import hsv_ranges
from firmware.vision.record import Detection
from firmware.vision.roi import band_of_rows

_AREA = cv2.CC_STAT_AREA
_CCL = getattr(cv2, "CCL_BBDT", cv2.CCL_DEFAULT)   # the block-based labeller is the fastest here


class FastPipeline:
    """Fills a Detection like PaperPipeline does, at a fraction of the cost."""

    def __init__(self, cfg: Config, track: str, names: tuple[str, ...],
                 roi: tuple[int, int, int, int]) -> None:
        v = cfg.vision
        x, y, w, h = roi
        s = max(1, min(v.fast_step, w, h))
        sw, sh = w // s, h // s
        self._step = s
        # Sample an exact multiple of the step so the sampled pixel of cell i is s*i + s//2.
        self._slice = (slice(y, y + sh * s), slice(x, x + sw * s))
        self._size = (sw, sh)
        self._interp = cv2.INTER_NEAREST_EXACT if s > 1 else cv2.INTER_NEAREST
        off = s // 2 if s > 1 else 0
        self._x0, self._y0 = x + off, y + off          # full-frame position of sampled pixel (0, 0)
        self._cell_area = float(s * s)
        self._min_area = v.min_area_px
        self._track = track
        self._others = tuple(n for n in names if n != track)
        self._ranges = {name: hsv_ranges(v.colors[name]) for name in names}
        self._small = np.empty((sh, sw, 3), np.uint8)
        self._hsv = np.empty((sh, sw, 3), np.uint8)
        self._mask = np.empty((sh, sw), np.uint8)
        self._mask2 = np.empty((sh, sw), np.uint8)
        self._labels = np.empty((sh, sw), np.int32)
        self._labels_other = np.empty((sh, sw), np.int32)
        self._sel = np.empty((sh, sw), np.uint8)
        self._self32 = np.empty((sh, sw), np.float32)
        # Band sums as matrix products: per row (Σx, count) = sel @ [x, 1]; per band = B @ rows.
        xs = (self._x0 + s * np.arange(sw)).astype(np.float32)
        self._xo = np.ascontiguousarray(np.stack([xs, np.ones(sw, np.float32)], axis=1))
        rows_rel = off + s * np.arange(sh)
        band = band_of_rows(rows_rel, h, v.bands)
        n = v.bands
        onehot = (band[None, :] == np.arange(n)[:, None]).astype(np.float32)
        self._bandmat = np.ascontiguousarray(
            np.vstack([onehot, onehot * (rows_rel + y).astype(np.float32)[None, :]]))
        self._rowsums = np.empty((sh, 2), np.float32)
        self._bandsums = np.empty((2 * n, 2), np.float32)
        self._has = np.empty(n, bool)
        self._label = 0   # the tracked component in _labels (0 = none)

    def run(self, frame: np.ndarray, det: Detection) -> None:
        """Detect every profile in `frame` (BGR) and fill `det` (not its angle or steering)."""
        cv2.resize(frame[self._slice], self._size, dst=self._small, interpolation=self._interp)
        cv2.cvtColor(self._small, cv2.COLOR_BGR2HSV, dst=self._hsv)
        k = self._largest(self._track, self._labels, det.profiles[self._track])
        self._label = k
        res = det.profiles[self._track]
        det.found, det.cx, det.cy, det.area_px = res.found, res.cx, res.cy, res.area_px
        if k:
            self._fill_bands(k, det.bands)
        else:
            det.bands.fill(np.nan)
        for name in self._others:
            self._largest(name, self._labels_other, det.profiles[name])

    def _largest(self, name: str, labels: np.ndarray, res) -> int:
        """Label the profile's mask; fill `res` with its largest component; return its label or 0."""
        ranges = self._ranges[name]
        cv2.inRange(self._hsv, ranges[0][0], ranges[0][1], dst=self._mask)
        if len(ranges) == 2:   # red: the hue wraps round 0, two ranges OR-ed
            cv2.inRange(self._hsv, ranges[1][0], ranges[1][1], dst=self._mask2)
            cv2.bitwise_or(self._mask, self._mask2, dst=self._mask)
        n, _, stats, cents = cv2.connectedComponentsWithStatsWithAlgorithm(
            self._mask, 8, cv2.CV_32S, _CCL, labels)
        if n < 2:
            res.clear()
            return 0
        k = 1 + int(stats[1:, _AREA].argmax())
        area = float(stats[k, _AREA]) * self._cell_area
        if area < self._min_area:
            res.clear()
            return 0
        res.found = True
        res.cx = self._x0 + self._step * float(cents[k, 0])
        res.cy = self._y0 + self._step * float(cents[k, 1])
        res.area_px = area
        return k

    def _fill_bands(self, k: int, bands: np.ndarray) -> None:
        """(x, y) centroid of component k's pixels in each band, NaN where it has none."""
        cv2.compare(self._labels, k, cv2.CMP_EQ, dst=self._sel)
        np.copyto(self._self32, self._sel)          # 0/255: the scale cancels in the ratios
        np.matmul(self._self32, self._xo, out=self._rowsums)
        np.matmul(self._bandmat, self._rowsums, out=self._bandsums)
        n = len(bands)
        counts = self._bandsums[:n, 1]
        np.greater(counts, 0, out=self._has)
        bands.fill(np.nan)
        np.divide(self._bandsums[:n, 0], counts, out=bands[:, 0], where=self._has)
        np.divide(self._bandsums[n:, 1], counts, out=bands[:, 1], where=self._has)

    def outline(self) -> list[np.ndarray]:
        """The tracked blob's outline in full-frame pixels (allocates: for overlays, not the tick)."""
        if not self._label:
            return []
        cv2.compare(self._labels, self._label, cv2.CMP_EQ, dst=self._sel)
        contours, _ = cv2.findContours(self._sel, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        scale = np.array([self._step, self._step], np.int32)
        origin = np.array([self._x0, self._y0], np.int32)
        return [c * scale + origin for c in contours]
