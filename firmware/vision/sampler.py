"""The fast pipeline's first stage: one sample per cell, as BGR, from the bytes a camera delivers.

A sampler fills the pipeline's sh×sw BGR sample image from one input layout and knows where each
sample lies in the full camera frame (the centroid uses those true positions):

    BGR3   an H×W×3 BGR image at 1/scale of the camera frame (scale 1: what every backend gave so
           far; 2, 4, 8: a JPEG decoded by libjpeg at reduced scale)
    YUYV   packed 4:2:2 (Y0 U Y1 V), H×2W bytes (or H×W×2, OpenCV's own shape for it): what a UVC
           camera sends uncompressed
    YU12   planar 4:2:0 (I420: Y plane, then U, then V), H·3/2×W bytes: Picamera2's `lores` stream

One `cv2.remap` (nearest) gathers the samples. For YUV input the map reads the three bytes of each
sample straight out of the camera's buffer (seen as one byte plane), so the sampled image is YUV
with no full-frame conversion; a 3×4 `cv2.transform` then turns only those samples into BGR and the
classification downstream (HSV, the profile bounds) is the BGR path's, unchanged.

Sample (row r, column i) of the grid covers full-frame cell (x + s·i, y + s·r) of the ROI (step s).
At scale f the input pixel is chosen on the reduced grid with step s/f, staggered as in full frames
(column offset = r mod s/f, row offset = i mod s/f); a reduced pixel j averages full-frame pixels
f·j … f·j + f − 1, so its position is f·j + (f − 1)/2.
"""
from __future__ import annotations

import numpy as np

import cv2

LAYOUTS = ("BGR3", "YUYV", "YU12")

# YUV → BGR, rows B, G, R over (Y, U, V, 1). UVC cameras send BT.601 "studio" range (Y 16–235); the
# coefficients are OpenCV's own COLOR_YUV2BGR_YUYV ones, so a sample converts as the full frame would.
BT601_LIMITED = np.array([[1.164, 2.018, 0.0, -16 * 1.164 - 128 * 2.018],
                          [1.164, -0.391, -0.813, -16 * 1.164 + 128 * (0.391 + 0.813)],
                          [1.164, 0.0, 1.596, -16 * 1.164 - 128 * 1.596]], np.float32)
# libcamera's sYCC (JPEG) full range, which the picamera2 backend asks the ISP for.
BT601_FULL = np.array([[1.0, 1.772, 0.0, -128 * 1.772],
                       [1.0, -0.344136, -0.714136, 128 * (0.344136 + 0.714136)],
                       [1.0, 0.0, 1.402, -128 * 1.402]], np.float32)
MATRICES = {"YUYV": BT601_LIMITED, "YU12": BT601_FULL}


def reduced_scale(step: int) -> int:
    """The coarsest libjpeg scale (1, 2, 4, 8) that still gives the fast path one pixel per sample."""
    return next(f for f in (8, 4, 2, 1) if step % f == 0)


def input_size(layout: str, shape: tuple[int, ...]) -> tuple[int, int]:
    """(width, height) in pixels of an input buffer of `layout` with numpy `shape`."""
    if layout == "YUYV":
        return (shape[1], shape[0]) if len(shape) == 3 else (shape[1] // 2, shape[0])
    if layout == "YU12":
        return shape[1], shape[0] * 2 // 3
    return shape[1], shape[0]


class Sampler:
    """Gathers the sample grid of `roi` (full-frame pixels, step s) from one layout at one scale."""

    __slots__ = ("layout", "shape", "xo", "row_px", "row_y", "_map", "_yuv", "_yuv3", "_matrix",
                 "_window")

    def __init__(self, layout: str, shape: tuple[int, ...], roi: tuple[int, int, int, int],
                 step: int, scale: int) -> None:
        x, y, w, h = roi
        s, f = step, scale
        sw, sh = w // s, h // s
        sr = max(1, s // f)                            # step on the input grid
        iw, ih = input_size(layout, shape)
        x0 = max(0, min(x // f, iw - sr * sw))         # ROI origin on the input grid, kept inside
        y0 = max(0, min(y // f, ih - sr * sh))
        col, row = np.arange(sw), np.arange(sh)
        px, py = row % sr, col % sr                    # x phase per row, y phase per column
        cx = x0 + sr * col[None, :] + px[:, None]      # input pixel of each sample
        cy = y0 + sr * row[:, None] + py[None, :]
        # Full-frame position of sample (r, i) = (xo[i, 0] + row_px[r], row_y[r] + xo[i, 2]): per
        # row, mask @ xo sums (x part, count, y phase) and the row's own parts are added times the
        # count (FastPipeline._sums).
        half = (f - 1) / 2.0
        self.xo = np.ascontiguousarray(np.stack([f * (x0 + sr * col) + half, np.ones(sw), f * py],
                                                axis=1).astype(np.float32))
        self.row_px = (f * px).astype(np.float32)
        self.row_y = (f * (y0 + sr * row) + half).astype(np.float32)
        self.layout, self.shape = layout, tuple(shape)
        self._matrix = MATRICES.get(layout)
        self._window = None
        if layout == "BGR3":
            self._map = _as_map(cx, cy)
            self._yuv = self._yuv3 = None
            if sr == 1:        # one input pixel per sample (a JPEG decoded at 1/step): no gather
                self._window = (slice(y0, y0 + sh), slice(x0, x0 + sw))
            return
        addr = _yuv_addresses(layout, cx, cy, iw, ih)             # (sh, sw, 3): byte offsets
        stride = int(np.prod(shape[1:]))                           # bytes per row
        self._map = _as_map((addr % stride).reshape(sh, 3 * sw), (addr // stride).reshape(sh, 3 * sw))
        self._yuv = np.empty((sh, 3 * sw), np.uint8)
        self._yuv3 = self._yuv.reshape(sh, sw, 3)                  # the same bytes as YUV pixels

    def sample(self, src: np.ndarray, dst: np.ndarray) -> np.ndarray:
        """The sh×sw×3 BGR samples of `src` (a buffer of this sampler's layout and shape): `dst`
        filled, or a view of `src` when its pixels are the samples already."""
        if self._window is not None:
            return src[self._window]
        if self._yuv is None:
            return cv2.remap(src, self._map, None, cv2.INTER_NEAREST, dst=dst)
        if src.ndim == 3:                              # H×W×2 YUYV: the same bytes as H×2W
            src = src.reshape(src.shape[0], -1)
        cv2.remap(src, self._map, None, cv2.INTER_NEAREST, dst=self._yuv)
        return cv2.transform(self._yuv3, self._matrix, dst=dst)


def _as_map(cx: np.ndarray, cy: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(np.stack([cx, cy], axis=2).astype(np.int16))


def _yuv_addresses(layout: str, cx: np.ndarray, cy: np.ndarray, w: int, h: int) -> np.ndarray:
    """Byte offsets of each sample's Y, U and V in the camera's buffer, (sh, sw, 3)."""
    if layout == "YUYV":                     # Y0 U Y1 V per pixel pair, rows of 2w bytes
        row, pair = cy * 2 * w, 4 * (cx // 2)
        return np.stack([row + 2 * cx, row + pair + 1, row + pair + 3], axis=2)
    if layout == "YU12":                     # Y plane w×h, then U and V planes (w/2)×(h/2)
        chroma = (cy // 2) * (w // 2) + cx // 2
        return np.stack([cy * w + cx, w * h + chroma, w * h + (w // 2) * (h // 2) + chroma], axis=2)
    raise ValueError(f"unknown frame layout {layout!r} (have {', '.join(LAYOUTS)})")
