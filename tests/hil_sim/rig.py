"""One closed-loop run (`run_once`): checks the options, picks the vehicle computer and the MCU tier,
and drives the course; the HIL run with the host MCU build (`run_hil`) lives here too."""
from __future__ import annotations

import os
import time
from pathlib import Path

from firmware.config import replace
from tests.hil_sim.board_runner import BoardMcu
from tests.hil_sim.direct import CONTROLLERS, PROCESSING_US, course_config, run_direct
from tests.hil_sim.floor import floor_fields
from tests.hil_sim.hil_run import HilRun, run_dir
from tests.hil_sim.inproc_computer import InprocComputer
from tests.hil_sim.link_proxy import LinkProxy
from tests.hil_sim.loop_process import LoopProcess
from tests.hil_sim.mcu_runner import HostMcu, PlantOut, build
from tests.hil_sim.paced import drive_paced
from tests.hil_sim.qemu_runner import BOARD, QemuMcu, missing_tools
from tests.hil_sim.world import World


class UsageError(Exception):
    """A command-line value the simulator cannot use; one line for the user."""


def loop_program_available() -> bool:
    return (Path(__file__).resolve().parents[2] / "firmware" / "loop.py").exists()


def pick_vehicle(vehicle: str, controller: str) -> str:
    if controller == "ir" and vehicle == "process":
        raise UsageError("--controller ir: the IR baseline has no camera and runs in the simulator "
                         "(--vehicle inproc or direct)")
    if vehicle != "auto":
        return vehicle
    if controller == "ir":
        return "inproc"
    return "process" if loop_program_available() else "inproc"


def run_once(course, cfg, controller: str, speed: float, faults, vehicle: str = "auto", mcu: str = "host",
             clock: str = "lockstep", link: str = "uart", gcs: str | None = None, seed: int = 1,
             progress=None, workdir: Path | None = None, wait_arm: bool = False,
             vehicle_tables: dict | None = None, record: str | None = None,
             camera_replay: str | None = None, plant_port: str | None = None) -> tuple[dict, object]:
    """One run by whichever path `vehicle` names; returns (report, world). `mcu`: host, qemu, or a
    board's link port (with `plant_port`). `vehicle_tables`: more overlay tables for the vehicle
    program (process mode), e.g. the console's."""
    if wait_arm and not (gcs or vehicle_tables):
        raise UsageError("--wait-arm: needs --gcs URL (a ground station must arm the vehicle)")
    if controller not in CONTROLLERS:
        raise UsageError(f"--controller: unknown controller {controller!r} (have {', '.join(CONTROLLERS)})")
    if not 0.05 <= speed <= cfg.drive.max_speed_m_s:
        raise UsageError(f"--speed: {speed:g} m/s is outside 0.05..{cfg.drive.max_speed_m_s:g} "
                         f"([drive] max_speed_m_s)")
    cfg = replace(cfg, "loop", speed_m_s=speed)
    cfg = course_config(cfg, course)
    mode = pick_vehicle(vehicle, controller)
    if plant_port and mcu in ("host", "qemu"):
        raise UsageError(f"--plant-port: a board's second port, only with --mcu PORT (not --mcu {mcu})")
    _check_vehicle_options(mode, mcu, gcs, vehicle_tables, record, camera_replay)
    t0 = time.monotonic()
    if mode == "direct":
        rep, world = run_direct(course, cfg, controller, faults, seed=seed, progress=progress)
    elif mcu == "qemu":                  # tier 2: the STM32 image in QEMU, paced (tests/hil_sim/paced.py)
        rep, world = run_qemu(course, cfg, controller, faults, mode=mode, gcs=gcs, seed=seed,
                              progress=progress, workdir=workdir, link=link, wait_arm=wait_arm)
    elif mcu != "host":                  # tier 3: a real board on two serial ports, paced as QEMU
        rep, world = run_board(course, cfg, controller, faults, mcu, plant_port, mode=mode, gcs=gcs,
                               seed=seed, progress=progress, workdir=workdir, link=link,
                               wait_arm=wait_arm)
    else:
        rep, world = run_hil(course, cfg, controller, faults, mode=mode, gcs=gcs, seed=seed,
                             progress=progress, workdir=workdir, link=link, clock=clock,
                             wait_arm=wait_arm, vehicle_tables=vehicle_tables, record=record,
                             camera_replay=camera_replay)
    if record:
        from tests.hil_sim.record import add_ground_truth
        rep["record_truth_samples"] = add_ground_truth(record, world)
    rep["wall_s"] = round(time.monotonic() - t0, 3)
    rep.update(floor_fields(world.recorder.course, cfg.drive, world.vehicle.plant.grip_m_s2, rep,
                            stops=world.delivery.stops()))
    return rep, world


def _check_vehicle_options(mode: str, mcu: str, gcs, vehicle_tables, record, camera_replay) -> None:
    """Options that need the vehicle program (or the host MCU): one line when this run has not."""
    if vehicle_tables and (mode != "process" or mcu != "host"):
        raise UsageError(f"--console: the browser console is part of the vehicle program, which "
                         f"this run does not start (vehicle {mode}, MCU {mcu}; use --vehicle process, "
                         f"--mcu host)")
    if gcs and mode != "process":
        raise UsageError(f"--gcs: the ground-station link is part of the vehicle program, which this "
                         f"run does not start (vehicle {mode}; use --vehicle process)")
    if (record or camera_replay) and (mode != "process" or mcu != "host"):
        raise UsageError(f"--record/--camera-replay: need the vehicle program with the host MCU "
                         f"(this run: vehicle {mode}, MCU {mcu}; use --vehicle process --mcu host)")


def build_for(target: str, what: str) -> Path:
    """`make -C mcu target`, or a UsageError naming make's first (and last) line."""
    try:
        return build(target)
    except RuntimeError as exc:
        lines = [ln for ln in str(exc).splitlines() if ln.strip()]
        raise UsageError(f"{what}: {lines[0]} {lines[-1] if len(lines) > 1 else ''}".rstrip()) from None


def run_hil(course, cfg, controller: str, faults, mode: str, gcs: str | None = None, seed: int = 1,
            progress=None, workdir: Path | None = None, link: str = "uart",
            clock: str = "lockstep", wait_arm: bool = False,
            vehicle_tables: dict | None = None, record: str | None = None,
            camera_replay: str | None = None) -> tuple[dict, object]:
    """Drive the course with the real MCU host build; `mode` = process | inproc.

    lockstep: the world owns time (docs/hil.md). realtime: the MCU runs its own 1 kHz clock, the
    vehicle program its monotonic clock; the world steps 1 ms per millisecond of wall time (catching
    up when a frame's rendering made it late), sends encoder counts and takes the MCU's newest
    outputs. Not repeatable, by nature."""
    build_for("host", "--mcu host: cannot build the MCU host program")
    realtime = clock == "realtime"
    with run_dir(workdir, "ains-hil-") as wd:
        world = World(course, cfg, faults, seed=seed, camera=controller != "ir")
        world.interactive = wait_arm
        if camera_replay:
            from tests.hil_sim.record import RecordedCamera
            world.renderer = RecordedCamera(camera_replay, world, cfg.camera)
        mcu = HostMcu(wd, clock=clock, drive=cfg.drive.type, can=link == "can")
        run = HilRun(world, mcu, mode, controller, link, "host-" + clock)
        try:
            mcu.start()
            _attach_computer(run, cfg, wd, faults, seed, gcs=gcs, realtime=realtime, wait_arm=wait_arm,
                             vehicle_tables=vehicle_tables, record=record)
            reason = _drive_host(run, realtime, progress)
            return run.report(reason, {}), world
        finally:
            run.close()


def run_qemu(course, cfg, controller: str, faults, mode: str = "process", gcs: str | None = None,
             seed: int = 1, progress=None, workdir: Path | None = None, link: str = "uart",
             wait_arm: bool = False) -> tuple[dict, object]:
    """Drive the course with the firmware in QEMU, paced in slices (tests/hil_sim/paced.py); the
    vehicle program as its own process on the simulator's clock (`mode` process), or inproc."""
    if link != "uart":
        raise UsageError("--mcu qemu: QEMU emulates no CAN controller; use --link uart")
    why = missing_tools()
    if why:
        raise UsageError("--mcu qemu: " + why)
    image = build_for(BOARD, "--mcu qemu: cannot build the netduinoplus2 image")
    with run_dir(workdir, "ains-hil-qemu-") as wd:
        mcu = QemuMcu(wd, drive=cfg.drive.type, image=image)
        return _run_paced(course, cfg, controller, faults, mcu, "qemu-realtime", mode, wd, gcs=gcs,
                          seed=seed, progress=progress, wait_arm=wait_arm)


def run_board(course, cfg, controller: str, faults, port: str, plant_port: str | None,
              mode: str = "process", gcs: str | None = None, seed: int = 1, progress=None,
              workdir: Path | None = None, link: str = "uart", wait_arm: bool = False) -> tuple[dict, object]:
    """Drive the course with a real board running the hil build (tests/hil_sim/board_runner.py):
    the link on `port`, the plant port on `plant_port`, paced as QEMU is."""
    if not plant_port:
        raise UsageError(f"--mcu {port}: a board needs --plant-port PORT2 too (its USART2: the motor "
                         f"outputs and encoder counts; docs/hil.md \"With your board\")")
    if link != "uart":
        raise UsageError(f"--mcu {port}: the board tier runs the link on USART1; use --link uart")
    for option, path in (("--mcu", port), ("--plant-port", plant_port)):
        if not os.path.exists(path):
            raise UsageError(f"{option} {path}: no such serial port (have host, qemu, or a board's port)")
    with run_dir(workdir, "ains-hil-board-") as wd:
        mcu = BoardMcu(wd, port, plant_port)
        return _run_paced(course, cfg, controller, faults, mcu, "board-realtime", mode, wd, gcs=gcs,
                          seed=seed, progress=progress, wait_arm=wait_arm, baud=cfg.link.baud)


def _run_paced(course, cfg, controller: str, faults, mcu, mcu_name: str, mode: str, wd: Path,
               gcs: str | None, seed: int, progress, wait_arm: bool, baud: int | None = None):
    """The run against an MCU that keeps its own clock (QEMU, a board): paced.drive_paced."""
    world = World(course, cfg, faults, seed=seed, camera=controller != "ir")
    world.interactive = wait_arm
    run = HilRun(world, mcu, mode, controller, "uart", mcu_name)
    try:
        mcu.start()
        _attach_computer(run, cfg, wd, faults, seed, gcs=gcs, wait_arm=wait_arm, baud=baud)
        reason, fields = drive_paced(run, progress)
        return run.report(reason, fields), world
    finally:
        run.close()


def _attach_computer(run: HilRun, cfg, wd: Path, faults, seed: int, gcs: str | None = None,
                     realtime: bool = False, wait_arm: bool = False, vehicle_tables: dict | None = None,
                     record: str | None = None, baud: int | None = None) -> None:
    """The link proxy on the MCU's link port, and the vehicle computer on the proxy's pty: the
    vehicle program (`run.mode` process, on the simulator's clock unless `realtime`) or inproc."""
    mcu, link = run.mcu, run.link
    process = run.mode == "process"
    run.proxy = LinkProxy(mcu.can_path if link == "can" else mcu.link_path, wd, faults, seed,
                          delay_us=PROCESSING_US if process and not realtime else 0, baud=baud)
    if process:
        run.computer = LoopProcess(cfg, run.controller, run.proxy.path, wd, run.world, gcs, link=link,
                                   realtime=realtime, wait_arm=wait_arm,
                                   vehicle_tables=vehicle_tables, record=record)
    else:
        run.computer = InprocComputer(cfg, run.controller, run.proxy.path, run.world, link=link)


def _drive_host(run: HilRun, realtime: bool, progress) -> str:
    """The host build's millisecond loop (lockstep: one STEP each; realtime: paced by the wall
    clock); returns why the run ended."""
    world, mcu, proxy, computer = run.world, run.mcu, run.proxy, run.computer
    battery = world.vehicle.plant.battery_mv
    if realtime:
        out = PlantOut(state=0, faults=0, out_a=0, out_b=0, time_us=0)
        wall0 = time.monotonic_ns()
        if run.mode == "process":
            computer.wall0_ns = wall0
    else:
        out = mcu.step(0, 0, 0, battery, 0)
    run.state, run.faults, run.faults_seen = out.state, out.faults, out.faults
    reason = None
    counted = not realtime and run.link != "can"     # PLANT_OUT counts the MCU's UART bytes
    while reason is None:
        world.step(out.out_a, out.out_b)
        t = world.t_us
        if not (realtime or computer.blocked):
            proxy.settle()           # the MCU's bytes so far readable before the computer looks
        tx = computer.step(world, run.state)
        blocked = computer.blocked
        if not realtime:
            proxy.read_done()
        proxy.pump_to_mcu(t, tx, exact=not (realtime or blocked))
        enc_a, enc_b = world.vehicle.encoders()
        if realtime:
            mcu.send_plant(enc_a, enc_b, battery)
            out = mcu.latest() or out
            ahead_ns = wall0 + t * 1000 - time.monotonic_ns()
            if ahead_ns > 0:
                time.sleep(ahead_ns * 1e-9)
        else:
            out = mcu.step(t, enc_a, enc_b, battery, 0 if blocked else proxy.to_mcu)
        run.take(out, t)
        proxy.pump_from_mcu(t, out.uart_tx_total if counted else None)
        if blocked:
            time.sleep(0.0005)       # the loop's boot exchanges run on wall-clock timeouts
        if progress is not None and t % 100_000 == 0:
            progress(world)
        reason = world.finished()
    return reason
