"""The ground-station link end to end: a pymavlink GCS on loopback UDP, the link, a vehicle double.

The timeouts and rates are tested on a link without its thread (`GcsLink.open()`) and a fake clock:
the test steps the clock and runs `poll()`, so each check sees the link at an exact time, without
sleeping.
"""
from __future__ import annotations

import time

import pytest

from firmware.gcs import GcsLink
from firmware.gcs.port import MODE_NUMBERS, SENSOR_BATTERY, SENSOR_CAMERA, SENSOR_LINK, SENSOR_MCU, STATE_NUMBERS
from tests.test_gcs_support import (S, FakeClock, Gcs, VehicleDouble, gcs_config, mav, poll_until,
                                    wait_until)

pytestmark = pytest.mark.timeout(60)
MS = S // 1000


@pytest.fixture
def rig(tmp_path):
    cfg, overlay = gcs_config(tmp_path)
    vehicle = VehicleDouble()
    link = GcsLink(cfg, vehicle, overlay=overlay).start()
    gcs = Gcs(link)
    yield link, vehicle, gcs
    gcs.close()
    link.stop()
    assert link.stats()["internal_errors"] == 0


class Clocked:
    """A thread-less link on a fake clock with its vehicle double and a ground station."""

    def __init__(self, tmp_path, **gcs) -> None:
        cfg, overlay = gcs_config(tmp_path, **gcs)
        self.clock = FakeClock()
        self.vehicle = VehicleDouble(clock=self.clock)
        self.link = GcsLink(cfg, self.vehicle, overlay=overlay, clock=self.clock).open()
        self.gcs = Gcs(self.link)

    def until(self, pred) -> None:
        assert poll_until(self.link, pred), self.link.stats()

    def heartbeat(self) -> None:
        """A GCS heartbeat, read by the link at the current clock time."""
        n = self.link.stats()["rx_messages"]
        self.gcs.heartbeat()
        self.until(lambda: self.link.stats()["rx_messages"] > n)

    def at(self, t_ns: int) -> None:
        """Move the clock to `t_ns` and run the link's schedule there."""
        self.clock.ns = t_ns
        self.link.poll(0)

    def close(self) -> None:
        self.gcs.close()
        self.link.stop()
        assert self.link.stats()["internal_errors"] == 0


@pytest.fixture
def clocked(tmp_path):
    made: list[Clocked] = []

    def make(**gcs) -> Clocked:
        made.append(Clocked(tmp_path, **gcs))
        return made[-1]

    yield make
    for c in made:
        c.close()


def test_appears_as_ground_rover_and_arm_sets_the_armed_flag(rig):
    link, vehicle, gcs = rig
    hb = gcs.connect()
    assert hb is not None, "no HEARTBEAT from the vehicle"
    assert hb.type == mav.MAV_TYPE_GROUND_ROVER and hb.autopilot == mav.MAV_AUTOPILOT_GENERIC
    assert hb.base_mode & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert not hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.custom_mode == STATE_NUMBERS["READY"]
    gcs.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    ack = gcs.ack(mav.MAV_CMD_COMPONENT_ARM_DISARM)
    assert ack is not None and ack.result == mav.MAV_RESULT_ACCEPTED
    assert ack.target_system == 255 and ack.target_component == 190
    assert vehicle.count("arm") == 1
    hb = gcs.recv("HEARTBEAT", lambda m: m.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED, timeout=3)
    assert hb is not None, "armed flag never appeared in HEARTBEAT"
    assert gcs.text(lambda t: t == "armed") is not None
    gcs.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0)
    assert gcs.ack(mav.MAV_CMD_COMPONENT_ARM_DISARM).result == mav.MAV_RESULT_ACCEPTED
    assert gcs.recv("HEARTBEAT", lambda m: not m.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED, 3) is not None


def test_refused_arm_is_denied_with_the_reason(rig):
    link, vehicle, gcs = rig
    vehicle.arm_refusal = "camera missing"
    gcs.connect()
    gcs.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert gcs.ack(mav.MAV_CMD_COMPONENT_ARM_DISARM).result == mav.MAV_RESULT_DENIED
    assert gcs.text(lambda t: "camera missing" in t) is not None
    assert not vehicle.armed


def test_modes_and_unsupported_commands(rig):
    link, vehicle, gcs = rig
    gcs.connect()
    for name in ("HOLD", "FOLLOW_LINE", "MANUAL"):
        gcs.command(mav.MAV_CMD_DO_SET_MODE, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, MODE_NUMBERS[name])
        assert gcs.ack(mav.MAV_CMD_DO_SET_MODE).result == mav.MAV_RESULT_ACCEPTED
        assert vehicle.calls[-1] == ("mode", name)
    hb = gcs.recv("HEARTBEAT", lambda m: m.custom_mode == STATE_NUMBERS["MANUAL"], 3)
    assert hb is not None
    gcs.command(mav.MAV_CMD_DO_SET_MODE, 1, 7)          # not one of ours
    assert gcs.ack(mav.MAV_CMD_DO_SET_MODE).result == mav.MAV_RESULT_DENIED
    assert gcs.text(lambda t: "unknown mode 7" in t) is not None
    gcs.command(mav.MAV_CMD_NAV_TAKEOFF)
    assert gcs.ack(mav.MAV_CMD_NAV_TAKEOFF).result == mav.MAV_RESULT_UNSUPPORTED
    gcs.command(mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    av = gcs.recv("AUTOPILOT_VERSION", timeout=3)              # sent before its ACK
    assert av is not None and av.capabilities & mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert gcs.ack(mav.MAV_CMD_REQUEST_MESSAGE).result == mav.MAV_RESULT_ACCEPTED
    gcs.m.mav.mission_request_list_send(1, 1, mav.MAV_MISSION_TYPE_FENCE)   # what QGC asks on connect
    mc = gcs.recv("MISSION_COUNT", timeout=3)
    assert mc is not None and mc.count == 0 and mc.mission_type == mav.MAV_MISSION_TYPE_FENCE
    n = len(vehicle.calls)
    gcs.m.mav.command_long_send(42, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    assert gcs.ack(mav.MAV_CMD_COMPONENT_ARM_DISARM, timeout=1.0) is None   # another system's
    assert len(vehicle.calls) == n


def test_telemetry_sys_status_and_named_values(clocked):
    c = clocked()
    c.heartbeat()                         # the GCS is a udpin peer now; the first sends went to it
    st = next(m for m in c.gcs.pending() if m.get_type() == "SYS_STATUS")
    assert st.voltage_battery == 7400
    for bit in (SENSOR_CAMERA, SENSOR_LINK, SENSOR_MCU, SENSOR_BATTERY):
        assert st.onboard_control_sensors_present & bit and st.onboard_control_sensors_health & bit
    assert st.errors_count1 == 3 and st.errors_count4 == 1
    seen: dict[str, list[float]] = {}
    t0 = c.clock()
    for step in range(1, 21):             # 2 s in steps of 0.1 s
        c.at(t0 + step * 100 * MS)
        for m in c.gcs.pending():
            if m.get_type() in ("NAMED_VALUE_FLOAT", "NAMED_VALUE_INT"):
                seen.setdefault(m.name, []).append(m.value)
    assert seen["LINE_ANG"][-1] == pytest.approx(12.5) and seen["LINE_FOUND"][-1] == pytest.approx(0.9)
    assert seen["JITTER_US"][-1] == pytest.approx(150.0) and seen["CURV"][-1] == pytest.approx(0.8)
    assert seen["MCU_CRC"][-1] == 3 and seen["MCU_WDOG"][-1] == 1
    # telemetry_hz 10: one fast set per 0.1 s; the counters at 1 Hz (at t0 + 1 s and t0 + 2 s)
    assert len(seen["LINE_ANG"]) == 20 and len(seen["MCU_CRC"]) == 2
    # a fault and its clearing become STATUSTEXT at the next snapshot read (10 ms)
    c.vehicle.faults = ("CAMERA_LOST",)
    c.at(c.clock() + 10 * MS)
    assert c.gcs.text(lambda t: t == "fault: CAMERA_LOST") is not None
    c.at(c.clock() + S)                   # the next SYS_STATUS
    assert any(m.get_type() == "SYS_STATUS" and not m.onboard_control_sensors_health & SENSOR_MCU
               for m in c.gcs.pending())
    c.vehicle.faults = ()
    c.at(c.clock() + 10 * MS)
    assert c.gcs.text(lambda t: t == "fault cleared: CAMERA_LOST") is not None


def test_manual_control_reaches_the_vehicle_and_times_out(clocked):
    c = clocked()
    for i in range(5):                    # 20 Hz stick input
        c.gcs.m.mav.manual_control_send(1, 600, -250, 500, 0, 0)
        c.until(lambda: len(c.vehicle.manual) == i + 1)
        c.clock.advance(0.05)
    speed, steer, t_last = c.vehicle.manual[4]
    assert (speed, steer) == (pytest.approx(0.6), pytest.approx(-0.25)) and t_last == c.clock() - 50 * MS
    # no more MANUAL_CONTROL: a zero command once manual_timeout_s (0.5 s) has passed, not before
    c.at(t_last + 500 * MS)
    assert len(c.vehicle.manual) == 5 and c.link.stats()["manual_timeouts"] == 0
    c.at(t_last + 501 * MS)
    assert c.vehicle.manual[5:] == [(0.0, 0.0, t_last + 501 * MS)]
    c.at(t_last + 5 * S)                  # once
    assert len(c.vehicle.manual) == 6 and c.link.stats()["manual_timeouts"] == 1
    assert c.gcs.text(lambda t: "MANUAL_CONTROL timeout" in t) is not None


def test_gcs_heartbeat_failsafe_fires_after_timeout_when_required(clocked):
    c = clocked(required=True, timeout_s=0.5, failsafe_action="stop")
    for _ in range(10):                   # heartbeats 0.1 s apart: no failsafe
        c.heartbeat()
        c.at(c.clock() + 100 * MS)
    assert c.vehicle.failsafes == []
    c.heartbeat()
    last = c.clock()
    c.at(last + 500 * MS)                 # silent for exactly timeout_s: not yet
    assert c.vehicle.failsafes == []
    c.at(last + 501 * MS)
    assert c.vehicle.failsafes == [("stop", last + 501 * MS)]
    # heartbeats again: the failsafe stays latched (no second call, no automatic recovery)
    for _ in range(5):
        c.heartbeat()
        c.at(c.clock() + 100 * MS)
    assert len(c.vehicle.failsafes) == 1
    assert c.gcs.text(lambda t: "failsafe holds" in t) is not None
    # an explicit mode change re-arms the failsafe; the next silence fires it again
    c.gcs.command(mav.MAV_CMD_DO_SET_MODE, 1, MODE_NUMBERS["HOLD"])
    c.until(lambda: c.vehicle.calls[-1:] == [("mode", "HOLD")])
    assert c.gcs.ack(mav.MAV_CMD_DO_SET_MODE).result == mav.MAV_RESULT_ACCEPTED
    c.at(c.clock() + 501 * MS)
    assert len(c.vehicle.failsafes) == 2 and c.link.stats()["gcs_failsafes"] == 2


def test_no_failsafe_when_not_required(clocked):
    c = clocked(required=False, timeout_s=0.3)
    c.heartbeat()
    c.at(c.clock() + S)                   # a silent GCS
    c.heartbeat()                         # and back
    c.at(c.clock() + S // 2)
    assert c.vehicle.failsafes == [] and c.link.stats()["gcs_failsafes"] == 0
    c.gcs.pending()
    assert c.gcs.texts and not any("failsafe" in t for t in c.gcs.texts)


def test_required_gcs_that_never_appears_triggers_the_failsafe_once(clocked):
    c = clocked(required=True, timeout_s=0.3, failsafe_action="hold")
    t0 = c.clock()                        # the link opened at t0: silence counts from there
    c.at(t0 + 300 * MS)
    assert c.vehicle.failsafes == []
    c.at(t0 + 301 * MS)
    c.at(t0 + 2 * S)
    assert c.vehicle.failsafes == [("hold", t0 + 301 * MS)]


def test_link_makes_no_reference_cycles(rig):
    """The loop disables the GC at READY, so the link's garbage must go by reference counting."""
    import gc
    link, vehicle, gcs = rig
    gcs.connect()
    gc.collect()
    gc.disable()
    try:
        end = time.monotonic() + 2.0
        while time.monotonic() < end:
            gcs.heartbeat()
            gcs.m.mav.manual_control_send(1, 100, 0, 0, 0, 0)
            gcs.m.mav.param_request_list_send(1, 1)
            gcs.command(mav.MAV_CMD_DO_SET_MODE, 1, 4)
            gcs.drain(0.1)
        assert link.stats()["rx_messages"] > 50
        assert gc.collect() < 20          # a cycle per message would leave hundreds
    finally:
        gc.enable()


def test_link_thread_leaves_real_time_priority_to_the_loop(tmp_path):
    """Started from a SCHED_FIFO loop thread, the link thread runs on the default scheduler."""
    import os
    import threading
    cfg, overlay = gcs_config(tmp_path)
    result: dict[str, int] = {}

    def fifo_loop_thread() -> None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
        except OSError as exc:
            result["refused"] = exc.errno
            return
        link = GcsLink(cfg, VehicleDouble(), overlay=overlay).start()
        try:
            assert wait_until(lambda: link.thread.native_id is not None)
            tid = link.thread.native_id
            wait_until(lambda: os.sched_getscheduler(tid) == os.SCHED_OTHER)   # its first act
            result["loop"] = os.sched_getscheduler(0)
            result["link"] = os.sched_getscheduler(tid)
        finally:
            link.stop()

    t = threading.Thread(target=fifo_loop_thread)
    t.start()
    t.join(10)
    if "refused" in result:
        pytest.skip("SCHED_FIFO not permitted here")
    assert result["loop"] == os.SCHED_FIFO and result["link"] == os.SCHED_OTHER
