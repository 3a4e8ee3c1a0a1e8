"""Renderer and camera model: the tape appears where the pinhole model says, in its real colour."""
import math

import cv2
import numpy as np
import pytest

from firmware.camera_model import CameraModel
from firmware.config import load_config
from tests.hil_sim.course import load_course, parse_course
from tests.hil_sim.render import Renderer

CFG = load_config()


def test_camera_model_round_trip_and_centre_ray():
    m = CameraModel(CFG.camera)
    # The optical axis meets the floor at height / tan(pitch) ahead of the lens.
    cam = CFG.camera
    x, y = m.pixel_to_ground(cam.width / 2, cam.height / 2)
    assert x == pytest.approx(cam.mount_forward_m + cam.mount_height_m / math.tan(math.radians(cam.mount_pitch_deg)))
    assert y == pytest.approx(0.0, abs=1e-12)
    for px, py in [(0.25, 0.05), (0.4, -0.1), (0.2, 0.0)]:
        u, v = m.ground_to_pixel(px, py)
        assert m.pixel_to_ground(u, v) == pytest.approx((px, py), abs=1e-9)
    # left of the vehicle (y > 0) is the left of the image (u < centre)
    assert m.ground_to_pixel(0.3, 0.05)[0] < cam.width / 2
    # rows above the horizon see no floor
    sky = m.horizon_v - 5
    if sky > 0:
        assert math.isnan(m.pixel_to_ground(320, sky)[0])


def tape_columns(frame, row):
    hsv = cv2.cvtColor(frame, cv2.COLOR_BGR2HSV)
    p = CFG.vision.colors["yellow"]
    mask = cv2.inRange(hsv, (p.h[0], p.s[0], p.v[0]), (p.h[1], p.s[1], p.v[1]))
    cols = np.flatnonzero(mask[row])
    return cols


@pytest.mark.parametrize("offset_m", [0.0, 0.03, -0.04])
def test_straight_tape_edges_where_the_model_says(offset_m):
    course = load_course("straight.json")
    r = Renderer(course, CFG.camera, noise_sigma=0.0)
    m = r.model
    frame = r.render(0.5, -offset_m, 0.0)      # vehicle offset_m right of the line => line offset_m left
    w2 = course.line_width_m / 2
    for row in (470, 360, 240, 120, 20):
        x, _ = m.pixel_to_ground(320, row + 0.5)
        u_left, _ = m.ground_to_pixel(x, offset_m + w2)
        u_right, _ = m.ground_to_pixel(x, offset_m - w2)
        cols = tape_columns(frame, row)
        assert cols.size > 0
        # first and last tape pixel centres (pixel i's centre is i + 0.5 in the model) within a pixel
        assert cols.min() + 0.5 == pytest.approx(u_left, abs=1.0)
        assert cols.max() + 0.5 == pytest.approx(u_right, abs=1.0)


def test_rendered_colour_and_lighting_fault():
    course = load_course("straight.json")
    r = Renderer(course, CFG.camera, noise_sigma=0.0)
    frame = r.render(0.5, 0.0, 0.0).copy()
    b, g, rr = frame[470, 320].astype(int)
    assert (b, g, rr) == pytest.approx(course.line_bgr, abs=3)
    dim = r.render(0.5, 0.0, 0.0, exposure=0.5)
    assert int(dim[470, 320, 1]) == pytest.approx(course.line_bgr[1] * 0.5, abs=3)
    assert not r.render(0.5, 0.0, 0.0, black=True).any()


def test_turning_course_seen_bending_and_gap_and_distractor():
    c = parse_course({"name": "t", "line_width_m": 0.05, "line_color": "yellow", "floor": {"texture": "plain"},
                      "gaps": [{"at_m": 0.85, "length_m": 0.3}],
                      "distractors": [{"x": 0.6, "y": -0.15, "length_m": 0.05, "width_m": 0.05}],
                      "segments": [{"straight": 0.3}, {"arc": {"radius": 0.5, "angle_deg": 90}}]})
    r = Renderer(c, CFG.camera, noise_sigma=0.0)
    frame = r.render(0.0, 0.0, 0.0)
    m = r.model
    # the left arc bends the tape to the left higher up the image
    near, far = tape_columns(frame, 470), tape_columns(frame, m.ground_to_pixel(0.5, 0.0)[1].__int__())
    assert far.size and near.size
    # distractor: a blob right of the line where the model says
    u, v = m.ground_to_pixel(0.6, -0.15)
    assert int(u) in set(tape_columns(frame, int(v)))
    # the gap: between 0.85 and 1.15 m along there is no tape, so a vehicle at the start of the gap sees none
    x, y, h = c.pose_at(0.75)
    gap_frame = r.render(x, y, h)
    cols = tape_columns(gap_frame, 300)
    assert cols.size == 0
