"""Dashed and broken tape: fast mode joins a line's dashes, paper mode keeps the largest dash."""
from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from firmware.config import load_config
from firmware.vision import LineDetector
from tests.synth_frames import dash_spans, line_frame, rect

CFG = load_config()
SOLID_TOL_DEG = 5.0   # fast mode on the dashed tape vs fast mode on the same tape drawn solid
PAPER_OFF_DEG = 15.0  # how far the largest single dash steers from the solid tape in these scenes

# name → (line_frame arguments, dash spans): scenes where the largest dash is not the line's middle.
DASHED = {
    # a left curve: the largest dash is the near one, the line bends away above it
    "curve_left": (dict(curvature=-1e-3, offset=20, top_width=16, line_width=44), dash_spans(90, 60)),
    # a slanted line with long near gaps: the largest dash is the near one, far to the left
    "slanted_long_gaps": (dict(angle_deg=20, offset=-60, top_width=16, line_width=44),
                          dash_spans(60, 110, shrink=0.8)),
    "slanted": (dict(angle_deg=20, offset=-60, top_width=16, line_width=44), dash_spans(90, 60)),
    "curve_left_phase": (dict(curvature=-1e-3, offset=20, top_width=16, line_width=44),
                         dash_spans(70, 90, phase=30)),
}


def _largest_dash_centroid(mask: np.ndarray) -> tuple[float, float]:
    _, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    k = 1 + int(stats[1:, cv2.CC_STAT_AREA].argmax())
    ys, xs = np.nonzero(labels == k)
    return float(xs.mean()), float(ys.mean())


@pytest.mark.parametrize("name", sorted(DASHED))
def test_fast_mode_steers_on_dashes_as_on_the_solid_tape(name: str) -> None:
    kw, spans = DASHED[name]
    solid, dashed = line_frame(**kw), line_frame(dashes=spans, **kw)
    fast, paper = LineDetector(CFG, mode="fast"), LineDetector(CFG, mode="paper")
    want = fast.detect(solid.frame).angle_deg
    got = fast.detect(dashed.frame)
    assert got.found
    assert abs(got.angle_deg - want) <= SOLID_TOL_DEG, (got.angle_deg, want)
    # the scene does show the failure: the paper's largest-dash rule steers far off
    p = paper.detect(dashed.frame)
    assert abs(p.angle_deg - paper.detect(solid.frame).angle_deg) >= PAPER_OFF_DEG


@pytest.mark.parametrize("name", sorted(DASHED))
def test_paper_mode_stays_literal_on_dashes(name: str) -> None:
    kw, spans = DASHED[name]
    dashed = line_frame(dashes=spans, **kw)
    det = LineDetector(CFG, mode="paper").detect(dashed.frame)
    cx, cy = _largest_dash_centroid(dashed.mask)
    assert det.found and math.hypot(det.cx - cx, det.cy - cy) <= 2.0


def test_joined_dashes_leave_the_gaps_out() -> None:
    # The joined line's area is its dashes' area: the bridged gaps are not counted as tape.
    kw, spans = DASHED["curve_left"]
    dashed = line_frame(dashes=spans, **kw)
    det = LineDetector(CFG, mode="fast").detect(dashed.frame)
    assert det.area_px == pytest.approx(dashed.area, rel=0.05)
    assert det.area_px < 0.8 * line_frame(**kw).area


def test_a_distractor_beside_a_solid_line_changes_nothing() -> None:
    # Clutter outside the join's reach (more than 18 px to the side) leaves the answer as it was.
    fast = LineDetector(CFG, mode="fast")
    plain = fast.detect(line_frame(offset=-60).frame)
    ref = (plain.cx, plain.cy, plain.area_px)
    det = fast.detect(line_frame(offset=-60, distractors=[rect((420, 300), (40, 40))]).frame)
    assert (det.cx, det.cy, det.area_px) == ref


def test_dash_spans_shrink_towards_the_top() -> None:
    spans = dash_spans(90, 60)
    assert spans[0] == (390, 479)
    lengths = [b - t + 1 for t, b in spans]
    assert lengths[0] == 90 and all(a > b for a, b in zip(lengths, lengths[1:]))
    gaps = [spans[i][0] - spans[i + 1][1] - 1 for i in range(len(spans) - 1)]
    assert gaps[0] == 60 and gaps[1] == 45
    scene = line_frame(dashes=spans)
    rows = np.nonzero(scene.mask.any(axis=1))[0]
    assert 330 not in rows and 300 in rows and 479 in rows
