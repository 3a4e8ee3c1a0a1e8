"""The fast pipeline: the paper's outputs from a sampled image, with no image-sized allocation.

What it does differently, and why (figures in docs/vision.md):
- Samples one pixel per `fast_step`×`fast_step` cell of the ROI (one `cv2.remap`, nearest) instead
  of blurring and converting the full frame: the work drops by step². The sample's place inside its
  cell is staggered — column offset = row % step, row offset = column % step — so over a few rows a
  straight edge is sampled at every phase and the centroid has no step-sized bias. The samples can
  come from a BGR frame, a JPEG decoded at reduced scale, or the camera's YUYV / YUV420 bytes
  (`sampler.py`); everything after the sample image is the same.
- HSV conversion and `inRange` on the sampled image, into preallocated buffers. The paper's
  Gaussian blur only smooths the mask's edge; it is skipped.
- Connected components with stats (8-connected, like the contour follower): the largest component
  is the paper's largest external contour. Its holes are filled (a flood from outside, in its
  bounding box), because the paper's contour moments count them as line.
- Dashed or broken tape: when the tracked colour has more than one component, the dashes within
  reach of the largest one along the line (a tall, thin dilation: `JOIN_FRACTION` of the ROI height
  above and below, `JOIN_SIDE_PX` aside) join it, repeatedly, and their own samples (not the gaps)
  are measured. The line's dashes then count together, as the same tape drawn solid would, instead
  of the largest single dash deciding (a near dash under a bend, a far pair merged by distance).
  A solid line alone is one component and skips this. The join keeps a few small Python objects
  per blob of clutter (a list and a set of labels), never anything image-sized.
- The centroid and the band centroids come from two small matrix products over the filled
  component's mask, using each sample's true full-frame position.
Every output array is preallocated and written via `dst=`/`out=`. The only per-call objects are the
component stats table OpenCV returns (a row per blob) and Python floats.
"""
from __future__ import annotations

import cv2
import numpy as np

from firmware.config import Config
from firmware.vision.colors import hsv_ranges
from firmware.vision.record import Detection, ProfileResult
from firmware.vision.roi import band_of_rows
from firmware.vision.sampler import Sampler

_AREA = cv2.CC_STAT_AREA
_CCL = getattr(cv2, "CCL_BBDT", cv2.CCL_DEFAULT)   # the block-based labeller measured fastest here
_FLOOD_OUTSIDE = 4 | cv2.FLOODFILL_MASK_ONLY | (1 << 8)   # 4-connected, mark the mask with 1
# Dashes of the tracked line up to this fraction of the ROI height apart are joined: with the
# default camera a third of the frame (160 px) holds a 5 cm gap at the bottom edge (~140 px).
JOIN_FRACTION = 1 / 3
JOIN_SIDE_PX = 32   # ... when the next dash starts up to this far to the side (slanted, curving)


class FastPipeline:
    """Fills a Detection like PaperPipeline does, at a fraction of the cost."""

    def __init__(self, cfg: Config, track: str, names: tuple[str, ...],
                 roi: tuple[int, int, int, int]) -> None:
        v = cfg.vision
        x, y, w, h = roi
        s = max(1, min(v.fast_step, w, h))
        sw, sh = w // s, h // s
        self._step = s
        self._roi = roi
        self._cell_area = float(s * s)
        self._min_area = v.min_area_px
        self._track = track
        self._others = tuple(n for n in names if n != track)
        self._ranges = {name: hsv_ranges(v.colors[name]) for name in names}
        # Sample (row r, column i) is ROI pixel (s*i + r % s, s*r + i % s) (firmware/vision/sampler.py).
        self._sampler: Sampler | None = None              # the last input's; one per layout
        self._samplers: dict[tuple, Sampler] = {}
        self._small = np.empty((sh, sw, 3), np.uint8)
        self._hsv = np.empty((sh, sw, 3), np.uint8)
        self._mask = np.empty((sh, sw), np.uint8)
        self._mask2 = np.empty((sh, sw), np.uint8)
        self._joined = np.empty((sh, sw), np.uint8)       # the tracked line's joined dashes (255)
        self._reach = np.empty((sh, sw), np.uint8)        # the joined region, dilated
        self._box = [0, 0, 0, 0]                          # the joined region's x0, y0, x1, y1
        self._box_wh = [0, 0, 0, 0]                       # ... as x, y, w, h
        self._join_min = v.min_area_px / 4.0 / (s * s)    # samples
        self._join_reach = (round(JOIN_SIDE_PX / s), max(1, round(sh * JOIN_FRACTION)))   # ±x, ±y
        self._join_kernel = np.ones((2 * self._join_reach[1] + 1, 2 * self._join_reach[0] + 1),
                                    np.uint8)
        self._labels = np.empty((sh, sw), np.int32)
        self._labels_other = np.empty((sh, sw), np.int32)
        self._sel = np.empty((sh, sw), np.uint8)
        self._sel32 = np.empty((sh, sw), np.float32)
        self._pad = np.zeros((sh + 2, sw + 2), np.uint8)      # the chosen blob, with a zero ring
        self._pad_inner = self._pad[1:-1, 1:-1]
        self._flood = np.zeros((sh + 4, sw + 4), np.uint8)    # floodFill's mask: 2 larger
        row = np.arange(sh)
        n = v.bands
        band = band_of_rows(s * row + s // 2, h, n)      # a row's band, by the centre of its cells
        self._onehot = np.ascontiguousarray((band[None, :] == np.arange(n)[:, None])
                                            .astype(np.float32))
        self._rows = np.empty((sh, 3), np.float32)
        self._tmp = np.empty(sh, np.float32)
        self._bandsums = np.empty((n, 3), np.float32)
        self._ones = np.ones(n, np.float32)
        self._tiny = np.full(n, 1e-30, np.float32)
        self._safe = np.empty(n, np.float32)
        self._total = np.empty(3, np.float32)
        # Column views made once: building a view per call would allocate (small, but per call).
        self._r0, self._r1, self._r2 = self._rows[:, 0], self._rows[:, 1], self._rows[:, 2]
        self._b0, self._b1, self._b2 = (self._bandsums[:, 0], self._bandsums[:, 1],
                                        self._bandsums[:, 2])
        self._bands: np.ndarray | None = None
        self._bx = self._by = self._b0
        self._label = 0   # the tracked component in _labels (0 = none)
        self._joined_last = False   # dashes were joined to it: the tracked blob is `_joined`

    def run(self, frame: np.ndarray, det: Detection, layout: str = "BGR3", scale: int = 1) -> None:
        """Detect every profile in `frame` and fill `det` (not its angle or steering). `frame` is
        BGR at this pipeline's frame size, or a camera buffer of `layout` at 1/`scale` of it."""
        sampler = self._sampler
        if sampler is None or sampler.layout != layout or sampler.shape != frame.shape:
            sampler = self._sampler = self._sampler_for(layout, frame.shape, scale)
        cv2.cvtColor(sampler.sample(frame, self._small), cv2.COLOR_BGR2HSV, dst=self._hsv)
        res = det.profiles[self._track]
        self._joined_last = False
        self._label = self._largest(self._track, self._mask, self._labels, res, det.bands)
        det.found, det.cx, det.cy, det.area_px = res.found, res.cx, res.cy, res.area_px
        for name in self._others:
            self._largest(name, self._mask, self._labels_other, det.profiles[name], None)

    def _largest(self, name: str, mask: np.ndarray, labels: np.ndarray, res: ProfileResult,
                 bands: np.ndarray | None) -> int:
        """Label one profile's mask, fill `res` (and `bands`) from its largest component; its label.

        For the tracked profile (`bands` given) the largest component brings the dashes joined to
        it along the columns (`_join`); marker colours keep the plain largest blob.
        """
        ranges = self._ranges[name]
        cv2.inRange(self._hsv, ranges[0][0], ranges[0][1], dst=mask)
        if len(ranges) == 2:   # red: the hue wraps round 0, two ranges OR-ed
            cv2.inRange(self._hsv, ranges[1][0], ranges[1][1], dst=self._mask2)
            cv2.bitwise_or(mask, self._mask2, dst=mask)
        n = cv2.connectedComponentsWithAlgorithm(mask, 8, cv2.CV_32S, _CCL, labels)[0] \
            if cv2.countNonZero(mask) else 0       # nothing of this colour: skip the labelling
        if n > 2:   # several blobs: their areas and boxes (the table costs more than the labels)
            n, _, stats, _ = cv2.connectedComponentsWithStatsWithAlgorithm(
                mask, 8, cv2.CV_32S, _CCL, labels)
        k = 1 + int(stats[1:, _AREA].argmax()) if n > 2 else n - 1 if n else 0
        if k:
            if n == 2:   # one component: the mask is k, its box the mask's
                self._fill_holes(mask, k, cv2.boundingRect(mask))
            elif bands is not None and stats[k, _AREA] >= self._join_min:
                self._joined_last = self._join(labels, stats, k)
            else:
                self._fill_holes(labels, k, stats[k])
            total = self._sums(bands)
            area = float(total[1]) / 255.0 * self._cell_area
        if not k or area < self._min_area:
            res.clear()
            if bands is not None:
                bands.fill(np.nan)
            return 0
        res.found = True
        res.cx = float(total[0] / total[1])
        res.cy = float(total[2] / total[1])
        res.area_px = area
        return k

    def _join(self, labels: np.ndarray, stats: np.ndarray, k: int) -> bool:
        """Component k and the dashes joined to it along the columns into `_joined`, holes filled into
        `_sel`; True when any dash was joined.

        A component of at least a quarter of `min_area_px` (a dash, not a sensor-noise speck that
        could chain across the floor) joins when it overlaps the region dilated by a tall, thin
        kernel; the region grows until nothing more joins. Components whose bounding box is out
        of reach are skipped without touching the image, so clutter far from the line costs
        almost nothing. The gaps between dashes are never added.
        """
        region = self._joined
        cv2.compare(labels, k, cv2.CMP_EQ, dst=region)
        box = self._box
        box[0], box[1] = stats[k, 0], stats[k, 1]
        box[2], box[3] = stats[k, 0] + stats[k, 2], stats[k, 1] + stats[k, 3]
        hw, hh = self._join_reach
        candidates = np.flatnonzero(stats[:, _AREA] >= self._join_min).tolist()   # a few blobs
        taken = {0, k}
        grew = True
        while grew:
            grew = False
            reach_ready = False
            for j in candidates:
                if j in taken:
                    continue
                x, y, w, h = (int(v) for v in stats[j, :4])
                if x > box[2] + hw or x + w < box[0] - hw or y > box[3] + hh or y + h < box[1] - hh:
                    continue   # out of reach of the region's box
                if not reach_ready:
                    cv2.dilate(region, self._join_kernel, dst=self._reach)
                    reach_ready = True
                cv2.compare(labels, j, cv2.CMP_EQ, dst=self._sel)
                cv2.bitwise_and(self._sel, self._reach, dst=self._mask2)
                if cv2.countNonZero(self._mask2):
                    cv2.bitwise_or(region, self._sel, dst=region)
                    taken.add(j)
                    box[0], box[1] = min(box[0], x), min(box[1], y)
                    box[2], box[3] = max(box[2], x + w), max(box[3], y + h)
                    grew = True
        self._box_wh[0], self._box_wh[1] = box[0], box[1]
        self._box_wh[2], self._box_wh[3] = box[2] - box[0], box[3] - box[1]
        self._fill_holes(region, 1, self._box_wh)
        return len(taken) > 2

    def _fill_holes(self, labels: np.ndarray, k: int, box) -> None:
        """Component k with its holes filled into `_sel` (255): the region inside its outer border.

        The paper takes the moments of the external contour, so holes (worn tape, glare) count as
        line. Everything in k's bounding box that a 4-connected flood from outside cannot reach is
        inside k's outer border (8-connected foreground, 4-connected background, as the contour
        follower sees it). `labels` may be a 0/255 mask holding only k (the sole component, or
        the joined dashes).
        """
        bx, by, bw, bh = int(box[0]), int(box[1]), int(box[2]), int(box[3])
        if labels.dtype == np.uint8:
            np.copyto(self._pad_inner, labels)
        else:
            cv2.compare(labels, k, cv2.CMP_EQ, dst=self._pad_inner)
        window = self._pad[by:by + bh + 2, bx:bx + bw + 2]   # the box and a 1-sample ring
        flood = self._flood[0:bh + 4, 0:bw + 4]
        flood.fill(0)
        cv2.floodFill(window, flood, (0, 0), 0, 0, 0, _FLOOD_OUTSIDE)
        self._sel.fill(0)
        cv2.compare(flood[2:-2, 2:-2], 0, cv2.CMP_EQ, dst=self._sel[by:by + bh, bx:bx + bw])

    def _sums(self, bands: np.ndarray | None) -> np.ndarray:
        """(Σx, 255·count, Σy) over the samples in `_sel`, full-frame pixels; fills band centroids."""
        np.copyto(self._sel32, self._sel)            # 0/255: the scale cancels in every ratio
        tmp = self._tmp
        # np.dot with out= is the allocation-free product here (np.matmul and where= are not).
        pos = self._sampler
        np.dot(self._sel32, pos.xo, out=self._rows)
        np.multiply(self._r1, pos.row_px, out=tmp)
        np.add(self._r0, tmp, out=self._r0)
        np.multiply(self._r1, pos.row_y, out=tmp)
        np.add(self._r2, tmp, out=self._r2)
        np.dot(self._onehot, self._rows, out=self._bandsums)
        if bands is not None:
            if bands is not self._bands:
                self._bands, self._bx, self._by = bands, bands[:, 0], bands[:, 1]
            np.maximum(self._b1, self._tiny, out=self._safe)
            np.divide(self._b0, self._safe, out=self._bx)
            np.divide(self._b2, self._safe, out=self._by)
            for i in range(len(bands)):
                if self._b1[i] <= 0.0:
                    bands[i] = np.nan
        return np.dot(self._ones, self._bandsums, out=self._total)

    def _sampler_for(self, layout: str, shape: tuple[int, ...], scale: int) -> Sampler:
        """The sampler of one input layout and size, built once (a camera delivers one kind)."""
        key = (layout, shape, scale)
        if key not in self._samplers:
            self._samplers[key] = Sampler(layout, shape, self._roi, self._step, scale)
        return self._samplers[key]

    def outline(self) -> list[np.ndarray]:
        """The tracked blob's outline in full-frame pixels, at the sampling grid (allocates)."""
        if not self._label:
            return []
        if self._joined_last:
            np.copyto(self._sel, self._joined)   # _sel may hold another profile
        else:
            cv2.compare(self._labels, self._label, cv2.CMP_EQ, dst=self._sel)
        contours, _ = cv2.findContours(self._sel, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        s = self._step
        origin = np.array([self._roi[0] + s // 2, self._roi[1] + s // 2], np.int32)
        return [c * s + origin for c in contours]
