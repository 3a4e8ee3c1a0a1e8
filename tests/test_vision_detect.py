"""LineDetector on synthetic frames with known ground truth: both modes, and their agreement."""
from __future__ import annotations

import math

import numpy as np
import pytest

from firmware.config import load_config, replace
from firmware.vision import Detection, LineDetector
from tests.synth_frames import FLOOR, floor_to_pixel, line_frame, pixel_to_floor_y, rect, speck

TRUTH_TOL_PX = 2.0    # detected centroid vs the drawn line's pixel centroid
AGREE_TOL_PX = 2.0    # fast vs paper centroid (the bound)
BAND_TOL_PX = 3.0     # band centroids vs the drawn line's pixels in that band
SAMPLING_TOL_PX = 0.5  # fast (step 4) vs fast classifying every pixel (step 1): the sampling error
# Motion blur smears a slanted line sideways and the colour threshold keeps pixels down to about a
# quarter line coverage, so where the slant varies (a curve) the seen line is wider at the top than
# the half-coverage truth: both modes see that, so the truth tolerance is wider there.
TRUTH_TOL_OVERRIDE = {"everything": 3.0}

CFG = load_config()

# name → line_frame arguments; every scene has one yellow line whose pixel centroid is the truth.
SCENES = {
    "straight": dict(),
    "offset_left": dict(offset=-150),
    "offset_right": dict(offset=170, line_width=30),
    "slanted": dict(angle_deg=25, offset=-60),
    "curve_left": dict(curvature=-1.2e-3, offset=60),
    "curve_right": dict(curvature=9e-4, offset=-40, top_width=18, line_width=60),
    "near_left_edge": dict(offset=-300, line_width=36),
    "near_right_edge": dict(offset=298, line_width=40, angle_deg=-3),
    "thin": dict(line_width=14, angle_deg=10),
    "short_far": dict(y_top=0, y_bottom=150, line_width=50, offset=30),
    "noise": dict(noise=12.0, offset=45, curvature=4e-4),
    "gradient_x": dict(gradient=0.45, offset=-80, angle_deg=12),
    "gradient_y": dict(gradient=0.35, gradient_axis="y", curvature=-5e-4),
    "motion_blur": dict(motion_blur=15, offset=20, angle_deg=-20),
    "motion_blur_side": dict(motion_blur=11, motion_angle_deg=0, offset=-30),
    "everything": dict(noise=8.0, gradient=0.3, motion_blur=7, curvature=7e-4, offset=-100,
                       distractors=[speck((520, 80), 10)]),
}


def _detect(mode: str, frame: np.ndarray, cfg=CFG) -> Detection:
    return LineDetector(cfg, mode=mode).detect(frame)


@pytest.mark.parametrize("name", sorted(SCENES))
def test_centroid_matches_truth_and_modes_agree(name: str) -> None:
    scene = line_frame(seed=sorted(SCENES).index(name), **SCENES[name])
    paper = _detect("paper", scene.frame)
    p = (paper.found, paper.cx, paper.cy, paper.area_px, paper.angle_deg, paper.steering)
    fast = _detect("fast", scene.frame)
    assert p[0] and fast.found
    for label, (cx, cy) in (("paper", p[1:3]), ("fast", (fast.cx, fast.cy))):
        err = math.hypot(cx - scene.cx, cy - scene.cy)
        assert err <= TRUTH_TOL_OVERRIDE.get(name, TRUTH_TOL_PX), f"{label}: off by {err:.2f} px"
    assert math.hypot(fast.cx - p[1], fast.cy - p[2]) <= AGREE_TOL_PX
    assert fast.area_px == pytest.approx(p[3], rel=0.08)
    if "motion_blur" not in SCENES[name]:   # blur smears the edges: the drawn area is no truth then
        assert p[3] == pytest.approx(scene.area, rel=0.08)
    assert fast.angle_deg == pytest.approx(p[4], abs=0.5)
    assert fast.steering == pytest.approx(p[5], abs=0.2)


@pytest.mark.parametrize("name", sorted(SCENES))
def test_fast_sampling_error_is_sub_pixel(name: str) -> None:
    scene = line_frame(seed=sorted(SCENES).index(name), **SCENES[name])
    every = LineDetector(replace(CFG, "vision", fast_step=1), mode="fast").detect(scene.frame)
    ref = (every.cx, every.cy, every.area_px)
    fast = _detect("fast", scene.frame)
    assert math.hypot(fast.cx - ref[0], fast.cy - ref[1]) <= SAMPLING_TOL_PX
    assert fast.area_px == pytest.approx(ref[2], rel=0.015)


def test_dim_line_near_the_threshold_biases_paper_not_fast() -> None:
    # 45 % darker at the top: the line's V there (127) nears the profile's floor (102). The paper's
    # blur mixes edge pixels with the floor and drops them below V there, so its line narrows
    # towards the top and its centroid sinks; fast mode (no blur) keeps to the line. Recorded in
    # docs/vision.md: this is where the two modes part by about 2 px.
    scene = line_frame(gradient=0.45, gradient_axis="y", seed=3)
    paper = _detect("paper", scene.frame)
    p = (paper.cx, paper.cy)   # copied: detectors are separate, but keep the habit
    fast = _detect("fast", scene.frame)
    paper_err = math.hypot(p[0] - scene.cx, p[1] - scene.cy)
    fast_err = math.hypot(fast.cx - scene.cx, fast.cy - scene.cy)
    assert fast_err <= 0.5 and paper_err > 1.0 and p[1] > scene.cy
    assert math.hypot(fast.cx - p[0], fast.cy - p[1]) <= 2.5


@pytest.mark.parametrize("mode", ["paper", "fast"])
def test_holes_in_the_tape_count_as_line(mode: str) -> None:
    # Worn patches inside the tape: the paper's external contour encloses them, so its centroid is
    # that of the whole tape; fast mode fills the holes to match (unfilled, it would be ~9 px low).
    scene = line_frame(line_width=60, distractors=[rect((312, 90), (24, 70), FLOOR),
                                                   rect((325, 200), (20, 50), FLOOR)])
    det = _detect(mode, scene.frame)
    assert det.found
    assert math.hypot(det.cx - scene.cx, det.cy - scene.cy) <= TRUTH_TOL_PX
    assert det.area_px == pytest.approx(scene.area, rel=0.05)


def test_no_line_is_not_found_in_both_modes() -> None:
    for scene in (line_frame(line=False), line_frame(line=False, noise=10.0, gradient=0.4)):
        for mode in ("paper", "fast"):
            det = _detect(mode, scene.frame)
            assert not det.found
            assert math.isnan(det.cx) and math.isnan(det.steering) and det.area_px == 0
            assert np.isnan(det.bands).all()


@pytest.mark.parametrize("mode", ["paper", "fast"])
def test_smaller_same_colour_distractor_is_ignored(mode: str) -> None:
    # A large yellow sign high up and to the side: smaller than the line, so the line is chosen.
    scene = line_frame(offset=-120, distractors=[rect((500, 100), (90, 60)), speck((420, 300), 15)])
    det = _detect(mode, scene.frame)
    assert det.found
    assert math.hypot(det.cx - scene.cx, det.cy - scene.cy) <= TRUTH_TOL_PX


@pytest.mark.parametrize("mode", ["paper", "fast"])
def test_larger_blob_wins_like_the_largest_contour_rule(mode: str) -> None:
    # A short thin line and a big yellow patch: the patch is the largest blob, so it is tracked.
    scene = line_frame(line_width=12, y_top=300, distractors=[rect((500, 120), (120, 100))])
    det = _detect(mode, scene.frame)
    assert det.found
    assert abs(det.cx - 500) <= TRUTH_TOL_PX and abs(det.cy - 120) <= TRUTH_TOL_PX


def test_min_area_passes_5cm_tape_at_far_edge_and_rejects_specks() -> None:
    cam = CFG.camera
    geo = dict(height_m=cam.mount_height_m, pitch_deg=cam.mount_pitch_deg, hfov_deg=cam.hfov_deg,
               width=cam.width, image_height=cam.height)
    far = pixel_to_floor_y(0, **geo)
    quad = floor_to_pixel(np.array([[-0.025, far - 0.05], [0.025, far - 0.05], [0.025, far],
                                    [-0.025, far]]), **geo)
    x0, x1 = quad[:, 0].min(), quad[:, 0].max()
    h = int(round(quad[:, 1].max()))
    tape = line_frame(line=False, distractors=[rect(((x0 + x1) / 2, h / 2), (round(x1 - x0), h))])
    speckle = line_frame(line=False, distractors=[speck((200, 100), 12), speck((450, 60), 9)])
    for mode in ("paper", "fast"):
        assert _detect(mode, tape.frame).found, f"{mode}: 5 cm tape at the far edge rejected"
        assert not _detect(mode, speckle.frame).found, f"{mode}: a speck passed min_area_px"


@pytest.mark.parametrize("mode", ["paper", "fast"])
def test_bands_follow_the_line_bottom_first(mode: str) -> None:
    scene = line_frame(curvature=8e-4, offset=-60, y_top=100)
    det = _detect(mode, scene.frame)
    truth = scene.band_truth(CFG.vision.roi, CFG.vision.bands)
    assert det.bands.shape == (CFG.vision.bands, 2) and det.bands.dtype == np.float32
    assert np.array_equal(np.isnan(det.bands[:, 0]), np.isnan(truth[:, 0]))
    have = ~np.isnan(truth[:, 0])
    assert np.isnan(truth[-1, 0]), "the scene leaves the top band empty"
    # The top band with line pixels holds only a sliver of the line: allow a wider tolerance there.
    err = np.abs(det.bands[have] - truth[have]).max(axis=1)
    assert (err[:-1] <= BAND_TOL_PX).all(), err
    assert err[-1] <= 2 * BAND_TOL_PX
    assert (np.diff(det.bands[have, 1]) < 0).all(), "band 0 must be the bottom one"


def test_fast_and_paper_bands_agree() -> None:
    scene = line_frame(angle_deg=-18, curvature=3e-4, noise=5.0)
    a = _detect("paper", scene.frame).bands.copy()
    b = _detect("fast", scene.frame).bands
    assert np.abs(a - b).max() <= BAND_TOL_PX


def test_angle_and_steering_follow_the_paper() -> None:
    det = _detect("fast", line_frame().frame)
    assert det.angle_deg == pytest.approx(0.0, abs=0.3) and det.steering == pytest.approx(0.0, abs=0.1)
    right = _detect("fast", line_frame(offset=150).frame)
    expected = math.degrees(math.atan2(right.cx - 320, 480 - right.cy))
    assert right.angle_deg == pytest.approx(expected, abs=1e-9) and right.angle_deg > 10
    a, b = CFG.steering.input_range_deg
    c, d = CFG.steering.output_range_deg
    assert right.steering == pytest.approx((right.angle_deg - a) * (d - c) / (b - a) + c)
    left = _detect("fast", line_frame(offset=-150).frame)
    assert left.angle_deg < -10 and left.steering < 0


def test_detect_returns_the_same_object_updated_in_place() -> None:
    det = LineDetector(CFG)
    first = det.detect(line_frame(offset=100).frame)
    cx = first.cx
    second = det.detect(line_frame(offset=-100).frame)
    assert second is first and first.cx < cx - 150
    bands, profile = first.bands, first.profiles["yellow"]
    det.detect(line_frame(line=False).frame)
    assert first.bands is bands and not first.found
    assert first.profiles["yellow"] is profile and not profile.found


@pytest.mark.parametrize("mode", ["paper", "fast"])
def test_several_profiles_in_one_call_and_red_wraps(mode: str) -> None:
    cfg = replace(CFG, "vision", detect=("yellow", "red", "blue", "green"))
    scene = line_frame(offset=-100, distractors=[rect((480, 120), (60, 40), "red"),
                                                 rect((520, 380), (50, 50), "blue")])
    det = LineDetector(cfg, mode=mode).detect(scene.frame)
    assert det.color == "yellow" and det.found
    assert set(det.profiles) == {"yellow", "red", "blue", "green"}
    red, blue, green = det.profiles["red"], det.profiles["blue"], det.profiles["green"]
    assert red.found and abs(red.cx - 479.5) <= 2 and abs(red.cy - 119.5) <= 2
    assert blue.found and abs(blue.cx - 519.5) <= 2 and abs(blue.cy - 379.5) <= 2
    assert not green.found
    assert det.profiles["yellow"].cx == det.cx
    # Red whose hue is on both sides of 0 is still one blob: the two hue ranges are OR-ed.
    wrap = line_frame(line=False, distractors=[rect((200, 240), (80, 80), (40, 20, 200)),
                                               rect((280, 240), (80, 80), (20, 40, 200))])
    red_only = LineDetector(cfg, mode=mode, color="red").detect(wrap.frame)
    assert red_only.found and red_only.color == "red"
    assert red_only.cx == pytest.approx(239.5, abs=2) and red_only.area_px > 10000


@pytest.mark.parametrize("mode", ["paper", "fast"])
def test_roi_excludes_what_lies_outside_it(mode: str) -> None:
    cfg = replace(CFG, "vision", roi=(0, 240, 640, 240))
    # The big patch above the ROI would win in a whole-frame search.
    scene = line_frame(offset=60, distractors=[rect((150, 100), (200, 150))])
    det = LineDetector(cfg, mode=mode).detect(scene.frame)
    lower = scene.mask.copy()
    lower[:240] = 0
    ys, xs = np.nonzero(lower)
    assert det.found and abs(det.cx - xs.mean()) <= TRUTH_TOL_PX and abs(det.cy - ys.mean()) <= 2


def test_other_frame_size_rebuilds_buffers_and_scales_roi() -> None:
    det = LineDetector(CFG, mode="fast")
    scene = line_frame(width=320, height=240, offset=40, line_width=20)
    res = det.detect(scene.frame)
    assert res.found and math.hypot(res.cx - scene.cx, res.cy - scene.cy) <= TRUTH_TOL_PX


def test_fast_sampling_matches_the_documented_grid() -> None:
    # Sample (r, i) is ROI pixel (s*i + r % s, s*r + i % s): check what OpenCV's remap gave us.
    cfg = replace(CFG, "vision", roi=(8, 40, 600, 400))
    det = LineDetector(cfg, mode="fast")
    frame = np.random.default_rng(1).integers(0, 256, (480, 640, 3), dtype=np.uint8)
    det.detect(frame)
    s = CFG.vision.fast_step
    r, i = np.mgrid[0:400 // s, 0:600 // s]
    assert np.array_equal(det._pipe._small, frame[40 + s * r + i % s, 8 + s * i + r % s])


@pytest.mark.parametrize("x0", [150.0, 151.0, 152.0, 153.0, 152.5])
def test_fast_centroid_has_no_sampling_phase_bias(x0: float) -> None:
    # A vertical 40 px line at every phase of the 4 px sampling grid: staggered samples average out.
    scene = line_frame(offset=x0 - 300, line_width=40, y_top=101)
    fast = _detect("fast", scene.frame)
    assert abs(fast.cx - scene.cx) <= 0.3 and abs(fast.cy - scene.cy) <= 0.6


@pytest.mark.parametrize("mode", ["paper", "fast"])
def test_odd_sizes_and_random_content_do_not_break_it(mode: str) -> None:
    rng = np.random.default_rng(7)
    det = LineDetector(replace(CFG, "vision", min_area_px=20), mode=mode)
    for h, w in ((16, 16), (47, 33), (481, 643), (480, 640)):
        for _ in range(3):
            frame = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
            res = det.detect(frame)
            if res.found:
                assert 0 <= res.cx <= w - 1 and 0 <= res.cy <= h - 1 and res.area_px >= 20
                assert -90 <= res.angle_deg <= 90
            else:
                assert math.isnan(res.cx) and np.isnan(res.bands).all()


def test_bad_frames_and_options_are_clear_errors() -> None:
    from firmware.vision import VisionError
    with pytest.raises(VisionError, match="unknown vision mode"):
        LineDetector(CFG, mode="quick")
    with pytest.raises(VisionError, match="no colour profile named 'pink'"):
        LineDetector(CFG, color="pink")
    det = LineDetector(CFG)
    with pytest.raises(VisionError, match="HxWx3 uint8"):
        det.detect(np.zeros((480, 640), np.uint8))
    with pytest.raises(VisionError, match="HxWx3 uint8"):
        det.detect(np.zeros((480, 640, 3), np.float32))
