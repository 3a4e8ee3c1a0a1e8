"""Realtime closed loop through the QEMU tier: setpoints over USART1 -> the firmware's PI wheel loop ->
PLANT_OUT on USART2 -> the simulator's vehicle model (tests/hil_sim/vehicle.py) -> encoder counts in
PLANT_IN -> the firmware. The wheels reach the commanded speed; the command watchdog and a silent
plant port both end with zero outputs. Wall-clock tolerances are generous (QEMU is realtime but not
deterministic); speeds are checked against the model's own wheel speeds and the MCU's telemetry."""
from __future__ import annotations

import time

import numpy as np
import pytest

from firmware import protocol as P
from firmware.config import replace
from firmware.hal.link import open_link
from tests.hil_sim import mcu_runner
from tests.hil_sim.qemu_runner import BOARD, QemuMcu
from tests.hil_sim.vehicle import Vehicle
from tests.qemu_tier import qemu_tools  # noqa: F401  (autouse: skip or, in CI, fail without QEMU)
from tests.test_link_contract import CFG, link_config

pytestmark = pytest.mark.timeout(120)
SPEED_MM_S = 600
# Half the default wheel PI gains: this rig runs free in realtime (no hold, docs/qemu.md), and its
# Python plant loop (4 ms period) plus QEMU's byte-per-turn plant port add ~5-10 ms of delay to the
# wheel loop, where the defaults (tuned for 1 ms plant I/O) can limit-cycle. (The paced HIL run,
# tests/test_qemu_course.py, uses the defaults.)
DRIVE = replace(CFG, "drive", wheel_kp=CFG.drive.wheel_kp / 2, wheel_ki=CFG.drive.wheel_ki / 2).drive


class Rig:
    """The computer's link and the simulated vehicle, both served from one realtime loop."""

    def __init__(self, mcu: QemuMcu, link) -> None:
        self.mcu, self.link = mcu, link
        self.vehicle = Vehicle(DRIVE, (0.0, 0.0, 0.0))
        self.out = None                      # latest PLANT_OUT
        self.outs: list = []                 # every PLANT_OUT seen (the newest per poll)
        self.tel: list[P.Telemetry] = []
        self.setpoint: tuple[int, int] | None = None
        self.plant_on = True
        link.observer = lambda t, s, p: self.tel.append(P.Telemetry().decode(p)) if t == P.TELEMETRY else None
        self._t = time.monotonic()
        self._next_sp = 0.0
        self.max_gap = 0.0                   # longest wall-clock gap between two plant steps
        self.skew = []                       # wall - MCU clock at each PLANT_OUT (QEMU late if it grows)
        mcu.send_plant(0, 0)

    def run(self, seconds: float, until=None) -> bool:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            now = time.monotonic()
            out = self.mcu.latest()
            if out is not None:
                self.out = out
                self.outs.append(out)
                self.skew.append(now - out.time_us * 1e-6)
            a, b = (self.out.out_a, self.out.out_b) if self.out else (0, 0)
            self.max_gap = max(self.max_gap, now - self._t)
            self.vehicle.step(a, b, min(now - self._t, 0.05))
            self._t = now
            if self.plant_on:
                self.mcu.send_plant(*self.vehicle.encoders())
            if self.setpoint is not None and now >= self._next_sp:
                self.link.send_setpoint(*self.setpoint)
                self._next_sp = now + 0.02
            self.link.poll()
            if until is not None and until():
                return True
            time.sleep(0.004)
        return until is None


@pytest.fixture
def rig(tmp_path):
    with QemuMcu(tmp_path, image=mcu_runner.build(BOARD)) as mcu:
        with open_link(link_config("serial", mcu)) as lk:
            lk.wait_hello(10.0)
            lk.configure(DRIVE, 5.0)
            yield Rig(mcu, lk)


def arm_and_drive(rig: Rig) -> None:
    rig.link.arm()
    rig.setpoint = (SPEED_MM_S, 0)
    assert rig.run(5.0, lambda: rig.tel and rig.tel[-1].state == P.STATE_ARMED)


def _tracking_problem(rig: Rig, late: list, model_speed: float) -> str | None:
    """What is wrong with one 2 s window of closed-loop driving, or None."""
    if len(late) <= 20:
        return "no telemetry while driving (%d records)" % len(late)
    if not all(t.state == P.STATE_ARMED and t.faults == 0 for t in late):
        return "not ARMED without faults throughout: %r" % late[-1]
    left = np.array([t.wheel_left_mm_s for t in late])
    right = np.array([t.wheel_right_mm_s for t in late])
    print("QEMU closed loop at %d mm/s: MCU wheel speed median %.0f / %.0f mm/s (IQR %.0f), "
          "model %.3f m/s, duty %d / %d permille"
          % (SPEED_MM_S, np.median(left), np.median(right), np.subtract(*np.percentile(left, [75, 25])),
             model_speed, rig.out.out_a, rig.out.out_b))
    # Medians and the model's mean speed: realtime QEMU under a busy host gives some outliers
    # (ticks run late back to back, plant records arrive in bursts), the loop holds the speed.
    near = float(np.mean(np.abs(left - SPEED_MM_S) < 0.25 * SPEED_MM_S))
    if abs(np.median(left) - SPEED_MM_S) >= 0.1 * SPEED_MM_S \
            or abs(np.median(right) - SPEED_MM_S) >= 0.1 * SPEED_MM_S or near <= 0.7 \
            or abs(model_speed - SPEED_MM_S / 1000) >= 0.15 * SPEED_MM_S / 1000:
        return ("wheel speeds off %d mm/s: medians %.0f / %.0f, %.0f %% within 25 %%, model %.3f m/s"
                % (SPEED_MM_S, np.median(left), np.median(right), 100 * near, model_speed))
    return None


def test_pi_loop_reaches_the_commanded_wheel_speed(rig):
    assert rig.run(0.5) and rig.out is not None
    assert rig.out.state == P.STATE_DISARMED and (rig.out.out_a, rig.out.out_b) == (0, 0)
    assert rig.vehicle.path_m == 0.0                     # disarmed: nothing moves
    arm_and_drive(rig)
    rig.run(2.0)                                          # 0.6 m/s at 3 m/s^2: settled well before
    why = "no window measured"
    for _ in range(4):                  # a window in which this (free-running) plant kept pace
        n0, path0, t0 = len(rig.tel), rig.vehicle.path_m, time.monotonic()
        rig.max_gap = 0.0
        rig.skew = []
        rig.run(2.0)
        qemu_late = max(rig.skew) - min(rig.skew) if rig.skew else 1.0
        if rig.max_gap >= 0.05 or qemu_late >= 0.05:
            why = ("the host never gave this realtime loop (plant and QEMU) 2 s without a 50 ms "
                   "stall (last: plant gap %.0f ms, QEMU late %.0f ms)"
                   % (rig.max_gap * 1000, qemu_late * 1000))
            print(why + ": measuring again")
            continue
        why = _tracking_problem(rig, rig.tel[n0:], (rig.vehicle.path_m - path0) / (time.monotonic() - t0))
        if why is None:
            break
        print(why + ": measuring again (a busy host delays realtime QEMU)")
    else:
        pytest.fail(why)
    assert rig.out.out_a > 0 and rig.out.out_b > 0 and rig.out.state == P.STATE_ARMED

    # the computer goes quiet: the command watchdog ramps down and latches, outputs end at zero
    rig.setpoint = None
    assert rig.run(5.0, lambda: rig.out.state == P.STATE_FAULT)
    assert rig.out.faults & P.FAULT_COMMAND_TIMEOUT and (rig.out.out_a, rig.out.out_b) == (0, 0)
    assert rig.run(2.0, lambda: abs(rig.vehicle.speed) < 0.01)
    assert rig.tel[-1].watchdog_trips == 1


def test_silent_plant_port_latches_plant_lost(rig):
    arm_and_drive(rig)
    assert rig.run(3.0, lambda: rig.out is not None and rig.out.out_a > 0)
    rig.plant_on = False
    rig.mcu.stop_plant()                                  # the simulator goes silent
    t0 = time.monotonic()
    assert rig.run(5.0, lambda: rig.out.state == P.STATE_FAULT)
    print("PLANT_LOST after %.2f s of silence (firmware limit 0.5 s)" % (time.monotonic() - t0))
    assert rig.out.faults & P.FAULT_PLANT_LOST
    assert (rig.out.out_a, rig.out.out_b) == (0, 0)
    assert rig.link.last_fault is not None and rig.link.last_fault.fault == P.FAULT_PLANT_LOST
    assert rig.run(1.0, lambda: rig.tel[-1].faults & P.FAULT_PLANT_LOST)
    # latched: setpoints keep coming, the outputs stay zero, ARM is refused
    rig.link.arm()
    rig.run(0.5)
    assert rig.out.state == P.STATE_FAULT and (rig.out.out_a, rig.out.out_b) == (0, 0)
