"""The paper's Fig. 8 overlay: reference vector, centroid, angle text and the tracked contour.

Text sits on an opaque dark label box (white on near-black, contrast ratio ~18:1) and every line is
drawn over a black outline, so the overlay reads the same on a dark floor, a white one or the tape.
"""
from __future__ import annotations

import math

import cv2
import numpy as np

from firmware.vision.record import Detection

BLUE, RED, GREEN, WHITE = (255, 0, 0), (0, 0, 255), (0, 200, 0), (255, 255, 255)
CYAN = (255, 255, 0)           # the reference vector: light, so it shows on dark floors too
LABEL_BG = (20, 20, 20)        # the opaque box behind every text
OUTLINE = (0, 0, 0)
FONT, SCALE, THICK = cv2.FONT_HERSHEY_SIMPLEX, 0.6, 1


def label(img: np.ndarray, text: str, org: tuple[int, int]) -> tuple[int, int, int, int]:
    """White `text` on an opaque dark box whose top-left corner is `org`; returns the box x, y, w, h."""
    (tw, th), base = cv2.getTextSize(text, FONT, SCALE, THICK)
    pad = 4
    h, w = img.shape[:2]
    x = min(max(0, org[0]), max(0, w - tw - 2 * pad))
    y = min(max(0, org[1]), max(0, h - th - base - 2 * pad))
    bw, bh = tw + 2 * pad, th + base + 2 * pad
    cv2.rectangle(img, (x, y), (x + bw - 1, y + bh - 1), LABEL_BG, cv2.FILLED)
    cv2.putText(img, text, (x + pad, y + pad + th), FONT, SCALE, WHITE, THICK, cv2.LINE_AA)
    return x, y, bw, bh


def _line(img: np.ndarray, p0, p1, colour, arrow: bool = False) -> None:
    """A 2-px line over a 4-px black outline (visible on light and dark floors alike)."""
    draw = cv2.arrowedLine if arrow else cv2.line
    extra = {"tipLength": 0.06} if arrow else {}
    draw(img, p0, p1, OUTLINE, 4, cv2.LINE_AA, **extra)
    draw(img, p0, p1, colour, 2, cv2.LINE_AA, **extra)


def draw_overlay(frame: np.ndarray, det: Detection, outline: list[np.ndarray],
                 reference: tuple[float, float]) -> np.ndarray:
    """A copy of `frame` with the detection drawn on it (allocates; offline use only)."""
    out = frame.copy()
    h, w = out.shape[:2]
    rx, ry = int(round(reference[0])), int(round(reference[1])) - 1
    _line(out, (rx, ry), (rx, ry - h // 3), CYAN, arrow=True)   # reference vector
    if outline:
        cv2.drawContours(out, outline, -1, OUTLINE, 4)
        cv2.drawContours(out, outline, -1, GREEN, 2)
    if det.found:
        c = (int(round(det.cx)), int(round(det.cy)))
        _line(out, (rx, ry), c, CYAN)
        cv2.ellipse(out, c, (14, 14), 0, 180, 360, OUTLINE, 4)
        cv2.ellipse(out, c, (14, 14), 0, 180, 360, RED, 2)             # the paper's red semi-circle
        cv2.drawMarker(out, c, OUTLINE, cv2.MARKER_CROSS, 24, 4)
        cv2.drawMarker(out, c, RED, cv2.MARKER_CROSS, 24, 2)
        text = "%s  angle %.1f deg  steer %.1f deg" % (det.color, det.angle_deg, det.steering)
    else:
        text = "%s: no line" % det.color
    label(out, text, (6, 6))
    if det.found and not math.isnan(det.angle_deg):
        label(out, "%.1f" % det.angle_deg, (rx + 8, ry - 36))
    return out
