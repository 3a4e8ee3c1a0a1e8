"""The full HIL run on the QEMU tier (`hil_sim run --mcu qemu`): the small course closed-loop with the
vehicle program (`python -m firmware`, its own process) and the STM32F405 firmware in QEMU (realtime
in 4 ms slices paced by the firmware's hold, tests/hil_sim/paced.py), its tracking beside the host
tier's (lockstep) on the same course with the same (default) configuration, and the fault kinds
(corruption, a camera freeze, a link cut that the firmware's command watchdog ends). Thresholds are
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
    assert qemu["mode"] == "process" and qemu["loop_ticks"] > 300     # the vehicle program drove
    assert host["completed"], host["end_reason"]
    assert qemu["completed"], qemu["end_reason"]
    assert qemu["mcu_faults_seen"] == 0
    assert qemu["rms_cte_m"] < 0.02 and qemu["max_cte_m"] < 0.06
    assert qemu["rt_lag_ms_max"] < 50                  # the world kept within a few slices of the MCU


def test_corruption_freeze_and_link_cut(tmp_path):
    """All three fault kinds in one run: bytes corrupted throughout (CRC drops some setpoints, the
    vehicle drives on), a camera freeze (the vehicle program faults and disarms, re-arms when frames
    return), then a link cut that the firmware's command watchdog ends."""
    course, cfg = load_course(COURSE), _cfg()
    rep, _ = run_once(course, cfg, "ains", 1.0, parse_faults("corrupt=1e-3,freeze@2.0+0.3,link_cut@5.0"),
                      mcu="qemu", workdir=tmp_path)
    print("\nfreeze at 2.0 s: at rest %s s after it; link cut at 5.0 s: faults 0x%04x, %d bytes corrupted"
          % (rep["rest_after_fault_s"], rep["mcu_faults_seen"], rep["link_bytes_corrupted"]))
    assert rep["mode"] == "process"
    assert not rep["completed"] and rep["end_reason"] == "stopped"
    assert rep["link_bytes_corrupted"] > 0
    assert rep["rest_after_fault_s"] is not None and rep["rest_after_fault_s"] < 1.0   # the freeze stopped it
    assert rep["distance_m"] > 2.7       # and it drove on after (at 1 m/s it was < 2.5 m at rest)
    assert rep["mcu_faults_seen"] & P.FAULT_COMMAND_TIMEOUT                             # the cut
