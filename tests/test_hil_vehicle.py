"""Vehicle kinematics: straight, arcs, dead-band, encoders, Ackermann servo decoding, grip limit."""
import math

import pytest

from firmware.config import load_config, replace
from tests.hil_sim.vehicle import PlantParams, Vehicle

CFG = load_config()
QUIET = PlantParams(slip_noise=0.0)


def drive(v, out_a, out_b, seconds):
    for _ in range(int(seconds * 1000)):
        v.step(out_a, out_b, 0.001)


def test_straight_speed_and_encoders():
    v = Vehicle(CFG.drive, (0.0, 0.0, 0.0), QUIET)
    drive(v, 500, 500, 2.0)
    p = QUIET
    expect = (0.5 - p.static_deadband) / (1 - p.static_deadband) * p.free_speed_m_s
    assert v.speed == pytest.approx(expect, rel=1e-3)
    assert abs(v.y) < 1e-9 and v.heading == 0.0
    a, b = v.encoders()
    assert a == b == math.floor(v.travel[0] * CFG.drive.ticks_per_m)
    assert v.path_m == pytest.approx(v.x, rel=1e-9)


def test_deadband_holds_still():
    v = Vehicle(CFG.drive, (0.0, 0.0, 0.0), QUIET)
    drive(v, 40, -40, 1.0)
    assert v.speed == 0.0 and v.encoders() == (0, 0)


def test_differential_arc_radius():
    v = Vehicle(CFG.drive, (0.0, 0.0, 0.0), QUIET)
    drive(v, 300, 400, 3.0)                   # right wheel faster: left turn
    r = v.speed / v.yaw_rate
    tl, tr = v.wheel
    assert r == pytest.approx(CFG.drive.track_m / 2 * (tr + tl) / (tr - tl), rel=1e-6)
    assert v.yaw_rate > 0


def test_grip_limit_slides():
    v = Vehicle(CFG.drive, (0.0, 0.0, 0.0), QUIET)
    drive(v, 0, 900, 1.0)                     # pivot hard at speed: far beyond 4 m/s^2
    drive(v, 600, 1000, 1.0)
    assert v.sliding and v.slide_s > 0
    assert abs(v.speed * v.yaw_rate) == pytest.approx(QUIET.grip_m_s2, rel=1e-6)


def test_ackermann_servo_and_esc():
    drv = replace(CFG, "drive", type="ackermann").drive
    v = Vehicle(drv, (0.0, 0.0, 0.0), QUIET)
    drive(v, 1250, 1750, 2.0)                 # servo below centre = left; ESC half forward
    assert v.steer_deg == pytest.approx(drv.max_steer_deg / 2)
    assert v.yaw_rate == pytest.approx(v.speed * math.tan(math.radians(v.steer_deg)) / drv.wheel_base_m)
    assert v.speed > 0 and v.encoders()[0] == v.encoders()[1]


def test_ackermann_vehicle_completes_the_small_course_in_direct_mode():
    from tests.hil_sim.course import load_course
    from tests.hil_sim.direct import run_direct
    from tests.hil_sim.faults import parse_faults
    cfg = replace(replace(CFG, "drive", type="ackermann"), "loop", speed_m_s=1.0)
    rep, world = run_direct(load_course("small.json"), cfg, "ains", parse_faults(""))
    assert rep["completed"] and rep["line_lost_events"] == 0 and rep["rms_cte_m"] < 0.01
    assert 0.9 < rep["mean_speed_m_s"] < 1.15          # the ESC runs open loop
    assert world.vehicle.ackermann
