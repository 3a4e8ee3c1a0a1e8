"""The task table: rates, absolute deadlines, skipped (never queued) slots, budgets, histograms,
the event ring; and the real monotonic clock's sleep_until."""
from __future__ import annotations

import time

from firmware.hal.clock import MonotonicClock
from firmware.events import EventRing
from firmware.scheduler import Histogram, Scheduler, Task

MS = 1_000_000


class StepClock:
    """Virtual time that jumps to each deadline (a test clock: the scheduler's logic, not timing)."""
    virtual = True

    def __init__(self) -> None:
        self.t = 1_000 * MS

    def now_ns(self) -> int:
        return self.t

    def sleep_until(self, deadline: int) -> None:
        if deadline > self.t:
            self.t = deadline


def test_tasks_run_at_their_rates_on_absolute_deadlines():
    clock = StepClock()
    runs = {"control": [], "link": [], "status": []}
    control = Task("control", lambda now: runs["control"].append(now), 100.0, 5000)
    link = Task("link", lambda now: runs["link"].append(now), 50.0, 1000)
    status = Task("status", lambda now: runs["status"].append(now), 1.0, 1000)
    s = Scheduler(clock, control, [link, status], "timer")
    assert s.run(max_ticks=1000) == 1000
    c = runs["control"]
    assert len(c) == 1000
    assert all(b - a == 10 * MS for a, b in zip(c, c[1:]))          # no drift, no gaps
    assert len(runs["link"]) == 500
    assert len(runs["status"]) == 10
    assert s.missed == 0 and control.runs == 1000


def test_a_late_tick_skips_the_missed_slots_instead_of_queueing_them():
    clock = StepClock()
    starts = []

    def control(now: int) -> None:
        starts.append(now)
        if len(starts) == 5:
            clock.t += 35 * MS                      # this tick took 3.5 periods

    s = Scheduler(clock, Task("control", control, 100.0, 5000), [], "timer")
    s.run(max_ticks=10)
    assert s.missed == 3
    gaps = [b - a for a, b in zip(starts, starts[1:])]
    assert gaps[4] == 40 * MS                       # the next tick is on the grid, not a burst
    assert all(g == 10 * MS for i, g in enumerate(gaps) if i != 4)
    assert all((t - starts[0]) % (10 * MS) == 0 for t in starts)


def test_budget_overruns_are_counted_per_task():
    clock = StepClock()
    n = [0]

    def slow(now: int) -> None:
        n[0] += 1
        if n[0] % 2:
            time.sleep(0.003)                       # 3 ms against a 1 ms budget

    control = Task("control", lambda now: None, 100.0, 5000)
    link = Task("link", slow, 100.0, 1000)
    s = Scheduler(clock, control, [link], "timer")
    s.run(max_ticks=20)
    assert link.overruns >= 10 and link.max_ns >= 3 * MS
    assert control.overruns == 0


def test_stop_flag_ends_the_run():
    clock = StepClock()
    s = None

    def control(now: int) -> None:
        if s.ticks == 41:
            s.stop = True

    s = Scheduler(clock, Task("control", control, 100.0, 5000), [], "timer")
    assert s.run() == 42


def test_histogram_percentiles_and_overflow():
    h = Histogram(bin_us=2, n_bins=1000)
    for us in range(1, 101):
        h.add(us * 1000)
    assert h.count == 100
    assert 48_000 <= h.percentile_ns(50) <= 52_000
    assert 98_000 <= h.percentile_ns(99) <= 100_000
    assert h.max_ns == 100_000
    h.add(10**9)
    assert h.over == 1 and h.max_ns == 10**9 and h.percentile_ns(100) == 10**9
    h.reset()
    assert h.count == 0 and h.percentile_ns(99) == 0


def test_event_ring_keeps_order_and_counts_overwrites():
    r = EventRing(4)
    for i in range(6):
        r.push(i, i * 10, i * 100)
    assert r.dropped == 2 and r.pending() == 4
    assert [r.pop() for _ in range(4)] == [(i, i * 10, 0.0, "", i * 100) for i in range(2, 6)]
    assert r.pending() == 0
    r.push(7, 1, 5, value=2.5, text="why")          # the values captured at the event
    assert r.pop() == (7, 1, 2.5, "why", 5)


def test_monotonic_clock_never_wakes_early():
    clock = MonotonicClock(spin_us=200)
    for delay_us in (50, 500, 3000):
        deadline = clock.now_ns() + delay_us * 1000
        clock.sleep_until(deadline)
        assert time.monotonic_ns() >= deadline
