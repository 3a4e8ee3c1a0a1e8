"""The full HIL run: the vehicle program in its own process (sim camera + clock over the sim bridge)
and the MCU host build in lockstep, through the link proxy."""
import re
from pathlib import Path

import pytest

from firmware.config import load_config
from tests.hil_sim.rig import run_once
from tests.hil_sim.summary import summary
from tests.hil_sim.course import load_course
from tests.hil_sim.faults import parse_faults

pytestmark = pytest.mark.usefixtures("host_binary")
CFG = load_config()


def run(tmp_path, spec="", controller="ains", speed=1.0, vehicle="process", course="small.json"):
    tmp_path.mkdir(parents=True, exist_ok=True)
    return run_once(load_course(course), CFG, controller, speed, parse_faults(spec), vehicle=vehicle,
                    workdir=tmp_path)[0]


def test_process_run_completes_the_small_course(tmp_path):
    rep = run(tmp_path)
    assert rep["mode"] == "process" and rep["mcu"] == "host-lockstep"
    assert rep["completed"], rep
    assert rep["mcu_faults"] == 0 and rep["line_lost_events"] == 0
    assert rep["rms_cte_m"] < 0.010
    assert rep["loop_ticks"] > 300
    assert rep["link_bytes_to_mcu"] > 12 * 300       # a SETPOINT (12 bytes) per tick at least


def test_link_cut_mcu_watchdog_stops_the_vehicle(tmp_path):
    speed = 0.5
    rep = run(tmp_path, "link_cut@3.0", speed=speed)
    assert not rep["completed"]
    assert rep["mcu_faults"] & 0x0001, rep          # COMMAND_TIMEOUT latched
    timeout = CFG.drive.command_timeout_ms / 1000
    # the watchdog trips 250 ms after the last setpoint that got through, which went out up to one
    # frame period before the cut
    period = 1.0 / CFG.camera.fps
    assert timeout - period - 0.01 <= rep["mcu_stopping_after_fault_s"] <= 0.3
    # ...then failsafe deceleration from `speed`, plus the motor's lag
    assert rep["rest_after_fault_s"] <= 0.3 + speed / CFG.drive.failsafe_decel_m_s2 + 0.1


def test_camera_freeze_the_loop_stops_the_vehicle(tmp_path):
    rep = run(tmp_path, "freeze@3.0")
    assert not rep["completed"] and rep["end_reason"] == "stopped"
    assert rep["rest_after_fault_s"] < 0.1 + 0.1 + 1.0 / CFG.drive.decel_m_s2 + 0.2


def test_ir_baseline_through_the_real_mcu(tmp_path):
    rep = run(tmp_path, controller="ir", vehicle="inproc")
    assert rep["mode"] == "inproc" and rep["completed"], rep
    assert rep["mcu_faults"] == 0


def test_process_runs_are_repeatable(tmp_path):
    a = run(tmp_path / "a", speed=1.5)
    b = run(tmp_path / "b", speed=1.5)
    a.pop("wall_s"), b.pop("wall_s")
    assert a == b


def test_make_sim_default_run_completes_the_default_course(tmp_path):
    # What `make sim` runs: the default course, ains, 2.0 m/s, the vehicle program and the MCU host build.
    rep = run(tmp_path, speed=2.0, course="default.json")
    assert rep["completed"] and rep["mode"] == "process", rep
    assert rep["line_lost_events"] == 0 and rep["mcu_faults"] == 0 and rep["slide_s"] == 0.0
    assert rep["rms_cte_m"] <= 0.015
    assert rep["top_speed_m_s"] > 1.9
    # docs/hil.md quotes what `make sim` prints; the boot's wall-clock exchanges make runs differ a little
    assert_docs_quote(rep)


def assert_docs_quote(rep) -> None:
    docs = (Path(__file__).resolve().parents[1] / "docs" / "hil.md").read_text()
    head = summary(rep).splitlines()[0]
    assert "\n" + head + "\n" in docs, "docs/hil.md does not quote make sim's first line: " + head
    block = docs[docs.index(head):]
    quoted = {k: float(re.search(pattern, block).group(1)) for k, pattern in (
        ("time_s", r"in ([0-9.]+) s \(mean"), ("mean_speed_m_s", r"\(mean ([0-9.]+) m/s"),
        ("floor_s", r"floor ([0-9.]+) s"), ("time_over_floor", r"time over floor ([0-9.]+)"),
        ("rms_mm", r"RMS ([0-9.]+) mm"), ("max_mm", r"max ([0-9.]+) mm"))}
    assert quoted["floor_s"] == pytest.approx(rep["floor_s"], abs=0.005)
    assert quoted["time_s"] == pytest.approx(rep["time_s"], rel=0.01)
    assert quoted["time_over_floor"] == pytest.approx(rep["time_over_floor"], abs=0.015)
    assert quoted["mean_speed_m_s"] == pytest.approx(rep["mean_speed_m_s"], abs=0.02)
    assert quoted["rms_mm"] == pytest.approx(rep["rms_cte_m"] * 1000, abs=0.3)
    assert quoted["max_mm"] == pytest.approx(rep["max_cte_m"] * 1000, abs=2.0)


def test_byte_corruption_and_loss_are_ridden_out(tmp_path):
    # 1 byte in 500 corrupted and 1 in 1000 lost: ~3 % of the 12-byte setpoints never count, the
    # CRC rejects them, the next one (33 ms later) feeds the watchdog; the run is unaffected.
    rep = run(tmp_path, "corrupt=2e-3,loss=1e-3")
    assert rep["completed"] and rep["mcu_faults"] == 0, rep
    assert rep["link_bytes_corrupted"] > 0 and rep["link_bytes_dropped"] > 0
    assert rep["rms_cte_m"] < 0.010
