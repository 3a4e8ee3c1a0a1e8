"""`python -m bench soak [--minutes 30]`: the full HIL in realtime, lap after lap, with a fault every
~30 s in rotation (docs/reliability.md "Soak").

The vehicle program (`python -m firmware`, its own process, recorder on), the MCU host build, a
pymavlink ground station on loopback UDP, and the simulator's world (the default course) drive for
`--minutes` after the first arming. Faults in rotation, each after the previous one's recovery:
link cut 1 s, corruption burst (1e-2 per byte, 2 s), camera freeze 0.5 s, ground-station loss
(3 s, then a new connection and FOLLOW), MCU restart (SIGKILL, 1 s dead, a new process). Per
window (`--window-minutes`, 5): loop jitter p99 and tick CPU (from the vehicle program's own
recordings), RSS and open fds of each process, faults injected and recovered, the worst time from a
fault to zero output, wrong setpoints. Writes build/soak.json, build/soak.md and the `soak_*` keys
of build/bench.json.

It takes as long as it says, so plain `python -m bench` (`make bench`) does not run it: only
`python -m bench soak` does (bench/__main__.py).
"""
from __future__ import annotations

import argparse
import json
import shutil
import signal
import sys
import tempfile
import time
from pathlib import Path

from bench._soak_faults import KINDS
from bench._soak_report import PROCS, slope_per_h, table, tick_timing, windows

WARMUP_S = 60.0        # growth slopes leave out the first minute (caches, allocator pools filling)


def figures(res: dict, window_s: float) -> tuple[dict, list[dict]]:
    """The `soak_*` keys and the per-window rows from a run's raw results."""
    from firmware.protocol import SETPOINT
    import numpy as np
    t0, t_end, recs = res["t0"], res["t_end"], res["records"]
    forged_sp = [t for t, kind in res["forged"] if kind == SETPOINT]
    wrong = sorted(forged_sp + res["wrong_outputs"])
    ticks = tick_timing(res["rec_dir"])
    rows = windows(t0, t_end, window_s, res["samples"], ticks, recs, wrong)
    f: dict = {"soak_minutes": round((t_end - t0) / 60.0, 2),
               "soak_faults_injected": len(recs),
               "soak_faults_recovered": sum(r.recovered_s is not None for r in recs),
               "soak_wrong_setpoints": len(wrong),
               "soak_forged_frames_accepted": len(res["forged"]),
               "soak_wrong_outputs": len(res["wrong_outputs"]),
               "soak_frames_checked": res["frames_checked"],
               "soak_link_bytes_corrupted": res["link_bytes_corrupted"],
               "soak_mcu_restarts": res["mcu_restarts"],
               "soak_gcs_connections": res["gcs_connections"],
               "soak_laps_completed": sum(lap["end"] == "completed" for lap in res["laps"]),
               "soak_laps_off_course": sum(lap["end"] == "off_course" for lap in res["laps"]),
               "soak_laps_stuck": sum(lap["end"] == "stuck" for lap in res["laps"]),
               "soak_ticks_recorded": int(len(ticks)), "soak_sim_lag_max_ms": res["sim_lag_max_ms"]}
    for kind in KINDS:
        mine = [r for r in recs if r.kind == kind]
        f[f"soak_faults_{kind}"] = len(mine)
        z = [r.to_zero_s for r in mine if r.to_zero_s is not None]
        f[f"soak_to_zero_s_max_{kind}"] = round(max(z), 3) if z else None
        rc = [r.recovery_s for r in mine if r.recovery_s is not None]
        f[f"soak_recovery_s_max_{kind}"] = round(max(rc), 3) if rc else None
    stops = [r.to_zero_s for r in recs if r.to_zero_s is not None and r.kind != "mcu_restart"]
    f["soak_worst_to_zero_s"] = round(max(stops), 3) if stops else None
    if len(ticks):
        f["soak_jitter_p99_us"] = round(float(np.percentile(ticks[:, 1], 99)) / 1e3, 1)
        f["soak_tick_cpu_p50_us"] = round(float(np.percentile(ticks[:, 2], 50)) / 1e3, 1)
    win = [r["jitter_p99_us"] for r in rows if r["jitter_p99_us"] is not None]
    if win:
        f["soak_jitter_p99_us_window_min"], f["soak_jitter_p99_us_window_max"] = min(win), max(win)
    for name in PROCS:
        s = [x for x in res["samples"] if x[1] == name]
        settled = [x for x in s if x[0] >= t0 + WARMUP_S]
        s = settled if len(settled) >= 2 else s     # the slope of a steady state, not the start-up
        suffix = "" if name == "loop" else f"_{name}"
        f[f"soak_rss_growth_kb_per_h{suffix}"] = round(slope_per_h([x[0] for x in s], [x[2] for x in s]), 1)
        f[f"soak_fd_growth_per_h{suffix}"] = round(slope_per_h([x[0] for x in s], [x[3] for x in s]), 2)
        if len(s) >= 2 and s[-1][0] > s[0][0]:
            f[f"soak_cpu_percent{suffix}"] = round(100.0 * (s[-1][4] - s[0][4]) / (s[-1][0] - s[0][0]), 1)
    f["soak_windows"] = rows
    return f, rows


def _merge(path: Path, figs: dict) -> None:
    data = json.loads(path.read_text()) if path.exists() else {}
    data.update(figs)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=2, sort_keys=True) + "\n")


def markdown(figs: dict, rows: list[dict], res: dict, argv_text: str) -> str:
    keys = "\n".join(f"| `{k}` | {v} |" for k, v in sorted(figs.items()) if k != "soak_windows")
    faults = []
    for i, rec in enumerate(res["records"]):
        d = rec.as_dict()
        faults.append(f"| {i + 1} | {d['kind']} | {rec.start_s - res['t0']:.1f} | {d['to_zero_s']} | "
                      f"{d['recovery_s']} | {'yes' if d['recovered'] else 'NO'} |")
    return (f"# Soak ({time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())})\n\n`python -m bench soak "
            f"{argv_text}`\n\n## Per window\n\n{table(rows)}\n\n## Figures\n\n| key | value |\n|---|---|\n"
            f"{keys}\n\n## Faults\n\n| # | kind | at s | to zero s | recovery s | recovered |\n"
            f"|---:|---|---:|---:|---:|---|\n" + "\n".join(faults) + "\n")


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m bench soak", description=__doc__.splitlines()[0])
    p.add_argument("--minutes", type=float, default=30.0, help="driving time after the first arming (default 30)")
    p.add_argument("--fault-period", type=float, default=30.0, help="seconds from one fault to the next (default 30)")
    p.add_argument("--window-minutes", type=float, default=5.0, help="report window (default 5)")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--out", default="build", help="directory for soak.json and soak.md (default build)")
    p.add_argument("--bench-json", default="build/bench.json", help="where the soak_* keys go")
    return p


def _on_sigterm(signum, frame) -> None:
    signal.signal(signal.SIGTERM, signal.SIG_IGN)     # a second one must not cut the clean-up short
    raise SystemExit(128 + signum)                     # every `finally`: processes, /dev/shm, ptys


def main(argv: list[str]) -> int:
    from bench._soak_rig import Soak
    args = _parser().parse_args(argv)
    signal.signal(signal.SIGTERM, _on_sigterm)
    for name, v, lo in (("--minutes", args.minutes, 0.1), ("--fault-period", args.fault_period, 5.0),
                        ("--window-minutes", args.window_minutes, 0.1)):
        if not v >= lo:
            print(f"bench soak: {name} {v:g}: must be at least {lo:g}", file=sys.stderr)
            return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="ains-soak-") as tmp:
        try:
            res = Soak(Path(tmp), args.minutes, args.fault_period, seed=args.seed).run()
            figs, rows = figures(res, args.window_minutes * 60.0)
        finally:                           # the vehicle program's log, for what went wrong
            if (Path(tmp) / "vehicle.log").exists():
                shutil.copy(Path(tmp) / "vehicle.log", out / "soak_vehicle.log")
    detail = {**figs, "faults": [r.as_dict() for r in res["records"]], "laps": res["laps"],
              "loop_log_tail": res["loop_log"]}
    (out / "soak.json").write_text(json.dumps(detail, indent=2, sort_keys=True) + "\n")
    (out / "soak.md").write_text(markdown(figs, rows, res, " ".join(argv)))
    _merge(Path(args.bench_json), figs)
    print(table(rows))
    for k in sorted(figs):
        if k != "soak_windows":
            print(f"{k:<40} {figs[k]}")
    print(f"wrote {out / 'soak.json'}, {out / 'soak.md'}, {args.bench_json}")
    ok = figs["soak_faults_recovered"] == figs["soak_faults_injected"] and figs["soak_wrong_setpoints"] == 0
    return 0 if ok else 1
