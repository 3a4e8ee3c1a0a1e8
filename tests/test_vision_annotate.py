"""The --annotate overlay: its text reads the same on any floor (an opaque label box)."""
from __future__ import annotations

import numpy as np
import pytest

from firmware.vision import Detection
from firmware.vision.annotate import draw_overlay

# BGR floors: black, the dark grey where dark blue text vanished, dark blue, white, the tape itself
FLOORS = [(0, 0, 0), (60, 60, 60), (90, 20, 10), (255, 255, 255), (0, 210, 230)]
TEXT_AREA = (slice(8, 32), slice(8, 118))    # rows, cols: inside the shortest status text


def _luminance(bgr: np.ndarray) -> np.ndarray:
    """WCAG relative luminance of BGR uint8 pixels."""
    c = bgr[..., ::-1].astype(float) / 255.0
    lin = np.where(c <= 0.03928, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
    return lin @ np.array([0.2126, 0.7152, 0.0722])


def _det(found: bool) -> Detection:
    det = Detection("yellow", ("yellow",), 8)
    if found:
        det.found, det.cx, det.cy, det.area_px = True, 400.0, 200.0, 5000.0
        det.angle_deg, det.steering = 21.3, 12.0
    return det


@pytest.mark.parametrize("found", [True, False])
def test_text_reads_the_same_on_every_floor(found: bool) -> None:
    outs = [draw_overlay(np.full((480, 640, 3), f, np.uint8), _det(found), [], (320.0, 480.0))
            for f in FLOORS]
    areas = [o[TEXT_AREA] for o in outs]
    for floor, area in zip(FLOORS[1:], areas[1:]):
        assert np.array_equal(area, areas[0]), f"the text area shows the floor {floor}"
    lum = _luminance(areas[0])
    ratio = (lum.max() + 0.05) / (lum.min() + 0.05)
    assert ratio >= 7.0, f"text contrast {ratio:.1f}:1 (WCAG AAA asks 7:1)"
    assert (lum > 0.5).sum() > 50, "no light text drawn"
