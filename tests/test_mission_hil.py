"""Delivery missions in the full HIL run: the real vehicle program (`python -m firmware`, sim camera
and clock over the sim bridge) with `[mission] file` set, and the real MCU host build in lockstep.

The delivery course (tests/hil_sim/courses/delivery.json) has two forks (a blue branch to the right
off the yellow main line, then a blue split to the left) and three red station markers; the
simulator knows the mission's route and measures every stop against the marker along the path.
"""
import re
from pathlib import Path

import pytest

from firmware.config import load_config
from tests.hil_sim.rig import run_once
from tests.hil_sim.course import load_course
from tests.hil_sim.faults import parse_faults

MISSIONS = Path(__file__).resolve().parent / "hil_sim" / "missions"
COURSE = load_course("delivery.json")
pytestmark = pytest.mark.usefixtures("host_binary")


def run(tmp_path, mission, speed):
    tmp_path.mkdir(parents=True, exist_ok=True)
    (tmp_path / "vehicle.toml").write_text('[mission]\nfile = "%s"\n' % (MISSIONS / mission))
    cfg = load_config(tmp_path / "vehicle.toml")
    rep, _ = run_once(COURSE, cfg, "ains", speed, parse_faults(""), vehicle="process", workdir=tmp_path)
    return rep, (tmp_path / "vehicle.log").read_text()


@pytest.mark.parametrize("speed", [0.5, 1.0])
def test_delivery_takes_the_branches_stops_at_every_marker_and_finishes(tmp_path, speed):
    rep, log = run(tmp_path, "delivery.toml", speed)
    assert rep["mode"] == "process" and rep["mcu"] == "host-lockstep"
    assert rep["completed"], rep                                  # the end of the route
    assert rep["mission_route"] == ["east", "north"]
    assert rep["path_taken"] == ["main", "east", "north"], rep["path_taken"]
    assert rep["stations_expected"] == 3 and rep["stations_reached"] == 3, rep["stop_errors_m"]
    assert all(e is not None and abs(e) <= 0.05 for e in rep["stop_errors_m"]), rep["stop_errors_m"]
    assert len(rep["stops_m"]) == 3                               # no other stop on the way
    assert rep["mcu_faults"] == 0 and rep["line_lost_events"] == 0
    assert len(re.findall(r"mission: station \d/3 reached", log)) == 3
    assert "mission: finished: 3/3 stations" in log
    assert "state FOLLOWING -> STOPPED (mission: at a station)" in log
    assert "mission=done stations=3" in log                       # the status line


def test_branch_colour_that_never_comes_is_a_mission_fault_and_a_stop(tmp_path):
    rep, log = run(tmp_path, "no_green.json", 0.5)
    assert not rep["completed"] and rep["end_reason"] == "stopped", rep
    assert rep["mission_fault_expected"] == "fork"
    assert rep["path_taken"] == ["main"]                          # passed the blue fork, no wrong turn
    within = 3.5
    assert within <= rep["distance_m"] <= within + 0.15, rep["distance_m"]   # stopped where it gave up
    assert re.search(r"error mission: step 2/3 \(fork: take green \(within 3.5 m\)\): FAULT: no fork", log)
    assert "state FOLLOWING -> STOPPED (mission fault)" in log
    assert "mission=FAULT(FAULT: no fork)" in log
    assert rep["mcu_faults"] == 0


def test_marker_missed_is_a_mission_fault_and_a_stop(tmp_path):
    rep, log = run(tmp_path, "marker_missed.toml", 0.5)
    assert not rep["completed"] and rep["end_reason"] == "stopped", rep
    assert rep["mission_fault_expected"] == "marker" and rep["stations_reached"] == 0
    assert 0.5 <= rep["distance_m"] <= 0.65, rep["distance_m"]
    assert "FAULT: marker missed after 0.50 m: zero speed, holding" in log
    assert "state FOLLOWING -> STOPPED (mission fault)" in log


def test_a_bad_mission_file_stops_the_start_with_one_line(tmp_path):
    import subprocess
    import sys
    cfg = tmp_path / "v.toml"
    cfg.write_text('[mission]\nfile = "%s"\n' % (tmp_path / "none.toml"))
    p = subprocess.run([sys.executable, "-m", "firmware", "--config", str(cfg)], capture_output=True,
                       text=True, timeout=60, cwd=str(Path(__file__).resolve().parents[1]))
    assert p.returncode == 1
    assert "start: [mission] file: %s: no such mission file" % (tmp_path / "none.toml") in p.stderr
    assert "Traceback" not in p.stderr
