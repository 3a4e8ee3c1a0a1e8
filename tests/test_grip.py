"""The `grip` controller: its speed plan brakes before a curve, not in it, and on the default course at
the top speed it never reaches the tyres' grip (direct mode: the same controller and vision code as
the vehicle program, the Python MCU model; a run is deterministic)."""
import math

import numpy as np
import pytest

from firmware.config import load_config, replace
from firmware.controllers.speed_plan import SpeedPlan
from tests.hil_sim import direct
from tests.hil_sim.course import load_course, parse_course
from tests.hil_sim.faults import parse_faults
from tests.hil_sim.floor import floor_fields
from tests.hil_sim.vehicle import PlantParams

TOP = 2.5
GRIP = PlantParams().grip_m_s2          # the simulated tyres (the controller has its own config value)


def test_plan_brakes_before_the_curve_and_not_earlier():
    lat, decel, radius, entry = 3.6, 4.5, 0.7, 0.40
    plan = SpeedPlan(TOP)
    plan.add(0.0, 0.0, lat)                       # straight under the vehicle ...
    plan.add(entry, 1.0 / radius, lat)            # ... an arc from 0.40 m on
    v_curve = math.sqrt(lat * radius)
    for s in np.linspace(0.0, entry, 21):
        brake_bound = math.sqrt(v_curve ** 2 + 2.0 * decel * (entry - s))
        assert plan.speed_at(s, decel) == pytest.approx(min(TOP, brake_bound))
    assert plan.speed_at(entry, decel) == pytest.approx(v_curve)          # at the entry: the curve's speed
    assert plan.speed_at(entry + 0.1, decel) == pytest.approx(v_curve)    # and in it
    far = entry + (TOP ** 2 - v_curve ** 2) / (2.0 * decel)
    assert plan.speed_at(-(far - entry) - 0.2, decel) == TOP              # farther back: no braking yet


def test_plan_limit_beyond_the_view_holds_like_a_curve():
    plan = SpeedPlan(TOP)
    plan.add(0.0, 0.0, 3.6)
    plan.limit(0.5, 1.0)                          # the view ends at 0.5 m: at most 1 m/s beyond
    assert plan.speed_at(0.1, 5.0) == pytest.approx(math.sqrt(1.0 + 2.0 * 5.0 * 0.4))
    plan.clear()
    assert plan.speed_at(0.0, 5.0) == TOP         # nothing known: only the top speed


def drive(course, speed=TOP):
    """One direct-mode run of `grip`; (report, world)."""
    cfg = replace(load_config(), "loop", speed_m_s=speed)
    rep, world = direct.run_direct(course, cfg, "grip", parse_faults(""))
    rep.update(floor_fields(course, cfg.drive, GRIP, rep))
    return rep, world


@pytest.mark.parametrize("radius", [0.5, 0.7, 1.0])
def test_the_vehicle_reaches_a_curve_at_its_grip_speed(radius):
    # 4 m of straight at the top speed, then an arc: the entry must be at or below the speed the
    # arc holds, so the braking happened on the straight (the curve first seen at the view's far end).
    course = parse_course({"name": "brake", "line_width_m": 0.05, "line_color": "yellow",
                           "floor": {"texture": "plain"},
                           "segments": [{"straight": 4.0}, {"arc": {"radius": radius, "angle_deg": 90}},
                                        {"straight": 1.0}]})
    rep, world = drive(course)
    assert rep["completed"] and rep["slide_s"] == 0.0, rep
    s, v = np.asarray(world.recorder.s), np.asarray(world.recorder.v)
    assert v[s < 3.0].max() > 2.0                                 # it was fast on the straight
    at_entry = v[np.searchsorted(s, 4.0)]
    assert at_entry <= math.sqrt(GRIP * radius), at_entry


def test_no_sliding_on_the_default_course_at_the_top_speed():
    rep, _ = drive(load_course())
    assert rep["completed"], rep
    assert rep["slide_s"] == 0.0 and rep["max_lat_acc_m_s2"] < GRIP, rep
    assert rep["line_lost_events"] == 0 and rep["max_cte_m"] < 0.05, rep
    assert rep["time_over_floor"] < 1.2, rep        # regression guard (measured 1.140: docs/controllers.md)
