"""The real-board tier (`hil_sim run --mcu PORT --plant-port PORT2`) with QEMU started on its own as
the stand-in board: the STM32F405 image with USART1 and USART2 on two ptys, which the simulator opens
as it opens a board's two USB-serial adapters (tests/hil_sim/board_runner.py), so the code path is
the one a real board uses. The vehicle program drives through all three fault kinds: a byte
corruption rate throughout, a camera freeze (the loop faults and disarms, then re-arms when frames
return and drives on) and a link cut (the firmware's command watchdog stops it)."""
from __future__ import annotations

import json
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest

from firmware import protocol as P
from tests.hil_sim.mcu_runner import build
from tests.hil_sim.qemu_runner import BOARD, MACHINE, QEMU
from tests.qemu_tier import qemu_tools  # noqa: F401  (autouse: skip or, in CI, fail without QEMU)

pytestmark = pytest.mark.timeout(240)
ROOT = Path(__file__).resolve().parents[1]
PTY = re.compile(r"char device redirected to (\S+) \(label serial([01])\)")
FAULTS = "corrupt=1e-3,freeze@2.0+0.3,link_cut@5.0"


@pytest.fixture
def stand_in_board(tmp_path):
    """qemu-system-arm with both USARTs on ptys: (link pty, plant pty)."""
    image = build(BOARD)
    err = open(tmp_path / "qemu_stderr.log", "wb")
    proc = subprocess.Popen([QEMU, "-M", MACHINE, "-kernel", str(image), "-nographic", "-monitor", "none",
                             "-serial", "pty", "-serial", "pty"],
                            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=err)
    try:
        ptys: dict[str, str] = {}
        deadline = time.monotonic() + 20.0
        while len(ptys) < 2:
            line = proc.stdout.readline().decode(errors="replace")
            assert line and time.monotonic() < deadline, "QEMU printed no ptys"
            m = PTY.search(line)
            if m:
                ptys[m.group(2)] = m.group(1)
        yield ptys["0"], ptys["1"]
    finally:
        proc.terminate()
        proc.wait(10)
        err.close()


def test_board_tier_drives_through_corruption_freeze_and_cut(stand_in_board, tmp_path):
    port, plant_port = stand_in_board
    report = tmp_path / "board.json"
    proc = subprocess.run([sys.executable, "-m", "tests.hil_sim", "run", "--mcu", port, "--plant-port",
                           plant_port, "--course", "small", "--speed", "1.0", "--faults", FAULTS,
                           "--quiet", "--report", str(report)],
                          cwd=ROOT, capture_output=True, text=True, timeout=200)
    print(proc.stdout, proc.stderr[-2000:])
    rep = json.loads(report.read_text())
    assert proc.returncode == 1 and rep["end_reason"] == "stopped"     # not completed: the cut stopped it
    assert rep["mcu"] == "board-realtime" and rep["mode"] == "process" and rep["loop_ticks"] > 100
    assert rep["link_bytes_corrupted"] > 0                              # corrupt: bytes were hit
    assert rep["rest_after_fault_s"] is not None and rep["rest_after_fault_s"] < 1.0   # freeze: stopped
    assert rep["distance_m"] > 2.7          # ... and drove on after it (at 1 m/s it was < 2.5 m by then)
    assert rep["mcu_faults_seen"] & P.FAULT_COMMAND_TIMEOUT             # the cut: the watchdog tripped
