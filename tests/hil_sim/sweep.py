"""`python -m tests.hil_sim sweep`: a matrix of runs (courses x speeds x controllers x seeds) in
parallel processes, into one table (`build/sim/sweep.md` + `.json`) and a plot (`sweep.png`).

Each run is `run_once`, exactly as `run` drives it (lockstep, deterministic per seed), in a worker
process of its own; the rows are the compare table's (tests/hil_sim/summary.py) plus the matrix's keys
and the sliding time. Exit 0 when every run ran (completed or not: a sweep looks for the limits),
1 when a run failed (the MCU, the vehicle program or a pty), 2 on bad arguments (one line).
"""
from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import signal
import sys
from pathlib import Path

from tests.hil_sim.cli import BUILD, load_inputs
from tests.hil_sim.direct import CONTROLLERS
from tests.hil_sim.rig import UsageError
from tests.hil_sim.summary import compare_row

SWEEP_KEYS = ("slide_s", "sim_time_s", "wall_s")
PROG = "hil_sim sweep"


class _ParserExit(Exception):
    """argparse's own error: its message, for our one-line usage error."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):
        raise _ParserExit(message)


def _parser() -> argparse.ArgumentParser:
    p = _Parser(prog="python -m tests.hil_sim sweep",
                description="Run a matrix of courses, speeds, controllers and seeds in parallel; "
                            "write build/sim/sweep.md/.json/.png.")
    p.add_argument("--courses", default="default", help="course files or shipped names, comma-separated "
                                                         "(default: default)")
    p.add_argument("--speeds", default="1.0,1.5,2.0", help="cruise speeds, m/s, comma-separated")
    p.add_argument("--controllers", default="ains,donkey", help="steering laws: " + ",".join(CONTROLLERS))
    p.add_argument("--seeds", default="1", help="noise seeds: 1-3 or 1,4,7 (default 1)")
    p.add_argument("--jobs", type=int, default=None, help="parallel runs (default: the CPU count)")
    p.add_argument("--vehicle", choices=("auto", "process", "inproc", "direct"), default="auto",
                   help="where the vehicle computer runs, as for `run` (direct: fastest, no MCU build)")
    p.add_argument("--out", default=str(BUILD / "sweep"), help="output path without extension")
    p.add_argument("--config", default=None)
    p.add_argument("--overlay", default=None)
    p.add_argument("--quiet", action="store_true", help="no line per finished run")
    return p


def _split(text: str, what: str) -> list[str]:
    items = [t.strip() for t in text.split(",") if t.strip()]
    if not items:
        raise UsageError(f"--{what}: empty")
    return items


def parse_seeds(text: str) -> list[int]:
    """'1-3' -> [1, 2, 3]; '1,4,7' -> [1, 4, 7]; mixed '1-2,9' too."""
    seeds: list[int] = []
    for part in _split(text, "seeds"):
        lo, sep, hi = part.partition("-")
        try:
            a = int(lo)
            b = int(hi) if sep else a
        except ValueError:
            raise UsageError(f"--seeds: {part!r} is not a seed or a range like 1-3") from None
        if b < a:
            raise UsageError(f"--seeds: {part!r} runs backwards")
        seeds += range(a, b + 1)
    return list(dict.fromkeys(seeds))


def parse_speeds(text: str) -> list[float]:
    try:
        return [float(s) for s in _split(text, "speeds")]
    except ValueError:
        raise UsageError(f"--speeds: {text!r} is not a comma-separated list of m/s") from None


def _course_arg(name: str) -> str:
    """A shipped course by its bare name ('small') or a path."""
    return name if name.endswith(".json") or os.sep in name else name + ".json"


def plan(args) -> tuple[list[dict], dict]:
    """The matrix as job specs (checked here, so a bad value is one line before anything starts)."""
    controllers = _split(args.controllers, "controllers")
    for c in controllers:
        if c not in CONTROLLERS:
            raise UsageError(f"--controllers: unknown controller {c!r} (have {', '.join(CONTROLLERS)})")
    speeds, seeds = parse_speeds(args.speeds), parse_seeds(args.seeds)
    if args.jobs is not None and args.jobs < 1:
        raise UsageError(f"--jobs: {args.jobs} (need at least 1)")
    courses = {}
    for name in _split(args.courses, "courses"):
        ns = argparse.Namespace(course=_course_arg(name), config=args.config, overlay=args.overlay)
        course, cfg = load_inputs(ns)
        for v in speeds:
            if not 0.05 <= v <= cfg.drive.max_speed_m_s:
                raise UsageError(f"--speeds: {v:g} m/s is outside 0.05..{cfg.drive.max_speed_m_s:g} "
                                 f"([drive] max_speed_m_s)")
        courses[name] = course.name
    jobs = [{"course": name, "controller": c, "speed": v, "seed": s, "vehicle": args.vehicle,
             "config": args.config, "overlay": args.overlay}
            for name in courses for c in controllers for v in speeds for s in seeds]
    return jobs, courses


def _worker_init() -> None:
    """A worker ends its run's processes on SIGTERM (the pool's terminate), as `run` does."""
    from tests.hil_sim.__main__ import _on_sigterm
    signal.signal(signal.SIGTERM, _on_sigterm)
    signal.signal(signal.SIGINT, signal.SIG_IGN)      # Ctrl-C: the parent stops the pool


def run_job(job: dict) -> dict:
    """One run of the matrix (in a worker process): its row, or the row of its failure."""
    from tests.hil_sim.faults import parse_faults
    from tests.hil_sim.rig import run_once
    key = {k: job[k] for k in ("course", "controller", "speed", "seed")}
    ns = argparse.Namespace(course=_course_arg(job["course"]), config=job["config"], overlay=job["overlay"])
    vehicle = job["vehicle"]
    if job["controller"] == "ir" and vehicle == "process":
        vehicle = "inproc"               # the IR baseline has no camera (as compare does)
    try:
        course, cfg = load_inputs(ns)
        rep, _ = run_once(course, cfg, job["controller"], job["speed"], parse_faults(""),
                          vehicle=vehicle, seed=job["seed"])
    except Exception as exc:             # the row says what failed; the sweep goes on
        return {**key, "error": f"{type(exc).__name__}: {exc}".splitlines()[0]}
    return {**key, **compare_row(job["controller"], rep), **{k: rep.get(k) for k in SWEEP_KEYS}}


def sweep_table(rows: list[dict]) -> str:
    """One line per run, sorted by course, controller, speed and seed."""
    head = ["course", "controller", "speed (m/s)", "seed", "completed", "time (s)", "floor (s)",
            "time / floor", "RMS CTE (mm)", "max CTE (mm)", "line-lost", "slide (s)", "vehicle"]
    out = ["# Sweep", "", "Time / floor = time over the course's physical floor; CTE = cross-track "
           "error; slide = time above the tyres' grip (docs/hil.md).", "",
           "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    f = lambda v, spec: "n/a" if v is None else format(v, spec)      # noqa: E731
    for r in rows:
        if "error" in r:
            out.append(f"| {r['course']} | {r['controller']} | {r['speed']:g} | {r['seed']} | "
                       f"failed: {r['error']} |" + " |" * (len(head) - 5))
            continue
        done = "yes" if r["completed"] else f"no ({r['end_reason']})"
        out.append(f"| {r['course']} | {r['controller']} | {r['speed']:g} | {r['seed']} | {done} | "
                   f"{r['time_s']:.2f} | {f(r['floor_s'], '.2f')} | {f(r['time_over_floor'], '.3f')} | "
                   f"{r['rms_cte_m'] * 1000:.1f} | {r['max_cte_m'] * 1000:.1f} | {r['line_lost_events']} | "
                   f"{r['slide_s']:.2f} | {r['mode']} |")
    return "\n".join(out) + "\n"


def run_matrix(jobs: list[dict], n_jobs: int, quiet: bool) -> list[dict]:
    """Every job in a pool of n_jobs worker processes (spawned: no inherited threads or fds)."""
    rows = []
    ctx = multiprocessing.get_context("spawn")
    pool = ctx.Pool(n_jobs, initializer=_worker_init, maxtasksperchild=None)
    try:
        for i, row in enumerate(pool.imap_unordered(run_job, jobs), 1):
            rows.append(row)
            if not quiet:
                state = row.get("error") or ("completed" if row["completed"] else row["end_reason"])
                print(f"{i}/{len(jobs)} {row['course']} {row['controller']} {row['speed']:g} m/s "
                      f"seed {row['seed']}: {state}", file=sys.stderr, flush=True)
        pool.close()
    except BaseException:
        pool.terminate()                 # SIGTERM to the workers: each ends its run's processes
        raise
    finally:
        pool.join()
    order = {k: i for i, k in enumerate((j["course"], j["controller"], j["speed"], j["seed"]) for j in jobs)}
    return sorted(rows, key=lambda r: order[(r["course"], r["controller"], r["speed"], r["seed"])])


def main(argv: list[str], command: str = "sweep") -> int:
    try:
        args = _parser().parse_args(argv)
        jobs, courses = plan(args)
    except (_ParserExit, UsageError) as exc:
        print(f"{PROG}: {exc}", file=sys.stderr)
        return 2
    n = max(1, min(len(jobs), args.jobs or os.cpu_count() or 1))
    try:
        rows = run_matrix(jobs, n, args.quiet)
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted", file=sys.stderr)
        return 130
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    table = sweep_table(rows)
    out.with_suffix(".md").write_text(table)
    out.with_suffix(".json").write_text(json.dumps({"courses": courses, "jobs": n, "rows": rows},
                                                   indent=2) + "\n")
    from tests.hil_sim.plot import write_sweep_plot
    write_sweep_plot(out.with_suffix(".png"), rows)
    print(table)
    print(f"wrote {out.with_suffix('.md')}, {out.with_suffix('.json')} and {out.with_suffix('.png')}")
    return 1 if any("error" in r for r in rows) else 0
