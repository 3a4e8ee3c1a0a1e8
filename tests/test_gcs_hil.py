"""A ground station drives the simulated vehicle: `tests.hil_sim run --gcs URL --wait-arm`.

The whole HIL tier runs (the vehicle program as its own process with its MAVLink thread, the MCU
host build in lockstep, the world); a pymavlink ground station on loopback UDP arms it, holds it,
retunes its speed live, drives it by hand in MANUAL, lets the stick timeout stop it and finally lets
it finish the course. What it asserts is the simulated vehicle's motion, not the messages alone.
"""
from __future__ import annotations

import json
import socket
import threading

import pytest

from firmware.config import load_config
from tests.hil_sim.rig import UsageError, loop_program_available, run_once
from tests.hil_sim.course import load_course
from tests.hil_sim.faults import parse_faults
from tests.hil_sim.mcu_runner import build
from tests.test_gcs_support import Gcs, mav, wait_until

pytestmark = [pytest.mark.timeout(300),
              pytest.mark.skipif(not loop_program_available(), reason="the vehicle program cannot start here")]
ARMED = mav.MAV_MODE_FLAG_SAFETY_ARMED
MODE_HOLD, MODE_FOLLOW, MODE_MANUAL = 4, 10, 0


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Run(threading.Thread):
    """One `run_once` in a thread; `world` is the live simulated world (from the progress hook)."""

    def __init__(self, course, **kw) -> None:
        super().__init__(daemon=True)
        self.course, self.kw = course, kw
        self.world = None
        self.report = None
        self.error: BaseException | None = None

    def _progress(self, world) -> None:
        self.world = world

    def run(self) -> None:
        try:
            self.report, _ = run_once(self.course, load_config(), "ains", 0.5, parse_faults(""),
                                      vehicle="process", progress=self._progress, **self.kw)
        except BaseException as exc:        # reported by the test thread
            self.error = exc

    def speed(self) -> float:
        return self.world.vehicle.speed if self.world is not None else 0.0

    def distance(self) -> float:
        r = self.world.recorder if self.world is not None else None
        return r.s[-1] if r is not None and r.s else 0.0


def start_straight(tmp_path, length_m: float) -> tuple[Run, int]:
    """A `--gcs udpin:127.0.0.1:PORT --wait-arm` run on a straight course, started; (run, PORT)."""
    course_file = tmp_path / "long.json"
    course_file.write_text(json.dumps({"name": "long straight", "line_width_m": 0.05,
                                       "line_color": "yellow", "segments": [{"straight": length_m}]}))
    port = free_udp_port()
    (tmp_path / "work").mkdir()
    run = Run(load_course(str(course_file)), gcs=f"udpin:127.0.0.1:{port}", wait_arm=True,
              workdir=tmp_path / "work")
    run.start()
    return run, port


def test_wait_arm_needs_a_ground_station():
    course = load_course(None)
    with pytest.raises(UsageError, match="--wait-arm: needs --gcs"):
        run_once(course, load_config(), "ains", 0.5, parse_faults(""), wait_arm=True)
    with pytest.raises(UsageError, match="--gcs: the ground-station link is part of the vehicle program"):
        run_once(course, load_config(), "ains", 0.5, parse_faults(""), vehicle="inproc",
                 gcs="udpin:127.0.0.1:14550")


def test_a_ground_station_arms_holds_retunes_drives_and_finishes_the_simulated_vehicle(tmp_path):
    build("host")
    run, port = start_straight(tmp_path, 15.0)
    gcs = Gcs(port)
    try:
        # the vehicle program comes up and waits, disarmed, while the simulated clock runs on
        assert wait_until(lambda: gcs.connect(1.0) is not None or run.error, timeout=90), "no HEARTBEAT"
        assert run.error is None, run.error
        hb = gcs.recv("HEARTBEAT", lambda m: m.custom_mode == 20, 30)           # READY
        assert hb is not None and hb.type == mav.MAV_TYPE_GROUND_ROVER and not hb.base_mode & ARMED
        t0 = run.world.t_s
        assert wait_until(lambda: run.world.t_s > t0 + 3.0, timeout=30)
        assert run.distance() < 0.01 and run.speed() < 0.01 and run.is_alive()

        gcs.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        assert gcs.ack(mav.MAV_CMD_COMPONENT_ARM_DISARM).result == mav.MAV_RESULT_ACCEPTED
        assert wait_until(lambda: run.speed() > 0.4, timeout=30), run.speed()       # follows at 0.5
        assert run.speed() < 0.56

        gcs.m.mav.param_set_send(1, 1, b"LOOP_SPEED", 0.8, mav.MAV_PARAM_TYPE_REAL32)
        assert gcs.param("LOOP_SPEED") is not None
        assert wait_until(lambda: run.speed() > 0.7, timeout=30), run.speed()       # live

        gcs.command(mav.MAV_CMD_DO_SET_MODE, 1, MODE_HOLD)
        assert gcs.ack(mav.MAV_CMD_DO_SET_MODE).result == mav.MAV_RESULT_ACCEPTED
        assert wait_until(lambda: run.speed() < 0.005, timeout=30), run.speed()     # HOLD stops it
        held, t_held = run.distance(), run.world.t_s
        assert wait_until(lambda: run.world.t_s > t_held + 1.0, timeout=30)         # 1 s simulated
        assert abs(run.distance() - held) < 0.005 and run.is_alive()                # and it stays

        gcs.command(mav.MAV_CMD_DO_SET_MODE, 1, MODE_MANUAL)
        assert gcs.ack(mav.MAV_CMD_DO_SET_MODE).result == mav.MAV_RESULT_ACCEPTED
        def stick() -> bool:                                                      # full stick ahead, 20 Hz
            gcs.m.mav.manual_control_send(1, 1000, 0, 0, 0, 0)
            return run.speed() >= 0.3
        wait_until(stick, timeout=30, step=0.05)
        assert 0.3 <= run.speed() <= 0.56, run.speed()   # [gcs] manual_speed_m_s 0.5 at full stick
        assert wait_until(lambda: run.speed() < 0.005, timeout=30), run.speed()     # stick quiet: stop
        assert gcs.text(lambda t: "MANUAL_CONTROL timeout" in t, 10) is not None, gcs.texts

        gcs.command(mav.MAV_CMD_DO_SET_MODE, 1, MODE_FOLLOW)
        assert gcs.ack(mav.MAV_CMD_DO_SET_MODE).result == mav.MAV_RESULT_ACCEPTED
        run.join(240)
    finally:
        gcs.close()
        if run.is_alive() and run.world is not None:   # a failed step: end the run, free the CPUs
            run.world.abort = True
        run.join(60)
    assert not run.is_alive() and run.error is None, run.error
    rep = run.report
    assert rep["completed"] and rep["end_reason"] == "completed", rep
    assert rep["distance_m"] >= 14.9
    assert "speed_m_s = 0.8" in (tmp_path / "work" / "vehicle_overlay.toml").read_text()


def test_mavproxy_arms_holds_and_retunes_the_simulated_vehicle(tmp_path):
    from tests.test_gcs_mavproxy import MAVPROXY, MavProxy
    if not MAVPROXY.exists():
        pytest.fail("MAVProxy is not installed in .venv (make test installs it)")
    build("host")
    run, port = start_straight(tmp_path, 30.0)
    mp = MavProxy(port, tmp_path)
    try:
        assert mp.wait_for("Detected vehicle 1:1", 90), mp.text()
        assert mp.wait_for("Received 20 parameters", 30), mp.text()
        assert run.speed() < 0.01 and run.is_alive()
        mp.send("arm throttle")
        assert mp.wait_for("COMPONENT_ARM_DISARM: ACCEPTED"), mp.text()
        assert wait_until(lambda: run.speed() > 0.4, timeout=30), run.speed()
        mp.send("param set LOOP_SPEED 0.8")
        assert wait_until(lambda: run.speed() > 0.7, timeout=30), (run.speed(), mp.text()[-2000:])
        mp.send("mode HOLD")
        assert mp.wait_for("DO_SET_MODE: ACCEPTED"), mp.text()
        assert wait_until(lambda: run.speed() < 0.005, timeout=30), run.speed()
        mp.send("disarm")
        assert mp.wait_for("COMPONENT_ARM_DISARM: ACCEPTED", 10), mp.text()
    finally:
        mp.close()
        if run.world is not None:
            run.world.abort = True
        run.join(60)
    assert not run.is_alive() and run.error is None, run.error
