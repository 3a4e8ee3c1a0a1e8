"""Steering laws on rendered frames: sign conventions, ains geometry and curve speed, no allocation."""
import math
import tracemalloc

import pytest

from firmware.config import load_config, replace
from firmware.controllers import make_controller
from firmware.vision import LineDetector
from tests.hil_sim.course import parse_course
from tests.hil_sim.render import Renderer

CFG = replace(load_config(), "loop", speed_m_s=2.0)
CAMERA_CONTROLLERS = ("ains", "grip", "paper", "regions", "donkey")


def course(segments):
    return parse_course({"name": "t", "line_width_m": 0.05, "line_color": "yellow",
                         "floor": {"texture": "plain"}, "segments": segments})


def frame_at(c, x, y, heading):
    return Renderer(c, CFG.camera, noise_sigma=0.0).render(x, y, heading).copy()


def controller_on(name, frame, t_ns=1_000_000):
    ctl = make_controller(CFG, name)
    ctl.reset()
    det = LineDetector(CFG).detect(frame)
    assert det.found
    ctl.update(det, frame, t_ns)
    return ctl, det


@pytest.mark.parametrize("name", CAMERA_CONTROLLERS)
def test_line_to_the_right_means_a_right_turn(name):
    c = course([{"straight": 3.0}])
    frame = frame_at(c, 0.5, 0.06, 0.0)          # vehicle 6 cm left of the line: it appears on the right
    ctl, det = controller_on(name, frame)
    assert det.angle_deg > 0
    assert ctl.curvature_1pm < 0 and ctl.speed_m_s > 0


@pytest.mark.parametrize("radius", [0.8, 1.5, 3.0])
def test_ains_on_an_arc_commands_the_arc(radius):
    # On the line and tangent to a left arc, pure pursuit's curvature is the arc's (no latency
    # prediction at standstill): the camera model, the renderer and the law agree.
    c = course([{"straight": 0.2}, {"arc": {"radius": radius, "angle_deg": 90}}])
    x, y, h = c.pose_at(0.2)
    ctl, _ = controller_on("ains", frame_at(c, x, y, h))
    assert ctl.curvature_1pm == pytest.approx(1.0 / radius, rel=0.06)


def test_ains_slows_for_a_tight_curve_and_not_on_a_straight():
    tight = course([{"straight": 0.2}, {"arc": {"radius": 0.5, "angle_deg": 180}}])
    x, y, h = tight.pose_at(0.25)
    ctl, _ = controller_on("ains", frame_at(tight, x, y, h))
    assert ctl.speed_m_s <= math.sqrt(CFG.control.lat_acc_m_s2 * 0.5) * 1.05
    straight = course([{"straight": 3.0}])
    ctl, _ = controller_on("ains", frame_at(straight, 0.5, 0.0, 0.0))
    assert ctl.speed_m_s == CFG.loop.speed_m_s


@pytest.mark.parametrize("name", CAMERA_CONTROLLERS)
def test_update_allocates_nothing_sizeable(name):
    c = course([{"straight": 0.2}, {"arc": {"radius": 1.0, "angle_deg": 90}}])
    frame = frame_at(c, 0.0, 0.01, 0.05)
    ctl = make_controller(CFG, name)
    det = LineDetector(CFG).detect(frame)
    for i in range(5):
        ctl.update(det, frame, i * 33_000_000)
    tracemalloc.start()
    worst = 0
    try:
        for i in range(5, 40):
            tracemalloc.reset_peak()
            base = tracemalloc.get_traced_memory()[0]
            ctl.update(det, frame, i * 33_000_000)
            worst = max(worst, tracemalloc.get_traced_memory()[1] - base)
    finally:
        tracemalloc.stop()
    assert worst < 4096, f"{name}: {worst} bytes per update()"
