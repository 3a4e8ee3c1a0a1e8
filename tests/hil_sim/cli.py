"""`python -m tests.hil_sim run|compare`: one closed-loop run, or every controller side by side.
This module only parses and dispatches: the run is tests/hil_sim/rig.py, the output summary.py.

run      drive a course once; progress bar on stderr, summary on stdout, report JSON and plot PNG;
         exit 0 when the course was completed, 1 when not, 2 on bad input (one line, no traceback).
compare  run every controller on one course at one speed; writes build/sim/compare.md and .json.

Where the vehicle computer runs (`--vehicle`, docs/hil.md):
  process  the real vehicle program (`python -m firmware`) in its own process, frames and virtual
           time through the sim bridge (firmware/hal/sim_shm.py), against the real MCU: the host
           build in lockstep, QEMU or a board (`--mcu PORT --plant-port PORT2`) paced;
  inproc   detector + controller commanded by the vehicle state machine inside the simulator
           (tests/hil_sim/direct.py's Computer), setpoints through firmware.hal.link to the real MCU;
  direct   everything in this process, with the Python MCU model: no MCU build needed (tuning, tests).
The default is `process` when the loop program exists, else `inproc`; the `ir` baseline has no
camera and always runs inproc (or direct).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from firmware.config import ConfigError, load_config
from firmware.hal.sim_shm import SimBridgeError
from tests.hil_sim.course import CourseError, load_course
from tests.hil_sim.direct import CONTROLLERS, course_config
from tests.hil_sim.faults import FaultSpecError, parse_faults
from tests.hil_sim.record import RecordingError
from tests.hil_sim.rig import UsageError, run_once
from tests.hil_sim.summary import Progress, compare_label, compare_row, compare_table, summary

DEFAULT_SPEED = 2.0
BUILD = Path("build/sim")


def _run_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m tests.hil_sim run",
                                description="Drive the simulated vehicle round a course once.")
    p.add_argument("--course", default=None, help="course JSON (default: tests/hil_sim/courses/default.json)")
    p.add_argument("--controller", default="ains", help="steering law: " + " | ".join(CONTROLLERS))
    p.add_argument("--speed", type=float, default=DEFAULT_SPEED, help="cruise speed, m/s (default 2.0)")
    p.add_argument("--link", choices=("uart", "can"), default="uart")
    p.add_argument("--mcu", default="host", help="host | qemu | PORT (a real board's serial port)")
    p.add_argument("--plant-port", default=None, metavar="PORT2",
                   help="with --mcu PORT: the board's plant port (USART2 of the hil build, docs/hil.md)")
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


def load_inputs(args):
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
        course, cfg = load_inputs(args)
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
                              record=args.record, camera_replay=args.camera_replay,
                              plant_port=args.plant_port)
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


def cmd_compare(argv: list[str]) -> int:
    args = _compare_parser().parse_args(argv)
    try:
        course, cfg = load_inputs(args)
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
        rows.append(compare_row(name, rep))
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
