"""Region-of-interest geometry shared by both pipelines: the ROI for a frame size, and its bands."""
from __future__ import annotations

import numpy as np

from firmware.config import Config


def roi_for(cfg: Config, width: int, height: int) -> tuple[int, int, int, int]:
    """`[vision] roi` (given for the camera's frame size) scaled to a width×height frame, clipped."""
    x, y, w, h = cfg.vision.roi
    cw, ch = cfg.camera.width, cfg.camera.height
    if (cw, ch) != (width, height):
        x, w = round(x * width / cw), round(w * width / cw)
        y, h = round(y * height / ch), round(h * height / ch)
    x, y = min(max(x, 0), width - 1), min(max(y, 0), height - 1)
    return x, y, max(1, min(w, width - x)), max(1, min(h, height - y))


def band_edges(h: int, n: int) -> np.ndarray:
    """Row edges (ROI-relative, n + 1 of them, top to bottom) of n equal horizontal bands."""
    return (np.arange(n + 1) * h) // n


def band_of_rows(rows: np.ndarray, h: int, n: int) -> np.ndarray:
    """Band index (0 = bottom band) of each ROI-relative row."""
    top_index = np.searchsorted(band_edges(h, n), rows, side="right") - 1   # 0 = top band
    return (n - 1) - np.clip(top_index, 0, n - 1)
