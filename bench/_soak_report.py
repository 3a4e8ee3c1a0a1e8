"""The soak's figures: process samples (/proc), the loop's own tick timing (its recordings), the
per-window table and the growth slopes. Not a bench module; bench/soak.py uses it."""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

PROCS = ("loop", "mcu", "sim")           # the vehicle program, the MCU host build, this simulator


def proc_sample(pid: int) -> tuple[int, int, float]:
    """(RSS kB, open file descriptors, CPU seconds user+system) of a live process."""
    with open(f"/proc/{pid}/status") as f:
        rss = next(int(line.split()[1]) for line in f if line.startswith("VmRSS:"))
    fds = len(os.listdir(f"/proc/{pid}/fd"))
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    cpu = (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    return rss, fds, cpu


def tick_timing(rec_dir: Path) -> np.ndarray:
    """Every recorded tick of the vehicle program: rows (t_ns, jitter_ns, tick_cpu_ns), by time.
    The loop records each armed period (its `[record]`), so these are the driving ticks."""
    from firmware.record import RecordError
    from firmware.record.read import Recording
    rows = []
    for path in sorted(rec_dir.glob("*.mcap")):
        try:
            rec = Recording.open(path)
        except RecordError:
            continue                       # an unfinished file (the loop was stopped in it)
        rows += [(s["t_ns"], s["jitter_ns"], s["tick_cpu_ns"]) for s in rec.snapshots]
    a = np.array(rows, dtype=np.int64).reshape(-1, 3)
    return a[np.argsort(a[:, 0])]


def slope_per_h(t_s: list[float], v: list[float]) -> float:
    """Least-squares slope of v against time, per hour (0 with fewer than two samples)."""
    if len(t_s) < 2 or max(t_s) - min(t_s) <= 0:
        return 0.0
    return float(np.polyfit(np.asarray(t_s) / 3600.0, np.asarray(v, float), 1)[0])


def windows(t0: float, t_end: float, window_s: float, samples: list[tuple], ticks: np.ndarray,
            faults: list, wrong: list[float]) -> list[dict]:
    """One row per window [t0 + k*window_s, ...): samples are (t, name, rss, fds, cpu)."""
    rows = []
    n = max(1, int(np.ceil((t_end - t0) / window_s - 0.1)))   # the wait for a last recovery joins the last
    for k in range(n):
        a, b = t0 + k * window_s, (t_end if k == n - 1 else t0 + (k + 1) * window_s)
        row: dict = {"window": k + 1, "from_min": round((a - t0) / 60, 2), "to_min": round((b - t0) / 60, 2)}
        sel = ticks[(ticks[:, 0] >= a * 1e9) & (ticks[:, 0] < b * 1e9)] if len(ticks) else ticks
        row["ticks"] = int(len(sel))
        row["jitter_p99_us"] = round(float(np.percentile(sel[:, 1], 99)) / 1e3, 1) if len(sel) else None
        row["tick_cpu_p50_us"] = round(float(np.percentile(sel[:, 2], 50)) / 1e3, 1) if len(sel) else None
        row["tick_cpu_p99_us"] = round(float(np.percentile(sel[:, 2], 99)) / 1e3, 1) if len(sel) else None
        for name in PROCS:
            mine = [s for s in samples if s[1] == name and a <= s[0] < b]
            if mine:
                row[f"{name}_rss_kb"] = mine[-1][2]
                row[f"{name}_fds"] = mine[-1][3]
        fw = [f for f in faults if a <= f.start_s < b]
        row["faults_injected"] = len(fw)
        row["faults_recovered"] = sum(f.recovered_s is not None for f in fw)
        zeros = [f.to_zero_s for f in fw if f.to_zero_s is not None]
        row["worst_to_zero_s"] = round(max(zeros), 3) if zeros else None
        row["wrong_setpoints"] = sum(a <= t < b for t in wrong)
        rows.append(row)
    return rows


COLUMNS = ("window", "from_min", "to_min", "jitter_p99_us", "tick_cpu_p50_us", "tick_cpu_p99_us",
           "loop_rss_kb", "loop_fds", "mcu_rss_kb", "mcu_fds", "sim_rss_kb", "sim_fds",
           "faults_injected", "faults_recovered", "worst_to_zero_s", "wrong_setpoints")


def table(rows: list[dict]) -> str:
    """The per-window table as Markdown (also what the command prints)."""
    head = "| " + " | ".join(COLUMNS) + " |"
    rule = "|" + "|".join("---:" for _ in COLUMNS) + "|"
    body = ["| " + " | ".join("" if r.get(c) is None else str(r[c]) for c in COLUMNS) + " |" for r in rows]
    return "\n".join([head, rule, *body])
