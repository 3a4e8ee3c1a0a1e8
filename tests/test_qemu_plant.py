"""Realtime closed loop through the QEMU tier: setpoints over USART1 -> the firmware's PI wheel loop ->
PLANT_OUT on USART2 -> the simulator's vehicle model (tests/hil_sim/vehicle.py) -> encoder counts in
PLANT_IN -> the firmware. The wheels reach the commanded speed (plant paced by the firmware's hold);
the command watchdog and a silent plant port (free-running) both end with zero outputs. Wall-clock tolerances are generous (QEMU is realtime but not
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
from tests.support import polling, wait_until
from tests.test_link_contract import CFG, link_config

pytestmark = pytest.mark.timeout(120)
SPEED_MM_S = 600
SLICE_US = 4000                     # run_paced: the firmware runs this long between PLANT_INs
# Half the default wheel PI gains: run() lets this rig run free in realtime (no hold, docs/qemu.md),
# and its Python plant loop (4 ms period) plus QEMU's byte-per-turn plant port add ~5-10 ms of delay
# to the wheel loop, where the defaults (tuned for 1 ms plant I/O) can limit-cycle. (run_paced and
# the paced HIL run, tests/test_qemu_course.py, would track with the defaults.)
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
        self._wall_minus_mcu: int | None = None   # run_paced: MCU clock -> the time_us clock
        self._next_sp_us = 0
        mcu.send_plant(0, 0)

    def _take_outputs(self) -> tuple[int, int]:
        """Record the newest PLANT_OUT, if one came; the motor outputs the plant applies now."""
        out = self.mcu.latest()
        if out is not None:
            self.out = out
            self.outs.append(out)
        return (self.out.out_a, self.out.out_b) if self.out else (0, 0)

    def run_paced(self, mcu_seconds: float, until=None) -> bool:
        """Like run(), with the plant integrated in the MCU's own clock: each PLANT_IN grants the
        firmware SLICE_US more (hold_ms) and it holds there until the next one, as in the paced HIL
        run (tests/hil_sim/paced.py). However late this Python loop or QEMU runs on a busy host,
        the wheel loop sees the same plant delay; free-running, a loaded CI host has been seen to
        push it into a limit cycle (medians 0–600 mm/s, model up to 1.6 m/s)."""
        mcu = self.mcu
        t = mcu.last_tick_us()
        if self._wall_minus_mcu is None:     # time_us stays on the wall clock the first records used
            self._wall_minus_mcu = time.monotonic_ns() // 1000 - t
        end = t + int(mcu_seconds * 1e6)
        while t < end:
            grant_ms = (t + SLICE_US) // 1000
            mcu.send_plant(*self.vehicle.encoders(), time_us=t + self._wall_minus_mcu, hold_ms=grant_ms)
            wait_until(polling(self.link, lambda: mcu.last_tick_us() >= grant_ms * 1000), 10.0,
                       "the firmware reaching its grant", step=0.0002)
            a, b = self._take_outputs()
            t_new = mcu.last_tick_us()
            self.vehicle.step(a, b, (t_new - t) * 1e-6)
            t = t_new
            if self.setpoint is not None and t >= self._next_sp_us:
                self.link.send_setpoint(*self.setpoint)
                self._next_sp_us = t + 20_000
            self.link.poll()
            if until is not None and until():
                return True
        return until is None

    def run(self, seconds: float, until=None) -> bool:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            now = time.monotonic()
            a, b = self._take_outputs()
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
            time.sleep(0.004)        # the free-running plant's period (a peer's pace), not a wait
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
    rig.run_paced(2.0)                                    # 0.6 m/s at 3 m/s^2: settled well before
    n0, path0, t0 = len(rig.tel), rig.vehicle.path_m, rig.mcu.last_tick_us()
    rig.run_paced(2.0)
    model_speed = (rig.vehicle.path_m - path0) / ((rig.mcu.last_tick_us() - t0) * 1e-6)
    why = _tracking_problem(rig, rig.tel[n0:], model_speed)
    assert why is None, why
    assert rig.out.out_a > 0 and rig.out.out_b > 0 and rig.out.state == P.STATE_ARMED

    # the computer goes quiet: the command watchdog ramps down and latches, outputs end at zero
    rig.setpoint = None
    assert rig.run_paced(5.0, lambda: rig.out.state == P.STATE_FAULT)
    assert rig.out.faults & P.FAULT_COMMAND_TIMEOUT and (rig.out.out_a, rig.out.out_b) == (0, 0)
    assert rig.run_paced(2.0, lambda: abs(rig.vehicle.speed) < 0.01)
    assert rig.run_paced(1.0, lambda: rig.tel and rig.tel[-1].watchdog_trips == 1)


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
