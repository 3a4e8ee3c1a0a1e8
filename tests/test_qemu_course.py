"""The full HIL run on the QEMU tier (`hil_sim run --mcu qemu`): the small course closed-loop with the
STM32F405 firmware in QEMU (realtime in 4 ms slices paced by the firmware's hold, tests/hil_sim/
paced.py), its tracking beside the host tier's (lockstep) on the same course with the same
(default) configuration, and a link cut that the firmware's command watchdog ends. Thresholds are
generous: QEMU timing is not deterministic."""
from __future__ import annotations

import pytest

from firmware import protocol as P
from firmware.config import load_config
from tests.hil_sim.rig import run_once
from tests.hil_sim.course import load_course
from tests.hil_sim.faults import parse_faults
from tests.qemu_tier import qemu_tools  # noqa: F401  (autouse: skip or, in CI, fail without QEMU)

pytestmark = pytest.mark.timeout(240)
COURSE = "tests/hil_sim/courses/small.json"
KEYS = ("completed", "distance_m", "time_s", "rms_cte_m", "max_cte_m", "mean_abs_cte_m", "line_lost_events",
        "mcu_faults", "wall_s")


def _cfg():
    return load_config()


def test_small_course_closed_loop_on_qemu_beside_host(tmp_path):
    course, cfg = load_course(COURSE), _cfg()
    qemu, _ = run_once(course, cfg, "ains", 1.0, parse_faults(""), mcu="qemu", workdir=tmp_path / "q")
    host, _ = run_once(course, cfg, "ains", 1.0, parse_faults(""), vehicle="inproc", mcu="host",
                       workdir=tmp_path / "h")
    print("\n%-16s %10s %10s" % ("", "qemu", "host"))
    for k in KEYS:
        print("%-16s %10s %10s" % (k, qemu[k], host[k]))
    print("qemu pacing: %d grants, %.1f s waiting for the MCU, world behind the MCU p99 %.1f ms"
          % (qemu["rt_grants"], qemu["rt_mcu_run_s"], qemu["rt_lag_ms_p99"]))
    assert qemu["mcu"] == "qemu-realtime" and host["mcu"] == "host-lockstep"
    assert host["completed"], host["end_reason"]
    assert qemu["completed"], qemu["end_reason"]
    assert qemu["mcu_faults_seen"] == 0
    assert qemu["rms_cte_m"] < 0.02 and qemu["max_cte_m"] < 0.06
    assert qemu["rt_lag_ms_max"] < 50                  # the world kept within a few slices of the MCU


def test_link_cut_ends_in_the_firmware_watchdog(tmp_path):
    course, cfg = load_course(COURSE), _cfg()
    rep, _ = run_once(course, cfg, "ains", 1.0, parse_faults("link_cut@3.0"), mcu="qemu", workdir=tmp_path)
    print("\nlink cut at 3.0 s: MCU stopping after %s s, at rest %s s after the cut, faults 0x%04x"
          % (rep["mcu_stopping_after_fault_s"], rep["rest_after_fault_s"], rep["mcu_faults_seen"]))
    assert not rep["completed"] and rep["end_reason"] == "stopped"
    assert rep["mcu_faults_seen"] & P.FAULT_COMMAND_TIMEOUT
    assert rep["mcu_stopping_after_fault_s"] is not None and rep["mcu_stopping_after_fault_s"] < 0.5
    assert rep["distance_m"] > 1.0                      # it was driving before the cut
