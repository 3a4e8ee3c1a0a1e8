"""The HIL run with the MCU firmware in QEMU (`hil_sim run --mcu qemu`): realtime, tier 2.

Same world (course, vehicle dynamics, camera renderer), vehicle computer (InprocComputer: detector,
controller and the loop's rules talking through firmware.hal.link) and link proxy (link faults) as
the lockstep run in cli.py, with the STM32F405 image in qemu-system-arm (QemuMcu) instead of the
host build. QEMU cannot be stepped tick by tick, so the two take turns in slices paced by the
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

The vehicle program as a process (`--vehicle process`) runs on the simulator's virtual clock
(lockstep ticks over the sim bridge) and is not wired to the realtime tier: `--mcu qemu` uses the
in-process computer.
"""
from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path

SLICE_US = 4000      # the MCU runs this long (its clock) between two world catch-ups


def run_hil_qemu(course, cfg, controller: str, faults, seed: int = 1, progress=None,
                 workdir: Path | None = None, link: str = "uart") -> tuple[dict, object]:
    """Drive the course with the firmware in QEMU, in realtime; returns (report, world)."""
    from tests.hil_sim.cli import MCU_STOPPING, InprocComputer, LinkProxy, UsageError
    from tests.hil_sim.mcu_runner import build
    from tests.hil_sim.qemu_runner import BOARD, QemuMcu, missing_tools
    from tests.hil_sim.world import World

    if link != "uart":
        raise UsageError("--mcu qemu: QEMU emulates no CAN controller; use --link uart")
    why = missing_tools()
    if why:
        raise UsageError("--mcu qemu: " + why)
    try:
        image = build(BOARD)
    except RuntimeError as exc:
        lines = [ln for ln in str(exc).splitlines() if ln.strip()]
        raise UsageError(f"--mcu qemu: cannot build the netduinoplus2 image: {lines[0]}") from None
    tmp = None
    if workdir is None:
        tmp = tempfile.TemporaryDirectory(prefix="ains-hil-qemu-")
        workdir = Path(tmp.name)
    world = World(course, cfg, faults, seed=seed, camera=controller != "ir")
    mcu = QemuMcu(workdir, drive=cfg.drive.type, image=image)
    proxy = computer = None
    lags: list[float] = []
    grants = 0
    waited_s = 0.0
    try:
        mcu.start()
        proxy = LinkProxy(mcu.link_path, workdir, faults, seed)
        computer = InprocComputer(cfg, controller, proxy.path, world, link=link)
        battery = world.vehicle.plant.battery_mv
        mcu.send_plant(0, 0, battery)
        out_a = out_b = 0
        state = faults_seen = last_faults = 0
        stop_us = None
        reason = None
        deadline = time.monotonic() + 10.0
        while mcu.last_tick_us() is None:
            if time.monotonic() > deadline:
                raise RuntimeError("no PLANT_OUT from QEMU within 10 s; stderr: " + mcu.stderr_text())
            time.sleep(0.001)
        mcu0 = mcu.last_tick_us()
        t = 0
        while reason is None:
            # the world catches up with the MCU's last tick (the MCU holds at its grant meanwhile)
            behind = mcu.last_tick_us() - mcu0 - world.t_us
            lags.append(behind / 1000.0)
            while world.t_us < mcu.last_tick_us() - mcu0 and reason is None:
                world.step(out_a, out_b)
                t = world.t_us
                computer.step(world, state)
                if progress is not None and t % 100_000 == 0:
                    progress(world)
                reason = world.finished()
            proxy.pump_to_mcu(t, 0)
            hold_ms = (mcu0 + t + SLICE_US) // 1000
            mcu.send_plant(*world.vehicle.encoders(), battery, time_us=mcu0 + t, hold_ms=hold_ms)
            grants += 1
            # the MCU runs in realtime up to the grant and holds there
            t_wait = time.monotonic()
            limit = t_wait + 10.0
            while mcu.last_tick_us() < hold_ms * 1000:
                proxy.pump_from_mcu(t)
                if time.monotonic() > limit or not mcu.running():
                    raise RuntimeError("the MCU did not reach its grant (%d ms) within 10 s; stderr: %s"
                                       % (hold_ms, mcu.stderr_text()))
                time.sleep(0.0002)
            waited_s += time.monotonic() - t_wait
            out = mcu.latest()
            if out is not None:
                out_a, out_b = out.out_a, out.out_b
                if out.state != state and out.state == MCU_STOPPING and stop_us is None:
                    stop_us = t
                state, last_faults = out.state, out.faults
                faults_seen |= out.faults
            proxy.pump_from_mcu(t)
        world.recorder.end_reason = reason
        lags.sort()
        extra = {"mode": "inproc", "controller": controller, "speed_m_s": cfg.loop.speed_m_s,
                 "mcu": "qemu-realtime", "link": link, "clock": "realtime",
                 "mcu_faults": int(last_faults), "mcu_faults_seen": int(faults_seen),
                 "mcu_state": int(state), "link_bytes_to_mcu": proxy.to_mcu,
                 "mcu_stopping_after_fault_s": (round(stop_us * 1e-6 - world.first_fault_s, 4)
                                                if stop_us is not None and world.first_fault_s is not None
                                                else None),
                 "link_bytes_dropped": proxy.dropped, "link_bytes_corrupted": proxy.corrupted,
                 "rt_lag_ms_p50": round(statistics.median(lags), 2) if lags else None,
                 "rt_lag_ms_p99": round(lags[int(0.99 * (len(lags) - 1))], 2) if lags else None,
                 "rt_lag_ms_max": round(lags[-1], 2) if lags else None,
                 "rt_grants": grants, "rt_mcu_run_s": round(waited_s, 3),
                 "plant_out_records": mcu.plant_out_count, "plant_in_records": mcu.plant_in_sent,
                 **computer.stats()}
        return world.report(extra), world
    finally:
        if computer is not None:
            computer.close()
        if proxy is not None:
            proxy.close()
        mcu.stop()
        if tmp is not None:
            tmp.cleanup()
