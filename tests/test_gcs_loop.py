"""The link on the real loop: VehicleLoop (replay camera, host build of the MCU on a pty) in this
process, GcsLink over LoopPort, a pymavlink ground station on loopback UDP. Nothing is a double."""
from __future__ import annotations

import gc
import threading
import time

import pytest

from firmware import protocol as P
from firmware import vehicle_state as VS
from firmware.config import load_config
from firmware.gcs import GcsLink
from firmware.gcs.loop_port import LoopPort
from firmware.gcs.port import MODE_NUMBERS, STATE_NUMBERS
from firmware.__main__ import build_vehicle, release
from tests.hil_sim.mcu_runner import HostMcu, build
from tests.test_gcs_support import Gcs, mav, wait_until
from tests.support import write_config
from tests.synth_frames import make_frames

pytestmark = pytest.mark.timeout(120)
ARMED = mav.MAV_MODE_FLAG_SAFETY_ARMED


@pytest.fixture(scope="module", autouse=True)
def _mcu_binary():
    build("host")


@pytest.fixture
def vehicle(tmp_path):
    frames = make_frames(tmp_path / "f", "L" * 12)
    with HostMcu(tmp_path / "mcu", plant=False) as mcu:
        main = write_config(tmp_path / "vehicle.toml", frames, mcu.link_path,
                            loop={"auto_arm": False, "rate_hz": 100.0, "status_period_s": 5.0})
        overlay = tmp_path / "overlay.toml"
        overlay.write_text('[gcs]\nenabled = true\nurl = "udpin:127.0.0.1:0"\n')
        cfg = load_config(main, overlay)
        loop = build_vehicle(cfg)
        runner = threading.Thread(target=loop.run, name="loop", daemon=True)
        runner.start()
        link = GcsLink(cfg, LoopPort(loop), overlay=overlay).start()
        gcs = Gcs(link)
        try:
            yield loop, link, gcs, overlay
        finally:
            gcs.close()
            link.stop()
            loop.commands.stop()
            runner.join(10)
            release(loop, "test end")
            # the loop froze and disabled the GC at READY: give this test process its GC back
            if loop._on_gc in gc.callbacks:
                gc.callbacks.remove(loop._on_gc)
            gc.unfreeze()
            gc.enable()
    assert link.stats()["internal_errors"] == 0


def hb_state(gcs: Gcs, state: str, armed: bool, timeout: float = 20.0):
    want = STATE_NUMBERS[state]
    return gcs.recv("HEARTBEAT", lambda m: m.custom_mode == want and bool(m.base_mode & ARMED) == armed,
                    timeout)


def test_ground_station_arms_holds_follows_and_disarms_the_real_loop(vehicle):
    loop, link, gcs, overlay = vehicle
    assert gcs.connect() is not None
    assert hb_state(gcs, "READY", False) is not None, gcs.texts
    assert gcs.text(lambda t: "READY" in t) is not None
    gcs.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert gcs.ack(mav.MAV_CMD_COMPONENT_ARM_DISARM).result == mav.MAV_RESULT_ACCEPTED
    assert hb_state(gcs, "FOLLOWING", True) is not None, gcs.texts
    assert gcs.text(lambda t: t == "state READY -> ARMING") is not None
    # the MCU itself is armed and the loop commands a speed
    assert gcs.recv("NAMED_VALUE_INT", lambda m: m.name == "MCU_STATE" and m.value == 1, 5) is not None
    assert gcs.recv("NAMED_VALUE_FLOAT", lambda m: m.name == "SPEED" and m.value > 0.1, 5) is not None
    assert gcs.recv("NAMED_VALUE_FLOAT", lambda m: m.name == "LINE_FOUND" and m.value > 0.9, 5)
    st = gcs.recv("SYS_STATUS", timeout=3)
    assert st.onboard_control_sensors_health & 0x80 and st.onboard_control_sensors_health & 0x8000

    gcs.command(mav.MAV_CMD_DO_SET_MODE, 1, MODE_NUMBERS["HOLD"])
    assert gcs.ack(mav.MAV_CMD_DO_SET_MODE).result == mav.MAV_RESULT_ACCEPTED
    assert hb_state(gcs, "STOPPED", True, 10) is not None, gcs.texts
    assert gcs.recv("NAMED_VALUE_FLOAT", lambda m: m.name == "SPEED" and m.value == 0.0, 5) is not None

    gcs.command(mav.MAV_CMD_DO_SET_MODE, 1, MODE_NUMBERS["FOLLOW_LINE"])
    assert gcs.ack(mav.MAV_CMD_DO_SET_MODE).result == mav.MAV_RESULT_ACCEPTED
    assert hb_state(gcs, "FOLLOWING", True, 10) is not None, gcs.texts

    # MANUAL: the stick drives; [gcs] manual_speed_m_s 0.5 and manual_curvature_1pm 2.0 at full stick
    gcs.command(mav.MAV_CMD_DO_SET_MODE, 1, MODE_NUMBERS["MANUAL"])
    assert gcs.ack(mav.MAV_CMD_DO_SET_MODE).result == mav.MAV_RESULT_ACCEPTED
    assert hb_state(gcs, "MANUAL", True, 10) is not None, gcs.texts
    assert loop.speed_mm_s == 0                       # no stick input yet: standing
    seen = set()

    def stick() -> bool:                              # 60 % ahead, 50 % right, at 20 Hz (the step)
        gcs.m.mav.manual_control_send(1, 600, 500, 0, 0, 0)
        seen.add((loop.speed_mm_s, loop.curv_per_km))
        return (300, -1000) in seen
    assert wait_until(stick, timeout=5, step=0.05), seen   # right turn: negative curvature (docs/protocol.md)
    assert gcs.recv("NAMED_VALUE_FLOAT", lambda m: m.name == "SPEED" and abs(m.value - 0.3) < 1e-3, 5)
    # the stick goes quiet: within manual_timeout_s (0.5 s) the loop commands zero, still armed
    quiet = time.monotonic()
    assert gcs.text(lambda t: "MANUAL_CONTROL timeout" in t, 5) is not None, gcs.texts
    assert wait_until(lambda: loop.speed_mm_s == 0 and loop.curv_per_km == 0, timeout=2)
    assert time.monotonic() - quiet < 1.5
    assert loop.p.sm.state == VS.MANUAL
    # the loop's own staleness check, without the link's (0, 0): a stick input handed to the loop
    # directly drives for manual_timeout_s (0.5 s) at most
    loop.commands.manual(1.0, 0.0, time.monotonic_ns())
    given = time.monotonic()
    assert wait_until(lambda: loop.speed_mm_s == 500, timeout=0.4), loop.speed_mm_s
    assert wait_until(lambda: loop.speed_mm_s == 0, timeout=2)
    assert 0.45 <= time.monotonic() - given < 1.5

    gcs.command(mav.MAV_CMD_DO_SET_MODE, 1, MODE_NUMBERS["FOLLOW_LINE"])
    assert gcs.ack(mav.MAV_CMD_DO_SET_MODE).result == mav.MAV_RESULT_ACCEPTED
    assert hb_state(gcs, "FOLLOWING", True, 10) is not None, gcs.texts

    gcs.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0)
    assert gcs.ack(mav.MAV_CMD_COMPONENT_ARM_DISARM).result == mav.MAV_RESULT_ACCEPTED
    assert hb_state(gcs, "READY", False, 10) is not None, gcs.texts
    assert gcs.recv("NAMED_VALUE_INT", lambda m: m.name == "MCU_STATE" and m.value == 0, 5) is not None


def test_param_set_on_the_real_loop_is_live_and_survives_a_restart(vehicle):
    loop, link, gcs, overlay = vehicle
    assert gcs.connect() is not None
    assert hb_state(gcs, "READY", False) is not None, gcs.texts
    assert wait_until(lambda: abs(loop.p.controller.speed_m_s - 0.5) < 1e-9, timeout=5)  # the default
    old = loop.p.controller
    gcs.m.mav.param_set_send(1, 1, b"LOOP_SPEED", 0.35, mav.MAV_PARAM_TYPE_REAL32)
    pv = gcs.param("LOOP_SPEED")
    assert pv is not None and abs(pv.param_value - 0.35) < 1e-6
    assert link.port.applied_changes == {"loop.speed_m_s": 0.35}
    # live: the running loop adopted a new controller with the new speed, no MCU value changed
    assert wait_until(lambda: loop.retunes == 1, timeout=5)
    assert loop.p.controller is not old and loop.cfg.loop.speed_m_s == 0.35
    assert wait_until(lambda: abs(loop.p.controller.speed_m_s - 0.35) < 1e-9, timeout=5)
    assert loop.retune_sent == 0
    # a [drive] value goes on to the MCU as a PARAM_SET, which it accepts
    gcs.m.mav.param_set_send(1, 1, b"DRV_ACCEL", 2.5, mav.MAV_PARAM_TYPE_REAL32)
    assert gcs.param("DRV_ACCEL") is not None
    assert wait_until(lambda: loop.retunes == 2 and loop.retune_sent == 1, timeout=5)
    assert wait_until(lambda: loop.p.link.param_ack.id == P.P_ACCEL, timeout=5)
    assert loop.p.link.param_ack.status == P.ACK_OK and loop.p.link.param_ack.value == 2500.0
    # saved: a restart with the same files starts with both values
    assert "speed_m_s = 0.35" in overlay.read_text()
    again = load_config(*loop.cfg.sources[1:])
    assert again.loop.speed_m_s == 0.35 and again.drive.accel_m_s2 == 2.5
