"""The vehicle computer inside the simulator (`--vehicle inproc`): direct.Computer's detector,
controller and vehicle state machine, talking to a real MCU through firmware.hal.link."""
from __future__ import annotations

import dataclasses
from pathlib import Path

from firmware import protocol as P
from firmware.hal.link import open_link
from firmware.protocol import setpoint_units
from tests.hil_sim.direct import Computer
from tests.hil_sim.link_proxy import link_keys


class InprocComputer:
    """The vehicle computer inside the simulator, talking to the real MCU through firmware.hal.link:
    HELLO, the `[drive]` parameters, ARM, then setpoints from direct.Computer."""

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
        if self.phase != "run":
            world.armed_us = t
            while world.take_frame() is not None:
                pass                                      # frames before arming are not looked at
        if self.phase == "hello":
            if link.hello_count:
                for pid, value in P.params_from_drive(self.cfg.drive):
                    link.param_set(pid, value)
                self.phase, self.next_us = "params", t + 50_000
            elif t >= self.next_us:
                link.hello_request()
                self.next_us = t + 100_000
        elif self.phase == "params" and t >= self.next_us:
            link.arm()
            self.phase, self.next_us = "arming", t + 200_000
        elif self.phase == "arming":
            if mcu_state == P.STATE_ARMED:
                self.phase = "run"
            elif t >= self.next_us:
                link.arm()
                self.next_us = t + 200_000
        elif self.phase == "run":
            sp = self.computer.step(world)
            if sp is not None:
                link.send_setpoint(*setpoint_units(*sp))
        return link.counters.tx_bytes

    def stats(self) -> dict:
        return {**self.computer.stats(), "link_counters": self.link.counters.as_dict()}

    def close(self) -> None:
        self.link.close()
