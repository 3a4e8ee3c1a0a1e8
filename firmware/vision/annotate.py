"""The paper's Fig. 8 overlay: reference vector, centroid, angle text and the tracked contour."""
from __future__ import annotations

import math

import cv2
import numpy as np

from firmware.vision.record import Detection

BLUE, RED, GREEN, WHITE = (255, 0, 0), (0, 0, 255), (0, 200, 0), (255, 255, 255)


def draw_overlay(frame: np.ndarray, det: Detection, outline: list[np.ndarray],
                 reference: tuple[float, float]) -> np.ndarray:
    """A copy of `frame` with the detection drawn on it (allocates; offline use only)."""
    out = frame.copy()
    h, w = out.shape[:2]
    rx, ry = int(round(reference[0])), int(round(reference[1])) - 1
    cv2.arrowedLine(out, (rx, ry), (rx, ry - h // 3), BLUE, 2, tipLength=0.06)   # reference vector
    if outline:
        cv2.drawContours(out, outline, -1, GREEN, 2)
    if det.found:
        c = (int(round(det.cx)), int(round(det.cy)))
        cv2.line(out, (rx, ry), c, BLUE, 2)
        cv2.ellipse(out, c, (14, 14), 0, 180, 360, RED, 2)             # the paper's red semi-circle
        cv2.drawMarker(out, c, RED, cv2.MARKER_CROSS, 24, 2)
        text = "%s  angle %.1f deg  steer %.1f deg" % (det.color, det.angle_deg, det.steering)
    else:
        text = "%s: no line" % det.color
    org = (10, 28)
    cv2.putText(out, text, org, cv2.FONT_HERSHEY_SIMPLEX, 0.7, WHITE, 4, cv2.LINE_AA)
    cv2.putText(out, text, org, cv2.FONT_HERSHEY_SIMPLEX, 0.7, BLUE, 2, cv2.LINE_AA)
    if det.found and not math.isnan(det.angle_deg):
        cv2.putText(out, "%.1f" % det.angle_deg, (rx + 8, ry - 12), cv2.FONT_HERSHEY_SIMPLEX, 0.6,
                    BLUE, 2, cv2.LINE_AA)
    return out
