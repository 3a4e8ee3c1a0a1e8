"""The fixed-rate task table (after ArduPilot's AP_Scheduler) and its timing histograms.

One control task runs every tick; the other tasks of the table run after it when their own period
has elapsed. Every task has a rate (Hz) and a time budget (µs); runs that exceed the budget are
counted per task. Deadlines are absolute on the loop clock (`next += period`), so the rate never
drifts; a tick that is late by more than a period skips the missed slots (counted in `missed`), it
never queues them.

Pacing:
  timer   sleep until the next deadline (default: a fixed rate whatever the camera does)
  camera  run a tick when the camera has a new frame, or after `idle_timeout_ns` without one
  sim     run a tick per simulator tick (lockstep; the clock is virtual)
"""
from __future__ import annotations

import time
from array import array
from typing import Callable

_now = time.monotonic_ns
_cpu = time.thread_time_ns


class Histogram:
    """Fixed bins of `bin_us` from 0 to n_bins × bin_us; larger values land in the last bin."""

    __slots__ = ("bin_ns", "n_bins", "bins", "count", "max_ns", "over")

    def __init__(self, bin_us: int = 2, n_bins: int = 10000) -> None:
        self.bin_ns = bin_us * 1000
        self.n_bins = n_bins
        self.bins = array("q", bytes(8 * n_bins))
        self.count = 0
        self.max_ns = 0
        self.over = 0

    def add(self, ns: int) -> None:
        if ns < 0:
            ns = 0
        i = ns // self.bin_ns
        if i >= self.n_bins:
            i = self.n_bins - 1
            self.over += 1
        self.bins[i] += 1
        self.count += 1
        if ns > self.max_ns:
            self.max_ns = ns

    def percentile_ns(self, q: float) -> int:
        """The upper edge of the bin holding the q-th percentile (0 when empty).

        Walks the bins only up to the largest value seen (a few hundred bins in normal running),
        in plain Python: no temporaries that outlive the call (numpy's cumsum kept ~1.5 kB of
        caches, which the allocation check would have to excuse)."""
        count = self.count
        if not count:
            return 0
        want = q / 100.0 * count
        top = self.max_ns // self.bin_ns
        if top >= self.n_bins:
            top = self.n_bins - 1
        bins = self.bins
        seen = 0
        i = 0
        while i <= top:
            seen += bins[i]
            if seen >= want and seen:
                break
            i += 1
        if i >= self.n_bins - 1:
            return self.max_ns
        edge = (i + 1) * self.bin_ns
        return edge if edge < self.max_ns else self.max_ns

    def reset(self) -> None:
        for i in range(self.n_bins):
            self.bins[i] = 0
        self.count = 0
        self.max_ns = 0
        self.over = 0


class Task:
    """One row of the task table."""

    __slots__ = ("name", "fn", "rate_hz", "budget_ns", "period_ns", "next_ns", "runs", "overruns",
                 "max_ns", "last_ns", "last_cpu_ns")

    def __init__(self, name: str, fn: Callable[[int], None], rate_hz: float, budget_us: int) -> None:
        self.name = name
        self.fn = fn
        self.rate_hz = rate_hz
        self.budget_ns = budget_us * 1000
        self.period_ns = int(round(1e9 / rate_hz))
        self.next_ns = 0
        self.runs = 0
        self.overruns = 0
        self.max_ns = 0
        self.last_ns = 0            # wall time of the last run
        self.last_cpu_ns = 0        # CPU time of the last run (measured for the control task only)


class Scheduler:
    """Runs the control task every tick and the table's other tasks when due."""

    __slots__ = ("clock", "control", "tasks", "pacing", "period_ns", "wait_frame", "wait_tick",
                 "on_tick_end", "idle_timeout_ns", "jitter", "tick_cpu", "tick_wall", "ticks",
                 "missed", "stop", "tick_seq", "started_ns", "last_start_ns", "last_jitter_ns")

    def __init__(self, clock, control: Task, tasks: list[Task], pacing: str = "timer",
                 wait_frame: Callable[[int], bool] | None = None,
                 wait_tick: Callable[[float], int] | None = None,
                 on_tick_end: Callable[[int], None] | None = None,
                 idle_timeout_ns: int = 50_000_000) -> None:
        if pacing not in ("timer", "camera", "sim"):
            raise ValueError(f"pacing: unknown {pacing!r}")
        self.clock = clock
        self.control = control
        self.tasks = tuple(tasks)
        self.pacing = pacing
        self.period_ns = control.period_ns
        self.wait_frame = wait_frame
        self.wait_tick = wait_tick
        self.on_tick_end = on_tick_end
        self.idle_timeout_ns = idle_timeout_ns
        self.jitter = Histogram(2, 10000)       # tick start vs deadline (timer) / period (camera)
        self.tick_cpu = Histogram(2, 10000)     # CPU time of the control task
        self.tick_wall = Histogram(2, 10000)    # wall time of the control task
        self.ticks = 0
        self.missed = 0
        self.stop = False
        self.tick_seq = 0
        self.started_ns = 0
        self.last_start_ns = 0
        self.last_jitter_ns = 0                 # this tick's entry in `jitter`

    def reset_stats(self) -> None:
        self.jitter.reset()
        self.tick_cpu.reset()
        self.tick_wall.reset()
        self.missed = 0
        for t in (self.control,) + self.tasks:
            t.overruns = 0
            t.max_ns = 0

    def run(self, max_ticks: int = 0) -> int:
        """Tick until `stop` is set or max_ticks (0 = no limit) ticks ran; returns ticks run."""
        clock = self.clock
        period = self.period_ns
        pacing = self.pacing
        now = clock.now_ns()
        self.started_ns = now
        deadline = now + period
        for t in self.tasks:
            t.next_ns = deadline                # every task's first run is on the first tick
        ran = 0
        while not self.stop:
            if pacing == "timer":
                clock.sleep_until(deadline)
                start = clock.now_ns()
                self.last_jitter_ns = start - deadline
                self.jitter.add(start - deadline)
            elif pacing == "camera":
                self.wait_frame(self.idle_timeout_ns)
                start = clock.now_ns()
                if self.last_start_ns:
                    d = start - self.last_start_ns - period
                    self.last_jitter_ns = d if d >= 0 else -d
                    self.jitter.add(self.last_jitter_ns)
            else:
                seq = self.wait_tick(1.0)
                if seq == 0:
                    continue                    # the simulator is alive but slow: keep waiting
                self.tick_seq = seq
                start = clock.now_ns()
            self.last_start_ns = start
            self._run_tick(start)
            ran += 1
            self.ticks += 1
            if pacing == "timer":
                deadline += period
                end = clock.now_ns()
                if end >= deadline:             # late by a whole period: skip, never queue
                    skipped = (end - deadline) // period + 1
                    self.missed += skipped
                    deadline += skipped * period
            if max_ticks and ran >= max_ticks:
                break
        return ran

    def _run_tick(self, now: int) -> None:
        c = self.control
        w0 = _now()
        c0 = _cpu()
        c.fn(now)
        dc = _cpu() - c0
        dw = _now() - w0
        c.runs += 1
        c.last_ns = dw
        c.last_cpu_ns = dc
        self.tick_cpu.add(dc)
        self.tick_wall.add(dw)
        if dw > c.budget_ns:
            c.overruns += 1
        if dw > c.max_ns:
            c.max_ns = dw
        for t in self.tasks:
            if now >= t.next_ns:
                t.next_ns += t.period_ns
                if t.next_ns <= now:
                    t.next_ns = now + t.period_ns
                w0 = _now()
                t.fn(now)
                dw = _now() - w0
                t.runs += 1
                if dw > t.budget_ns:
                    t.overruns += 1
                if dw > t.max_ns:
                    t.max_ns = dw
        if self.on_tick_end is not None:
            self.on_tick_end(self.tick_seq)
