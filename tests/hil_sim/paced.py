"""The paced run against an MCU that keeps its own clock (`hil_sim run --mcu qemu`): tier 2.

QEMU cannot be stepped tick by tick, so the world and the firmware take turns in slices paced by the
firmware's hold (docs/qemu.md): the world runs its 1 ms steps up to the MCU's last control tick (the
newest PLANT_OUT), sends the encoder counts stamped with the world's time in the MCU's clock and a
grant `hold_ms` SLICE_US further on; the firmware runs in realtime up to the grant and holds its
clock there (control ticks, command watchdog and plant-loss timer stand still) until the next
PLANT_IN; the world applies the newest PLANT_OUT. A simulator slower than realtime (camera
rendering, a busy host, a starved Python thread) therefore never reaches the MCU as lost time: the
run is paced, slower than wall-clock time, but consistent; within a slice the firmware runs on its
own realtime clock, so timing still varies run to run. The report adds `rt_lag_ms_p50/p99/max`
(world behind the MCU at each catch-up), `rt_grants`, `rt_mcu_run_s` (wall time spent waiting for
the MCU to reach its grants).
"""
from __future__ import annotations

import statistics
import time

SLICE_US = 4000      # the MCU runs this long (its clock) between two world catch-ups
FIRST_OUT_S = 10.0   # the MCU's first PLANT_OUT, and each grant, must come within this (wall)


class _Pacing:
    """The slices' bookkeeping: lag at each catch-up, grants, wall time waiting for the MCU."""

    def __init__(self) -> None:
        self.lags: list[float] = []
        self.grants = 0
        self.waited_s = 0.0

    def fields(self) -> dict:
        lags = sorted(self.lags)
        return {"rt_lag_ms_p50": round(statistics.median(lags), 2) if lags else None,
                "rt_lag_ms_p99": round(lags[int(0.99 * (len(lags) - 1))], 2) if lags else None,
                "rt_lag_ms_max": round(lags[-1], 2) if lags else None,
                "rt_grants": self.grants, "rt_mcu_run_s": round(self.waited_s, 3)}


def _first_tick(mcu) -> int:
    deadline = time.monotonic() + FIRST_OUT_S
    while mcu.last_tick_us() is None:
        if time.monotonic() > deadline:
            raise RuntimeError("no PLANT_OUT from the MCU within %g s; stderr: %s"
                               % (FIRST_OUT_S, mcu.stderr_text()))
        time.sleep(0.001)
    return mcu.last_tick_us()


def _wait_grant(run, hold_ms: int, t: int) -> None:
    """The MCU runs in realtime up to the grant and holds there; MCU -> computer bytes flow."""
    mcu, proxy = run.mcu, run.proxy
    limit = time.monotonic() + FIRST_OUT_S
    while mcu.last_tick_us() < hold_ms * 1000:
        proxy.pump_from_mcu(t)
        if time.monotonic() > limit or not mcu.running():
            raise RuntimeError("the MCU did not reach its grant (%d ms) within %g s; stderr: %s"
                               % (hold_ms, FIRST_OUT_S, mcu.stderr_text()))
        time.sleep(0.0002)


def drive_paced(run, progress) -> tuple[str, dict]:
    """Drive `run` (a HilRun on a realtime MCU with the hold) to its end; returns (reason, fields)."""
    world, mcu, proxy, computer = run.world, run.mcu, run.proxy, run.computer
    battery = world.vehicle.plant.battery_mv
    mcu.send_plant(0, 0, battery)
    out_a = out_b = 0
    pacing = _Pacing()
    reason = None
    mcu0 = _first_tick(mcu)
    t = 0
    while reason is None:
        # the world catches up with the MCU's last tick (the MCU holds at its grant meanwhile)
        pacing.lags.append((mcu.last_tick_us() - mcu0 - world.t_us) / 1000.0)
        while world.t_us < mcu.last_tick_us() - mcu0 and reason is None:
            world.step(out_a, out_b)
            t = world.t_us
            computer.step(world, run.state)
            if progress is not None and t % 100_000 == 0:
                progress(world)
            reason = world.finished()
        proxy.pump_to_mcu(t, 0)
        hold_ms = (mcu0 + t + SLICE_US) // 1000
        mcu.send_plant(*world.vehicle.encoders(), battery, time_us=mcu0 + t, hold_ms=hold_ms)
        pacing.grants += 1
        t_wait = time.monotonic()
        _wait_grant(run, hold_ms, t)
        pacing.waited_s += time.monotonic() - t_wait
        out = mcu.latest()
        if out is not None:
            out_a, out_b = out.out_a, out.out_b
            run.take(out, t)
        proxy.pump_from_mcu(t)
    return reason, {"clock": "realtime", **pacing.fields(),
                    "plant_out_records": mcu.plant_out_count, "plant_in_records": mcu.plant_in_sent}
