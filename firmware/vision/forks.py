"""RouteSensor: every line colour's segments per image band, forks, and station-marker crossbars.

The LineDetector keeps the largest blob of one colour, which at a fork is both arms together (its
band centroids fall between them) and at a marker is one piece of the interrupted tape. The mission
needs more: where each line of each route colour is, band by band. So this samples the frame on a
grid (`[vision] fast_step`, cell centres, one `cv2.remap`), thresholds every route colour, cuts the
mask into the detector's bands (a zero row at each band's top) and labels it once per colour: each
component is one segment of a line in one band. A fork is a band with two or more separate line
segments; a marker is a marker-colour blob wider across than `marker_min_across_m`, measured on the
floor through the camera model. `select()` writes the chosen line's band points into a Detection,
so the steering law follows the branch the mission asked for. Buffers are preallocated; per call
only OpenCV's small stats tables (a row per segment) and Python floats are made.
"""
from __future__ import annotations

import math

import cv2
import numpy as np

from firmware.camera_model import CameraModel
from firmware.config import Config
from firmware.steering_map import transform_range
from firmware.vision.colors import hsv_ranges
from firmware.vision.roi import band_edges, roi_for

MAX_RUNS = 6                    # segments kept per band (the widest ones)
MIN_RUN_SAMPLES = 8             # a segment smaller than this many samples is noise
MIN_RUN_ROWS = 3                # ...or fewer sample rows tall (anti-aliased fringes are 1-2 rows)
SIDE_NEAREST, SIDE_LEFT, SIDE_RIGHT = 0, -1, 1
_CCL = getattr(cv2, "CCL_BBDT", cv2.CCL_DEFAULT)


class RouteSensor:
    """Per frame: segments of each line colour per band, fork flags, the nearest marker's distance."""

    __slots__ = ("names", "marker", "n_colors", "bands", "step", "model", "_roi", "_map", "_small",
                 "_hsv", "_masks", "_mask2", "_cut", "_labels", "_ranges", "_band_of_row",
                 "_edges_px", "_row_px", "run_n", "run_cx", "run_cy", "run_x0", "run_x1", "run_col",
                 "run_area", "chosen", "fork_bands", "fork_colors", "marker_seen", "marker_x_m",
                 "marker_across_m", "marker_len_m", "marker_complete", "_min_across", "_max_len",
                 "_gap_px", "_prev_x", "_h", "_w", "_ref_x", "_ref_y", "_a", "_b", "_c", "_d")

    def __init__(self, cfg: Config, line_colors: tuple[str, ...], marker_color: str,
                 marker_min_across_m: float = 0.10, marker_max_length_m: float = 0.15) -> None:
        v = cfg.vision
        self.names = tuple(line_colors)
        self.marker = marker_color
        self.n_colors = len(self.names)
        w, h = cfg.camera.width, cfg.camera.height
        self._w, self._h = w, h
        self._roi = roi_for(cfg, w, h)
        x, y, rw, rh = self._roi
        s = max(1, min(v.fast_step, rw, rh))
        self.step = s
        sw, sh = rw // s, rh // s
        col, row = np.arange(sw), np.arange(sh)
        src_x = np.broadcast_to(s * col[None, :] + s // 2, (sh, sw))
        src_y = np.broadcast_to(s * row[:, None] + s // 2, (sh, sw))
        self._map = np.ascontiguousarray(np.stack([src_x, src_y], axis=2).astype(np.int16))
        self._small = np.empty((sh, sw, 3), np.uint8)
        self._hsv = np.empty((sh, sw, 3), np.uint8)
        self._masks = [np.empty((sh, sw), np.uint8) for _ in range(self.n_colors + 1)]
        self._mask2 = np.empty((sh, sw), np.uint8)
        self._labels = np.empty((sh, sw), np.int32)
        self._ranges = [hsv_ranges(v.colors[n]) for n in self.names + (marker_color,)]
        self.bands = v.bands
        edges = band_edges(rh, v.bands)                  # ROI rows, top to bottom
        self._cut = np.full((sh, 1), 255, np.uint8)      # zero at the first sample row of each band
        band_of_row = np.zeros(sh, np.int32)
        for r in range(sh):
            py = s * r + s // 2
            top_index = int(np.searchsorted(edges, py, side="right") - 1)
            band_of_row[r] = (v.bands - 1) - min(max(top_index, 0), v.bands - 1)
        for r in range(1, sh):
            if band_of_row[r] != band_of_row[r - 1]:
                self._cut[r, 0] = 0
        self._band_of_row = band_of_row.tolist()
        self._edges_px = edges
        self._row_px = (s * row + s // 2 + y).astype(np.float64)
        nb = v.bands
        self.run_n = np.zeros(nb, np.int32)
        self.run_cx = np.zeros((nb, MAX_RUNS))
        self.run_cy = np.zeros((nb, MAX_RUNS))
        self.run_x0 = np.zeros((nb, MAX_RUNS))
        self.run_x1 = np.zeros((nb, MAX_RUNS))
        self.run_col = np.zeros((nb, MAX_RUNS), np.int32)
        self.run_area = np.zeros((nb, MAX_RUNS))
        self.chosen = np.full((nb, 2), np.nan)
        self.fork_bands = 0
        self.fork_colors = 0            # bit per colour index present in a fork band
        self.model = CameraModel(cfg.camera)
        self.marker_seen = False
        self.marker_complete = False
        self.marker_x_m = math.nan
        self.marker_across_m = 0.0
        self.marker_len_m = 0.0
        self._min_across = marker_min_across_m
        self._max_len = marker_max_length_m
        self._gap_px = 2.0 * s
        self._prev_x = math.nan
        self._ref_x, self._ref_y = w / 2.0, float(h)
        self._a, self._b = cfg.steering.input_range_deg
        self._c, self._d = cfg.steering.output_range_deg

    # ---- per frame ---------------------------------------------------------------------------

    def _threshold(self, k: int) -> np.ndarray:
        ranges = self._ranges[k]
        mask = self._masks[k]
        cv2.inRange(self._hsv, ranges[0][0], ranges[0][1], dst=mask)
        if len(ranges) == 2:
            cv2.inRange(self._hsv, ranges[1][0], ranges[1][1], dst=self._mask2)
            cv2.bitwise_or(mask, self._mask2, dst=mask)
        return mask

    def update(self, frame: np.ndarray) -> None:
        """Segments of every line colour per band, fork flags and the marker, from one BGR frame."""
        x, y, rw, rh = self._roi
        cv2.remap(frame[y:y + rh, x:x + rw], self._map, None, cv2.INTER_NEAREST, dst=self._small)
        cv2.cvtColor(self._small, cv2.COLOR_BGR2HSV, dst=self._hsv)
        self.run_n.fill(0)
        s = self.step
        for k in range(self.n_colors):
            mask = self._threshold(k)
            np.bitwise_and(mask, self._cut, out=mask)      # cut at band edges
            if not cv2.countNonZero(mask):
                continue
            n, _, stats, cents = cv2.connectedComponentsWithStatsWithAlgorithm(
                mask, 8, cv2.CV_32S, _CCL, self._labels)
            for j in range(1, n):
                area = int(stats[j, 4])
                if area < MIN_RUN_SAMPLES or stats[j, 3] < MIN_RUN_ROWS:
                    continue                         # noise, or the colour fringe round a marker
                b = self._band_of_row[int(stats[j, 1])]
                m = int(self.run_n[b])
                if m >= MAX_RUNS:                    # keep the widest: replace the smallest
                    m = int(self.run_area[b].argmin())
                    if self.run_area[b, m] >= area:
                        continue
                else:
                    self.run_n[b] = m + 1
                self.run_cx[b, m] = s * float(cents[j, 0]) + s // 2 + x
                self.run_cy[b, m] = s * float(cents[j, 1]) + s // 2 + y
                self.run_x0[b, m] = s * float(stats[j, 0]) + x
                self.run_x1[b, m] = s * float(stats[j, 0] + stats[j, 2]) + x
                self.run_col[b, m] = k
                self.run_area[b, m] = area
        self._forks()
        self._marker()

    def _forks(self) -> None:
        """Bands (above the bottom one) holding two or more separate line segments: a fork ahead."""
        bands = 0
        colors = 0
        for b in range(1, self.bands):
            n = int(self.run_n[b])
            if n < 2:
                continue
            sep = False
            for i in range(n):
                for j in range(n):
                    if i != j and (self.run_col[b, i] != self.run_col[b, j]
                                   or self.run_x0[b, j] - self.run_x1[b, i] > self._gap_px):
                        sep = True
            if sep:
                bands += 1
                for i in range(n):
                    colors |= 1 << int(self.run_col[b, i])
        self.fork_bands = bands
        self.fork_colors = colors

    def _marker(self) -> None:
        """The largest marker-colour blob: its floor distance ahead and size, when it is a crossbar."""
        mask = self._threshold(self.n_colors)
        self.marker_seen = False
        self.marker_complete = False
        if not cv2.countNonZero(mask):
            return
        n, _, stats, cents = cv2.connectedComponentsWithStatsWithAlgorithm(
            mask, 8, cv2.CV_32S, _CCL, self._labels)
        if n < 2:
            return
        k = 1 + int(stats[1:, 4].argmax())
        if stats[k, 4] < MIN_RUN_SAMPLES:
            return
        s = self.step
        x0r, y0r = self._roi[0], self._roi[1]
        left, top = s * float(stats[k, 0]) + x0r, s * float(stats[k, 1]) + y0r
        right, bottom = left + s * float(stats[k, 2]), top + s * float(stats[k, 3])
        u = s * float(cents[k, 0]) + s // 2 + x0r + 0.5
        m = self.model
        xn, _ = m.pixel_to_ground(u, bottom)
        xf, _ = m.pixel_to_ground(u, top)
        if xn != xn or xf != xf:
            return
        vm = 0.5 * (top + bottom)
        _, yl = m.pixel_to_ground(left, vm)
        _, yr = m.pixel_to_ground(right, vm)
        across = abs(yl - yr)
        length = xf - xn
        if across < self._min_across or length > self._max_len:
            return                      # not a crossbar (a line of the marker colour, clutter)
        self.marker_seen = True
        self.marker_x_m = 0.5 * (xn + xf)
        self.marker_across_m = across
        self.marker_len_m = length
        # complete: the blob touches neither the bottom nor the top of the view
        self.marker_complete = stats[k, 1] > 0 and stats[k, 1] + stats[k, 3] < self._masks[0].shape[0]

    # ---- the line to follow ------------------------------------------------------------------

    def has_color(self, k: int) -> bool:
        return bool(self.fork_colors >> k & 1)

    def side_of(self, k: int, current: int) -> int:
        """Which side of the current colour's line a segment of colour k lies (in fork bands)."""
        acc = 0.0
        for b in range(self.bands):
            xk = xc = math.nan
            for i in range(int(self.run_n[b])):
                c = self.run_col[b, i]
                if c == k and xk != xk:
                    xk = self.run_cx[b, i]
                elif c == current and xc != xc:
                    xc = self.run_cx[b, i]
            if xk == xk and xc == xc:
                acc += xk - xc
        return SIDE_LEFT if acc < 0 else SIDE_RIGHT

    def select(self, det, current: int, prefer: int, side: int) -> bool:
        """Write the chosen line's band points into `det` (bands, found, cx, cy, angle, steering).

        In each band (bottom first) take a segment of colour `prefer` if the band has one, else of
        `current`; among them the leftmost / rightmost (`side`) or the one nearest the line
        extrapolated from the bands below (SIDE_NEAREST). Returns whether any band has a point.
        """
        out = det.bands
        px1 = px2 = math.nan
        first_x = first_y = math.nan
        found = 0
        for b in range(self.bands):
            n = int(self.run_n[b])
            want = current
            if prefer >= 0:
                for i in range(n):
                    if self.run_col[b, i] == prefer:
                        want = prefer
                        break
            ref = self._prev_x if b == 0 or px1 != px1 else (px1 if px2 != px2 else 2 * px1 - px2)
            if ref != ref:
                ref = self._ref_x
            best = -1
            best_v = math.inf
            for i in range(n):
                if self.run_col[b, i] != want:
                    continue
                cx = self.run_cx[b, i]
                v = -side * cx if side != SIDE_NEAREST else abs(cx - ref)
                if v < best_v:
                    best_v, best = v, i
            if best < 0:
                out[b, 0] = math.nan
                out[b, 1] = math.nan
                continue
            cx, cy = self.run_cx[b, best], self.run_cy[b, best]
            out[b, 0], out[b, 1] = cx, cy
            px2, px1 = px1, cx
            if not found:
                first_x, first_y = cx, cy
                if b == 0:
                    self._prev_x = cx
            found += 1
        det.found = found > 0
        if found:
            det.cx, det.cy = first_x, first_y
            det.angle_deg = math.degrees(math.atan2(first_x - self._ref_x, self._ref_y - first_y))
            det.steering = transform_range(det.angle_deg, self._a, self._b, self._c, self._d)
        else:
            det.cx = det.cy = det.angle_deg = det.steering = math.nan
        return det.found
