"""Pacer: how the loop tells a simulator where it is; on the vehicle a no-op.

The loop calls these at fixed points and never asks which pacer it has, so the same code runs on
the vehicle and in lockstep with the HIL simulator (firmware/hal/sim_pacer.py, chosen by
`[loop] clock = "sim"`, imported only then).

    wait_tick(timeout_s) -> seq   sim pacing: block until the simulator grants the next tick (0: none yet)
    tick_done(seq)                this tick's setpoint is written
    loop_state(state)             the vehicle state machine entered `state`
    blocked(flag)                 the loop is in (or left) a blocking wait: the boot's exchanges, shutdown
    close()                       safe twice
"""
from __future__ import annotations


class PacerError(Exception):
    """The simulator pacing the loop went away; the run ends (exit 1), the motors stop."""


class Pacer:
    """The vehicle's pacer: nothing to tell anyone."""

    __slots__ = ()
    name = "none"
    wait_tick = None            # no sim pacing without a simulator

    def tick_done(self, seq: int) -> None:
        pass

    def loop_state(self, state: int) -> None:
        pass

    def blocked(self, flag: bool) -> None:
        pass

    def close(self) -> None:
        pass
