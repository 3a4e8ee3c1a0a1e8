"""HIL over CAN: `tests/hil_sim run --link can` with the MCU host build in lockstep, the computer's link
through python-can's slcan backend. The in-process vehicle computer is deterministic, so CAN and UART
runs of one course must give the same tracking figures; the vehicle program in its own process must
complete the course over CAN too, and a link cut over CAN must end with the MCU's watchdog."""
import pytest

from firmware.config import load_config
from tests.hil_sim.rig import run_once
from tests.hil_sim.course import load_course
from tests.hil_sim.faults import parse_faults

pytestmark = [pytest.mark.timeout(300), pytest.mark.usefixtures("host_binary")]
CFG = load_config()
SAME = ("completed", "distance_m", "time_s", "rms_cte_m", "max_cte_m", "mean_abs_cte_m",
        "line_lost_events", "path_excess_pct", "mcu_faults")


def run(tmp_path, link, vehicle="inproc", spec="", course="small.json", speed=1.0):
    tmp_path.mkdir(parents=True, exist_ok=True)
    return run_once(load_course(course), CFG, "ains", speed, parse_faults(spec), vehicle=vehicle,
                    link=link, workdir=tmp_path)[0]


def test_can_and_uart_give_the_same_tracking(tmp_path):
    uart = run(tmp_path / "uart", "uart")
    can = run(tmp_path / "can", "can")
    assert can["link"] == "can" and uart["link"] == "uart"
    assert can["completed"] and can["mcu_faults"] == 0, can
    assert {k: can[k] for k in SAME} == {k: uart[k] for k in SAME}
    # slcan ASCII: 22 bytes per SETPOINT frame against 12 bytes of COBS
    assert can["link_bytes_to_mcu"] > uart["link_bytes_to_mcu"]
    assert can["link_counters"]["rx_errors"] == 0 and can["link_counters"]["io_errors"] == 0


def test_vehicle_program_completes_over_can(tmp_path):
    rep = run(tmp_path, "can", vehicle="process")
    assert rep["completed"] and rep["mcu_faults"] == 0 and rep["line_lost_events"] == 0, rep
    assert rep["rms_cte_m"] < 0.010


def test_link_cut_over_can_ends_with_the_mcu_watchdog(tmp_path):
    rep = run(tmp_path, "can", spec="link_cut@3.0", speed=0.5)
    assert not rep["completed"]
    assert rep["mcu_faults"] & 0x0001, rep          # COMMAND_TIMEOUT latched
    assert rep["mcu_stopping_after_fault_s"] is not None
    assert rep["mcu_stopping_after_fault_s"] <= CFG.drive.command_timeout_ms / 1000 + 0.01
