"""The course's physical floor (tests/hil_sim/floor.py) on courses whose floor is worked out by hand,
and the floor in the report, the summary and the compare table."""
from __future__ import annotations

import math
from pathlib import Path

import pytest

from firmware.config import load_config
from tests.hil_sim import rig, summary
from tests.hil_sim.course import parse_course
from tests.hil_sim.faults import parse_faults
from tests.hil_sim.floor import (Limits, curvature_steps, floor_fields, floor_text, floor_time_s,
                                 speed_profile)
from tests.hil_sim.vehicle import PlantParams

LIM = Limits(top_m_s=2.5, grip_m_s2=4.0, accel_m_s2=3.0, decel_m_s2=5.0)
ACC_TO_TOP_M = 2.5 ** 2 / (2 * 3.0)          # 1.0417 m from rest to 2.5 m/s at 3 m/s^2


def test_the_limits_are_the_simulators():
    cfg = load_config()
    assert Limits.of(cfg.drive, PlantParams().grip_m_s2) == LIM


def test_straight_accelerates_from_rest_to_top_speed_and_crosses_the_end_at_speed():
    # 0.833 s to reach 2.5 m/s over 1.042 m, the other 8.958 m at 2.5 m/s: 4.4167 s
    expected = 2.5 / 3.0 + (10.0 - ACC_TO_TOP_M) / 2.5
    assert floor_time_s([("straight", 10.0, 0.0)], LIM) == pytest.approx(expected, abs=1e-4)


def test_short_straight_never_reaches_top_speed():
    # 0.5 m at 3 m/s^2 from rest: t = sqrt(2 d / a) = 0.577 s
    assert floor_time_s([("straight", 0.5, 0.0)], LIM) == pytest.approx(math.sqrt(2 * 0.5 / 3.0), abs=1e-6)


@pytest.mark.parametrize("radius", [1.0, 0.5])
def test_straight_then_arc_brakes_to_the_grip_speed_before_the_arc(radius):
    """5 m straight, then a quarter circle: up to 2.5 m/s, cruise, brake at 5 m/s^2 to sqrt(grip R)
    so the arc starts at its grip speed, and the whole arc at that speed."""
    v_arc = math.sqrt(4.0 * radius)                          # 2.0 (R 1 m) or 1.414 m/s (R 0.5 m)
    brake_m = (2.5 ** 2 - v_arc ** 2) / (2 * 5.0)
    expected = (2.5 / 3.0 + (5.0 - ACC_TO_TOP_M - brake_m) / 2.5 + (2.5 - v_arc) / 5.0
                + radius * math.pi / 2 / v_arc)
    segs = [("straight", 5.0, 0.0), ("arc", radius, 90.0)]
    assert floor_time_s(segs, LIM) == pytest.approx(expected, abs=1e-4)
    ds, kappa = curvature_steps(segs)
    v = speed_profile(ds, kappa, LIM)
    entry = int(round(5.0 / ds[0]))                          # the point where the arc begins
    assert v[entry] == pytest.approx(v_arc, abs=1e-9)
    assert v.max() == pytest.approx(2.5)
    assert (v[entry:] <= v_arc + 1e-9).all()                  # never above the grip in the arc


def test_a_station_stop_comes_to_rest_and_waits_its_dwell():
    # 4 m straight, a 1 s stop at 2 m. To the stop: 0.833 s up to 2.5 m/s, 0.333 m at 2.5 m/s, 0.5 s
    # braking over 0.625 m; after it from rest: 0.833 s up to 2.5 m/s, the other 0.958 m at 2.5 m/s
    to_stop = 2.5 / 3.0 + (2.0 - ACC_TO_TOP_M - 2.5 ** 2 / 10.0) / 2.5 + 2.5 / 5.0
    after = 2.5 / 3.0 + (2.0 - ACC_TO_TOP_M) / 2.5
    got = floor_time_s([("straight", 4.0, 0.0)], LIM, stops=[(2.0, 1.0)])
    assert got == pytest.approx(to_stop + 1.0 + after, abs=1e-3)


def test_a_right_turn_is_as_fast_as_a_left_one():
    left = floor_time_s([("straight", 2.0, 0.0), ("arc", 0.7, 120.0)], LIM)
    assert floor_time_s([("straight", 2.0, 0.0), ("arc", 0.7, -120.0)], LIM) == pytest.approx(left)


def _course(name: str, segments: list) -> object:
    return parse_course({"name": name, "line_width_m": 0.05, "line_color": "yellow", "segments": segments})


def test_a_run_reports_its_floor_and_cannot_beat_it():
    """A direct (in-process) run on a 1.5 m straight at the top speed: the report carries the floor
    of the course it was measured on, and the vehicle, whose MCU ramps at the same limits, is slower."""
    course = _course("short", [{"straight": 1.5}])
    rep, _ = rig.run_once(course, load_config(), "ains", 2.5, parse_faults(""), vehicle="direct")
    assert rep["completed"], rep["end_reason"]
    assert rep["floor_s"] == round(floor_time_s(course.segments, LIM), 3)
    assert rep["time_over_floor"] == pytest.approx(rep["time_s"] / rep["floor_s"], rel=1e-3)
    assert 1.0 < rep["time_over_floor"] < 2.0
    assert floor_text(rep) in summary.summary(rep).splitlines()


def test_report_fields_summary_and_compare_table():
    course = _course("s+a", [{"straight": 5.0}, {"arc": {"radius": 1.0, "angle_deg": 90}}])
    floor = floor_time_s(course.segments, LIM)
    rep = {"completed": True, "time_s": round(1.25 * floor, 4)}
    rep.update(floor_fields(course, load_config().drive, 4.0, rep))
    assert rep["floor_s"] == pytest.approx(3.212, abs=1e-3)
    assert rep["time_over_floor"] == pytest.approx(1.25, abs=1e-4)
    assert floor_text(rep) == ("  floor 3.21 s (top 2.5 m/s, grip 4, accel 3, decel 5 m/s^2): "
                                   "time over floor 1.250")
    not_done = {"completed": False, "time_s": 1.0}
    assert floor_fields(course, load_config().drive, 4.0, not_done)["time_over_floor"] is None
    row = {"controller": "ains", "completed": True, "end_reason": "completed", "distance_m": 6.57,
           "off_line_pct": 0.0, "time_s": rep["time_s"], "rms_cte_m": 0.003, "max_cte_m": 0.01,
           "line_lost_events": 0, "mean_speed_m_s": 1.6, "mode": "direct", "floor_s": rep["floor_s"],
           "time_over_floor": rep["time_over_floor"]}
    table = summary.compare_table([row], "s+a", 2.5)
    assert "time over the course's physical floor (3.21 s)" in table
    assert "| time / floor |" in table and "| 0:04.0 | 1.250 | 3.0 |" in table


def test_a_missions_floor_stops_at_its_stations(tmp_path):
    """The delivery mission stops at three markers along its route (main > east > north)."""
    from tests.hil_sim.course import load_course
    from tests.hil_sim.delivery import Delivery
    from tests.hil_sim.direct import course_config
    mission = Path(__file__).resolve().parent / "hil_sim" / "missions" / "delivery.toml"
    (tmp_path / "v.toml").write_text('[mission]\nfile = "%s"\n' % mission)
    course = load_course("delivery.json")
    delivery = Delivery(course, course_config(load_config(tmp_path / "v.toml"), course))
    assert [(round(at, 3), dwell) for at, dwell in delivery.stops()] == [(1.2, 1.0), (3.5, 1.0), (5.9, 1.0)]
    plain = floor_time_s(delivery.route_course.segments, LIM)
    assert floor_time_s(delivery.route_course.segments, LIM, stops=delivery.stops()) > plain + 3.0
