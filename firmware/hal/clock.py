"""Clocks for the loop: `monotonic` (the vehicle) and `sim` (virtual time from the HIL simulator).

A clock gives `now_ns()` and `sleep_until(deadline_ns)`. The loop never reads wall-clock time, so the
same code runs paced by the kernel's monotonic clock or by the simulator's virtual time.
"""
from __future__ import annotations

import time
from typing import TYPE_CHECKING

if TYPE_CHECKING:                   # the simulator's bridge is imported only where it is used
    from firmware.hal.sim_shm import SimBridge


class Clock:
    """Base: a monotonic nanosecond time source the scheduler can sleep on."""

    __slots__ = ()
    name = "base"
    virtual = False             # True: time only moves when the simulator says so (lockstep)

    def now_ns(self) -> int:
        raise NotImplementedError

    def sleep_until(self, deadline_ns: int) -> None:
        raise NotImplementedError


class MonotonicClock(Clock):
    """`time.monotonic_ns()`; sleeps in the kernel, then spins the last `spin_us` for a sharp wake-up.

    A plain sleep on a stock kernel wakes 50–200 µs late (timer slack, scheduling); spinning the last
    stretch trades a little CPU (spin_us × rate, 2 % at 100 Hz × 200 µs) for jitter well under that.
    """

    __slots__ = ("spin_ns",)
    name = "monotonic"

    def __init__(self, spin_us: int = 200) -> None:
        self.spin_ns = int(spin_us) * 1000

    def now_ns(self) -> int:
        return time.monotonic_ns()

    def sleep_until(self, deadline_ns: int) -> None:
        remaining = deadline_ns - time.monotonic_ns()
        if remaining > self.spin_ns:
            time.sleep((remaining - self.spin_ns) * 1e-9)
        while time.monotonic_ns() < deadline_ns:
            pass


class SimClock(Clock):
    """The simulator's virtual time, read from the sim bridge. Pacing is by the simulator's ticks, so
    `sleep_until` returns at once."""

    __slots__ = ("bridge",)
    name = "sim"
    virtual = True

    def __init__(self, bridge: "SimBridge") -> None:
        self.bridge = bridge

    def now_ns(self) -> int:
        return self.bridge.virtual_ns()

    def sleep_until(self, deadline_ns: int) -> None:
        return None


def open_clock(name: str, bridge: "SimBridge | None" = None, spin_us: int = 200) -> Clock:
    """The clock named by `[loop] clock`; `sim` needs the bridge the sim camera attached to."""
    if name == "monotonic":
        return MonotonicClock(spin_us)
    if name == "sim":
        if bridge is None:
            raise ValueError("[loop] clock = \"sim\" needs [camera] backend = \"sim\"")
        return SimClock(bridge)
    raise ValueError(f"[loop] clock: unknown clock {name!r} (have monotonic, sim)")
