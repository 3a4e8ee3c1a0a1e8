"""The vehicle computer inside the simulator (`--vehicle inproc`): direct.Computer's detector,
controller and vehicle state machine, talking to a real MCU through firmware.hal.link."""
from __future__ import annotations

import dataclasses
from pathlib import Path

from firmware import protocol as P
from firmware import vehicle_state as VS
from firmware.hal.link import open_link
from firmware.protocol import setpoint_units
from tests.hil_sim.direct import Computer
from tests.hil_sim.link_proxy import link_keys


class InprocComputer:
    """The vehicle computer inside the simulator, talking to the real MCU through firmware.hal.link:
    HELLO and the `[drive]` parameters, then direct.Computer: its vehicle state machine sees the
    MCU's state and decides ARM, DISARM and CLEAR_FAULTS, sent here; its setpoints go out."""

    def __init__(self, cfg, controller: str, port: Path, world, link: str = "uart") -> None:
        self.computer = Computer(cfg, controller)
        self.cfg = cfg
        self.world = world
        link_cfg = dataclasses.replace(cfg.link, **link_keys(link, port))
        self.link = open_link(link_cfg, clock_ns=lambda: world.t_us * 1000)
        self.phase = "hello"
        self.next_us = 0
        self.blocked = False          # never inside a blocking exchange (the rig's question)

    def step(self, world, mcu_state: int) -> int:
        """Act at this millisecond; returns the link's tx byte total."""
        link, t = self.link, world.t_us
        link.poll()
        if mcu_state != P.STATE_ARMED and world.recorder.moving_since is None:
            world.armed_us = t                            # the world's start timer counts from arming
        if self.phase == "hello":
            while world.take_frame() is not None:
                pass                                      # frames before the boot are not looked at
            if link.hello_count:                          # booted: the [drive] parameters, then run
                for pid, value in P.params_from_drive(self.cfg.drive):
                    link.param_set(pid, value)
                self.phase = "run"
            elif t >= self.next_us:
                link.hello_request()
                self.next_us = t + 100_000
            return link.counters.tx_bytes
        sp = self.computer.step(world, mcu_state, link.telemetry.faults)
        act = self.computer.take_acts()                   # what the state machine decided, as
        if act & VS.ACT_DISARM:                           # mcu_session.act sends it
            link.disarm()
        if act & VS.ACT_CLEAR:
            link.clear_faults()
        if act & VS.ACT_ARM:
            link.arm()
        if sp is not None:
            link.send_setpoint(*setpoint_units(*sp))
        return link.counters.tx_bytes

    def stats(self) -> dict:
        return {**self.computer.stats(), "link_counters": self.link.counters.as_dict()}

    def close(self) -> None:
        self.link.close()
