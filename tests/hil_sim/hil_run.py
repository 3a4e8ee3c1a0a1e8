"""The parts of one HIL run on a real MCU (host build, QEMU, a board) and what every tier reports.

`HilRun` holds the world, the MCU runner, the link proxy and the vehicle computer, follows the MCU's
state and faults as its PLANT_OUT records arrive (`take`), and builds the report fields the tiers
share (`report`); each tier's driving loop (tests/hil_sim/rig.py for the host build,
tests/hil_sim/qemu_rig.py for QEMU and boards) adds its own.
"""
from __future__ import annotations

import contextlib
import tempfile
from pathlib import Path
from typing import Iterator

from firmware.protocol import STATE_STOPPING


@contextlib.contextmanager
def run_dir(workdir: Path | None, prefix: str) -> Iterator[Path]:
    """`workdir`, or a temporary directory removed afterwards."""
    if workdir is not None:
        yield Path(workdir)
        return
    with tempfile.TemporaryDirectory(prefix=prefix) as tmp:
        yield Path(tmp)


class HilRun:
    """One run's parts and the MCU's state as seen through its PLANT_OUT records."""

    def __init__(self, world, mcu, mode: str, controller: str, link: str, mcu_name: str) -> None:
        self.world, self.mcu = world, mcu
        self.mode, self.controller, self.link, self.mcu_name = mode, controller, link, mcu_name
        self.proxy = None
        self.computer = None
        self.state = 0                 # the MCU's state, faults (latched now) and every bit seen
        self.faults = 0
        self.faults_seen = 0
        self.stop_us: int | None = None    # when the MCU first went STOPPING (its watchdog, a DISARM)

    def take(self, out, t_us: int) -> None:
        """A PLANT_OUT record at world time t_us."""
        if out.state != self.state and out.state == STATE_STOPPING and self.stop_us is None:
            self.stop_us = t_us
        self.state, self.faults = out.state, out.faults
        self.faults_seen |= out.faults

    def report(self, reason: str, extra: dict) -> dict:
        """The world's report with the fields every HIL tier has, then `extra`."""
        world, proxy = self.world, self.proxy
        world.recorder.end_reason = reason
        first = world.first_fault_s
        fields = {"mode": self.mode, "controller": self.controller,
                  "speed_m_s": world.cfg.loop.speed_m_s, "mcu": self.mcu_name, "link": self.link,
                  "mcu_faults": int(self.faults), "mcu_faults_seen": int(self.faults_seen),
                  "mcu_state": int(self.state), "link_bytes_to_mcu": proxy.to_mcu,
                  "mcu_stopping_after_fault_s": (round(self.stop_us * 1e-6 - first, 4)
                                                 if self.stop_us is not None and first is not None
                                                 else None),
                  "link_bytes_dropped": proxy.dropped, "link_bytes_corrupted": proxy.corrupted,
                  **extra, **self.computer.stats()}
        return world.report(fields)

    def close(self) -> None:
        """The computer, the proxy, then the MCU (each only if it was made)."""
        try:
            if self.computer is not None:
                self.computer.close()
        finally:
            try:
                if self.proxy is not None:
                    self.proxy.close()
            finally:
                self.mcu.stop()
