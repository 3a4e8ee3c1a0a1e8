"""The HIL simulator's pacer: lockstep ticks and the loop's state through the shared-memory bridge."""
from __future__ import annotations

from typing import Callable

from firmware.hal.pacer import Pacer
from firmware.hal.sim_shm import SimBridge


class SimPacer(Pacer):
    """Tells the simulator (tests/hil_sim) each tick's end, the vehicle state and blocking waits.

    `tx_bytes` reads the link's byte counter: the simulator steps the MCU only once the bytes the
    loop wrote for a tick have reached it."""

    __slots__ = ("bridge", "tx_bytes", "wait_tick")
    name = "sim"

    def __init__(self, bridge: SimBridge, tx_bytes: Callable[[], int]) -> None:
        self.bridge = bridge
        self.tx_bytes = tx_bytes
        self.wait_tick = bridge.wait_tick

    def tick_done(self, seq: int) -> None:
        self.bridge.post_tick_done(seq, self.tx_bytes())

    def loop_state(self, state: int) -> None:
        self.bridge.set_loop_state(state)

    def blocked(self, flag: bool) -> None:
        self.bridge.set_blocked(flag, self.tx_bytes())

    def close(self) -> None:
        self.bridge.close()
