"""Faults: the --faults spec, and what the vehicle does when the camera or the link fails."""

import pytest

from firmware.config import load_config, replace
from tests.hil_sim.course import load_course
from tests.hil_sim.direct import run_direct
from tests.hil_sim.faults import FaultSpecError, parse_faults

CFG = load_config()


def test_spec_parses_every_kind():
    f = parse_faults("link_cut@5.0,corrupt=1e-3,loss=0.01,freeze@3.0+1.0,black@7+0.5,light@4.0=0.5")
    assert f.link_cut_at(5.0) and f.link_cut_at(100.0) and not f.link_cut_at(4.99)
    assert f.frozen_at(3.5) and not f.frozen_at(4.0)
    assert f.black_at(7.2) and not f.black_at(7.6)
    assert f.light_at(4.1) == 0.5 and f.light_at(3.9) == 1.0
    assert f.corrupt == 1e-3 and f.loss == 0.01
    assert f.first_time_s() == 3.0
    assert not parse_faults("").any and not parse_faults(None).any


@pytest.mark.parametrize("spec, words", [
    ("teleport@3", "unknown fault 'teleport'"),
    ("freeze@soon", "time 'soon' is not a number"),
    ("corrupt=2", "out of range"),
    ("light@4.0", "light needs a factor"),
    ("corrupt@3", "takes =RATE"),
    ("freeze@1,,black@2", "empty item"),
    ("link_cut", "malformed"),
])
def test_bad_spec_names_the_item(spec, words):
    with pytest.raises(FaultSpecError) as exc:
        parse_faults(spec)
    assert str(exc.value).startswith("--faults: ") and words in str(exc.value)


def direct(spec, speed=1.0, course="small.json"):
    return run_direct(load_course(course), replace(CFG, "loop", speed_m_s=speed), "ains", parse_faults(spec))[0]


def test_camera_freeze_stops_the_vehicle():
    rep = direct("freeze@3.0")
    assert not rep["completed"] and rep["end_reason"] == "stopped"
    assert rep["camera_fault"]
    # camera timeout (100 ms) + the frame latency in flight + braking from 1 m/s at 5 m/s^2
    assert rep["rest_after_fault_s"] < 0.1 + 0.1 + 1.0 / 5.0 + 0.1
    assert rep["distance_m"] < 3.0 * 1.0 + 0.5


def test_black_frames_stop_the_vehicle_after_the_line_lost_timeout():
    rep = direct("black@3.0")
    assert not rep["completed"] and rep["end_reason"] == "stopped"
    lost = CFG.loop.line_lost_timeout_s
    assert lost < rep["rest_after_fault_s"] < lost + 0.1 + 0.5


def test_a_short_freeze_is_ridden_out_and_light_step_tolerated():
    rep = direct("freeze@3.0+0.05,light@5.0=0.6")
    assert rep["completed"] and rep["line_lost_events"] == 0


def test_link_cut_trips_the_mcu_watchdog_in_the_model():
    rep = direct("link_cut@3.0")
    assert rep["mcu_faults"] & 0x0001 and rep["watchdog_trips"] == 1
    timeout = CFG.drive.command_timeout_ms / 1000
    assert rep["rest_after_fault_s"] <= timeout + 1.0 / CFG.drive.failsafe_decel_m_s2 + 0.1
