"""Closed loop in direct mode (world + LineDetector + controller + the Python MCU model).

The default course at 2 m/s is checked through the full HIL run in test_hil_full.py."""
import pytest

from firmware.config import load_config, replace
from tests.hil_sim.course import load_course
from tests.hil_sim.direct import CONTROLLERS, run_direct
from tests.hil_sim.faults import parse_faults

CFG = load_config()
NO_FAULTS = parse_faults("")


def run(course, controller, speed, faults=NO_FAULTS, seed=1):
    return run_direct(load_course(course), replace(CFG, "loop", speed_m_s=speed), controller, faults, seed=seed)[0]


@pytest.fixture(scope="module")
def small_runs():
    return {name: run("small.json", name, 1.0) for name in CONTROLLERS}


@pytest.mark.parametrize("name", CONTROLLERS)
def test_every_controller_completes_the_small_course(small_runs, name):
    rep = small_runs[name]
    assert rep["completed"], rep
    assert rep["line_lost_events"] == 0
    assert rep["distance_m"] == pytest.approx(rep["course_length_m"], abs=0.02)
    assert 0.5 < rep["mean_speed_m_s"] <= 1.02
    assert rep["max_cte_m"] < 0.1


def test_ains_error_at_most_half_the_best_baseline(small_runs):
    best = min(small_runs[n]["rms_cte_m"] for n in CONTROLLERS if n not in ("ains", "grip"))   # grip steers as ains
    assert small_runs["ains"]["rms_cte_m"] <= 0.5 * best, {n: r["rms_cte_m"] for n, r in small_runs.items()}


def test_two_runs_give_the_same_report():
    a = run("rough.json", "ains", 1.5, seed=4)
    b = run("rough.json", "ains", 1.5, seed=4)
    assert a == b
    assert a["completed"]

