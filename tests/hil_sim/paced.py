"""The paced run against an MCU that keeps its own clock (`hil_sim run --mcu qemu`, `--mcu PORT`).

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

The vehicle computer ticks inside the world's catch-up: the vehicle program (`--vehicle process`,
the default) runs on the simulator's clock over the sim bridge (firmware/hal/sim_pacer.py), one
tick per frame as in the host tier's lockstep, so it sees the same time as the world while the MCU
runs on its own realtime clock inside each slice; while it is in a blocking exchange with the MCU
(boot) the slices go on at the MCU's pace.
"""
from __future__ import annotations

import statistics
import time

SLICE_US = 4000      # the MCU runs this long (its clock) between two world catch-ups
FIRST_OUT_S = 10.0   # the MCU's first hold, and each grant, must come within this (wall)
HELD_QUIET_S = 0.05  # no PLANT_OUT for this long: the MCU's clock stands at its hold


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


def _hold_at_start(mcu, battery_mv: int) -> int:
    """Stop the MCU's clock where it is (a grant in the past holds at once: the firmware never moves
    its clock back) and return that time: the world's 0. Until then it ran free, for as long as the
    vehicle program took to start; held is when no PLANT_OUT (one per control tick) came for
    HELD_QUIET_S."""
    mcu.send_plant(0, 0, battery_mv, hold_ms=1)
    deadline = time.monotonic() + FIRST_OUT_S
    last, quiet_since = None, time.monotonic()
    while True:
        now = time.monotonic()
        tick = mcu.last_tick_us()
        if tick != last:
            last, quiet_since = tick, now
        elif tick is not None and now - quiet_since >= HELD_QUIET_S:
            return tick
        if now > deadline:
            raise RuntimeError("the MCU did not hold its clock within %g s (PLANT_OUT %s); stderr: %s"
                               % (FIRST_OUT_S, "seen" if last is not None else "never seen",
                                  mcu.stderr_text()))
        time.sleep(0.001)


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
    """Drive `run` (a HilRun on a realtime MCU with the hold) to its end; returns (reason, fields).

    The MCU is held before the world's first step: until then it runs free (the vehicle program's
    start-up takes seconds), and its first ticks can take longer than a slice."""
    world, mcu, proxy, computer = run.world, run.mcu, run.proxy, run.computer
    battery = world.vehicle.plant.battery_mv
    out_a = out_b = 0
    pacing = _Pacing()
    reason = None
    mcu0 = _hold_at_start(mcu, battery)
    t = 0
    while True:
        # grant the MCU a slice past the world's time; it runs in realtime up to it and holds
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
        if reason is not None:
            break
        # the world catches up with the MCU's last tick (the MCU holds at its grant meanwhile)
        pacing.lags.append((mcu.last_tick_us() - mcu0 - world.t_us) / 1000.0)
        while world.t_us < mcu.last_tick_us() - mcu0 and reason is None:
            world.step(out_a, out_b)
            t = world.t_us
            # the computer's tick (the vehicle program: over the sim bridge, on the world's clock);
            # its bytes into the proxy's queue, released to the MCU when due
            proxy.pump_to_mcu(t, computer.step(world, run.state))
            if progress is not None and t % 100_000 == 0:
                progress(world)
            reason = world.finished()
        proxy.pump_to_mcu(t, 0)
    return reason, {"clock": "realtime", **pacing.fields(),
                    "plant_out_records": mcu.plant_out_count, "plant_in_records": mcu.plant_in_sent}
