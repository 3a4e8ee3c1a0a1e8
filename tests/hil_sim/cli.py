"""`python -m tests.hil_sim run|compare`: one closed-loop run, or every controller side by side.

run      drive a course once; progress bar on stderr, summary on stdout, report JSON and plot PNG;
         exit 0 when the course was completed, 1 when not, 2 on bad input (one line, no traceback).
compare  run every controller on one course at one speed; writes build/sim/compare.md and .json.

Where the vehicle computer runs (`--vehicle`, docs/hil.md):
  process  the real vehicle program (`python -m firmware`) in its own process, frames and virtual
           time through the sim bridge (firmware/hal/sim_shm.py), the real MCU host build in lockstep;
  inproc   detector + controller + the loop's rules inside the simulator (tests/hil_sim/direct.py's
           Computer), setpoints through firmware.hal.link to the real MCU host build in lockstep;
  direct   everything in this process, with the Python MCU model: no MCU build needed (tuning, tests).
The default is `process` when the loop program exists, else `inproc`; the `ir` baseline has no
camera and always runs inproc (or direct).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from firmware.config import ConfigError, load_config, replace
from firmware.hal.sim_shm import SimBridgeError
from firmware.protocol import fault_names, setpoint_units
from tests.hil_sim.course import CourseError, load_course
from tests.hil_sim.direct import CONTROLLERS, course_config, run_direct
from tests.hil_sim.faults import FaultSpecError, parse_faults
from tests.hil_sim.floor import floor_fields, floor_text
from tests.hil_sim.record import RecordingError

DEFAULT_SPEED = 2.0
BUILD = Path("build/sim")


class UsageError(Exception):
    """A command-line value the simulator cannot use; one line for the user."""


def _run_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m tests.hil_sim run",
                                description="Drive the simulated vehicle round a course once.")
    p.add_argument("--course", default=None, help="course JSON (default: tests/hil_sim/courses/default.json)")
    p.add_argument("--controller", default="ains", help="steering law: " + " | ".join(CONTROLLERS))
    p.add_argument("--speed", type=float, default=DEFAULT_SPEED, help="cruise speed, m/s (default 2.0)")
    p.add_argument("--link", choices=("uart", "can"), default="uart")
    p.add_argument("--mcu", default="host", help="host | qemu | PORT (a real board's serial port)")
    p.add_argument("--clock", choices=("lockstep", "realtime"), default="lockstep")
    p.add_argument("--faults", default="", help="fault spec, e.g. link_cut@5.0,corrupt=1e-3,freeze@3.0+1.0")
    p.add_argument("--gcs", default=None, help="MAVLink ground-station URL for the vehicle program")
    p.add_argument("--wait-arm", action="store_true",
                   help="with --gcs: stay disarmed until a ground station arms the vehicle; the run "
                        "then ends only on completion, leaving the course, the time limit or Ctrl-C")
    p.add_argument("--report", default=None, help="report JSON path")
    p.add_argument("--plot", default=None, help="plot PNG path")
    p.add_argument("--console", nargs="?", type=int, const=8080, default=None, metavar="PORT",
                   help="serve the browser console on 127.0.0.1:PORT (default 8080) and drive from "
                        "it: realtime clock, disarmed until armed from the page (docs/console.md)")
    p.add_argument("--record", default=None, metavar="F.mcap",
                   help="the vehicle program records the run into F, with the simulator's ground "
                        "truth as extra channels (docs/recording.md)")
    p.add_argument("--camera-replay", default=None, metavar="F.mcap",
                   help="a recording's frames as the camera (open loop)")
    p.add_argument("--vehicle", choices=("auto", "process", "inproc", "direct"), default="auto",
                   help="where the vehicle computer runs (see docs/hil.md); default auto")
    p.add_argument("--config", default=None, help="vehicle config file laid over firmware/config.toml")
    p.add_argument("--overlay", default=None, help="a further overlay (only the keys it changes)")
    p.add_argument("--seed", type=int, default=1, help="noise seed (runs are deterministic per seed)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def _compare_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m tests.hil_sim compare",
                                description="Run every controller on one course; write build/sim/compare.md/.json.")
    p.add_argument("--course", default=None)
    p.add_argument("--speed", type=float, default=1.0)
    p.add_argument("--controllers", default=",".join(CONTROLLERS))
    p.add_argument("--vehicle", choices=("auto", "process", "inproc", "direct"), default="direct",
                   help="default direct (fast, deterministic); process/inproc use the real MCU")
    p.add_argument("--out", default=str(BUILD / "compare"), help="output path without extension")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--config", default=None)
    p.add_argument("--overlay", default=None)
    p.add_argument("--quiet", action="store_true")
    return p


# ---- progress and summary ------------------------------------------------------------------------

class Progress:
    """A one-line progress bar on stderr: distance along the course, virtual time, speed, error."""

    def __init__(self, label: str, enabled: bool) -> None:
        self.label, self.enabled = label, enabled and sys.stderr is not None
        self.t0 = time.monotonic()
        self.tty = self.enabled and sys.stderr.isatty()
        self._last_pct = -10

    def __call__(self, world) -> None:
        if not self.enabled:
            return
        r = world.recorder
        L = r.course.length_m   # the route measured on (a mission's branches included), not the main line
        s = r.s[-1] if r.s else 0.0
        pct = int(100 * s / L)
        if not self.tty and pct < self._last_pct + 10:
            return              # a log file gets a line every 10 %, a terminal a live bar
        self._last_pct = pct
        filled = min(30, max(0, int(30 * s / L)))
        cte = abs(r.cte[-1]) * 1000 if r.cte else 0.0
        line = (f"{self.label} [{'#' * filled}{'.' * (30 - filled)}] {s:6.1f}/{L:.1f} m  "
                f"t={world.t_s:6.1f} s  v={world.vehicle.speed:4.2f} m/s  cte={cte:5.1f} mm  "
                f"wall={time.monotonic() - self.t0:5.1f} s")
        sys.stderr.write(("\r" + line) if self.tty else (line + "\n"))
        sys.stderr.flush()

    def done(self) -> None:
        if self.enabled and self.tty:
            sys.stderr.write("\n")
            sys.stderr.flush()


def mcu_fault_text(now: int, seen: int | None = None) -> str:
    """'0x0004 COMMAND_TIMEOUT' (names from firmware.protocol), and the bits seen during the run."""
    text = f"0x{now:04x} {fault_names(now)}" if now else "0x0000"
    if seen and seen != now:
        text += f" (seen during the run: 0x{seen:04x} {fault_names(seen)})"
    return text


def summary(rep: dict) -> str:
    ok = "COMPLETED" if rep["completed"] else f"NOT COMPLETED ({rep['end_reason']})"
    lines = [
        f"{rep['course']} ({rep['course_length_m']:.1f} m), controller {rep['controller']} at "
        f"{rep['speed_m_s']:g} m/s, vehicle {rep['mode']}, MCU {rep['mcu']}: {ok}",
        f"  distance {rep['distance_m']:.2f} m in {rep['time_s']:.2f} s (mean {rep['mean_speed_m_s']:.2f} m/s, "
        f"top {rep['top_speed_m_s']:.2f} m/s)",
        *([floor_text(rep)] if "floor_s" in rep else []),
        f"  cross-track error: RMS {rep['rms_cte_m'] * 1000:.1f} mm, max {rep['max_cte_m'] * 1000:.1f} mm, "
        f"mean |e| {rep['mean_abs_cte_m'] * 1000:.1f} mm, off the tape {rep['off_line_pct']:.1f} % of the time",
        f"  line-lost events {rep['line_lost_events']}, path excess "
        + (f"{rep['path_excess_pct']:+.2f} %" if rep.get("path_excess_pct") is not None else "n/a")
        + f", MCU faults {mcu_fault_text(rep['mcu_faults'], rep.get('mcu_faults_seen'))}, "
        f"slide {rep['slide_s']:.2f} s",
    ]
    if rep.get("mission"):                   # docs/missions.md
        errs = ", ".join("n/a" if e is None else f"{e * 1000:+.1f}" for e in rep["stop_errors_m"])
        lines.append(f"  mission {rep['mission']!r}: route {' > '.join(['main'] + rep['mission_route'])}, "
                     f"driven {' > '.join(rep['path_taken'])}, stations {rep['stations_reached']}/"
                     f"{rep['stations_expected']} (stop error mm: {errs or 'none'})"
                     + (f", expected fault: {rep['mission_fault_expected']}" if rep["mission_fault_expected"] else ""))
    if rep.get("faults_spec"):
        rest = rep.get("rest_after_fault_s")
        lines.append(f"  faults {rep['faults_spec']!r}: at rest "
                     + (f"{rest:.3f} s after the first fault" if rest is not None else "never after the fault"))
    if rep.get("wall_s"):
        lines.append(f"  {rep['sim_time_s']:.1f} s of virtual time in {rep['wall_s']:.1f} s wall "
                     f"(x{rep['sim_time_s'] / max(rep['wall_s'], 1e-9):.2f})")
    return "\n".join(lines)


# ---- one run --------------------------------------------------------------------------------------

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
             camera_replay: str | None = None) -> tuple[dict, object]:
    """One run by whichever path `vehicle` names; returns (report, world). `vehicle_tables`: more
    overlay tables for the vehicle program (process mode), e.g. the console's."""
    if wait_arm and not (gcs or vehicle_tables):
        raise UsageError("--wait-arm: needs --gcs URL (a ground station must arm the vehicle)")
    if controller not in CONTROLLERS:
        raise UsageError(f"--controller: unknown controller {controller!r} (have {', '.join(CONTROLLERS)})")
    if not 0.05 <= speed <= cfg.drive.max_speed_m_s:
        raise UsageError(f"--speed: {speed:g} m/s is outside 0.05..{cfg.drive.max_speed_m_s:g} "
                         f"([drive] max_speed_m_s)")
    cfg = replace(cfg, "loop", speed_m_s=speed)
    cfg = course_config(cfg, course)
    mode = pick_vehicle("inproc" if mcu == "qemu" and vehicle == "auto" else vehicle, controller)
    if vehicle_tables and mode != "process":
        raise UsageError(f"--console: the browser console is part of the vehicle program, which "
                         f"this run does not start (vehicle {mode}; use --vehicle process, --mcu host)")
    if gcs and mode != "process":
        raise UsageError(f"--gcs: the ground-station link is part of the vehicle program, which this "
                         f"run does not start (vehicle {mode}; use --vehicle process, --mcu host)")
    if (record or camera_replay) and (mode != "process" or mcu != "host"):
        raise UsageError(f"--record/--camera-replay: need the vehicle program with the host MCU "
                         f"(this run: vehicle {mode}, MCU {mcu}; use --vehicle process --mcu host)")
    t0 = time.monotonic()
    if mode == "direct":
        rep, world = run_direct(course, cfg, controller, faults, seed=seed, progress=progress)
    elif mcu == "qemu":                  # tier 2: the STM32 image in QEMU, realtime (tests/hil_sim/realtime.py)
        if mode != "inproc":
            raise UsageError("--mcu qemu: the realtime tier runs the vehicle computer in process "
                             "(--vehicle inproc)")
        from tests.hil_sim.realtime import run_hil_qemu
        rep, world = run_hil_qemu(course, cfg, controller, faults, seed=seed, progress=progress,
                                  workdir=workdir, link=link)
    else:
        if mcu != "host":
            raise UsageError(f"--mcu {mcu}: a real board on a serial port is not wired into the "
                             "simulator yet (have host, qemu)")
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


# ---- the HIL run: real MCU host build in lockstep, vehicle computer in process or in the loop program --

PROXY_WAIT_S = 3.0              # how long the proxy waits for bytes the computer said it wrote
LOOP_ATTACH_S = 60.0            # the vehicle program's start-up (imports OpenCV, numpy) on a busy machine
LOOP_TICK_S = 20.0              # one tick of the vehicle program may take this long (wall) before we give up
MCU_ARMED = 1
MCU_STOPPING = 2


class LinkProxy:
    """Sits between the computer's UART and the MCU's: forwards and counts bytes, delays the
    computer's bytes by its processing time, and injects the link faults (cut, loss, corruption).

    The computer opens `path` (a pty of ours); we hold the MCU's pty (`mcu_path`). Knowing how many
    bytes the computer wrote (its link counter), `pump_to_mcu` reads exactly that many before the
    MCU steps, and `to_mcu` is the MCU's `link_rx_total`: the run is deterministic.
    """

    def __init__(self, mcu_path: str, workdir: Path, faults, seed: int, delay_us: int = 0) -> None:
        import os
        import tty
        import numpy as np
        self.os, self.np = os, np
        self.faults = faults
        self.rng = np.random.default_rng(seed + 23)
        self.delay_us = delay_us
        self.mcu_fd = os.open(mcu_path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        tty.setraw(self.mcu_fd)
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        os.set_blocking(self.master, False)
        self.path = workdir / "computer_uart"
        if self.path.is_symlink() or self.path.exists():
            self.path.unlink()
        self.path.symlink_to(os.ttyname(self.slave))
        self.from_computer = 0
        self.to_mcu = 0
        self.dropped = 0
        self.corrupted = 0
        self.queue: list[tuple[int, bytes]] = []

    def _filter(self, data: bytes, t_s: float) -> bytes:
        f = self.faults
        if f.link_cut_at(t_s):
            self.dropped += len(data)
            return b""
        if not (f.loss or f.corrupt):
            return data
        np = self.np
        buf = np.frombuffer(data, np.uint8).copy()
        if f.corrupt:
            hit = self.rng.random(len(buf)) < f.corrupt
            if hit.any():
                bits = self.rng.integers(0, 8, int(hit.sum()))
                buf[hit] ^= (1 << bits).astype(np.uint8)
                self.corrupted += int(hit.sum())
        if f.loss:
            keep = self.rng.random(len(buf)) >= f.loss
            self.dropped += int((~keep).sum())
            buf = buf[keep]
        return buf.tobytes()

    def pump_to_mcu(self, t_us: int, expect_total: int) -> None:
        """Read what the computer wrote (at least `expect_total` bytes in all), release what is due."""
        import select
        os = self.os
        deadline = None
        while True:
            try:
                chunk = os.read(self.master, 65536)
            except BlockingIOError:
                chunk = b""
            except OSError:          # the computer closed its end (EIO): nothing to read
                chunk = b""
            if chunk:
                self.from_computer += len(chunk)
                self.queue.append((t_us + self.delay_us, chunk))
                continue
            if self.from_computer >= expect_total:
                break
            if deadline is None:
                deadline = time.monotonic() + PROXY_WAIT_S
            elif time.monotonic() > deadline:
                raise RuntimeError(f"link proxy: the computer reported {expect_total} bytes written, "
                                   f"only {self.from_computer} arrived within {PROXY_WAIT_S:g} s")
            select.select([self.master], [], [], 0.01)
        while self.queue and self.queue[0][0] <= t_us:
            _, chunk = self.queue.pop(0)
            out = self._filter(chunk, t_us * 1e-6)
            while out:
                try:
                    n = os.write(self.mcu_fd, out)
                except BlockingIOError:
                    time.sleep(0.0005)
                    continue
                self.to_mcu += n
                out = out[n:]

    def pump_from_mcu(self, t_us: int) -> None:
        """MCU -> computer: telemetry and answers, cut with the link, otherwise passed through."""
        os = self.os
        while True:
            try:
                chunk = os.read(self.mcu_fd, 65536)
            except (BlockingIOError, OSError):
                return
            if not chunk:
                return
            if self.faults.link_cut_at(t_us * 1e-6):
                continue
            try:
                os.write(self.master, chunk)
            except (BlockingIOError, OSError):
                pass                     # the computer is not reading: a real UART drops too

    def close(self) -> None:
        for fd in (self.mcu_fd, self.master, self.slave):
            try:
                self.os.close(fd)
            except OSError:
                pass
        try:
            self.path.unlink()
        except OSError:
            pass


class InprocComputer:
    """The vehicle computer inside the simulator, talking to the real MCU through firmware.hal.link:
    HELLO, the `[drive]` parameters, ARM, then setpoints from direct.Computer."""

    def __init__(self, cfg, controller: str, port: Path, world, link: str = "uart") -> None:
        import dataclasses
        from firmware.hal.link import open_link
        from tests.hil_sim.direct import Computer
        self.computer = Computer(cfg, controller)
        self.cfg = cfg
        self.world = world
        link_cfg = dataclasses.replace(cfg.link, **link_keys(link, port))
        self.link = open_link(link_cfg, clock_ns=lambda: world.t_us * 1000)
        self.phase = "hello"
        self.next_us = 0
        self.params_acked = 0

    def step(self, world, mcu_state: int) -> int:
        """Act at this millisecond; returns the link's tx byte total."""
        from firmware import protocol as P
        link, t = self.link, world.t_us
        link.poll()
        if self.phase != "run":
            world.armed_us = t
            while world.take_frame() is not None:
                pass                                      # frames before arming are not looked at
        if self.phase == "hello":
            if link.hello_count:
                for pid, value in P.params_from_drive(self.cfg.drive):
                    link.param_set(pid, value)
                self.phase, self.next_us = "params", t + 50_000
            elif t >= self.next_us:
                link.hello_request()
                self.next_us = t + 100_000
        elif self.phase == "params" and t >= self.next_us:
            link.arm()
            self.phase, self.next_us = "arming", t + 200_000
        elif self.phase == "arming":
            if mcu_state == MCU_ARMED:
                self.phase = "run"
            elif t >= self.next_us:
                link.arm()
                self.next_us = t + 200_000
        elif self.phase == "run":
            sp = self.computer.step(world)
            if sp is not None:
                link.send_setpoint(*setpoint_units(*sp))
        return link.counters.tx_bytes

    def stats(self) -> dict:
        return {**self.computer.stats(), "link_counters": self.link.counters.as_dict()}

    def close(self) -> None:
        self.link.close()


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {v!r} as TOML")


def write_overlay(path: Path, tables: dict[str, dict]) -> None:
    """A TOML overlay of plain tables (the vehicle program's --overlay)."""
    lines = []
    for name, keys in tables.items():
        lines.append(f"[{name}]")
        lines += [f"{k} = {_toml_value(v)}" for k, v in keys.items()]
        lines.append("")
    path.write_text("\n".join(lines))


class LoopProcess:
    """The real vehicle program (`python -m firmware`) with the sim camera and clock; ticks, frames and
    virtual time go through the sim bridge, its setpoints through the link proxy to the MCU."""

    def __init__(self, cfg, controller: str, port: Path, workdir: Path, world, gcs: str | None,
                 link: str = "uart", realtime: bool = False, wait_arm: bool = False,
                 vehicle_tables: dict | None = None, record: str | None = None) -> None:
        import os
        from firmware.hal.sim_shm import SimBridge
        self.world = world
        shm_dir = Path("/dev/shm") if Path("/dev/shm").is_dir() else workdir
        self.shm_path = shm_dir / f"ains-sim-{os.getpid()}-{id(self) & 0xffff:x}"
        self.bridge = SimBridge.create(self.shm_path, cfg.camera.width, cfg.camera.height)
        try:
            self._start(cfg, controller, port, workdir, gcs, link, realtime, wait_arm,
                        vehicle_tables, record)
        except BaseException:        # a failed start, or a signal while it waits: the block goes too
            self.bridge.close()
            if getattr(self, "proc", None) is not None and self.proc.poll() is None:
                self.proc.kill()
                self.proc.wait()
            raise

    def _start(self, cfg, controller, port, workdir, gcs, link, realtime, wait_arm,
               vehicle_tables, record) -> None:
        """Write the overlay, start the vehicle program and wait until it attached to the bridge."""
        import subprocess
        world = self.world
        tables = {
            "camera": {"backend": "sim", "device": str(self.shm_path)},
            # realtime: the loop's own monotonic clock, a tick per arriving frame (as on the vehicle)
            "loop": {"clock": "monotonic", "pacing": "camera"} if realtime else {"clock": "sim"},
            "link": link_keys(link, port),
            "vision": {"track": cfg.vision.track, "detect": list(cfg.vision.detect)},
        }
        tables["loop"].update({"auto_arm": not wait_arm, "controller": controller,
                               "speed_m_s": cfg.loop.speed_m_s})
        if gcs:
            tables["gcs"] = {"enabled": True, "url": gcs}
        if cfg.record.enabled:
            from tests.hil_sim.record import record_keys
            tables["record"] = record_keys(record)
        for name, keys in (vehicle_tables or {}).items():
            tables.setdefault(name, {}).update(keys)
        self.overlay = workdir / "vehicle_overlay.toml"
        write_overlay(self.overlay, tables)
        args = [sys.executable, "-m", "firmware"]
        user = [s for s in cfg.sources[1:]]
        if user:
            args += ["--config", user[0]]
        args += ["--overlay", str(self.overlay)]
        self.log_path = workdir / "vehicle.log"
        self._log = open(self.log_path, "wb")
        self.proc = subprocess.Popen(args, stdin=subprocess.DEVNULL, stdout=self._log, stderr=subprocess.STDOUT,
                                     cwd=str(Path(__file__).resolve().parents[2]))
        deadline = time.monotonic() + LOOP_ATTACH_S
        while True:
            try:
                self.bridge.wait_loop_attached(0.2)
                break
            except Exception:
                if self.proc.poll() is not None:
                    raise RuntimeError(f"the vehicle program exited ({self.proc.returncode}) before attaching; "
                                       f"log: {self.log_tail()}") from None
                if time.monotonic() > deadline:
                    raise RuntimeError(f"the vehicle program did not attach within {LOOP_ATTACH_S:g} s; "
                                       f"log: {self.log_tail()}") from None
        self.period_us = world.frame_period_us
        self.next_tick_us = 0
        self.ticks = 0
        self._waiting = 0
        self._blocked = False
        self.realtime = realtime
        self.wall0_ns = 0             # realtime: monotonic time of virtual time 0
        self._state = -1
        self.lost_events = 0

    def log_tail(self, n: int = 1200) -> str:
        try:
            return self.log_path.read_text(errors="replace")[-n:].strip()
        except OSError:
            return "(no log)"

    @property
    def blocked(self) -> bool:
        """The loop is inside a blocking MCU exchange (boot): step the MCU without waiting for bytes."""
        return self._blocked

    def _tick_done(self, seq: int) -> bool:
        """Spin until the loop finished tick `seq` (True) or blocked inside it (False)."""
        from firmware.hal.sim_shm import W_TICK_DONE
        b = self.bridge
        deadline = time.monotonic() + LOOP_TICK_S
        n = 0
        while int(b._h[W_TICK_DONE]) < seq:     # no public non-blocking accessor for this word yet
            if b.loop_blocked:
                return False
            n += 1
            if n > 50:
                time.sleep(0.0002)
                if n % 500 == 0 and self.proc.poll() is not None:
                    raise RuntimeError(f"the vehicle program exited ({self.proc.returncode}); "
                                       f"log: {self.log_tail()}")
                if time.monotonic() > deadline:
                    raise RuntimeError(f"the vehicle program did not finish tick {seq} within "
                                       f"{LOOP_TICK_S:g} s; log: {self.log_tail()}")
        return True

    def step(self, world, mcu_state: int) -> int:
        """Tick the loop when a frame arrives (or a frame period passed without one); returns its tx total."""
        if self.proc.poll() is not None:
            raise RuntimeError(f"the vehicle program exited ({self.proc.returncode}); log: {self.log_tail()}")
        b = self.bridge
        t = world.t_us
        if mcu_state != MCU_ARMED and world.recorder.moving_since is None:
            world.armed_us = t
        if self.realtime:
            # No handshake: publish each frame when it is due, stamped on the shared monotonic clock.
            got = world.take_frame()
            if got is not None:
                frame, cap_ns = got
                b.publish(frame, self.wall0_ns + cap_ns, self.wall0_ns + t * 1000)
                self.ticks += 1
            self._watch_state()
            return 0
        if self._waiting:
            self._blocked = not self._tick_done(self._waiting)
            if not self._blocked:
                self._waiting = 0
                self._watch_state()
            return b.tx_bytes_total
        if b.loop_blocked:
            self._blocked = True
            return b.tx_bytes_total
        got = world.take_frame()
        if got is not None:
            frame, cap_ns = got
            seq = b.publish(frame, cap_ns, t * 1000)
        elif t >= self.next_tick_us:
            seq = b.advance(t * 1000)
        else:
            self._blocked = False
            return b.tx_bytes_total
        self.next_tick_us = t + self.period_us
        self.ticks += 1
        self._waiting = seq
        self._blocked = not self._tick_done(seq)
        if not self._blocked:
            self._waiting = 0
            self._watch_state()
        return b.tx_bytes_total

    def _watch_state(self) -> None:
        """Count the vehicle program's own line-lost episodes (its state machine, via the bridge)."""
        from firmware import vehicle_state as VS
        s = self.bridge.loop_state
        if s != self._state:
            if s == VS.LINE_LOST:
                self.lost_events += 1
            self._state = s

    def stats(self) -> dict:
        from firmware import vehicle_state as VS
        s = self.bridge.loop_state
        return {"loop_ticks": self.ticks, "loop_state": s,
                "loop_state_name": VS.STATE_NAMES[s] if 0 <= s < len(VS.STATE_NAMES) else str(s),
                "detector_lost_events": self.lost_events}

    def close(self) -> None:
        import subprocess
        try:
            self.bridge.close()
        except Exception:
            pass
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(5.0)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._log.close()


def link_keys(link: str, port) -> dict:
    """`[link]` keys for the computer's side: the UART, or CAN through python-can's slcan backend
    (the proxy forwards the slcan ASCII bytes between the computer's pty and the MCU's slcan pty)."""
    if link == "can":
        return {"kind": "can", "interface": "slcan", "channel": str(port)}
    return {"kind": "serial", "port": str(port)}


def run_hil(course, cfg, controller: str, faults, mode: str, gcs: str | None = None, seed: int = 1,
            progress=None, workdir: Path | None = None, link: str = "uart",
            clock: str = "lockstep", wait_arm: bool = False,
            vehicle_tables: dict | None = None, record: str | None = None,
            camera_replay: str | None = None) -> tuple[dict, object]:
    """Drive the course with the real MCU host build; `mode` = process | inproc.

    lockstep: the world owns time (above). realtime: the MCU runs its own 1 kHz clock, the vehicle
    program its monotonic clock; the world steps 1 ms per millisecond of wall time (catching up when
    a frame's rendering made it late), sends encoder counts and takes the MCU's newest outputs.
    Not repeatable, by nature; the real-board and QEMU tiers run this way."""
    import tempfile
    from tests.hil_sim.direct import PROCESSING_US
    from tests.hil_sim.mcu_runner import HostMcu, PlantOut, build
    from tests.hil_sim.world import World
    try:
        build("host")
    except RuntimeError as exc:
        lines = [ln for ln in str(exc).splitlines() if ln.strip()]
        raise UsageError(f"--mcu host: cannot build the MCU host program: {lines[0]} "
                         f"{lines[-1] if len(lines) > 1 else ''}".rstrip()) from None
    tmp = None
    if workdir is None:
        tmp = tempfile.TemporaryDirectory(prefix="ains-hil-")
        workdir = Path(tmp.name)
    world = World(course, cfg, faults, seed=seed, camera=controller != "ir")
    world.interactive = wait_arm
    if camera_replay:
        from tests.hil_sim.record import RecordedCamera
        world.renderer = RecordedCamera(camera_replay, world, cfg.camera)
    realtime = clock == "realtime"
    mcu = HostMcu(workdir, clock=clock, drive=cfg.drive.type, can=link == "can")
    proxy = computer = None
    try:
        mcu.start()
        proxy = LinkProxy(mcu.can_path if link == "can" else mcu.link_path, workdir, faults, seed,
                          delay_us=PROCESSING_US if mode == "process" and not realtime else 0)
        if mode == "process":
            computer = LoopProcess(cfg, controller, proxy.path, workdir, world, gcs, link=link,
                                   realtime=realtime, wait_arm=wait_arm,
                                   vehicle_tables=vehicle_tables, record=record)
        else:
            computer = InprocComputer(cfg, controller, proxy.path, world, link=link)
        battery = world.vehicle.plant.battery_mv
        if realtime:
            out = PlantOut(state=0, faults=0, out_a=0, out_b=0, time_us=0)
            wall0 = time.monotonic_ns()
            if mode == "process":
                computer.wall0_ns = wall0
        else:
            out = mcu.step(0, 0, 0, battery, 0)
        state, faults_seen = out.state, out.faults
        stop_us = None                   # when the MCU first went STOPPING (its watchdog, or a DISARM)
        reason = None
        while reason is None:
            world.step(out.out_a, out.out_b)
            t = world.t_us
            tx = computer.step(world, state)
            blocked = mode == "process" and computer.blocked
            proxy.pump_to_mcu(t, tx)
            enc_a, enc_b = world.vehicle.encoders()
            if realtime:
                mcu.send_plant(enc_a, enc_b, battery)
                out = mcu.latest() or out
                ahead_ns = wall0 + t * 1000 - time.monotonic_ns()
                if ahead_ns > 0:
                    time.sleep(ahead_ns * 1e-9)
            else:
                out = mcu.step(t, enc_a, enc_b, battery, 0 if blocked else proxy.to_mcu)
            if out.state != state and out.state == MCU_STOPPING and stop_us is None:
                stop_us = t
            state = out.state
            faults_seen |= out.faults
            proxy.pump_from_mcu(t)
            if blocked:
                time.sleep(0.0005)       # the loop's boot exchanges run on wall-clock timeouts
            if progress is not None and t % 100_000 == 0:
                progress(world)
            reason = world.finished()
        world.recorder.end_reason = reason
        extra = {"mode": mode, "controller": controller, "speed_m_s": cfg.loop.speed_m_s,
                 "mcu": "host-" + clock, "link": link, "mcu_faults": int(out.faults), "mcu_faults_seen": int(faults_seen),
                 "mcu_state": int(out.state), "link_bytes_to_mcu": proxy.to_mcu,
                 "mcu_stopping_after_fault_s": (round(stop_us * 1e-6 - world.first_fault_s, 4)
                                                if stop_us is not None and world.first_fault_s is not None
                                                else None),
                 "link_bytes_dropped": proxy.dropped, "link_bytes_corrupted": proxy.corrupted,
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


def _load(args):
    try:
        course = load_course(args.course)
        cfg = load_config(args.config, args.overlay)
    except (CourseError, ConfigError) as exc:
        raise UsageError(str(exc)) from None
    check_mission(course_config(cfg, course))
    return course, cfg


def check_mission(cfg) -> None:
    """Read `[mission] file` once before anything starts, so a missing file or a bad step is one
    line and a usage exit, as in `python -m firmware` (which reads it again itself)."""
    if not cfg.mission.file:
        return
    from firmware.mission import MissionError, load_mission
    try:
        load_mission(cfg.mission.file, cfg)
    except MissionError as exc:
        raise UsageError(f"[mission] file: {exc}") from None


def cmd_run(argv: list[str]) -> int:
    args = _run_parser().parse_args(argv)
    try:
        course, cfg = _load(args)
        faults = parse_faults(args.faults)
    except (UsageError, FaultSpecError) as exc:
        print(f"hil_sim run: {exc}", file=sys.stderr)
        return 2
    tables, wait_arm = None, args.wait_arm
    if args.console is not None:         # tests/hil_sim/console.py: a person drives from a browser
        from tests.hil_sim.console import console_banner, console_tables
        tables, password = console_tables(cfg, args.console)
        args.clock, wait_arm = "realtime", True
        print(console_banner(args.console, password), flush=True)
    prog = Progress(f"{args.controller}", not args.quiet)
    try:
        rep, world = run_once(course, cfg, args.controller, args.speed, faults, vehicle=args.vehicle,
                              mcu=args.mcu, clock=args.clock, link=args.link, gcs=args.gcs, seed=args.seed,
                              progress=prog, wait_arm=wait_arm, vehicle_tables=tables,
                              record=args.record, camera_replay=args.camera_replay)
    except (UsageError, RecordingError) as exc:
        prog.done()
        print(f"hil_sim run: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        prog.done()
        print("hil_sim run: interrupted", file=sys.stderr)
        return 130
    except (RuntimeError, OSError, SimBridgeError) as exc:   # the vehicle program, the MCU or a pty failed
        prog.done()
        print(f"hil_sim run: the run failed: {exc}", file=sys.stderr)
        return 1
    prog.done()
    print(summary(rep))
    if args.report:
        Path(args.report).parent.mkdir(parents=True, exist_ok=True)
        Path(args.report).write_text(json.dumps(rep, indent=2, sort_keys=True) + "\n")
        print(f"  report {args.report}")
    if args.record:
        print(f"  recording {args.record} (python -m firmware.replay {args.record})")
    if args.plot:
        from tests.hil_sim.plot import write_plot
        write_plot(args.plot, course, world.recorder.series(), rep)
        print(f"  plot {args.plot}")
    return 0 if rep["completed"] else 1


# ---- compare --------------------------------------------------------------------------------------

COMPARE_KEYS = ("completed", "distance_m", "off_line_pct", "time_s", "rms_cte_m", "max_cte_m",
                "mean_abs_cte_m", "line_lost_events", "path_excess_pct", "mean_speed_m_s", "top_speed_m_s",
                "end_reason", "mode", "mcu", "floor_s", "time_over_floor")


def compare_table(rows: list[dict], course: str, speed: float) -> str:
    """The paper's table (distance, error %, time) plus our error figures, one row per controller."""
    floor = rows[0].get("floor_s") if rows else None
    out = [f"# Controllers compared on `{course}` at {speed:g} m/s", "",
           "Error % = share of the run with the reference point off the tape (|cross-track error| > half "
           "the tape width); time / floor = time over the course's physical floor"
           + (f" ({floor:.2f} s)" if floor is not None else "") + "; see docs/hil.md.", "",
           "| controller | completed | distance (m) | error % | time (m:ss.s) | time / floor | RMS CTE (mm) "
           "| max CTE (mm) | line-lost events | mean speed (m/s) | vehicle |",
           "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        m, s = divmod(r["time_s"], 60.0)
        ratio = r.get("time_over_floor")
        out.append(f"| {r['controller']} | {'yes' if r['completed'] else 'no (' + r['end_reason'] + ')'} | "
                   f"{r['distance_m']:.1f} | {r['off_line_pct']:.1f} | {int(m)}:{s:04.1f} | "
                   f"{'n/a' if ratio is None else format(ratio, '.3f')} | "
                   f"{r['rms_cte_m'] * 1000:.1f} | {r['max_cte_m'] * 1000:.1f} | {r['line_lost_events']} | "
                   f"{r['mean_speed_m_s']:.2f} | {r['mode']} |")
    return "\n".join(out) + "\n"


def compare_label(name: str, i: int, n: int) -> str:
    """The progress bar's label: which controller of how many is running."""
    return f"{name:8s} {i}/{n}"


def cmd_compare(argv: list[str]) -> int:
    args = _compare_parser().parse_args(argv)
    try:
        course, cfg = _load(args)
        names = [n.strip() for n in args.controllers.split(",") if n.strip()]
        for n in names:
            if n not in CONTROLLERS:
                raise UsageError(f"--controllers: unknown controller {n!r} (have {', '.join(CONTROLLERS)})")
    except UsageError as exc:
        print(f"hil_sim compare: {exc}", file=sys.stderr)
        return 2
    rows = []
    for i, name in enumerate(names, 1):
        prog = Progress(compare_label(name, i, len(names)), not args.quiet)
        vehicle = args.vehicle
        if name == "ir" and vehicle == "process":
            vehicle = "inproc"
        try:
            rep, _ = run_once(course, cfg, name, args.speed, parse_faults(""), vehicle=vehicle, seed=args.seed,
                              progress=prog)
        except UsageError as exc:
            prog.done()
            print(f"hil_sim compare: {exc}", file=sys.stderr)
            return 2
        prog.done()
        rows.append({"controller": name, **{k: rep.get(k) for k in COMPARE_KEYS}})
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    table = compare_table(rows, course.name, args.speed)
    out.with_suffix(".md").write_text(table)
    out.with_suffix(".json").write_text(json.dumps({"course": course.name, "speed_m_s": args.speed,
                                                    "rows": rows}, indent=2) + "\n")
    print(table)
    print(f"wrote {out.with_suffix('.md')} and {out.with_suffix('.json')}")
    return 0 if all(r["completed"] for r in rows) else 1


def main(argv: list[str], command: str = "run") -> int:
    return cmd_compare(argv) if command == "compare" else cmd_run(argv)
