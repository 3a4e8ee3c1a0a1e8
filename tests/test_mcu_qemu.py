"""Smoke test of the STM32F405 startup code, linker script, SysTick and USART1 in an emulator: the
core built for QEMU's netduinoplus2 (mcu `make netduinoplus2`, same board file with -DBOARD_QEMU)
boots, says HELLO with its build id, streams TELEMETRY and handles commands received by interrupt.
(The full QEMU tier with its plant port on USART2 is a later issue.)"""
from __future__ import annotations

import os
import selectors
import shutil
import subprocess
import time

import pytest

from firmware import protocol as P
from tests.hil_sim.mcu_runner import build, build_id

pytestmark = pytest.mark.skipif(shutil.which("qemu-system-arm") is None or shutil.which("arm-none-eabi-gcc") is None,
                                reason="qemu-system-arm or arm-none-eabi-gcc missing")


class Qemu:
    def __init__(self, elf) -> None:
        self.proc = subprocess.Popen(["qemu-system-arm", "-M", "netduinoplus2", "-kernel", str(elf),
                                      "-nographic", "-monitor", "none", "-serial", "stdio"],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        self.dec = P.Decoder()
        self.pending: list[tuple[int, int, bytes]] = []
        self.sel = selectors.DefaultSelector()
        self.sel.register(self.proc.stdout, selectors.EVENT_READ)

    def wait_for(self, msg_type: int, timeout: float = 20.0):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            while self.pending:
                t, seq, payload = self.pending.pop(0)
                if t == msg_type:
                    return seq, payload
            if self.sel.select(0.1):
                data = os.read(self.proc.stdout.fileno(), 4096)
                assert data, "qemu exited: " + self.proc.stderr.read().decode(errors="replace")
                self.pending += [(f.type, f.seq, bytes(f.payload)) for f in self.dec.feed(data)]
        raise AssertionError("no frame 0x%02x from the emulated MCU within %.0f s" % (msg_type, timeout))

    def send(self, data: bytes) -> None:
        self.proc.stdin.write(data)
        self.proc.stdin.flush()

    def close(self) -> None:
        self.proc.kill()
        self.proc.wait()


def test_stm32_image_boots_in_qemu_and_talks():
    q = Qemu(build("netduinoplus2"))
    try:
        hello = P.Hello().decode(q.wait_for(P.HELLO)[1])
        assert hello.build_id == build_id("netduinoplus2") and hello.board == 2
        tel = P.Telemetry().decode(q.wait_for(P.TELEMETRY)[1])
        assert tel.state == P.STATE_DISARMED and (tel.out_a, tel.out_b) == (0, 0)
        q.send(P.frame_bytes(P.HELLO_REQUEST, 1))
        assert q.wait_for(P.HELLO)
        q.send(P.frame_bytes(P.ESTOP, 2))
        ev = P.FaultEvent().decode(q.wait_for(P.FAULT)[1])
        assert ev.fault == P.FAULT_ESTOP and ev.state == P.STATE_ESTOP
        later = P.Telemetry().decode(q.wait_for(P.TELEMETRY)[1])
        assert later.uptime_ms > tel.uptime_ms and later.frames_ok == 2
    finally:
        q.close()
